//! Figures shared by every offline command: the shipped font, a line chart with error bars
//! and a legend that avoids the curves.

use plotters::prelude::*;
use std::sync::Once;

/// The font every figure uses, shipped with the repo (DejaVu Sans, see its licence file), so
/// figures render the same on a machine without system fonts.
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// Registers the shipped font as plotters' "sans-serif".
pub fn register_font() {
    REGISTER.call_once(|| {
        // The font is a valid TrueType file shipped in the repo; failure is impossible in
        // practice and would only lose the labels.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Plotting failed.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The drawing backend failed.
    #[error("drawing {path}: {detail}")]
    Draw { path: String, detail: String },
    /// The CSV could not be written.
    #[error("writing {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// One curve of a [`line_chart`]: label and points (x, y, 95% half-width; 0 for none).
pub struct Curve {
    /// Legend label.
    pub label: String,
    /// Points (x, y, error half-width).
    pub points: Vec<(f64, f64, f64)>,
}

/// Axes and title of a [`line_chart`].
pub struct ChartSpec<'a> {
    /// Title.
    pub title: &'a str,
    /// X axis label.
    pub x_desc: &'a str,
    /// Y axis label.
    pub y_desc: &'a str,
    /// Y range; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
}

/// A line chart with optional error bars on `area` (curves coloured by index).
pub fn line_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    spec: &ChartSpec,
    curves: &[Curve],
) -> Result<(), String> {
    register_font();
    let pts = || curves.iter().flat_map(|c| c.points.iter());
    let finite = |v: &f64| v.is_finite();
    let x0 = pts()
        .map(|p| p.0)
        .filter(finite)
        .fold(f64::INFINITY, f64::min);
    let x1 = pts()
        .map(|p| p.0)
        .filter(finite)
        .fold(f64::NEG_INFINITY, f64::max);
    let (y0, y1) = spec.y_range.unwrap_or_else(|| {
        let lo = pts()
            .map(|p| p.1 - p.2)
            .filter(finite)
            .fold(f64::INFINITY, f64::min);
        let hi = pts()
            .map(|p| p.1 + p.2)
            .filter(finite)
            .fold(f64::NEG_INFINITY, f64::max);
        let pad = (hi - lo).abs().max(1e-6) * 0.05;
        (lo - pad, hi + pad)
    });
    if !(x0.is_finite() && x1.is_finite() && y0.is_finite() && y1.is_finite()) {
        return Err(format!("{}: no finite points to draw", spec.title));
    }
    let xpad = (x1 - x0).abs().max(1e-6) * 0.03;
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let mut chart = ChartBuilder::on(area)
        .caption(spec.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d((x0 - xpad)..(x1 + xpad), y0..y1)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc(spec.x_desc)
        .y_desc(spec.y_desc)
        .draw()
        .map_err(e)?;
    for (k, c) in curves.iter().enumerate() {
        let color = Palette99::pick(k).to_rgba();
        let shown: Vec<(f64, f64, f64)> = c
            .points
            .iter()
            .copied()
            .filter(|p| p.1.is_finite())
            .collect();
        chart
            .draw_series(LineSeries::new(
                shown.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))
            .map_err(e)?
            .label(c.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart
            .draw_series(
                shown
                    .iter()
                    .map(|p| Circle::new((p.0, p.1), 3, color.filled())),
            )
            .map_err(e)?;
        chart
            .draw_series(
                shown.iter().filter(|p| p.2 > 0.0).map(|p| {
                    ErrorBar::new_vertical(p.0, p.1 - p.2, p.1, p.1 + p.2, color.filled(), 6)
                }),
            )
            .map_err(e)?;
    }
    let drawn = pts().map(|p| (p.0, p.1));
    chart
        .configure_series_labels()
        .position(emptiest_corner(drawn, (x0 - xpad, x1 + xpad), (y0, y1)))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(e)?;
    Ok(())
}

/// The legend's corner: the one whose box (a third of the width, a quarter of the height)
/// covers the fewest data points, so the legend does not hide the curves' ends (a falling
/// loss curve runs through the lower right, a rising SSIM curve through the upper right).
/// Ties keep the lower right.
fn emptiest_corner(
    points: impl Iterator<Item = (f64, f64)>,
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> SeriesLabelPosition {
    let (w, h) = ((x1 - x0) / 3.0, (y1 - y0) / 4.0);
    // (corner, is right, is upper)
    let corners = [
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::LowerLeft, false, false),
        (SeriesLabelPosition::UpperLeft, false, true),
    ];
    let mut counts = [0usize; 4];
    for (x, y) in points {
        for (k, &(_, right, upper)) in corners.iter().enumerate() {
            let in_x = if right { x >= x1 - w } else { x <= x0 + w };
            let in_y = if upper { y >= y1 - h } else { y <= y0 + h };
            counts[k] += usize::from(in_x && in_y);
        }
    }
    let best = (0..4).min_by_key(|&k| counts[k]).unwrap_or(0);
    corners[best].0.clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corner(points: &[(f64, f64)]) -> String {
        format!(
            "{:?}",
            emptiest_corner(points.iter().copied(), (0.0, 10.0), (0.0, 1.0))
        )
    }

    #[test]
    fn legend_goes_where_the_curves_are_not() {
        // A falling loss curve ends low on the right: the legend moves up.
        let falling: Vec<(f64, f64)> = (0..=10).map(|i| (i as f64, 1.0 / (1 + i) as f64)).collect();
        assert_eq!(corner(&falling), "UpperRight");
        // A rising curve fills the upper right and leaves the lower right free.
        let rising: Vec<(f64, f64)> = (0..=10).map(|i| (i as f64, i as f64 / 10.0)).collect();
        assert_eq!(corner(&rising), "LowerRight");
        // Nothing drawn: the default corner.
        assert_eq!(corner(&[]), "LowerRight");
    }
}
