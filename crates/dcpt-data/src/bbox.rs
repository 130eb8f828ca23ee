//! The workspace's one box type and the rules that say which boxes mean something.
//!
//! Datasets, the tracker, the measures and the renderers all exchange boxes as [`BoxXywh`]; whether a box shows a
//! target is decided here, so that "visible" means the same in training data, tracking and drawing.

/// An axis-aligned box `[x, y, w, h]` in pixels, top-left corner first.
pub type BoxXywh = [f64; 4];

/// A box that shows a target: all four values finite, width and height positive. Training annotations keep
/// such rows as visible frames, the tracker starts only from one, `dcpt render` draws ground truth only for one.
pub fn is_valid(b: &BoxXywh) -> bool {
    is_finite(b) && has_positive_size(b)
}

/// All four values finite (neither NaN nor infinite): what can be drawn, whatever its size.
pub fn is_finite(b: &BoxXywh) -> bool {
    b.iter().all(|v| v.is_finite())
}

/// `w > 0` and `h > 0` (false for NaN), nothing said of `x` and `y`: pytracking's rule for a valid annotation
/// frame (SPEC §7). A row with a NaN corner and a positive size stays valid there, so that scoring reports its
/// NaN overlap instead of dropping the frame; [`is_valid`] is this rule plus finiteness.
pub fn has_positive_size(b: &BoxXywh) -> bool {
    b[2] > 0.0 && b[3] > 0.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validity_rules() {
        assert!(is_valid(&[0.0, 0.0, 1.0, 1.0]));
        assert!(!is_valid(&[0.0, 0.0, 0.0, 1.0]));
        assert!(!is_valid(&[f64::NAN, 0.0, 1.0, 1.0]));
        assert!(!is_valid(&[0.0, 0.0, f64::INFINITY, 1.0]));
        assert!(has_positive_size(&[f64::NAN, 0.0, 1.0, 1.0]));
        assert!(!has_positive_size(&[0.0, 0.0, f64::NAN, 1.0]));
        assert!(is_finite(&[0.0, 0.0, -1.0, 0.0]));
    }
}
