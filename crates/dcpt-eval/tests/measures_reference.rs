//! The measures against the reference benchmark in shared/reference/metrics (computed with pytracking's rules,
//! dataset kind `uav`): every score and curve value within 1e-6.

use std::path::{Path, PathBuf};

use dcpt_eval::{score_trackers, Benchmark, BenchmarkKind, ResultDir};
use serde_json::Value;

const TOL: f64 = 1e-6;

/// The reference benchmark (`metrics/` in the reference folder), or `None` after reporting the skip.
fn metrics_dir() -> Option<PathBuf> {
    dcpt_model::reference_or_skip!("metrics/expected.json")
        .map(|p| p.parent().unwrap().to_path_buf())
}

fn expected(dir: &Path) -> Value {
    let text = std::fs::read_to_string(dir.join("expected.json")).expect("read expected.json");
    serde_json::from_str(&text).expect("parse expected.json")
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= TOL,
        "{what}: got {a}, expected {b} (diff {})",
        (a - b).abs()
    );
}

fn curve(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("curve array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

#[test]
fn scores_and_curves_match_reference() {
    let Some(dir) = metrics_dir() else {
        return;
    };
    let exp = expected(&dir);
    // The reference folder is an OTB-style layout (anno/ only); scored with the UAV rules, as the vectors were.
    let bench =
        Benchmark::open(BenchmarkKind::UavDark135, &dir, false).expect("open reference benchmark");
    assert_eq!(bench.sequences.len(), 4);
    let trackers = [
        ResultDir::new(dir.join("results/alpha")),
        ResultDir::new(dir.join("results/beta")),
    ];
    let report = score_trackers(&bench, &trackers).expect("score");
    let json = report.to_json();

    let mut checked = 0;
    for (name, t_exp) in exp["trackers"].as_object().expect("trackers") {
        let t_got = &json["trackers"][name];
        for key in ["success_auc", "precision_20px", "norm_precision_0.2"] {
            close(
                t_got[key].as_f64().expect(key),
                t_exp[key].as_f64().expect(key),
                &format!("{name} {key}"),
            );
            checked += 1;
        }
        for key in ["success_curve", "precision_curve", "norm_precision_curve"] {
            let (g, e) = (curve(&t_got[key]), curve(&t_exp[key]));
            assert_eq!(g.len(), e.len(), "{name} {key} length");
            for (i, (a, b)) in g.iter().zip(&e).enumerate() {
                close(*a, *b, &format!("{name} {key}[{i}]"));
                checked += 1;
            }
        }
    }
    for (seq, per) in exp["sequences"].as_object().expect("sequences") {
        for (name, s_exp) in per.as_object().expect("per tracker") {
            for key in ["success_auc", "precision_20px", "norm_precision_0.2"] {
                let got = json["sequences"][seq][name][key]
                    .as_f64()
                    .unwrap_or(f64::NAN);
                close(
                    got,
                    s_exp[key].as_f64().expect(key),
                    &format!("{seq}/{name} {key}"),
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 2 * (3 + 21 + 51 + 51) + 4 * 2 * 3);
}

#[test]
fn thresholds_match_reference() {
    let Some(dir) = metrics_dir() else {
        return;
    };
    let exp = expected(&dir);
    let pairs = [
        ("overlap", dcpt_eval::measures::overlap_thresholds()),
        ("center_px", dcpt_eval::measures::center_thresholds()),
        ("center_norm", dcpt_eval::measures::center_norm_thresholds()),
    ];
    for (key, ours) in pairs {
        let theirs = curve(&exp["thresholds"][key]);
        assert_eq!(ours.len(), theirs.len(), "{key}");
        for (a, b) in ours.iter().zip(&theirs) {
            assert!((a - b).abs() < 1e-12, "{key}: {a} vs {b}");
        }
    }
}
