//! Generated tracking data in the real on-disk formats, for tests, the quickstart and evaluation checks.
//!
//! Each sequence is a scene: a textured background seen by a drifting camera, one target (a two-colour
//! patterned ellipse or rectangle whose pattern scales with it) moving smoothly with changing scale, two
//! distractors with other patterns, a band that slides across and partly occludes the target, and in some
//! sequences a wall that hides the target completely for a stretch. The geometry comes only from
//! `(seed, sequence)`, so `--night` renders exactly the same scenes, then darkens them with a gamma curve, adds a
//! colour cast, blur and sensor noise.
//!
//! Formats written:
//! * `got10k`: `train/list.txt`, `train/GOT-10k_Train_NNNNNN/{00000001.jpg…, groundtruth.txt, absence.label,
//!   cover.label (0–8 visible eighths), cut_by_image.label, meta_info.ini}`.
//! * `lasot`: `<class>/<class>-<n>/{img/…, groundtruth.txt, full_occlusion.txt, out_of_view.txt, nlp.txt}`,
//!   named after the first entries of the official train split so `--split train` finds them; hidden frames
//!   have a `0,0,0,0` box as in LaSOT.
//! * `uavdark135`: `data_seq/<seq>/00001.jpg…` and `anno/<seq>.txt` (`x,y,w,h`, comma separated, `NaN` rows where
//!   the target is hidden).
//! * `bdd100k-night`: the official layout, `images/100k/train/<name>.jpg` and
//!   `labels/bdd100k_labels_images_train.json`; every 5th frame of each scene is one image with all its objects
//!   labelled, plus a lane `poly2d` label. Most images are tagged and rendered `night`, every fourth `daytime`
//!   (so the night filter has something to remove); objects are scaled up so most boxes pass the 50 px rule.

use std::io::Write;
use std::path::{Path, PathBuf};

use image::{codecs::jpeg::JpegEncoder, Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::{DataError, Result};

const LASOT_TRAIN: &str = include_str!("../data_specs/lasot_train_split.txt");

/// Output formats of [`write_dataset`].
pub const SYNTH_FORMATS: &[&str] = &["got10k", "lasot", "bdd100k-night", "uavdark135"];

#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub format: String,
    pub out: PathBuf,
    pub night: bool,
    pub sequences: usize,
    pub frames: usize,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
}

impl SynthConfig {
    pub fn new(format: &str, out: &Path) -> Self {
        Self {
            format: format.to_string(),
            out: out.to_path_buf(),
            night: false,
            sequences: 8,
            frames: 60,
            seed: 0,
            width: 320,
            height: 240,
        }
    }
}

/// What [`write_dataset`] wrote.
#[derive(Debug, Clone, Default)]
pub struct SynthSummary {
    pub sequences: usize,
    pub images: usize,
    pub boxes: usize,
}

/// The rendered truth of one frame.
#[derive(Debug, Clone)]
pub struct FrameTruth {
    /// Target box `x, y, w, h`, clipped to the image.
    pub bbox: [f64; 4],
    /// Fraction of the target's pixels that can be seen (0 when hidden).
    pub visible_fraction: f64,
    /// Whether the box was cut by the image border.
    pub cut_by_image: bool,
    /// Distractor boxes (labelled as extra objects in image formats).
    pub others: Vec<[f64; 4]>,
}

/// Smallest frame side: the target and its distractors need room to move.
pub const SYNTH_MIN_SIDE: u32 = 64;
/// Largest frame side (4K): beyond it a generated frame only costs memory and time.
pub const SYNTH_MAX_SIDE: u32 = 4096;

pub fn write_dataset(cfg: &SynthConfig) -> Result<SynthSummary> {
    if !SYNTH_FORMATS.contains(&cfg.format.as_str()) {
        return Err(DataError::Config(format!(
            "unknown synth format {:?}; known: {}",
            cfg.format,
            SYNTH_FORMATS.join(", ")
        )));
    }
    let sides = SYNTH_MIN_SIDE..=SYNTH_MAX_SIDE;
    for (what, value, ok) in [
        ("sequences", cfg.sequences, cfg.sequences >= 1),
        ("frames per sequence", cfg.frames, cfg.frames >= 2),
        (
            "frame width",
            cfg.width as usize,
            sides.contains(&cfg.width),
        ),
        (
            "frame height",
            cfg.height as usize,
            sides.contains(&cfg.height),
        ),
    ] {
        if !ok {
            return Err(DataError::Config(format!(
                "synth: {what} is {value}; expected at least 1 sequence, at least 2 frames, and frame sides from \
                 {SYNTH_MIN_SIDE} to {SYNTH_MAX_SIDE} pixels"
            )));
        }
    }
    if cfg.out.exists() {
        let non_empty = std::fs::read_dir(&cfg.out)
            .map_err(|e| DataError::io(&cfg.out, e))?
            .next()
            .is_some();
        if non_empty {
            return Err(DataError::format(
                &cfg.out,
                "output folder exists and is not empty; choose a new folder",
            ));
        }
    }
    mkdir(&cfg.out)?;
    match cfg.format.as_str() {
        "got10k" => write_got10k(cfg),
        "lasot" => write_lasot(cfg),
        "uavdark135" => write_uavdark(cfg),
        _ => write_bdd(cfg),
    }
}

// ---- scenes ----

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

struct Mover {
    pattern: Pattern,
    size: (f64, f64),
    pos: (f64, f64),
    vel: (f64, f64),
    scale_phase: f64,
    scale_speed: f64,
    scale_amp: f64,
}

impl Mover {
    fn random(rng: &mut ChaCha8Rng, w: f64, h: f64, size_mul: f64) -> Self {
        let base = rng.random_range(0.12..0.22) * h * size_mul;
        let aspect: f64 = rng.random_range(0.6..1.6);
        Self {
            pattern: Pattern::random(rng),
            size: (base * aspect.sqrt(), base / aspect.sqrt()),
            pos: (
                rng.random_range(0.3..0.7) * w,
                rng.random_range(0.3..0.7) * h,
            ),
            vel: (rng.random_range(-3.0..3.0), rng.random_range(-2.0..2.0)),
            scale_phase: rng.random_range(0.0..std::f64::consts::TAU),
            scale_speed: rng.random_range(0.03..0.08),
            scale_amp: rng.random_range(0.15..0.35),
        }
    }

    fn step(&mut self, rng: &mut ChaCha8Rng, w: f64, h: f64) {
        self.vel.0 = (self.vel.0 + rng.random_range(-0.5..0.5)).clamp(-4.0, 4.0);
        self.vel.1 = (self.vel.1 + rng.random_range(-0.4..0.4)).clamp(-3.0, 3.0);
        self.pos.0 += self.vel.0;
        self.pos.1 += self.vel.1;
        let (bw, bh) = (self.size.0 * 1.5 / 2.0, self.size.1 * 1.5 / 2.0);
        if self.pos.0 < bw || self.pos.0 > w - bw {
            self.vel.0 = -self.vel.0;
            self.pos.0 = self.pos.0.clamp(bw, (w - bw).max(bw));
        }
        if self.pos.1 < bh || self.pos.1 > h - bh {
            self.vel.1 = -self.vel.1;
            self.pos.1 = self.pos.1.clamp(bh, (h - bh).max(bh));
        }
        self.scale_phase += self.scale_speed;
    }

    fn bbox(&self) -> [f64; 4] {
        let s = 1.0 + self.scale_amp * self.scale_phase.sin();
        let (w, h) = (self.size.0 * s, self.size.1 * s);
        [self.pos.0 - w / 2.0, self.pos.1 - h / 2.0, w, h]
    }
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
struct Scene {
    width: u32,
    height: u32,
    background: Background,
    camera: (f64, f64),
    camera_vel: (f64, f64),
    target: Mover,
    distractors: Vec<Mover>,
    band: Option<(usize, f64, f64, [f32; 3])>,
    wall: Option<(usize, usize)>,
    rng: ChaCha8Rng,
}

fn stream_seed(seed: u64, index: u64, salt: u64) -> u64 {
    // SplitMix64 finaliser over the triple: independent streams for geometry and night noise.
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(index.wrapping_mul(0xBF58_476D_1CE4_E5B9))
        .wrapping_add(salt.wrapping_mul(0x94D0_49BB_1331_11EB));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Scene {
    fn new(seed: u64, index: usize, width: u32, height: u32, frames: usize, size_mul: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, index as u64, 1));
        let (w, h) = (width as f64, height as f64);
        let background = Background::random(&mut rng, width as usize * 2, height as usize * 2);
        let target = Mover::random(&mut rng, w, h, size_mul);
        let distractors = (0..2)
            .map(|_| Mover::random(&mut rng, w, h, size_mul))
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

    /// Renders frame `t` (frames must be rendered in order) and advances the scene.
    fn render(&mut self, t: usize) -> (RgbImage, FrameTruth) {
        let (w, h) = (self.width as i64, self.height as i64);
        let mut img = RgbImage::new(self.width, self.height);
        let (ox, oy) = (self.camera.0 as i64, self.camera.1 as i64);
        for y in 0..h {
            for x in 0..w {
                let c = self.background.at(x + ox, y + oy);
                img.put_pixel(x as u32, y as u32, to_rgb(c));
            }
        }
        let mut others = Vec::new();
        for d in &self.distractors {
            let b = d.bbox();
            draw_pattern(&mut img, &d.pattern, b, |_, _| false);
            others.push(clip_box(b, w as f64, h as f64).0);
        }
        let tb = self.target.bbox();
        let band = self.band.and_then(|(start, bw, speed, colour)| {
            (t >= start).then(|| {
                let x0 = if speed > 0.0 {
                    -bw + (t - start) as f64 * speed
                } else {
                    w as f64 + (t - start) as f64 * speed
                };
                (x0, x0 + bw, colour)
            })
        });
        let hidden = self.wall.is_some_and(|(s, l)| t >= s && t < s + l);
        let occluded = |x: i64, _y: i64| {
            band.is_some_and(|(x0, x1, _)| (x as f64) >= x0 && (x as f64) < x1) || hidden
        };
        let (total, seen) = draw_pattern(&mut img, &self.target.pattern, tb, occluded);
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
        )
    }
}

fn to_rgb(c: [f32; 3]) -> Rgb<u8> {
    Rgb(c.map(|v| v.clamp(0.0, 255.0) as u8))
}

/// Draws the pattern into `b`, skipping occluded pixels; returns (shape pixels, shape pixels drawn).
fn draw_pattern(
    img: &mut RgbImage,
    p: &Pattern,
    b: [f64; 4],
    occluded: impl Fn(i64, i64) -> bool,
) -> (usize, usize) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, y0) = (b[0].floor() as i64, b[1].floor() as i64);
    let (x1, y1) = ((b[0] + b[2]).ceil() as i64, (b[1] + b[3]).ceil() as i64);
    let (mut total, mut seen) = (0, 0);
    for y in y0..y1 {
        for x in x0..x1 {
            let u = ((x as f64 + 0.5 - b[0]) / b[2]) as f32;
            let v = ((y as f64 + 0.5 - b[1]) / b[3]) as f32;
            if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
                continue;
            }
            if let Some(c) = p.colour(u, v) {
                total += 1;
                if x >= 0 && x < w && y >= 0 && y < h && !occluded(x, y) {
                    seen += 1;
                    img.put_pixel(x as u32, y as u32, to_rgb(c));
                }
            }
        }
    }
    (total, seen)
}

fn clip_box(b: [f64; 4], w: f64, h: f64) -> ([f64; 4], bool) {
    let x0 = b[0].max(0.0);
    let y0 = b[1].max(0.0);
    let x1 = (b[0] + b[2]).min(w);
    let y1 = (b[1] + b[3]).min(h);
    let cut = x0 != b[0] || y0 != b[1] || x1 != b[0] + b[2] || y1 != b[1] + b[3];
    ([x0, y0, (x1 - x0).max(0.0), (y1 - y0).max(0.0)], cut)
}

/// Night rendering of a day frame: blur, gamma darkening, colour cast, sensor noise.
pub fn to_night(img: &RgbImage, rng: &mut ChaCha8Rng, cast: [f32; 3]) -> RgbImage {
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

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

fn night_cast(rng: &mut ChaCha8Rng) -> [f32; 3] {
    if rng.random_bool(0.5) {
        [1.25, 0.95, 0.6] // sodium street light
    } else {
        [0.75, 0.9, 1.3] // blue moonlight
    }
}

/// Renders a whole sequence, returning frames as encoded JPEG bytes and their truth.
fn render_sequence(
    cfg: &SynthConfig,
    index: usize,
    size_mul: f64,
    night_of: impl Fn(usize) -> bool,
) -> Result<Vec<(Vec<u8>, FrameTruth, bool)>> {
    let mut scene = Scene::new(cfg.seed, index, cfg.width, cfg.height, cfg.frames, size_mul);
    let mut noise = ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, index as u64, 2));
    let cast = night_cast(&mut noise);
    let mut out = Vec::with_capacity(cfg.frames);
    for t in 0..cfg.frames {
        let (img, truth) = scene.render(t);
        let night = night_of(t);
        let img = if night {
            to_night(&img, &mut noise, cast)
        } else {
            img
        };
        out.push((encode_jpeg(&img)?, truth, night));
    }
    Ok(out)
}

fn encode_jpeg(img: &RgbImage) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    JpegEncoder::new_with_quality(&mut buf, 90)
        .encode_image(img)
        .map_err(|e| DataError::Config(format!("JPEG encoding failed: {e}")))?;
    Ok(buf)
}

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| DataError::io(p, e))
}

fn write_file(p: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(p).map_err(|e| DataError::io(p, e))?;
    f.write_all(bytes).map_err(|e| DataError::io(p, e))
}

fn fmt_box(b: &[f64; 4]) -> String {
    format!("{:.4},{:.4},{:.4},{:.4}", b[0], b[1], b[2], b[3])
}

fn write_got10k(cfg: &SynthConfig) -> Result<SynthSummary> {
    let train = cfg.out.join("train");
    mkdir(&train)?;
    let names: Vec<String> = (0..cfg.sequences)
        .map(|i| format!("GOT-10k_Train_{:06}", i + 1))
        .collect();
    let counts: Vec<usize> = names
        .par_iter()
        .enumerate()
        .map(|(i, name)| -> Result<usize> {
            let dir = train.join(name);
            mkdir(&dir)?;
            let frames = render_sequence(cfg, i, 1.0, |_| cfg.night)?;
            let (mut gt, mut absence, mut cover, mut cut) =
                (String::new(), String::new(), String::new(), String::new());
            for (t, (jpg, truth, _)) in frames.iter().enumerate() {
                write_file(&dir.join(format!("{:08}.jpg", t + 1)), jpg)?;
                gt.push_str(&fmt_box(&truth.bbox));
                gt.push('\n');
                let hidden = truth.visible_fraction <= 0.0;
                absence.push_str(if hidden { "1\n" } else { "0\n" });
                let eighths = if hidden {
                    0
                } else {
                    ((truth.visible_fraction * 8.0).round() as u32).clamp(1, 8)
                };
                cover.push_str(&format!("{eighths}\n"));
                cut.push_str(if truth.cut_by_image { "1\n" } else { "0\n" });
            }
            write_file(&dir.join("groundtruth.txt"), gt.as_bytes())?;
            write_file(&dir.join("absence.label"), absence.as_bytes())?;
            write_file(&dir.join("cover.label"), cover.as_bytes())?;
            write_file(&dir.join("cut_by_image.label"), cut.as_bytes())?;
            let meta = format!(
                "[METAINFO]\nurl: synthetic\nbegin_time: 0\nend_time: {}\nanno_fps: 10Hz\nobject_class: synthetic\nmotion_class: drifting\nmajor_class: synthetic\nroot_class: object\nmotion_adverb: smoothly\nresolution: ({}, {})\n",
                frames.len(),
                cfg.width,
                cfg.height
            );
            write_file(&dir.join("meta_info.ini"), meta.as_bytes())?;
            Ok(frames.len())
        })
        .collect::<Result<Vec<_>>>()?;
    let list: String = names.iter().map(|n| format!("{n}\n")).collect();
    write_file(&train.join("list.txt"), list.as_bytes())?;
    Ok(SynthSummary {
        sequences: names.len(),
        images: counts.iter().sum(),
        boxes: counts.iter().sum(),
    })
}

fn write_lasot(cfg: &SynthConfig) -> Result<SynthSummary> {
    let official: Vec<&str> = LASOT_TRAIN
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    let names: Vec<String> = (0..cfg.sequences)
        .map(|i| match official.get(i) {
            Some(n) => n.to_string(),
            None => format!("synthetic-{}", i + 1),
        })
        .collect();
    let counts: Vec<usize> = names
        .par_iter()
        .enumerate()
        .map(|(i, name)| -> Result<usize> {
            let class = name.rsplit_once('-').map_or(name.as_str(), |(c, _)| c);
            let dir = cfg.out.join(class).join(name);
            mkdir(&dir.join("img"))?;
            let frames = render_sequence(cfg, i, 1.0, |_| cfg.night)?;
            let mut gt = String::new();
            let (mut occ, mut oov) = (Vec::new(), Vec::new());
            for (t, (jpg, truth, _)) in frames.iter().enumerate() {
                write_file(&dir.join("img").join(format!("{:08}.jpg", t + 1)), jpg)?;
                let hidden = truth.visible_fraction <= 0.0;
                let b = truth.bbox;
                if hidden {
                    gt.push_str("0,0,0,0\n");
                } else {
                    gt.push_str(&format!(
                        "{},{},{},{}\n",
                        b[0].round(),
                        b[1].round(),
                        b[2].round().max(1.0),
                        b[3].round().max(1.0)
                    ));
                }
                occ.push(if hidden { "1" } else { "0" });
                oov.push(if crate::bbox::has_positive_size(&b) {
                    "0"
                } else {
                    "1"
                });
            }
            write_file(&dir.join("groundtruth.txt"), gt.as_bytes())?;
            write_file(&dir.join("full_occlusion.txt"), occ.join(",").as_bytes())?;
            write_file(&dir.join("out_of_view.txt"), oov.join(",").as_bytes())?;
            write_file(
                &dir.join("nlp.txt"),
                format!("a patterned {class} moving over a textured background\n").as_bytes(),
            )?;
            Ok(frames.len())
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(SynthSummary {
        sequences: names.len(),
        images: counts.iter().sum(),
        boxes: counts.iter().sum(),
    })
}

fn write_uavdark(cfg: &SynthConfig) -> Result<SynthSummary> {
    mkdir(&cfg.out.join("anno"))?;
    let names: Vec<String> = (0..cfg.sequences)
        .map(|i| format!("synth{:03}", i + 1))
        .collect();
    let counts: Vec<usize> = names
        .par_iter()
        .enumerate()
        .map(|(i, name)| -> Result<usize> {
            let dir = cfg.out.join("data_seq").join(name);
            mkdir(&dir)?;
            let frames = render_sequence(cfg, i, 1.0, |_| cfg.night)?;
            let mut anno = String::new();
            for (t, (jpg, truth, _)) in frames.iter().enumerate() {
                write_file(&dir.join(format!("{:05}.jpg", t + 1)), jpg)?;
                if truth.visible_fraction <= 0.0 {
                    anno.push_str("NaN,NaN,NaN,NaN\n");
                } else {
                    anno.push_str(&fmt_box(&truth.bbox));
                    anno.push('\n');
                }
            }
            write_file(
                &cfg.out.join("anno").join(format!("{name}.txt")),
                anno.as_bytes(),
            )?;
            Ok(frames.len())
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(SynthSummary {
        sequences: names.len(),
        images: counts.iter().sum(),
        boxes: counts.iter().sum(),
    })
}

fn write_bdd(cfg: &SynthConfig) -> Result<SynthSummary> {
    let img_dir = cfg.out.join("images").join("100k").join("train");
    mkdir(&img_dir)?;
    mkdir(&cfg.out.join("labels"))?;
    let per_seq: Vec<Vec<serde_json::Value>> = (0..cfg.sequences)
        .into_par_iter()
        .map(|i| -> Result<Vec<serde_json::Value>> {
            let frames = render_sequence(cfg, i, 1.8, |t| (t / 5) % 4 != 3)?;
            let mut entries = Vec::new();
            for (t, (jpg, truth, night)) in frames.iter().enumerate().step_by(5) {
                let name = format!("synth{:04}-{:04}.jpg", i + 1, t + 1);
                write_file(&img_dir.join(&name), jpg)?;
                let mut labels = Vec::new();
                let mut id = 0;
                let mut push_box = |b: &[f64; 4], category: &str| {
                    if crate::bbox::has_positive_size(b) {
                        labels.push(serde_json::json!({
                            "id": id, "category": category,
                            "attributes": {"occluded": false, "truncated": false},
                            "box2d": {"x1": b[0], "y1": b[1], "x2": b[0] + b[2], "y2": b[1] + b[3]}
                        }));
                        id += 1;
                    }
                };
                if truth.visible_fraction > 0.0 {
                    push_box(&truth.bbox, "car");
                }
                for o in &truth.others {
                    push_box(o, "traffic sign");
                }
                labels.push(serde_json::json!({
                    "id": id, "category": "lane/single white",
                    "poly2d": [{"vertices": [[0.0, cfg.height as f64], [cfg.width as f64 / 2.0, cfg.height as f64 / 2.0]], "types": "LL", "closed": false}]
                }));
                entries.push(serde_json::json!({
                    "name": name,
                    "attributes": {"weather": "clear", "scene": "city street",
                                   "timeofday": if *night { "night" } else { "daytime" }},
                    "timestamp": 10000,
                    "labels": labels
                }));
            }
            Ok(entries)
        })
        .collect::<Result<Vec<_>>>()?;
    let entries: Vec<serde_json::Value> = per_seq.into_iter().flatten().collect();
    let boxes = entries
        .iter()
        .map(|e| {
            e["labels"]
                .as_array()
                .map_or(0, |l| l.iter().filter(|x| x.get("box2d").is_some()).count())
        })
        .sum();
    let json = serde_json::to_string(&entries)
        .map_err(|e| DataError::Config(format!("JSON encoding failed: {e}")))?;
    write_file(
        &cfg.out
            .join("labels")
            .join("bdd100k_labels_images_train.json"),
        json.as_bytes(),
    )?;
    Ok(SynthSummary {
        sequences: cfg.sequences,
        images: entries.len(),
        boxes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_geometry_day_and_night() {
        let mut a = Scene::new(7, 3, 160, 120, 40, 1.0);
        let mut b = Scene::new(7, 3, 160, 120, 40, 1.0);
        for t in 0..40 {
            let (ia, ta) = a.render(t);
            let (ib, tb) = b.render(t);
            assert_eq!(ta.bbox, tb.bbox);
            assert_eq!(ia, ib);
        }
        let mut c = Scene::new(8, 3, 160, 120, 40, 1.0);
        assert_ne!(
            c.render(0).1.bbox,
            Scene::new(7, 3, 160, 120, 40, 1.0).render(0).1.bbox
        );
    }

    #[test]
    fn night_is_darker() {
        let mut s = Scene::new(1, 0, 160, 120, 10, 1.0);
        let (day, _) = s.render(0);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let night = to_night(&day, &mut rng, [1.0, 1.0, 1.0]);
        let mean = |im: &RgbImage| {
            im.as_raw().iter().map(|&v| v as f64).sum::<f64>() / im.as_raw().len() as f64
        };
        assert!(
            mean(&night) < 0.5 * mean(&day),
            "{} vs {}",
            mean(&night),
            mean(&day)
        );
    }

    #[test]
    fn out_of_range_sizes_say_the_allowed_range() {
        let dir = std::env::temp_dir().join(format!("dcpt-synth-range-{}", std::process::id()));
        for (width, height) in [(100_000, 240), (320, 10), (0, 240)] {
            let mut cfg = SynthConfig::new("got10k", &dir);
            cfg.width = width;
            cfg.height = height;
            let msg = write_dataset(&cfg).unwrap_err().to_string();
            assert!(
                msg.contains("from 64 to 4096 pixels")
                    && (msg.contains(&format!("width is {width}"))
                        || msg.contains(&format!("height is {height}"))),
                "{width}x{height}: {msg}"
            );
        }
        assert!(!dir.exists(), "nothing is written");
    }
}
