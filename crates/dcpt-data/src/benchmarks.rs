//! Benchmark datasets as they ship (SPEC §8): OTB-style folders of frame directories plus one annotation text
//! file per sequence. The layout under a root is discovered; when none fits, the error lists every place tried.
//!
//! This is the one reader of these layouts: `dcpt data check` and training read benchmarks through
//! [`crate::datasets::load_otb_benchmark`], which is built on it, and `dcpt eval`/`dcpt score` use it directly.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::bbox::{self, BoxXywh};
use crate::box_rows::read_box_rows;
use crate::error::{DataError, Result};
pub use crate::listing::list_frames;
use crate::listing::{entries, file_name, is_image, split_by_name, sub_dirs, Named};

/// The benchmarks `dcpt eval` and `dcpt score` know.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BenchmarkKind {
    UavDark135,
    DarkTrack2021,
    Nat2021,
    Nat2021L,
    Uav123,
    /// Any folder of `<seq>` frame directories plus `anno/<seq>.txt`.
    Otb,
}

impl BenchmarkKind {
    pub const ALL: [BenchmarkKind; 6] = [
        BenchmarkKind::UavDark135,
        BenchmarkKind::DarkTrack2021,
        BenchmarkKind::Nat2021,
        BenchmarkKind::Nat2021L,
        BenchmarkKind::Uav123,
        BenchmarkKind::Otb,
    ];

    /// The command-line name.
    pub fn id(&self) -> &'static str {
        match self {
            Self::UavDark135 => "uavdark135",
            Self::DarkTrack2021 => "darktrack2021",
            Self::Nat2021 => "nat2021",
            Self::Nat2021L => "nat2021l",
            Self::Uav123 => "uav123",
            Self::Otb => "otb",
        }
    }

    /// The name the benchmark papers use (plot titles, tables).
    pub fn title(&self) -> &'static str {
        match self {
            Self::UavDark135 => "UAVDark135",
            Self::DarkTrack2021 => "DarkTrack2021",
            Self::Nat2021 => "NAT2021",
            Self::Nat2021L => "NAT2021-L",
            Self::Uav123 => "UAV123",
            Self::Otb => "OTB-style benchmark",
        }
    }

    /// Scored with pytracking's `uav` rules (every benchmark here but the generic OTB-style one).
    pub fn is_uav_kind(&self) -> bool {
        !matches!(self, Self::Otb)
    }

    /// Folder names the release may be unpacked under, tried below the given root.
    fn release_dirs(&self) -> &'static [&'static str] {
        match self {
            // The release unpacks to `UAVDark135_TSP_out/`.
            Self::UavDark135 => &[
                "UAVDark135",
                "UAVDark135_TSP_out",
                "UAVDark135/UAVDark135_TSP_out",
            ],
            Self::DarkTrack2021 => &["DarkTrack2021"],
            Self::Nat2021 => &["NAT2021", "test", "NAT2021/test"],
            Self::Nat2021L => &[
                "NAT2021L",
                "NAT2021-L",
                "NAT2021_L",
                "test_L",
                "NAT2021/test_L",
            ],
            Self::Uav123 => &["UAV123", "Dataset_UAV123/UAV123"],
            Self::Otb => &[],
        }
    }

    fn anno_dirs(&self) -> &'static [&'static str] {
        match self {
            Self::Uav123 => &["anno/UAV123", "anno"],
            // UAVDark135 ships its first and its revised boxes; the authors' (and every) evaluation reads the
            // revised ones.
            Self::UavDark135 => &["anno_revise", "anno", "annotations"],
            _ => &["anno", "anno_revise", "annotations"],
        }
    }

    /// Frame-folder parents relative to the release base; "" is the base itself (sequence folders beside anno/).
    fn frame_dirs(&self) -> &'static [&'static str] {
        match self {
            Self::Uav123 => &["data_seq/UAV123", "data_seq"],
            Self::Otb => &["", "data_seq", "sequences"],
            // UAVDark135's release spells it `Sequences`.
            Self::UavDark135 => &["data_seq", "sequences", "Sequences", ""],
            _ => &["data_seq", "sequences", ""],
        }
    }
}

impl FromStr for BenchmarkKind {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self> {
        let key: String = s
            .chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .collect::<String>()
            .to_ascii_lowercase();
        Self::ALL
            .into_iter()
            .find(|k| k.id() == key)
            .ok_or_else(|| {
                DataError::Benchmark(format!(
                    "unknown benchmark {s:?}; known: {}",
                    Self::ALL
                        .iter()
                        .map(|k| k.id())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })
    }
}

impl std::fmt::Display for BenchmarkKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.id())
    }
}

/// One sequence of a benchmark, before its files are read.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceInfo {
    pub name: String,
    pub anno_path: PathBuf,
    /// The folder holding the frames, when known.
    pub frames_dir: Option<PathBuf>,
    /// 1-based inclusive frame range inside `frames_dir` (UAV123 sub-sequences share one folder).
    pub frame_range: Option<(usize, usize)>,
}

/// Per-sequence attribute flags (e.g. illumination variation), for per-attribute plots.
#[derive(Debug, Clone, PartialEq)]
pub struct Attributes {
    pub dir: PathBuf,
    pub names: Vec<String>,
    pub flags: BTreeMap<String, Vec<bool>>,
    /// What was not read as written (a file left out, names that do not fit the flags), for a warning.
    pub problems: Vec<String>,
}

/// A benchmark found on disk.
#[derive(Debug, Clone)]
pub struct Benchmark {
    pub kind: BenchmarkKind,
    pub root: PathBuf,
    /// The folder the layout was found in (the root or a release folder below it).
    pub base: PathBuf,
    pub anno_dir: PathBuf,
    /// Parent of the sequence frame folders; `None` when opened without frames.
    pub frames_parent: Option<PathBuf>,
    pub sequences: Vec<SequenceInfo>,
    /// Folders of frames beside the sequences that have no annotation file: not evaluated, and reported.
    pub unannotated: Vec<String>,
    /// Annotation files and frame folders whose name is not UTF-8: a sequence is named by text (result files,
    /// tables, JSON), so these are left out, and reported.
    pub not_utf8: Vec<PathBuf>,
    pub attributes: Option<Attributes>,
}

/// The `<seq>.txt` files of an annotation folder by sequence name, sorted; those whose name is not UTF-8 apart.
fn annotation_files(dir: &Path) -> Result<Named> {
    let files = entries(dir, |p| {
        p.is_file() && p.extension().and_then(|e| e.to_str()) == Some("txt")
    })?;
    Ok(split_by_name(files, Path::file_stem))
}

/// The frame folder of a sequence: `<parent>/<seq>/img/` (OTB) or `<parent>/<seq>/`.
fn sequence_frame_dir(parent: &Path, seq: &str) -> Option<PathBuf> {
    let dir = parent.join(seq);
    let img = dir.join("img");
    if img.is_dir() {
        Some(img)
    } else if dir.is_dir() {
        Some(dir)
    } else {
        None
    }
}

/// Sub-folders of `parent` that hold frames (directly or in `img/`) but are no annotated sequence, sorted; and
/// those of them whose name is not UTF-8 (no annotation file can name them).
fn unannotated_frame_folders(
    parent: &Path,
    sequences: &[SequenceInfo],
) -> (Vec<String>, Vec<PathBuf>) {
    let has_frames = |dir: &Path| entries(dir, is_image).is_ok_and(|frames| !frames.is_empty());
    let folders = sub_dirs(parent)
        .unwrap_or_default()
        .into_iter()
        .filter(|dir| has_frames(dir) || has_frames(&dir.join("img")));
    let named = split_by_name(folders, Path::file_name);
    let unannotated = named
        .named
        .into_iter()
        .map(|(name, _)| name)
        .filter(|name| !sequences.iter().any(|s| &s.name == name))
        .collect();
    (unannotated, named.not_utf8)
}

/// UAV123 sub-sequences: name → (frame folder, first frame, last frame), 1-based inclusive.
pub type Uav123Ranges = BTreeMap<String, (String, usize, usize)>;

/// UAV123 frame ranges from the toolkit's `configSeqs.m`: entries with `'name','bird1_1'`, `'path',...'bird1\'`,
/// `'startFrame',1,'endFrame',253`. The file declares several cell arrays (`seqUAV20L = {...}`, `seqUAV123 = {...}`)
/// over the same folders with their own ranges; where `seqUAV123` is one of them only its entries are taken.
pub fn parse_uav123_config(text: &str, path: &Path) -> Result<Uav123Ranges> {
    fn quoted_after<'a>(line: &'a str, key: &str) -> Option<&'a str> {
        let at = line.find(&format!("'{key}'"))? + key.len() + 2;
        let rest = &line[at..];
        let start = rest.find('\'')? + 1;
        let end = rest[start..].find('\'')? + start;
        Some(&rest[start..end])
    }
    fn number_after(line: &str, key: &str) -> Option<usize> {
        let at = line.find(&format!("'{key}'"))? + key.len() + 2;
        let rest = line[at..].trim_start_matches([',', ' ']);
        let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
        digits.parse().ok()
    }
    /// The cell array a line opens (`seqUAV123 = {struct(...`), if it opens one.
    fn opened_cell(line: &str) -> Option<&str> {
        let (name, rest) = line.split_once('=')?;
        let name = name.trim();
        let is_name =
            !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        (is_name && rest.trim_start().starts_with('{')).then_some(name)
    }
    let only_uav123 = text.lines().any(|l| opened_cell(l) == Some("seqUAV123"));
    let mut cell: Option<&str> = None;
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        if let Some(name) = opened_cell(line) {
            cell = Some(name);
        }
        if !line.contains("'startFrame'") || (only_uav123 && cell != Some("seqUAV123")) {
            continue;
        }
        let bad = |what: &str| {
            DataError::parse(
                path,
                i + 1,
                format!("UAV123 sequence entry without a readable {what}"),
            )
        };
        let name = quoted_after(line, "name")
            .ok_or_else(|| bad("'name'"))?
            .to_string();
        let start = number_after(line, "startFrame").ok_or_else(|| bad("'startFrame'"))?;
        let end = number_after(line, "endFrame").ok_or_else(|| bad("'endFrame'"))?;
        if start == 0 || end < start {
            return Err(bad("frame range (1-based, start ≤ end)"));
        }
        // The folder is the path's last component; the path may be written with either slash.
        let folder = line
            .find("'path'")
            .and_then(|at| {
                let rest = &line[at + 6..];
                let stop = rest.find("'startFrame'").unwrap_or(rest.len());
                rest[..stop]
                    .split(['\\', '/', '\'', '[', ']', ' ', ','])
                    .rfind(|s| !s.is_empty() && !s.starts_with("seq") && !s.contains(".."))
                    .map(str::to_string)
            })
            .unwrap_or_else(|| name.clone());
        out.insert(name, (folder, start, end));
    }
    Ok(out)
}

impl Benchmark {
    /// Find the benchmark under `root`. With `need_frames`, every sequence must have its frame folder (tracking);
    /// without, only annotations are read (scoring).
    pub fn open(kind: BenchmarkKind, root: &Path, need_frames: bool) -> Result<Self> {
        if !root.is_dir() {
            return Err(DataError::Benchmark(format!(
                "benchmark root {} is not a directory",
                root.display()
            )));
        }
        let mut bases = vec![root.to_path_buf()];
        bases.extend(
            kind.release_dirs()
                .iter()
                .map(|d| root.join(d))
                .filter(|p| p.is_dir()),
        );
        let mut looked_for = Vec::new();
        for base in &bases {
            for anno_rel in kind.anno_dirs() {
                let anno_dir = base.join(anno_rel);
                let found_annos = if anno_dir.is_dir() {
                    annotation_files(&anno_dir)?
                } else {
                    Named::default()
                };
                let (annos, annos_not_utf8) = (&found_annos.named, &found_annos.not_utf8);
                if annos.is_empty() && annos_not_utf8.is_empty() {
                    looked_for.push(format!("{}/<seq>.txt", anno_dir.display()));
                    continue;
                }
                if !need_frames {
                    return Ok(Self::assemble(
                        kind,
                        root,
                        base,
                        anno_dir,
                        None,
                        found_annos.clone(),
                        None,
                    ));
                }
                for frames_rel in kind.frame_dirs() {
                    let parent = if frames_rel.is_empty() {
                        base.clone()
                    } else {
                        base.join(frames_rel)
                    };
                    let found = annos
                        .iter()
                        .filter(|(s, _)| sequence_frame_dir(&parent, s).is_some())
                        .count();
                    let ranges = if kind == BenchmarkKind::Uav123 {
                        Self::uav123_ranges(base, root)?
                    } else {
                        None
                    };
                    let found_not_utf8 = annos_not_utf8
                        .iter()
                        .filter_map(|a| a.file_stem())
                        .any(|stem| parent.join(stem).is_dir());
                    if found > 0 || found_not_utf8 || (ranges.is_some() && parent.is_dir()) {
                        return Ok(Self::assemble(
                            kind,
                            root,
                            base,
                            anno_dir,
                            Some(parent),
                            found_annos.clone(),
                            ranges,
                        ));
                    }
                    looked_for.push(format!(
                        "{}/<seq>/ (frames) beside {}/<seq>.txt",
                        parent.display(),
                        anno_dir.display()
                    ));
                }
            }
        }
        // The OTB100 release itself (`<Seq>/groundtruth_rect.txt`) is not an OTB-style folder: its sequences need
        // the toolkit's table (start frames such as David's 300, Jogging's two targets in one folder), which
        // this reader does not have. Said as such, not as a layout that was not found.
        if kind == BenchmarkKind::Otb {
            let release = sub_dirs(root).unwrap_or_default().into_iter().find(|d| {
                entries(d, |p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("groundtruth_rect") && n.ends_with(".txt"))
                })
                .is_ok_and(|found| !found.is_empty())
            });
            if let Some(seq) = release {
                return Err(DataError::Benchmark(format!(
                    "{} looks like the OTB100 release ({}/groundtruth_rect*.txt), which `otb` does not read: its \
                     sequences need the toolkit's table of start frames and targets (David starts at frame 300, \
                     Jogging holds two targets), not built in here. `otb` reads OTB-style folders: \
                     <root>/anno/<seq>.txt with the frames in <root>/<seq>/ (or <seq>/img/), one row per frame \
                     from the folder's first",
                    root.display(),
                    seq.display()
                )));
            }
        }
        // Release folders that are not there were passed over; naming them says where else the layout may be.
        let absent: Vec<String> = kind
            .release_dirs()
            .iter()
            .filter(|d| !root.join(d).is_dir())
            .map(|d| format!("{}/", root.join(d).display()))
            .collect();
        if !absent.is_empty() {
            looked_for.push(format!(
                "the same in release folders, none of which is there: {}",
                absent.join(", ")
            ));
        }
        Err(DataError::Layout {
            benchmark: kind.title().to_string(),
            root: root.to_path_buf(),
            looked_for,
        })
    }

    fn uav123_ranges(base: &Path, root: &Path) -> Result<Option<Uav123Ranges>> {
        for dir in [base, root] {
            let p = dir.join("configSeqs.m");
            if p.is_file() {
                let text = std::fs::read_to_string(&p).map_err(|e| DataError::io(&p, e))?;
                return parse_uav123_config(&text, &p).map(Some);
            }
        }
        Ok(None)
    }

    fn assemble(
        kind: BenchmarkKind,
        root: &Path,
        base: &Path,
        anno_dir: PathBuf,
        frames_parent: Option<PathBuf>,
        found: Named,
        ranges: Option<Uav123Ranges>,
    ) -> Self {
        let Named {
            named: annos,
            mut not_utf8,
        } = found;
        let sequences: Vec<SequenceInfo> = annos
            .into_iter()
            .map(|(name, anno_path)| {
                let (frames_dir, frame_range) = match &frames_parent {
                    None => (None, None),
                    Some(parent) => match ranges.as_ref().and_then(|r| r.get(&name)) {
                        Some((folder, start, end)) => {
                            (sequence_frame_dir(parent, folder), Some((*start, *end)))
                        }
                        None => (sequence_frame_dir(parent, &name), None),
                    },
                };
                SequenceInfo {
                    name,
                    anno_path,
                    frames_dir,
                    frame_range,
                }
            })
            .collect();
        let unannotated = match (&frames_parent, &ranges) {
            (Some(parent), None) => {
                let (unannotated, folders_not_utf8) = unannotated_frame_folders(parent, &sequences);
                // A folder named like an annotation file that is itself reported stands for the same sequence.
                let reported = |folder: &PathBuf| {
                    not_utf8
                        .iter()
                        .any(|anno| anno.file_stem() == folder.file_name())
                };
                let extra: Vec<PathBuf> = folders_not_utf8
                    .into_iter()
                    .filter(|folder| !reported(folder))
                    .collect();
                not_utf8.extend(extra);
                unannotated
            }
            _ => Vec::new(),
        };
        let attributes = Self::find_attributes(kind, base, &anno_dir);
        Self {
            kind,
            root: root.to_path_buf(),
            base: base.to_path_buf(),
            anno_dir,
            frames_parent,
            sequences,
            unannotated,
            not_utf8,
            attributes,
        }
    }

    /// Attribute flags: `<seq>.txt` with one line of 0/1 values in `att/` (beside or inside the annotation folder),
    /// names from a `names.txt` there (one per line or comma separated), or UAV123's twelve.
    fn find_attributes(kind: BenchmarkKind, base: &Path, anno_dir: &Path) -> Option<Attributes> {
        let candidates = [
            anno_dir.join("att"),
            base.join("att"),
            base.join("attr"),
            base.join("attributes"),
        ];
        let dir = candidates.into_iter().find(|d| d.is_dir())?;
        let names_path = dir.join("names.txt");
        let names: Vec<String> = if let Ok(text) = std::fs::read_to_string(&names_path) {
            text.split([',', '\n'])
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty())
                .collect()
        } else if kind == BenchmarkKind::Uav123 {
            UAV123_ATTRIBUTES.iter().map(|s| s.to_string()).collect()
        } else {
            Vec::new()
        };
        let mut flags = BTreeMap::new();
        let mut problems = Vec::new();
        // A flag file whose name is not UTF-8 names no sequence a benchmark can hold (see `not_utf8`).
        for p in entries(&dir, Path::is_file).ok()? {
            let Some(stem) = p.file_stem().and_then(|s| s.to_str()) else {
                continue;
            };
            if stem == "names" || p.extension().and_then(|e| e.to_str()) != Some("txt") {
                continue;
            }
            let text = match std::fs::read_to_string(&p) {
                Ok(text) => text,
                Err(e) => {
                    problems.push(format!("{}: {e} (left out)", p.display()));
                    continue;
                }
            };
            let values: std::result::Result<Vec<bool>, &str> = text
                .split(|c: char| c == ',' || c.is_whitespace())
                .filter(|s| !s.is_empty())
                .map(|s| match s {
                    "0" => Ok(false),
                    "1" => Ok(true),
                    other => Err(other),
                })
                .collect();
            match values {
                Ok(v) => {
                    flags.insert(stem.to_string(), v);
                }
                Err(bad) => problems.push(format!(
                    "{}: {bad:?} is not a 0/1 flag (the sequence is in no attribute plot)",
                    p.display()
                )),
            }
        }
        if flags.is_empty() {
            return None;
        }
        let width = flags.values().map(Vec::len).max().unwrap_or(0);
        let names = if names.len() == width {
            names
        } else {
            if !names.is_empty() {
                problems.push(format!(
                    "{} names {} attributes but the flag files hold {width}: numbered instead",
                    names_path.display(),
                    names.len()
                ));
            }
            (1..=width).map(|i| format!("attribute {i}")).collect()
        };
        Some(Attributes {
            dir,
            names,
            flags,
            problems,
        })
    }

    /// Keep only the named sequences, in the order given, each once (`a,b,b` is `a,b`); unknown names are an
    /// error that lists the known ones.
    pub fn select(&mut self, names: &[String]) -> Result<()> {
        let mut chosen: Vec<SequenceInfo> = Vec::with_capacity(names.len());
        // `a, b` and `a,b,` as typed in a shell mean `a,b`.
        for name in names.iter().map(|n| n.trim()).filter(|n| !n.is_empty()) {
            if chosen.iter().any(|s| s.name == name) {
                continue;
            }
            match self.sequences.iter().find(|s| s.name == name) {
                Some(s) => chosen.push(s.clone()),
                None => {
                    let known: Vec<&str> = self
                        .sequences
                        .iter()
                        .take(20)
                        .map(|s| s.name.as_str())
                        .collect();
                    let more = if self.sequences.len() > 20 {
                        ", ..."
                    } else {
                        ""
                    };
                    return Err(DataError::Benchmark(format!(
                        "sequence {name:?} is not in {} at {} (has {} sequences: {}{more})",
                        self.kind.title(),
                        self.anno_dir.display(),
                        self.sequences.len(),
                        known.join(", ")
                    )));
                }
            }
        }
        self.sequences = chosen;
        Ok(())
    }

    /// The ground truth of a sequence; sequences need at least one row and a first box that can start the
    /// tracker (finite values, positive size: [`bbox::is_valid`]).
    pub fn annotation(&self, seq: &SequenceInfo) -> Result<Vec<BoxXywh>> {
        let anno = read_box_rows(&seq.anno_path)?;
        let first = anno[0];
        if !bbox::is_valid(&first) {
            return Err(DataError::parse(
                &seq.anno_path,
                1,
                format!(
                    "the first box initialises the tracker and needs finite values and a positive size, got \
                     {first:?}"
                ),
            ));
        }
        Ok(anno)
    }

    /// The frames of a sequence, one per annotation row, in frame order ([`list_frames`]); fewer frames than rows,
    /// and frames of more than one size, are errors.
    pub fn frames(&self, seq: &SequenceInfo, anno_len: usize) -> Result<Vec<PathBuf>> {
        self.frames_with_note(seq, anno_len)
            .map(|(frames, _)| frames)
    }

    /// [`Self::frames`], and when the folder holds more frames than the annotation has rows (those frames are not
    /// tracked), a note saying so for the user. Frames of more than one size are refused
    /// ([`crate::image_io::check_one_size`]: boxes are pixel positions, so a sequence is tracked at one size).
    pub fn frames_with_note(
        &self,
        seq: &SequenceInfo,
        anno_len: usize,
    ) -> Result<(Vec<PathBuf>, Option<String>)> {
        let Some(dir) = &seq.frames_dir else {
            let parent = self.frames_parent.as_deref().unwrap_or(&self.base);
            return Err(DataError::Benchmark(format!(
                "frames of sequence {} not found: looked for {}/{}/ (or its img/ folder){}",
                seq.name,
                parent.display(),
                seq.name,
                if self.kind == BenchmarkKind::Uav123 {
                    " and a configSeqs.m entry"
                } else {
                    ""
                }
            )));
        };
        let mut frames = list_frames(dir)?;
        // A release folder may hold frames before the first annotated one (the toolkit's `startFrame`).
        let mut head_note = None;
        if let Some(first) = first_annotated_frame(self.kind, &seq.name) {
            let before = frames
                .iter()
                .take_while(|f| frame_number(f).is_some_and(|n| n < first))
                .count();
            if before > 0 {
                head_note = Some(format!(
                    "the first {before} frames of {} ({}) come before frame {first}, where the benchmark's annotation \
                     of {} starts: not tracked",
                    dir.display(),
                    span_of(&frames[..before]),
                    seq.name
                ));
                frames.drain(..before);
            }
        }
        if let Some((start, end)) = seq.frame_range {
            if end > frames.len() {
                return Err(DataError::Benchmark(format!(
                    "sequence {}: frame range {start}..={end} but {} has {} frames",
                    seq.name,
                    dir.display(),
                    frames.len()
                )));
            }
            frames = frames[start - 1..end].to_vec();
        }
        if frames.len() < anno_len {
            return Err(DataError::format(
                dir,
                format!(
                    "{} frames for {} annotation rows in {} (missing frames)",
                    frames.len(),
                    anno_len,
                    seq.anno_path.display()
                ),
            ));
        }
        let note = (frames.len() > anno_len).then(|| {
            format!(
                "{} frames in {} but {anno_len} annotation rows in {}: the last {} frames ({}) are not tracked \
                 (annotation shorter than the frames)",
                frames.len(),
                dir.display(),
                seq.anno_path.display(),
                frames.len() - anno_len,
                span_of(&frames[anno_len..]),
            )
        });
        frames.truncate(anno_len);
        check_numbering(dir, &frames)?;
        crate::image_io::check_one_size(&frames)?;
        let note = match (head_note, note) {
            (Some(head), Some(tail)) => Some(format!("{head}; {tail}")),
            (head, tail) => head.or(tail),
        };
        Ok((frames, note))
    }
}

/// Sequences annotated from a later frame than their folder's first, as the benchmarks' own sequence lists give
/// them (`startFrame` in the toolkits' and the authors' evaluation code): `(benchmark, sequence, first frame)`.
const FIRST_ANNOTATED_FRAMES: &[(BenchmarkKind, &str, u64)] =
    &[(BenchmarkKind::Nat2021, "N04035", 27)];

fn first_annotated_frame(kind: BenchmarkKind, sequence: &str) -> Option<u64> {
    FIRST_ANNOTATED_FRAMES
        .iter()
        .find(|(k, name, _)| *k == kind && *name == sequence)
        .map(|&(_, _, first)| first)
}

/// The number a frame file is named by (`000027.jpg` → 27), if its stem is all digits.
fn frame_number(frame: &Path) -> Option<u64> {
    let stem = frame.file_stem()?.to_str()?;
    if stem.is_empty() || !stem.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    stem.parse().ok()
}

/// `first.jpg` or `first.jpg to last.jpg`.
fn span_of(frames: &[PathBuf]) -> String {
    match frames {
        [] => String::new(),
        [one] => file_name(one),
        [first, .., last] => format!("{} to {}", file_name(first), file_name(last)),
    }
}

/// Frames are matched to annotation rows by their order, so where every frame is named by a number (`00001.jpg`,
/// as in every benchmark here) the numbers must run on without a gap or a repeat: a missing or renamed frame
/// would otherwise shift every later frame onto the next row's box without a word. Names that are not all
/// numbers are taken in their order as they are.
pub fn check_numbering(dir: &Path, frames: &[PathBuf]) -> Result<()> {
    let numbers: Option<Vec<u64>> = frames.iter().map(|f| frame_number(f)).collect();
    let Some(numbers) = numbers else {
        return Ok(());
    };
    for (i, pair) in numbers.windows(2).enumerate() {
        // Sorted by value (`natural_cmp`), so next ≥ prev; saturating, so that no name can overflow.
        let (prev, next) = (pair[0], pair[1]);
        if next == prev.saturating_add(1) && next != prev {
            continue;
        }
        let what = if next <= prev {
            "two frames with the same number".to_string()
        } else if next == prev.saturating_add(2) {
            format!("frame number {} is missing", prev + 1)
        } else {
            format!("frame numbers {} to {} are missing", prev + 1, next - 1)
        };
        return Err(DataError::format(
            dir,
            format!(
                "{} follows {}: {what}, and frames are matched to the annotation's rows in order (row {} would get \
                 frame {})",
                file_name(&frames[i + 1]),
                file_name(&frames[i]),
                i + 2,
                file_name(&frames[i + 1]),
            ),
        ));
    }
    Ok(())
}

/// UAV123's attribute order in its `att/<seq>.txt` files.
pub const UAV123_ATTRIBUTES: [&str; 12] = [
    "Scale Variation",
    "Aspect Ratio Change",
    "Low Resolution",
    "Fast Motion",
    "Full Occlusion",
    "Partial Occlusion",
    "Out-of-View",
    "Background Clutter",
    "Illumination Variation",
    "Viewpoint Change",
    "Camera Motion",
    "Similar Object",
];

#[cfg(test)]
mod tests {
    use super::*;

    fn paths(names: &[&str]) -> Vec<PathBuf> {
        names.iter().map(|n| PathBuf::from("seq").join(n)).collect()
    }

    #[test]
    fn numbered_frames_must_run_on_without_gaps_or_repeats() {
        let dir = Path::new("seq");
        check_numbering(dir, &paths(&["00001.jpg", "00002.jpg", "00003.jpg"])).unwrap();
        check_numbering(dir, &paths(&["0300.jpg", "0301.jpg"])).unwrap();
        let gap = check_numbering(dir, &paths(&["00001.jpg", "00002.jpg", "00005.jpg"]))
            .unwrap_err()
            .to_string();
        assert!(
            gap.contains("00005.jpg follows 00002.jpg: frame numbers 3 to 4 are missing")
                && gap.contains("row 3 would get frame 00005.jpg"),
            "{gap}"
        );
        let repeat = check_numbering(dir, &paths(&["1.jpg", "1.png", "2.jpg"]))
            .unwrap_err()
            .to_string();
        assert!(
            repeat.contains("two frames with the same number"),
            "{repeat}"
        );
        let one = check_numbering(dir, &paths(&["00001.jpg", "00003.jpg"]))
            .unwrap_err()
            .to_string();
        assert!(one.contains("frame number 2 is missing"), "{one}");
        let huge = format!("{}.jpg", u64::MAX);
        let top = check_numbering(dir, &paths(&[&huge, &huge]))
            .unwrap_err()
            .to_string();
        assert!(top.contains("two frames with the same number"), "{top}");
        // Names that are not all numbers are taken in their order.
        check_numbering(dir, &paths(&["img_a.jpg", "img_c.jpg"])).unwrap();
        check_numbering(dir, &paths(&["00001.jpg", "cover.jpg"])).unwrap();
    }

    #[test]
    fn untracked_frames_are_named() {
        assert_eq!(span_of(&paths(&["00081.jpg"])), "00081.jpg");
        assert_eq!(
            span_of(&paths(&["00081.jpg", "00082.jpg", "00083.jpg"])),
            "00081.jpg to 00083.jpg"
        );
    }
}
