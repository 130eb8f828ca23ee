//! The one image reader of the workspace (`dcpt data check`, training, `dcpt eval`, `dcpt track`): JPEG and PNG
//! decoded strictly; and the one PNG writer (plots, rendered frames, stills), atomic so no half-written file is
//! left behind.
//!
//! A truncated JPEG decodes without an error in the `image` crate: the missing part of the scan comes out grey.
//! A tracker fed such a frame loses its target with nothing said, so the file is checked for completeness before
//! it is decoded: a JPEG must end its last scan with an end-of-image marker, a PNG must reach its `IEND` chunk.
//! Every failure names the file.

use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::error::{DataError, Result};

/// JPEG markers: start of scan and end of image.
const JPEG_SOS: [u8; 2] = [0xFF, 0xDA];
const JPEG_EOI: [u8; 2] = [0xFF, 0xD9];
const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1A, b'\n'];

fn find_last(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).rposition(|w| w == needle)
}

/// Why an encoded image is incomplete, or `None` when it is whole (or of a format not checked here).
///
/// JPEG: inside entropy-coded data 0xFF is always followed by 0x00 or a restart marker, so an end-of-image
/// marker after the last start-of-scan exists exactly when the last scan was written to its end. Searching from
/// the last scan also steps over the complete thumbnail an EXIF block may carry before the image itself.
pub fn incomplete_reason(bytes: &[u8]) -> Option<String> {
    if bytes.starts_with(&[0xFF, 0xD8]) {
        let Some(sos) = find_last(bytes, &JPEG_SOS) else {
            return Some("JPEG without image data (no start-of-scan marker)".into());
        };
        if find_last(&bytes[sos..], &JPEG_EOI).is_none() {
            return Some(format!(
                "truncated JPEG: the image data stops after {} bytes without an end-of-image marker",
                bytes.len()
            ));
        }
        None
    } else if bytes.starts_with(&PNG_SIGNATURE) {
        let idat = find_last(bytes, b"IDAT");
        let iend = find_last(bytes, b"IEND");
        match (idat, iend) {
            // The IEND chunk type is followed by its 4-byte CRC, the last bytes of a whole file.
            (Some(d), Some(e)) if e > d && e + 8 <= bytes.len() => None,
            _ => Some(format!(
                "truncated PNG: no IEND chunk after the image data ({} bytes)",
                bytes.len()
            )),
        }
    } else {
        None
    }
}

/// Decode an encoded image strictly: incomplete files and decoder errors are errors naming `path`.
pub fn decode_rgb(bytes: &[u8], path: &Path) -> Result<RgbImage> {
    let image_error = |message: String| DataError::Image {
        path: path.to_path_buf(),
        message,
    };
    if bytes.is_empty() {
        return Err(image_error("empty file".into()));
    }
    if let Some(reason) = incomplete_reason(bytes) {
        return Err(image_error(reason));
    }
    let img = image::load_from_memory(bytes).map_err(|e| image_error(e.to_string()))?;
    Ok(img.to_rgb8())
}

/// Read and decode an image file strictly (see [`decode_rgb`]).
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_rgb(&bytes, path)
}

/// The width and height an image file declares in its header, without decoding it.
pub fn image_size(path: &Path) -> Result<(u32, u32)> {
    let image_error = |message: String| DataError::Image {
        path: path.to_path_buf(),
        message,
    };
    image::ImageReader::open(path)
        .map_err(|e| DataError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?
        .into_dimensions()
        .map_err(|e| image_error(e.to_string()))
}

/// The error for a frame whose size differs from the first frame of its sequence, or `Ok` when they agree.
pub fn check_same_size(
    first: &Path,
    first_size: (u32, u32),
    frame: &Path,
    size: (u32, u32),
) -> Result<()> {
    if size == first_size {
        return Ok(());
    }
    Err(DataError::MixedFrameSizes {
        frame: frame.to_path_buf(),
        size,
        first: first.to_path_buf(),
        first_size,
    })
}

/// The one size all `frames` share (read from their headers), `None` for no frames. A tracked sequence needs one
/// size: its boxes and the tracker's state are pixel positions, which mean another place in a frame of another
/// size, so a sequence mixing sizes is refused (the first differing frame is named), never tracked or scored.
pub fn check_one_size(frames: &[PathBuf]) -> Result<Option<(u32, u32)>> {
    let Some(first) = frames.first() else {
        return Ok(None);
    };
    let first_size = image_size(first)?;
    for frame in &frames[1..] {
        check_same_size(first, first_size, frame, image_size(frame)?)?;
    }
    Ok(Some(first_size))
}

/// Encode `img` as PNG and write it atomically.
pub fn write_png(img: &RgbImage, path: &Path) -> Result<()> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(|source| DataError::Encode {
            path: path.to_path_buf(),
            source,
        })?;
    dcpt_io::write_atomic(path, bytes.get_ref()).map_err(|e| DataError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encoded(format: image::ImageFormat) -> Vec<u8> {
        let img = RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, 90])
        });
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, format).unwrap();
        out.into_inner()
    }

    #[test]
    fn whole_files_decode() {
        for format in [image::ImageFormat::Jpeg, image::ImageFormat::Png] {
            let bytes = encoded(format);
            assert_eq!(incomplete_reason(&bytes), None, "{format:?}");
            let img = decode_rgb(&bytes, Path::new("f")).unwrap();
            assert_eq!(img.dimensions(), (64, 48));
        }
    }

    #[test]
    fn truncated_files_are_errors_naming_the_file() {
        for (format, what) in [
            (image::ImageFormat::Jpeg, "truncated JPEG"),
            (image::ImageFormat::Png, "truncated PNG"),
        ] {
            let bytes = encoded(format);
            for keep in [bytes.len() - 2, bytes.len() * 2 / 3] {
                let Err(err) = decode_rgb(&bytes[..keep], Path::new("frames/0007.img")) else {
                    panic!("{format:?} cut to {keep} of {} bytes decoded", bytes.len());
                };
                let msg = err.to_string();
                assert!(
                    msg.contains("frames/0007.img") && msg.contains(what),
                    "{msg}"
                );
            }
        }
    }

    #[test]
    fn one_size_is_read_from_headers_and_a_second_size_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let frame = |name: &str, w: u32, h: u32| {
            let p = dir.path().join(name);
            write_png(&RgbImage::new(w, h), &p).unwrap();
            p
        };
        let same = [frame("1.png", 40, 30), frame("2.png", 40, 30)];
        assert_eq!(check_one_size(&same).unwrap(), Some((40, 30)));
        assert_eq!(check_one_size(&[]).unwrap(), None);
        let mixed = [same[0].clone(), same[1].clone(), frame("3.png", 30, 40)];
        let msg = check_one_size(&mixed).unwrap_err().to_string();
        assert!(
            msg.contains("3.png")
                && msg.contains("30x40")
                && msg.contains("1.png")
                && msg.contains("40x30"),
            "{msg}"
        );
    }

    #[test]
    fn garbage_and_empty_files_are_errors() {
        let msg = decode_rgb(b"not an image", Path::new("x.jpg"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("x.jpg"), "{msg}");
        assert!(decode_rgb(b"", Path::new("e.png"))
            .unwrap_err()
            .to_string()
            .contains("empty"));
    }
}
