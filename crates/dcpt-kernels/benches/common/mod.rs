//! What the kernel benches share: the `--runs N` argument, the clocks and best-of-N timing.

/// `--runs N` from the command line (cargo's `--bench` is ignored); anything else ends the bench with a
/// message.
pub fn runs_arg(default: usize) -> usize {
    let mut runs = default;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--runs" => runs = it.next().and_then(|v| v.parse().ok()).unwrap_or(runs),
            "--bench" => {}
            other => {
                eprintln!("unknown argument {other}: expected --runs N");
                std::process::exit(2);
            }
        }
    }
    runs
}

/// CPU seconds of the calling thread (other work on the machine changes them little).
pub fn thread_cpu_seconds() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

/// Wall seconds since the first call.
#[allow(dead_code)] // not every bench times wall clock
pub fn wall_seconds() -> f64 {
    use std::sync::OnceLock;
    static START: OnceLock<std::time::Instant> = OnceLock::new();
    START
        .get_or_init(std::time::Instant::now)
        .elapsed()
        .as_secs_f64()
}

/// The shortest of `runs` timings of `f` on `clock`, after one untimed call.
pub fn best(runs: usize, clock: fn() -> f64, mut f: impl FnMut()) -> f64 {
    f();
    (0..runs)
        .map(|_| {
            let t = clock();
            f();
            clock() - t
        })
        .fold(f64::INFINITY, f64::min)
}

/// A pool of one thread, for the single-thread timings.
pub fn one_thread_pool() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool")
}

/// Random operands of an (M × K) · (N × K)ᵀ linear layer: activations x, weight w, its transpose wᵀ (as the
/// `gemm` crate reads it) and a bias.
pub fn linear_operands(
    rng: &mut impl rand::Rng,
    (m, n, k): (usize, usize, usize),
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-2.0f32..2.0)).collect();
    let w: Vec<f32> = (0..n * k).map(|_| rng.random_range(-0.1f32..0.1)).collect();
    let wt = dcpt_kernels::cpu::transpose(&w, n, k);
    (x, w, wt, vec![0.1f32; n])
}
