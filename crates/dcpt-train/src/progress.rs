//! What a run shows while it works: an indicatif bar per epoch, plain log lines for CI and clusters, or nothing.

use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// How progress is reported on the terminal (the JSONL log in the run directory is always written).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ProgressMode {
    /// A bar per epoch with loss, IoU, lr, samples/s and ETA.
    #[default]
    Bar,
    /// One line every `log_every` steps and one per epoch, on stderr.
    Plain,
    /// Nothing but errors.
    Quiet,
}

/// Running means over the steps of one epoch, for the display.
#[derive(Debug, Clone, Default)]
pub struct EpochMeter {
    pub steps: usize,
    pub loss: f64,
    pub iou: f64,
    pub samples: usize,
    pub seconds: f64,
}

impl EpochMeter {
    pub fn add(&mut self, loss: f64, iou: f64, samples: usize, seconds: f64) {
        self.steps += 1;
        self.loss += loss;
        self.iou += iou;
        self.samples += samples;
        self.seconds += seconds;
    }

    pub fn mean_loss(&self) -> f64 {
        self.loss / self.steps.max(1) as f64
    }

    pub fn mean_iou(&self) -> f64 {
        self.iou / self.steps.max(1) as f64
    }

    pub fn samples_per_second(&self) -> f64 {
        if self.seconds > 0.0 {
            self.samples as f64 / self.seconds
        } else {
            0.0
        }
    }

    fn summary(&self, lr: f64) -> String {
        format!(
            "loss {:.4}  IoU {:.3}  lr {:.2e}  {:.1} samples/s",
            self.mean_loss(),
            self.mean_iou(),
            lr,
            self.samples_per_second()
        )
    }
}

/// The display of one epoch.
pub struct EpochProgress {
    mode: ProgressMode,
    bar: Option<ProgressBar>,
    label: String,
    log_every: usize,
}

impl EpochProgress {
    pub fn start(
        mode: ProgressMode,
        label: String,
        steps: usize,
        done: usize,
        log_every: usize,
    ) -> Self {
        let bar = (mode == ProgressMode::Bar).then(|| {
            let bar =
                ProgressBar::with_draw_target(Some(steps as u64), ProgressDrawTarget::stderr());
            let style =
                ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} ETA {eta}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("=> ");
            bar.set_style(style);
            bar.set_prefix(label.clone());
            bar.set_position(done as u64);
            bar.enable_steady_tick(Duration::from_millis(500));
            bar
        });
        Self {
            mode,
            bar,
            label,
            log_every: log_every.max(1),
        }
    }

    pub fn step(&self, position: usize, step: u64, meter: &EpochMeter, lr: f64) {
        match self.mode {
            ProgressMode::Bar => {
                if let Some(bar) = &self.bar {
                    bar.set_position(position as u64);
                    bar.set_message(meter.summary(lr));
                }
            }
            ProgressMode::Plain => {
                if step.checked_rem(self.log_every as u64) == Some(0) {
                    eprintln!(
                        "{} step {step} ({position}): {}",
                        self.label,
                        meter.summary(lr)
                    );
                }
            }
            ProgressMode::Quiet => {}
        }
    }

    /// The epoch's last line: `done` at its end, `stopped` (with `note` saying where) when the run stops in it.
    /// Its means cover this session's steps of the epoch.
    pub fn finish(self, meter: &EpochMeter, lr: f64, stopped: bool, note: &str) {
        match self.mode {
            ProgressMode::Bar => {
                if let Some(bar) = self.bar {
                    let ended = if stopped { "stopped " } else { "" };
                    bar.finish_with_message(format!("{} {ended}{note}", meter.summary(lr)));
                }
            }
            ProgressMode::Plain => {
                let ended = if stopped { "stopped" } else { "done" };
                eprintln!("{} {ended}: {} {note}", self.label, meter.summary(lr))
            }
            ProgressMode::Quiet => {}
        }
    }

    /// Removes the bar without a final line (on errors, so the error message is not buried).
    pub fn abandon(self) {
        if let Some(bar) = self.bar {
            bar.abandon();
        }
    }
}
