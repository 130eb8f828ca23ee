#![allow(dead_code)]

use std::path::Path;

use dcpt_data::synth::{write_dataset, SynthConfig};

pub fn synth(format: &str, out: &Path, sequences: usize, frames: usize, night: bool, seed: u64) {
    let mut cfg = SynthConfig::new(format, out);
    cfg.sequences = sequences;
    cfg.frames = frames;
    cfg.night = night;
    cfg.seed = seed;
    cfg.width = 160;
    cfg.height = 120;
    write_dataset(&cfg).unwrap();
}
