//! PNG line plots for quadstate's reports (`quadstate bench`, `quadstate assess`).
//!
//! Contract: [`line_plot`] writes one PNG of one or more (x, y) series, linear or log axes,
//! with a title, axis names and a legend; non-finite points (and non-positive ones on a log
//! axis) are dropped, never drawn. Text needs a TrueType font: [`ensure_font`] looks for one
//! once per process (`QUADSTATE_FONT`, then the usual system paths) and every plot fails with
//! [`PlotError::NoFont`], naming the places it looked, when there is none.
//!
//! # Example
//!
//! Plot two series into a PNG in a temporary directory (needs a TrueType font, see above):
//!
//! ```
//! use quadstate_report::{line_plot, Plot, PlotError, Series};
//!
//! let dir = std::env::temp_dir().join(format!("quadstate-report-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir)?;
//! let path = dir.join("pitch.png");
//!
//! let t: Vec<f64> = (0..200).map(|i| f64::from(i) * 0.01).collect();
//! let truth = Series::new("truth", t.iter().map(|&t| (t, (3.0 * t).sin())).collect());
//! // A NaN (a lost sample) is dropped, not drawn.
//! let estimate = Series::new(
//!     "estimate",
//!     t.iter().map(|&t| (t, if t < 1.0 { 0.98 * (3.0 * t).sin() } else { f64::NAN })).collect(),
//! );
//! let mut plot = Plot::new("pitch", "t (s)", "pitch (rad)");
//! plot.size_px = (640, 360);
//! line_plot(&path, &plot, &[truth, estimate])?;
//!
//! let png = std::fs::read(&path)?;
//! assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
//!
//! // Nothing finite to draw is an error, not an empty picture.
//! let empty = Series::new("lost", vec![(0.0, f64::NAN)]);
//! assert!(matches!(line_plot(&path, &plot, &[empty]), Err(PlotError::Empty { .. })));
//! std::fs::remove_dir_all(&dir)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod estimate;
pub mod html;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

/// System places a TrueType sans font usually lives.
const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
];

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("no TrueType font found for plot text (set QUADSTATE_FONT; looked in {looked})")]
    NoFont { looked: String },
    #[error("plot {path}: {detail}")]
    Draw { path: PathBuf, detail: String },
    #[error("plot {path}: no finite points to draw")]
    Empty { path: PathBuf },
    #[error("report {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

static FONT: OnceLock<Result<(), String>> = OnceLock::new();

/// Registers a font for plot text, once per process.
pub fn ensure_font() -> Result<(), PlotError> {
    FONT.get_or_init(|| {
        let mut looked = Vec::new();
        let from_env = std::env::var("QUADSTATE_FONT").ok();
        for path in from_env
            .iter()
            .map(String::as_str)
            .chain(FONT_CANDIDATES.iter().copied())
        {
            looked.push(path.to_string());
            if let Ok(bytes) = std::fs::read(path) {
                // plotters keeps the font for the process's lifetime.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err(looked.join(", "))
    })
    .clone()
    .map_err(|looked| PlotError::NoFont { looked })
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Style {
    /// A coloured line (the palette in order).
    #[default]
    Line,
    /// The reference: a thin black line drawn over the others, so it is never hidden.
    Reference,
    /// A guide (a slope, a chosen value): a thin grey line.
    Guide,
    /// Marked points (read-off values), drawn last.
    Points,
}

/// One named series of a plot.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub style: Style,
}

impl Series {
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points,
            style: Style::Line,
        }
    }

    pub fn styled(mut self, style: Style) -> Self {
        self.style = style;
        self
    }
}

/// What to draw and how.
#[derive(Debug, Clone)]
pub struct Plot<'a> {
    pub title: &'a str,
    pub x_desc: &'a str,
    pub y_desc: &'a str,
    pub log_x: bool,
    pub log_y: bool,
    pub size_px: (u32, u32),
}

impl<'a> Plot<'a> {
    pub fn new(title: &'a str, x_desc: &'a str, y_desc: &'a str) -> Self {
        Self {
            title,
            x_desc,
            y_desc,
            log_x: false,
            log_y: false,
            size_px: (1200, 700),
        }
    }
}

fn range(values: impl Iterator<Item = f64>, log: bool) -> Option<(f64, f64)> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if !lo.is_finite() || !hi.is_finite() {
        return None;
    }
    if log {
        Some((lo / 1.5, hi * 1.5))
    } else if hi - lo < 1e-12 {
        Some((lo - 1.0, hi + 1.0))
    } else {
        let pad = 0.05 * (hi - lo);
        Some((lo - pad, hi + pad))
    }
}

fn keep(p: &(f64, f64), plot: &Plot) -> bool {
    p.0.is_finite() && p.1.is_finite() && (!plot.log_x || p.0 > 0.0) && (!plot.log_y || p.1 > 0.0)
}

/// Writes `series` as a PNG line plot at `path`.
pub fn line_plot(path: &Path, plot: &Plot, series: &[Series]) -> Result<(), PlotError> {
    ensure_font()?;
    let series: Vec<Series> = series
        .iter()
        .map(|s| {
            Series::new(
                s.name.clone(),
                s.points.iter().copied().filter(|p| keep(p, plot)).collect(),
            )
            .styled(s.style)
        })
        .collect();
    let all = || series.iter().flat_map(|s| s.points.iter().copied());
    let (Some(xr), Some(yr)) = (
        range(all().map(|p| p.0), plot.log_x),
        range(all().map(|p| p.1), plot.log_y),
    ) else {
        return Err(PlotError::Empty {
            path: path.to_path_buf(),
        });
    };
    let draw_err = |e: &dyn core::fmt::Debug| PlotError::Draw {
        path: path.to_path_buf(),
        detail: format!("{e:?}"),
    };
    let root = BitMapBackend::new(path, plot.size_px).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(&e))?;
    match (plot.log_x, plot.log_y) {
        (false, false) => draw(&root, plot, &series, xr.0..xr.1, yr.0..yr.1),
        (true, false) => draw(&root, plot, &series, (xr.0..xr.1).log_scale(), yr.0..yr.1),
        (false, true) => draw(&root, plot, &series, xr.0..xr.1, (yr.0..yr.1).log_scale()),
        (true, true) => draw(
            &root,
            plot,
            &series,
            (xr.0..xr.1).log_scale(),
            (yr.0..yr.1).log_scale(),
        ),
    }
    .map_err(|e| draw_err(&e))?;
    root.present().map_err(|e| draw_err(&e))
}

type DrawResult = Result<(), String>;

fn draw<X, Y>(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    plot: &Plot,
    series: &[Series],
    x: X,
    y: Y,
) -> DrawResult
where
    X: plotters::coord::ranged1d::AsRangedCoord<Value = f64>,
    Y: plotters::coord::ranged1d::AsRangedCoord<Value = f64>,
    X::CoordDescType: plotters::coord::ranged1d::ValueFormatter<f64>,
    Y::CoordDescType: plotters::coord::ranged1d::ValueFormatter<f64>,
{
    let mut chart = ChartBuilder::on(root)
        .caption(plot.title, ("sans-serif", 26))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(80)
        .build_cartesian_2d(x, y)
        .map_err(|e| format!("{e:?}"))?;
    chart
        .configure_mesh()
        .x_desc(plot.x_desc)
        .y_desc(plot.y_desc)
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| format!("{e:?}"))?;
    // Lines first, then guides, the reference over them, the marked points on top.
    let layer = |st: Style| match st {
        Style::Line => 0,
        Style::Guide => 1,
        Style::Reference => 2,
        Style::Points => 3,
    };
    let mut order: Vec<usize> = (0..series.len()).collect();
    order.sort_by_key(|&i| layer(series[i].style));
    let mut palette = 0;
    let colours: Vec<RGBAColor> = series
        .iter()
        .map(|s| match s.style {
            Style::Line | Style::Points => {
                palette += 1;
                Palette99::pick(palette - 1).to_rgba()
            }
            Style::Reference => BLACK.to_rgba(),
            Style::Guide => RGBColor(140, 140, 140).to_rgba(),
        })
        .collect();
    for i in order {
        let s = &series[i];
        let color = colours[i];
        let drawn = match s.style {
            Style::Points => chart
                .draw_series(s.points.iter().map(|p| Circle::new(*p, 6, color.filled())))
                .map_err(|e| format!("{e:?}"))?,
            _ => {
                let width = match s.style {
                    Style::Line => 2,
                    _ => 1,
                };
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().copied(),
                        color.stroke_width(width),
                    ))
                    .map_err(|e| format!("{e:?}"))?
            }
        };
        drawn.label(s.name.clone()).legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
        });
    }
    if !series.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| format!("{e:?}"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("qs-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    #[test]
    fn a_plot_decodes_as_a_png_that_is_not_blank() {
        let path = tmp("sine.png");
        let pts: Vec<(f64, f64)> = (0..500)
            .map(|i| (i as f64 * 0.01, (i as f64 * 0.05).sin()))
            .collect();
        let cos: Vec<(f64, f64)> = (0..500)
            .map(|i| (i as f64 * 0.01, (i as f64 * 0.05).cos()))
            .collect();
        line_plot(
            &path,
            &Plot::new("a sine", "t (s)", "value"),
            &[Series::new("sin", pts), Series::new("cos", cos)],
        )
        .unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1200, 700));
        let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        // Axes, text and two curves: far more than a blank page, far less than a filled one.
        assert!(non_white > 5_000 && non_white < 400_000, "{non_white}");
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn log_axes_drop_non_positive_points_and_an_empty_plot_is_an_error() {
        let path = tmp("log.png");
        let pts = vec![
            (0.0, 1.0),
            (1.0, 10.0),
            (10.0, 100.0),
            (100.0, -1.0),
            (f64::NAN, 3.0),
        ];
        let mut plot = Plot::new("log", "x", "y");
        plot.log_x = true;
        plot.log_y = true;
        line_plot(&path, &plot, &[Series::new("s", pts)]).unwrap();
        assert!(image::open(&path).is_ok());
        let err = line_plot(&path, &plot, &[Series::new("s", vec![(0.0, 0.0)])]).unwrap_err();
        assert!(matches!(err, PlotError::Empty { .. }), "{err}");
        std::fs::remove_file(&path).unwrap();
    }
}
