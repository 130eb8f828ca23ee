//! One module per command family; each exposes clap `Args` types and `run`-style functions.

pub mod common;
pub mod data;
pub mod eval;
pub mod model;
pub mod quickstart;
pub mod render;
pub mod track;
pub mod train;

/// A command stopped by Ctrl-C after saving its state: `dcpt` prints the message and exits with 130, the status a
/// shell gives a process ended by SIGINT, so scripts can tell an interrupted run from a finished or failed one.
#[derive(Debug)]
pub struct Interrupted(pub String);

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Interrupted {}

/// Exit status of an interrupted command.
pub const INTERRUPTED_EXIT: u8 = 130;
