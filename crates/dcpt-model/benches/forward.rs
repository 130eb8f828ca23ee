//! Forward latency of the paper-size model at batch 1 (and of any config given as the first argument):
//! `cargo bench -p dcpt-model --bench forward [-- CONFIG.toml]`. Reports the median over repeated runs and
//! the GFLOP/s that implies.

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use dcpt_model::checkpoint::fresh_varmap_model;
use dcpt_model::params::forward_cost;
use dcpt_model::{Dcpt, DcptConfig, ForwardOptions};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time<F: FnMut()>(warmup: usize, runs: usize, mut f: F) -> f64 {
    for _ in 0..warmup {
        f();
    }
    median(
        (0..runs)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let root = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    let cfg_path = args.first().map(PathBuf::from).unwrap_or_else(|| root.join("configs/dcpt-vitb-256.toml"));
    let cfg = DcptConfig::from_toml_file(&cfg_path).expect("config");
    let m = &cfg.model;
    let device = Device::Cpu;
    let (_varmap, model) = fresh_varmap_model(m, &device).expect("model");
    // Plain tensors (not Vars), as at inference.
    let model: Dcpt = {
        let tensors = _varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect();
        drop(model);
        Dcpt::new(m, candle_nn::VarBuilder::from_tensors(tensors, DType::F32, &device)).expect("model")
    };
    let template = Tensor::randn(0f32, 1.0, (1, 3, m.template_size, m.template_size), &device).unwrap();
    let search = Tensor::randn(0f32, 1.0, (1, 3, m.search_size, m.search_size), &device).unwrap();
    let gflop = forward_cost(m).flops() as f64 / 1e9;
    let runs = if m.embed_dim >= 512 { 10 } else { 50 };
    let full = time(2, runs, || {
        model.forward(&template, &search).unwrap();
    });
    let tokens = model.backbone().embed_template(&template).unwrap();
    let cached = time(2, runs, || {
        model.forward_embedded(&tokens, &search, &ForwardOptions::default()).unwrap();
    });
    println!("config {}", cfg_path.display());
    println!("threads {}", candle_core::utils::get_num_threads());
    println!("forward batch 1:                  median {:8.2} ms  ({:.1} GFLOP/s of {gflop:.2} GFLOP)", full * 1e3, gflop / full);
    println!("forward, template tokens cached:  median {:8.2} ms", cached * 1e3);
}
