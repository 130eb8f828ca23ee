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
    /// Parameter counts (total, per module, trainable per stage) and FLOPs per forward.
    Info(commands::model::InfoArgs),
    /// Run the network on pre-processed template/search tensors and write its outputs.
    Forward(commands::model::ForwardArgs),
    /// Convert an official .pth/.pth.tar checkpoint to safetensors.
    Convert(commands::model::ConvertArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match run(cli.command) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // `{:#}` prints the whole chain of causes on one line each, without a backtrace.
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Info(args) => commands::model::info(args),
        Command::Forward(args) => commands::model::forward(args),
        Command::Convert(args) => commands::model::convert(args),
    }
}
