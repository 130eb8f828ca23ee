//! The `dcpt` binary: one command over model tools, data, training and evaluation.

mod commands;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "dcpt",
    version,
    about = "DCPT night-time UAV tracker: model, data, training, evaluation"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate day and night data, train Base and DCPT, evaluate both at night and by day (tiny model, CPU).
    Quickstart(commands::quickstart::QuickstartArgs),
    /// Parameter counts (total, per module, trainable per stage) and FLOPs per forward.
    Info(commands::model::InfoArgs),
    /// Run the network on pre-processed template/search tensors and write its outputs.
    Forward(commands::model::ForwardArgs),
    /// Convert an official .pth/.pth.tar checkpoint to safetensors.
    Convert(commands::model::ConvertArgs),
    /// Write the network as an ONNX graph (opset 17) for ONNX Runtime, OpenVINO and TensorRT.
    Export(commands::model::ExportArgs),
    /// Track every sequence of a benchmark (resumable), then score it and write scores.json, scores.md, plots.
    Eval(commands::eval::EvalArgs),
    /// Score existing result folders (<results>/<tracker>/<seq>.txt) on a benchmark; no frames needed.
    Score(commands::eval::ScoreArgs),
    /// Track a target through a video, a frame folder or images on stdin from an initial box; render the boxes
    /// into an MP4, a GIF or PNG frames; with ground truth, plot the per-frame centre error and score.
    Track(commands::track::TrackArgs),
    /// Several trackers' results on one benchmark sequence, side by side with the ground truth: an MP4, a GIF or
    /// PNG frames, and a still frame.
    Render(commands::render::RenderArgs),
    /// Parameters, FLOPs and frames per second of the tracker step (crop + forward + map back).
    Profile(commands::eval::ProfileArgs),
    /// Generated datasets in the real formats (synth) and dataset checks (check).
    Data(commands::data::DataArgs),
    /// Train the foundation (daytime, all parameters) or the darkness clue prompts (night, foundation frozen).
    Train(commands::train::TrainArgs),
}

fn main() -> std::process::ExitCode {
    // Like any Unix tool, end quietly when the reader of our output goes away (`dcpt data check ... | head`)
    // instead of panicking on the broken pipe.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of SIGPIPE before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // Before any thread or tensor exists: candle's element-wise pool is sized once.
    inline_candle_elementwise();
    let cli = Cli::parse();
    match run(cli.command) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<commands::Interrupted>().is_some() => {
            eprintln!("{}", error_chain(&e));
            std::process::ExitCode::from(commands::INTERRUPTED_EXIT)
        }
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, without a backtrace, each cause once. Our libraries' errors say the
/// file and then the cause (`frames/00001.jpg: No such file or directory (os error 2)`) and also hand the cause
/// out as their `source()`, for programs that walk the chain; anyhow's `{:#}` would print it a second time.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.ends_with(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// Runs candle's own element-wise ops on the calling thread (sets `CANDLE_NUM_THREADS=1` unless the user
/// set it). Candle splits every element-wise op over 64k elements across a pool whose threads spin-wait for
/// each other; with two cores shared with data-loader threads that wait dominated a training step (tiny config,
/// batch 32: 386 → 161 ms). GEMMs keep all `RAYON_NUM_THREADS` threads. Called first thing in `main`, before
/// any other thread exists and before the first tensor op (the pool is sized once).
fn inline_candle_elementwise() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Quickstart(args) => commands::quickstart::run(args),
        Command::Info(args) => commands::model::info(args),
        Command::Forward(args) => commands::model::forward(args),
        Command::Convert(args) => commands::model::convert(args),
        Command::Export(args) => commands::model::export(args),
        Command::Eval(args) => commands::eval::eval(args),
        Command::Score(args) => commands::eval::score(args),
        Command::Track(args) => commands::track::track(args),
        Command::Render(args) => commands::render::render(args),
        Command::Profile(args) => commands::eval::profile(args),
        Command::Data(args) => commands::data::run(args),
        Command::Train(args) => commands::train::run(args),
    }
}

#[cfg(test)]
mod tests {
    use super::error_chain;

    /// As our libraries' `thiserror` types with `#[error("{path}: {source}")]` are.
    #[derive(Debug)]
    struct WithPath {
        path: String,
        source: std::io::Error,
    }

    impl std::fmt::Display for WithPath {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "{}: {}", self.path, self.source)
        }
    }

    impl std::error::Error for WithPath {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.source)
        }
    }

    #[test]
    fn a_cause_the_message_already_ends_with_is_printed_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "not found");
        let e = anyhow::Error::new(WithPath {
            path: "a.txt".into(),
            source: io,
        })
        .context("reading the annotation");
        assert_eq!(error_chain(&e), "reading the annotation: a.txt: not found");
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_chain(&plain), "outer: inner");
    }
}
