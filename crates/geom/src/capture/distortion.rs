//! The OPENCV camera model's lens distortion (COLMAP's and nerfstudio's `OPENCV`: radial k1, k2
//! and tangential p1, p2) and undistortion of an image to the pinhole camera with the same
//! intrinsics. Normalised coordinates are OpenCV's: x = (u − cx) / fx, y = (v − cy) / fy with v
//! going down, and pixel centres at +0.5 as everywhere in this crate.

use crate::io::Image;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpenCv {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
}

/// A pinhole camera's intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl OpenCv {
    /// Where the lens puts a ray whose undistorted normalised coordinates are (x, y).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        (
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// The inverse of [`OpenCv::distort`] by fixed-point iteration (what OpenCV's
    /// `undistortPoints` does); converges for the mild distortion of ordinary lenses.
    pub fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let (dx, dy) = self.distort(x, y);
            let (ex, ey) = (dx - xd, dy - yd);
            x -= ex;
            y -= ey;
            if ex.abs() < 1e-12 && ey.abs() < 1e-12 {
                break;
            }
        }
        (x, y)
    }

    /// Whether distortion is this mild over the image: the undistorted corners map back to
    /// within 0.01 px (else the fixed-point inversion and the image are not to be trusted).
    pub fn invertible_over(&self, k: &Intrinsics, w: usize, h: usize) -> bool {
        [
            (0.0, 0.0),
            (w as f64, 0.0),
            (0.0, h as f64),
            (w as f64, h as f64),
        ]
        .iter()
        .all(|&(u, v)| {
            let (xd, yd) = ((u - k.cx) / k.fx, (v - k.cy) / k.fy);
            let (x, y) = self.undistort(xd, yd);
            let (rx, ry) = self.distort(x, y);
            ((rx - xd) * k.fx).abs() < 0.01 && ((ry - yd) * k.fy).abs() < 0.01
        })
    }
}

/// How an undistorted pixel takes its value from the distorted image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// Bilinear: colour images.
    Bilinear,
    /// The nearest pixel: labels and masks, which must not blend.
    Nearest,
}

/// The pinhole image (same intrinsics and size) a distorted image shows: each output pixel
/// centre is distorted and sampled in `img`; outside it, 0.
pub fn undistort_image(img: &Image, k: &Intrinsics, d: &OpenCv, sampling: Sampling) -> Image {
    resample(img, k, sampling, |x, y| d.distort(x, y))
}

/// The distorted image a lens with `d` would have recorded of the pinhole image `img` (the
/// inverse resampling of [`undistort_image`]): for test captures like a real camera's.
pub fn distort_image(img: &Image, k: &Intrinsics, d: &OpenCv, sampling: Sampling) -> Image {
    resample(img, k, sampling, |x, y| d.undistort(x, y))
}

/// Each output pixel takes the value of `img` at `source(x, y)`, in normalised coordinates.
fn resample(
    img: &Image,
    k: &Intrinsics,
    sampling: Sampling,
    source: impl Fn(f64, f64) -> (f64, f64),
) -> Image {
    let (w, h, c) = (img.w, img.h, img.channels);
    let mut out = vec![0u8; w * h * c];
    for v in 0..h {
        for u in 0..w {
            let x = (u as f64 + 0.5 - k.cx) / k.fx;
            let y = (v as f64 + 0.5 - k.cy) / k.fy;
            let (xs, ys) = source(x, y);
            // Continuous pixel coordinates of the source, centres at integers here.
            let (su, sv) = (xs * k.fx + k.cx - 0.5, ys * k.fy + k.cy - 0.5);
            let px = &mut out[(v * w + u) * c..(v * w + u + 1) * c];
            match sampling {
                Sampling::Nearest => {
                    let (iu, iv) = (su.round(), sv.round());
                    if iu >= 0.0 && iv >= 0.0 && (iu as usize) < w && (iv as usize) < h {
                        let s = (iv as usize * w + iu as usize) * c;
                        px.copy_from_slice(&img.data[s..s + c]);
                    }
                }
                Sampling::Bilinear => {
                    let (u0, v0) = (su.floor(), sv.floor());
                    if u0 < 0.0 || v0 < 0.0 || u0 + 1.0 >= w as f64 || v0 + 1.0 >= h as f64 {
                        continue;
                    }
                    let (fu, fv) = (su - u0, sv - v0);
                    let (u0, v0) = (u0 as usize, v0 as usize);
                    for ch in 0..c {
                        let at = |uu: usize, vv: usize| img.data[(vv * w + uu) * c + ch] as f64;
                        let top = at(u0, v0) * (1.0 - fu) + at(u0 + 1, v0) * fu;
                        let bottom = at(u0, v0 + 1) * (1.0 - fu) + at(u0 + 1, v0 + 1) * fu;
                        px[ch] = (top * (1.0 - fv) + bottom * fv).round().clamp(0.0, 255.0) as u8;
                    }
                }
            }
        }
    }
    Image {
        w,
        h,
        channels: c,
        data: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wide-angle lens's barrel distortion.
    const LENS: OpenCv = OpenCv {
        k1: -0.3,
        k2: 0.08,
        p1: 0.002,
        p2: -0.0015,
    };

    #[test]
    fn undistort_inverts_distort_over_an_ordinary_field_of_view() {
        for i in 0..=20 {
            for j in 0..=20 {
                let (x, y) = (-0.6 + 0.06 * i as f64, -0.45 + 0.045 * j as f64);
                let (xd, yd) = LENS.distort(x, y);
                let (ux, uy) = LENS.undistort(xd, yd);
                assert!(
                    (ux - x).abs() < 1e-10 && (uy - y).abs() < 1e-10,
                    "({x}, {y})"
                );
            }
        }
    }

    #[test]
    fn a_distorted_then_undistorted_label_image_keeps_all_but_its_edge_pixels() {
        let (w, h) = (80, 60);
        let k = Intrinsics {
            fx: 70.0,
            fy: 70.0,
            cx: 40.0,
            cy: 30.0,
        };
        assert!(LENS.invertible_over(&k, w, h));
        // A disc of label 7 near a corner, where distortion moves pixels most.
        let data: Vec<u8> = (0..w * h)
            .map(|i| {
                let (u, v) = ((i % w) as f64 - 66.0, (i / w) as f64 - 12.0);
                if u * u + v * v < 64.0 {
                    7
                } else {
                    0
                }
            })
            .collect();
        let img = Image {
            w,
            h,
            channels: 1,
            data,
        };
        let distorted = distort_image(&img, &k, &LENS, Sampling::Nearest);
        let moved = distorted
            .data
            .iter()
            .zip(&img.data)
            .filter(|(a, b)| a != b)
            .count();
        assert!(moved > 10, "the lens moved only {moved} pixels");
        let back = undistort_image(&distorted, &k, &LENS, Sampling::Nearest);
        let differ = back
            .data
            .iter()
            .zip(&img.data)
            .filter(|(a, b)| a != b)
            .count();
        let disc = img.data.iter().filter(|&&x| x == 7).count();
        // Nearest-pixel resampling twice can flip boundary pixels only.
        assert!(
            differ * 10 < disc,
            "{differ} of a {disc}-pixel disc changed"
        );
    }
}
