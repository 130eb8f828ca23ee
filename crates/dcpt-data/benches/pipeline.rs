//! Loader throughput: generated GOT-10k data (320x240 JPEG), paper crop sizes, samples per second.
//! Run: `cargo bench -p dcpt-data --bench pipeline` (env DCPT_BENCH_WORKERS, default: all cores).

use std::time::Instant;

use candle_core::Device;
use dcpt_data::synth::{write_dataset, SynthConfig};
use dcpt_data::{dataset_from_spec, Loader, ProcessingConfig};

fn main() {
    let dir = tempfile::tempdir().expect("temp dir");
    let root = dir.path().join("got10k");
    let mut cfg = SynthConfig::new("got10k", &root);
    cfg.sequences = 8;
    cfg.frames = 60;
    write_dataset(&cfg).expect("synth data");
    let ds = dataset_from_spec("got10k", &root, None).expect("load");
    let workers = std::env::var("DCPT_BENCH_WORKERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let batch = 32;
    let batches = 10;
    for (name, proc_cfg) in [
        ("paper 128/256", ProcessingConfig::default()),
        (
            "tiny 64/128",
            ProcessingConfig {
                template_size: 64,
                search_size: 128,
                ..Default::default()
            },
        ),
    ] {
        let loader = Loader::new(
            vec![(ds.clone(), 1.0)],
            proc_cfg,
            batch,
            batch * batches,
            0,
            workers,
            Device::Cpu,
        )
        .expect("loader");
        // Warm-up epoch so page cache and thread start-up are out of the measurement.
        for b in loader.epoch(99).take(2) {
            b.expect("batch");
        }
        let start = Instant::now();
        let mut n = 0;
        for b in loader.epoch(0) {
            n += b.expect("batch").search.dims()[0];
        }
        let secs = start.elapsed().as_secs_f64();
        println!(
            "{name}: {n} samples in {secs:.2}s = {:.0} samples/s ({workers} workers, batch {batch})",
            n as f64 / secs
        );
    }
}
