//! Drawing: each figure (top view, altitude, tilt, success rate, histogram) on any plotters
//! backend, saved as PNG and SVG.

use super::FONT;
use super::axis::{linear_axis, log_ticks, round_label, significant};
use super::summary::{Histogram, RateBin, Sensitivity, param_hint};
use super::tracks::{Sample, Tracks};
use crate::error::{Error, Result};
use crate::mc::output::write_atomic;
use crate::mc::stats::{BINS_PER_DECADE, HIST_MIN};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Figure size [px] of both the PNG and the SVG.
const SIZE: (u32, u32) = (1024, 640);
/// Outer margin of the chart [px].
const MARGIN: u32 = 20;
/// Height of the x tick-label and axis-label area [px].
const X_LABELS: u32 = 55;
/// Width of the y tick-label and axis-label area [px].
const Y_LABELS: u32 = 80;
/// Width of the legend column of the trajectory figures [px].
const LEGEND_W: u32 = 170;
/// Status codes of `trajectories.parquet` (`0` is still flying).
const STATUS_NAMES: [&str; 5] = ["flying", "diverged", "ground", "tilt", "position_error"];

/// A figure's data; [`Figure::draw`] draws it on any plotters backend.
pub(super) enum Figure<'a> {
    Top(&'a Tracks),
    Altitude(&'a Tracks),
    Tilt(&'a Tracks),
    Success(Sensitivity),
    Hist(Histogram),
}

type DrawResult = std::result::Result<(), DrawError>;

/// Draws `fig` as `dir/NAME.png` and `dir/NAME.svg`.
pub(super) fn save(dir: &Path, name: &str, title: &str, fig: &Figure<'_>) -> Result<[PathBuf; 2]> {
    let png_path = dir.join(format!("{name}.png"));
    let svg_path = dir.join(format!("{name}.svg"));
    let fail = |p: &Path, e: DrawError| Error::Io {
        path: p.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    };

    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        fig.draw(&root, title)
            .and_then(|()| Ok(root.present()?))
            .map_err(|e| fail(&svg_path, e))?;
    }
    write_atomic(&svg_path, svg.as_bytes())?;

    let (w, h) = SIZE;
    let mut rgb = vec![0u8; 3 * w as usize * h as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        fig.draw(&root, title)
            .and_then(|()| Ok(root.present()?))
            .map_err(|e| fail(&png_path, e))?;
    }
    let mut png = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut png, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()
            .and_then(|mut wr| wr.write_image_data(&rgb))
            .map_err(|e| fail(&png_path, e.into()))?;
    }
    write_atomic(&png_path, &png)?;
    Ok([png_path, svg_path])
}

/// The colour of line `k` (Tableau 10, repeated for more lines).
fn colour(k: usize) -> RGBColor {
    const TAB10: [(u8, u8, u8); 10] = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ];
    let (r, g, b) = TAB10[k % TAB10.len()];
    RGBColor(r, g, b)
}

/// Finite range of `v`, widened by 5 % each side (and to a unit width when flat).
fn padded(v: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = v
        .filter(|x| x.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        });
    if lo > hi {
        return None;
    }
    let w = hi - lo;
    let pad = if w > 0.0 {
        0.05 * w
    } else {
        0.5 * lo.abs().max(1.0)
    };
    Some((lo - pad, hi + pad))
}

fn label_text(quantity: &str, unit: Option<&str>) -> String {
    match unit {
        Some(u) => format!("{quantity} [{u}]"),
        None => quantity.to_string(),
    }
}

impl Figure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>, title: &str) -> DrawResult
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let what = match self {
            Figure::Top(t) => format!("top view of {} drones", t.which),
            Figure::Altitude(t) => format!("altitude of {} drones", t.which),
            Figure::Tilt(t) => format!("tilt of {} drones", t.which),
            Figure::Success(s) => format!("success rate against {}", s.parameter),
            Figure::Hist(h) => format!("distribution of {}", h.quantity),
        };
        let area = titled(root, &format!("{title} — {what}"))?;
        let tracks = |t: &Tracks, top: bool| -> std::result::Result<_, DrawError> {
            // The legend gets a column of its own: with up to 20 drones it would hide the
            // lines anywhere inside the chart.
            let (w, _) = area.dim_in_pixel();
            let (plot, side) = area.split_horizontally(w.saturating_sub(LEGEND_W));
            draw_track_legend(&side, t, top)?;
            Ok(plot)
        };
        match self {
            Figure::Top(t) => draw_top(&tracks(t, true)?, t),
            Figure::Altitude(t) => draw_time(&tracks(t, false)?, t, "altitude [m]", |s| -s.d),
            Figure::Tilt(t) => {
                draw_time(&tracks(t, false)?, t, "tilt [deg]", |s| s.tilt.to_degrees())
            }
            Figure::Success(s) => draw_success(&area, s),
            Figure::Hist(h) => draw_hist(&area, h),
        }
    }
}

type DrawError = Box<dyn std::error::Error + Send + Sync>;

/// The area below `text`, drawn as large as fits the width (22 px down to 12 px), shortened
/// with an ellipsis beyond that: a long scenario or folder name must not run off the figure.
fn titled<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    text: &str,
) -> std::result::Result<DrawingArea<DB, Shift>, DrawError>
where
    DB::ErrorType: 'static,
{
    let room = root.dim_in_pixel().0.saturating_sub(2 * MARGIN);
    let fits = |t: &str, size: u32| -> std::result::Result<bool, DrawError> {
        Ok(root.estimate_text_size(t, &(FONT, size).into())?.0 <= room)
    };
    let mut size = 22;
    while size > 12 && !fits(text, size)? {
        size -= 1;
    }
    let mut text = text.to_string();
    while !fits(&text, size)? && text.chars().count() > 1 {
        text.pop();
        text.pop();
        text.push('…');
    }
    Ok(root.titled(&text, (FONT, size))?)
}

fn chart_builder<'a, 'b, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(area);
    b.margin(MARGIN)
        .x_label_area_size(X_LABELS)
        .y_label_area_size(Y_LABELS);
    b
}

/// Line style of drone `k`: Tableau 10 solid, then the same colours dashed.
fn track_style(k: usize) -> (RGBColor, bool) {
    (colour(k), k >= 10)
}

/// Drones whose record ends in an event: (last sample, status name).
fn events(t: &Tracks) -> Vec<(Sample, &'static str)> {
    if !t.has_status {
        return Vec::new();
    }
    t.tracks
        .iter()
        .filter_map(|tr| {
            let st = tr.event?;
            let name = STATUS_NAMES
                .get(usize::from(st))
                .copied()
                .unwrap_or("event");
            Some((tr.last?, name))
        })
        .collect()
}

/// The legend column of the trajectory figures: one entry per drone, the start marker (top
/// view) and the event marker.
fn draw_track_legend<DB: DrawingBackend>(
    side: &DrawingArea<DB, Shift>,
    t: &Tracks,
    top: bool,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let font = (FONT, 15).into_font().color(&BLACK);
    let row = 22;
    let mut y = MARGIN as i32 + 10;
    let x = 10;
    let text = |label: &str, y: i32| {
        side.draw(&Text::new(label.to_string(), (x + 34, y - 8), font.clone()))
    };
    text(&format!("{} drones", t.which), y)?;
    y += row;
    for (k, tr) in t.tracks.iter().enumerate() {
        let (c, dashed) = track_style(k);
        let style = c.stroke_width(2);
        if dashed {
            side.draw(&PathElement::new([(x, y), (x + 10, y)], style))?;
            side.draw(&PathElement::new([(x + 16, y), (x + 26, y)], style))?;
        } else {
            side.draw(&PathElement::new([(x, y), (x + 26, y)], style))?;
        }
        text(&format!("drone {}", tr.drone), y)?;
        y += row;
    }
    y += row / 2;
    if top {
        side.draw(&Circle::new((x + 13, y), 4, BLACK.filled()))?;
        text("start", y)?;
        y += row;
    }
    if !events(t).is_empty() {
        side.draw(&Cross::new((x + 13, y), 6, BLACK.stroke_width(3)))?;
        text("event (status)", y)?;
        y += row;
    }
    if t.tracks.iter().any(|tr| tr.at_failure.is_some()) {
        side.draw(&TriangleMarker::new((x + 13, y), 9, BLACK.stroke_width(1)))?;
        text("rotor failure", y)?;
        y += row;
    }
    if t.tracks.iter().any(|tr| tr.at_detection.is_some()) {
        side.draw(&Rectangle::new(
            [(x + 7, y - 6), (x + 19, y + 6)],
            BLACK.stroke_width(1),
        ))?;
        text("failure detected", y)?;
    }
    Ok(())
}

fn draw_lines<'a, DB: DrawingBackend + 'a, X, Y>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    t: &Tracks,
    xy: impl Fn(&Sample) -> (f64, f64),
) -> DrawResult
where
    DB::ErrorType: 'static,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    for (k, tr) in t.tracks.iter().enumerate() {
        let (c, dashed) = track_style(k);
        let pts: Vec<(f64, f64)> = tr
            .points()
            .iter()
            .map(&xy)
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        if dashed {
            chart.draw_series(DashedLineSeries::new(pts, 10, 6, c.stroke_width(2)))?;
        } else {
            chart.draw_series(LineSeries::new(pts, c.stroke_width(2)))?;
        }
    }
    let marks = events(t).into_iter().filter_map(|(s, name)| {
        let p = xy(&s);
        (p.0.is_finite() && p.1.is_finite()).then(|| {
            EmptyElement::at(p)
                + Cross::new((0, 0), 7, BLACK.stroke_width(3))
                + Text::new(name, (9, -18), (FONT, 15).into_font().color(&BLACK))
        })
    });
    chart.draw_series(marks)?;
    // The rotor failure (a triangle) and its detection by the law (a square), in the
    // drone's colour with a black outline, where the file has them.
    for (k, tr) in t.tracks.iter().enumerate() {
        let c = track_style(k).0;
        let at = |s: &Option<Sample>| {
            s.map(|s| xy(&s))
                .filter(|p| p.0.is_finite() && p.1.is_finite())
        };
        if let Some(p) = at(&tr.at_detection) {
            chart.draw_series([EmptyElement::at(p)
                + Rectangle::new([(-6, -6), (6, 6)], c.filled())
                + Rectangle::new([(-6, -6), (6, 6)], BLACK.stroke_width(1))])?;
        }
        // Over the square: a detection a few steps after the failure would hide it.
        if let Some(p) = at(&tr.at_failure) {
            chart.draw_series([EmptyElement::at(p)
                + TriangleMarker::new((0, 0), 7, c.filled())
                + TriangleMarker::new((0, 0), 7, BLACK.stroke_width(1))])?;
        }
    }
    Ok(())
}

fn draw_top<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, t: &Tracks) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let pts = || t.tracks.iter().flat_map(|tr| tr.points());
    let (Some((mut x0, mut x1)), Some((mut y0, mut y1))) =
        (padded(pts().map(|s| s.e)), padded(pts().map(|s| s.n)))
    else {
        return Ok(());
    };
    // A top view must not distort distances: widen one axis so that a metre spans as many
    // pixels east as north.
    let (w, h) = area.dim_in_pixel();
    let pw = f64::from(w.saturating_sub(2 * MARGIN + Y_LABELS).max(1));
    let ph = f64::from(h.saturating_sub(2 * MARGIN + X_LABELS).max(1));
    let scale = ((x1 - x0) / pw).max((y1 - y0) / ph);
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    (x0, x1) = (cx - 0.5 * scale * pw, cx + 0.5 * scale * pw);
    (y0, y1) = (cy - 0.5 * scale * ph, cy + 0.5 * scale * ph);
    let ((xa, dx), (ya, dy)) = (linear_axis(x0, x1), linear_axis(y0, y1));
    let mut chart = chart_builder(area).build_cartesian_2d(xa, ya)?;
    chart
        .configure_mesh()
        .x_desc("east [m]")
        .y_desc("north [m]")
        .x_label_formatter(&|v| format!("{v:.dx$}"))
        .y_label_formatter(&|v| format!("{v:.dy$}"))
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 18))
        .draw()?;
    draw_lines(&mut chart, t, |s| (s.e, s.n))?;
    // Start markers show where each path begins, so its direction is readable.
    chart.draw_series(t.tracks.iter().enumerate().filter_map(|(k, tr)| {
        let s = tr.samples.first()?;
        (s.e.is_finite() && s.n.is_finite())
            .then(|| Circle::new((s.e, s.n), 4, track_style(k).0.filled()))
    }))?;
    Ok(())
}

fn draw_time<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    t: &Tracks,
    y_desc: &str,
    y: impl Fn(&Sample) -> f64,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let pts = || t.tracks.iter().flat_map(|tr| tr.points());
    let (Some((_, x1)), Some((y0, y1))) =
        (padded(pts().map(|s| s.t)), padded(pts().map(|s| y(&s))))
    else {
        return Ok(());
    };
    // Time starts where the record does, without padding before it.
    let x0 = pts()
        .map(|s| s.t)
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min);
    let ((xa, dx), (ya, dy)) = (linear_axis(x0, x1), linear_axis(y0, y1));
    let mut chart = chart_builder(area).build_cartesian_2d(xa, ya)?;
    chart
        .configure_mesh()
        .x_desc(t.time_label)
        .y_desc(y_desc)
        .x_label_formatter(&|v| format!("{v:.dx$}"))
        .y_label_formatter(&|v| format!("{v:.dy$}"))
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 18))
        .draw()?;
    draw_lines(&mut chart, t, |s| (s.t, y(s)))
}

fn draw_success<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, s: &Sensitivity) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let pct = |v: f64| 100.0 * v;
    let lows = s.bins.iter().map(|b| b.ci.map_or(b.rate, |c| c.0));
    let lowest = pct(lows.fold(1.0, f64::min).min(s.overall.unwrap_or(1.0)));
    // Zoom on the data but keep 100 % in view: the rates are read against it.
    let y0 = (lowest - 0.1 * (100.0 - lowest) - 0.5).max(0.0);
    let y1 = 100.0 + 0.04 * (100.0 - y0);
    let Some((x0, x1)) = padded(s.bins.iter().map(|b| b.x)) else {
        return Ok(());
    };
    let ((xa, dx), (ya, dy)) = (linear_axis(x0, x1), linear_axis(y0, y1));
    let mut chart = chart_builder(area).build_cartesian_2d(xa, ya)?;
    let x_desc = match param_hint(&s.parameter) {
        Some(h) => label_text(&format!("{} ({h})", s.parameter), s.unit.as_deref()),
        None => label_text(&s.parameter, s.unit.as_deref()),
    };
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("success rate [%]")
        .x_label_formatter(&|v| format!("{v:.dx$}"))
        .y_label_formatter(&|v| format!("{v:.dy$}"))
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 18))
        .draw()?;
    if let Some(p) = s.overall {
        let p = pct(p);
        chart
            .draw_series(DashedLineSeries::new(
                [(x0, p), (x1, p)],
                8,
                6,
                RGBColor(127, 127, 127).stroke_width(2),
            ))?
            .label(format!("all drones: {p:.2} %"))
            .legend(|(x, y)| {
                PathElement::new(
                    [(x, y), (x + 20, y)],
                    RGBColor(127, 127, 127).stroke_width(2),
                )
            });
    }
    // The legend goes to the lower right corner unless the right third's rates (or their
    // intervals) reach into the lower half, where it would hide them.
    let mid = 0.5 * (y0 + y1);
    let right = x0 + 2.0 / 3.0 * (x1 - x0);
    let low_right = s
        .bins
        .iter()
        .filter(|b| b.x >= right)
        .any(|b| pct(b.ci.map_or(b.rate, |c| c.0)) < mid);
    let legend_corner = if low_right {
        SeriesLabelPosition::UpperRight
    } else {
        SeriesLabelPosition::LowerRight
    };
    let c = colour(0);
    if s.bins.iter().any(|b| b.ci.is_some()) {
        chart
            .draw_series(s.bins.iter().filter_map(|&RateBin { x, rate: r, ci }| {
                let (lo, hi) = ci?;
                Some(ErrorBar::new_vertical(
                    x,
                    pct(lo),
                    pct(r),
                    pct(hi),
                    c.stroke_width(2),
                    10,
                ))
            }))?
            .label("Wilson 95 % interval")
            .legend(move |(x, y)| {
                PathElement::new([(x + 10, y - 6), (x + 10, y + 6)], c.stroke_width(2))
            });
    }
    chart.draw_series(LineSeries::new(
        s.bins.iter().map(|b| (b.x, pct(b.rate))),
        c.stroke_width(1),
    ))?;
    chart
        .draw_series(
            s.bins
                .iter()
                .map(|b| Circle::new((b.x, pct(b.rate)), 5, c.filled())),
        )?
        .label("success rate per bin")
        .legend(move |(x, y)| Circle::new((x + 10, y), 5, c.filled()));
    chart
        .configure_series_labels()
        .label_font((FONT, 15))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.85))
        .position(legend_corner)
        .draw()?;
    Ok(())
}

fn draw_hist<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, h: &Histogram) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let lo = h.bins.first().map_or(HIST_MIN, |b| b.0);
    let hi = h.bins.last().map_or(1.0, |b| b.1);
    // Pad by 5 % of the decades shown, at least two bins, so edge bars stay visible.
    let pad = (0.05 * (hi / lo).log10()).max(2.0 / f64::from(BINS_PER_DECADE));
    let (x0, x1) = (lo / 10f64.powf(pad), hi * 10f64.powf(pad));
    let most = h.bins.iter().map(|b| b.2).max().unwrap_or(1);
    // Counts are whole drones: an integer axis never shows a tick at 2.5 drones.
    let top = (most as f64 * 1.08).ceil() as u64 + 1;
    let (bold, light) = log_ticks(x0, x1);
    let x_axis = (x0..x1)
        .log_scale()
        .with_key_points(bold)
        .with_light_points(light);
    let mut chart = chart_builder(area).build_cartesian_2d(x_axis, 0..top)?;
    chart
        .configure_mesh()
        .x_desc(format!("{} (log scale)", label_text(&h.quantity, h.unit)))
        .y_desc(format!(
            "drones per bin ({BINS_PER_DECADE} bins per decade)"
        ))
        .x_label_formatter(&|v| round_label(*v))
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 18))
        .draw()?;
    let c = colour(0);
    let drones: u64 = h.bins.iter().map(|b| b.2).sum();
    chart
        .draw_series(
            h.bins
                .iter()
                .map(|&(a, b, n)| Rectangle::new([(a, 0), (b, n)], c.mix(0.8).filled())),
        )?
        .label(if h.below > 0 {
            format!(
                "{drones} drones (+ {} below {HIST_MIN:e}, not shown)",
                h.below
            )
        } else {
            format!("{drones} drones")
        })
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], c.mix(0.8).filled()));
    let unit = h.unit.map_or(String::new(), |u| format!(" {u}"));
    for (k, (name, v)) in h.marks.iter().enumerate() {
        let mc = colour(k + 1);
        chart
            .draw_series(DashedLineSeries::new(
                [(*v, 0), (*v, top)],
                8,
                5,
                mc.stroke_width(2),
            ))?
            .label(format!("{name} = {}{unit}", significant(*v)))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], mc.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .label_font((FONT, 15))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.85))
        .position(SeriesLabelPosition::UpperRight)
        .draw()?;
    Ok(())
}
