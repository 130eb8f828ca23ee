//! Box text files (annotations and tracker results) and per-frame time files, read with line-precise errors and
//! written atomically so that an interrupted run never leaves a half-written result behind.

use std::path::{Path, PathBuf};

use crate::error::{EvalError, Result};
use crate::measures::BoxXywh;

/// Parse `x,y,w,h` rows separated by commas, semicolons, tabs or spaces (any mix); blank lines are skipped, `nan`
/// is read as NaN, an empty file is an error. The one box parser ([`dcpt_data::box_rows::parse_box_rows`]);
/// `path` is only used in error messages.
pub fn parse_boxes(text: &str, path: &Path) -> Result<Vec<BoxXywh>> {
    Ok(dcpt_data::box_rows::parse_box_rows(text, path)?)
}

/// Read a box file; an empty file (no rows) is an error.
pub fn read_boxes(path: &Path) -> Result<Vec<BoxXywh>> {
    Ok(dcpt_data::box_rows::read_box_rows(path)?)
}

/// Read a per-frame time file (one number of seconds a line).
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    let mut times = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let t = line
            .parse::<f64>()
            .ok()
            .filter(|t| t.is_finite() && *t >= 0.0)
            .ok_or_else(|| EvalError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                message: format!("expected a time in seconds (≥ 0), found {line:?}"),
            })?;
        times.push(t);
    }
    Ok(times)
}

/// Sequences whose result files would share a name: `X_time.txt` is sequence `X`'s times and sequence
/// `X_time`'s boxes. Such a benchmark is refused before anything is tracked or scored.
pub fn check_result_names<'a>(names: impl IntoIterator<Item = &'a str>) -> Result<()> {
    let names: std::collections::BTreeSet<&str> = names.into_iter().collect();
    for name in &names {
        if let Some(base) = name.strip_suffix("_time") {
            if names.contains(base) {
                return Err(EvalError::Invalid(format!(
                    "sequences {base:?} and {name:?} would both write {name}.txt (the first's times, the \
                     second's boxes): rename one, or leave one out with --sequences"
                )));
            }
        }
    }
    Ok(())
}

/// Write `contents` to `path` atomically (the one implementation: [`dcpt_io::write_atomic`]), so readers
/// see either the old file or the whole new one.
pub fn write_atomic(path: &Path, contents: &[u8]) -> Result<()> {
    dcpt_io::write_atomic(path, contents).map_err(|e| EvalError::io(path, e))
}

/// Format boxes as `x,y,w,h` lines. Values keep the tracker's f32 precision (shortest round-trip form); pytracking
/// truncates to integers, which is why scores of its files can differ from ours in the last decimals.
pub fn format_boxes(boxes: &[BoxXywh]) -> String {
    let mut s = String::with_capacity(boxes.len() * 32);
    for b in boxes {
        s.push_str(&format!(
            "{},{},{},{}\n",
            b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32
        ));
    }
    s
}

pub fn format_times(times: &[f64]) -> String {
    let mut s = String::with_capacity(times.len() * 12);
    for t in times {
        s.push_str(&format!("{t:.6}\n"));
    }
    s
}

/// The result folder of one tracker: `<dir>/<seq>.txt` and `<dir>/<seq>_time.txt`.
#[derive(Debug, Clone)]
pub struct ResultDir {
    pub dir: PathBuf,
}

impl ResultDir {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    /// The tracker's name: the folder's last component.
    pub fn name(&self) -> String {
        self.dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| self.dir.display().to_string())
    }

    pub fn boxes_path(&self, seq: &str) -> PathBuf {
        self.dir.join(format!("{seq}.txt"))
    }

    pub fn times_path(&self, seq: &str) -> PathBuf {
        self.dir.join(format!("{seq}_time.txt"))
    }

    /// The names (in the folder) of the files [`Self::write_sequence`] writes for `seq`.
    pub fn sequence_files(&self, seq: &str) -> Vec<String> {
        [self.boxes_path(seq), self.times_path(seq)]
            .iter()
            .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect()
    }

    /// A sequence is done when its boxes file exists: it is written last and atomically, so its presence means
    /// the run of that sequence finished.
    pub fn is_done(&self, seq: &str) -> bool {
        self.boxes_path(seq).is_file()
    }

    /// Write one sequence's results: the time file first, then the boxes file (the completion marker).
    pub fn write_sequence(&self, seq: &str, boxes: &[BoxXywh], times: &[f64]) -> Result<()> {
        write_atomic(&self.times_path(seq), format_times(times).as_bytes())?;
        write_atomic(&self.boxes_path(seq), format_boxes(boxes).as_bytes())
    }

    pub fn read_boxes(&self, seq: &str) -> Result<Vec<BoxXywh>> {
        read_boxes(&self.boxes_path(seq))
    }

    /// Per-frame times, or `None` when the tracker's folder has no time file for the sequence (downloaded
    /// results often come without).
    pub fn read_times(&self, seq: &str) -> Result<Option<Vec<f64>>> {
        let p = self.times_path(seq);
        if p.is_file() {
            read_times(&p).map(Some)
        } else {
            Ok(None)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::check_result_names;

    #[test]
    fn a_sequence_named_after_another_ones_time_file_is_refused() {
        assert!(check_result_names(["a", "b_time", "time"]).is_ok());
        let msg = check_result_names(["a_time", "b", "a"])
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("\"a\" and \"a_time\" would both write a_time.txt"),
            "{msg}"
        );
    }
}
