//! Decoding speed of a video file: every frame demuxed, decoded and converted to RGB, as `dcpt track --video`
//! reads them. `cargo run --release -p dcpt-video --example decode_speed -- VIDEO`

use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args_os()
        .nth(1)
        .ok_or("usage: decode_speed VIDEO")?;
    let start = Instant::now();
    let mut video = dcpt_video::open_video(std::path::Path::new(&path))?;
    let info = video.info().clone();
    let mut frames = 0usize;
    while video.next_frame()?.is_some() {
        frames += 1;
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{}: {}x{}, {} ({frames} frames in {secs:.2} s = {:.1} frames/s, RGB included)",
        std::path::Path::new(&path).display(),
        info.width,
        info.height,
        info.codec,
        frames as f64 / secs
    );
    Ok(())
}
