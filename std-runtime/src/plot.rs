//! Small PNG charts drawn directly into an image (no font or plotting
//! dependency): a top-down trajectory over the two axes it spreads along most
//! (ground truth green, estimate red, the estimate rigidly aligned to the
//! ground truth as for ATE) and per-frame curves.
//! Axes are drawn as a 1 m grid (trajectory) or tick marks; legends live in the
//! README, since no text is rendered.

use image::{Rgb, RgbImage};

const BG: Rgb<u8> = Rgb([255, 255, 255]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
/// Ground truth colour.
pub const GT: Rgb<u8> = Rgb([30, 150, 60]);
/// Estimate colour.
pub const EST: Rgb<u8> = Rgb([210, 40, 40]);
/// Secondary curve colour.
pub const BLUE: Rgb<u8> = Rgb([40, 80, 200]);

fn line(img: &mut RgbImage, (x0, y0): (f32, f32), (x1, y1): (f32, f32), c: Rgb<u8>) {
    let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for s in 0..=steps {
        let t = s as f32 / steps as f32;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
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

/// Top-down plot of polylines in metres with a 1 m grid (0.1 m when the extent
/// is under 2 m): the first path's [`plot_axes`], the first right and the second
/// up the image.
pub fn trajectory_plot(paths: &[(&[[f64; 3]], Rgb<u8>)], size: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(size, size, BG);
    let axes = plot_axes(paths.first().map_or(&[][..], |(p, _)| p));
    let pts = paths.iter().flat_map(|(p, _)| p.iter());
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in pts {
        for (i, a) in axes.into_iter().enumerate() {
            lo[i] = lo[i].min(p[a]);
            hi[i] = hi[i].max(p[a]);
        }
    }
    if !lo[0].is_finite() {
        return img;
    }
    let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-3) * 1.15;
    let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let s = f64::from(size) / extent;
    let to_px = |x: f64, y: f64| {
        (
            ((x - c[0]) * s + f64::from(size) / 2.0) as f32,
            (f64::from(size) / 2.0 - (y - c[1]) * s) as f32,
        )
    };
    let step = if extent < 2.0 { 0.1 } else { 1.0 };
    let mut g = ((c[0] - extent) / step).floor() * step;
    while g < c[0] + extent {
        let (x, _) = to_px(g, 0.0);
        line(&mut img, (x, 0.0), (x, size as f32), GRID);
        g += step;
    }
    let mut g = ((c[1] - extent) / step).floor() * step;
    while g < c[1] + extent {
        let (_, y) = to_px(0.0, g);
        line(&mut img, (0.0, y), (size as f32, y), GRID);
        g += step;
    }
    for (path, colour) in paths {
        for w in path.windows(2) {
            line(
                &mut img,
                to_px(w[0][axes[0]], w[0][axes[1]]),
                to_px(w[1][axes[0]], w[1][axes[1]]),
                *colour,
            );
        }
    }
    img
}

/// Curves over the frame index (each scaled to its own maximum when `log` is
/// false; log10 scale between the global min and max otherwise), with ticks every
/// 10 frames.
pub fn curves(series: &[(&[f64], Rgb<u8>)], width: u32, height: u32, log: bool) -> RgbImage {
    let mut img = RgbImage::from_pixel(width, height, BG);
    let n = series.iter().map(|(s, _)| s.len()).max().unwrap_or(0);
    if n < 2 {
        return img;
    }
    let tx = |i: usize| i as f32 / (n - 1) as f32 * (width - 1) as f32;
    for i in (0..n).step_by(10) {
        line(
            &mut img,
            (tx(i), height as f32 - 6.0),
            (tx(i), height as f32),
            GRID,
        );
    }
    let vals = series
        .iter()
        .flat_map(|(s, _)| s.iter().copied())
        .filter(|v| v.is_finite() && (!log || *v > 0.0));
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals {
        let v = if log { v.log10() } else { v };
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return img;
    }
    if !log {
        lo = lo.min(0.0);
    }
    let span = (hi - lo).max(1e-12);
    for (s, colour) in series {
        let y = |v: f64| {
            let v = if log { v.max(1e-30).log10() } else { v };
            ((1.0 - (v - lo) / span) * f64::from(height - 10) + 5.0) as f32
        };
        for (i, w) in s.windows(2).enumerate() {
            if w[0].is_finite() && w[1].is_finite() {
                line(&mut img, (tx(i), y(w[0])), (tx(i + 1), y(w[1])), *colour);
            }
        }
    }
    img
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

    #[test]
    fn plot_axes_drop_the_vertical_axis_whichever_it_is() {
        assert_eq!(plot_axes(&orbit(2)), [0, 1]);
        assert_eq!(plot_axes(&orbit(1)), [0, 2]);
        assert_eq!(plot_axes(&orbit(0)), [1, 2]);
        assert_eq!(plot_axes(&[]), [0, 2]);
        assert_eq!(plot_axes(&[[f64::NAN; 3]]), [0, 2]);
    }
}
