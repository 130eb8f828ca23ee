//! Per-frame box files, the text form of annotations and tracker results: one `x,y,w,h` row per frame, fields
//! split on commas, semicolons, tabs or spaces. Both the benchmark reader and the training loaders parse rows here,
//! so a file reads the same everywhere.

use std::path::Path;

use crate::bbox::BoxXywh;
use crate::error::{DataError, Result};

/// The whole of a text file, the error naming it, without the byte-order mark an editor on Windows may put
/// first (it would make the first row's first number unreadable), and with the lone carriage returns that end
/// lines in classic Mac OS files (and some spreadsheet exports) made line ends (`str::lines` splits only at
/// `\n`, so such a file read as one long line).
pub(crate) fn read_text(path: &Path) -> Result<String> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let text = match without_bom(&text) {
        rest if rest.len() < text.len() => rest.to_string(),
        _ => text,
    };
    Ok(with_lone_cr_as_line_ends(text))
}

/// `text` with each `\r` not followed by `\n` replaced by `\n` (Windows' `\r\n` is left to `str::lines`).
fn with_lone_cr_as_line_ends(text: String) -> String {
    if !text.contains('\r') {
        return text;
    }
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '\r' && chars.peek() != Some(&'\n') {
            out.push('\n');
        } else {
            out.push(c);
        }
    }
    out
}

/// `text` after a leading byte-order mark, if any.
fn without_bom(text: &str) -> &str {
    text.strip_prefix('\u{feff}').unwrap_or(text)
}

/// Splits one annotation row on commas, semicolons, tabs or spaces (any mix).
pub(crate) fn fields(line: &str) -> impl Iterator<Item = &str> {
    line.split(|c: char| c == ',' || c == ';' || c.is_whitespace())
        .filter(|s| !s.is_empty())
}

/// One `x,y,w,h` row (the one box parser of the workspace: annotations and tracker results); `nan` reads as NaN.
/// `Err` carries what is wrong with it.
pub fn parse_box(line: &str) -> std::result::Result<BoxXywh, String> {
    let vals: Vec<&str> = fields(line).collect();
    if vals.len() != 4 {
        return Err(format!(
            "expected 4 numbers x,y,w,h, found {:?}",
            line.trim()
        ));
    }
    let mut b = [0.0; 4];
    for (k, v) in vals.iter().enumerate() {
        b[k] = v
            .parse::<f64>()
            .map_err(|_| format!("{v:?} is not a number in {:?}", line.trim()))?;
    }
    Ok(b)
}

/// Parses a whole box file strictly: every non-blank line must be a row (error with file and line otherwise);
/// NaN rows are kept as NaN. An empty file is an error. `path` only names the file in errors.
pub fn parse_box_rows(text: &str, path: &Path) -> Result<Vec<BoxXywh>> {
    let text = without_bom(text);
    let mut boxes = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        boxes.push(parse_box(line).map_err(|m| DataError::parse(path, i + 1, m))?);
    }
    if boxes.is_empty() {
        return Err(DataError::format(path, "no boxes in file (empty)"));
    }
    Ok(boxes)
}

/// [`parse_box_rows`] on a file.
pub fn read_box_rows(path: &Path) -> Result<Vec<BoxXywh>> {
    parse_box_rows(&read_text(path)?, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_box_accepts_separators_and_rejects_garbage() {
        assert_eq!(parse_box("1,2,3,4").unwrap(), [1.0, 2.0, 3.0, 4.0]);
        assert_eq!(parse_box("1\t2 3  4.5").unwrap(), [1.0, 2.0, 3.0, 4.5]);
        assert!(parse_box("1,2,3").is_err());
        assert!(parse_box("1,2,x,4").is_err());
        assert!(parse_box("NaN,NaN,NaN,NaN").unwrap()[0].is_nan());
    }

    #[test]
    fn unix_windows_and_classic_mac_line_ends_read_the_same() {
        let dir = tempfile::tempdir().unwrap();
        for (name, text) in [
            ("unix", "1,2,3,4\n5,6,7,8\n"),
            ("windows", "\u{feff}1,2,3,4\r\n5,6,7,8\r\n"),
            ("mac", "1,2,3,4\r5,6,7,8\r"),
            ("mixed", "1,2,3,4\r\n5,6,7,8\r"),
        ] {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            let text = read_text(&p).unwrap();
            let rows: Vec<&str> = text.lines().collect();
            assert_eq!(rows, ["1,2,3,4", "5,6,7,8"], "{name}");
        }
    }
}
