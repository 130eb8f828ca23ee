//! Crop parity with the authors' `sample_target` on a real photo (`crop_ref.safetensors` in the
//! reference folder, see `dcpt_model::reference`).

use candle_core::{DType, Device, Tensor};
use dcpt_data::{crop_target, map_box_from_crop, map_box_to_crop};
use dcpt_model::reference_or_skip;

fn u8_vec(t: &Tensor) -> Vec<u8> {
    t.flatten_all().unwrap().to_vec1::<u8>().unwrap()
}

#[test]
fn crop_matches_reference() {
    let Some(dir) =
        reference_or_skip!("crop_ref.safetensors").and(reference_or_skip!("coffee.png"))
    else {
        return;
    };
    let dir = dir.parent().unwrap().to_path_buf();
    let refs =
        candle_core::safetensors::load(dir.join("crop_ref.safetensors"), &Device::Cpu).unwrap();
    let img = image::open(dir.join("coffee.png")).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (600, 400));
    let boxes = refs["boxes"]
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec2::<f64>()
        .unwrap();
    let mut worst = 0u8;
    let mut total_diff = 0u64;
    let mut count = 0u64;
    for (i, b) in boxes.iter().enumerate() {
        let bbox = [b[0], b[1], b[2], b[3]];
        for (kind, factor, out) in [("template", 2.0, 128u32), ("search", 4.0, 256u32)] {
            let crop = crop_target(&img, bbox, factor, out).unwrap();
            let rf = refs[&format!("{kind}.{i}.resize_factor")]
                .to_dtype(DType::F64)
                .unwrap()
                .to_vec1::<f64>()
                .unwrap()[0];
            assert_eq!(crop.resize_factor, rf, "{kind}.{i} resize_factor");
            let mask = u8_vec(&refs[&format!("{kind}.{i}.att_mask")]);
            let ours: Vec<u8> = crop
                .padding_mask
                .as_raw()
                .iter()
                .map(|&m| (m != 0) as u8)
                .collect();
            let wrong = mask.iter().zip(&ours).filter(|(a, b)| a != b).count();
            assert_eq!(wrong, 0, "{kind}.{i}: {wrong} padding-mask pixels differ");
            let pix = u8_vec(&refs[&format!("{kind}.{i}.crop")]);
            assert_eq!(pix.len(), crop.image.as_raw().len());
            for (a, b) in pix.iter().zip(crop.image.as_raw()) {
                let d = a.abs_diff(*b);
                worst = worst.max(d);
                total_diff += d as u64;
                count += 1;
            }
        }
    }
    eprintln!(
        "crop parity: max per-pixel diff {worst}, mean {:.5}",
        total_diff as f64 / count as f64
    );
    // Our resize reproduces OpenCV's fixed-point arithmetic, so the crops are bit-identical.
    assert_eq!(worst, 0, "max per-pixel difference {worst}");
}

#[test]
fn box_mapping_round_trips() {
    let extract = [100.3, 50.2, 40.0, 30.5];
    for b in [
        [110.0, 60.0, 20.0, 10.0],
        [-5.0, 300.0, 1.5, 77.0],
        [100.3, 50.2, 40.0, 30.5],
    ] {
        let m = map_box_to_crop(b, extract, 1.7, 256);
        let back = map_box_from_crop(m, extract, 1.7, 256);
        for k in 0..4 {
            assert!((back[k] - b[k]).abs() < 1e-9, "{b:?} -> {m:?} -> {back:?}");
        }
    }
    // The extraction box itself maps to the crop centre ((out-1)/2) with its size scaled.
    let m = map_box_to_crop(extract, extract, 2.0, 128);
    let cx = (m[0] + 0.5 * m[2]) * 128.0;
    assert!((cx - 63.5).abs() < 1e-9);
    assert!((m[2] * 128.0 - 80.0).abs() < 1e-9);
}
