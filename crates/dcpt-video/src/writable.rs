//! Checks that an output can be written, made before hours of tracking rather than after.

use std::fs::File;
use std::path::Path;

use dcpt_io::temp_sibling;

use crate::error::{Result, VideoError};

/// Fail now when `path` cannot be written: create its folder and a temporary sibling, then remove it.
pub fn check_writable_file(path: &Path) -> Result<()> {
    if path.is_dir() {
        return Err(VideoError::NotAFile {
            path: path.to_path_buf(),
        });
    }
    let tmp = temp_sibling(path);
    if let Some(parent) = tmp.parent() {
        dcpt_io::create_dir_all(parent)
            .map_err(|e| VideoError::output("cannot create the folder for", path, e))?;
    }
    File::create(&tmp).map_err(|e| VideoError::output("cannot write", path, e))?;
    std::fs::remove_file(&tmp).map_err(|e| VideoError::output("removing", &tmp, e))?;
    Ok(())
}

/// Create `dir` if needed and check that files can be made in it.
pub fn check_writable_dir(dir: &Path) -> Result<()> {
    dcpt_io::create_dir_all(dir).map_err(|e| VideoError::output("cannot create", dir, e))?;
    check_writable_file(&dir.join("probe"))
}
