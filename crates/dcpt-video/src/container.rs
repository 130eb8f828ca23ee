//! What a file is, from its first bytes and (for MP4/MOV) its box structure: enough to pick the in-process
//! decoder or ffmpeg, and to say clearly what is wrong with a truncated or foreign file before any decoder sees it.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use crate::error::{Result, VideoError};

/// Top-level box types of MP4 (ISO BMFF) and QuickTime files.
const TOP_LEVEL: [&[u8; 4]; 13] = [
    b"ftyp", b"moov", b"mdat", b"free", b"skip", b"wide", b"pnot", b"uuid", b"moof", b"styp",
    b"sidx", b"meta", b"mfra",
];
/// A `moov` larger than this is not read into memory for probing.
const MAX_MOOV: u64 = 512 << 20;

/// The kind of a video file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Container {
    /// MP4 or MOV whose box structure is complete; `video` is the sample-entry code of the first video track
    /// (`avc1` is H.264), `None` when there is no video track. `fragmented`: its samples are (also) in movie
    /// fragments (top-level `moof` boxes, as streaming recorders and browsers write), not all in `moov`'s index.
    Mp4 {
        video: Option<[u8; 4]>,
        fragmented: bool,
    },
    /// Another format recognised by its signature (for messages), or `None` for data that is no known video.
    Other(Option<&'static str>),
}

/// A readable name for an MP4 sample-entry code.
pub fn codec_name(fourcc: &[u8; 4]) -> String {
    let code = String::from_utf8_lossy(fourcc).into_owned();
    let name = match fourcc {
        b"avc1" | b"avc3" => "H.264",
        b"hvc1" | b"hev1" => "H.265/HEVC",
        b"av01" => "AV1",
        b"vp09" => "VP9",
        b"vp08" => "VP8",
        b"mp4v" => "MPEG-4 Part 2",
        b"jpeg" | b"mjpa" | b"mjpb" => "Motion JPEG",
        b"apch" | b"apcn" | b"apcs" | b"apco" | b"ap4h" => "Apple ProRes",
        _ => return format!("codec {code:?}"),
    };
    format!("{name} ({code})")
}

fn signature(head: &[u8]) -> Option<&'static str> {
    if head.starts_with(&[0x1a, 0x45, 0xdf, 0xa3]) {
        Some("Matroska/WebM")
    } else if head.len() >= 12 && &head[..4] == b"RIFF" && &head[8..12] == b"AVI " {
        Some("AVI")
    } else if head.starts_with(b"FLV") {
        Some("FLV")
    } else if head.first() == Some(&0x47) && head.get(188) == Some(&0x47) {
        Some("MPEG transport stream")
    } else if head.starts_with(&[0, 0, 1, 0xba]) {
        Some("MPEG program stream")
    } else if head.starts_with(&[0, 0, 0, 1]) || head.starts_with(&[0, 0, 1]) {
        Some("raw H.264/H.265 elementary stream")
    } else if head.starts_with(b"OggS") {
        Some("Ogg")
    } else {
        None
    }
}

/// An ISO BMFF box header: type, total size (header included) and header length.
fn box_header(bytes: &[u8]) -> Option<([u8; 4], u64, u64)> {
    let size32 = u32::from_be_bytes(bytes.get(..4)?.try_into().ok()?);
    let kind: [u8; 4] = bytes.get(4..8)?.try_into().ok()?;
    match size32 {
        1 => {
            let large = u64::from_be_bytes(bytes.get(8..16)?.try_into().ok()?);
            Some((kind, large, 16))
        }
        // Size 0: the box runs to the end of its parent; the caller substitutes the remaining length.
        0 => Some((kind, 0, 8)),
        s => Some((kind, s as u64, 8)),
    }
}

/// The child boxes of a box body held in memory: (type, body).
fn children(body: &[u8]) -> Vec<([u8; 4], &[u8])> {
    let mut out = Vec::new();
    let mut pos = 0usize;
    while pos + 8 <= body.len() {
        let Some((kind, size, header)) = box_header(&body[pos..]) else {
            break;
        };
        let size = if size == 0 {
            (body.len() - pos) as u64
        } else {
            size
        };
        if size < header || pos as u64 + size > body.len() as u64 {
            break;
        }
        out.push((kind, &body[pos + header as usize..pos + size as usize]));
        pos += size as usize;
    }
    out
}

fn child<'a>(body: &'a [u8], kind: &[u8; 4]) -> Option<&'a [u8]> {
    children(body)
        .into_iter()
        .find(|(k, _)| k == kind)
        .map(|(_, b)| b)
}

/// Boxes that hold only other boxes, whose children must tile them exactly.
const CONTAINERS: [&[u8; 4]; 8] = [
    b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts", b"dinf", b"mvex",
];

/// Check that the children of every container box inside `body` (the body of `kind`) fit it exactly, so a
/// corrupt size is reported here instead of sending a demuxer past its box. `trail` names the nesting.
fn check_tree(kind: &[u8; 4], body: &[u8], trail: &str) -> std::result::Result<(), String> {
    let trail = format!("{trail}/{}", String::from_utf8_lossy(kind));
    let mut pos = 0usize;
    while pos < body.len() {
        let Some((child, size, header)) = box_header(&body[pos..]) else {
            return Err(format!("corrupt: a box header in {trail} is cut short"));
        };
        let name = String::from_utf8_lossy(&child).into_owned();
        // Size 0 ("to the end") is only meaningful at the top level; inside a box it stalls demuxers.
        if size == 0 {
            return Err(format!("corrupt: box {name:?} in {trail} has size 0"));
        }
        if size < header || pos as u64 + size > body.len() as u64 {
            return Err(format!(
                "corrupt: box {name:?} in {trail} declares {size} bytes, more than the {} left in its parent",
                body.len() - pos
            ));
        }
        if CONTAINERS.contains(&&child) {
            check_tree(
                &child,
                &body[pos + header as usize..pos + size as usize],
                &trail,
            )?;
        }
        pos += size as usize;
    }
    Ok(())
}

/// The sample-entry code of the first track whose handler is `vide`.
fn video_codec(moov: &[u8]) -> Option<[u8; 4]> {
    for (kind, trak) in children(moov) {
        if &kind != b"trak" {
            continue;
        }
        let Some(mdia) = child(trak, b"mdia") else {
            continue;
        };
        // hdlr: version/flags (4), pre_defined (4), handler_type (4).
        let handler = child(mdia, b"hdlr").and_then(|h| h.get(8..12));
        if handler != Some(b"vide") {
            continue;
        }
        let stsd = child(mdia, b"minf")
            .and_then(|m| child(m, b"stbl"))
            .and_then(|s| child(s, b"stsd"))?;
        // stsd: version/flags (4), entry_count (4), then the first entry's size (4) and code (4).
        return stsd.get(12..16).and_then(|c| c.try_into().ok());
    }
    None
}

/// Identify `path` and, for MP4/MOV, check that every top-level box lies within the file and that there is a
/// `moov`, so truncation is reported here in words rather than by a demuxer deep inside.
pub fn probe(path: &Path) -> Result<Container> {
    let mut file = File::open(path).map_err(|e| VideoError::io(path, e))?;
    let len = file.metadata().map_err(|e| VideoError::io(path, e))?.len();
    if len == 0 {
        return Err(VideoError::bad_file(path, "the file is empty"));
    }
    let mut head = vec![0u8; len.min(512) as usize];
    file.read_exact(&mut head)
        .map_err(|e| VideoError::io(path, e))?;
    let is_mp4 = box_header(&head).is_some_and(|(k, _, _)| TOP_LEVEL.contains(&&k));
    if !is_mp4 {
        return Ok(Container::Other(signature(&head)));
    }
    let mut pos = 0u64;
    let mut moov = None;
    let mut fragmented = false;
    while pos < len {
        let mut header = [0u8; 16];
        let n = (len - pos).min(16) as usize;
        file.seek(SeekFrom::Start(pos))
            .map_err(|e| VideoError::io(path, e))?;
        file.read_exact(&mut header[..n])
            .map_err(|e| VideoError::io(path, e))?;
        let Some((kind, size, header_len)) = box_header(&header[..n]) else {
            return Err(VideoError::bad_file(
                path,
                format!("truncated: the file ends inside a box header at byte {pos} (of {len})"),
            ));
        };
        let size = if size == 0 { len - pos } else { size };
        let name = String::from_utf8_lossy(&kind).into_owned();
        if size < header_len {
            return Err(VideoError::bad_file(
                path,
                format!("corrupt: box {name:?} at byte {pos} has size {size}"),
            ));
        }
        if pos + size > len {
            return Err(VideoError::bad_file(
                path,
                format!(
                    "truncated: the {name:?} box at byte {pos} declares {size} bytes but the file ends after {} \
                     (an interrupted recording or copy)",
                    len - pos
                ),
            ));
        }
        fragmented |= &kind == b"moof";
        if &kind == b"moov" {
            if size > MAX_MOOV {
                return Err(VideoError::bad_file(
                    path,
                    format!("the moov box is {size} bytes, more than this reader takes"),
                ));
            }
            let mut body = vec![0u8; (size - header_len) as usize];
            file.seek(SeekFrom::Start(pos + header_len))
                .map_err(|e| VideoError::io(path, e))?;
            file.read_exact(&mut body)
                .map_err(|e| VideoError::io(path, e))?;
            moov = Some(body);
        }
        pos += size;
    }
    let Some(moov) = moov else {
        return Err(VideoError::bad_file(
            path,
            "no moov box (the index an MP4/MOV writes when recording ends): the recording was interrupted or the \
             file is truncated",
        ));
    };
    check_tree(b"moov", &moov, "").map_err(|m| VideoError::bad_file(path, m))?;
    Ok(Container::Mp4 {
        video: video_codec(&moov),
        fragmented,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxed(kind: &[u8; 4], body: &[u8]) -> Vec<u8> {
        let mut v = ((body.len() + 8) as u32).to_be_bytes().to_vec();
        v.extend_from_slice(kind);
        v.extend_from_slice(body);
        v
    }

    fn video_moov(code: &[u8; 4]) -> Vec<u8> {
        let mut hdlr = vec![0u8; 8];
        hdlr.extend_from_slice(b"vide");
        hdlr.extend_from_slice(&[0; 12]);
        let mut stsd = vec![0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 16];
        stsd.extend_from_slice(code);
        stsd.extend_from_slice(&[0; 8]);
        let stbl = boxed(b"stbl", &boxed(b"stsd", &stsd));
        let minf = boxed(b"minf", &stbl);
        let mut mdia = boxed(b"hdlr", &hdlr);
        mdia.extend_from_slice(&minf);
        boxed(b"moov", &boxed(b"trak", &boxed(b"mdia", &mdia)))
    }

    fn probe_bytes(bytes: &[u8]) -> Result<Container> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("v.mp4");
        std::fs::write(&p, bytes).unwrap();
        probe(&p)
    }

    #[test]
    fn finds_the_video_codec() {
        let mut file = boxed(b"ftyp", b"isom\0\0\0\0");
        file.extend(boxed(b"mdat", &[1, 2, 3]));
        file.extend(video_moov(b"hvc1"));
        assert_eq!(
            probe_bytes(&file).unwrap(),
            Container::Mp4 {
                video: Some(*b"hvc1"),
                fragmented: false,
            }
        );
        assert_eq!(codec_name(b"hvc1"), "H.265/HEVC (hvc1)");
        // A fragmented file: an empty moov, then the samples in moof + mdat pairs.
        let mut frag = boxed(b"ftyp", b"isom\0\0\0\0");
        frag.extend(video_moov(b"avc1"));
        frag.extend(boxed(b"moof", &[0; 8]));
        frag.extend(boxed(b"mdat", &[1, 2, 3]));
        assert_eq!(
            probe_bytes(&frag).unwrap(),
            Container::Mp4 {
                video: Some(*b"avc1"),
                fragmented: true,
            }
        );
    }

    #[test]
    fn truncation_garbage_and_foreign_files() {
        let mut file = boxed(b"ftyp", b"isom\0\0\0\0");
        file.extend(video_moov(b"avc1"));
        file.extend(boxed(b"mdat", &[7; 100]));
        let err = probe_bytes(&file[..file.len() - 10])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("truncated") && err.contains("\"mdat\""),
            "{err}"
        );
        let mut no_moov = boxed(b"ftyp", b"isom\0\0\0\0");
        no_moov.extend(boxed(b"mdat", &[7; 100]));
        assert!(probe_bytes(&no_moov)
            .unwrap_err()
            .to_string()
            .contains("no moov"));
        assert_eq!(
            probe_bytes(b"garbage, not a video").unwrap(),
            Container::Other(None)
        );
        assert_eq!(
            probe_bytes(&[0x1a, 0x45, 0xdf, 0xa3, 1, 2, 3]).unwrap(),
            Container::Other(Some("Matroska/WebM"))
        );
        assert!(probe_bytes(b"").unwrap_err().to_string().contains("empty"));
        // A box inside moov whose size runs past its parent.
        let mut bad = boxed(b"ftyp", b"isom\0\0\0\0");
        let mut moov = video_moov(b"avc1");
        let at = moov.windows(4).position(|w| w == b"stsd").unwrap() - 4;
        moov[at + 3] = 0xff;
        bad.extend(moov);
        let err = probe_bytes(&bad).unwrap_err().to_string();
        assert!(
            err.contains("\"stsd\" in /moov/trak/mdia/minf/stbl"),
            "{err}"
        );
        let mut zero = boxed(b"ftyp", b"isom\0\0\0\0");
        let mut moov = video_moov(b"avc1");
        moov[at..at + 4].copy_from_slice(&[0; 4]);
        zero.extend(moov);
        let err = probe_bytes(&zero).unwrap_err().to_string();
        assert!(err.contains("size 0"), "{err}");
    }
}
