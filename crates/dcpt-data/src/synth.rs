//! Generated tracking data in the real on-disk formats, for tests, the quickstart and evaluation checks.
//!
//! Two scene styles ([`Scenes`]) and two night models ([`NightModel`]), chosen per data set:
//! * [`Scenes::Patterns`] (the default, `patterns`): a textured background seen by a drifting camera, one
//!   target (a two-colour patterned ellipse or rectangle whose pattern scales with it) moving smoothly with
//!   changing scale, two distractors with other patterns, a band that slides across and partly occludes the
//!   target, and in some sequences a wall that hides the target completely for a stretch.
//! * [`Scenes::PhotoLike`] (`photo-like`): scenes with the statistics of photographs, seen from a UAV: the
//!   ground is a dead-leaves texture (opaque shapes of power-law sizes hiding each other, the model of natural
//!   images' 1/f spectrum and sharp edges) in everyday colours (earth, foliage, stone, asphalt, water, now and
//!   then paint) with 1/f grain; the camera pans over it, zooms slowly in and out, turns and shakes. The target
//!   and two distractors are objects with their own dead-leaves texture and the shading of a rounded solid under
//!   one light; a pole and a wall occlude as above.
//!
//! The geometry comes only from `(seed, sequence)`, so `--night` renders exactly the same scenes, then
//! [`NightModel::Simple`] (the default) darkens them with a gamma curve, adds a colour cast, blur and sensor
//! noise, and [`NightModel::Camera`] sends them through one [`NightCamera`] per sequence (`crate::night`:
//! exposure far below day in linear light, street lights with their colours, glare, shot and read noise at a
//! sensor gain, partial white balance, clipped shadows, tone curve, motion blur, JPEG downlink).
//! `Patterns` with `Simple` writes the same bytes as the generator before the other two existed.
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
use crate::night::{Affine, NightCamera};

mod patterns;
mod photos;

const LASOT_TRAIN: &str = include_str!("../data_specs/lasot_train_split.txt");

/// Output formats of [`write_dataset`].
pub const SYNTH_FORMATS: &[&str] = &["got10k", "lasot", "bdd100k-night", "uavdark135"];

/// What the generated scenes look like (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Scenes {
    /// Patterned shapes on a smooth striped background: the quickstart's scenes, on which its table holds.
    #[default]
    Patterns,
    /// Dead-leaves ground and textured, shaded objects under a panning, zooming, turning UAV camera.
    PhotoLike,
    /// The same camera and motion over real photographs: the ground a region of one, the objects cut from
    /// others (`synth::photos`; the benchmark format draws from photographs no training format uses).
    Photos,
    /// Half the sequences in patterns, half over photographs, drawn per sequence.
    Mixed,
}

/// How night frames are made from the day rendering of the same scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum NightModel {
    /// Blur, gamma darkening, a sodium or moonlight cast and sensor noise.
    #[default]
    Simple,
    /// A camera at night, drawn per sequence: [`NightCamera`].
    Camera,
    /// Half the sequences one, half the other, drawn per sequence.
    Mixed,
}

macro_rules! named_choice {
    ($ty:ident, $what:literal, $($variant:ident => $name:literal),+) => {
        impl $ty {
            /// The names accepted by [`FromStr`](std::str::FromStr), as on the command line.
            pub const NAMES: &'static [&'static str] = &[$($name),+];

            pub fn name(self) -> &'static str {
                match self {
                    $(Self::$variant => $name),+
                }
            }
        }

        impl std::str::FromStr for $ty {
            type Err = DataError;

            fn from_str(s: &str) -> Result<Self> {
                match s {
                    $($name => Ok(Self::$variant),)+
                    _ => Err(DataError::Config(format!(
                        concat!("unknown ", $what, " {:?}; expected one of: {}"),
                        s,
                        Self::NAMES.join(", ")
                    ))),
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

named_choice!(Scenes, "scene style", Patterns => "patterns", PhotoLike => "photo-like", Photos => "photos", Mixed => "mixed");
named_choice!(NightModel, "night model", Simple => "simple", Camera => "camera", Mixed => "mixed");

#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub format: String,
    pub out: PathBuf,
    pub night: bool,
    pub scenes: Scenes,
    pub night_model: NightModel,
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
            scenes: Scenes::default(),
            night_model: NightModel::default(),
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
    // Written into a hidden sibling and renamed into place when whole: an interrupted run leaves no folder that
    // looks like a dataset with part of its sequences (a rerun of the quickstart skips a folder that is there).
    dcpt_io::remove_stale_temp_siblings(&cfg.out);
    let staging = dcpt_io::temp_sibling(&cfg.out);
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(|e| DataError::io(&staging, e))?;
    }
    let staged = SynthConfig {
        out: staging.clone(),
        ..cfg.clone()
    };
    mkdir(&staging)?;
    let written = match cfg.format.as_str() {
        "got10k" => write_got10k(&staged),
        "lasot" => write_lasot(&staged),
        "uavdark135" => write_uavdark(&staged),
        _ => write_bdd(&staged),
    }
    .and_then(|summary| {
        if cfg.out.exists() {
            // Empty (checked above): the rename needs the name free.
            std::fs::remove_dir(&cfg.out).map_err(|e| DataError::io(&cfg.out, e))?;
        }
        std::fs::rename(&staging, &cfg.out).map_err(|e| DataError::io(&cfg.out, e))?;
        Ok(summary)
    });
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    written
}

// ---- scenes ----

/// A colour of an everyday surface in sRGB bytes: mostly desaturated earth, foliage, stone, asphalt and water
/// tones, at a brightness spread like photographs' (log-normal), and now and then a painted, saturated one.
fn natural_colour(rng: &mut ChaCha8Rng, saturated_share: f64) -> [f32; 3] {
    const FAMILIES: [[f32; 3]; 7] = [
        [72.0, 96.0, 46.0],    // foliage
        [118.0, 88.0, 60.0],   // soil, wood
        [128.0, 127.0, 122.0], // concrete
        [62.0, 63.0, 66.0],    // asphalt
        [186.0, 172.0, 142.0], // sand, stone
        [82.0, 104.0, 122.0],  // water, glass
        [150.0, 140.0, 120.0], // roofs, dry grass
    ];
    let base = if rng.random_bool(saturated_share) {
        // Paint: one strong channel, a weaker second.
        let mut c = [0.0f32; 3];
        let hi = rng.random_range(0..3);
        let mid = (hi + rng.random_range(1..3)) % 3;
        for (k, v) in c.iter_mut().enumerate() {
            *v = if k == hi {
                rng.random_range(160.0..240.0)
            } else if k == mid {
                rng.random_range(40.0..170.0)
            } else {
                rng.random_range(15.0..70.0)
            };
        }
        c
    } else {
        FAMILIES[rng.random_range(0..FAMILIES.len())]
    };
    let brightness = (0.35 * gaussian(rng)).exp();
    base.map(|v| (v * brightness * (1.0 + 0.08 * gaussian(rng))).clamp(4.0, 250.0))
}

/// A texture with the statistics of photographs: a dead-leaves image (opaque ellipses and rotated rectangles
/// with power-law sizes hiding each other, which gives natural images' 1/f spectrum and their sharp edges),
/// each leaf a palette colour with a shading gradient, and 1/f grain on top.
struct Texture {
    w: usize,
    h: usize,
    pixels: Vec<[f32; 3]>,
}

impl Texture {
    fn dead_leaves(
        rng: &mut ChaCha8Rng,
        w: usize,
        h: usize,
        palette: &[[f32; 3]],
        radii: (f32, f32),
        grain: f32,
    ) -> Self {
        let (r_min, r_max) = radii;
        let mut pixels = vec![[0.0f32; 3]; w * h];
        let mut filled = vec![false; w * h];
        let mut left = w * h;
        const TILE: usize = 16;
        let tiles_w = w.div_ceil(TILE);
        let mut tile_left: Vec<usize> = (0..h.div_ceil(TILE))
            .flat_map(|ty| {
                (0..tiles_w).map(move |tx| {
                    ((tx + 1) * TILE).min(w).saturating_sub(tx * TILE)
                        * ((ty + 1) * TILE).min(h).saturating_sub(ty * TILE)
                })
            })
            .collect();
        // Leaves are laid front to back: each one only paints what is still uncovered.
        let shapes = 60 * w * h / (r_min * r_min * 40.0).max(1.0) as usize;
        for _ in 0..shapes.max(200) {
            if left == 0 {
                break;
            }
            // p(r) ∝ r⁻³ between r_min and r_max: as many leaves at every scale per area, scale invariance.
            let u: f32 = rng.random_range(0.0..1.0);
            let r = r_min / (1.0 - u * (1.0 - (r_min / r_max).powi(2))).sqrt();
            let aspect: f32 = rng.random_range(0.4..1.0);
            let (rx, ry) = (r, r * aspect);
            let (sa, ca) = rng.random_range(0.0..std::f32::consts::PI).sin_cos();
            let rect = rng.random_bool(0.4);
            let (cx, cy) = (
                rng.random_range(0.0..w as f32),
                rng.random_range(0.0..h as f32),
            );
            let colour = palette[rng.random_range(0..palette.len())];
            // One brightness for the leaf (its light), a little hue jitter per channel.
            let light = (0.2 * gaussian(rng)).exp();
            let colour = colour.map(|v| v * light * (1.0 + 0.04 * gaussian(rng)));
            let (gs, gc) = rng.random_range(0.0..std::f32::consts::TAU).sin_cos();
            let slope = rng.random_range(0.0..0.35f32);
            let reach = rx.max(ry).ceil() as i64 + 1;
            let (x0, x1) = (
                (cx as i64 - reach).max(0),
                (cx as i64 + reach).min(w as i64 - 1),
            );
            let (y0, y1) = (
                (cy as i64 - reach).max(0),
                (cy as i64 + reach).min(h as i64 - 1),
            );
            // Tiles already covered are skipped whole: late leaves only fill the last holes.
            for ty in (y0 as usize / TILE)..=(y1 as usize / TILE) {
                for tx in (x0 as usize / TILE)..=(x1 as usize / TILE) {
                    let tile = ty * tiles_w + tx;
                    if tile_left[tile] == 0 {
                        continue;
                    }
                    let ys =
                        (ty * TILE).max(y0 as usize)..=((ty * TILE + TILE - 1).min(y1 as usize));
                    for y in ys {
                        let xs = (tx * TILE).max(x0 as usize)
                            ..=((tx * TILE + TILE - 1).min(x1 as usize));
                        for x in xs {
                            let i = y * w + x;
                            if filled[i] {
                                continue;
                            }
                            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                            let (u, v) = ((dx * ca + dy * sa) / rx, (-dx * sa + dy * ca) / ry);
                            let inside = if rect {
                                u.abs() <= 1.0 && v.abs() <= 1.0
                            } else {
                                u * u + v * v <= 1.0
                            };
                            if inside {
                                let shade = 1.0 + slope * (u * gc + v * gs);
                                pixels[i] = colour.map(|c| c * shade);
                                filled[i] = true;
                                left -= 1;
                                tile_left[tile] -= 1;
                            }
                        }
                    }
                }
            }
        }
        for (p, f) in pixels.iter_mut().zip(&filled) {
            if !f {
                *p = palette[0];
            }
        }
        // Grain: value noise at four octaves, amplitude proportional to the cell (a 1/f amplitude spectrum).
        for (cell, amp) in [(2usize, 0.25f32), (4, 0.5), (8, 0.75), (16, 1.0)] {
            let noise = ValueNoise::random(rng, w, h, cell);
            for y in 0..h {
                for x in 0..w {
                    let g = 1.0 + grain * amp * (noise.at(x, y) - 0.5);
                    let p = &mut pixels[y * w + x];
                    *p = p.map(|c| c * g);
                }
            }
        }
        Self { w, h, pixels }
    }

    /// Bilinear sample at a real position, clamped to the edges.
    fn at(&self, x: f32, y: f32) -> [f32; 3] {
        bilinear((self.w, self.h), x, y, |i, j| self.pixels[j * self.w + i])
    }
}

/// Bilinear sample at a real position of a `w` × `h` image whose pixel (i, j) is `pixel(i, j)`, clamped to the
/// edges.
fn bilinear(
    (w, h): (usize, usize),
    x: f32,
    y: f32,
    pixel: impl Fn(usize, usize) -> [f32; 3],
) -> [f32; 3] {
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    let (ix, iy) = (x as usize, y as usize);
    let (ix1, iy1) = ((ix + 1).min(w - 1), (iy + 1).min(h - 1));
    let (tx, ty) = (x - ix as f32, y - iy as f32);
    let (a, b, c, d) = (
        pixel(ix, iy),
        pixel(ix1, iy),
        pixel(ix, iy1),
        pixel(ix1, iy1),
    );
    std::array::from_fn(|k| {
        (a[k] * (1.0 - tx) + b[k] * tx) * (1.0 - ty) + (c[k] * (1.0 - tx) + d[k] * tx) * ty
    })
}

/// Smooth noise in [0, 1): random values on a grid of `cell` pixels, interpolated bilinearly.
struct ValueNoise {
    cell: usize,
    gw: usize,
    grid: Vec<f32>,
}

impl ValueNoise {
    fn random(rng: &mut ChaCha8Rng, w: usize, h: usize, cell: usize) -> Self {
        let (gw, gh) = (w / cell + 2, h / cell + 2);
        Self {
            cell,
            gw,
            grid: (0..gw * gh).map(|_| rng.random_range(0.0..1.0)).collect(),
        }
    }

    fn at(&self, x: usize, y: usize) -> f32 {
        let (ix, iy) = (x / self.cell, y / self.cell);
        let tx = (x % self.cell) as f32 / self.cell as f32;
        let ty = (y % self.cell) as f32 / self.cell as f32;
        let g = |i: usize, j: usize| self.grid[j * self.gw + i];
        g(ix, iy) * (1.0 - tx) * (1.0 - ty)
            + g(ix + 1, iy) * tx * (1.0 - ty)
            + g(ix, iy + 1) * (1.0 - tx) * ty
            + g(ix + 1, iy + 1) * tx * ty
    }
}

/// An object seen from above: a textured body (its own dead-leaves texture and colours) with the shading of a
/// rounded solid under one light, as an ellipse, a rectangle or a rounded box.
struct Object {
    texture: Texture,
    shape: u8,
    light: (f32, f32),
    ambient: f32,
}

const OBJECT_TEXTURE: usize = 48;

impl Object {
    fn random(rng: &mut ChaCha8Rng) -> Self {
        let n = rng.random_range(2..4);
        let palette: Vec<[f32; 3]> = (0..n).map(|_| natural_colour(rng, 0.35)).collect();
        let grain = rng.random_range(0.1..0.4);
        let texture = Texture::dead_leaves(
            rng,
            OBJECT_TEXTURE,
            OBJECT_TEXTURE,
            &palette,
            (2.0, 24.0),
            grain,
        );
        Self::shaded(rng, texture, (0.35, 0.6))
    }

    /// `texture` on a random shape under a random light, with an ambient share drawn from `ambient`.
    fn shaded(rng: &mut ChaCha8Rng, texture: Texture, ambient: (f32, f32)) -> Self {
        let angle = rng.random_range(0.0..std::f32::consts::TAU);
        Self {
            texture,
            shape: rng.random_range(0..3),
            light: (angle.cos() * 0.7, angle.sin() * 0.7),
            ambient: rng.random_range(ambient.0..ambient.1),
        }
    }

    /// Colour at normalised position (u, v) in [0,1)², or None outside the shape.
    fn colour(&self, u: f32, v: f32) -> Option<[f32; 3]> {
        let (du, dv) = (2.0 * u - 1.0, 2.0 * v - 1.0);
        // Distance-like measure to the outline (1 on it) for the shape, and the surface normal from it.
        let r = match self.shape {
            0 => (du * du + dv * dv).sqrt(),
            1 => du.abs().max(dv.abs()),
            _ => (du.abs().powi(4) + dv.abs().powi(4)).powf(0.25),
        };
        if r > 1.0 {
            return None;
        }
        // A dome for the ellipse, a bevelled top for the boxes.
        let (nx, ny) = if self.shape == 0 {
            (du * 0.8, dv * 0.8)
        } else {
            let bevel = ((r - 0.75) / 0.25).max(0.0);
            (
                du.signum() * bevel * (du.abs() >= dv.abs()) as u8 as f32,
                dv.signum() * bevel * (dv.abs() > du.abs()) as u8 as f32,
            )
        };
        let nz = (1.0 - (nx * nx + ny * ny).min(0.99)).sqrt();
        let lambert = (nx * self.light.0 + ny * self.light.1 + nz * 0.7).max(0.0);
        let shade = self.ambient + (1.0 - self.ambient) * lambert;
        let (sx, sy) = ((self.texture.w - 1) as f32, (self.texture.h - 1) as f32);
        Some(self.texture.at(u * sx, v * sy).map(|c| c * shade))
    }
}

/// A moving, breathing thing in a scene (the target or a distractor) that looks like `look`: both scene styles
/// move theirs alike (the patterns' scenes draw the same random numbers in the same order as before the
/// styles were split, so their bytes are unchanged).
pub(super) struct Mover<L> {
    pub(super) look: L,
    size: (f64, f64),
    pos: (f64, f64),
    vel: (f64, f64),
    scale_phase: f64,
    scale_speed: f64,
    scale_amp: f64,
}

impl<L> Mover<L> {
    /// `look` draws the appearance, between the size and the motion.
    pub(super) fn random(
        rng: &mut ChaCha8Rng,
        w: f64,
        h: f64,
        size_mul: f64,
        look: impl FnOnce(&mut ChaCha8Rng) -> L,
    ) -> Self {
        let base = rng.random_range(0.12..0.22) * h * size_mul;
        let aspect: f64 = rng.random_range(0.6..1.6);
        Self {
            look: look(rng),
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

    pub(super) fn step(&mut self, rng: &mut ChaCha8Rng, w: f64, h: f64) {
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

    /// The box in the frame: the object's own scale change times the camera's zoom, shifted by its shake
    /// (zoom 1 and no shake give the box in scene coordinates exactly).
    pub(super) fn bbox(&self, zoom: f64, shake: (f64, f64)) -> [f64; 4] {
        let s = (1.0 + self.scale_amp * self.scale_phase.sin()) * zoom;
        let (w, h) = (self.size.0 * s, self.size.1 * s);
        [
            self.pos.0 + shake.0 - w / 2.0,
            self.pos.1 + shake.1 - h / 2.0,
            w,
            h,
        ]
    }
}

/// Where a sliding occluding band (`(start frame, width, speed, colour)`) is in frame `t` of a `w`-wide
/// view: its columns `x0..x1` and colour, from its start on (it enters from the side its speed points away
/// from). Both scene styles slide theirs alike.
pub(super) fn band_at(
    band: Option<(usize, f64, f64, [f32; 3])>,
    t: usize,
    w: f64,
) -> Option<(f64, f64, [f32; 3])> {
    band.and_then(|(start, bw, speed, colour)| {
        (t >= start).then(|| {
            let x0 = if speed > 0.0 {
                -bw + (t - start) as f64 * speed
            } else {
                w + (t - start) as f64 * speed
            };
            (x0, x0 + bw, colour)
        })
    })
}

/// The UAV camera over the ground texture: it pans, zooms slowly in and out, turns slowly, and shakes.
struct Camera {
    pos: (f64, f64),
    vel: (f64, f64),
    zoom_phase: f64,
    zoom_speed: f64,
    zoom_amp: f64,
    angle: f64,
    turn: f64,
    shake: (f64, f64),
    shake_sigma: f64,
}

impl Camera {
    fn zoom(&self) -> f64 {
        1.0 + self.zoom_amp * self.zoom_phase.sin()
    }

    /// Frame pixel → ground texture pixel.
    fn frame_to_scene(&self, w: f64, h: f64) -> Affine {
        let (s, c) = self.angle.sin_cos();
        let z = self.zoom();
        let (a, b, d, e) = (c / z, -s / z, s / z, c / z);
        let (cx, cy) = (w / 2.0 + self.shake.0, h / 2.0 + self.shake.1);
        let tx = self.pos.0 - a * cx - b * cy;
        let ty = self.pos.1 - d * cx - e * cy;
        [a, b, tx, d, e, ty].map(|v| v as f32)
    }
}

/// Deterministic scene: geometry and day-time rendering depend only on (seed, index).
struct Scene {
    width: u32,
    height: u32,
    background: Texture,
    camera: Camera,
    target: Mover<Object>,
    distractors: Vec<Mover<Object>>,
    /// An occluding pole or trunk: first frame, width, speed in pixels a frame, colour.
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

/// Largest zoom-out and turn of the camera: with them the view stays inside a ground twice the frame's size.
const ZOOM_AMP_MAX: f64 = 0.12;
const TURN_MAX: f64 = 0.15;

impl Scene {
    /// `photos`: draw the ground and the objects from that set of photographs instead of dead leaves.
    fn new(
        seed: u64,
        index: usize,
        (width, height): (u32, u32),
        frames: usize,
        size_mul: f64,
        photos: Option<photos::PhotoSet>,
    ) -> Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, index as u64, 1));
        let (w, h) = (width as f64, height as f64);
        let ground = (width as usize * 2, height as usize * 2);
        let (background, target, distractors) = match photos {
            Some(set) => photos::ground_and_movers(&mut rng, set, ground, (w, h), size_mul)?,
            None => {
                let palette: Vec<[f32; 3]> = (0..rng.random_range(3..7))
                    .map(|_| natural_colour(&mut rng, 0.1))
                    .collect();
                let side = (width.min(height) as f32).max(64.0);
                let grain = rng.random_range(0.1..0.5);
                let background = Texture::dead_leaves(
                    &mut rng,
                    ground.0,
                    ground.1,
                    &palette,
                    (side * 0.025, side),
                    grain,
                );
                let target = Mover::random(&mut rng, w, h, size_mul, Object::random);
                let distractors = (0..2)
                    .map(|_| Mover::random(&mut rng, w, h, size_mul, Object::random))
                    .collect();
                (background, target, distractors)
            }
        };
        let band = rng.random_bool(0.7).then(|| {
            let start = rng.random_range(0..frames.max(2) / 2);
            let band_w = target.size.0 * rng.random_range(0.3..0.6);
            let speed = rng.random_range(3.0..6.0) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            (start, band_w, speed, natural_colour(&mut rng, 0.2))
        });
        let wall = (frames >= 30 && rng.random_bool(0.5)).then(|| {
            let len = rng.random_range(4..9usize);
            let start = rng.random_range(frames / 3..frames - len - 1);
            (start, len)
        });
        let camera = Camera {
            pos: (w, h),
            vel: (rng.random_range(-1.5..1.5), rng.random_range(-1.0..1.0)),
            zoom_phase: rng.random_range(0.0..std::f64::consts::TAU),
            zoom_speed: rng.random_range(0.01..0.04),
            zoom_amp: rng.random_range(0.0..ZOOM_AMP_MAX),
            angle: rng.random_range(-0.05..0.05),
            turn: rng.random_range(-0.003..0.003),
            shake: (0.0, 0.0),
            shake_sigma: rng.random_range(0.0..0.8),
        };
        Ok(Self {
            width,
            height,
            background,
            camera,
            target,
            distractors,
            band,
            wall,
            rng,
        })
    }

    /// Renders frame `t` (frames must be rendered in order) and advances the scene; also returns where the
    /// frame lies on the ground, for lights that stay in place as the camera moves.
    fn render(&mut self, t: usize) -> (RgbImage, FrameTruth, Affine) {
        let (w, h) = (self.width as i64, self.height as i64);
        let mut img = RgbImage::new(self.width, self.height);
        let affine = self.camera.frame_to_scene(w as f64, h as f64);
        let [a, b, c, d, e, f] = affine;
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
                let col = self.background.at(a * fx + b * fy + c, d * fx + e * fy + f);
                img.put_pixel(x as u32, y as u32, to_rgb(col));
            }
        }
        let zoom = self.camera.zoom();
        let shake = self.camera.shake;
        let mut others = Vec::new();
        for dm in &self.distractors {
            let bx = dm.bbox(zoom, shake);
            draw_shape(&mut img, |u, v| dm.look.colour(u, v), bx, |_, _| false);
            others.push(clip_box(bx, w as f64, h as f64).0);
        }
        let tb = self.target.bbox(zoom, shake);
        let band = band_at(self.band, t, w as f64);
        let hidden = self.wall.is_some_and(|(s, l)| t >= s && t < s + l);
        let occluded = |x: i64, _y: i64| {
            band.is_some_and(|(x0, x1, _)| (x as f64) >= x0 && (x as f64) < x1) || hidden
        };
        let (total, seen) =
            draw_shape(&mut img, |u, v| self.target.look.colour(u, v), tb, occluded);
        if let Some((x0, x1, colour)) = band {
            // A cylinder lit from one side, with the ground's grain on its bark or paint.
            for y in 0..h {
                for x in (x0.max(0.0) as i64)..(x1.min(w as f64) as i64) {
                    let across = ((x as f64 + 0.5 - x0) / (x1 - x0) * 2.0 - 1.0) as f32;
                    let shade = 0.45 + 0.55 * (1.0 - across * across).sqrt();
                    let grain = self.background.at(x as f32 * 0.5 + 11.0, y as f32 * 2.0);
                    let g = (grain[0] + grain[1] + grain[2]) / 384.0;
                    let col = colour.map(|v| v * shade * (0.6 + 0.4 * g));
                    img.put_pixel(x as u32, y as u32, to_rgb(col));
                }
            }
        }
        if hidden {
            // A wall in front of the target, wider than it, textured like the background but darker.
            let (x0, y0) = ((tb[0] - tb[2] * 0.4) as i64, (tb[1] - tb[3] * 0.4) as i64);
            let (x1, y1) = ((tb[0] + tb[2] * 1.4) as i64, (tb[1] + tb[3] * 1.4) as i64);
            for y in y0.max(0)..y1.min(h) {
                for x in x0.max(0)..x1.min(w) {
                    let col = self
                        .background
                        .at((x + 37) as f32 * 0.7 + c, (y + 53) as f32 * 0.7 + f);
                    img.put_pixel(x as u32, y as u32, to_rgb(col.map(|v| v * 0.6)));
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
        for dm in &mut self.distractors {
            dm.step(&mut self.rng, fw, fh);
        }
        let cam = &mut self.camera;
        cam.vel.0 = (cam.vel.0 + self.rng.random_range(-0.2..0.2)).clamp(-2.0, 2.0);
        cam.vel.1 = (cam.vel.1 + self.rng.random_range(-0.2..0.2)).clamp(-1.5, 1.5);
        // The view (at most 1 + ZOOM_AMP_MAX wider than the frame, turned by at most TURN_MAX) stays on the
        // ground: the camera turns back at the edges.
        let reach = 1.0 / (1.0 - ZOOM_AMP_MAX);
        let (sn, cs) = (TURN_MAX.sin(), TURN_MAX.cos());
        let half_x = (fw / 2.0 * cs + fh / 2.0 * sn) * reach + 2.0;
        let half_y = (fw / 2.0 * sn + fh / 2.0 * cs) * reach + 2.0;
        for (p, v, lo, hi) in [
            (&mut cam.pos.0, &mut cam.vel.0, half_x, 2.0 * fw - half_x),
            (&mut cam.pos.1, &mut cam.vel.1, half_y, 2.0 * fh - half_y),
        ] {
            *p += *v;
            if *p < lo || *p > hi {
                *v = -*v;
                *p = p.clamp(lo, hi.max(lo));
            }
        }
        cam.zoom_phase += cam.zoom_speed;
        cam.angle = (cam.angle + cam.turn).clamp(-TURN_MAX, TURN_MAX);
        if cam.angle.abs() >= TURN_MAX {
            cam.turn = -cam.turn;
        }
        cam.shake = (
            f64::from(gaussian(&mut self.rng)) * cam.shake_sigma,
            f64::from(gaussian(&mut self.rng)) * cam.shake_sigma,
        );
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

fn to_rgb(c: [f32; 3]) -> Rgb<u8> {
    Rgb(c.map(|v| v.clamp(0.0, 255.0) as u8))
}

/// Draws a shape into `b` (`colour` at normalised (u, v) in [0,1)², None outside the shape), skipping occluded
/// pixels; returns (shape pixels, shape pixels drawn).
fn draw_shape(
    img: &mut RgbImage,
    colour: impl Fn(f32, f32) -> Option<[f32; 3]>,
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
            if let Some(c) = colour(u, v) {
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

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    crate::night::gaussian_pair(rng).0
}

/// One sequence's scene in the configured style.
enum AnyScene {
    Patterns(patterns::Scene),
    PhotoLike(Scene),
}

impl AnyScene {
    fn render(&mut self, t: usize) -> (RgbImage, FrameTruth, Affine) {
        match self {
            Self::Patterns(s) => s.render(t),
            Self::PhotoLike(s) => s.render(t),
        }
    }
}

/// Renders a whole sequence, returning frames as encoded JPEG bytes and their truth. Night frames go through
/// the configured night model, drawn once for the sequence from its own noise stream.
///
/// Only every `stride`-th frame is wanted (image formats keep one in five): the others are rendered, since the
/// scene moves on, but come back with no bytes, and the camera night skips them (the simple night still draws
/// their noise, so its bytes stay those of the generator before the stride existed).
fn render_sequence(
    cfg: &SynthConfig,
    index: usize,
    size_mul: f64,
    stride: usize,
    night_of: impl Fn(usize) -> bool,
) -> Result<Vec<(Vec<u8>, FrameTruth, bool)>> {
    let (seed, w, h, frames) = (cfg.seed, cfg.width, cfg.height, cfg.frames);
    // The mixed choices come from a stream of their own, so each style's scenes draw what they draw alone.
    let mut pick = ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, index as u64, 3));
    let scenes = match cfg.scenes {
        Scenes::Mixed if pick.random_bool(0.5) => Scenes::Photos,
        Scenes::Mixed => Scenes::Patterns,
        other => other,
    };
    let night_model = match cfg.night_model {
        NightModel::Mixed if pick.random_bool(0.5) => NightModel::Camera,
        NightModel::Mixed => NightModel::Simple,
        other => other,
    };
    let mut scene = match scenes {
        // (`Mixed` was resolved to one of the styles above.)
        Scenes::Patterns | Scenes::Mixed => {
            AnyScene::Patterns(patterns::Scene::new(seed, index, w, h, frames, size_mul))
        }
        Scenes::PhotoLike => {
            AnyScene::PhotoLike(Scene::new(seed, index, (w, h), frames, size_mul, None)?)
        }
        // The benchmark format shows photographs no training format uses.
        Scenes::Photos => AnyScene::PhotoLike(Scene::new(
            seed,
            index,
            (w, h),
            frames,
            size_mul,
            Some(if cfg.format == "uavdark135" {
                photos::PhotoSet::HeldOut
            } else {
                photos::PhotoSet::Training
            }),
        )?),
    };
    let mut noise = ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, index as u64, 2));
    enum Darken {
        Simple([f32; 3]),
        Camera(Box<NightCamera>),
    }
    let darken = match night_model {
        NightModel::Camera => Darken::Camera(Box::new(NightCamera::random(
            &mut noise,
            2.0 * w as f32,
            2.0 * h as f32,
        ))),
        _ => Darken::Simple(patterns::night_cast(&mut noise)),
    };
    let mut out = Vec::with_capacity(cfg.frames);
    for t in 0..cfg.frames {
        let (img, truth, affine) = scene.render(t);
        let night = night_of(t);
        let wanted = t % stride.max(1) == 0;
        // The camera's frames are stored at its downlink's JPEG quality: the file is the frame as the ground
        // station receives it, compressed once (`NightCamera::render` compresses and decodes for callers that
        // want pixels).
        let (img, quality) = match (&darken, night) {
            (_, false) => (img, STORED_QUALITY),
            (Darken::Simple(cast), true) => {
                (patterns::to_night(&img, &mut noise, *cast), STORED_QUALITY)
            }
            (Darken::Camera(camera), true) if wanted => (
                camera.render_raw(&img, affine, &mut noise),
                camera.jpeg_quality,
            ),
            (Darken::Camera(_), true) => (img, STORED_QUALITY),
        };
        let bytes = if wanted {
            encode_jpeg_at(&img, quality)?
        } else {
            Vec::new()
        };
        out.push((bytes, truth, night));
    }
    Ok(out)
}

/// JPEG quality of generated frames (and of night frames other than the camera's).
const STORED_QUALITY: u8 = 90;

pub(crate) fn encode_jpeg(img: &RgbImage) -> Result<Vec<u8>> {
    encode_jpeg_at(img, STORED_QUALITY)
}

fn encode_jpeg_at(img: &RgbImage, quality: u8) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    JpegEncoder::new_with_quality(&mut buf, quality.clamp(1, 100))
        .encode_image(img)
        .map_err(|e| DataError::Config(format!("JPEG encoding failed: {e}")))?;
    Ok(buf)
}

fn mkdir(p: &Path) -> Result<()> {
    dcpt_io::create_dir_all(p).map_err(|e| DataError::io(p, e))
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
            let frames = render_sequence(cfg, i, 1.0, 1, |_| cfg.night)?;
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
            let frames = render_sequence(cfg, i, 1.0, 1, |_| cfg.night)?;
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
            let frames = render_sequence(cfg, i, 1.0, 1, |_| cfg.night)?;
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

/// The BDD100K format keeps every fifth frame of a scene as one image.
const BDD_STRIDE: usize = 5;

fn write_bdd(cfg: &SynthConfig) -> Result<SynthSummary> {
    let img_dir = cfg.out.join("images").join("100k").join("train");
    mkdir(&img_dir)?;
    mkdir(&cfg.out.join("labels"))?;
    let per_seq: Vec<Vec<serde_json::Value>> = (0..cfg.sequences)
        .into_par_iter()
        .map(|i| -> Result<Vec<serde_json::Value>> {
            let frames = render_sequence(cfg, i, 1.8, BDD_STRIDE, |t| (t / BDD_STRIDE) % 4 != 3)?;
            let mut entries = Vec::new();
            for (t, (jpg, truth, night)) in frames.iter().enumerate().step_by(BDD_STRIDE) {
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
        let mut a = Scene::new(7, 3, (160, 120), 40, 1.0, None).unwrap();
        let mut b = Scene::new(7, 3, (160, 120), 40, 1.0, None).unwrap();
        for t in 0..40 {
            let (ia, ta, fa) = a.render(t);
            let (ib, tb, fb) = b.render(t);
            assert_eq!(ta.bbox, tb.bbox);
            assert_eq!((ia, fa), (ib, fb));
        }
        let mut c = Scene::new(8, 3, (160, 120), 40, 1.0, None).unwrap();
        assert_ne!(
            c.render(0).1.bbox,
            Scene::new(7, 3, (160, 120), 40, 1.0, None)
                .unwrap()
                .render(0)
                .1
                .bbox
        );
    }

    /// The same sequence twice gives the same JPEG bytes, day and night, for every scene style and night model;
    /// another seed other bytes.
    #[test]
    fn sequences_are_byte_identical_for_a_seed() {
        let dir = std::env::temp_dir();
        let mut cfg = SynthConfig::new("uavdark135", &dir);
        cfg.frames = 6;
        cfg.width = 96;
        cfg.height = 72;
        for (scenes, night_model) in [
            (Scenes::Patterns, NightModel::Simple),
            (Scenes::Patterns, NightModel::Camera),
            (Scenes::PhotoLike, NightModel::Simple),
            (Scenes::PhotoLike, NightModel::Camera),
            (Scenes::Photos, NightModel::Simple),
            (Scenes::Photos, NightModel::Camera),
        ] {
            cfg.scenes = scenes;
            cfg.night_model = night_model;
            for night in [false, true] {
                cfg.night = night;
                let a = render_sequence(&cfg, 2, 1.0, 1, |_| night).unwrap();
                let b = render_sequence(&cfg, 2, 1.0, 1, |_| night).unwrap();
                assert!(a
                    .iter()
                    .zip(&b)
                    .all(|(x, y)| x.0 == y.0 && x.1.bbox == y.1.bbox));
                let mut other = cfg.clone();
                other.seed = 1;
                let c = render_sequence(&other, 2, 1.0, 1, |_| night).unwrap();
                assert_ne!(a[0].0, c[0].0, "{scenes} {night_model} night={night}");
            }
        }
    }

    /// The choices take effect: other scenes change the day frames (and the boxes: the scene's draws differ), the
    /// other night model changes the night frames but not the day frames or the truth.
    #[test]
    fn scene_style_and_night_model_change_what_they_should() {
        let dir = std::env::temp_dir();
        let mut cfg = SynthConfig::new("uavdark135", &dir);
        cfg.frames = 4;
        cfg.width = 96;
        cfg.height = 72;
        let render =
            |cfg: &SynthConfig, night: bool| render_sequence(cfg, 1, 1.0, 1, |_| night).unwrap();
        let patterns_day = render(&cfg, false);
        let patterns_night = render(&cfg, true);
        let mut camera = cfg.clone();
        camera.night_model = NightModel::Camera;
        assert_eq!(render(&camera, false)[0].0, patterns_day[0].0);
        let camera_night = render(&camera, true);
        assert_ne!(camera_night[0].0, patterns_night[0].0);
        assert_eq!(camera_night[2].1.bbox, patterns_night[2].1.bbox);
        let mut photo = cfg.clone();
        photo.scenes = Scenes::PhotoLike;
        let photo_like_day = render(&photo, false);
        assert_ne!(photo_like_day[0].0, patterns_day[0].0);
        photo.scenes = Scenes::Photos;
        let photos_day = render(&photo, false);
        assert_ne!(photos_day[0].0, photo_like_day[0].0);
        // The benchmark format draws other photographs than the training formats for the same scene.
        photo.format = "got10k".into();
        assert_ne!(render(&photo, false)[0].0, photos_day[0].0);
    }

    /// A mixed set's sequence is exactly one of the styles' (and one of the night models') sequence of the same
    /// index, and over a few sequences both occur.
    #[test]
    fn mixed_sets_are_made_of_each_styles_own_sequences() {
        let dir = std::env::temp_dir();
        let mut cfg = SynthConfig::new("got10k", &dir);
        cfg.frames = 2;
        cfg.width = 96;
        cfg.height = 72;
        let first = |cfg: &SynthConfig, scenes, night_model, index| {
            let mut c = cfg.clone();
            c.scenes = scenes;
            c.night_model = night_model;
            render_sequence(&c, index, 1.0, 1, |_| true).unwrap()[1]
                .0
                .clone()
        };
        let mut seen = std::collections::HashSet::new();
        for index in 0..12 {
            let mixed = first(&cfg, Scenes::Mixed, NightModel::Mixed, index);
            let found: Vec<_> = [Scenes::Patterns, Scenes::Photos]
                .into_iter()
                .flat_map(|sc| [NightModel::Simple, NightModel::Camera].map(move |nm| (sc, nm)))
                .filter(|&(sc, nm)| first(&cfg, sc, nm, index) == mixed)
                .collect();
            assert_eq!(found.len(), 1, "sequence {index}: {found:?}");
            seen.insert(found[0]);
        }
        assert_eq!(seen.len(), 4, "{seen:?}");
    }

    #[test]
    fn choices_parse_their_names_and_reject_others_naming_them() {
        for name in Scenes::NAMES {
            assert_eq!(name.parse::<Scenes>().unwrap().name(), *name);
        }
        for name in NightModel::NAMES {
            assert_eq!(name.parse::<NightModel>().unwrap().name(), *name);
        }
        let e = "photolike".parse::<Scenes>().unwrap_err().to_string();
        assert!(
            e.contains("\"photolike\"") && e.contains("patterns, photo-like"),
            "{e}"
        );
        let e = "sodium".parse::<NightModel>().unwrap_err().to_string();
        assert!(
            e.contains("night model") && e.contains("simple, camera"),
            "{e}"
        );
    }

    /// FNV-1a (64 bit) over a folder: its files in sorted relative-path order, each as path, a zero byte, the
    /// length (8 bytes little endian) and the bytes; and the number of files.
    fn folder_hash(root: &Path) -> (u64, usize) {
        fn walk(dir: &Path, root: &Path, out: &mut Vec<String>) {
            for e in std::fs::read_dir(dir).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    walk(&p, root, out);
                } else {
                    let rel = p
                        .strip_prefix(root)
                        .unwrap()
                        .to_string_lossy()
                        .replace('\\', "/");
                    out.push(rel);
                }
            }
        }
        let mut files = Vec::new();
        walk(root, root, &mut files);
        files.sort();
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        let mut feed = |bytes: &[u8]| {
            for &b in bytes {
                h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        for rel in &files {
            let data = std::fs::read(root.join(rel)).unwrap();
            feed(rel.as_bytes());
            feed(&[0]);
            feed(&(data.len() as u64).to_le_bytes());
            feed(&data);
        }
        (h, files.len())
    }

    /// The default (patterns scenes, simple night) writes exactly main's bytes. The hashes were computed from
    /// main's own generator, not from this code: main's release binary (commit 0705ea8, synth.rs as of 8b3c363)
    /// ran `dcpt data synth --format F --out D --sequences 2 --frames 31 --width 96 --height 72 --seed 3
    /// [--night]` for the three sets below, and `folder_hash`'s FNV-1a, written in Python, hashed D. Float
    /// results (powf, ln) come from the platform's maths library, so the numbers hold on x86-64 Linux.
    #[test]
    #[cfg_attr(
        not(all(target_arch = "x86_64", target_os = "linux")),
        ignore = "hashes recorded on x86-64 Linux"
    )]
    fn default_scenes_reproduce_mains_bytes() {
        let tmp = tempfile::tempdir().unwrap();
        for (format, night, main_hash, files) in [
            ("uavdark135", false, 0xf129_b2a5_82aa_da0e_u64, 64),
            ("uavdark135", true, 0x9005_b30d_308f_81eb, 64),
            ("bdd100k-night", false, 0x06f3_3750_c494_b6f8, 15),
        ] {
            let out = tmp.path().join(format!("{format}-{night}"));
            let mut cfg = SynthConfig::new(format, &out);
            (cfg.sequences, cfg.frames, cfg.width, cfg.height, cfg.seed) = (2, 31, 96, 72, 3);
            cfg.night = night;
            write_dataset(&cfg).unwrap();
            assert_eq!(
                folder_hash(&out),
                (main_hash, files),
                "{format} night={night}: bytes differ from main's generator"
            );
        }
    }

    /// The camera pans, zooms and turns: the ground under the frame moves and changes scale and angle.
    #[test]
    fn the_camera_pans_zooms_and_turns() {
        let mut s = Scene::new(5, 1, (160, 120), 80, 1.0, None).unwrap();
        s.camera.zoom_amp = 0.1;
        s.camera.turn = 0.003;
        let views: Vec<Affine> = (0..60).map(|t| s.render(t).2).collect();
        let spread = |f: &dyn Fn(&Affine) -> f32| {
            let v: Vec<f32> = views.iter().map(f).collect();
            v.iter().cloned().fold(f32::MIN, f32::max) - v.iter().cloned().fold(f32::MAX, f32::min)
        };
        assert!(spread(&|m| m[2]) + spread(&|m| m[5]) > 5.0, "pans");
        assert!(
            spread(&|m| (m[0] * m[0] + m[3] * m[3]).sqrt()) > 0.01,
            "zooms"
        );
        assert!(spread(&|m| m[3].atan2(m[0])) > 0.05, "turns");
    }

    /// Backgrounds have photographs' spectra: power falls with frequency roughly as 1/f² (amplitude 1/f),
    /// measured on a row-wise DFT of the luminance.
    #[test]
    fn backgrounds_have_a_falling_power_spectrum() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let palette: Vec<[f32; 3]> = (0..5).map(|_| natural_colour(&mut rng, 0.1)).collect();
        let t = Texture::dead_leaves(&mut rng, 256, 128, &palette, (3.0, 180.0), 0.3);
        let power_at = |k: usize| {
            let mut p = 0.0f64;
            for y in 0..t.h {
                let (mut re, mut im) = (0.0f64, 0.0f64);
                for x in 0..t.w {
                    let c = t.pixels[y * t.w + x];
                    let l = (c[0] + c[1] + c[2]) as f64 / 3.0;
                    let ph = std::f64::consts::TAU * (k * x) as f64 / t.w as f64;
                    re += l * ph.cos();
                    im += l * ph.sin();
                }
                p += re * re + im * im;
            }
            p
        };
        let (p4, p16, p64) = (power_at(4), power_at(16), power_at(64));
        // 1/f² would be ×16 per factor 4; accept a slope between 1/f and 1/f³.
        for (lo, hi) in [(p4, p16), (p16, p64)] {
            let ratio = lo / hi;
            assert!((4.0..64.0).contains(&ratio), "{p4:.3e} {p16:.3e} {p64:.3e}");
        }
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
