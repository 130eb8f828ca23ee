//! Where the tests find the reference vectors made with the authors' PyTorch code (`docs/SPEC.md`, "Reference
//! vectors").
//!
//! The vectors are not part of the repository. Tests look in `DCPT_REFERENCE_DIR` when it is set (a relative
//! path is taken from the repository root), else in `../shared/reference` beside the repository. When the folder
//! or a file in it is missing, a test that needs it reports that it was skipped and why, and passes: a user's
//! clone has no `shared/`. With `DCPT_REQUIRE_REFERENCE=1` (set by `.ci/run`) a missing reference is a failure
//! instead, so CI cannot pass by skipping.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Environment variable naming the reference folder.
pub const REFERENCE_DIR_VAR: &str = "DCPT_REFERENCE_DIR";
/// Environment variable that turns a missing reference into a test failure.
pub const REQUIRE_REFERENCE_VAR: &str = "DCPT_REQUIRE_REFERENCE";

/// The repository root (this crate lives in `crates/dcpt-model`).
fn repository_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The folder the reference vectors are looked for in, whether or not it exists.
pub fn reference_dir() -> PathBuf {
    match std::env::var_os(REFERENCE_DIR_VAR) {
        Some(dir) if !dir.is_empty() => {
            let dir = PathBuf::from(dir);
            if dir.is_absolute() {
                dir
            } else {
                repository_root().join(dir)
            }
        }
        _ => repository_root().join("../shared/reference"),
    }
}

/// Whether a missing reference must fail the test (`DCPT_REQUIRE_REFERENCE` set to anything but `0` or empty).
pub fn reference_required() -> bool {
    std::env::var(REQUIRE_REFERENCE_VAR).is_ok_and(|v| !v.is_empty() && v != "0")
}

/// Why a reference file cannot be used, or `None` when `path` exists.
fn missing_reason(path: &Path) -> Option<String> {
    if path.exists() {
        return None;
    }
    let dir = reference_dir();
    Some(if dir.is_dir() {
        format!("{} is missing from {}", path.display(), dir.display())
    } else {
        format!(
            "no reference folder at {} (set {REFERENCE_DIR_VAR} to the folder holding the reference vectors)",
            dir.display()
        )
    })
}

/// The path of reference file `name` (relative to the reference folder; `""` for the folder itself) for test
/// `test`, or `None` after telling the user that the test was skipped and why. Panics (fails the test) instead of
/// skipping when [`reference_required`].
///
/// The message goes straight to the process's stderr, not through `eprintln!`, so the test harness shows it
/// even for a passing test.
pub fn reference_file_for_test(test: &str, name: &str) -> Option<PathBuf> {
    let path = if name.is_empty() {
        reference_dir()
    } else {
        reference_dir().join(name)
    };
    let Some(reason) = missing_reason(&path) else {
        return Some(path);
    };
    if reference_required() {
        panic!("{test}: reference vectors required ({REQUIRE_REFERENCE_VAR} is set) but {reason}");
    }
    let _ = writeln!(
        std::io::stderr(),
        "skipped {test}: {reason} (set {REQUIRE_REFERENCE_VAR}=1 to make this a failure)"
    );
    None
}

/// `let Some(path) = reference_or_skip!("file.safetensors") else { return };` in a test: the reference file's
/// path, or an early return after reporting the skip (see [`reference_file_for_test`]).
#[macro_export]
macro_rules! reference_or_skip {
    ($name:expr) => {
        $crate::reference::reference_file_for_test(
            concat!(module_path!(), " (", file!(), ":", line!(), ")"),
            $name,
        )
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_present_reference_is_returned_and_a_missing_one_skipped() {
        // The crate's own folder stands in for a present reference folder.
        std::env::set_var(REFERENCE_DIR_VAR, env!("CARGO_MANIFEST_DIR"));
        let found = reference_file_for_test("t", "Cargo.toml");
        assert_eq!(
            found,
            Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml"))
        );
        if !reference_required() {
            assert_eq!(reference_file_for_test("t", "no-such-file.bin"), None);
        }
        std::env::remove_var(REFERENCE_DIR_VAR);
    }

    #[test]
    fn missing_file_is_reported_with_the_folder() {
        let path = reference_dir().join("no-such-reference-file.bin");
        let reason = missing_reason(&path).unwrap();
        assert!(
            reason.contains("no-such-reference-file.bin") || reason.contains(REFERENCE_DIR_VAR)
        );
        assert!(missing_reason(Path::new(env!("CARGO_MANIFEST_DIR"))).is_none());
    }
}
