//! Success, precision and normalised-precision plots in the benchmark papers' style: every tracker in one figure,
//! the legend ranked by each tracker's score, PNG and SVG.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::analysis::Report;
use crate::benchmarks::Attributes;
use crate::error::{EvalError, Result};
use crate::font::{register_font, FONT_FAMILY};
use crate::measures::{
    center_norm_thresholds, center_thresholds, overlap_thresholds, Curves, NORM_PRECISION_AT,
    PRECISION_AT,
};
use crate::results::write_atomic;

const WIDTH: u32 = 800;
const HEIGHT: u32 = 640;

/// Line colours, first the strongest (the papers draw the best tracker in red).
const PALETTE: [RGBColor; 10] = [
    RGBColor(230, 25, 35),
    RGBColor(0, 90, 200),
    RGBColor(0, 160, 70),
    RGBColor(240, 140, 0),
    RGBColor(140, 50, 180),
    RGBColor(0, 170, 190),
    RGBColor(200, 0, 140),
    RGBColor(120, 120, 0),
    RGBColor(90, 90, 90),
    RGBColor(150, 80, 30),
];

/// Which of the three plots.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlotKind {
    Success,
    Precision,
    NormPrecision,
}

impl PlotKind {
    pub const ALL: [PlotKind; 3] = [
        PlotKind::Success,
        PlotKind::Precision,
        PlotKind::NormPrecision,
    ];

    pub fn file_stem(&self) -> &'static str {
        match self {
            Self::Success => "success",
            Self::Precision => "precision",
            Self::NormPrecision => "norm_precision",
        }
    }

    fn title(&self) -> &'static str {
        match self {
            Self::Success => "Success plots of OPE",
            Self::Precision => "Precision plots of OPE",
            Self::NormPrecision => "Normalized precision plots of OPE",
        }
    }

    fn x_label(&self) -> &'static str {
        match self {
            Self::Success => "Overlap threshold",
            Self::Precision => "Location error threshold (pixels)",
            Self::NormPrecision => "Normalized location error threshold",
        }
    }

    fn y_label(&self) -> &'static str {
        match self {
            Self::Success => "Success rate",
            Self::Precision => "Precision",
            Self::NormPrecision => "Normalized precision",
        }
    }

    fn x_max(&self) -> f64 {
        match self {
            Self::Success => 1.0,
            Self::Precision => 50.0,
            Self::NormPrecision => 0.5,
        }
    }

    fn thresholds(&self) -> Vec<f64> {
        match self {
            Self::Success => overlap_thresholds(),
            Self::Precision => center_thresholds(),
            Self::NormPrecision => center_norm_thresholds(),
        }
    }

    fn curve<'a>(&self, c: &'a Curves) -> &'a [f64] {
        match self {
            Self::Success => &c.success,
            Self::Precision => &c.precision,
            Self::NormPrecision => &c.norm_precision,
        }
    }

    /// The legend's score (a fraction, as the papers print it: AUC, value at 20 px, value at 0.2).
    fn score(&self, c: &Curves) -> f64 {
        match self {
            Self::Success => c.success.iter().sum::<f64>() / c.success.len() as f64,
            Self::Precision => c.precision[PRECISION_AT],
            Self::NormPrecision => c.norm_precision[NORM_PRECISION_AT],
        }
    }
}

/// One figure: a title and each tracker's curves.
pub struct Figure<'a> {
    pub kind: PlotKind,
    pub title: String,
    pub series: Vec<(&'a str, &'a Curves)>,
}

/// Title, ranges and axis labels of a figure; [`Axes::chart`] draws them in the one style of every plot here.
struct Axes<'a> {
    title: &'a str,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
    x_desc: &'a str,
    y_desc: &'a str,
    x_format: &'a dyn Fn(&f64) -> String,
    y_format: &'a dyn Fn(&f64) -> String,
}

type Chart<'a, DB> = ChartContext<
    'a,
    DB,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

impl Axes<'_> {
    fn chart<'b, DB: DrawingBackend>(
        &self,
        area: &'b DrawingArea<DB, Shift>,
    ) -> std::result::Result<Chart<'b, DB>, String> {
        let mut chart = ChartBuilder::on(area)
            .caption(self.title, (FONT_FAMILY, 24))
            .margin(18)
            .x_label_area_size(50)
            .y_label_area_size(64)
            .build_cartesian_2d(self.x.clone(), self.y.clone())
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc(self.x_desc)
            .y_desc(self.y_desc)
            .x_labels(11)
            .y_labels(11)
            .x_label_formatter(self.x_format)
            .y_label_formatter(self.y_format)
            .light_line_style(WHITE)
            .bold_line_style(RGBColor(205, 205, 205))
            .label_style((FONT_FAMILY, 15))
            .axis_desc_style((FONT_FAMILY, 18))
            .draw()
            .map_err(|e| e.to_string())?;
        Ok(chart)
    }
}

fn draw<DB: DrawingBackend>(
    area: DrawingArea<DB, Shift>,
    fig: &Figure,
) -> std::result::Result<(), String> {
    let kind = fig.kind;
    area.fill(&WHITE).map_err(|e| e.to_string())?;
    let axes = Axes {
        title: &fig.title,
        x: 0.0..kind.x_max(),
        y: 0.0..1.0,
        x_desc: kind.x_label(),
        y_desc: kind.y_label(),
        x_format: &|x| match kind {
            PlotKind::Success => format!("{x:.1}"),
            PlotKind::Precision => format!("{x:.0}"),
            PlotKind::NormPrecision => format!("{x:.2}"),
        },
        y_format: &|y| format!("{y:.1}"),
    };
    let mut chart = axes.chart(&area)?;

    let mut ranked: Vec<(&str, &Curves, f64)> = fig
        .series
        .iter()
        .map(|(n, c)| (*n, *c, kind.score(c)))
        .collect();
    ranked.sort_by(|a, b| b.2.total_cmp(&a.2));
    let xs = kind.thresholds();
    for (i, (name, curves, score)) in ranked.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let width = if i == 0 { 3 } else { 2 };
        let points: Vec<(f64, f64)> = xs
            .iter()
            .copied()
            .zip(kind.curve(curves).iter().copied())
            .collect();
        chart
            .draw_series(LineSeries::new(points, color.stroke_width(width)))
            .map_err(|e| e.to_string())?
            .label(format!("{name} [{score:.3}]"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(width))
            });
    }
    let position = match kind {
        PlotKind::Success => SeriesLabelPosition::LowerLeft,
        _ => SeriesLabelPosition::LowerRight,
    };
    chart
        .configure_series_labels()
        .position(position)
        .margin(12)
        .label_font((FONT_FAMILY, 16))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()
        .map_err(|e| e.to_string())?;
    area.present().map_err(|e| e.to_string())
}

/// Render a figure as PNG bytes.
pub fn render_png(fig: &Figure) -> Result<Vec<u8>> {
    register_font();
    let mut rgb = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let area = BitMapBackend::with_buffer(&mut rgb, (WIDTH, HEIGHT)).into_drawing_area();
        draw(area, fig).map_err(|message| EvalError::Plot {
            path: PathBuf::from("<png>"),
            message,
        })?;
    }
    let img = image::RgbImage::from_raw(WIDTH, HEIGHT, rgb).ok_or_else(|| EvalError::Plot {
        path: PathBuf::from("<png>"),
        message: "pixel buffer size".into(),
    })?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| EvalError::Plot {
            path: PathBuf::from("<png>"),
            message: e.to_string(),
        })?;
    Ok(out.into_inner())
}

/// Render a figure as an SVG document.
pub fn render_svg(fig: &Figure) -> Result<String> {
    let mut svg = String::new();
    {
        let area = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        draw(area, fig).map_err(|message| EvalError::Plot {
            path: PathBuf::from("<svg>"),
            message,
        })?;
    }
    Ok(svg)
}

fn write_figure(dir: &Path, stem: &str, fig: &Figure) -> Result<Vec<PathBuf>> {
    let png = dir.join(format!("{stem}.png"));
    let svg = dir.join(format!("{stem}.svg"));
    write_atomic(&png, &render_png(fig)?)?;
    write_atomic(&svg, render_svg(fig)?.as_bytes())?;
    Ok(vec![png, svg])
}

fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect()
}

/// Write `success`, `precision` and `norm_precision` (.png and .svg) into `dir`, and with attributes one success
/// plot per attribute (`success_attr_<name>`). Returns the files written.
pub fn write_plots(
    report: &Report,
    attributes: Option<&Attributes>,
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    for kind in PlotKind::ALL {
        let fig = Figure {
            kind,
            title: format!("{} on {}", kind.title(), report.benchmark),
            series: report
                .trackers
                .iter()
                .map(|t| (t.name.as_str(), &t.curves))
                .collect(),
        };
        written.extend(write_figure(dir, kind.file_stem(), &fig)?);
    }
    if let Some(attrs) = attributes {
        for attr in report.attribute_curves(attrs) {
            let fig = Figure {
                kind: PlotKind::Success,
                title: format!("Success plots of OPE - {} ({})", attr.name, attr.sequences),
                series: attr.trackers.iter().map(|(n, c)| (n.as_str(), c)).collect(),
            };
            let stem = format!("success_attr_{}", slug(&attr.name));
            written.extend(write_figure(dir, &stem, &fig)?);
        }
    }
    Ok(written)
}

/// The per-frame centre location error of one sequence (the paper's real-world figure): CLE in pixels over the
/// frame index, with a dashed line at `threshold` px. `frames` and `errors` pair up; `None` (no valid annotation)
/// leaves a gap. Writes `<dir>/<stem>.png` and `.svg` and returns them.
pub fn write_center_error_plot(
    frames: &[usize],
    errors: &[Option<f64>],
    threshold: f64,
    title: &str,
    dir: &Path,
    stem: &str,
) -> Result<Vec<PathBuf>> {
    let fig = CenterErrorFigure {
        frames,
        errors,
        threshold,
        title,
    };
    let mut rgb = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    register_font();
    let png_path = dir.join(format!("{stem}.png"));
    let svg_path = dir.join(format!("{stem}.svg"));
    {
        let area = BitMapBackend::with_buffer(&mut rgb, (WIDTH, HEIGHT)).into_drawing_area();
        fig.draw(area).map_err(|message| EvalError::Plot {
            path: png_path.clone(),
            message,
        })?;
    }
    let img = image::RgbImage::from_raw(WIDTH, HEIGHT, rgb).ok_or_else(|| EvalError::Plot {
        path: png_path.clone(),
        message: "pixel buffer size".into(),
    })?;
    dcpt_data::image_io::write_png(&img, &png_path)?;
    let mut svg = String::new();
    {
        let area = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        fig.draw(area).map_err(|message| EvalError::Plot {
            path: svg_path.clone(),
            message,
        })?;
    }
    write_atomic(&svg_path, svg.as_bytes())?;
    Ok(vec![png_path, svg_path])
}

struct CenterErrorFigure<'a> {
    frames: &'a [usize],
    errors: &'a [Option<f64>],
    threshold: f64,
    title: &'a str,
}

impl CenterErrorFigure<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        area: DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        area.fill(&WHITE).map_err(|e| e.to_string())?;
        let x_max = self.frames.iter().copied().max().unwrap_or(0).max(1) as f64;
        let x_min = self.frames.iter().copied().min().unwrap_or(0) as f64;
        let worst = self
            .errors
            .iter()
            .flatten()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max);
        let y_max = (worst * 1.1).max(2.0 * self.threshold);
        let axes = Axes {
            title: self.title,
            x: x_min..x_max,
            y: 0.0..y_max,
            x_desc: "Frame",
            y_desc: "Centre location error (pixels)",
            x_format: &|x| format!("{x:.0}"),
            y_format: &|y| format!("{y:.0}"),
        };
        let mut chart = axes.chart(&area)?;
        // Consecutive frames with a valid annotation form one polyline each.
        let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
        for (&f, err) in self.frames.iter().zip(self.errors) {
            match err {
                Some(v) if v.is_finite() => {
                    runs.last_mut().expect("non-empty").push((f as f64, *v))
                }
                _ => runs.push(Vec::new()),
            }
        }
        let colour = PALETTE[0];
        let mut labelled = false;
        for run in runs.into_iter().filter(|r| !r.is_empty()) {
            let series = chart
                .draw_series(LineSeries::new(run, colour.stroke_width(2)))
                .map_err(|e| e.to_string())?;
            if !labelled {
                series.label("CLE").legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(2))
                });
                labelled = true;
            }
        }
        let t = self.threshold;
        let line = PALETTE[1];
        // Dashes as short segments, so PNG and SVG show the same line.
        let step = (x_max - x_min) / 60.0;
        let dashes = (0..60).map(|i| {
            let a = x_min + i as f64 * step;
            PathElement::new(vec![(a, t), (a + 0.6 * step, t)], line.stroke_width(2))
        });
        chart
            .draw_series(dashes)
            .map_err(|e| e.to_string())?
            .label(format!("{t:.0} px"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], line.stroke_width(2))
            });
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .margin(12)
            .label_font((FONT_FAMILY, 16))
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())?;
        area.present().map_err(|e| e.to_string())
    }
}
