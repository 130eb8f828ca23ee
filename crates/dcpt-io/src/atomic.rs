//! Atomic file writes: a temporary sibling file, flushed to disk, then renamed over the
//! target, so a reader (or a resumed run after a crash) sees either the old file or the whole new one.

use std::io::Write;
use std::path::{Path, PathBuf};

fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// A hidden sibling name unique to this process, so concurrent writers in one directory never share a temp file.
pub fn temp_sibling(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    parent_dir(path).join(format!(".{name}.{}.tmp", std::process::id()))
}

/// Remove the temporary siblings of `path` (see [`temp_sibling`]: files, or folders being filled before they
/// are renamed into place) left by processes that no longer run (a `kill -9`, a power cut), so a later write to
/// the same name cleans up after them. A file whose process still
/// runs is left alone, and so is every file where liveness cannot be told (no `/proc`: not Linux). Returns how
/// many were removed.
pub fn remove_stale_temp_siblings(path: &Path) -> usize {
    let Some(name) = path.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return 0;
    };
    let proc = Path::new("/proc/self");
    if !proc.exists() {
        return 0;
    }
    let prefix = format!(".{name}.");
    let Ok(entries) = std::fs::read_dir(parent_dir(path)) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let file = entry.file_name();
        let Some(pid) = file
            .to_str()
            .and_then(|f| f.strip_prefix(&prefix))
            .and_then(|f| f.strip_suffix(".tmp"))
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        let alive = pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists();
        if alive {
            continue;
        }
        let path = entry.path();
        let gone = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        removed += usize::from(gone.is_ok());
    }
    removed
}

/// Creates `dir` and its parents, as `std::fs::create_dir_all`. Where a file stands in the way the OS says only
/// "File exists"; the error then names that file, since the path a caller reports is the one beneath it.
pub fn create_dir_all(dir: impl AsRef<Path>) -> std::io::Result<()> {
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir).map_err(|e| match dir.ancestors().find(|a| a.is_file()) {
        Some(file) => std::io::Error::new(
            std::io::ErrorKind::NotADirectory,
            format!("{} is a file, not a folder", file.display()),
        ),
        None => e,
    })
}

/// Writes `bytes` to `path` atomically, creating the parent directory. On failure the temporary file is
/// removed and the target is untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    create_dir_all(parent_dir(path))?;
    let tmp = temp_sibling(path);
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/a.txt");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(
            std::fs::read_dir(dir.path().join("sub")).unwrap().count(),
            1
        );
    }

    #[test]
    fn stale_temp_files_of_dead_processes_are_removed() {
        if !Path::new("/proc/self").exists() {
            eprintln!("skipped: no /proc to tell which processes run");
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("render.mp4");
        // A pid above the kernel's limit (2^22) never runs.
        let dead = dir.path().join(".render.mp4.4999999.tmp");
        let mine = temp_sibling(&p);
        let other = dir.path().join(".other.mp4.4999999.tmp");
        for f in [&dead, &mine, &other] {
            std::fs::write(f, b"half").unwrap();
        }
        assert_eq!(remove_stale_temp_siblings(&p), 1);
        assert!(!dead.exists() && mine.exists() && other.exists());
        // A folder being filled before its rename (a generated dataset), of a dead process and of this one.
        let data = dir.path().join("day");
        let dead_dir = dir.path().join(".day.4999999.tmp");
        let mine_dir = temp_sibling(&data);
        for d in [&dead_dir, &mine_dir] {
            std::fs::create_dir_all(d.join("train")).unwrap();
            std::fs::write(d.join("train/list.txt"), b"half").unwrap();
        }
        assert_eq!(remove_stale_temp_siblings(&data), 1);
        assert!(!dead_dir.exists() && mine_dir.exists());
    }

    #[test]
    fn a_file_where_a_folder_should_be_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("plots");
        std::fs::write(&file, b"x").unwrap();
        let err = write_atomic(&file.join("sub/success.png"), b"png").unwrap_err();
        assert_eq!(err.kind(), std::io::ErrorKind::NotADirectory);
        assert_eq!(
            err.to_string(),
            format!("{} is a file, not a folder", file.display())
        );
    }

    #[test]
    fn failure_leaves_the_target_alone() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_atomic(&p, b"keep").unwrap();
        // A directory where the temp file should go makes the write fail.
        std::fs::create_dir(temp_sibling(&p)).unwrap();
        assert!(write_atomic(&p, b"lost").is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"keep");
    }
}
