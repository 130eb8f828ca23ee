//! A folder's lock, so that two processes never write one run or results folder at once.
//!
//! The lock is an exclusive `flock` on a file in the folder, held while the [`DirLock`] lives. The kernel drops
//! it when the process ends in any way (kill -9 included), so a lock file left by a dead process never blocks:
//! the next process takes it over. The holder writes its pid into the file, so that the refusal of a second
//! process can say who holds the folder.

use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// Why a folder's lock could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// Another live process holds the lock (`pid` as it wrote it in the lock file, when it could be read).
    #[error("{} is held by process {}", lock.display(), pid.map_or_else(|| "(pid unknown)".to_string(), |p| p.to_string()))]
    Held { lock: PathBuf, pid: Option<u32> },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// An exclusive lock on a folder, held until dropped (or the process ends).
#[derive(Debug)]
pub struct DirLock {
    path: PathBuf,
    _file: std::fs::File,
}

impl DirLock {
    /// Takes the lock `dir/file_name` (creating the file; `dir` must exist) without waiting: another live
    /// holder is [`LockError::Held`]. The file is left in place on release; its content is the last holder's pid.
    pub fn acquire(dir: &Path, file_name: &str) -> Result<Self, LockError> {
        let path = dir.join(file_name);
        let io = |source| LockError::Io {
            path: path.clone(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .map_err(io)?;
        #[cfg(unix)]
        {
            use std::os::unix::io::AsRawFd;
            // SAFETY: flock on a descriptor this function owns; no memory is shared with the call.
            let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
            if rc != 0 {
                let err = std::io::Error::last_os_error();
                if err.kind() != std::io::ErrorKind::WouldBlock {
                    return Err(io(err));
                }
                let mut text = String::new();
                let pid = file
                    .read_to_string(&mut text)
                    .ok()
                    .and_then(|_| text.trim().parse().ok());
                return Err(LockError::Held { lock: path, pid });
            }
        }
        // Ours now: record who holds it (what a stale holder wrote is replaced).
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        writeln!(file, "{}", std::process::id()).map_err(io)?;
        file.flush().map_err(io)?;
        Ok(Self { path, _file: file })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid() {
        let dir = tempfile::tempdir().unwrap();
        let first = DirLock::acquire(dir.path(), "lock").unwrap();
        // flock is per open file, so a second open in this process conflicts like another process would.
        match DirLock::acquire(dir.path(), "lock") {
            Err(LockError::Held { lock, pid }) => {
                assert_eq!(lock, dir.path().join("lock"));
                assert_eq!(pid, Some(std::process::id()));
            }
            other => panic!("expected Held, got {other:?}"),
        }
        let msg = DirLock::acquire(dir.path(), "lock")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("lock") && msg.contains(&std::process::id().to_string()),
            "{msg}"
        );
        drop(first);
        DirLock::acquire(dir.path(), "lock").expect("released on drop");
    }

    #[test]
    fn a_lock_file_left_by_a_dead_process_does_not_block() {
        let dir = tempfile::tempdir().unwrap();
        // What a killed holder leaves: the file with its pid, no flock.
        std::fs::write(dir.path().join("lock"), "4194303999\n").unwrap();
        let lock = DirLock::acquire(dir.path(), "lock").expect("stale lock taken over");
        assert_eq!(
            std::fs::read_to_string(lock.path()).unwrap().trim(),
            std::process::id().to_string()
        );
    }
}
