//! The workspace's directory listings of frames and sequences: one directory read per folder, frames in the order
//! they were taken, and names that cannot be a sequence's name set apart instead of dropped.
//!
//! Frame order is natural: runs of digits compare by their value, so `frame_2.png` precedes `frame_10.png` (what
//! `ffmpeg -i v.mp4 frame_%d.png` writes) and `img9.jpg` precedes `img10.jpg`. Zero-padded names of one width keep
//! exactly the order of their bytes. Frame files may have any name the file system allows (a path is an
//! `OsStr`); a sequence is named by a `String` (result files, tables, JSON), so a sequence folder or annotation
//! file whose name is not UTF-8 is returned apart, for the caller to count and report.

use std::cmp::Ordering;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// Natural order of two file names: runs of ASCII digits compare by value (leading zeros aside), every other
/// byte by its value; names equal that way (`01` and `1`) fall back to their bytes, so the order is total.
pub fn natural_cmp(a: &OsStr, b: &OsStr) -> Ordering {
    let (a, b) = (a.as_encoded_bytes(), b.as_encoded_bytes());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        if a[i].is_ascii_digit() && b[j].is_ascii_digit() {
            let (start_a, start_b) = (i, j);
            while i < a.len() && a[i].is_ascii_digit() {
                i += 1;
            }
            while j < b.len() && b[j].is_ascii_digit() {
                j += 1;
            }
            let value_a = trim_zeros(&a[start_a..i]);
            let value_b = trim_zeros(&b[start_b..j]);
            let by_value = value_a
                .len()
                .cmp(&value_b.len())
                .then_with(|| value_a.cmp(value_b));
            if by_value != Ordering::Equal {
                return by_value;
            }
        } else {
            match a[i].cmp(&b[j]) {
                Ordering::Equal => {
                    i += 1;
                    j += 1;
                }
                other => return other,
            }
        }
    }
    (a.len() - i).cmp(&(b.len() - j)).then_with(|| a.cmp(b))
}

fn trim_zeros(digits: &[u8]) -> &[u8] {
    let first = digits
        .iter()
        .position(|&d| d != b'0')
        .unwrap_or(digits.len());
    &digits[first..]
}

/// Sort paths by the natural order of their file names ([`natural_cmp`]).
pub fn sort_natural(paths: &mut [PathBuf]) {
    paths.sort_by(|a, b| {
        natural_cmp(
            a.file_name().unwrap_or_default(),
            b.file_name().unwrap_or_default(),
        )
    });
}

/// The entries of `dir` that `keep` accepts, sorted by the bytes of their names. Errors name the folder.
pub fn entries(dir: &Path, keep: impl Fn(&Path) -> bool) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let path = entry.map_err(|e| DataError::io(dir, e))?.path();
        if keep(&path) {
            out.push(path);
        }
    }
    out.sort();
    Ok(out)
}

/// JPEG and PNG files, by extension (any case), that are not hidden: macOS writes a `._name.jpg` companion (its
/// AppleDouble metadata, not an image) beside every file it copies to an exFAT, FAT or network drive.
pub fn is_image(p: &Path) -> bool {
    let hidden = p
        .file_name()
        .is_some_and(|n| n.as_encoded_bytes().starts_with(b"."));
    !hidden
        && matches!(
            p.extension()
                .and_then(|e| e.to_str())
                .map(|e| e.to_ascii_lowercase())
                .as_deref(),
            Some("jpg" | "jpeg" | "png")
        )
}

/// The JPEG/PNG files of a folder ([`is_image`]) in frame order ([`natural_cmp`] of their names), whatever their names'
/// encoding.
pub fn list_frames(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut frames = entries(dir, |p| p.is_file() && is_image(p))?;
    sort_natural(&mut frames);
    Ok(frames)
}

/// Listed entries split by whether the name they are known by is UTF-8.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Named {
    /// `(name, path)` in the order given.
    pub named: Vec<(String, PathBuf)>,
    /// Entries whose name is not UTF-8: they cannot name a sequence, so they are left out, for the caller to
    /// report.
    pub not_utf8: Vec<PathBuf>,
}

/// Split `paths` by the name `name_of` gives each (the file name, or the stem of an annotation file).
pub fn split_by_name(
    paths: impl IntoIterator<Item = PathBuf>,
    name_of: impl Fn(&Path) -> Option<&OsStr>,
) -> Named {
    let mut out = Named::default();
    for path in paths {
        match name_of(&path).map(OsStr::to_str) {
            Some(Some(name)) => out.named.push((name.to_string(), path)),
            _ => out.not_utf8.push(path),
        }
    }
    out
}

/// A file's name for a message (lossy where it is not UTF-8), or the whole path where it has none.
pub(crate) fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

/// Sub-folders of `dir`, sorted by the bytes of their names.
pub fn sub_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    entries(dir, Path::is_dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sorted(names: &[&str]) -> Vec<String> {
        let mut paths: Vec<PathBuf> = names.iter().map(PathBuf::from).collect();
        sort_natural(&mut paths);
        paths
            .iter()
            .map(|p| p.to_string_lossy().into_owned())
            .collect()
    }

    #[test]
    fn unpadded_numbers_sort_by_value() {
        let names: Vec<String> = (1..=12).rev().map(|i| format!("frame_{i}.png")).collect();
        let refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let want: Vec<String> = (1..=12).map(|i| format!("frame_{i}.png")).collect();
        assert_eq!(sorted(&refs), want);
        assert_eq!(
            sorted(&[
                "img20.jpg",
                "img2.jpg",
                "img10.jpg",
                "img1.jpg",
                "img11.jpg"
            ]),
            [
                "img1.jpg",
                "img2.jpg",
                "img10.jpg",
                "img11.jpg",
                "img20.jpg"
            ]
        );
        assert_eq!(
            sorted(&["10.jpg", "2.jpg", "1.jpg", "3.png"]),
            ["1.jpg", "2.jpg", "3.png", "10.jpg"]
        );
    }

    #[test]
    fn zero_padded_names_keep_their_byte_order() {
        // GOT-10k/LaSOT, UAVDark135/NAT2021, OTB and name-prefixed widths, one width a folder, shuffled: the
        // natural order is exactly the order of the names' bytes, as before.
        let widths: [fn(u32) -> String; 4] = [
            |i| format!("{i:08}.jpg"),
            |i| format!("{i:05}.jpg"),
            |i| format!("{i:04}.png"),
            |i| format!("img{i:06}.jpg"),
        ];
        for name in widths {
            let mut names: Vec<String> = (1..=1200).map(name).collect();
            let mut want = names.clone();
            want.sort();
            names.reverse();
            names.swap(3, 700);
            let refs: Vec<&str> = names.iter().map(String::as_str).collect();
            assert_eq!(sorted(&refs), want);
        }
    }

    #[test]
    fn equal_values_fall_back_to_bytes() {
        assert_eq!(natural_cmp("01".as_ref(), "1".as_ref()), Ordering::Less);
        assert_eq!(natural_cmp("a".as_ref(), "a1".as_ref()), Ordering::Less);
        assert_eq!(natural_cmp("a1b".as_ref(), "a1b".as_ref()), Ordering::Equal);
        assert_eq!(
            natural_cmp(
                "x99999999999999999999999".as_ref(),
                "x100000000000000000000000".as_ref()
            ),
            Ordering::Less
        );
    }

    #[cfg(unix)]
    #[test]
    fn names_that_are_not_utf8_are_listed_in_order_or_set_apart() {
        use std::os::unix::ffi::OsStrExt;
        let dir = tempfile::tempdir().unwrap();
        let odd = |stem: &[u8]| {
            let mut name = stem.to_vec();
            name.extend_from_slice(b".png");
            dir.path().join(OsStr::from_bytes(&name))
        };
        // Frames: a name that is not UTF-8 is still a frame, in its natural place.
        for p in [
            odd(b"f\xff_10"),
            odd(b"f\xff_9"),
            dir.path().join("notes.txt"),
        ] {
            std::fs::write(&p, b"x").unwrap();
        }
        let frames = list_frames(dir.path()).unwrap();
        assert_eq!(frames, [odd(b"f\xff_9"), odd(b"f\xff_10")]);

        // Sequences: set apart, not dropped.
        let seqs = dir.path().join("seqs");
        std::fs::create_dir_all(seqs.join("good")).unwrap();
        std::fs::create_dir_all(seqs.join(OsStr::from_bytes(b"bad\xfe"))).unwrap();
        let named = split_by_name(sub_dirs(&seqs).unwrap(), Path::file_name);
        assert_eq!(named.named, [("good".to_string(), seqs.join("good"))]);
        assert_eq!(named.not_utf8, [seqs.join(OsStr::from_bytes(b"bad\xfe"))]);
    }
}
