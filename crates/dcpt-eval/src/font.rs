//! The one font of the crate's pictures (plot captions, legends, frame labels), embedded and registered with
//! plotters once.

use std::sync::Once;

use plotters::style::FontStyle;

/// DejaVu Sans (Bitstream Vera licence, see assets/DejaVuSans-LICENSE.txt): embedded so PNG text renders on
/// machines without system fonts.
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
pub(crate) const FONT_FAMILY: &str = "sans-serif";
static REGISTER_FONT: Once = Once::new();

pub(crate) fn register_font() {
    REGISTER_FONT.call_once(|| {
        // The embedded font is a valid TTF; a failure here would show up as missing text, caught by the tests.
        let _ = plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, FONT);
    });
}
