//! Night as a camera sees it: a day frame re-exposed in linear light under street lighting and pushed through
//! a small drone camera's sensor, image pipeline and downlink.
//!
//! One [`NightCamera`] is drawn per sequence ([`NightCamera::random`]) and renders every frame of it, so a
//! sequence keeps its lights, cast and sensor while the noise changes from frame to frame. The steps, in the
//! order a camera applies them:
//!
//! 1. sRGB is undone: light adds and scales in linear units, not in gamma-encoded bytes;
//! 2. motion blur along one direction (the camera moves during a long night exposure);
//! 3. the scene is lit by a dim ambient light and by local street lights (sodium, LED, metal halide, each
//!    with its colour), pools of light that fall off with distance, with vignetting; the light reaching the
//!    sensor is a fraction of the day's (exposure ×0.02–0.3);
//! 4. lamps in view add glare and bloom on top, not scaled by the surface they are seen against;
//! 5. the sensor counts photons: shot noise with variance equal to the electron count, plus read noise, then
//!    the analogue gain amplifies signal and noise alike;
//! 6. black level subtraction clips the darkest regions to zero; the white balance only partly corrects the
//!    cast; a tone curve and the sRGB gamma encode the result, highlights clip at 255;
//! 7. the downlink's JPEG compression (quality 20–70) adds block and ringing artefacts.
//!
//! Everything random comes from the caller's `ChaCha8Rng`, consumed in a fixed order, so a seed gives the same
//! bytes on every run.

use std::path::{Path, PathBuf};

use image::{codecs::jpeg::JpegEncoder, Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{DataError, Result};

/// Maps frame pixel coordinates to scene coordinates: `(a·x + b·y + c, d·x + e·y + f)`. Lights live in the
/// scene, so a camera that pans, zooms or rotates sees them move with the ground.
pub type Affine = [f32; 6];

/// The identity [`Affine`]: frame and scene coordinates are the same.
pub const IDENTITY: Affine = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];

/// Linear-light colours of common street lights (relative, green near 1).
const SODIUM: [f32; 3] = [1.0, 0.58, 0.18];
const WARM_LED: [f32; 3] = [1.0, 0.82, 0.58];
const COOL_LED: [f32; 3] = [0.82, 0.93, 1.0];
const METAL_HALIDE: [f32; 3] = [0.85, 1.0, 0.8];
const SKY_GLOW: [f32; 3] = [0.55, 0.72, 1.0];
const ILLUMINANTS: [[f32; 3]; 5] = [SODIUM, WARM_LED, COOL_LED, METAL_HALIDE, SKY_GLOW];

/// A street light: a pool of light on the ground and, when `glare` is above zero, a lamp seen in the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Light {
    /// Position in scene coordinates (pixels).
    pub x: f32,
    pub y: f32,
    /// Radius of the pool, in pixels: the light falls to half at this distance.
    pub radius: f32,
    /// Illuminance at the centre relative to the ambient light.
    pub strength: f32,
    pub colour: [f32; 3],
    /// Brightness of the lamp's glare in linear units at the sensor (0: the lamp is not in view).
    pub glare: f32,
}

/// One camera at night: the lighting, the sensor and the pipeline of one sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct NightCamera {
    /// Light reaching the sensor relative to the day frame (0.02–0.3).
    pub exposure: f32,
    /// Analogue gain: scales signal, shot noise and read noise together.
    pub gain: f32,
    /// Electrons a white pixel collects at day exposure (small sensors: a few thousand).
    pub full_well: f32,
    /// Read noise in electrons.
    pub read_noise: f32,
    /// Ambient light level (moon, sky glow) and its colour.
    pub ambient: f32,
    pub ambient_colour: [f32; 3],
    pub lights: Vec<Light>,
    /// Camera white balance gains per channel (partial correction of the dominant light).
    pub white_balance: [f32; 3],
    /// Black level subtracted after the gain, in linear units: values below it clip to 0.
    pub black_level: f32,
    /// Extra power on the encoded values: above 1 crushes the shadows, below 1 lifts them.
    pub tone_gamma: f32,
    /// Vignetting: relative fall-off of light at the frame corners.
    pub vignette: f32,
    /// Motion blur length in pixels and its direction in radians.
    pub blur_length: f32,
    pub blur_angle: f32,
    /// JPEG quality of the downlink.
    pub jpeg_quality: u8,
}

impl NightCamera {
    /// A random night for a scene of `scene_w` × `scene_h` pixels (where its lights are placed).
    pub fn random(rng: &mut ChaCha8Rng, scene_w: f32, scene_h: f32) -> Self {
        // 0.02–0.3, log-uniform.
        let exposure = 0.02 * 15f32.powf(rng.random_range(0.0..1.0));
        // Auto-exposure raises the gain to make up for part of the missing light, but only up to 2x:
        // night frames stay at about 0.02-0.6 of day brightness, with the noise that implies.
        let target = rng.random_range(0.03..0.25f32);
        let gain = (target / exposure).clamp(1.0, 2.0);
        let ambient_colour = ILLUMINANTS[rng.random_range(0..ILLUMINANTS.len())];
        // Mixed lighting: each lamp its own type, most often the same as the scene's dominant one.
        let dominant = ILLUMINANTS[rng.random_range(0..4)];
        let n_lights = rng.random_range(0..6usize);
        let lights = (0..n_lights)
            .map(|_| {
                let colour = if rng.random_bool(0.6) {
                    dominant
                } else {
                    ILLUMINANTS[rng.random_range(0..4)]
                };
                Light {
                    x: rng.random_range(0.0..scene_w),
                    y: rng.random_range(0.0..scene_h),
                    radius: rng.random_range(0.08..0.4) * scene_w.min(scene_h),
                    strength: rng.random_range(0.5..4.0),
                    colour,
                    glare: if rng.random_bool(0.4) {
                        rng.random_range(0.3..3.0)
                    } else {
                        0.0
                    },
                }
            })
            .collect();
        let wb_strength = rng.random_range(0.0..0.8f32);
        let white_balance = std::array::from_fn(|c| (dominant[1] / dominant[c]).powf(wb_strength));
        Self {
            exposure,
            gain,
            full_well: 400.0 * 10f32.powf(rng.random_range(0.0..1.0)), // 400–4000 e-
            read_noise: rng.random_range(1.5..8.0),
            ambient: rng.random_range(0.15..1.0),
            ambient_colour,
            lights,
            white_balance,
            black_level: rng.random_range(0.0..0.012),
            tone_gamma: rng.random_range(0.85..1.35),
            vignette: rng.random_range(0.0..0.5),
            blur_length: if rng.random_bool(0.5) {
                rng.random_range(0.0..4.0)
            } else {
                0.0
            },
            blur_angle: rng.random_range(0.0..std::f32::consts::PI),
            jpeg_quality: rng.random_range(20..71),
        }
    }

    /// Renders one night frame of `day` seen through `frame_to_scene`; the noise comes from `rng`.
    pub fn render(
        &self,
        day: &RgbImage,
        frame_to_scene: Affine,
        rng: &mut ChaCha8Rng,
    ) -> Result<RgbImage> {
        let raw = self.render_raw(day, frame_to_scene, rng);
        downlink(&raw, self.jpeg_quality)
    }

    /// [`render`](Self::render) without the downlink's compression.
    pub fn render_raw(
        &self,
        day: &RgbImage,
        frame_to_scene: Affine,
        rng: &mut ChaCha8Rng,
    ) -> RgbImage {
        let (w, h) = day.dimensions();
        let to_linear: Vec<f32> = (0..256).map(|v| srgb_to_linear(v as f32 / 255.0)).collect();
        let linear: Vec<[f32; 3]> = day
            .pixels()
            .map(|p| p.0.map(|v| to_linear[v as usize]))
            .collect();
        let linear = motion_blur(
            &linear,
            w as usize,
            h as usize,
            self.blur_length,
            self.blur_angle,
        );
        // The encoding curve is tabulated finely over the clipped linear range.
        const STEPS: usize = 4096;
        let encode: Vec<f32> = (0..=STEPS)
            .map(|i| {
                let v = i as f32 / STEPS as f32;
                (srgb_from_linear(v).powf(self.tone_gamma) * 255.0 + 0.5).clamp(0.0, 255.0)
            })
            .collect();
        let [a, b, c, d, e, f] = frame_to_scene;
        let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
        let corner2 = cx * cx + cy * cy;
        let mut out = RgbImage::new(w, h);
        let mut spare: Option<f32> = None;
        let mut normal = || match spare.take() {
            Some(z) => z,
            None => {
                let (z0, z1) = gaussian_pair(rng);
                spare = Some(z1);
                z0
            }
        };
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
                let (sx, sy) = (a * fx + b * fy + c, d * fx + e * fy + f);
                let r2 = ((fx - cx).powi(2) + (fy - cy).powi(2)) / corner2;
                let fall = 1.0 - self.vignette * r2;
                let mut light = self.ambient_colour.map(|v| v * self.ambient);
                let mut glare = [0.0f32; 3];
                for l in &self.lights {
                    let d2 = ((sx - l.x).powi(2) + (sy - l.y).powi(2)) / (l.radius * l.radius);
                    let pool = l.strength / (1.0 + d2);
                    for (v, col) in light.iter_mut().zip(l.colour) {
                        *v += pool * col;
                    }
                    if l.glare > 0.0 {
                        // A bright core and a wide halo (bloom in the lens and the sensor).
                        let core = 1.0 / (1.0 + 400.0 * d2).powi(2);
                        let halo = 0.15 / (1.0 + 25.0 * d2);
                        for (g, col) in glare.iter_mut().zip(l.colour) {
                            *g += l.glare * (core + halo) * col;
                        }
                    }
                }
                let p = linear[(y * w + x) as usize];
                let mut px = [0u8; 3];
                for ch in 0..3 {
                    // Scene light is normalised so an ambient of 1 with no lamps is the day's exposure.
                    let signal = (p[ch] * light[ch] * self.exposure * fall + glare[ch]).max(0.0);
                    let electrons = signal * self.full_well;
                    // Shot noise (variance = electrons) and read noise are independent Gaussians: one draw
                    // with their summed variance is the same distribution at half the cost.
                    let sigma = (electrons + self.read_noise * self.read_noise).sqrt();
                    let noisy = electrons + sigma * normal();
                    let v = noisy / self.full_well * self.gain * self.white_balance[ch]
                        - self.black_level;
                    let i = (v.clamp(0.0, 1.0) * STEPS as f32) as usize;
                    px[ch] = encode[i] as u8;
                }
                out.put_pixel(x, y, Rgb(px));
            }
        }
        out
    }
}

/// Renders the frames of `input` (a folder of JPEG/PNG frames of one size, in natural order) as one night
/// sequence into `output` as JPEG files of the same names (`.jpg`): one camera drawn from `seed`, the noise of
/// each frame from the same stream, so a seed gives the same bytes. The frames do not move on a ground here, so
/// the lights stay in place in the frame. Returns the number of frames written.
pub fn render_frame_folder(input: &Path, output: &Path, seed: u64) -> Result<usize> {
    let frames = crate::listing::list_frames(input)?;
    let Some((w, h)) = crate::image_io::check_one_size(&frames)? else {
        return Err(DataError::format(
            input,
            "no JPEG or PNG frames in this folder",
        ));
    };
    if crate::listing::list_frames(output).is_ok_and(|f| !f.is_empty()) {
        return Err(DataError::format(
            output,
            "output folder already holds frames; choose a new folder",
        ));
    }
    let names: Vec<PathBuf> = frames
        .iter()
        .map(|f| Path::new(f.file_name().unwrap_or_default()).with_extension("jpg"))
        .collect();
    // `1.png` and `1.jpg` would both become `1.jpg`, the second overwriting the first.
    let mut seen = std::collections::BTreeMap::new();
    for (frame, name) in frames.iter().zip(&names) {
        if let Some(earlier) = seen.insert(name, frame) {
            return Err(DataError::format(
                input,
                format!(
                    "{} and {} would both be written as {}: rename one",
                    crate::listing::file_name(earlier),
                    crate::listing::file_name(frame),
                    name.display()
                ),
            ));
        }
    }
    let created = !output.exists();
    dcpt_io::create_dir_all(output).map_err(|e| DataError::io(output, e))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let camera = NightCamera::random(&mut rng, w as f32, h as f32);
    let mut written = Vec::with_capacity(frames.len());
    let rendered = frames.iter().zip(&names).try_for_each(|(frame, name)| {
        let day = crate::image_io::read_rgb(frame)?;
        let night = camera.render(&day, IDENTITY, &mut rng)?;
        let path = output.join(name);
        let bytes = crate::synth::encode_jpeg(&night)?;
        dcpt_io::write_atomic(&path, &bytes).map_err(|e| DataError::io(&path, e))?;
        written.push(path);
        Ok(())
    });
    if rendered.is_err() {
        // A part of a sequence is no sequence, and a rerun into the same folder would be refused: take back
        // what this run wrote, so the folder is as it was before.
        for path in &written {
            let _ = std::fs::remove_file(path);
        }
        if created {
            let _ = std::fs::remove_dir(output);
        }
    }
    rendered.map(|()| frames.len())
}

/// Compresses and decodes a frame as a drone's JPEG downlink does.
pub fn downlink(img: &RgbImage, quality: u8) -> Result<RgbImage> {
    let mut buf = Vec::new();
    JpegEncoder::new_with_quality(&mut buf, quality.clamp(1, 100))
        .encode_image(img)
        .map_err(|e| DataError::Config(format!("JPEG encoding failed: {e}")))?;
    image::load_from_memory_with_format(&buf, image::ImageFormat::Jpeg)
        .map(|d| d.to_rgb8())
        .map_err(|e| DataError::Config(format!("JPEG decoding of the downlink failed: {e}")))
}

fn srgb_to_linear(v: f32) -> f32 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

fn srgb_from_linear(v: f32) -> f32 {
    if v <= 0.003_130_8 {
        v * 12.92
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// Averages `length` pixels along `angle` (a box kernel); a copy when shorter than a pixel.
fn motion_blur(src: &[[f32; 3]], w: usize, h: usize, length: f32, angle: f32) -> Vec<[f32; 3]> {
    let taps = length.round() as i64;
    if taps < 1 {
        return src.to_vec();
    }
    let (dy, dx) = angle.sin_cos();
    let offsets: Vec<(i64, i64)> = (-taps..=taps)
        .map(|k| {
            let t = k as f32 * 0.5;
            ((t * dx).round() as i64, (t * dy).round() as i64)
        })
        .collect();
    let n = offsets.len() as f32;
    let mut out = Vec::with_capacity(src.len());
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let mut acc = [0.0f32; 3];
            for &(ox, oy) in &offsets {
                let xx = (x + ox).clamp(0, w as i64 - 1) as usize;
                let yy = (y + oy).clamp(0, h as i64 - 1) as usize;
                let p = src[yy * w + xx];
                for c in 0..3 {
                    acc[c] += p[c];
                }
            }
            out.push(acc.map(|v| v / n));
        }
    }
    out
}

/// Two independent standard normal draws (Box–Muller).
pub(crate) fn gaussian_pair(rng: &mut ChaCha8Rng) -> (f32, f32) {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random_range(0.0..1.0);
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (std::f32::consts::TAU * u2).sin_cos();
    (r * c, r * s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A mid-grey frame with a bright and a dark half, so clipping and casts have something to act on.
    fn frame() -> RgbImage {
        RgbImage::from_fn(96, 64, |x, y| {
            let v = if x < 48 { 200 } else { 90 } + (y % 8) as u8;
            Rgb([v, v, v])
        })
    }

    fn plain(exposure: f32, gain: f32) -> NightCamera {
        NightCamera {
            exposure,
            gain,
            full_well: 1000.0,
            read_noise: 3.0,
            ambient: 1.0,
            ambient_colour: [1.0, 1.0, 1.0],
            lights: Vec::new(),
            white_balance: [1.0, 1.0, 1.0],
            black_level: 0.0,
            tone_gamma: 1.0,
            vignette: 0.0,
            blur_length: 0.0,
            blur_angle: 0.0,
            jpeg_quality: 90,
        }
    }

    fn channel_means(img: &RgbImage) -> [f64; 3] {
        let n = (img.width() * img.height()) as f64;
        let mut m = [0.0; 3];
        for p in img.pixels() {
            for (v, &b) in m.iter_mut().zip(&p.0) {
                *v += b as f64 / n;
            }
        }
        m
    }

    fn rng() -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(3)
    }

    #[test]
    fn brightness_falls_with_exposure() {
        let day = frame();
        let mean = |e: f32| {
            let m = channel_means(&plain(e, 2.0).render_raw(&day, IDENTITY, &mut rng()));
            m.iter().sum::<f64>() / 3.0
        };
        let (hi, mid, lo) = (mean(0.3), mean(0.1), mean(0.02));
        assert!(hi > mid && mid > lo, "{hi} {mid} {lo}");
        assert!(hi < channel_means(&day)[0], "night is darker than day");
    }

    #[test]
    fn noise_variance_grows_with_gain() {
        // A flat frame: all variation is noise. Same light at the sensor, more gain, darker scene for less
        // photons: the encoded mean is held similar by exposure × gain.
        let flat = RgbImage::from_pixel(64, 64, Rgb([128, 128, 128]));
        let variance = |exposure: f32, gain: f32| {
            let img = plain(exposure, gain).render_raw(&flat, IDENTITY, &mut rng());
            let v: Vec<f64> = img.pixels().map(|p| p.0[1] as f64).collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (
                v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64,
                m,
            )
        };
        let (low_gain, m1) = variance(0.2, 1.0);
        let (high_gain, m2) = variance(0.02, 10.0);
        assert!((m1 - m2).abs() < 8.0, "means {m1} {m2}");
        assert!(high_gain > 3.0 * low_gain, "{low_gain} -> {high_gain}");
    }

    #[test]
    fn output_stays_in_range_and_clips_dark_regions() {
        let day = frame();
        let mut cam = plain(0.05, 1.0);
        cam.black_level = 0.02;
        let img = cam.render_raw(&day, IDENTITY, &mut rng());
        let zeros = img.pixels().filter(|p| p.0[1] == 0).count();
        assert!(
            zeros > (img.width() * img.height() / 4) as usize,
            "the dark half clips: {zeros}"
        );
        // A strong lamp in view saturates near its centre.
        cam.lights.push(Light {
            x: 20.0,
            y: 20.0,
            radius: 30.0,
            strength: 3.0,
            colour: [1.0, 1.0, 1.0],
            glare: 50.0,
        });
        let lit = cam.render_raw(&day, IDENTITY, &mut rng());
        assert_eq!(lit.get_pixel(20, 20).0, [255, 255, 255]);
    }

    #[test]
    fn casts_change_channel_ratios() {
        let day = frame();
        let mut cam = plain(0.2, 1.5);
        let neutral = channel_means(&cam.render_raw(&day, IDENTITY, &mut rng()));
        cam.ambient_colour = SODIUM;
        let sodium = channel_means(&cam.render_raw(&day, IDENTITY, &mut rng()));
        let ratio = |m: [f64; 3]| m[0] / m[2];
        assert!((ratio(neutral) - 1.0).abs() < 0.1, "{neutral:?}");
        assert!(ratio(sodium) > 1.6, "sodium is orange: {sodium:?}");
        // The white balance pulls it back part of the way.
        cam.white_balance = std::array::from_fn(|c| (SODIUM[1] / SODIUM[c]).powf(0.5));
        let balanced = channel_means(&cam.render_raw(&day, IDENTITY, &mut rng()));
        assert!(ratio(balanced) < ratio(sodium) && ratio(balanced) > ratio(neutral));
    }

    #[test]
    fn same_seed_same_bytes() {
        let day = frame();
        let draw = || {
            let mut r = ChaCha8Rng::seed_from_u64(11);
            let cam = NightCamera::random(&mut r, 96.0, 64.0);
            cam.render(&day, IDENTITY, &mut r).unwrap()
        };
        assert_eq!(draw(), draw());
        let mut r = ChaCha8Rng::seed_from_u64(12);
        let other = NightCamera::random(&mut r, 96.0, 64.0);
        assert_ne!(
            other,
            NightCamera::random(&mut ChaCha8Rng::seed_from_u64(11), 96.0, 64.0)
        );
    }

    #[test]
    fn a_frame_folder_renders_the_same_bytes_for_a_seed() {
        let dir = tempfile::tempdir().unwrap();
        let day = dir.path().join("day");
        std::fs::create_dir_all(&day).unwrap();
        for k in 1..=3 {
            crate::image_io::write_png(&frame(), &day.join(format!("{k:05}.png"))).unwrap();
        }
        let run = |out: &str, seed: u64| {
            let out = dir.path().join(out);
            assert_eq!(render_frame_folder(&day, &out, seed).unwrap(), 3);
            std::fs::read(out.join("00002.jpg")).unwrap()
        };
        assert_eq!(run("a", 5), run("b", 5));
        assert_ne!(run("c", 5), run("d", 6));
        let msg = render_frame_folder(&day, &dir.path().join("a"), 5)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("already holds frames"), "{msg}");
        let empty = dir.path().join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        let msg = render_frame_folder(&empty, &dir.path().join("e"), 5)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("empty") && msg.contains("no JPEG or PNG"),
            "{msg}"
        );
        // Two inputs that would be written under one name: refused before anything is written.
        crate::image_io::write_png(&frame(), &day.join("00002.jpg")).unwrap();
        let out = dir.path().join("f");
        let msg = render_frame_folder(&day, &out, 5).unwrap_err().to_string();
        assert!(
            msg.contains("00002.jpg and 00002.png would both be written as 00002.jpg"),
            "{msg}"
        );
        assert!(!out.exists());
    }

    /// A frame that cannot be read half way through takes back the frames written before it, so the folder is
    /// as it was and the same command can run again once the frame is fixed.
    #[test]
    fn a_failed_render_leaves_no_frames_behind() {
        let dir = tempfile::tempdir().unwrap();
        let day = dir.path().join("day");
        std::fs::create_dir_all(&day).unwrap();
        for k in 1..=3 {
            crate::image_io::write_png(&frame(), &day.join(format!("{k:05}.png"))).unwrap();
        }
        let good = std::fs::read(day.join("00003.png")).unwrap();
        std::fs::write(day.join("00003.png"), &good[..good.len() / 2]).unwrap();
        for existed in [false, true] {
            let out = dir.path().join(format!("out-{existed}"));
            if existed {
                std::fs::create_dir_all(&out).unwrap();
                std::fs::write(out.join("notes.txt"), b"mine").unwrap();
            }
            let msg = render_frame_folder(&day, &out, 5).unwrap_err().to_string();
            assert!(msg.contains("00003.png"), "{msg}");
            if existed {
                let left: Vec<_> = std::fs::read_dir(&out)
                    .unwrap()
                    .flatten()
                    .map(|e| e.file_name())
                    .collect();
                assert_eq!(left, vec![std::ffi::OsString::from("notes.txt")]);
            } else {
                assert!(!out.exists());
            }
        }
        std::fs::write(day.join("00003.png"), &good).unwrap();
        assert_eq!(
            render_frame_folder(&day, &dir.path().join("out-true"), 5).unwrap(),
            3
        );
    }
}
