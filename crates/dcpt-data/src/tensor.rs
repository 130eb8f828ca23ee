//! Images to normalised network input (SPEC §2): RGB u8 → f32 / 255, minus ImageNet mean, over its std, NCHW.

use candle_core::{Device, Tensor};
use image::RgbImage;

use crate::error::{DataError, Result};

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Appends the planar, normalised values of `img` (C, H, W order) to `out`.
pub fn normalise_into(img: &RgbImage, out: &mut Vec<f32>) {
    let (w, h) = img.dimensions();
    let n = (w * h) as usize;
    let start = out.len();
    out.resize(start + 3 * n, 0.0);
    let planes = &mut out[start..];
    let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * IMAGENET_STD[c]));
    let shift: [f32; 3] = std::array::from_fn(|c| IMAGENET_MEAN[c] / IMAGENET_STD[c]);
    for (i, p) in img.as_raw().chunks_exact(3).enumerate() {
        for c in 0..3 {
            planes[c * n + i] = p[c] as f32 * scale[c] - shift[c];
        }
    }
}

/// `(1, 3, H, W)` f32 normalised tensor of one image.
pub fn image_to_tensor(img: &RgbImage, device: &Device) -> Result<Tensor> {
    images_to_tensor(std::slice::from_ref(img), device)
}

/// `(B, 3, H, W)` f32 normalised tensor of same-sized images.
pub fn images_to_tensor(imgs: &[RgbImage], device: &Device) -> Result<Tensor> {
    let first = imgs
        .first()
        .ok_or_else(|| DataError::Config("images_to_tensor: no images".into()))?;
    let (w, h) = first.dimensions();
    let mut data = Vec::with_capacity(imgs.len() * 3 * (w * h) as usize);
    for (i, img) in imgs.iter().enumerate() {
        if img.dimensions() != (w, h) {
            return Err(DataError::Config(format!(
                "images_to_tensor: image {i} is {:?}, expected {:?}",
                img.dimensions(),
                (w, h)
            )));
        }
        normalise_into(img, &mut data);
    }
    Ok(Tensor::from_vec(
        data,
        (imgs.len(), 3, h as usize, w as usize),
        device,
    )?)
}
