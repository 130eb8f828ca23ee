//! The one image reader of the workspace (`dcpt data check`, training, `dcpt eval`, `dcpt track`): JPEG and PNG
//! decoded strictly; and the one PNG writer (plots, rendered frames, stills), atomic so no half-written file is
//! left behind.
//!
//! A truncated JPEG decodes without an error in the `image` crate: the missing part of the scan comes out grey.
//! A tracker fed such a frame loses its target with nothing said, so the file is checked for completeness before
//! it is decoded: a JPEG must end its last scan with an end-of-image marker, a PNG must reach its `IEND` chunk.
//! Every failure names the file.
//!
//! A JPEG's EXIF orientation tag is applied, as OpenCV's `imread` applies it (pytracking and the authors' code
//! read frames with it): a camera or phone still stored sideways is tracked, scored and drawn upright, in the
//! frame its annotator saw. [`image_size`] reports the size after it.

use std::io::{BufRead, Seek};
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageDecoder, ImageReader, RgbImage};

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
    let reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| image_error(e.to_string()))?;
    decode_oriented(reader)
        .map(|img| img.to_rgb8())
        .map_err(|e| image_error(describe(e)))
}

/// Decode an image of a known format with its EXIF orientation applied (the reader of [`decode_rgb`], for
/// streams whose format is known from their bytes); the decoder's message on failure.
pub fn decode_rgb_as(
    bytes: &[u8],
    format: image::ImageFormat,
) -> std::result::Result<RgbImage, String> {
    decode_oriented(ImageReader::with_format(
        std::io::Cursor::new(bytes),
        format,
    ))
    .map(|img| img.to_rgb8())
    .map_err(describe)
}

fn decode_oriented<R: BufRead + Seek>(reader: ImageReader<R>) -> image::ImageResult<DynamicImage> {
    let mut decoder = reader.into_decoder()?;
    let orientation = decoder.orientation()?;
    let mut img = DynamicImage::from_decoder(decoder)?;
    img.apply_orientation(orientation);
    Ok(img)
}

/// The decoder's message, with its memory limit said as what it is (not this machine's memory).
fn describe(e: image::ImageError) -> String {
    match e {
        image::ImageError::Limits(l) => format!(
            "{l}: decoding it would take more than the image decoder's limit of 512 MiB (the `image` crate's \
             default, against decompression bombs); a frame this large is far beyond what the tracker needs, \
             so scale it down"
        ),
        e => e.to_string(),
    }
}

/// Whether an orientation turns the picture by 90° (so width and height trade places).
fn turns_sideways(o: image::metadata::Orientation) -> bool {
    use image::metadata::Orientation::*;
    matches!(o, Rotate90 | Rotate270 | Rotate90FlipH | Rotate270FlipH)
}

/// Read and decode an image file strictly (see [`decode_rgb`]).
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_rgb(&bytes, path)
}

/// The width and height of an image file as [`read_rgb`] gives it (its EXIF orientation applied), from its
/// header, without decoding it.
pub fn image_size(path: &Path) -> Result<(u32, u32)> {
    let image_error = |message: String| DataError::Image {
        path: path.to_path_buf(),
        message,
    };
    if std::fs::metadata(path).is_ok_and(|m| m.len() == 0) {
        return Err(image_error("empty file".into()));
    }
    let reader = ImageReader::open(path)
        .map_err(|e| DataError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?;
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| image_error(describe(e)))?;
    let (w, h) = decoder.dimensions();
    let orientation = decoder
        .orientation()
        .map_err(|e| image_error(describe(e)))?;
    Ok(if turns_sideways(orientation) {
        (h, w)
    } else {
        (w, h)
    })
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

    /// `jpeg` with an EXIF block whose orientation tag is `orientation`, put where cameras put it (after SOI).
    fn with_exif_orientation(jpeg: &[u8], orientation: u8) -> Vec<u8> {
        let mut exif = b"Exif\0\0II*\0\x08\0\0\0".to_vec();
        exif.extend([1, 0]); // one IFD entry: Orientation (0x0112), SHORT, 1 value
        exif.extend([0x12, 0x01, 3, 0, 1, 0, 0, 0, orientation, 0, 0, 0]);
        exif.extend([0, 0, 0, 0]); // no next IFD
        let mut out = jpeg[..2].to_vec();
        out.extend([0xFF, 0xE1]);
        out.extend(((exif.len() + 2) as u16).to_be_bytes());
        out.extend(exif);
        out.extend(&jpeg[2..]);
        out
    }

    #[test]
    fn the_exif_orientation_is_applied_as_opencv_applies_it() {
        let jpeg = encoded(image::ImageFormat::Jpeg);
        let stored = decode_rgb(&jpeg, Path::new("f.jpg")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        // EXIF 6: the stored picture is turned 90° clockwise for display; 3: by 180°; 8: 90° counter-clockwise;
        // 1: as stored.
        let upright: [(u8, RgbImage); 4] = [
            (1, stored.clone()),
            (3, image::imageops::rotate180(&stored)),
            (6, image::imageops::rotate90(&stored)),
            (8, image::imageops::rotate270(&stored)),
        ];
        for (orientation, want) in upright {
            let bytes = with_exif_orientation(&jpeg, orientation);
            let got = decode_rgb(&bytes, Path::new("f.jpg")).unwrap();
            assert!(got == want, "orientation {orientation}");
            let path = dir.path().join(format!("{orientation}.jpg"));
            std::fs::write(&path, &bytes).unwrap();
            assert_eq!(
                image_size(&path).unwrap(),
                want.dimensions(),
                "{orientation}"
            );
            assert!(read_rgb(&path).unwrap() == want);
            assert!(decode_rgb_as(&bytes, image::ImageFormat::Jpeg).unwrap() == want);
        }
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
