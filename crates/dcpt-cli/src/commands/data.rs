//! `dcpt data synth|check`: generated datasets in the real formats, and a dataset health check.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use dcpt_data::synth::{write_dataset, NightModel, Scenes, SynthConfig, SYNTH_FORMATS};
use dcpt_data::{dataset_from_spec, dataset_stats, ProcessingConfig};

#[derive(Args)]
pub struct DataArgs {
    #[command(subcommand)]
    command: DataCommand,
}

#[derive(Subcommand)]
enum DataCommand {
    /// Write a small generated dataset in a real on-disk format (got10k, lasot, bdd100k-night, uavdark135).
    Synth(SynthArgs),
    /// Render a folder of day frames as one night sequence with the generator's night camera (exposure,
    /// street lights, sensor noise, white balance, tone curve, motion blur, JPEG downlink).
    Night(NightArgs),
    /// Load a dataset, print sequences, frames, visible boxes and what was skipped; fail when nothing is usable.
    Check(CheckArgs),
}

#[derive(Args)]
pub struct SynthArgs {
    /// got10k | lasot | bdd100k-night | uavdark135
    #[arg(long)]
    format: String,
    /// Output folder (must not exist or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Render the same scenes as night footage.
    #[arg(long)]
    night: bool,
    /// Scene style: patterns (patterned shapes on a smooth background), photo-like (dead-leaves ground,
    /// textured shaded objects, a panning, zooming, turning UAV camera), photos (the same camera over real
    /// photographs built into dcpt: the ground a region of one, the objects cut from others; the uavdark135
    /// format uses photographs no training format does) or mixed (patterns or photos, drawn per sequence).
    #[arg(long, default_value_t = Scenes::default())]
    scenes: Scenes,
    /// How night frames are made: simple (blur, gamma darkening, colour cast, noise), camera (exposure,
    /// street lights, sensor noise at a gain, white balance, tone curve, motion blur, JPEG downlink) or mixed
    /// (one or the other, drawn per sequence).
    #[arg(long, default_value_t = NightModel::default())]
    night_model: NightModel,
    #[arg(long, default_value_t = 8)]
    sequences: usize,
    #[arg(long, default_value_t = 60)]
    frames: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Print nothing on success.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Args)]
pub struct NightArgs {
    /// Folder of day frames (JPEG or PNG, one size), rendered in natural order as one sequence.
    #[arg(long = "in")]
    input: PathBuf,
    /// Output folder for the night frames (JPEG, same names); must hold no frames yet.
    #[arg(long)]
    out: PathBuf,
    /// Draws the camera, its lights and its noise: the same seed gives the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print nothing on success.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Args)]
pub struct CheckArgs {
    /// Dataset format: got10k, lasot, bdd100k-night, coco, trackingnet, exdark, shift-night, uavdark135,
    /// darktrack2021, nat2021, nat2021l, uav123, otb.
    #[arg(long)]
    format: String,
    #[arg(long)]
    root: PathBuf,
    /// Format-specific split (GOT-10k train_full|train|val|vottrain|votval, LaSOT train, BDD/COCO/SHIFT train|val,
    /// TrackingNet chunks such as 0,1,2 for TRAIN_0..TRAIN_2).
    #[arg(long)]
    split: Option<String>,
    /// Decode this many frames of every sequence, spread evenly from its first to its last visible frame (the
    /// frames pairs are drawn from; a missing one is already counted), to catch truncated or corrupt images
    /// (0: decode nothing).
    #[arg(long, default_value_t = 2)]
    decode: usize,
}

pub fn run(args: DataArgs) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Synth(a) => synth(a),
        DataCommand::Night(a) => night(a),
        DataCommand::Check(a) => check(a),
    }
}

fn synth(a: SynthArgs) -> anyhow::Result<()> {
    if !SYNTH_FORMATS.contains(&a.format.as_str()) {
        bail!(
            "unknown format {:?}; synth writes {}",
            a.format,
            SYNTH_FORMATS.join(", ")
        );
    }
    let mut cfg = SynthConfig::new(&a.format, &a.out);
    cfg.night = a.night;
    cfg.scenes = a.scenes;
    cfg.night_model = a.night_model;
    cfg.sequences = a.sequences;
    cfg.frames = a.frames;
    cfg.seed = a.seed;
    cfg.width = a.width;
    cfg.height = a.height;
    let start = std::time::Instant::now();
    let summary = write_dataset(&cfg).with_context(|| format!("writing {} data", a.format))?;
    if !a.quiet {
        println!(
            "wrote {} ({} scenes, {}{}) to {}: {} sequences, {} images, {} boxes in {:.1}s",
            a.format,
            a.scenes,
            if a.night || a.format == "bdd100k-night" {
                format!("{} night", a.night_model)
            } else {
                "day".to_string()
            },
            if a.format == "bdd100k-night" {
                ", night/day tagged per image"
            } else {
                ""
            },
            a.out.display(),
            summary.sequences,
            summary.images,
            summary.boxes,
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

fn night(a: NightArgs) -> anyhow::Result<()> {
    let frames =
        dcpt_data::night::render_frame_folder(&a.input, &a.out, a.seed).with_context(|| {
            format!(
                "rendering {} as night into {}",
                a.input.display(),
                a.out.display()
            )
        })?;
    if !a.quiet {
        println!(
            "wrote {frames} night frames to {} (seed {})",
            a.out.display(),
            a.seed
        );
    }
    Ok(())
}

fn check(a: CheckArgs) -> anyhow::Result<()> {
    let ds = dataset_from_spec(&a.format, &a.root, a.split.as_deref())
        .with_context(|| format!("loading {} from {}", a.format, a.root.display()))?;
    let stats = dataset_stats(ds.as_ref());
    let cfg = ProcessingConfig::default();
    let usable = (0..ds.num_sequences())
        .filter(|&i| dcpt_data::sampler::sequence_qualifies(ds.as_ref(), i, &cfg))
        .count();
    println!(
        "dataset      {} ({})",
        ds.name(),
        if ds.is_video() { "video" } else { "images" }
    );
    println!("root         {}", a.root.display());
    println!("sequences    {}", stats.sequences);
    println!("frames       {}", stats.frames);
    println!("visible      {}", stats.visible_boxes);
    if ds.is_video() {
        println!(
            "samplable    {usable} sequences (>= {} frames, > {} visible)",
            cfg.min_sequence_frames, cfg.min_visible_frames_exclusive
        );
    }

    // Decode a spread of frames of every sequence: unreadable images only show up when read.
    let mut decoded = 0;
    let mut unreadable = Vec::new();
    // Boxes that cannot be right for the frame they were decoded with: (reason, examples).
    let mut bad_boxes: std::collections::BTreeMap<&str, Vec<String>> = Default::default();
    // Sub-pixel boxes are told apart below: a few are in real releases (COCO train2017 has some), coordinates
    // normalised to 0..1 make every box of their file so.
    let mut sub_pixel = Vec::new();
    if a.decode > 0 {
        for si in 0..ds.num_sequences() {
            let seq = ds.sequence(si);
            let visible: Vec<usize> = (0..seq.num_frames()).filter(|&f| seq.visible[f]).collect();
            let (mut seq_decoded, mut seq_sub_pixel) = (0, Vec::new());
            for fi in spread(visible.len(), a.decode)
                .into_iter()
                .map(|k| visible[k])
            {
                match ds.load_frame(si, fi) {
                    Ok(img) => {
                        decoded += 1;
                        seq_decoded += 1;
                        if let Some(why) = box_fault(seq.boxes[fi], img.width(), img.height()) {
                            let example = format!(
                                "{}: box {:?} in a {}x{} frame",
                                ds.frame_path(si, fi).display(),
                                seq.boxes[fi],
                                img.width(),
                                img.height()
                            );
                            if why == SUB_PIXEL {
                                seq_sub_pixel.push(example);
                            } else {
                                bad_boxes.entry(why).or_default().push(example);
                            }
                        }
                    }
                    Err(e) => unreadable.push(e.to_string()),
                }
            }
            // A video sequence all of whose decoded boxes are sub-pixel is a normalised file.
            if ds.is_video() && !seq_sub_pixel.is_empty() && seq_sub_pixel.len() == seq_decoded {
                bad_boxes
                    .entry(SUB_PIXEL)
                    .or_default()
                    .append(&mut seq_sub_pixel);
            }
            sub_pixel.append(&mut seq_sub_pixel);
        }
        println!(
            "decoded      {decoded} of {} sampled visible frames ({} a sequence)",
            decoded + unreadable.len(),
            a.decode
        );
    }

    // An image dataset is one annotation file: normalised, most of its boxes would be sub-pixel.
    if !ds.is_video() && sub_pixel.len() * 2 > decoded {
        bad_boxes
            .entry(SUB_PIXEL)
            .or_default()
            .append(&mut sub_pixel);
    }
    if let Some(first) = sub_pixel.first() {
        println!(
            "note         {} of the {decoded} decoded boxes are under a pixel on a side, among boxes that are \
             not (as real releases have a few; not counted as a problem), e.g. {first}",
            sub_pixel.len()
        );
    }
    let report = ds.report();
    let bad_box_count: usize = bad_boxes.values().map(Vec::len).sum();
    if report.skips.is_empty() && unreadable.is_empty() {
        println!("skipped      nothing");
    } else {
        println!(
            "skipped      {} items:",
            report.total_skipped() + unreadable.len()
        );
        for (reason, count) in &report.skips {
            println!("  {count:>8}  {reason}");
        }
        if !unreadable.is_empty() {
            println!(
                "  {:>8}  unreadable frame (of those decoded)",
                unreadable.len()
            );
        }
    }
    if !bad_boxes.is_empty() {
        println!("suspect      {bad_box_count} boxes of the decoded frames:");
        for (why, examples) in &bad_boxes {
            println!("  {:>8}  {why}", examples.len());
        }
    }
    let box_examples = bad_boxes
        .iter()
        .flat_map(|(why, ex)| ex.iter().take(3).map(move |e| format!("{why}: {e}")));
    let examples: Vec<String> = report
        .examples
        .iter()
        .cloned()
        .chain(unreadable.iter().cloned())
        .chain(box_examples)
        .take(25)
        .collect();
    if !examples.is_empty() {
        println!("first occurrences:");
        for e in examples {
            println!("  {e}");
        }
    }
    if stats.visible_boxes == 0 {
        bail!("nothing usable in {} as {}", a.root.display(), a.format);
    }
    if usable == 0 {
        // The rule is the training sampler's; a benchmark's short sequences are still tracked by `dcpt eval`.
        bail!(
            "nothing in {} as {} can be sampled for training: no sequence has >= {} frames with more than {} \
             visible (`dcpt eval` tracks sequences of any length)",
            a.root.display(),
            a.format,
            cfg.min_sequence_frames,
            cfg.min_visible_frames_exclusive
        );
    }
    // Scripts gate on the exit status: any damaged row, missing file or unreadable frame fails the check.
    let problems = report.problems() + unreadable.len() + bad_box_count;
    if problems > 0 {
        bail!(
            "{problems} problem{} in {} as {} (listed above)",
            if problems == 1 { "" } else { "s" },
            a.root.display(),
            a.format
        );
    }
    Ok(())
}

const SUB_PIXEL: &str = "box under a pixel on a side (coordinates normalised to 0..1?)";

/// What is wrong with a box for a frame of `w` × `h` pixels that no loader can tell without the image: none
/// of it on the frame, or a side under a pixel (coordinates normalised to 0..1 look like this).
fn box_fault(b: [f64; 4], w: u32, h: u32) -> Option<&'static str> {
    let [x, y, bw, bh] = b;
    if x >= f64::from(w) || y >= f64::from(h) || x + bw <= 0.0 || y + bh <= 0.0 {
        Some("box outside its frame")
    } else if bw < 1.0 || bh < 1.0 {
        Some(SUB_PIXEL)
    } else {
        None
    }
}

/// `count` frame indices spread evenly over `0..len`, first and last included (all of them when `count ≥ len`).
fn spread(len: usize, count: usize) -> Vec<usize> {
    match (len, count) {
        (0, _) | (_, 0) => Vec::new(),
        (_, 1) => vec![0],
        _ if count >= len => (0..len).collect(),
        _ => (0..count).map(|k| k * (len - 1) / (count - 1)).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::{box_fault, spread};

    #[test]
    fn boxes_off_the_frame_or_under_a_pixel_are_faults() {
        assert_eq!(box_fault([10.0, 10.0, 20.0, 20.0], 64, 48), None);
        // Partly outside is a real target at the frame's edge.
        assert_eq!(box_fault([-10.0, 40.0, 20.0, 20.0], 64, 48), None);
        for outside in [
            [64.0, 0.0, 5.0, 5.0],
            [0.0, 48.0, 5.0, 5.0],
            [-5.0, 0.0, 5.0, 5.0],
            [1e30, 1e30, 1e30, 1e30],
        ] {
            assert_eq!(
                box_fault(outside, 64, 48),
                Some("box outside its frame"),
                "{outside:?}"
            );
        }
        assert!(box_fault([0.1, 0.2, 0.3, 0.25], 64, 48)
            .unwrap()
            .contains("normalised"));
    }

    #[test]
    fn spread_covers_first_and_last_frames() {
        assert_eq!(spread(10, 2), vec![0, 9]);
        assert_eq!(spread(10, 4), vec![0, 3, 6, 9]);
        assert_eq!(spread(3, 5), vec![0, 1, 2]);
        assert_eq!(spread(1, 2), vec![0]);
        assert!(spread(0, 3).is_empty() && spread(5, 0).is_empty());
    }
}
