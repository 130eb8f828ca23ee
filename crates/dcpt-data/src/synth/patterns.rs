//! Main's original scenes ([`Scenes::Patterns`](super::Scenes::Patterns)) and their night
//! ([`NightModel::Simple`](super::NightModel::Simple)): a smooth two-colour background with stripes seen by a
//! drifting camera, a two-colour patterned target and two distractors, a striped band and a wall as occluders;
//! night is a blur, a gamma darkening, a colour cast and sensor noise. Kept byte for byte as they were (the
//! quickstart's default, the one its published table was measured on), so any change here shows in
//! `default_scenes_reproduce_mains_bytes`.

use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{band_at, clip_box, draw_shape, gaussian, stream_seed, to_rgb, FrameTruth, Mover};
use crate::night::Affine;

#[derive(Debug, Clone, Copy)]
struct Pattern {
    a: [f32; 3],
    b: [f32; 3],
    periods: (f32, f32),
    kind: u8,
    ellipse: bool,
}

impl Pattern {
    fn random(rng: &mut ChaCha8Rng) -> Self {
        let a = vivid(rng);
        let mut b = vivid(rng);
        // Keep the two colours apart so the pattern is visible after darkening.
        if (0..3).map(|c| (a[c] - b[c]).abs()).sum::<f32>() < 180.0 {
            b = [255.0 - a[0], 255.0 - a[1], 255.0 - a[2]];
        }
        Self {
            a,
            b,
            periods: (rng.random_range(2.0..5.0), rng.random_range(2.0..5.0)),
            kind: rng.random_range(0..3),
            ellipse: rng.random_bool(0.5),
        }
    }

    /// Colour at normalised position (u, v) in [0,1)², or None outside the shape.
    fn colour(&self, u: f32, v: f32) -> Option<[f32; 3]> {
        let (du, dv) = (u - 0.5, v - 0.5);
        if self.ellipse && du * du + dv * dv > 0.25 {
            return None;
        }
        let edge = if self.ellipse {
            (du * du + dv * dv) > 0.19
        } else {
            du.abs() > 0.42 || dv.abs() > 0.42
        };
        if edge {
            return Some([20.0, 20.0, 20.0]);
        }
        let (pu, pv) = self.periods;
        let s = match self.kind {
            0 => ((u * pu).floor() + (v * pv).floor()) as i32 % 2 == 0,
            1 => (u * pu * 2.0).floor() as i32 % 2 == 0,
            _ => ((du * du + dv * dv).sqrt() * pu * 4.0).floor() as i32 % 2 == 0,
        };
        Some(if s { self.a } else { self.b })
    }
}

fn vivid(rng: &mut ChaCha8Rng) -> [f32; 3] {
    let mut c = [0.0f32; 3];
    let hi = rng.random_range(0..3);
    for (k, v) in c.iter_mut().enumerate() {
        *v = if k == hi {
            rng.random_range(200.0..255.0)
        } else {
            rng.random_range(0.0..140.0)
        };
    }
    c
}

/// Background texture: smooth value noise in two colours plus a few stripes, on a canvas larger than the view.
struct Background {
    w: usize,
    h: usize,
    pixels: Vec<[f32; 3]>,
}

impl Background {
    fn random(rng: &mut ChaCha8Rng, w: usize, h: usize) -> Self {
        let cell = 24usize;
        let (gw, gh) = (w / cell + 2, h / cell + 2);
        let grid: Vec<f32> = (0..gw * gh).map(|_| rng.random_range(0.0..1.0)).collect();
        let c0: [f32; 3] = std::array::from_fn(|_| rng.random_range(40.0..150.0));
        let c1: [f32; 3] = std::array::from_fn(|_| rng.random_range(80.0..210.0));
        let stripe_angle: f32 = rng.random_range(0.0..std::f32::consts::PI);
        let stripe_freq: f32 = rng.random_range(0.02..0.08);
        let (sa, ca) = stripe_angle.sin_cos();
        let mut pixels = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f32 / cell as f32, y as f32 / cell as f32);
                let (ix, iy) = (fx as usize, fy as usize);
                let (tx, ty) = (fx - ix as f32, fy - iy as f32);
                let g = |i: usize, j: usize| grid[j * gw + i];
                let n = g(ix, iy) * (1.0 - tx) * (1.0 - ty)
                    + g(ix + 1, iy) * tx * (1.0 - ty)
                    + g(ix, iy + 1) * (1.0 - tx) * ty
                    + g(ix + 1, iy + 1) * tx * ty;
                let stripe = ((x as f32 * ca + y as f32 * sa) * stripe_freq).sin() * 0.15;
                let t = (n + stripe).clamp(0.0, 1.0);
                pixels.push(std::array::from_fn(|c| c0[c] * (1.0 - t) + c1[c] * t));
            }
        }
        Self { w, h, pixels }
    }

    fn at(&self, x: i64, y: i64) -> [f32; 3] {
        let x = x.clamp(0, self.w as i64 - 1) as usize;
        let y = y.clamp(0, self.h as i64 - 1) as usize;
        self.pixels[y * self.w + x]
    }
}

/// Deterministic scene: geometry and day-time rendering depend only on (seed, index).
pub(super) struct Scene {
    width: u32,
    height: u32,
    background: Background,
    camera: (f64, f64),
    camera_vel: (f64, f64),
    target: Mover<Pattern>,
    distractors: Vec<Mover<Pattern>>,
    band: Option<(usize, f64, f64, [f32; 3])>,
    wall: Option<(usize, usize)>,
    rng: ChaCha8Rng,
}

impl Scene {
    pub(super) fn new(
        seed: u64,
        index: usize,
        width: u32,
        height: u32,
        frames: usize,
        size_mul: f64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, index as u64, 1));
        let (w, h) = (width as f64, height as f64);
        let background = Background::random(&mut rng, width as usize * 2, height as usize * 2);
        let target = Mover::random(&mut rng, w, h, size_mul, Pattern::random);
        let distractors = (0..2)
            .map(|_| Mover::random(&mut rng, w, h, size_mul, Pattern::random))
            .collect();
        let band = rng.random_bool(0.7).then(|| {
            let start = rng.random_range(0..frames.max(2) / 2);
            let band_w = target.size.0 * rng.random_range(0.3..0.6);
            let speed = rng.random_range(3.0..6.0) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            (start, band_w, speed, vivid(&mut rng).map(|v| v * 0.5))
        });
        let wall = (frames >= 30 && rng.random_bool(0.5)).then(|| {
            let len = rng.random_range(4..9usize);
            let start = rng.random_range(frames / 3..frames - len - 1);
            (start, len)
        });
        Self {
            width,
            height,
            background,
            camera: (w * 0.5, h * 0.5),
            camera_vel: (rng.random_range(-1.5..1.5), rng.random_range(-1.0..1.0)),
            target,
            distractors,
            band,
            wall,
            rng,
        }
    }

    /// Renders frame `t` (frames must be rendered in order) and advances the scene; also returns where the
    /// frame lies on the background (a whole-pixel shift), for a night camera's lights that stay in place.
    pub(super) fn render(&mut self, t: usize) -> (RgbImage, FrameTruth, Affine) {
        let (w, h) = (self.width as i64, self.height as i64);
        let mut img = RgbImage::new(self.width, self.height);
        let (ox, oy) = (self.camera.0 as i64, self.camera.1 as i64);
        let affine = [1.0, 0.0, ox as f32, 0.0, 1.0, oy as f32];
        for y in 0..h {
            for x in 0..w {
                let c = self.background.at(x + ox, y + oy);
                img.put_pixel(x as u32, y as u32, to_rgb(c));
            }
        }
        let mut others = Vec::new();
        for d in &self.distractors {
            let b = d.bbox(1.0, (0.0, 0.0));
            draw_shape(&mut img, |u, v| d.look.colour(u, v), b, |_, _| false);
            others.push(clip_box(b, w as f64, h as f64).0);
        }
        let tb = self.target.bbox(1.0, (0.0, 0.0));
        let band = band_at(self.band, t, w as f64);
        let hidden = self.wall.is_some_and(|(s, l)| t >= s && t < s + l);
        let occluded = |x: i64, _y: i64| {
            band.is_some_and(|(x0, x1, _)| (x as f64) >= x0 && (x as f64) < x1) || hidden
        };
        let (total, seen) =
            draw_shape(&mut img, |u, v| self.target.look.colour(u, v), tb, occluded);
        if let Some((x0, x1, colour)) = band {
            for y in 0..h {
                for x in (x0.max(0.0) as i64)..(x1.min(w as f64) as i64) {
                    let stripe = if (y / 6) % 2 == 0 { 1.0 } else { 0.8 };
                    img.put_pixel(x as u32, y as u32, to_rgb(colour.map(|c| c * stripe)));
                }
            }
        }
        if hidden {
            // A wall in front of the target, wider than it, textured like the background but darker.
            let (x0, y0) = ((tb[0] - tb[2] * 0.4) as i64, (tb[1] - tb[3] * 0.4) as i64);
            let (x1, y1) = ((tb[0] + tb[2] * 1.4) as i64, (tb[1] + tb[3] * 1.4) as i64);
            for y in y0.max(0)..y1.min(h) {
                for x in x0.max(0)..x1.min(w) {
                    let c = self.background.at(x + ox + 37, y + oy + 53);
                    img.put_pixel(x as u32, y as u32, to_rgb(c.map(|v| v * 0.6)));
                }
            }
        }
        let (bbox, cut) = clip_box(tb, w as f64, h as f64);
        let visible_fraction = if total == 0 || hidden {
            0.0
        } else {
            seen as f64 / total as f64
        };
        // Advance.
        let (fw, fh) = (w as f64, h as f64);
        self.target.step(&mut self.rng, fw, fh);
        for d in &mut self.distractors {
            d.step(&mut self.rng, fw, fh);
        }
        self.camera_vel.0 = (self.camera_vel.0 + self.rng.random_range(-0.2..0.2)).clamp(-2.0, 2.0);
        self.camera_vel.1 = (self.camera_vel.1 + self.rng.random_range(-0.2..0.2)).clamp(-1.5, 1.5);
        self.camera.0 = (self.camera.0 + self.camera_vel.0).clamp(0.0, fw - 1.0);
        self.camera.1 = (self.camera.1 + self.camera_vel.1).clamp(0.0, fh - 1.0);
        (
            img,
            FrameTruth {
                bbox,
                visible_fraction,
                cut_by_image: cut,
                others,
            },
            affine,
        )
    }
}

/// Night rendering of a day frame: blur, gamma darkening, colour cast, sensor noise.
pub(super) fn to_night(img: &RgbImage, rng: &mut ChaCha8Rng, cast: [f32; 3]) -> RgbImage {
    let (w, h) = img.dimensions();
    let mut out = RgbImage::new(w, h);
    let gain = 0.28f32;
    let gamma = 2.2f32;
    // The blurred value is a weighted sum of 9 bytes with integer weights summing to 12, so the darkening curve
    // is tabulated over every possible sum (the same f32 arithmetic as per pixel, a `powf` fewer each time).
    const WEIGHT_SUM: usize = 12;
    let dark_lut: Vec<[f32; 3]> = (0..=255 * WEIGHT_SUM)
        .map(|sum| {
            let v = sum as f32 / WEIGHT_SUM as f32 / 255.0;
            std::array::from_fn(|c| v.powf(gamma) * gain * cast[c] * 255.0)
        })
        .collect();
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0usize; 3];
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let xx = (x as i64 + dx).clamp(0, w as i64 - 1) as u32;
                    let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as u32;
                    let p = img.get_pixel(xx, yy).0;
                    let wgt = if dx == 0 && dy == 0 { 4 } else { 1 };
                    for c in 0..3 {
                        acc[c] += p[c] as usize * wgt;
                    }
                }
            }
            let mut px = [0u8; 3];
            for c in 0..3 {
                let dark = dark_lut[acc[c]][c];
                // Shot noise grows with the signal, read noise is constant.
                let sigma = 2.5 + 0.15 * dark;
                let noise = gaussian(rng) * sigma;
                px[c] = (dark + noise + 3.0).clamp(0.0, 255.0) as u8;
            }
            out.put_pixel(x, y, Rgb(px));
        }
    }
    out
}

pub(super) fn night_cast(rng: &mut ChaCha8Rng) -> [f32; 3] {
    if rng.random_bool(0.5) {
        [1.25, 0.95, 0.6] // sodium street light
    } else {
        [0.75, 0.9, 1.3] // blue moonlight
    }
}
