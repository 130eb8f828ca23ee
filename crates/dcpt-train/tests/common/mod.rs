//! A deterministic in-memory batch source for the trainer tests: a bright square with a darker border on a
//! noisy background; the template shows it centred, the search crop somewhere else at another size.

#![allow(dead_code)]

use candle_core::{Device, Tensor};
use dcpt_train::{BatchSource, TrainBatch};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub struct Squares {
    pub seed: u64,
    pub batch: usize,
    pub template: usize,
    pub search: usize,
    epoch: usize,
    next: usize,
    /// Micro-batch index (within any epoch) whose search crops are NaN, to test the non-finite stop.
    pub poison_at: Option<(usize, usize)>,
}

impl Squares {
    pub fn new(seed: u64, batch: usize, template: usize, search: usize) -> Self {
        Self {
            seed,
            batch,
            template,
            search,
            epoch: 0,
            next: 0,
            poison_at: None,
        }
    }
}

fn draw(img: &mut [f32], size: usize, x0: f32, y0: f32, w: f32, h: f32, rng: &mut ChaCha8Rng) {
    for c in 0..3 {
        for y in 0..size {
            for x in 0..size {
                let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
                let inside = fx >= x0 && fx < x0 + w && fy >= y0 && fy < y0 + h;
                let noise: f32 = rng.random::<f32>() * 0.4 - 0.2;
                img[c * size * size + y * size + x] =
                    if inside { 1.5 + noise } else { -0.5 + noise };
            }
        }
    }
}

impl BatchSource for Squares {
    fn start_epoch(&mut self, epoch: usize, first_batch: usize) -> dcpt_train::Result<()> {
        self.epoch = epoch;
        self.next = first_batch;
        Ok(())
    }

    fn next_batch(&mut self) -> dcpt_train::Result<TrainBatch> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(((self.epoch as u64) << 32) | self.next as u64);
        let (t, s, b) = (self.template, self.search, self.batch);
        let mut templates = vec![0f32; b * 3 * t * t];
        let mut searches = vec![0f32; b * 3 * s * s];
        let mut boxes = Vec::with_capacity(b * 4);
        for i in 0..b {
            let side = t as f32 * 0.5;
            draw(
                &mut templates[i * 3 * t * t..(i + 1) * 3 * t * t],
                t,
                side * 0.5,
                side * 0.5,
                side,
                side,
                &mut rng,
            );
            let w = s as f32 * rng.random_range(0.15..0.4);
            let h = s as f32 * rng.random_range(0.15..0.4);
            let x = rng.random_range(0.0..(s as f32 - w));
            let y = rng.random_range(0.0..(s as f32 - h));
            draw(
                &mut searches[i * 3 * s * s..(i + 1) * 3 * s * s],
                s,
                x,
                y,
                w,
                h,
                &mut rng,
            );
            boxes.extend([x / s as f32, y / s as f32, w / s as f32, h / s as f32]);
        }
        if self.poison_at == Some((self.epoch, self.next)) {
            searches.iter_mut().for_each(|v| *v = f32::NAN);
        }
        self.next += 1;
        Ok(TrainBatch {
            template: Tensor::from_vec(templates, (b, 3, t, t), &Device::Cpu)?,
            search: Tensor::from_vec(searches, (b, 3, s, s), &Device::Cpu)?,
            search_boxes: Tensor::from_vec(boxes, (b, 4), &Device::Cpu)?,
        })
    }
}
