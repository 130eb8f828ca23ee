//! Training data for the trainer: `--data FORMAT[/SPLIT]=DIR[:RATIO]` specifications and the dcpt-data loader
//! as a [`BatchSource`].

use std::path::PathBuf;
use std::sync::Arc;

use candle_core::Device;
use dcpt_data::{dataset_from_spec, EpochIter, Loader, ProcessingConfig, SequenceDataset};
use dcpt_model::DcptConfig;

use crate::actor::TrainBatch;
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::trainer::BatchSource;

/// One training dataset: its format (as `dcpt data` names them), an optional format-specific split, its root
/// folder and its sampling ratio.
#[derive(Debug, Clone, PartialEq)]
pub struct DataSpec {
    pub format: String,
    pub split: Option<String>,
    pub root: PathBuf,
    pub ratio: f64,
}

impl std::str::FromStr for DataSpec {
    type Err = TrainError;

    /// `got10k=/data/got10k`, `got10k/vottrain=/data/got10k:1`, `bdd100k-night=/data/bdd:4`.
    fn from_str(s: &str) -> Result<Self> {
        let bad = |why: &str| {
            TrainError::Usage(format!("--data `{s}`: {why}; expected FORMAT[/SPLIT]=DIR[:RATIO], e.g. got10k=/data/got10k:1"))
        };
        let (name, rest) = s.split_once('=').ok_or_else(|| bad("no `=`"))?;
        let (format, split) = match name.split_once('/') {
            Some((f, sp)) if !sp.is_empty() => (f, Some(sp.to_string())),
            Some(_) => return Err(bad("empty split after `/`")),
            None => (name, None),
        };
        if format.is_empty() {
            return Err(bad("empty dataset format"));
        }
        // The ratio is whatever follows the last `:` when it is a number, so folders with `:` still work.
        let (root, ratio) = match rest.rsplit_once(':') {
            Some((dir, r)) if r.parse::<f64>().is_ok() => (dir, r.parse::<f64>().unwrap_or(1.0)),
            _ => (rest, 1.0),
        };
        if root.is_empty() {
            return Err(bad("empty folder"));
        }
        if !(ratio > 0.0 && ratio.is_finite()) {
            return Err(bad("the ratio must be a positive number"));
        }
        Ok(Self {
            format: format.to_string(),
            split,
            root: PathBuf::from(root),
            ratio,
        })
    }
}

impl std::fmt::Display for DataSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.format)?;
        if let Some(s) = &self.split {
            write!(f, "/{s}")?;
        }
        write!(f, "={}:{}", self.root.display(), self.ratio)
    }
}

/// `[data]` keys that the pipeline takes from another table so that the crops always fit the network.
const DATA_KEYS_SET_ELSEWHERE: [(&str, &str); 5] = [
    ("template_size", "model"),
    ("search_size", "model"),
    ("patch_size", "model"),
    ("template_factor", "tracker"),
    ("search_factor", "tracker"),
];

/// The pipeline settings: the config's `[data]` table (every key optional, paper defaults), with crop sizes,
/// factors and the patch size taken from `[model]` and `[tracker]` so the crops always fit the network. Every
/// key is checked (unknown, set elsewhere, wrong type, out of range) and an error names the file, the line and
/// the key.
pub fn processing_config(cfg: &DcptConfig, origin: &str) -> Result<ProcessingConfig> {
    let err = |key: &str, message: String| TrainError::Config {
        origin: origin.into(),
        message: format!("{}[data] {message}", cfg.line_prefix(&["data", key])),
    };
    let mut merged = toml::Table::try_from(ProcessingConfig::default())
        .map_err(|e| err("", format!("cannot represent the defaults: {e}")))?;
    if let Some(value) = cfg.other.get("data") {
        let table = value.as_table().ok_or_else(|| TrainError::Config {
            origin: origin.into(),
            message: "`data` must be a table".into(),
        })?;
        for (key, value) in table {
            if let Some((_, owner)) = DATA_KEYS_SET_ELSEWHERE.iter().find(|(k, _)| k == key) {
                return Err(err(
                    key,
                    format!("`{key}` is taken from [{owner}] (the crops must fit the network); set it there"),
                ));
            }
            // `merged` holds exactly the known keys: every field is serialised, and only known keys are added.
            if !merged.contains_key(key) {
                let expected: Vec<&str> = merged
                    .keys()
                    .map(String::as_str)
                    .filter(|k| !DATA_KEYS_SET_ELSEWHERE.iter().any(|(e, _)| e == k))
                    .collect();
                return Err(err(
                    key,
                    format!(
                        "unknown key `{key}`; expected one of {}",
                        expected.join(", ")
                    ),
                ));
            }
            // One key at a time (the defaults fill the rest), so that a type error names its key and line.
            toml::Value::Table(toml::Table::from_iter([(key.clone(), value.clone())]))
                .try_into::<ProcessingConfig>()
                .map_err(|e| err(key, format!("`{key}`: {}", e.message())))?;
            merged.insert(key.clone(), value.clone());
        }
    }
    let mut p: ProcessingConfig = toml::Value::Table(merged)
        .try_into()
        .map_err(|e: toml::de::Error| err("", e.message().to_string()))?;
    p.template_size = cfg.model.template_size as u32;
    p.search_size = cfg.model.search_size as u32;
    p.patch_size = cfg.model.patch_size as u32;
    p.template_factor = cfg.tracker.template_factor;
    p.search_factor = cfg.tracker.search_factor;
    p.validate().map_err(|e| match e {
        dcpt_data::DataError::ConfigField { key, message } => {
            err(key, format!("`{key}` {message}"))
        }
        other => err("", other.to_string()),
    })?;
    Ok(p)
}

/// The dcpt-data loader, batch `b` of epoch `e` being a pure function of `(seed, e, b)`. An epoch started at
/// its beginning is prefetched on worker threads; one resumed in the middle builds its remaining batches on
/// demand (still on the worker pool), which gives the same batches.
pub struct LoaderSource {
    loader: Loader,
    /// Per `--data` source, what its loader left out.
    load_reports: Vec<(String, dcpt_data::LoadReport)>,
    epoch: usize,
    next: usize,
    prefetched: Option<EpochIter>,
}

impl LoaderSource {
    pub fn new(
        specs: &[DataSpec],
        cfg: &DcptConfig,
        train: &TrainConfig,
        workers: usize,
        origin: &str,
    ) -> Result<Self> {
        if specs.is_empty() {
            return Err(TrainError::Usage(
                "no training data: pass at least one --data FORMAT=DIR[:RATIO]".into(),
            ));
        }
        let mut datasets: Vec<(Arc<dyn SequenceDataset>, f64)> = Vec::with_capacity(specs.len());
        let mut load_reports = Vec::with_capacity(specs.len());
        for spec in specs {
            let ds = dataset_from_spec(&spec.format, &spec.root, spec.split.as_deref())?;
            load_reports.push((spec.to_string(), ds.report().clone()));
            datasets.push((ds, spec.ratio));
        }
        let processing = processing_config(cfg, origin)?;
        let samples = train.steps_per_epoch() * train.effective_batch();
        let loader = Loader::new(
            datasets,
            processing,
            train.batch_size,
            samples,
            train.seed,
            workers,
            Device::Cpu,
        )
        .map_err(|e| match e {
            // Nothing left to sample from: what the readers skipped is why, so it goes with the error.
            dcpt_data::DataError::Empty(message) => {
                let skips = skip_lines(&load_reports);
                if skips.is_empty() {
                    dcpt_data::DataError::Empty(message)
                } else {
                    dcpt_data::DataError::Empty(format!(
                        "{message}; what the readers left out:\n{}",
                        skips.join("\n")
                    ))
                }
            }
            e => e,
        })?;
        Ok(Self {
            loader,
            load_reports,
            epoch: 0,
            next: 0,
            prefetched: None,
        })
    }

    pub fn loader(&self) -> &Loader {
        &self.loader
    }

    /// What was skipped, for `run.json` and the console: per data source the loader's counted skips and first
    /// occurrences, and the sampler's redraws (frames that failed to decode, crops that were all padding) so far
    /// in this process.
    pub fn data_report(&self) -> serde_json::Value {
        let sources: Vec<serde_json::Value> = self
            .load_reports
            .iter()
            .map(|(spec, r)| {
                serde_json::json!({
                    "data": spec,
                    "skipped": r.skips,
                    "first_occurrences": r.examples,
                })
            })
            .collect();
        let stats = self.loader.sampler().stats();
        serde_json::json!({
            "sources": sources,
            "sampler": {
                "unreadable_frames_redrawn": stats.unreadable_frames.load(std::sync::atomic::Ordering::Relaxed),
                "rejected_crops_redrawn": stats.rejected_crops.load(std::sync::atomic::Ordering::Relaxed),
            },
        })
    }

    /// The load skips as lines for the console (nothing when nothing was skipped).
    pub fn skip_lines(&self) -> Vec<String> {
        skip_lines(&self.load_reports)
    }
}

fn skip_lines(load_reports: &[(String, dcpt_data::LoadReport)]) -> Vec<String> {
    let mut out = Vec::new();
    for (spec, r) in load_reports {
        if r.skips.is_empty() {
            continue;
        }
        out.push(format!("{spec}: skipped {} items", r.total_skipped()));
        for (reason, count) in &r.skips {
            out.push(format!("  {count:>8}  {reason}"));
        }
        for e in r.examples.iter().take(5) {
            out.push(format!("  e.g. {e}"));
        }
    }
    out
}

impl BatchSource for LoaderSource {
    fn start_epoch(&mut self, epoch: usize, first_batch: usize) -> Result<()> {
        self.epoch = epoch;
        self.next = first_batch;
        self.prefetched = (first_batch == 0).then(|| self.loader.epoch(epoch));
        Ok(())
    }

    fn next_batch(&mut self) -> Result<TrainBatch> {
        let batch = match &mut self.prefetched {
            Some(iter) => iter.next().ok_or_else(|| {
                TrainError::Usage(format!(
                    "the data loader ran out of batches in epoch {}",
                    self.epoch
                ))
            })??,
            None => self.loader.batch(self.epoch, self.next)?,
        };
        self.next += 1;
        Ok(TrainBatch {
            template: batch.template,
            search: batch.search,
            search_boxes: batch.search_boxes,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn data_specs_parse() {
        let s: DataSpec = "got10k/vottrain=/data/got:4".parse().unwrap();
        assert_eq!(s.format, "got10k");
        assert_eq!(s.split.as_deref(), Some("vottrain"));
        assert_eq!(s.root, PathBuf::from("/data/got"));
        assert_eq!(s.ratio, 4.0);
        let s: DataSpec = "lasot=C:/x".parse().unwrap();
        assert_eq!((s.root.to_str().unwrap(), s.ratio), ("C:/x", 1.0));
        assert_eq!(s.to_string(), "lasot=C:/x:1");
        for bad in [
            "got10k",
            "=dir",
            "got10k=",
            "got10k=/d:0",
            "got10k=/d:-1",
            "got10k/=/d",
        ] {
            let e = bad.parse::<DataSpec>().unwrap_err().to_string();
            assert!(e.contains("FORMAT[/SPLIT]=DIR[:RATIO]"), "{bad}: {e}");
        }
    }

    #[test]
    fn processing_follows_the_model() {
        let cfg = DcptConfig::from_toml_str(
            "[model]\npatch_size = 16\nembed_dim = 64\ndepth = 1\nnum_heads = 4\nmlp_ratio = 4.0\ntemplate_size = 64\n\
             search_size = 128\nhead_channels = 64\ndcp_channels = 16\nmae_grid = 14\ndrop_path_rate = 0.1\n\
             [data]\nflip_prob = 0.0\n",
            std::path::Path::new("t.toml"),
        )
        .unwrap();
        let p = processing_config(&cfg, "t.toml").unwrap();
        assert_eq!(
            (p.template_size, p.search_size, p.flip_prob),
            (64, 128, 0.0)
        );
        assert_eq!(p.search_scale_jitter, 0.25);
    }

    fn data_error(data: &str) -> String {
        let text = format!("[model]\npatch_size = 16\nembed_dim = 64\ndepth = 1\nnum_heads = 4\nmlp_ratio = 4.0\n\
             template_size = 64\nsearch_size = 128\nhead_channels = 64\ndcp_channels = 16\nmae_grid = 14\n\
             drop_path_rate = 0.1\n[data]\n{data}");
        let cfg = DcptConfig::from_toml_str(&text, std::path::Path::new("t.toml")).unwrap();
        processing_config(&cfg, "t.toml").unwrap_err().to_string()
    }

    #[test]
    fn unknown_data_keys_are_refused_with_file_line_and_key() {
        let msg = data_error("flip_prob = 0.5\nsearch_centre_jitter = 2.25\n");
        assert!(
            msg.contains(
                "t.toml: line 15: [data] unknown key `search_centre_jitter`; expected one of"
            ) && msg.contains("search_center_jitter"),
            "{msg}"
        );
        let msg = data_error("search_size = 320\n");
        assert!(
            msg.contains("line 14: [data] `search_size` is taken from [model]"),
            "{msg}"
        );
        let msg = data_error("search_factor = 3.0\n");
        assert!(msg.contains("taken from [tracker]"), "{msg}");
        let msg = data_error("\nflip_prob = \"often\"\n");
        assert!(msg.contains("line 15: [data] `flip_prob`"), "{msg}");
    }

    #[test]
    fn data_values_are_range_checked_with_line_and_key() {
        for (data, key) in [
            ("flip_prob = 1.5\n", "flip_prob"),
            ("search_center_jitter = nan\n", "search_center_jitter"),
            ("search_scale_jitter = -0.25\n", "search_scale_jitter"),
            ("brightness_jitter = 3.0\n", "brightness_jitter"),
            ("max_attempts = 0\n", "max_attempts"),
            ("min_sequence_frames = 1\n", "min_sequence_frames"),
        ] {
            let msg = data_error(data);
            assert!(
                msg.contains(&format!("t.toml: line 14: [data] `{key}`")),
                "{data}: {msg}"
            );
        }
    }
}
