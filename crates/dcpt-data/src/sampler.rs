//! Template/search pair sampling over weighted datasets (SPEC §6, OSTrack's "causal" mode).
//!
//! Every sample has its own ChaCha stream seeded from `(seed, epoch, index)`, so a sample is a pure function of
//! those three numbers: batches do not depend on the number of worker threads, and a resumed run sees the same
//! next batches.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::datasets::SequenceDataset;
use crate::error::{DataError, Result};
use crate::processing::{augment_pair, crop_frame, ProcessedPair, ProcessingConfig};

/// Which frames a draw picked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameDraw {
    pub dataset: usize,
    pub sequence: usize,
    pub template_frame: usize,
    pub search_frame: usize,
}

/// Counters of what the sampler threw away (shared by all workers).
#[derive(Debug, Default)]
pub struct SamplerStats {
    pub rejected_crops: AtomicUsize,
    pub unreadable_frames: AtomicUsize,
}

pub struct PairSampler {
    datasets: Vec<Arc<dyn SequenceDataset>>,
    cumulative: Vec<f64>,
    /// Per dataset, the sequences a pair can come from.
    qualified: Vec<Vec<usize>>,
    cfg: ProcessingConfig,
    seed: u64,
    stats: SamplerStats,
}

/// SplitMix64 over (seed, a, b): independent, well mixed per-sample seeds.
pub fn sample_seed(seed: u64, a: u64, b: u64) -> u64 {
    let mut z =
        seed ^ a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_mul(0xD1B5_4A32_D192_ED03);
    for _ in 0..2 {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
    }
    z
}

/// Whether pairs may be drawn from sequence `index` (SPEC §6): a video needs enough frames and more than a
/// few visible ones; an image needs its box visible.
pub fn sequence_qualifies(ds: &dyn SequenceDataset, index: usize, cfg: &ProcessingConfig) -> bool {
    let s = ds.sequence(index);
    if ds.is_video() {
        s.num_frames() >= cfg.min_sequence_frames
            && s.num_visible() > cfg.min_visible_frames_exclusive
    } else {
        s.num_visible() > 0
    }
}

impl PairSampler {
    pub fn new(
        datasets: Vec<(Arc<dyn SequenceDataset>, f64)>,
        cfg: ProcessingConfig,
        seed: u64,
    ) -> Result<Self> {
        cfg.validate()?;
        if datasets.is_empty() {
            return Err(DataError::Config("no datasets given".into()));
        }
        let mut cumulative = Vec::new();
        let mut qualified = Vec::new();
        let mut total = 0.0;
        let mut dss = Vec::new();
        for (ds, ratio) in datasets {
            if !(ratio.is_finite() && ratio > 0.0) {
                return Err(DataError::Config(format!(
                    "dataset {}: ratio {ratio} must be positive",
                    ds.name()
                )));
            }
            let q: Vec<usize> = (0..ds.num_sequences())
                .filter(|&i| sequence_qualifies(ds.as_ref(), i, &cfg))
                .collect();
            if q.is_empty() {
                return Err(DataError::Empty(format!(
                    "dataset {} has no sequence to sample from ({} sequences; video sequences need >= {} \
                     frames and more than {} visible)",
                    ds.name(),
                    ds.num_sequences(),
                    cfg.min_sequence_frames,
                    cfg.min_visible_frames_exclusive
                )));
            }
            total += ratio;
            cumulative.push(total);
            qualified.push(q);
            dss.push(ds);
        }
        for c in &mut cumulative {
            *c /= total;
        }
        Ok(Self {
            datasets: dss,
            cumulative,
            qualified,
            cfg,
            seed,
            stats: SamplerStats::default(),
        })
    }

    pub fn config(&self) -> &ProcessingConfig {
        &self.cfg
    }

    pub fn stats(&self) -> &SamplerStats {
        &self.stats
    }

    pub fn datasets(&self) -> &[Arc<dyn SequenceDataset>] {
        &self.datasets
    }

    /// The RNG of sample `index` of `epoch`.
    pub fn rng_for(&self, epoch: u64, index: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(sample_seed(self.seed, epoch, index))
    }

    /// Picks dataset, sequence and the two frames.
    pub fn draw_frames(&self, rng: &mut impl Rng) -> FrameDraw {
        let u: f64 = rng.random();
        let dataset = self
            .cumulative
            .iter()
            .position(|&c| u < c)
            .unwrap_or(self.cumulative.len() - 1);
        let ds = &self.datasets[dataset];
        let q = &self.qualified[dataset];
        loop {
            let sequence = q[rng.random_range(0..q.len())];
            if !ds.is_video() {
                return FrameDraw {
                    dataset,
                    sequence,
                    template_frame: 0,
                    search_frame: 0,
                };
            }
            let visible = &ds.sequence(sequence).visible;
            if let Some((t, s)) = self.causal_pair(visible, rng) {
                return FrameDraw {
                    dataset,
                    sequence,
                    template_frame: t,
                    search_frame: s,
                };
            }
        }
    }

    /// Template uniformly among visible frames (the last frame excluded: a search frame must follow), search
    /// uniformly among visible frames in (t, t + max_gap + δ]; δ grows with each new template draw that finds
    /// nothing. `None` when the sequence offers no pair (the caller draws another sequence).
    fn causal_pair(&self, visible: &[bool], rng: &mut impl Rng) -> Option<(usize, usize)> {
        let n = visible.len();
        let templates: Vec<usize> = (0..n.saturating_sub(1)).filter(|&i| visible[i]).collect();
        if templates.is_empty() {
            return None;
        }
        let mut delta = 0;
        // With a qualifying sequence the gap reaches the sequence length quickly; the bound stops a sequence whose
        // only visible frames are at its end from looping forever.
        for _ in 0..(n / self.cfg.gap_increment.max(1) + 4) {
            let t = templates[rng.random_range(0..templates.len())];
            let hi = (t + self.cfg.max_gap + delta).min(n - 1);
            let candidates: Vec<usize> = (t + 1..=hi).filter(|&i| visible[i]).collect();
            if !candidates.is_empty() {
                return Some((t, candidates[rng.random_range(0..candidates.len())]));
            }
            delta += self.cfg.gap_increment;
        }
        None
    }

    /// Sample `index` of `epoch`: draws, decodes, crops, rejects and redraws, augments.
    pub fn sample(&self, epoch: u64, index: u64) -> Result<ProcessedPair> {
        let mut rng = self.rng_for(epoch, index);
        let mut last_error = None;
        // For the error when every attempt fails: how many crops were rejected, and the last one.
        let mut rejected = 0usize;
        let mut last_rejected = None;
        let tspec = self.cfg.template_spec();
        let sspec = self.cfg.search_spec();
        for _ in 0..self.cfg.max_attempts {
            let d = self.draw_frames(&mut rng);
            let ds = &self.datasets[d.dataset];
            let seq = ds.sequence(d.sequence);
            let template_img = match ds.load_frame(d.sequence, d.template_frame) {
                Ok(i) => i,
                Err(e) => {
                    self.stats.unreadable_frames.fetch_add(1, Ordering::Relaxed);
                    last_error = Some(e);
                    continue;
                }
            };
            let search_owned;
            let search_img = if d.search_frame == d.template_frame {
                &template_img
            } else {
                match ds.load_frame(d.sequence, d.search_frame) {
                    Ok(i) => {
                        search_owned = i;
                        &search_owned
                    }
                    Err(e) => {
                        self.stats.unreadable_frames.fetch_add(1, Ordering::Relaxed);
                        last_error = Some(e);
                        continue;
                    }
                }
            };
            let patch = self.cfg.patch_size;
            // Only where the crop was: the words are made once, if every attempt fails.
            let mut reject = |frame: usize, img: &RgbImage| {
                self.stats.rejected_crops.fetch_add(1, Ordering::Relaxed);
                rejected += 1;
                last_rejected = Some((d.dataset, d.sequence, frame, img.dimensions()));
            };
            let Some(t) = crop_frame(
                &template_img,
                seq.boxes[d.template_frame],
                &tspec,
                patch,
                &mut rng,
            )?
            else {
                reject(d.template_frame, &template_img);
                continue;
            };
            let Some(s) = crop_frame(
                search_img,
                seq.boxes[d.search_frame],
                &sspec,
                patch,
                &mut rng,
            )?
            else {
                reject(d.search_frame, search_img);
                continue;
            };
            return Ok(augment_pair(&self.cfg, t, s, &mut rng));
        }
        let unreadable = self.cfg.max_attempts - rejected;
        let mut why = Vec::new();
        if let Some((dataset, sequence, frame, (w, h))) = last_rejected {
            let ds = &self.datasets[dataset];
            let seq = ds.sequence(sequence);
            let example = format!(
                "{} sequence {} frame {} box {:?} in a {w}x{h} image",
                ds.name(),
                seq.name,
                frame + 1,
                seq.boxes[frame]
            );
            why.push(format!(
                "{rejected} crops held no image around the box (a box outside its frame, or far smaller than a \
                 pixel of the crop: boxes in another frame's size or normalised to 0..1?), the last: {example}"
            ));
        }
        if let Some(e) = last_error.filter(|_| unreadable > 0) {
            why.push(format!("{unreadable} frames unreadable, the last: {e}"));
        }
        Err(DataError::Empty(format!(
            "sample {index} of epoch {epoch}: no valid pair in {} attempts: {}",
            self.cfg.max_attempts,
            why.join("; ")
        )))
    }
}
