//! Scoring result folders of several trackers on one benchmark (pytracking's analysis step), and the tables and
//! JSON written from the scores.

use std::collections::BTreeMap;

use serde_json::{json, Map, Value};

use crate::benchmarks::{Attributes, Benchmark};
use crate::error::{EvalError, Result};
use crate::measures::{sequence_errors, BoxXywh, Curves, DatasetKind, MeasureError, Scores};
use crate::results::ResultDir;

/// One tracker's scores on a benchmark.
#[derive(Debug, Clone)]
pub struct TrackerReport {
    pub name: String,
    /// Curves averaged over sequences, as fractions.
    pub curves: Curves,
    pub scores: Scores,
    /// Frames per second over the sequences that have time files (`None` when none has).
    pub fps: Option<f64>,
    /// Sequences without a `<seq>_time.txt`, left out of `fps`.
    pub missing_times: Vec<String>,
    /// Sequences whose `<seq>_time.txt` has not one time per result row (a cut-short or foreign file), left
    /// out of `fps`: its frames per second would be of other frames than those scored.
    pub unmatched_times: Vec<String>,
    /// Per-sequence curves (fractions), in the benchmark's sequence order.
    pub sequence_curves: BTreeMap<String, Curves>,
    /// What scoring did to a sequence beyond the plain measures (results padded or cut to the annotation's
    /// length, invalid annotation rows), in the benchmark's sequence order.
    pub notes: Vec<SequenceNote>,
}

impl TrackerReport {
    /// Whether some sequences were left out of `fps` (no time file, or one that does not fit the results).
    pub fn fps_is_partial(&self) -> bool {
        !self.missing_times.is_empty() || !self.unmatched_times.is_empty()
    }
}

/// A per-sequence remark of the scoring, for the user to see next to the scores.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceNote {
    pub sequence: String,
    pub message: String,
}

/// How a results file's length was made to fit its annotation, as pytracking does: longer results are cut,
/// shorter ones padded with zero boxes (which score as misses). `None` when the lengths agree.
pub fn length_note(result_rows: usize, anno_rows: usize) -> Option<String> {
    use std::cmp::Ordering;
    match result_rows.cmp(&anno_rows) {
        Ordering::Equal => None,
        Ordering::Greater => Some(format!(
            "{result_rows} result rows for {anno_rows} annotation rows: cut to {anno_rows}"
        )),
        Ordering::Less => Some(format!(
            "{result_rows} result rows for {anno_rows} annotation rows: padded with {} zero boxes (misses)",
            anno_rows - result_rows
        )),
    }
}

/// Every tracker's mean curves over the sequences that have one attribute.
#[derive(Debug, Clone)]
pub struct AttributeCurves {
    pub name: String,
    /// How many sequences have the attribute.
    pub sequences: usize,
    /// (tracker name, mean curves), in the report's tracker order.
    pub trackers: Vec<(String, Curves)>,
}

/// Scores of several trackers on one benchmark.
#[derive(Debug, Clone)]
pub struct Report {
    pub benchmark: String,
    pub sequences: Vec<String>,
    /// In the order the trackers were given.
    pub trackers: Vec<TrackerReport>,
}

fn with_row_context(
    err: MeasureError,
    pred_path: &std::path::Path,
    anno_path: &std::path::Path,
) -> EvalError {
    match err {
        MeasureError::NanPrediction { row } | MeasureError::NegativeSize { row } => {
            EvalError::Parse {
                path: pred_path.to_path_buf(),
                line: row + 1,
                message: err.to_string(),
            }
        }
        MeasureError::EmptyPrediction => EvalError::BadFile {
            path: pred_path.to_path_buf(),
            message: err.to_string(),
        },
        MeasureError::EmptyAnnotation | MeasureError::NoValidFrames => EvalError::BadFile {
            path: anno_path.to_path_buf(),
            message: err.to_string(),
        },
        // The prediction's NaN rows were refused above, so the annotation row is the likely cause.
        MeasureError::NanOverlap { row } => EvalError::Parse {
            path: anno_path.to_path_buf(),
            line: row + 1,
            message: format!("{err} (prediction {})", pred_path.display()),
        },
    }
}

/// Score tracker result folders against the benchmark's annotations. A tracker missing a sequence's results is
/// an error naming the file (a partial average would not be comparable with the papers').
pub fn score_trackers(bench: &Benchmark, trackers: &[ResultDir]) -> Result<Report> {
    if bench.sequences.is_empty() {
        return Err(EvalError::Invalid(format!(
            "{} at {} has no sequences",
            bench.kind.title(),
            bench.root.display()
        )));
    }
    crate::results::check_result_names(bench.sequences.iter().map(|s| s.name.as_str()))?;
    let kind = crate::benchmarks::dataset_kind(bench.kind);
    let mut annos: Vec<(String, std::path::PathBuf, Vec<BoxXywh>)> =
        Vec::with_capacity(bench.sequences.len());
    for seq in &bench.sequences {
        annos.push((
            seq.name.clone(),
            seq.anno_path.clone(),
            bench.annotation(seq)?,
        ));
    }
    let mut reports = Vec::with_capacity(trackers.len());
    for tracker in trackers {
        let mut sequence_curves = BTreeMap::new();
        let mut ordered = Vec::with_capacity(annos.len());
        let (mut frames, mut seconds) = (0usize, 0.0f64);
        let mut missing_times = Vec::new();
        let mut unmatched_times = Vec::new();
        let mut notes = Vec::new();
        for (name, anno_path, anno) in &annos {
            let pred_path = tracker.boxes_path(name);
            if !pred_path.is_file() {
                return Err(EvalError::BadFile {
                    path: pred_path,
                    message: format!(
                        "tracker {} has no result for sequence {name}",
                        tracker.name()
                    ),
                });
            }
            let pred = tracker.read_boxes(name)?;
            let errors = sequence_errors(&pred, anno, kind)
                .map_err(|e| with_row_context(e, &pred_path, anno_path))?;
            let curves = Curves::from_errors(&errors);
            ordered.push(curves.clone());
            sequence_curves.insert(name.clone(), curves);
            let mut note = |message: String| {
                notes.push(SequenceNote {
                    sequence: name.clone(),
                    message,
                })
            };
            if let Some(message) = length_note(pred.len(), anno.len()) {
                note(message);
            }
            let invalid = errors.invalid_frames();
            if invalid > 0 {
                note(format!(
                    "{invalid} of {} annotation rows are invalid (NaN or w/h ≤ 0): {}",
                    anno.len(),
                    match kind {
                        DatasetKind::Uav => "misses in success, hits in precision (uav rule)",
                        DatasetKind::Other => "misses in success and precision",
                    }
                ));
            }
            // The times only feed the FPS column: an unreadable file leaves the sequence out of it, as a
            // file of the wrong length does, instead of stopping the scores.
            let times = match tracker.read_times(name) {
                Ok(times) => times,
                Err(e) => {
                    note(format!("{e}: left out of FPS"));
                    unmatched_times.push(name.clone());
                    continue;
                }
            };
            match times {
                Some(times) if times.len() == pred.len() => {
                    frames += times.len();
                    seconds += times.iter().sum::<f64>();
                }
                Some(times) => {
                    note(format!(
                        "{} has {} times for {} result rows: left out of FPS",
                        tracker.times_path(name).display(),
                        times.len(),
                        pred.len()
                    ));
                    unmatched_times.push(name.clone());
                }
                None => missing_times.push(name.clone()),
            }
        }
        let curves = Curves::mean(&ordered).expect("at least one sequence");
        let scores = curves.scores();
        let fps = (frames > 0 && seconds > 0.0).then(|| frames as f64 / seconds);
        reports.push(TrackerReport {
            name: tracker.name(),
            curves,
            scores,
            fps,
            missing_times,
            unmatched_times,
            sequence_curves,
            notes,
        });
    }
    Ok(Report {
        benchmark: bench.kind.title().to_string(),
        sequences: annos.into_iter().map(|(n, _, _)| n).collect(),
        trackers: reports,
    })
}

/// Up to ten names, then how many more.
fn list_some(names: &[String]) -> String {
    let shown: Vec<&str> = names.iter().take(10).map(String::as_str).collect();
    match names.len().saturating_sub(10) {
        0 => shown.join(", "),
        more => format!("{} and {more} more", shown.join(", ")),
    }
}

fn scores_json(s: &Scores) -> Value {
    json!({
        "success_auc": s.success_auc,
        "precision_20px": s.precision_20px,
        "norm_precision_0.2": s.norm_precision_02,
    })
}

impl Report {
    /// `{"trackers": {name: {scores, curves in percent, fps}}, "sequences": {seq: {name: {scores}}}}`.
    pub fn to_json(&self) -> Value {
        let mut trackers = Map::new();
        for t in &self.trackers {
            let pct = t.curves.percent();
            let mut entry = scores_json(&t.scores);
            if let Value::Object(m) = &mut entry {
                m.insert("success_curve".into(), json!(pct.success));
                m.insert("precision_curve".into(), json!(pct.precision));
                m.insert("norm_precision_curve".into(), json!(pct.norm_precision));
                m.insert("fps".into(), json!(t.fps));
                m.insert("fps_missing_time_files".into(), json!(t.missing_times));
                m.insert("fps_unmatched_time_files".into(), json!(t.unmatched_times));
                let notes: Vec<Value> = t
                    .notes
                    .iter()
                    .map(|n| json!({"sequence": n.sequence, "note": n.message}))
                    .collect();
                m.insert("notes".into(), json!(notes));
            }
            trackers.insert(t.name.clone(), entry);
        }
        let mut sequences = Map::new();
        for seq in &self.sequences {
            let mut per = Map::new();
            for t in &self.trackers {
                if let Some(c) = t.sequence_curves.get(seq) {
                    per.insert(t.name.clone(), scores_json(&c.scores()));
                }
            }
            sequences.insert(seq.clone(), Value::Object(per));
        }
        json!({ "benchmark": self.benchmark, "trackers": trackers, "sequences": sequences })
    }

    /// Trackers ordered by success AUC, best first (the order of the papers' tables and legends).
    pub fn ranked(&self) -> Vec<&TrackerReport> {
        let mut v: Vec<&TrackerReport> = self.trackers.iter().collect();
        v.sort_by(|a, b| b.scores.success_auc.total_cmp(&a.scores.success_auc));
        v
    }

    /// A markdown table (aligned, so it reads in a terminal too).
    pub fn markdown_table(&self) -> String {
        let header = [
            "Tracker",
            "Success AUC",
            "Precision @20px",
            "Norm. precision @0.2",
            "FPS",
        ];
        let rows: Vec<[String; 5]> = self
            .ranked()
            .into_iter()
            .map(|t| {
                [
                    t.name.clone(),
                    format!("{:.2}", t.scores.success_auc),
                    format!("{:.2}", t.scores.precision_20px),
                    format!("{:.2}", t.scores.norm_precision_02),
                    match (t.fps, t.fps_is_partial()) {
                        (Some(f), false) => format!("{f:.1}"),
                        (Some(f), true) => format!("{f:.1}*"),
                        (None, _) => "—".into(),
                    },
                ]
            })
            .collect();
        let mut widths: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
        for r in &rows {
            for (w, c) in widths.iter_mut().zip(r) {
                *w = (*w).max(c.chars().count());
            }
        }
        let line = |cells: Vec<String>| {
            let padded: Vec<String> = cells
                .iter()
                .zip(&widths)
                .enumerate()
                .map(|(i, (c, w))| {
                    let pad = w - c.chars().count();
                    if i == 0 {
                        format!("{c}{}", " ".repeat(pad))
                    } else {
                        format!("{}{c}", " ".repeat(pad))
                    }
                })
                .collect();
            format!("| {} |\n", padded.join(" | "))
        };
        let mut out = format!(
            "{} ({} sequences)\n\n",
            self.benchmark,
            self.sequences.len()
        );
        out += &line(header.iter().map(|s| s.to_string()).collect());
        let rule: Vec<String> = widths
            .iter()
            .enumerate()
            .map(|(i, w)| {
                if i == 0 {
                    "-".repeat(*w)
                } else {
                    format!("{}:", "-".repeat(w - 1))
                }
            })
            .collect();
        out += &format!("| {} |\n", rule.join(" | "));
        for r in rows {
            out += &line(r.to_vec());
        }
        out += &self.footnotes();
        out
    }

    /// Below the table: FPS left without time files, then every per-sequence note.
    fn footnotes(&self) -> String {
        let mut out = String::new();
        let n = self.sequences.len();
        for t in &self.trackers {
            if !t.fps_is_partial() {
                continue;
            }
            let with = n - t.missing_times.len() - t.unmatched_times.len();
            let what = if with == 0 {
                "FPS unknown".to_string()
            } else {
                format!("* FPS over {with} of {n} sequences")
            };
            let mut why = Vec::new();
            if !t.missing_times.is_empty() {
                why.push(format!("no _time.txt for {}", list_some(&t.missing_times)));
            }
            if !t.unmatched_times.is_empty() {
                why.push(format!(
                    "a _time.txt whose length differs from the results for {}",
                    list_some(&t.unmatched_times)
                ));
            }
            out += &format!("\n{}: {what}; {}\n", t.name, why.join("; "));
        }
        for t in &self.trackers {
            for note in &t.notes {
                out += &format!("\n{} / {}: {}", t.name, note.sequence, note.message);
            }
            if !t.notes.is_empty() {
                out += "\n";
            }
        }
        out
    }

    /// For each attribute with at least one sequence in this report: its name, sequence count and every
    /// tracker's mean curves over those sequences.
    pub fn attribute_curves(&self, attrs: &Attributes) -> Vec<AttributeCurves> {
        let mut out = Vec::new();
        for (i, name) in attrs.names.iter().enumerate() {
            let seqs: Vec<&String> = self
                .sequences
                .iter()
                .filter(|s| {
                    attrs
                        .flags
                        .get(*s)
                        .and_then(|f| f.get(i))
                        .copied()
                        .unwrap_or(false)
                })
                .collect();
            if seqs.is_empty() {
                continue;
            }
            let per_tracker = self
                .trackers
                .iter()
                .filter_map(|t| {
                    let cs: Vec<Curves> = seqs
                        .iter()
                        .filter_map(|s| t.sequence_curves.get(*s).cloned())
                        .collect();
                    Curves::mean(&cs).map(|c| (t.name.clone(), c))
                })
                .collect();
            out.push(AttributeCurves {
                name: name.clone(),
                sequences: seqs.len(),
                trackers: per_tracker,
            });
        }
        out
    }
}
