//! Track one target through an MP4 with the `dcpt` library and print one `x,y,w,h` box per frame.
//!
//! ```sh
//! cargo run --release -p dcpt --example track_video -- \
//!     tests/data/video/clip.mp4 configs/tiny.toml weights.safetensors 40,50,48,40
//! ```

use std::path::PathBuf;

use dcpt::{track_stream, BoxLines, Compute, ComputeRequest, FrameSource, StreamOptions, Tracker};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [video, config, weights, init] = args.as_slice() else {
        return Err("usage: track_video VIDEO.mp4 CONFIG.toml WEIGHTS x,y,w,h".into());
    };
    let init: Vec<f64> = init.split(',').map(str::parse).collect::<Result<_, _>>()?;
    let init: [f64; 4] = init.try_into().map_err(|_| "the box is x,y,w,h")?;

    // The CPU with its default kernels; precision `auto`: bf16 where AMX runs, int8-bf16 on the AVX-512 BF16
    // dot products, int8 on other AVX2 CPUs, fp32 otherwise (`--precision fp32` in `dcpt` gives the authors' boxes).
    let compute = Compute::resolve(&ComputeRequest::default())?;
    let mut tracker =
        Tracker::from_files(&PathBuf::from(config), &PathBuf::from(weights), &compute)?;
    let mut source = FrameSource::video(&PathBuf::from(video))?;
    let mut boxes = BoxLines::new(std::io::stdout().lock());
    let options = StreamOptions { init, stop: None };

    let run = track_stream(&mut tracker, &mut source, &mut boxes, &options);
    run.outcome?;
    // Frame 0 is the initialisation; the rate is over the tracking steps after it.
    let steps = run.boxes.len() - 1;
    let seconds: f64 = run.times.iter().skip(1).sum();
    let rate = if steps > 0 {
        format!("{:.1} fps", steps as f64 / seconds)
    } else {
        "no tracking step (one frame)".to_string()
    };
    eprintln!("{} frames of {}, {rate}", run.boxes.len(), source.name);
    Ok(())
}
