//! Time of the optimiser step on the paper foundation's linear-layer shapes (85M parameters): the gradient
//! norm of clipping and AdamW's in-place update, each round's time and the update's memory traffic
//! (28 bytes a parameter: p, m, v read and written, g read).
//!
//! ```text
//! cargo bench -p dcpt-train --bench adamw [-- --rounds R]
//! ```
//!
//! Round 0 includes the first touch of the moments' pages.

use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use dcpt_train::optim::{clip_coefficient, AdamW, AdamWConfig, TrainableParam};

fn main() {
    // As `dcpt train` does.
    dcpt_train::memory::keep_freed_memory();
    let mut rounds = 6;
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        match arg.as_str() {
            "--rounds" => rounds = it.next().and_then(|v| v.parse().ok()).expect("--rounds N"),
            "--bench" => {}
            other => panic!("unknown argument {other}"),
        }
    }
    // Twelve ViT-B blocks: fc1 and fc2 (768 × 3072 and back), qkv (2304 × 768), proj (768 × 768).
    let shapes: Vec<(usize, usize)> = std::iter::repeat_n((768, 3072), 24)
        .chain(std::iter::repeat_n((2304, 768), 12))
        .chain(std::iter::repeat_n((768, 768), 12))
        .collect();
    let randn = |&(a, b): &(usize, usize)| Tensor::randn(0f32, 1.0, (a, b), &Device::Cpu).unwrap();
    let params: Vec<TrainableParam> = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| TrainableParam {
            name: format!("p{i}"),
            var: Var::from_tensor(&randn(s)).unwrap(),
            lr_multiplier: 1.0,
        })
        .collect();
    let grads: Vec<Option<Tensor>> = shapes.iter().map(|s| Some(randn(s))).collect();
    let n: usize = shapes.iter().map(|(a, b)| a * b).sum();
    let mut optimiser = AdamW::new(params, AdamWConfig::default()).unwrap();
    println!(
        "optimiser step over {n} parameters in {} tensors:",
        shapes.len()
    );
    for round in 0..rounds {
        let start = Instant::now();
        let (_, clip) = clip_coefficient(&grads, 0.1).unwrap();
        let norm = start.elapsed().as_secs_f64();
        optimiser.step_with_grad_scale(&grads, 1e-4, clip).unwrap();
        let update = start.elapsed().as_secs_f64() - norm;
        println!(
            "  round {round}: norm {:6.1} ms, AdamW {:6.1} ms ({:.1} GB/s)",
            norm * 1e3,
            update * 1e3,
            n as f64 * 28.0 / update / 1e9
        );
    }
}
