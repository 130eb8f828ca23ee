//! Batches of processed pairs, produced on worker threads ahead of the consumer.
//!
//! A producer thread builds batch after batch on a private rayon pool (`num_workers` threads decode and crop the
//! samples of a batch in parallel) and hands them over a bounded channel, so up to `prefetch` batches wait
//! ready while the training step runs. Batch `b` of epoch `e` holds samples `b·B .. (b+1)·B` of that epoch, each
//! a pure function of `(seed, e, index)`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::datasets::SequenceDataset;
use crate::error::{DataError, Result};
use crate::processing::{ProcessedPair, ProcessingConfig};
use crate::sampler::PairSampler;

/// One training batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// `(B, 3, template_size, template_size)`, normalised.
    pub template: Tensor,
    /// `(B, 3, search_size, search_size)`, normalised.
    pub search: Tensor,
    /// `(B, 4)` normalised `x, y, w, h` of the target in search-crop coordinates (not clamped).
    pub search_boxes: Tensor,
    /// `(B, 4)` the same for the template crop.
    pub template_boxes: Tensor,
}

pub struct Loader {
    sampler: Arc<PairSampler>,
    batch_size: usize,
    samples_per_epoch: usize,
    pool: Arc<rayon::ThreadPool>,
    device: Device,
    prefetch: usize,
}

impl Loader {
    pub fn new(
        datasets: Vec<(Arc<dyn SequenceDataset>, f64)>,
        processing: ProcessingConfig,
        batch_size: usize,
        samples_per_epoch: usize,
        seed: u64,
        num_workers: usize,
        device: Device,
    ) -> Result<Self> {
        if batch_size == 0 || samples_per_epoch < batch_size {
            return Err(DataError::Config(format!(
                "batch size {batch_size} must be positive and at most samples per epoch {samples_per_epoch}"
            )));
        }
        let sampler = Arc::new(PairSampler::new(datasets, processing, seed)?);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(num_workers.max(1))
            .thread_name(|i| format!("dcpt-data-{i}"))
            .build()
            .map_err(|e| DataError::Config(format!("cannot start data workers: {e}")))?;
        Ok(Self {
            sampler,
            batch_size,
            samples_per_epoch,
            pool: Arc::new(pool),
            device,
            prefetch: 4,
        })
    }

    /// How many batches wait ready ahead of the consumer (default 4).
    pub fn with_prefetch(mut self, prefetch: usize) -> Self {
        self.prefetch = prefetch.max(1);
        self
    }

    pub fn sampler(&self) -> &PairSampler {
        &self.sampler
    }

    pub fn batches_per_epoch(&self) -> usize {
        self.samples_per_epoch / self.batch_size
    }

    /// Batch `b` of `epoch`, built on the worker pool (no prefetching).
    pub fn batch(&self, epoch: usize, b: usize) -> Result<Batch> {
        build_batch(
            &self.sampler,
            &self.pool,
            epoch as u64,
            b,
            self.batch_size,
            &self.device,
        )
    }

    /// The batches of `epoch` in order, produced ahead on the workers.
    pub fn epoch(&self, epoch: usize) -> EpochIter {
        let (tx, rx) = sync_channel(self.prefetch);
        let stop = Arc::new(AtomicBool::new(false));
        let (sampler, pool, device) =
            (self.sampler.clone(), self.pool.clone(), self.device.clone());
        let (n, bs, stop2) = (self.batches_per_epoch(), self.batch_size, stop.clone());
        let handle = std::thread::Builder::new()
            .name("dcpt-data-producer".into())
            .spawn(move || {
                for b in 0..n {
                    if stop2.load(Ordering::Relaxed) {
                        break;
                    }
                    let batch = build_batch(&sampler, &pool, epoch as u64, b, bs, &device);
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        break;
                    }
                }
            })
            .ok();
        EpochIter {
            rx,
            stop,
            handle,
            remaining: n,
        }
    }
}

fn build_batch(
    sampler: &PairSampler,
    pool: &rayon::ThreadPool,
    epoch: u64,
    b: usize,
    bs: usize,
    device: &Device,
) -> Result<Batch> {
    let pairs: Vec<ProcessedPair> = pool.install(|| {
        (0..bs)
            .into_par_iter()
            .map(|i| sampler.sample(epoch, (b * bs + i) as u64))
            .collect::<Result<Vec<_>>>()
    })?;
    let cfg = sampler.config();
    let (ts, ss) = (cfg.template_size as usize, cfg.search_size as usize);
    let mut template = Vec::with_capacity(bs * 3 * ts * ts);
    let mut search = Vec::with_capacity(bs * 3 * ss * ss);
    let mut sboxes = Vec::with_capacity(bs * 4);
    let mut tboxes = Vec::with_capacity(bs * 4);
    for p in pairs {
        template.extend_from_slice(&p.template);
        search.extend_from_slice(&p.search);
        sboxes.extend_from_slice(&p.search_box);
        tboxes.extend_from_slice(&p.template_box);
    }
    Ok(Batch {
        template: Tensor::from_vec(template, (bs, 3, ts, ts), device)?,
        search: Tensor::from_vec(search, (bs, 3, ss, ss), device)?,
        search_boxes: Tensor::from_vec(sboxes, (bs, 4), device)?,
        template_boxes: Tensor::from_vec(tboxes, (bs, 4), device)?,
    })
}

/// Iterator over one epoch's batches; dropping it stops the producer.
pub struct EpochIter {
    rx: Receiver<Result<Batch>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
    remaining: usize,
}

impl Iterator for EpochIter {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.remaining == 0 {
            return None;
        }
        match self.rx.recv() {
            Ok(r) => {
                self.remaining = if r.is_err() { 0 } else { self.remaining - 1 };
                Some(r)
            }
            Err(_) => {
                self.remaining = 0;
                if self.handle.is_none() {
                    Some(Err(DataError::Config(
                        "cannot start the data producer thread".into(),
                    )))
                } else {
                    Some(Err(DataError::Config(
                        "the data producer stopped unexpectedly".into(),
                    )))
                }
            }
        }
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (0, Some(self.remaining))
    }
}

impl Drop for EpochIter {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Drain so a producer blocked on a full channel can observe the stop flag and exit.
        while self.rx.try_recv().is_ok() {}
        if let Some(h) = self.handle.take() {
            drop(h);
        }
    }
}
