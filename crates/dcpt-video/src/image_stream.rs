//! A stream of concatenated JPEG or PNG images (what `ffmpeg -f image2pipe`, `gst-launch ... ! multifilesink` or a
//! camera tool writes to a pipe), split at image boundaries by reading each format's own structure: JPEG marker
//! segments and entropy-coded data up to the end-of-image marker, PNG chunks up to `IEND`. An image is returned
//! as soon as its last byte has arrived, so a live stream is tracked frame by frame.

use std::io::{BufRead, ErrorKind};

use image::RgbImage;

use crate::error::{Result, VideoError};

/// The two image formats a stream may carry (mixed freely).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamFormat {
    Jpeg,
    Png,
}

/// One image of a stream, still encoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodedImage {
    pub format: StreamFormat,
    pub bytes: Vec<u8>,
    /// Byte offset of its first byte in the stream.
    pub offset: u64,
}

const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];
/// Larger PNG chunks than this are taken as garbage rather than allocated.
const MAX_PNG_CHUNK: u32 = 1 << 30;

/// Reads images one at a time from `reader`; `name` (e.g. "stdin") is used in error messages.
pub struct ImageStream<R> {
    reader: R,
    name: String,
    index: usize,
    offset: u64,
}

impl<R: BufRead> ImageStream<R> {
    pub fn new(reader: R, name: impl Into<String>) -> Self {
        Self {
            reader,
            name: name.into(),
            index: 0,
            offset: 0,
        }
    }

    /// How many images were read so far.
    pub fn count(&self) -> usize {
        self.index
    }

    fn error(&self, start: u64, message: impl Into<String>) -> VideoError {
        VideoError::Stream {
            stream: self.name.clone(),
            index: self.index,
            offset: start,
            message: message.into(),
        }
    }

    /// Fill `buf` completely, appending it to `image`; a stream that ends first is a truncated image.
    fn read_into(&mut self, image: &mut Vec<u8>, n: usize, start: u64, what: &str) -> Result<()> {
        let old = image.len();
        image.resize(old + n, 0);
        match self.reader.read_exact(&mut image[old..]) {
            Ok(()) => {
                self.offset += n as u64;
                Ok(())
            }
            Err(e) if e.kind() == ErrorKind::UnexpectedEof => Err(self.error(
                start,
                format!("the stream ends inside the image ({what}): truncated"),
            )),
            Err(e) => Err(self.error(start, format!("reading: {e}"))),
        }
    }

    fn read_byte(&mut self, image: &mut Vec<u8>, start: u64, what: &str) -> Result<u8> {
        self.read_into(image, 1, start, what)?;
        Ok(image[image.len() - 1])
    }

    /// The next image's bytes, or `None` at a clean end of the stream (between images).
    pub fn next_encoded(&mut self) -> Result<Option<EncodedImage>> {
        let start = self.offset;
        let first = loop {
            match self.reader.fill_buf() {
                Ok([]) => return Ok(None),
                Ok(buf) => break buf[0],
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => return Err(self.error(start, format!("reading: {e}"))),
            }
        };
        let mut bytes = Vec::new();
        let format = match first {
            0xff => {
                self.read_into(&mut bytes, 2, start, "JPEG start")?;
                if bytes[1] != 0xd8 {
                    return Err(self.error(start, "not the start of a JPEG (FF D8) or PNG image"));
                }
                self.read_jpeg_body(&mut bytes, start)?;
                StreamFormat::Jpeg
            }
            0x89 => {
                self.read_into(&mut bytes, 8, start, "PNG signature")?;
                if bytes[..] != PNG_SIGNATURE {
                    return Err(self.error(start, "not the start of a JPEG (FF D8) or PNG image"));
                }
                self.read_png_body(&mut bytes, start)?;
                StreamFormat::Png
            }
            b => {
                return Err(self.error(
                    start,
                    format!("byte {b:#04x} is not the start of a JPEG (FF D8) or PNG image"),
                ))
            }
        };
        self.index += 1;
        Ok(Some(EncodedImage {
            format,
            bytes,
            offset: start,
        }))
    }

    /// Marker segments after SOI up to and including EOI. After each start-of-scan header the entropy-coded data
    /// runs to the next marker that is not a stuffed `FF 00` or a restart marker.
    fn read_jpeg_body(&mut self, bytes: &mut Vec<u8>, start: u64) -> Result<()> {
        let mut marker = self.next_jpeg_marker(bytes, start)?;
        loop {
            match marker {
                0xd9 => return Ok(()),
                0x01 | 0xd0..=0xd7 => marker = self.next_jpeg_marker(bytes, start)?,
                _ => {
                    let hi = self.read_byte(bytes, start, "JPEG segment length")?;
                    let lo = self.read_byte(bytes, start, "JPEG segment length")?;
                    let len = u16::from_be_bytes([hi, lo]) as usize;
                    if len < 2 {
                        return Err(self.error(
                            start,
                            format!("JPEG segment {marker:#04x} has length {len}"),
                        ));
                    }
                    self.read_into(bytes, len - 2, start, "JPEG segment")?;
                    marker = if marker == 0xda {
                        self.skip_entropy_coded(bytes, start)?
                    } else {
                        self.next_jpeg_marker(bytes, start)?
                    };
                }
            }
        }
    }

    /// A marker right here: `FF`, optional fill `FF`s, the marker code.
    fn next_jpeg_marker(&mut self, bytes: &mut Vec<u8>, start: u64) -> Result<u8> {
        if self.read_byte(bytes, start, "JPEG marker")? != 0xff {
            return Err(self.error(start, "JPEG: expected a marker (FF xx) between segments"));
        }
        loop {
            let b = self.read_byte(bytes, start, "JPEG marker")?;
            if b != 0xff {
                return Ok(b);
            }
        }
    }

    /// Entropy-coded data up to the next real marker, whose code is returned (its bytes are in `bytes`).
    fn skip_entropy_coded(&mut self, bytes: &mut Vec<u8>, start: u64) -> Result<u8> {
        loop {
            let (found, used) = {
                let buf = match self.reader.fill_buf() {
                    Ok(b) => b,
                    Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                    Err(e) => return Err(self.error(start, format!("reading: {e}"))),
                };
                if buf.is_empty() {
                    return Err(self.error(
                        start,
                        "the stream ends inside the JPEG's scan data (no end-of-image marker): truncated",
                    ));
                }
                match buf.iter().position(|&b| b == 0xff) {
                    Some(p) => {
                        bytes.extend_from_slice(&buf[..p]);
                        (true, p)
                    }
                    None => {
                        bytes.extend_from_slice(buf);
                        (false, buf.len())
                    }
                }
            };
            self.reader.consume(used);
            self.offset += used as u64;
            if found {
                self.read_byte(bytes, start, "JPEG scan data")?; // the FF
                let mut code = self.read_byte(bytes, start, "JPEG scan data")?;
                while code == 0xff {
                    code = self.read_byte(bytes, start, "JPEG scan data")?;
                }
                if code != 0x00 && !(0xd0..=0xd7).contains(&code) {
                    return Ok(code);
                }
            }
        }
    }

    fn read_png_body(&mut self, bytes: &mut Vec<u8>, start: u64) -> Result<()> {
        loop {
            let at = bytes.len();
            self.read_into(bytes, 8, start, "PNG chunk header")?;
            let len = u32::from_be_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]);
            let kind = [bytes[at + 4], bytes[at + 5], bytes[at + 6], bytes[at + 7]];
            if len > MAX_PNG_CHUNK || !kind.iter().all(u8::is_ascii_alphabetic) {
                return Err(self.error(start, format!("PNG: bad chunk header at image byte {at}")));
            }
            self.read_into(bytes, len as usize + 4, start, "PNG chunk")?;
            if &kind == b"IEND" {
                return Ok(());
            }
        }
    }

    /// The next image decoded to RGB, or `None` at a clean end of the stream.
    pub fn next_image(&mut self) -> Result<Option<RgbImage>> {
        let Some(encoded) = self.next_encoded()? else {
            return Ok(None);
        };
        let format = match encoded.format {
            StreamFormat::Jpeg => image::ImageFormat::Jpeg,
            StreamFormat::Png => image::ImageFormat::Png,
        };
        dcpt_data::image_io::decode_rgb_as(&encoded.bytes, format)
            .map_err(|e| VideoError::Stream {
                stream: self.name.clone(),
                index: self.index - 1,
                offset: encoded.offset,
                message: format!("decoding: {e}"),
            })
            .map(Some)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encode(img: &RgbImage, format: image::ImageFormat) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, format).unwrap();
        out.into_inner()
    }

    fn textured(seed: u32) -> RgbImage {
        RgbImage::from_fn(37, 23, |x, y| {
            image::Rgb([
                (x * 7 + seed) as u8,
                (y * 11 + seed * 3) as u8,
                ((x ^ y) * 5) as u8,
            ])
        })
    }

    #[test]
    fn splits_mixed_jpeg_and_png() {
        let imgs: Vec<RgbImage> = (0..4).map(textured).collect();
        let mut stream = Vec::new();
        let mut parts = Vec::new();
        for (i, img) in imgs.iter().enumerate() {
            let f = if i % 2 == 0 {
                image::ImageFormat::Jpeg
            } else {
                image::ImageFormat::Png
            };
            let bytes = encode(img, f);
            stream.extend_from_slice(&bytes);
            parts.push(bytes);
        }
        // A tiny buffer makes every boundary fall inside a read.
        let mut s = ImageStream::new(std::io::BufReader::with_capacity(5, &stream[..]), "test");
        for (i, part) in parts.iter().enumerate() {
            let e = s.next_encoded().unwrap().unwrap();
            assert_eq!(&e.bytes, part, "image {i}");
        }
        assert!(s.next_encoded().unwrap().is_none());
        assert_eq!(s.count(), 4);
        let mut s = ImageStream::new(&stream[..], "test");
        let png = s.next_image().unwrap();
        assert_eq!(png.unwrap().dimensions(), (37, 23));
        assert_eq!(s.next_image().unwrap().unwrap(), imgs[1]);
    }

    #[test]
    fn truncation_and_garbage_are_errors() {
        let jpeg = encode(&textured(1), image::ImageFormat::Jpeg);
        let png = encode(&textured(2), image::ImageFormat::Png);
        for (name, data) in [("jpeg", &jpeg), ("png", &png)] {
            for cut in [3, data.len() / 2, data.len() - 1] {
                let mut stream = data.clone();
                stream.extend_from_slice(&data[..cut]);
                let mut s = ImageStream::new(&stream[..], "stdin");
                assert!(s.next_image().unwrap().is_some());
                let err = s.next_image().unwrap_err().to_string();
                assert!(
                    err.contains("truncated") && err.contains("stdin: image 1"),
                    "{name} cut {cut}: {err}"
                );
            }
        }
        let err = ImageStream::new(&b"hello"[..], "stdin")
            .next_encoded()
            .unwrap_err();
        assert!(err.to_string().contains("not the start of a JPEG"), "{err}");
        // Complete structure, corrupt content: the decoder's error, with the image's index.
        let mut bad = png.clone();
        let mid = bad.len() / 2;
        bad[mid..mid + 8].copy_from_slice(&[0; 8]);
        let err = ImageStream::new(&bad[..], "stdin")
            .next_image()
            .unwrap_err()
            .to_string();
        assert!(err.contains("image 0") && err.contains("decoding"), "{err}");
    }
}
