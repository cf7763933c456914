//! Line charts and grouped bar charts, as PNG or SVG.
//!
//! The format follows the output's extension (`.png` or `.svg`, any case); both are 900×500
//! pixels ([`CHART_SIZE`]) with a title, axis labels and a legend. [`png_and_svg`] writes both
//! files for one stem path.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::raster::{self, Format};
use crate::{Error, Result};

/// Width and height of a chart, pixels.
pub const CHART_SIZE: (u32, u32) = (900, 500);

/// The colours of successive series or bar series (Tableau 10).
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(0x4e, 0x79, 0xa7),
    RGBColor(0xf2, 0x8e, 0x2b),
    RGBColor(0xe1, 0x57, 0x59),
    RGBColor(0x76, 0xb7, 0xb2),
    RGBColor(0x59, 0xa1, 0x4f),
    RGBColor(0xed, 0xc9, 0x48),
    RGBColor(0xb0, 0x7a, 0xa1),
    RGBColor(0xff, 0x9d, 0xa7),
    RGBColor(0x9c, 0x75, 0x5f),
    RGBColor(0xba, 0xb0, 0xac),
];

/// One line of a [`line_chart`]: a name for the legend and its points `(x, y)`, drawn in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Points, drawn in the given order.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series named `name` with `points`.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Series {
        Series { name: name.into(), points }
    }
}

/// One group of a [`bar_chart`]: the group's label (on the x axis) and its bars, each
/// `(series name, value, optional confidence interval (low, high))`. Bars of the same series
/// name share a colour and a legend entry across groups.
pub type BarGroup = (String, Vec<(String, f64, Option<(f64, f64)>)>);

/// Writes a line chart of `series` to `out` (`.png` or `.svg`), 900×500.
///
/// Errors: no series, no point at all, a value that is not finite, an unknown extension, or
/// the file cannot be written.
pub fn line_chart(
    series: &[Series],
    title: &str,
    x_label: &str,
    y_label: &str,
    out: &Path,
) -> Result<()> {
    if series.is_empty() || series.iter().all(|s| s.points.is_empty()) {
        return Err(Error::invalid("series", "nothing to plot: no series has a point"));
    }
    for s in series {
        if let Some(i) = s.points.iter().position(|p| !(p.0.is_finite() && p.1.is_finite())) {
            return Err(Error::invalid(
                "series",
                format!("series `{}`: point {i} {:?} is not finite", s.name, s.points[i]),
            ));
        }
    }
    let all = series.iter().flat_map(|s| s.points.iter());
    let (xr, yr) = {
        let xs: Vec<f64> = all.clone().map(|p| p.0).collect();
        let ys: Vec<f64> = all.map(|p| p.1).collect();
        (padded_range(&xs, 0.0), padded_range(&ys, 0.05))
    };
    draw_to(out, CHART_SIZE, &LinePaint { series, title, x_label, y_label, xr, yr })
}

struct LinePaint<'a> {
    series: &'a [Series],
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    xr: (f64, f64),
    yr: (f64, f64),
}

impl Paint for LinePaint<'_> {
    fn paint<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        let LinePaint { series, title, x_label, y_label, xr, yr } = *self;
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 24))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(72)
            .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
            .map_err(Error::draw)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style(("sans-serif", 15))
            .axis_desc_style(("sans-serif", 17))
            .max_light_lines(1)
            .light_line_style(RGBColor(242, 242, 242))
            .bold_line_style(RGBColor(215, 215, 215))
            .x_label_formatter(&|v| tick(*v))
            .y_label_formatter(&|v| tick(*v))
            .draw()
            .map_err(Error::draw)?;
        for (i, s) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            let style = ShapeStyle { color: c.to_rgba(), filled: false, stroke_width: 2 };
            let ann = chart
                .draw_series(LineSeries::new(s.points.iter().copied(), style))
                .map_err(Error::draw)?;
            ann.label(s.name.clone()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], c.stroke_width(3))
            });
            if s.points.len() == 1 {
                chart
                    .draw_series(std::iter::once(Circle::new(s.points[0], 4, c.filled())))
                    .map_err(Error::draw)?;
            }
        }
        chart
            .configure_series_labels()
            .position(legend_corner(series, xr, yr))
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .map_err(Error::draw)?;
        Ok(())
    }
}

/// Writes a grouped bar chart to `out` (`.png` or `.svg`), 900×500: one cluster per group,
/// one bar per series inside it, and where a bar has a confidence interval a whisker from its
/// low to its high end (e.g. a metric per policy with bootstrap 95 % intervals). The y axis
/// starts at zero unless a value is negative.
///
/// Errors: no group, no bar, a value or interval end that is not finite, an unknown
/// extension, or the file cannot be written.
pub fn bar_chart(groups: &[BarGroup], title: &str, y_label: &str, out: &Path) -> Result<()> {
    if groups.is_empty() || groups.iter().all(|g| g.1.is_empty()) {
        return Err(Error::invalid("groups", "nothing to plot: no group has a bar"));
    }
    // Series names in order of first appearance.
    let mut names: Vec<&str> = Vec::new();
    let mut values: Vec<f64> = vec![0.0];
    for (g, bars) in groups {
        for (name, v, ci) in bars {
            let ok = v.is_finite() && ci.is_none_or(|(lo, hi)| lo.is_finite() && hi.is_finite());
            if !ok {
                return Err(Error::invalid(
                    "groups",
                    format!(
                        "group `{g}`, bar `{name}`: value {v} or interval {ci:?} is not finite"
                    ),
                ));
            }
            if !names.contains(&name.as_str()) {
                names.push(name);
            }
            values.push(*v);
            if let Some((lo, hi)) = ci {
                values.extend([*lo, *hi]);
            }
        }
    }
    let yr = padded_range(&values, 0.08);
    let y_lo = if values.iter().all(|&v| v >= 0.0) { 0.0 } else { yr.0 };
    // Headroom above the bars for the legend in the upper right (about 22 px per entry of a
    // plot about 380 px high), so that it never covers the last group.
    let legend_share = ((names.len() as f64 * 22.0 + 24.0) / 380.0).min(0.6);
    let y_hi = y_lo + (yr.1 - y_lo) / (1.0 - legend_share);
    draw_to(out, CHART_SIZE, &BarPaint { groups, names, title, y_label, y_lo, y_hi })
}

struct BarPaint<'a> {
    groups: &'a [BarGroup],
    names: Vec<&'a str>,
    title: &'a str,
    y_label: &'a str,
    y_lo: f64,
    y_hi: f64,
}

impl Paint for BarPaint<'_> {
    fn paint<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        let BarPaint { groups, ref names, title, y_label, y_lo, y_hi } = *self;
        let n = groups.len();
        let fmt_x = |v: &f64| {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < n {
                groups[i as usize].0.clone()
            } else {
                String::new()
            }
        };
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 24))
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(72)
            .build_cartesian_2d(-0.5..n as f64 - 0.5, y_lo..y_hi)
            .map_err(Error::draw)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .y_desc(y_label)
            .label_style(("sans-serif", 15))
            .axis_desc_style(("sans-serif", 17))
            .max_light_lines(1)
            .light_line_style(RGBColor(242, 242, 242))
            .bold_line_style(RGBColor(215, 215, 215))
            .x_label_formatter(&fmt_x)
            .y_label_formatter(&|v| tick(*v))
            .draw()
            .map_err(Error::draw)?;
        let slots = names.len().max(1) as f64;
        let cluster = 0.8;
        let bar_w = cluster / slots;
        for (si, name) in names.iter().enumerate() {
            let c = PALETTE[si % PALETTE.len()];
            let mut rects = Vec::new();
            let mut whiskers = Vec::new();
            let mut values = Vec::new();
            for (gi, (_, bars)) in groups.iter().enumerate() {
                for (_, v, ci) in bars.iter().filter(|b| b.0 == *name) {
                    let x0 = gi as f64 - cluster / 2.0 + si as f64 * bar_w + bar_w * 0.08;
                    let x1 = x0 + bar_w * 0.84;
                    rects.push(Rectangle::new([(x0, 0f64.max(y_lo)), (x1, *v)], c.filled()));
                    let top = ci.map_or(*v, |(lo, hi)| v.max(lo).max(hi));
                    values.push(((x0 + x1) / 2.0, top, *v));
                    if let Some((lo, hi)) = ci {
                        let xm = (x0 + x1) / 2.0;
                        let cap = (x1 - x0) * 0.25;
                        whiskers.push(vec![(xm, *lo), (xm, *hi)]);
                        whiskers.push(vec![(xm - cap, *lo), (xm + cap, *lo)]);
                        whiskers.push(vec![(xm - cap, *hi), (xm + cap, *hi)]);
                    }
                }
            }
            let ann = chart.draw_series(rects).map_err(Error::draw)?;
            ann.label(name.to_string())
                .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 16, y + 6)], c.filled()));
            chart
                .draw_series(
                    whiskers
                        .into_iter()
                        .map(|w| PathElement::new(w, RGBColor(40, 40, 40).stroke_width(2))),
                )
                .map_err(Error::draw)?;
            // The value above each bar (above its whisker).
            let style = TextStyle::from(("sans-serif", 13).into_font())
                .color(&RGBColor(40, 40, 40))
                .pos(Pos::new(HPos::Center, VPos::Bottom));
            chart
                .draw_series(values.into_iter().map(|(x, top, v)| {
                    EmptyElement::at((x, top)) + Text::new(tick_value(v), (0, -4), style.clone())
                }))
                .map_err(Error::draw)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .map_err(Error::draw)?;
        Ok(())
    }
}

/// The corner of the plot with the fewest points under the legend: upper right, upper left,
/// lower right or lower left (in that order of preference on ties).
fn legend_corner(series: &[Series], xr: (f64, f64), yr: (f64, f64)) -> SeriesLabelPosition {
    let (xm, ylo, yhi) =
        (xr.0 + 0.5 * (xr.1 - xr.0), yr.0 + 0.3 * (yr.1 - yr.0), yr.0 + 0.7 * (yr.1 - yr.0));
    let mut counts = [0usize; 4];
    for &(x, y) in series.iter().flat_map(|s| s.points.iter()) {
        let right = x >= xm;
        if y >= yhi {
            counts[usize::from(!right)] += 1;
        } else if y <= ylo {
            counts[2 + usize::from(!right)] += 1;
        }
    }
    match (0..4).min_by_key(|&i| (counts[i], i)).unwrap_or(0) {
        0 => SeriesLabelPosition::UpperRight,
        1 => SeriesLabelPosition::UpperLeft,
        2 => SeriesLabelPosition::LowerRight,
        _ => SeriesLabelPosition::LowerLeft,
    }
}

/// A bar's value label: three significant digits.
fn tick_value(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// Writes `<stem>.png` and `<stem>.svg` with `write` (e.g. a closure calling [`line_chart`]
/// with its path argument) and returns both paths. Any extension of `stem` is replaced.
pub fn png_and_svg(stem: &Path, write: impl Fn(&Path) -> Result<()>) -> Result<[PathBuf; 2]> {
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    write(&png)?;
    write(&svg)?;
    Ok([png, svg])
}

/// A drawing for any plotters backend.
trait Paint {
    fn paint<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>;
}

/// Draws `p` onto a white canvas of `size` and writes it to `out`, PNG or SVG by extension.
fn draw_to(out: &Path, size: (u32, u32), p: &impl Paint) -> Result<()> {
    crate::ensure_fonts()?;
    match raster::format_of(out) {
        Some(Format::Png) => {
            let mut buf = vec![255u8; size.0 as usize * size.1 as usize * 3];
            {
                let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
                root.fill(&WHITE).map_err(Error::draw)?;
                p.paint(&root)?;
                root.present().map_err(Error::draw)?;
            }
            raster::write_png(out, size.0, size.1, &buf)
        }
        Some(Format::Svg) => {
            let mut s = String::new();
            {
                let root = SVGBackend::with_string(&mut s, size).into_drawing_area();
                root.fill(&WHITE).map_err(Error::draw)?;
                p.paint(&root)?;
                root.present().map_err(Error::draw)?;
            }
            raster::ensure_parent(out)?;
            std::fs::write(out, s).map_err(|e| Error::io(out, e))
        }
        _ => Err(Error::Format { path: out.to_path_buf(), expected: ".png or .svg" }),
    }
}

/// `(min, max)` of `v` widened by `pad` of its span on both sides; a single value gets a
/// span of one (or of 10 % of its magnitude).
fn padded_range(v: &[f64], pad: f64) -> (f64, f64) {
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if span <= f64::EPSILON * hi.abs().max(1.0) {
        let d = (0.1 * lo.abs()).max(0.5);
        return (lo - d, hi + d);
    }
    (lo - pad * span, hi + pad * span)
}

/// A tick label: integers without decimals, others with up to 3 significant decimals.
fn tick(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        return format!("{v:.1e}");
    }
    if (v - v.round()).abs() < 1e-9 {
        return format!("{}", v.round() as i64);
    }
    let s = if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    };
    let s = s.trim_end_matches('0').trim_end_matches('.').to_string();
    if s == "-0" { "0".into() } else { s }
}
