//! Ctrl-C for training runs: the first press asks the trainer to checkpoint and stop after the current step;
//! a second press ends the process at once (the last checkpoint stays valid: checkpoints are atomic).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use crate::error::{Result, TrainError};

static STOP_FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// Installs the process-wide handler (once; later calls, e.g. a second training run in the same process, get
/// the same flag, cleared) and returns the flag to give to [`crate::Trainer::set_stop_flag`].
pub fn install_stop_handler() -> Result<Arc<AtomicBool>> {
    if let Some(flag) = STOP_FLAG.get() {
        flag.store(false, Ordering::SeqCst);
        return Ok(flag.clone());
    }
    let flag = Arc::new(AtomicBool::new(false));
    let seen = flag.clone();
    ctrlc::set_handler(move || {
        if seen.swap(true, Ordering::SeqCst) {
            eprintln!("\ninterrupted again: exiting without a new checkpoint (the last one is intact)");
            std::process::exit(130);
        }
        eprintln!("\ninterrupt: finishing the current step, writing a checkpoint, then stopping (Ctrl-C again to abort)");
    })
    .map_err(|e| TrainError::Usage(format!("cannot install the Ctrl-C handler: {e}")))?;
    Ok(STOP_FLAG.get_or_init(|| flag).clone())
}

/// Whether Ctrl-C was pressed since the handler was (re)installed.
pub fn stop_requested() -> bool {
    STOP_FLAG.get().is_some_and(|f| f.load(Ordering::SeqCst))
}
