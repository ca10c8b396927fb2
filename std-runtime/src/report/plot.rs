//! The run's charts (`trajectory.png`, `losses.png`, `convergence.png`), drawn
//! with plotters into an in-memory RGB buffer: a title, a legend row, axes with
//! ticks and units. Text is set in DejaVu Sans compiled into the binary
//! (`assets/fonts`, licence beside it) by `plot/canvas.rs`, so nothing depends
//! on installed fonts.
//!
//! - trajectory: top-down over the two axes the motion spreads along most
//!   ([`plot_axes`]), equal scale on both axes, ground truth green and the
//!   rigidly aligned estimate red; with ground truth, a second panel shows the
//!   position error per frame against the ATE RMSE.
//! - losses: first and best tracking loss per frame, log scale.
//! - convergence: per frame, the best iteration, the first iteration below the
//!   colour threshold and the last iteration run.

use crate::eval::ate::AteResult;
use image::RgbImage;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::{
    Cartesian2d, ChartBuilder, ChartContext, Circle, DrawingArea, IntoDrawingArea, IntoFont,
    PathElement, RGBColor, ShapeStyle, Text, WHITE,
};
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{Color, TextStyle};
use std::ops::Range;

mod canvas;
use canvas::Canvas;

/// Plotters needs a family name; the canvas sets every text in the one
/// embedded face.
const FAMILY: &str = "sans-serif";

/// Ground-truth colour.
pub const GT: RGBColor = RGBColor(30, 150, 60);
/// Estimate colour.
pub const EST: RGBColor = RGBColor(210, 40, 40);
/// Secondary curve colour.
pub const BLUE: RGBColor = RGBColor(40, 80, 200);
const GREY: RGBColor = RGBColor(130, 130, 130);
const INK: RGBColor = RGBColor(0, 0, 0);
const MAJOR: RGBColor = RGBColor(200, 200, 200);
const MINOR: RGBColor = RGBColor(236, 236, 236);

/// Width of every chart, pixels.
pub const WIDTH: u32 = 800;
/// Height of the title band at the top of every chart (and of the error
/// panel's heading), pixels.
pub const TITLE_BAND: u32 = 34;
const LEGEND_BAND: u32 = 24;
const TRAJECTORY_HEIGHT: u32 = 800;
const ERROR_PANEL_HEIGHT: u32 = 300;
/// Height of `losses.png` and `convergence.png`, pixels.
pub const CURVES_HEIGHT: u32 = 400;
/// Per-frame curves mark every point up to this many frames.
const MARKERS_UP_TO: usize = 120;

/// A chart could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("drawing a chart: {0}")]
pub struct PlotError(String);

type Res<T> = Result<T, PlotError>;
type Area<'b> = DrawingArea<Canvas<'b>, Shift>;
type Chart<'a, 'b> = ChartContext<'a, Canvas<'b>, Cartesian2d<Coord, Coord>>;

fn fail<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError(e.to_string())
}

fn font(size: u32) -> TextStyle<'static> {
    (FAMILY, size).into_font().color(&INK)
}

/// Renders `draw` into a white `width` x `height` image.
fn render(width: u32, height: u32, draw: impl FnOnce(&Area<'_>) -> Res<()>) -> Res<RgbImage> {
    if canvas::font().is_none() {
        return Err(fail(canvas::NoFont));
    }
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = Canvas::new(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(fail)?;
        draw(&root)?;
        root.present().map_err(fail)?;
    }
    RgbImage::from_raw(width, height, buf).ok_or_else(|| PlotError("buffer size".into()))
}

/// How a legend entry (and its series) is drawn.
#[derive(Clone, Copy)]
enum Mark {
    Line,
    Dashed,
    /// A black ring around a dot of the entry's colour.
    Ring,
}

struct Entry {
    label: String,
    colour: RGBColor,
    mark: Mark,
}

fn entry(label: impl Into<String>, colour: RGBColor, mark: Mark) -> Entry {
    Entry {
        label: label.into(),
        colour,
        mark,
    }
}

/// Draws `title` centred in a band at the top of `area` and the legend in a
/// row under it, and returns the rest of the area for the chart: the legend
/// lives outside the plotting area, so it never hides data.
fn header<'b>(area: &Area<'b>, title: &str, title_size: u32, legend: &[Entry]) -> Res<Area<'b>> {
    let (w, _) = area.dim_in_pixel();
    let band = TITLE_BAND + if legend.is_empty() { 0 } else { LEGEND_BAND };
    let (top, rest) = area.split_vertically(band);
    let centre = Pos::new(HPos::Center, VPos::Center);
    top.draw(&Text::new(
        title.to_string(),
        (w as i32 / 2, TITLE_BAND as i32 / 2),
        font(title_size).pos(centre),
    ))
    .map_err(fail)?;
    if legend.is_empty() {
        return Ok(rest);
    }
    let style = font(14);
    let (swatch, gap) = (26i32, 26i32);
    let widths: Vec<i32> = legend
        .iter()
        .map(|e| {
            top.estimate_text_size(&e.label, &style)
                .map(|(tw, _)| tw as i32)
                .map_err(fail)
        })
        .collect::<Res<_>>()?;
    let total: i32 =
        widths.iter().map(|tw| swatch + 6 + tw).sum::<i32>() + gap * (legend.len() as i32 - 1);
    let mut x = (w as i32 - total).max(0) / 2;
    let y = TITLE_BAND as i32 + LEGEND_BAND as i32 / 2 - 2;
    for (e, tw) in legend.iter().zip(widths) {
        let stroke = ShapeStyle::from(&e.colour).stroke_width(2);
        match e.mark {
            Mark::Line => top
                .draw(&PathElement::new(vec![(x, y), (x + swatch, y)], stroke))
                .map_err(fail)?,
            Mark::Dashed => {
                for k in 0..3 {
                    let x0 = x + k * 10;
                    top.draw(&PathElement::new(vec![(x0, y), (x0 + 6, y)], stroke))
                        .map_err(fail)?;
                }
            }
            Mark::Ring => {
                for (r, c) in [(6, INK), (4, e.colour)] {
                    top.draw(&Circle::new((x + swatch / 2, y), r, c.filled()))
                        .map_err(fail)?;
                }
            }
        }
        top.draw(&Text::new(
            e.label.clone(),
            (x + swatch + 6, y),
            style.pos(Pos::new(HPos::Left, VPos::Center)),
        ))
        .map_err(fail)?;
        x += swatch + 6 + tw + gap;
    }
    Ok(rest)
}

/// One axis: its range, labelled ticks (with a major grid line each) and a
/// finer minor grid.
struct Axis {
    range: Range<f64>,
    ticks: Vec<(f64, String)>,
    minor: Vec<f64>,
}

/// An [`Axis`] as plotters' coordinate: linear mapping, with exactly the
/// axis' ticks as bold key points and its minor grid as light ones (labels
/// come from [`Axis::label`]).
struct Coord {
    linear: RangedCoordf64,
    bold: Vec<f64>,
    light: Vec<f64>,
}

impl Ranged for Coord {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.linear.map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn range(&self) -> Range<f64> {
        self.linear.range()
    }
}

impl Axis {
    fn coord(&self) -> Coord {
        Coord {
            linear: self.range.clone().into(),
            bold: self.ticks.iter().map(|t| t.0).collect(),
            light: self.minor.clone(),
        }
    }

    fn label(&self, v: f64) -> String {
        let tol = (self.range.end - self.range.start).abs() * 1e-9;
        self.ticks
            .iter()
            .find(|t| (t.0 - v).abs() <= tol)
            .map(|t| t.1.clone())
            .unwrap_or_default()
    }
}

/// The 1, 2 or 5 times a power of ten nearest to `raw` (by ratio).
fn nice_step(raw: f64) -> f64 {
    let raw = if raw.is_finite() && raw > 0.0 {
        raw
    } else {
        1.0
    };
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .min_by(|a, b| (a / raw).ln().abs().total_cmp(&(b / raw).ln().abs()))
        .unwrap_or(mag)
}

/// Decimals that show multiples of `step` exactly.
fn decimals(step: f64) -> usize {
    (-(step.log10() + 1e-9).floor()).max(0.0) as usize
}

fn multiples(range: &Range<f64>, step: f64) -> Vec<f64> {
    let (lo, hi) = (range.start.min(range.end), range.start.max(range.end));
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last.min(first + 10_000))
        .map(|k| k as f64 * step)
        .collect()
}

/// A linear axis over `range` with ticks every `step` (as many decimals as
/// the step needs, -0 shown as 0) and a minor grid at a fifth (or, for a step
/// of two, a quarter) of it, but no finer than `min_minor`.
fn linear_axis(range: Range<f64>, step: f64, min_minor: f64) -> Axis {
    let d = decimals(step);
    let ticks = multiples(&range, step)
        .into_iter()
        .map(|v| {
            let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
            (v, format!("{v:.d$}"))
        })
        .collect();
    let mantissa = step / 10f64.powf(step.log10().floor());
    let minor_step = if (mantissa - 2.0).abs() < 1e-6 {
        step / 4.0
    } else {
        step / 5.0
    }
    .max(min_minor);
    let minor = multiples(&range, minor_step);
    Axis {
        range,
        ticks,
        minor,
    }
}

/// A linear axis with about one tick per `spacing` pixels over `pixels`;
/// with `integer`, ticks and grid lines fall on whole numbers only.
fn auto_axis(range: Range<f64>, pixels: u32, spacing: u32, integer: bool) -> Axis {
    let span = range.end - range.start;
    let step = nice_step(span * f64::from(spacing) / f64::from(pixels.max(1)));
    if integer {
        linear_axis(range, step.max(1.0), 1.0)
    } else {
        linear_axis(range, step, 0.0)
    }
}

fn format_positive(v: f64) -> String {
    if (1e-3..1e5).contains(&v) {
        let d = decimals(v) + 2;
        let s = format!("{v:.d$}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_string()
    } else {
        format!("{v:.1e}").replace(".0e", "e")
    }
}

/// An axis in log10 units over the positive values `lo..hi`: ticks at powers
/// of ten over wide ranges, at 1, 2 and 5 times them over one to two
/// decades, and at round values of the range itself when it spans under a
/// decade (where no power of ten may fall inside).
fn log_axis(lo: f64, hi: f64) -> Axis {
    let (llo, lhi) = (lo.log10(), hi.log10());
    let pad = ((lhi - llo) * 0.06).max(0.02);
    let range = (llo - pad)..(lhi + pad);
    let (vlo, vhi) = (10f64.powf(range.start), 10f64.powf(range.end));
    let decades = range.end - range.start;
    let mut values: Vec<f64> = Vec::new();
    let mut minor: Vec<f64> = Vec::new();
    if decades < 1.0 {
        let step = nice_step((vhi - vlo) / 5.0);
        values = multiples(&(vlo..vhi), step);
        minor = multiples(&(vlo..vhi), step / 5.0)
            .into_iter()
            .filter(|v| *v > 0.0)
            .map(f64::log10)
            .collect();
    } else {
        let every = ((decades / 8.0).ceil() as i32).max(1);
        for e in (range.start.floor() as i32)..=(range.end.ceil() as i32) {
            let p = 10f64.powi(e);
            let mantissas: &[f64] = if decades <= 2.2 {
                &[1.0, 2.0, 5.0]
            } else if e % every == 0 {
                &[1.0]
            } else {
                &[]
            };
            values.extend(mantissas.iter().map(|m| m * p));
            if decades <= 6.0 {
                minor.extend((1..10).map(|m| (f64::from(m) * p).log10()));
            }
        }
    }
    let ticks = values
        .into_iter()
        .filter(|v| *v > 0.0 && range.contains(&v.log10()))
        .map(|v| (v.log10(), format_positive(v)))
        .collect();
    minor.retain(|v| range.contains(v));
    Axis {
        range,
        ticks,
        minor,
    }
}

/// Pixel sizes around a chart's plotting area.
struct Frame {
    margin: u32,
    left: u32,
    bottom: u32,
}

const CHART_FRAME: Frame = Frame {
    margin: 14,
    left: 78,
    bottom: 50,
};

fn builder<'a, 'b>(area: &'a Area<'b>, f: &Frame) -> ChartBuilder<'a, 'b, Canvas<'b>> {
    let mut b = ChartBuilder::on(area);
    b.margin(f.margin)
        .margin_right(f.margin + 16)
        .x_label_area_size(f.bottom)
        .y_label_area_size(f.left);
    b
}

/// The plotting area's size in pixels that `f` leaves of `area`.
fn plotting_size(area: &Area<'_>, f: &Frame) -> (u32, u32) {
    let (w, h) = area.dim_in_pixel();
    (
        w.saturating_sub(2 * f.margin + 16 + f.left).max(1),
        h.saturating_sub(2 * f.margin + f.bottom).max(1),
    )
}

/// Builds a chart over `x` and `y` on `area` and draws its grid, ticks, tick
/// labels and axis descriptions.
fn chart<'a, 'b>(
    area: &'a Area<'b>,
    x: &Axis,
    y: &Axis,
    x_desc: &str,
    y_desc: &str,
) -> Res<Chart<'a, 'b>> {
    let mut c = builder(area, &CHART_FRAME)
        .build_cartesian_2d(x.coord(), y.coord())
        .map_err(fail)?;
    let fx = |v: &f64| x.label(*v);
    let fy = |v: &f64| y.label(*v);
    c.configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .label_style(font(14))
        .axis_desc_style(font(16))
        .bold_line_style(MAJOR)
        .light_line_style(MINOR)
        .axis_style(INK)
        .draw()
        .map_err(fail)?;
    Ok(c)
}

/// Draws the finite stretches of `points` as lines, and each point as a dot
/// when `dots`.
fn curve(
    chart: &mut Chart<'_, '_>,
    points: &[(f64, f64)],
    colour: RGBColor,
    dots: bool,
) -> Res<()> {
    let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite();
    for run in points.split(|p| !(p.0.is_finite() && p.1.is_finite())) {
        if run.len() >= 2 {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    run.to_vec(),
                    colour.stroke_width(2),
                )))
                .map_err(fail)?;
        }
    }
    if dots {
        chart
            .draw_series(
                points
                    .iter()
                    .filter(finite)
                    .map(|&p| Circle::new(p, 3, colour.filled())),
            )
            .map_err(fail)?;
    }
    Ok(())
}

/// Writes `text` in the middle of the chart's plotting area.
fn note(chart: &Chart<'_, '_>, text: &str) -> Res<()> {
    let area = chart.plotting_area();
    let (w, h) = area.dim_in_pixel();
    area.strip_coord_spec()
        .draw(&Text::new(
            text.to_string(),
            (w as i32 / 2, h as i32 / 2),
            font(16)
                .color(&GREY)
                .pos(Pos::new(HPos::Center, VPos::Center)),
        ))
        .map_err(fail)
}

/// The two world axes a trajectory plot shows: the axis along which the
/// points spread least is dropped (the vertical one for a hand-held or orbiting
/// camera, whichever way the dataset's world frame points up), the other two
/// keep their order.
#[must_use]
pub fn plot_axes(points: &[[f64; 3]]) -> [usize; 2] {
    let mut spread = [0.0f64; 3];
    for (a, s) in spread.iter_mut().enumerate() {
        let (lo, hi) = points
            .iter()
            .map(|p| p[a])
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                (l.min(v), h.max(v))
            });
        *s = if hi >= lo { hi - lo } else { 0.0 };
    }
    // Ties keep the conventional x/z view of camera-frame datasets (y down).
    let drop = [1, 2, 0]
        .into_iter()
        .fold(1, |d, a| if spread[a] < spread[d] { a } else { d });
    match drop {
        0 => [1, 2],
        1 => [0, 2],
        _ => [0, 1],
    }
}

/// What `trajectory.png` shows.
pub struct TrajectoryPlot<'a> {
    /// Estimated camera positions in metres, in frame order; rigidly aligned to
    /// the ground truth when `ate` is given.
    pub estimate: &'a [[f64; 3]],
    /// Ground-truth positions in metres, in frame order; empty without ground
    /// truth, and then the chart shows the estimate alone and says so.
    pub ground_truth: &'a [[f64; 3]],
    /// The run's ATE, named in the title.
    pub ate: Option<&'a AteResult>,
    /// Position error after alignment per frame with ground truth, as (frame
    /// index, metres); when not empty, a panel under the map shows it.
    pub errors: &'a [(f64, f64)],
}

impl TrajectoryPlot<'_> {
    /// Size of the image [`trajectory_plot`] draws, pixels.
    #[must_use]
    pub fn size(&self) -> (u32, u32) {
        let panel = if self.errors.is_empty() {
            0
        } else {
            ERROR_PANEL_HEIGHT
        };
        (WIDTH, TRAJECTORY_HEIGHT + panel)
    }
}

/// A length in centimetres below a metre, in metres above.
fn length(m: f64) -> String {
    if m.abs() < 1.0 {
        format!("{:.2} cm", m * 100.0)
    } else {
        format!("{m:.3} m")
    }
}

/// `trajectory.png`: the top-down map (equal scale on both axes, ticks every
/// 1, 2 or 5 times a power of ten metres with a finer grid between) and, with
/// per-frame errors, the error panel under it.
pub fn trajectory_plot(p: &TrajectoryPlot<'_>) -> Res<RgbImage> {
    let (w, h) = p.size();
    render(w, h, |root| {
        let (map, panel) = root.split_vertically(TRAJECTORY_HEIGHT);
        trajectory_map(&map, p)?;
        if !p.errors.is_empty() {
            error_panel(&panel, p.errors, p.ate)?;
        }
        Ok(())
    })
}

fn trajectory_map(area: &Area<'_>, p: &TrajectoryPlot<'_>) -> Res<()> {
    const NAMES: [&str; 3] = ["x", "y", "z"];
    let has_gt = !p.ground_truth.is_empty();
    let axes = plot_axes(if has_gt { p.ground_truth } else { p.estimate });
    let plane = format!("{}-{} plane", NAMES[axes[0]], NAMES[axes[1]]);
    let title = match (has_gt, p.ate) {
        (false, _) => {
            format!("Estimated trajectory, top-down ({plane}): no ground truth, estimate only")
        }
        (true, Some(a)) => format!(
            "Trajectory, top-down ({plane}): ATE RMSE {} over {} poses",
            length(a.rmse),
            a.pairs
        ),
        (true, None) => format!("Trajectory, top-down ({plane}): too few poses for an ATE"),
    };
    let mut legend = Vec::new();
    if has_gt {
        legend.push(entry("ground truth", GT, Mark::Line));
    }
    let est_label = if p.ate.is_some() {
        "estimate (rigidly aligned to the ground truth)"
    } else {
        "estimate"
    };
    legend.push(entry(est_label, EST, Mark::Line));
    legend.push(entry("start", WHITE, Mark::Ring));
    let body = header(area, &title, 18, &legend)?;

    let project = |q: &[f64; 3]| (q[axes[0]], q[axes[1]]);
    let paths: Vec<(Vec<(f64, f64)>, RGBColor)> = [(p.ground_truth, GT), (p.estimate, EST)]
        .into_iter()
        .map(|(pts, c)| (pts.iter().map(project).collect(), c))
        .collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for &(x, y) in paths.iter().flat_map(|(v, _)| v.iter()) {
        if x.is_finite() && y.is_finite() {
            lo = [lo[0].min(x), lo[1].min(y)];
            hi = [hi[0].max(x), hi[1].max(y)];
        }
    }
    let any = lo[0].is_finite();
    if !any {
        (lo, hi) = ([-1.0; 2], [1.0; 2]);
    }
    // Equal metres per pixel on both axes, so the path keeps its shape.
    let (pw, ph) = plotting_size(&body, &CHART_FRAME);
    let span = [(hi[0] - lo[0]).max(1e-3), (hi[1] - lo[1]).max(1e-3)];
    let mpp = (span[0] * 1.1 / f64::from(pw)).max(span[1] * 1.1 / f64::from(ph));
    let half = [mpp * f64::from(pw) / 2.0, mpp * f64::from(ph) / 2.0];
    let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let step = nice_step(mpp * 80.0);
    let x = linear_axis((c[0] - half[0])..(c[0] + half[0]), step, 0.0);
    let y = linear_axis((c[1] - half[1])..(c[1] + half[1]), step, 0.0);
    let mut ch = chart(
        &body,
        &x,
        &y,
        &format!("{} (m)", NAMES[axes[0]]),
        &format!("{} (m)", NAMES[axes[1]]),
    )?;
    if !any {
        return note(&ch, "no finite positions");
    }
    for (path, colour) in &paths {
        curve(&mut ch, path, *colour, false)?;
    }
    for (path, colour) in &paths {
        if let Some(&s) = path.iter().find(|q| q.0.is_finite() && q.1.is_finite()) {
            ch.draw_series([
                Circle::new(s, 6, INK.filled()),
                Circle::new(s, 4, colour.filled()),
            ])
            .map_err(fail)?;
        }
    }
    Ok(())
}

/// A frame-index axis over `frames` with integer ticks.
fn frame_axis(frames: impl Iterator<Item = f64>, pixels: u32) -> Axis {
    let (lo, hi) = frames
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
    let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
    let pad = ((hi - lo) * 0.02).max(0.5);
    auto_axis((lo - pad)..(hi + pad), pixels, 90, true)
}

fn error_panel(area: &Area<'_>, errors: &[(f64, f64)], ate: Option<&AteResult>) -> Res<()> {
    let max = errors
        .iter()
        .map(|e| e.1)
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(ate.map_or(0.0, |a| a.rmse));
    let (scale, unit) = if max < 1.0 { (100.0, "cm") } else { (1.0, "m") };
    let mut legend = vec![entry("position error after alignment", EST, Mark::Line)];
    if let Some(a) = ate {
        legend.push(entry(
            format!("ATE RMSE {}", length(a.rmse)),
            GREY,
            Mark::Dashed,
        ));
    }
    let body = header(area, "Position error per frame", 16, &legend)?;
    let (pw, ph) = plotting_size(&body, &CHART_FRAME);
    let x = frame_axis(errors.iter().map(|e| e.0), pw);
    let top = (max * scale * 1.1).max(1e-6);
    let y = auto_axis(0.0..top, ph, 40, false);
    let mut ch = chart(&body, &x, &y, "frame", &format!("error ({unit})"))?;
    if let Some(a) = ate {
        let r = a.rmse * scale;
        ch.draw_series(plotters::series::DashedLineSeries::new(
            [(x.range.start, r), (x.range.end, r)],
            8,
            6,
            GREY.stroke_width(2),
        ))
        .map_err(fail)?;
    }
    let pts: Vec<(f64, f64)> = errors.iter().map(|e| (e.0, e.1 * scale)).collect();
    curve(&mut ch, &pts, EST, errors.len() <= MARKERS_UP_TO)
}

/// `losses.png`: per frame (`frames`, the dataset index), the tracking loss
/// of the first iteration and the lowest one, log scale; NaN where a frame was
/// not tracked.
pub fn losses_plot(frames: &[f64], first: &[f64], best: &[f64]) -> Res<RgbImage> {
    render(WIDTH, CURVES_HEIGHT, |root| {
        let ratios: Vec<f64> = first
            .iter()
            .zip(best)
            .map(|(f, b)| b / f)
            .filter(|r| r.is_finite() && *r > 0.0)
            .collect();
        let title = match median(ratios) {
            Some(m) => format!("Tracking loss per frame (median of best / first: {m:.3})"),
            None => "Tracking loss per frame".to_string(),
        };
        let legend = [
            entry("first iteration", EST, Mark::Line),
            entry("best iteration (lowest loss)", GT, Mark::Line),
        ];
        let body = header(root, &title, 18, &legend)?;
        let (pw, _) = plotting_size(&body, &CHART_FRAME);
        let x = frame_axis(frames.iter().copied(), pw);
        let positive = || {
            first
                .iter()
                .chain(best)
                .copied()
                .filter(|v| v.is_finite() && *v > 0.0)
        };
        let lo = positive().fold(f64::INFINITY, f64::min);
        let hi = positive().fold(f64::NEG_INFINITY, f64::max);
        let tracked = lo.is_finite();
        let y = if tracked {
            log_axis(lo, hi)
        } else {
            log_axis(0.01, 1.0)
        };
        let mut ch = chart(&body, &x, &y, "frame", "loss (log scale)")?;
        if !tracked {
            return note(&ch, "no frame was tracked");
        }
        let dots = frames.len() <= MARKERS_UP_TO;
        for (series, colour) in [(first, EST), (best, GT)] {
            let pts: Vec<(f64, f64)> = frames
                .iter()
                .zip(series)
                .map(|(&f, &v)| (f, if v > 0.0 { v.log10() } else { f64::NAN }))
                .collect();
            curve(&mut ch, &pts, colour, dots)?;
        }
        Ok(())
    })
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    crate::eval::convergence::median(&mut v)
}

/// What `convergence.png` shows, per frame: 0-based iterations, NaN where a
/// frame was not tracked (or, for `reached`, never got below the threshold).
pub struct ConvergencePlot<'a> {
    /// Dataset index of each frame.
    pub frames: &'a [f64],
    /// Iteration of the lowest loss.
    pub best: &'a [f64],
    /// First iteration with the colour loss below the threshold.
    pub reached: &'a [f64],
    /// Last iteration run.
    pub last: &'a [f64],
}

/// `convergence.png`.
pub fn convergence_plot(p: &ConvergencePlot<'_>) -> Res<RgbImage> {
    render(WIDTH, CURVES_HEIGHT, |root| {
        let tracked = p.last.iter().filter(|v| v.is_finite()).count();
        let reached = p.reached.iter().filter(|v| v.is_finite()).count();
        let title = format!(
            "Tracking convergence per frame: colour threshold reached in {reached} of {tracked} tracked frames"
        );
        let legend = [
            entry("best iteration (lowest loss)", EST, Mark::Line),
            entry("first below the colour threshold", BLUE, Mark::Line),
            entry("last iteration run", GREY, Mark::Line),
        ];
        let body = header(root, &title, 17, &legend)?;
        let (pw, ph) = plotting_size(&body, &CHART_FRAME);
        let x = frame_axis(p.frames.iter().copied(), pw);
        let top = p
            .best
            .iter()
            .chain(p.reached)
            .chain(p.last)
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max);
        let y = auto_axis(-0.5..(top * 1.08).max(top + 1.0), ph, 40, true);
        let mut ch = chart(&body, &x, &y, "frame", "iteration (0-based)")?;
        if tracked == 0 {
            return note(&ch, "no frame was tracked");
        }
        let dots = p.frames.len() <= MARKERS_UP_TO;
        for (series, colour) in [(p.last, GREY), (p.reached, BLUE), (p.best, EST)] {
            let pts: Vec<(f64, f64)> = p
                .frames
                .iter()
                .copied()
                .zip(series.iter().copied())
                .collect();
            curve(&mut ch, &pts, colour, dots)?;
        }
        Ok(())
    })
}

/// Colours of the compared runs in [`convergence_compare_plot`], in order.
const RUN_COLOURS: [RGBColor; 4] = [EST, BLUE, GT, GREY];

/// `convergence_compare.png`: for each run, the integral over frames of the
/// iterations to the colour threshold (top), and the mean colour loss against
/// the iteration within a frame (bottom, log scale).
pub fn convergence_compare_plot(
    runs: &[crate::eval::convergence::ConvergenceStats],
) -> Res<RgbImage> {
    render(WIDTH, 2 * CURVES_HEIGHT, |root| {
        let (top, bottom) = root.split_vertically(CURVES_HEIGHT);
        let legend: Vec<Entry> = runs
            .iter()
            .zip(RUN_COLOURS.iter().cycle())
            .map(|(r, &c)| {
                entry(
                    format!("{}: {} of {} frames reach it", r.label, r.reached, r.frames),
                    c,
                    Mark::Line,
                )
            })
            .collect();
        let threshold = runs.first().map_or(f64::NAN, |r| r.threshold);
        let title = format!("Integral over frames of the iterations to L_I <= {threshold:.3e}");
        let body = header(&top, &title, 17, &legend)?;
        let (pw, ph) = plotting_size(&body, &CHART_FRAME);
        let n = runs.iter().map(|r| r.integral.len()).max().unwrap_or(0);
        let x = frame_axis((0..n.max(1)).map(|i| i as f64), pw);
        let hi = runs
            .iter()
            .filter_map(|r| r.integral.last())
            .copied()
            .max()
            .unwrap_or(1) as f64;
        let y = auto_axis(0.0..hi * 1.05 + 1.0, ph, 40, true);
        let mut ch = chart(&body, &x, &y, "tracked frame", "iterations, summed")?;
        for (r, &c) in runs.iter().zip(RUN_COLOURS.iter().cycle()) {
            let pts: Vec<(f64, f64)> = r
                .integral
                .iter()
                .enumerate()
                .map(|(i, &v)| (i as f64, v as f64))
                .collect();
            curve(&mut ch, &pts, c, false)?;
        }
        let body = header(
            &bottom,
            "Mean colour loss L_I against the iteration within a frame",
            17,
            &[],
        )?;
        let (pw, _) = plotting_size(&body, &CHART_FRAME);
        let its = runs
            .iter()
            .map(|r| r.mean_loss_per_iteration.len())
            .max()
            .unwrap_or(0);
        let x = auto_axis(0.5..its.max(1) as f64 + 0.5, pw, 60, true);
        let positive = || {
            runs.iter()
                .flat_map(|r| &r.mean_loss_per_iteration)
                .copied()
                .filter(|v| v.is_finite() && *v > 0.0)
        };
        let lo = positive().fold(f64::INFINITY, f64::min);
        let hi = positive().fold(f64::NEG_INFINITY, f64::max);
        if !lo.is_finite() {
            let ch = chart(
                &body,
                &x,
                &log_axis(0.01, 1.0),
                "iteration",
                "L_I (log scale)",
            )?;
            return note(&ch, "no frame was tracked");
        }
        let mut ch = chart(&body, &x, &log_axis(lo, hi), "iteration", "L_I (log scale)")?;
        for (r, &c) in runs.iter().zip(RUN_COLOURS.iter().cycle()) {
            let pts: Vec<(f64, f64)> = r
                .mean_loss_per_iteration
                .iter()
                .enumerate()
                .map(|(i, &v)| ((i + 1) as f64, if v > 0.0 { v.log10() } else { f64::NAN }))
                .collect();
            curve(&mut ch, &pts, c, true)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn orbit(vertical: usize) -> Vec<[f64; 3]> {
        (0..50)
            .map(|i| {
                let a = f64::from(i) * 0.1;
                let mut p = [0.0; 3];
                let plane: Vec<usize> = (0..3).filter(|&d| d != vertical).collect();
                p[plane[0]] = a.cos();
                p[plane[1]] = a.sin();
                p[vertical] = 1.3 + 0.1 * (3.0 * a).sin();
                p
            })
            .collect()
    }

    fn is(c: RGBColor) -> impl Fn(&image::Rgb<u8>) -> bool {
        move |p| p.0 == [c.0, c.1, c.2]
    }

    fn ink(p: &image::Rgb<u8>) -> bool {
        p.0.iter().all(|&v| v < 100)
    }

    /// Pixels of rows `rows` that satisfy `f`.
    fn count(img: &RgbImage, rows: Range<u32>, f: impl Fn(&image::Rgb<u8>) -> bool) -> usize {
        rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| f(img.get_pixel(x, y)))
            .count()
    }

    /// Bounding box (x0, y0, x1, y1) of the pixels satisfying `f` in `rows`.
    fn bbox(img: &RgbImage, rows: Range<u32>, f: impl Fn(&image::Rgb<u8>) -> bool) -> [u32; 4] {
        let mut b = [u32::MAX, u32::MAX, 0, 0];
        for y in rows {
            for x in 0..img.width() {
                if f(img.get_pixel(x, y)) {
                    b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
                }
            }
        }
        b
    }

    /// Text pixels (grey, darker than the grid) in the middle of a curves
    /// chart, where only the note of an empty chart is written.
    fn note_pixels(img: &RgbImage) -> usize {
        (300..500)
            .flat_map(|x| (190..240).map(move |y| (x, y)))
            .filter(|&(x, y)| {
                let p = img.get_pixel(x, y).0;
                p[0] == p[1] && p[1] == p[2] && p[0] < 190
            })
            .count()
    }

    fn ate(rmse: f64, pairs: usize) -> AteResult {
        AteResult {
            pairs,
            rmse,
            mean: rmse,
            median: rmse,
            max: rmse,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            sim3_scale: 1.0,
            sim3_rmse: rmse,
        }
    }

    /// The chart's rows below its title and legend bands.
    const BODY: u32 = TITLE_BAND + LEGEND_BAND;

    #[test]
    fn trajectory_with_ground_truth_has_title_both_paths_and_the_error_panel() {
        let gt = orbit(1);
        let est: Vec<[f64; 3]> = gt.iter().map(|p| [p[0] + 0.05, p[1], p[2]]).collect();
        let errors: Vec<(f64, f64)> = (0..gt.len()).map(|i| (i as f64, 0.05)).collect();
        let a = ate(0.05, gt.len());
        let p = TrajectoryPlot {
            estimate: &est,
            ground_truth: &gt,
            ate: Some(&a),
            errors: &errors,
        };
        let img = trajectory_plot(&p).unwrap();
        assert_eq!(img.dimensions(), p.size());
        assert_eq!(
            img.dimensions(),
            (WIDTH, TRAJECTORY_HEIGHT + ERROR_PANEL_HEIGHT)
        );
        let (h, map) = (img.height(), BODY..TRAJECTORY_HEIGHT);
        assert!(count(&img, 0..TITLE_BAND, ink) > 300, "no title text");
        assert!(count(&img, map.clone(), is(GT)) > 300, "no ground truth");
        assert!(count(&img, map.clone(), is(EST)) > 300, "no estimate");
        // Tick labels left of the plotting area and under it.
        assert!(count(&img, map, ink) > 2000, "no axis text");
        let panel = TRAJECTORY_HEIGHT..h;
        assert!(count(&img, panel.clone(), is(EST)) > 300, "no error curve");
        assert!(count(&img, panel.clone(), is(GREY)) > 100, "no RMSE line");
        assert!(count(&img, TRAJECTORY_HEIGHT..TRAJECTORY_HEIGHT + TITLE_BAND, ink) > 200);
    }

    #[test]
    fn trajectory_without_ground_truth_shows_the_estimate_only() {
        let est = orbit(2);
        let p = TrajectoryPlot {
            estimate: &est,
            ground_truth: &[],
            ate: None,
            errors: &[],
        };
        let img = trajectory_plot(&p).unwrap();
        assert_eq!(img.dimensions(), (WIDTH, TRAJECTORY_HEIGHT));
        assert!(count(&img, 0..TITLE_BAND, ink) > 300, "no title text");
        assert_eq!(count(&img, 0..img.height(), is(GT)), 0);
        assert!(count(&img, BODY..img.height(), is(EST)) > 300);
    }

    #[test]
    fn trajectory_keeps_equal_scale_on_both_axes() {
        // An ellipse 4 m by 1 m must come out four times as wide as tall,
        // whatever the plotting area's own proportions.
        let est: Vec<[f64; 3]> = (0..=200)
            .map(|i| {
                let a = f64::from(i) * std::f64::consts::TAU / 200.0;
                [5.0 + 2.0 * a.cos(), -3.0 + 0.5 * a.sin(), 1.0]
            })
            .collect();
        let p = TrajectoryPlot {
            estimate: &est,
            ground_truth: &[],
            ate: None,
            errors: &[],
        };
        let img = trajectory_plot(&p).unwrap();
        let b = bbox(&img, BODY..img.height(), is(EST));
        let ratio = f64::from(b[2] - b[0]) / f64::from(b[3] - b[1]);
        assert!((ratio - 4.0).abs() < 0.15, "{b:?}: width / height {ratio}");
    }

    #[test]
    fn losses_plot_draws_both_curves_or_says_nothing_was_tracked() {
        let frames: Vec<f64> = (0..40).map(f64::from).collect();
        let first: Vec<f64> = (0..40)
            .map(|i| if i == 0 { f64::NAN } else { 0.1 / f64::from(i) })
            .collect();
        let best: Vec<f64> = first.iter().map(|v| v * 0.5).collect();
        let img = losses_plot(&frames, &first, &best).unwrap();
        assert_eq!(img.dimensions(), (WIDTH, CURVES_HEIGHT));
        assert!(count(&img, 0..TITLE_BAND, ink) > 300, "no title text");
        assert!(count(&img, BODY..CURVES_HEIGHT, is(EST)) > 300);
        assert!(count(&img, BODY..CURVES_HEIGHT, is(GT)) > 300);

        let nan = vec![f64::NAN; 40];
        let img = losses_plot(&frames, &nan, &nan).unwrap();
        assert_eq!(img.dimensions(), (WIDTH, CURVES_HEIGHT));
        assert!(count(&img, 0..TITLE_BAND, ink) > 300, "no title text");
        assert_eq!(count(&img, BODY..CURVES_HEIGHT, is(EST)), 0);
        assert!(note_pixels(&img) > 200, "no note in the plotting area");
    }

    #[test]
    fn convergence_compare_draws_each_run_in_both_panels() {
        use crate::eval::convergence::{convergence, LossCurves};
        let curves = |label: &str, rate: f32| LossCurves {
            label: label.into(),
            frames: (0..40)
                .map(|f| {
                    (0..10)
                        .map(|i| 0.01 * rate.powi(i) * (1.0 + f as f32 / 80.0))
                        .collect()
                })
                .collect(),
        };
        let stats = [
            convergence(&curves("quantized", 0.8), 0.005),
            convergence(&curves("continuous", 0.95), 0.005),
        ];
        let img = convergence_compare_plot(&stats).unwrap();
        assert_eq!(img.dimensions(), (WIDTH, 2 * CURVES_HEIGHT));
        for c in [EST, BLUE] {
            assert!(count(&img, BODY..CURVES_HEIGHT, is(c)) > 200, "top {c:?}");
            assert!(
                count(&img, CURVES_HEIGHT + BODY..2 * CURVES_HEIGHT, is(c)) > 200,
                "bottom {c:?}"
            );
        }
    }

    #[test]
    fn convergence_plot_draws_its_three_series() {
        let frames: Vec<f64> = (0..30).map(|i| f64::from(i) * 2.0).collect();
        let best: Vec<f64> = (0..30).map(|i| f64::from(i % 10)).collect();
        let reached: Vec<f64> = (0..30)
            .map(|i| if i % 4 == 0 { f64::NAN } else { 3.0 })
            .collect();
        let last = vec![14.0; 30];
        let p = ConvergencePlot {
            frames: &frames,
            best: &best,
            reached: &reached,
            last: &last,
        };
        let img = convergence_plot(&p).unwrap();
        assert_eq!(img.dimensions(), (WIDTH, CURVES_HEIGHT));
        assert!(count(&img, 0..TITLE_BAND, ink) > 300, "no title text");
        for c in [EST, BLUE, GREY] {
            assert!(count(&img, BODY..CURVES_HEIGHT, is(c)) > 200, "{c:?}");
        }
        let nan = vec![f64::NAN; 30];
        let none = ConvergencePlot {
            frames: &frames,
            best: &nan,
            reached: &nan,
            last: &nan,
        };
        let img = convergence_plot(&none).unwrap();
        assert!(count(&img, 0..TITLE_BAND, ink) > 300, "no title text");
        assert_eq!(count(&img, BODY..CURVES_HEIGHT, is(EST)), 0);
        assert!(note_pixels(&img) > 200, "no note in the plotting area");
    }

    #[test]
    fn text_lands_inside_the_box_its_size_estimate_gives() {
        let (w, h) = (200u32, 60u32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        let size = {
            let root = Canvas::new(&mut buf, (w, h)).into_drawing_area();
            let style = font(20).pos(Pos::new(HPos::Left, VPos::Top));
            let size = root.estimate_text_size("Hgjy (m)", &style).unwrap();
            root.draw(&Text::new("Hgjy (m)", (20, 15), style)).unwrap();
            root.present().unwrap();
            size
        };
        let img = RgbImage::from_raw(w, h, buf).unwrap();
        assert!(
            (60..120).contains(&size.0) && (20..28).contains(&size.1),
            "{size:?}"
        );
        let b = bbox(&img, 0..h, |p| p.0[0] < 250);
        assert!(count(&img, 0..h, ink) > 60, "no text drawn");
        assert!(b[0] >= 20 && b[1] >= 15, "{b:?}");
        assert!(
            b[2] <= 20 + size.0 && b[3] <= 15 + size.1,
            "{b:?} outside {size:?}"
        );
    }

    #[test]
    fn axes_tick_round_values() {
        assert_eq!(nice_step(0.031), 0.02);
        assert_eq!(nice_step(0.04), 0.05);
        assert_eq!(nice_step(7.0), 5.0);
        assert_eq!(nice_step(8.0), 10.0);
        let labels = |a: &Axis| a.ticks.iter().map(|t| t.1.clone()).collect::<Vec<_>>();
        assert_eq!(
            labels(&linear_axis(-0.52..-0.24, 0.05, 0.0)),
            ["-0.50", "-0.45", "-0.40", "-0.35", "-0.30", "-0.25"]
        );
        assert_eq!(labels(&linear_axis(-0.4..2.6, 1.0, 0.0)), ["0", "1", "2"]);
        // Under a decade: round values inside the range.
        assert_eq!(
            labels(&log_axis(0.063, 0.097)),
            ["0.07", "0.08", "0.09", "0.1"]
        );
        // Over three decades: powers of ten only.
        assert_eq!(labels(&log_axis(4e-4, 0.6)), ["0.001", "0.01", "0.1"]);
        assert_eq!(
            labels(&log_axis(0.02, 0.6)),
            ["0.02", "0.05", "0.1", "0.2", "0.5"]
        );
        assert_eq!(
            labels(&log_axis(3e-7, 2e-5)),
            ["5e-7", "1e-6", "2e-6", "5e-6", "1e-5", "2e-5"]
        );
    }

    #[test]
    fn plot_axes_drop_the_vertical_axis_whichever_it_is() {
        assert_eq!(plot_axes(&orbit(2)), [0, 1]);
        assert_eq!(plot_axes(&orbit(1)), [0, 2]);
        assert_eq!(plot_axes(&orbit(0)), [1, 2]);
        assert_eq!(plot_axes(&[]), [0, 2]);
        assert_eq!(plot_axes(&[[f64::NAN; 3]]), [0, 2]);
    }
}
