//! Freely licensed photographs as the ground and the objects of generated scenes ([`super::Scenes::Photos`]).
//!
//! Fifteen photographs from Debian's `lomiri-wallpapers-16.04` and `lomiri-wallpapers-20.04` packages
//! (CC0-1.0, CC-BY-4.0, CC-BY-SA-3.0/4.0; authors and licences in `assets/photos/SOURCES.md`), resized to
//! 960 pixels on the long side, are compiled into the library. A quarter of them is held out of every training
//! format: the benchmark format (`uavdark135`) draws its scenes from those only, so a benchmark generated from
//! photographs measures photographs the training data never showed.

use std::sync::OnceLock;

use image::RgbImage;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{bilinear, gaussian, Mover, Object, Texture};
use crate::error::{DataError, Result};

macro_rules! photos {
    ($($name:literal),+ $(,)?) => {
        &[$(($name, include_bytes!(concat!("../../assets/photos/", $name)) as &[u8])),+]
    };
}

/// The photographs, in a fixed order (the held-out ones are every fourth, from the first).
const PHOTOS: &[(&str, &[u8])] = photos!(
    "aitzgorri-aitzol_berasategi.jpg",
    "analogpattern-peter_nerlich.jpg",
    "bridge-sander_klootwijk.jpg",
    "dragonfly-bolly.jpg",
    "free-peter_nerlich.jpg",
    "friends-aitzol_berasategi.jpg",
    "greentock-peter_nerlich.jpg",
    "kleiber-lukas_baubkus.jpg",
    "life-aitzol_berasategi.jpg",
    "picosdeeuropa-aitzol_berasategi.jpg",
    "picture_0b-freespace.jpg",
    "picture_1a-freespace.jpg",
    "seeding-clements_engelhardt.jpg",
    "sunset-aitzol_berasategi.jpg",
    "wine-jakkub_mede.jpg",
);

/// Which photographs a data set draws from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum PhotoSet {
    /// Three quarters of them: every training format.
    Training,
    /// The other quarter: the benchmark format.
    HeldOut,
}

impl PhotoSet {
    fn indices(self) -> Vec<usize> {
        (0..PHOTOS.len())
            .filter(|i| (i % 4 == 0) == (self == Self::HeldOut))
            .collect()
    }
}

/// The decoded photographs, once per process.
fn decoded() -> Result<&'static [RgbImage]> {
    static DECODED: OnceLock<std::result::Result<Vec<RgbImage>, String>> = OnceLock::new();
    DECODED
        .get_or_init(|| {
            PHOTOS
                .iter()
                .map(|(name, bytes)| {
                    image::load_from_memory(bytes)
                        .map(|im| im.to_rgb8())
                        .map_err(|e| format!("the built-in photograph {name} does not decode: {e}"))
                })
                .collect()
        })
        .as_deref()
        .map_err(|e| DataError::Config(e.clone()))
}

/// Bilinear sample of a photograph at a real position, clamped to its edges.
fn sample(photo: &RgbImage, x: f32, y: f32) -> [f32; 3] {
    let dims = (photo.width() as usize, photo.height() as usize);
    bilinear(dims, x, y, |i, j| {
        photo.get_pixel(i as u32, j as u32).0.map(f32::from)
    })
}

/// A `w` × `h` texture resampled from the photograph's region `(x, y, cw, ch)`, mirrored if asked, under a
/// brightness gain (photographs differ in exposure).
fn resample(
    photo: &RgbImage,
    region: (f32, f32, f32, f32),
    w: usize,
    h: usize,
    mirror: bool,
    gain: f32,
) -> Texture {
    let (x0, y0, cw, ch) = region;
    let mut pixels = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let u = (x as f32 + 0.5) / w as f32;
            let u = if mirror { 1.0 - u } else { u };
            let v = (y as f32 + 0.5) / h as f32;
            let c = sample(photo, x0 + u * cw - 0.5, y0 + v * ch - 0.5);
            pixels.push(c.map(|c| c * gain));
        }
    }
    Texture { w, h, pixels }
}

/// Gradient energy of a photograph's region, on a coarse grid: how much is going on in it.
fn texture_energy(photo: &RgbImage, (x0, y0, cw, ch): (f32, f32, f32, f32)) -> f32 {
    const N: usize = 12;
    let luma = |x: f32, y: f32| {
        let c = sample(photo, x, y);
        0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
    };
    let (dx, dy) = (cw / N as f32, ch / N as f32);
    let mut e = 0.0;
    for j in 0..N {
        for i in 0..N {
            let (x, y) = (x0 + i as f32 * dx, y0 + j as f32 * dy);
            let c = luma(x, y);
            e += (luma(x + dx, y) - c).abs() + (luma(x, y + dy) - c).abs();
        }
    }
    e
}

/// The side of an object's texture: the photograph is resampled to it once.
const OBJECT_SIDE: usize = 64;

/// An object cut from photograph `index`: the most textured of a few square regions of 8-30% of its short side
/// (an object-like region rather than a patch of sky), with the shading of a rounded solid.
fn object(rng: &mut ChaCha8Rng, photos: &[RgbImage], index: usize) -> Object {
    let photo = &photos[index];
    let (pw, ph) = (photo.width() as f32, photo.height() as f32);
    let side = pw.min(ph) * rng.random_range(0.08..0.3f32);
    let mut best = (f32::MIN, (0.0, 0.0, side, side));
    for _ in 0..4 {
        let region = (
            rng.random_range(0.0..pw - side),
            rng.random_range(0.0..ph - side),
            side,
            side,
        );
        let e = texture_energy(photo, region);
        if e > best.0 {
            best = (e, region);
        }
    }
    let mirror = rng.random_bool(0.5);
    let gain = (0.15 * gaussian(rng)).exp();
    let texture = resample(photo, best.1, OBJECT_SIDE, OBJECT_SIDE, mirror, gain);
    Object::shaded(rng, texture, (0.55, 0.9))
}

/// The ground of one scene (`w` × `h` pixels: twice the frame, as the camera needs) from one photograph of the
/// set, and its target and two distractors cut from other photographs: the target from one, a look-alike from
/// the same one, and one from a third.
pub(super) fn ground_and_movers(
    rng: &mut ChaCha8Rng,
    set: PhotoSet,
    (w, h): (usize, usize),
    frame: (f64, f64),
    size_mul: f64,
) -> Result<(Texture, Mover<Object>, Vec<Mover<Object>>)> {
    let photos = decoded()?;
    let mut pool = set.indices();
    let mut draw = |rng: &mut ChaCha8Rng| pool.swap_remove(rng.random_range(0..pool.len()));
    let ground = draw(rng);
    let photo = &photos[ground];
    let (pw, ph) = (photo.width() as f32, photo.height() as f32);
    // A region of the ground's aspect covering 55-100% of the photograph's width or height, whichever binds.
    let aspect = w as f32 / h as f32;
    let fit = pw.min(ph * aspect);
    let cw = fit * rng.random_range(0.55..1.0f32);
    let ch = cw / aspect;
    let region = (
        rng.random_range(0.0..=pw - cw),
        rng.random_range(0.0..=ph - ch),
        cw,
        ch,
    );
    let mirror = rng.random_bool(0.5);
    let gain = (0.2 * gaussian(rng)).exp();
    let background = resample(photo, region, w, h, mirror, gain);
    let target_photo = draw(rng);
    let other_photo = draw(rng);
    let (fw, fh) = frame;
    let target = Mover::random(rng, fw, fh, size_mul, |r| object(r, photos, target_photo));
    let distractors = vec![
        Mover::random(rng, fw, fh, size_mul, |r| object(r, photos, target_photo)),
        Mover::random(rng, fw, fh, size_mul, |r| object(r, photos, other_photo)),
    ];
    Ok((background, target, distractors))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_photograph_decodes_and_the_sets_split_them() {
        let photos = decoded().unwrap();
        assert_eq!(photos.len(), PHOTOS.len());
        for (im, (name, _)) in photos.iter().zip(PHOTOS) {
            assert!(
                im.width().max(im.height()) == 960,
                "{name}: {:?}",
                im.dimensions()
            );
        }
        let (train, held) = (PhotoSet::Training.indices(), PhotoSet::HeldOut.indices());
        assert_eq!(train.len() + held.len(), PHOTOS.len());
        assert!(
            held.len() >= 3 && train.len() >= 3,
            "each set needs a ground and two objects"
        );
        assert!(train.iter().all(|i| !held.contains(i)));
    }

    #[test]
    fn the_ground_is_the_photograph_resampled() {
        let photos = decoded().unwrap();
        let photo = &photos[0];
        let (pw, ph) = (photo.width() as f32, photo.height() as f32);
        let whole = |mirror| {
            resample(
                photo,
                (0.0, 0.0, pw, ph),
                pw as usize,
                ph as usize,
                mirror,
                1.0,
            )
        };
        // The whole photograph at its own size, unmirrored, gain 1: the pixels themselves.
        let t = whole(false);
        for (x, y) in [
            (0usize, 0usize),
            (17, 301),
            (pw as usize - 1, ph as usize - 1),
        ] {
            let want = photo.get_pixel(x as u32, y as u32).0.map(f32::from);
            assert_eq!(t.pixels[y * t.w + x], want, "({x}, {y})");
        }
        // Mirrored: the first column is the photograph's last.
        let m = whole(true);
        let last = photo.get_pixel(pw as u32 - 1, 5).0.map(f32::from);
        assert_eq!(m.pixels[5 * m.w], last);
    }

    #[test]
    fn a_scene_has_a_ground_of_its_size_and_textured_objects() {
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let (ground, target, distractors) =
                ground_and_movers(&mut rng, PhotoSet::HeldOut, (640, 480), (320.0, 240.0), 1.0)
                    .unwrap();
            assert_eq!((ground.w, ground.h), (640, 480));
            assert_eq!(distractors.len(), 2);
            assert_eq!(target.look.texture.w, OBJECT_SIDE);
            // Textured regions: the target's texture is not flat.
            let mean: f32 = target.look.texture.pixels.iter().map(|p| p[1]).sum::<f32>()
                / target.look.texture.pixels.len() as f32;
            let var: f32 = target
                .look
                .texture
                .pixels
                .iter()
                .map(|p| (p[1] - mean).powi(2))
                .sum::<f32>()
                / target.look.texture.pixels.len() as f32;
            assert!(var > 1.0, "seed {seed}: flat target (variance {var})");
        }
    }
}
