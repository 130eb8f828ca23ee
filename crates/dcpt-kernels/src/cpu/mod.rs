//! The slice-level CPU routines every operation in [`crate::ops`] is built from, each written once and split by
//! concern: what the machine can run ([`detect`]), f32 → bf16 conversion ([`bf16`]), the f32 GEMM with its
//! operand views ([`gemm`]), the packed-operand GEMM and attention of the AMX bf16 backend with its fp32
//! twin ([`amx`]: tiles, packing, the driver, attention, the training packers), im2col and its adjoint
//! ([`im2col`]), the int8 GEMM of `--precision int8` ([`int8`]), position-major convolutions on the packed backend ([`nhwc`]), vectorised element-wise maths
//! ([`simd`]) and the memory that threads share (`scratch`). Nothing here knows about candle tensors.

pub mod activation;
pub mod amx;
pub mod bf16;
pub mod detect;
pub mod gemm;
pub mod im2col;
pub mod int8;
pub mod nhwc;
pub(crate) mod scratch;
pub mod simd;

use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};

/// Threads the multi-threaded routines split their work over: the rayon pool they run in (the global one,
/// which candle sizes from `RAYON_NUM_THREADS` or the physical cores). Not `candle_core::utils::
/// get_num_threads`, which works that size out again on every call (candle 0.11 reads `/proc/cpuinfo`
/// each time): called by every op, it took 12% of a DCP block's time on two threads (AMD EPYC Zen 3).
pub fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// `f()` run on a worker of the rayon pool (the global one), with the pool's other workers kept awake until
/// it returns; in place where the caller is already a worker of some pool. A forward is a few hundred parallel
/// operations with short serial stretches between them. Started from a thread outside the pool, each one wakes
/// the workers and sleeps until they are done; and a worker idle for a few tens of microseconds goes to sleep,
/// so that the next operation waits for it to be woken: on a shared virtual machine that can take
/// milliseconds, since a sleeping vCPU gives its core back to the host. So `f` runs on a worker, which takes
/// its own share of each operation, while every other worker polls the pool for work
/// ([`rayon::yield_now`]) and yields the core to any other runnable thread (the data loader's, in training)
/// between polls. On an AMD EPYC (Zen 5, 2 threads; alternated run by run with the plain call in one
/// process) the int8 forward took 0.95× the plain call's time with the CPU masked as AVX2-only, and the
/// int8-bf16 one 0.93× natively; ONNX Runtime's thread pool also spins between operations. A panic in `f`
/// reaches the caller.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    let done = AtomicBool::new(false);
    let mut out = None;
    // A scope entered from outside the pool runs its body on a worker and blocks the caller until it ends.
    rayon::scope(|s| {
        let done = &done;
        for _ in 1..rayon::current_num_threads() {
            s.spawn(move |_| {
                // A worker that runs a body or a poller of some call polls no more: a poller stacked on a
                // suspended body would hold that body until its own call ends, and two such (each call's
                // poller on the other's body, with two callers at once) would wait for each other forever.
                let Some(_busy) = Busy::enter() else { return };
                while !done.load(Ordering::Acquire) {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::thread::yield_now();
                    }
                }
            });
        }
        let _stop = StopPolling(done);
        let _busy = Busy::enter();
        out = Some(f());
    });
    out.expect("a scope runs its body before it returns")
}

thread_local! {
    /// Whether this thread is running an [`on_pool`] body or poller.
    static BUSY: Cell<bool> = const { Cell::new(false) };
}

/// This thread's [`BUSY`] mark, taken while one body or poller runs (`None` if one already does here).
struct Busy;

impl Busy {
    fn enter() -> Option<Self> {
        (!BUSY.with(|b| b.replace(true))).then_some(Busy)
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        BUSY.with(|b| b.set(false));
    }
}

/// Ends [`on_pool`]'s polling workers when its closure returns or unwinds.
struct StopPolling<'a>(&'a AtomicBool);

impl Drop for StopPolling<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// The transpose of a row-major (rows, cols) matrix, row-major (cols, rows), copied in 32 × 32 tiles so that
/// both sides stay in cache.
pub fn transpose(src: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    assert_eq!(
        src.len(),
        rows * cols,
        "transpose: {rows}×{cols} from {} values",
        src.len()
    );
    let mut out = vec![0f32; rows * cols];
    const TILE: usize = 32;
    for i0 in (0..rows).step_by(TILE) {
        for j0 in (0..cols).step_by(TILE) {
            for i in i0..(i0 + TILE).min(rows) {
                let row = &src[i * cols..(i + 1) * cols];
                for j in j0..(j0 + TILE).min(cols) {
                    out[j * rows + i] = row[j];
                }
            }
        }
    }
    out
}

/// Sums of the columns of a row-major (rows, n) matrix.
pub fn column_sums(g: &[f32], n: usize) -> Vec<f32> {
    let mut acc = vec![0f32; n];
    for row in g.chunks_exact(n) {
        acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
    }
    acc
}

/// Adds per-thread partial sums into one vector.
pub fn sum_partials(partials: impl IntoIterator<Item = Vec<f32>>, len: usize) -> Vec<f32> {
    let mut acc = vec![0f32; len];
    for p in partials {
        acc.iter_mut().zip(&p).for_each(|(a, v)| *a += v);
    }
    acc
}

#[cfg(test)]
mod tests {
    /// The routines split their work for the pool they run in: inside a pool of 3 they see 3, whatever the
    /// machine's default, and outside it the global pool's size.
    #[test]
    fn threads_are_the_running_pools() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        assert_eq!(pool.install(super::threads), 3);
        assert_eq!(super::threads(), rayon::current_num_threads());
    }

    /// `on_pool` runs its closure on a worker of the global pool from outside it, in place from inside a
    /// pool, returns its value and passes a panic on.
    #[test]
    fn on_pool_runs_on_a_worker() {
        assert_eq!(rayon::current_thread_index(), None);
        let (index, threads) = super::on_pool(|| (rayon::current_thread_index(), super::threads()));
        assert!(index.is_some());
        assert_eq!(threads, rayon::current_num_threads());
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let inner = pool.install(|| {
            let here = std::thread::current().id();
            super::on_pool(|| (std::thread::current().id() == here, super::threads()))
        });
        assert_eq!(inner, (true, 3));
        // A panic ends the polling workers too (or this test would hang) and reaches the caller.
        let panicked = std::panic::catch_unwind(|| super::on_pool(|| panic!("inside")));
        assert!(panicked.is_err());
        // Nested calls run in place.
        assert_eq!(super::on_pool(|| super::on_pool(|| 7)), 7);
    }

    /// Inside `on_pool` the other workers take part: one half of a join waits for the other half to start on
    /// another thread. And calls from several threads at once all finish, with their own results.
    #[test]
    fn on_pool_workers_take_part_and_calls_overlap() {
        use std::sync::atomic::{AtomicBool, Ordering};
        use std::time::{Duration, Instant};
        if rayon::current_num_threads() < 2 {
            return; // one worker: nothing to share with
        }
        let both = super::on_pool(|| {
            let started = AtomicBool::new(false);
            let (waited, other) = rayon::join(
                || {
                    let t = Instant::now();
                    while !started.load(Ordering::Acquire) && t.elapsed() < Duration::from_secs(10)
                    {
                        std::hint::spin_loop();
                    }
                    (started.load(Ordering::Acquire), std::thread::current().id())
                },
                || {
                    started.store(true, Ordering::Release);
                    std::thread::current().id()
                },
            );
            waited.0 && waited.1 != other
        });
        assert!(
            both,
            "the second half of the join did not run on another worker"
        );
        // Several callers at once, each call's joins slow enough on one side that the other side is stolen:
        // the pollers of one call land on workers running another call's body (what once could deadlock).
        let sums: Vec<u64> = std::thread::scope(|s| {
            let calls: Vec<_> = (0..4u64)
                .map(|i| {
                    s.spawn(move || {
                        (0..40)
                            .map(|_| {
                                super::on_pool(|| {
                                    use rayon::prelude::*;
                                    (0..16u64)
                                        .into_par_iter()
                                        .map(|v| {
                                            let (a, b) = rayon::join(
                                                || {
                                                    std::thread::sleep(Duration::from_micros(100));
                                                    v * i
                                                },
                                                || v + i,
                                            );
                                            a + b
                                        })
                                        .sum::<u64>()
                                })
                            })
                            .sum::<u64>()
                    })
                })
                .collect();
            calls.into_iter().map(|c| c.join().unwrap()).collect()
        });
        // Σ_v (v·i + v + i) over v < 16, 40 times.
        assert_eq!(
            sums,
            (0..4u64)
                .map(|i| 40 * (120 * i + 120 + 16 * i))
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn transpose_matches_definition() {
        let (r, c) = (37, 45);
        let src: Vec<f32> = (0..r * c).map(|i| i as f32).collect();
        let t = super::transpose(&src, r, c);
        for i in 0..r {
            for j in 0..c {
                assert_eq!(t[j * r + i], src[i * c + j]);
            }
        }
    }
}
