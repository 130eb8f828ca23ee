//! Tables, JSON and plots written from the reference benchmark's scores.

use std::path::PathBuf;

use dcpt_eval::plots::write_plots;
use dcpt_eval::{score_trackers, Benchmark, BenchmarkKind, ResultDir};

/// The reference benchmark (`metrics/` in the reference folder), or `None` after reporting the skip.
fn metrics_dir() -> Option<PathBuf> {
    dcpt_model::reference_or_skip!("metrics/expected.json")
        .map(|p| p.parent().unwrap().to_path_buf())
}

/// The reference benchmark's report, or `None` (skip reported) without the reference folder.
fn report() -> Option<dcpt_eval::Report> {
    let dir = metrics_dir()?;
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &dir, false).expect("open");
    score_trackers(
        &bench,
        &[
            ResultDir::new(dir.join("results/alpha")),
            ResultDir::new(dir.join("results/beta")),
        ],
    )
    .map(Some)
    .expect("score")
}

#[test]
fn markdown_table_ranks_by_success() {
    let Some(report) = report() else {
        return;
    };
    let table = report.markdown_table();
    let alpha = table.find("| alpha").expect("alpha row");
    let beta = table.find("| beta").expect("beta row");
    assert!(
        alpha < beta,
        "alpha (70.61) ranks above beta (41.86):\n{table}"
    );
    assert!(
        table.contains("70.61") && table.contains("100.00") && table.contains("83.05"),
        "{table}"
    );
    assert!(
        table.contains("41.86") && table.contains("75.10") && table.contains("26.52"),
        "{table}"
    );
}

#[test]
fn json_has_the_documented_shape() {
    let Some(report) = report() else {
        return;
    };
    let json = report.to_json();
    let alpha = &json["trackers"]["alpha"];
    for key in ["success_auc", "precision_20px", "norm_precision_0.2"] {
        assert!(alpha[key].is_f64(), "{key}");
    }
    assert_eq!(alpha["success_curve"].as_array().map(Vec::len), Some(21));
    assert_eq!(alpha["precision_curve"].as_array().map(Vec::len), Some(51));
    assert_eq!(
        alpha["norm_precision_curve"].as_array().map(Vec::len),
        Some(51)
    );
    assert!(json["sequences"]["seq3"]["beta"]["success_auc"].is_f64());
}

/// Count pixels that are clearly not background inside a region.
fn dark_pixels(img: &image::RgbImage, x0: u32, y0: u32, x1: u32, y1: u32) -> usize {
    let mut n = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            let p = img.get_pixel(x, y);
            if p[0] < 100 && p[1] < 100 && p[2] < 100 {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn plots_are_written_with_text_and_curves() {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dcpt_eval_plots");
    let _ = std::fs::remove_dir_all(&out);
    let Some(report) = report() else {
        return;
    };
    let written = write_plots(&report, None, &out).expect("plots");
    assert_eq!(written.len(), 6);
    for stem in ["success", "precision", "norm_precision"] {
        let img = image::open(out.join(format!("{stem}.png")))
            .expect("png")
            .to_rgb8();
        let (w, h) = img.dimensions();
        // The title band holds rendered text (dark glyph pixels); the plot area holds the red best curve.
        assert!(
            dark_pixels(&img, 0, 0, w, 40) > 200,
            "{stem}: no title text"
        );
        let red = img
            .pixels()
            .filter(|p| p[0] > 200 && p[1] < 60 && p[2] < 60)
            .count();
        assert!(
            red > 300,
            "{stem}: no curve of the best tracker ({red} red pixels)"
        );
        assert!(
            dark_pixels(&img, 0, h - 50, w, h) > 100,
            "{stem}: no x-axis label"
        );
        let svg = std::fs::read_to_string(out.join(format!("{stem}.svg"))).expect("svg");
        assert!(
            svg.contains("alpha [") && svg.contains("beta ["),
            "{stem}: legend entries"
        );
    }
    let svg = std::fs::read_to_string(out.join("success.svg")).expect("svg");
    assert!(
        svg.contains("alpha [0.706]") && svg.contains("beta [0.419]"),
        "legend holds the AUC"
    );
}

#[test]
fn center_error_plot_draws_the_curve_the_gap_and_the_20px_line() {
    use dcpt_eval::plots::write_center_error_plot;
    let out = tempfile::tempdir().unwrap();
    let frames: Vec<usize> = (10..40).collect();
    // A gap (no valid annotation) in the middle.
    let errors: Vec<Option<f64>> = frames
        .iter()
        .map(|&f| (!(20..23).contains(&f)).then_some(f as f64))
        .collect();
    let written =
        write_center_error_plot(&frames, &errors, 20.0, "CLE test", out.path(), "cle").unwrap();
    assert_eq!(written.len(), 2);
    let png = image::open(out.path().join("cle.png")).unwrap().to_rgb8();
    assert_eq!(png.dimensions(), (800, 640));
    let count = |c: [u8; 3]| png.pixels().filter(|p| p.0 == c).count();
    // The curve in the first palette colour, the threshold line in the second.
    assert!(count([230, 25, 35]) > 200, "curve");
    assert!(count([0, 90, 200]) > 200, "20 px line");
    let svg = std::fs::read_to_string(out.path().join("cle.svg")).unwrap();
    assert!(svg.contains("20 px") && svg.contains("CLE test"));
    // Two runs of the curve around the gap.
    assert!(svg.matches("polyline").count() >= 2, "{svg}");
}
