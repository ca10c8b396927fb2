//! Lens undistortion on load: the radial-tangential (Brown-Conrady, OpenCV's
//! `k1 k2 p1 p2 k3`) model, resampled onto the same pinhole camera, so that the
//! core's distortion-free camera sees straight lines straight.
//!
//! Every output pixel samples the stored image where the lens put it (OpenCV's
//! `initUndistortRectifyMap` with the camera matrix kept): colour bilinearly,
//! depth at the nearest pixel (blending depth across an edge would invent
//! surfaces between the two). Pixels whose source lies outside the image get
//! no depth and black colour.

use qqslam_core::camera::Intrinsics;

/// Radial-tangential distortion coefficients, OpenCV order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Distortion {
    /// Radial, r^2.
    pub k1: f64,
    /// Radial, r^4.
    pub k2: f64,
    /// Tangential.
    pub p1: f64,
    /// Tangential.
    pub p2: f64,
    /// Radial, r^6.
    pub k3: f64,
}

impl Distortion {
    /// Where the lens puts the normalised ray `(x, y)` (`z = 1`).
    #[must_use]
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xy = 2.0 * x * y;
        (
            x * radial + self.p1 * xy + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + self.p2 * xy,
        )
    }
}

/// The sampling map of one camera: per output pixel, the source pixel.
#[derive(Clone, Debug)]
pub struct Undistorter {
    width: usize,
    height: usize,
    /// Source `(u, v)` per output pixel, row-major.
    source: Vec<(f32, f32)>,
}

impl Undistorter {
    /// The map for images of camera `k` whose lens has distortion `d`.
    #[must_use]
    pub fn new(k: &Intrinsics, d: &Distortion) -> Self {
        let (w, h) = (k.width as usize, k.height as usize);
        let (fx, fy, cx, cy) = (
            f64::from(k.fx),
            f64::from(k.fy),
            f64::from(k.cx),
            f64::from(k.cy),
        );
        let mut source = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                let (xd, yd) = d.distort((u as f64 - cx) / fx, (v as f64 - cy) / fy);
                source.push(((fx * xd + cx) as f32, (fy * yd + cy) as f32));
            }
        }
        Self {
            width: w,
            height: h,
            source,
        }
    }

    /// The map that resamples an image of camera `source` (the same centre and
    /// orientation, another pinhole) into the pixel grid of camera `out`: how a
    /// colour image is brought onto an unregistered depth image when the two
    /// sensors' offset is not known (the baseline is left out).
    #[must_use]
    pub fn reprojection(out: &Intrinsics, source: &Intrinsics) -> Self {
        let (w, h) = (out.width as usize, out.height as usize);
        let mut map = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                let x = (u as f64 - f64::from(out.cx)) / f64::from(out.fx);
                let y = (v as f64 - f64::from(out.cy)) / f64::from(out.fy);
                map.push((
                    (f64::from(source.fx) * x + f64::from(source.cx)) as f32,
                    (f64::from(source.fy) * y + f64::from(source.cy)) as f32,
                ));
            }
        }
        Self {
            width: w,
            height: h,
            source: map,
        }
    }

    /// Source pixel of output pixel `(u, v)`.
    #[must_use]
    pub fn source(&self, u: usize, v: usize) -> Option<(f32, f32)> {
        (u < self.width)
            .then(|| self.source.get(v * self.width + u).copied())
            .flatten()
    }

    /// Undistorted colour (RGB8, the map's size), bilinear.
    #[must_use]
    pub fn rgb(&self, rgb: &[u8]) -> Vec<u8> {
        let (w, h) = (self.width, self.height);
        let mut out = vec![0u8; 3 * w * h];
        if rgb.len() != 3 * w * h {
            return out;
        }
        for (px, &(su, sv)) in out.chunks_exact_mut(3).zip(&self.source) {
            // Inside [0, w-1] x [0, h-1], so all four neighbours exist.
            if !(su >= 0.0 && sv >= 0.0 && su <= (w - 1) as f32 && sv <= (h - 1) as f32) {
                continue;
            }
            let (u0, v0) = (su.floor() as usize, sv.floor() as usize);
            let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
            let (a, b) = (su - u0 as f32, sv - v0 as f32);
            for (c, out) in px.iter_mut().enumerate() {
                let at = |u: usize, v: usize| f32::from(rgb[3 * (v * w + u) + c]);
                let top = at(u0, v0) * (1.0 - a) + at(u1, v0) * a;
                let bottom = at(u0, v1) * (1.0 - a) + at(u1, v1) * a;
                *out = (top * (1.0 - b) + bottom * b).round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    /// Undistorted depth (metres, the map's size), nearest pixel; 0 is no depth.
    #[must_use]
    pub fn depth(&self, depth: &[f32]) -> Vec<f32> {
        let (w, h) = (self.width, self.height);
        let mut out = vec![0.0f32; w * h];
        if depth.len() != w * h {
            return out;
        }
        for (d, &(su, sv)) in out.iter_mut().zip(&self.source) {
            let (u, v) = (su.round(), sv.round());
            if u >= 0.0 && v >= 0.0 && u < w as f32 && v < h as f32 {
                *d = depth[v as usize * w + u as usize];
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Intrinsics {
        Intrinsics::new(517.3, 516.5, 318.6, 255.3, 640, 480).unwrap()
    }

    /// The map against OpenCV's `initUndistortRectifyMap` for both TUM lenses
    /// (fixtures/undistort/opencv-maps.txt, written by make_reference.py there).
    #[test]
    fn map_matches_opencv_for_the_tum_lenses() {
        use crate::dataset::tum::{FREIBURG, FREIBURG_DISTORTION};
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fixtures/undistort/opencv-maps.txt");
        let text = std::fs::read_to_string(&path).unwrap();
        let maps: Vec<Undistorter> = (0..2)
            .map(|i| {
                let (fx, fy, cx, cy) = FREIBURG[i];
                let k = Intrinsics::new(fx as f32, fy as f32, cx as f32, cy as f32, 640, 480);
                Undistorter::new(&k.unwrap(), &FREIBURG_DISTORTION[i].unwrap())
            })
            .collect();
        let mut checked = 0;
        let mut worst = 0.0f32;
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let f: Vec<&str> = line.split_whitespace().collect();
            let map = &maps[if f[0] == "fr1" { 0 } else { 1 }];
            let (u, v): (usize, usize) = (f[1].parse().unwrap(), f[2].parse().unwrap());
            let want: (f32, f32) = (f[3].parse().unwrap(), f[4].parse().unwrap());
            let got = map.source(u, v).unwrap();
            worst = worst
                .max((got.0 - want.0).abs())
                .max((got.1 - want.1).abs());
            checked += 1;
        }
        assert_eq!(checked, 442);
        // OpenCV computes in double and stores f32, as here.
        assert!(worst < 2e-3, "largest difference from OpenCV: {worst} px");
    }

    /// A colour camera of wider view (fx 525) resampled into a depth camera of
    /// fx 585 (7-Scenes' Kinect): every output pixel shows the scene along its
    /// own ray. The colour image is rendered as a smooth function of the ray
    /// (the normalised image coordinates), so the check needs no second tool.
    #[test]
    fn reprojection_shows_each_depth_pixel_its_own_ray() {
        let depth_k = Intrinsics::new(585.0, 585.0, 320.0, 240.0, 640, 480).unwrap();
        let color_k = Intrinsics::new(525.0, 530.0, 316.0, 243.0, 640, 480).unwrap();
        let shade = |x: f64, y: f64| [(128.0 + 200.0 * x), (128.0 + 200.0 * y), 90.0];
        let mut rgb = vec![0u8; 640 * 480 * 3];
        for v in 0..480 {
            for u in 0..640 {
                let x = (u as f64 - 316.0) / 525.0;
                let y = (v as f64 - 243.0) / 530.0;
                for (c, s) in shade(x, y).iter().enumerate() {
                    rgb[3 * (v * 640 + u) + c] = s.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        let map = Undistorter::reprojection(&depth_k, &color_k);
        let out = map.rgb(&rgb);
        let mut worst = 0.0f64;
        for v in (0..480).step_by(7) {
            for u in (0..640).step_by(5) {
                let want = shade((u as f64 - 320.0) / 585.0, (v as f64 - 240.0) / 585.0);
                for c in 0..3 {
                    let got = f64::from(out[3 * (v * 640 + u) + c]);
                    worst = worst.max((got - want[c].clamp(0.0, 255.0)).abs());
                }
            }
        }
        // Rounding to u8 twice and the bilinear blend of a linear ramp.
        assert!(worst <= 1.0, "largest colour error {worst}");
        // The same camera is the identity.
        assert_eq!(Undistorter::reprojection(&color_k, &color_k).rgb(&rgb), rgb);
    }

    #[test]
    fn no_distortion_is_the_identity() {
        let zero = Distortion {
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
            k3: 0.0,
        };
        let u = Undistorter::new(&camera(), &zero);
        let rgb: Vec<u8> = (0..640 * 480 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let depth: Vec<f32> = (0..640 * 480)
            .map(|i| 0.5 + (i % 97) as f32 * 0.01)
            .collect();
        assert_eq!(u.rgb(&rgb), rgb);
        assert_eq!(u.depth(&depth), depth);
    }

    #[test]
    fn a_constant_image_stays_constant_inside_and_black_outside() {
        let d = Distortion {
            k1: 0.2624,
            k2: -0.9531,
            p1: -0.0054,
            p2: 0.0026,
            k3: 1.1633,
        };
        let u = Undistorter::new(&camera(), &d);
        let out = u.rgb(&vec![200u8; 640 * 480 * 3]);
        let centre = 3 * (240 * 640 + 320);
        assert_eq!(&out[centre..centre + 3], &[200, 200, 200]);
        // fr1's barrel distortion: the corner's source lies outside the image.
        assert_eq!(u.source(0, 0).map(|(x, _)| x < 0.0), Some(true));
        assert_eq!(&out[..3], &[0, 0, 0]);
        let depth = u.depth(&vec![1.5f32; 640 * 480]);
        assert_eq!((depth[240 * 640 + 320], depth[0]), (1.5, 0.0));
        // A wrong-sized input gives an empty image rather than a panic.
        assert!(u.rgb(&[1, 2, 3]).iter().all(|&c| c == 0));
    }
}
