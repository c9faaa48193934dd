//! Pinhole cameras in the nerfstudio / instant-ngp convention: camera-to-world 4×4, OpenGL
//! camera axes (−Z looks forward, +Y up, +X right), intrinsics `fl_x fl_y cx cy w h`, pixel
//! (u, v) with v going down and pixel centres at +0.5. `transforms.json` read and write.

use anyhow::{bail, Context, Result};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::Value;

#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Camera-to-world, OpenGL axes.
    pub c2w: Isometry3<f64>,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub w: usize,
    pub h: usize,
}

impl Camera {
    /// A camera at `eye` looking at `target` with world z up.
    pub fn look_at(
        eye: Point3<f64>,
        target: Point3<f64>,
        w: usize,
        h: usize,
        fov_y_deg: f64,
    ) -> Result<Camera> {
        let back = (eye - target).normalize();
        if !back.iter().all(|v| v.is_finite()) {
            bail!("camera at {eye} looks at itself");
        }
        let mut right = Vector3::z().cross(&back);
        if right.norm() < 1e-9 {
            right = Vector3::x(); // looking straight down
        }
        let right = right.normalize();
        let up = back.cross(&right);
        let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, up, back]));
        let f = (h as f64 / 2.0) / (fov_y_deg.to_radians() / 2.0).tan();
        Ok(Camera {
            c2w: Isometry3::from_parts(
                Translation3::from(eye.coords),
                UnitQuaternion::from_rotation_matrix(&rot),
            ),
            fx: f,
            fy: f,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            w,
            h,
        })
    }

    pub fn position(&self) -> Point3<f64> {
        Point3::from(self.c2w.translation.vector)
    }

    /// World-space ray (origin, unit direction) through the centre of pixel (u, v).
    pub fn ray(&self, u: usize, v: usize) -> (Point3<f64>, Vector3<f64>) {
        let d_cam = Vector3::new(
            (u as f64 + 0.5 - self.cx) / self.fx,
            -((v as f64 + 0.5 - self.cy) / self.fy),
            -1.0,
        );
        (self.position(), (self.c2w.rotation * d_cam).normalize())
    }

    /// Pixel coordinates (continuous; pixel centres at +0.5) and depth in front of the camera,
    /// or `None` when the point is behind it.
    pub fn project(&self, p: &Point3<f64>) -> Option<(f64, f64, f64)> {
        let pc = self.c2w.inverse_transform_point(p);
        let z = -pc.z;
        if z <= 1e-9 {
            return None;
        }
        Some((
            self.cx + self.fx * pc.x / z,
            self.cy - self.fy * pc.y / z,
            z,
        ))
    }

    /// Row-major index of the pixel containing `p`'s projection and its depth, when `p` is in
    /// front of the camera and inside the image.
    pub fn pixel(&self, p: &Point3<f64>) -> Option<(usize, f64)> {
        match self.project(p) {
            Some((u, v, z)) if u >= 0.0 && v >= 0.0 && u < self.w as f64 && v < self.h as f64 => {
                Some((v as usize * self.w + u as usize, z))
            }
            _ => None,
        }
    }

    pub fn sees(&self, p: &Point3<f64>) -> bool {
        matches!(self.project(p), Some((u, v, _)) if u >= 0.0 && v >= 0.0 && u < self.w as f64 && v < self.h as f64)
    }
}

/// One frame of `transforms.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Frame {
    pub file_path: String,
    pub transform_matrix: [[f64; 4]; 4],
}

pub fn c2w_matrix(c: &Camera) -> [[f64; 4]; 4] {
    let m = c.c2w.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|col| m[(r, col)]))
}

/// Writes nerfstudio `transforms.json` (shared intrinsics at top level).
pub fn transforms_json(cams: &[Camera], file_paths: &[String], near: f64, far: f64) -> Value {
    let c0 = &cams[0];
    let frames: Vec<Value> = cams
        .iter()
        .zip(file_paths)
        .map(|(c, p)| serde_json::json!({"file_path": p, "transform_matrix": c2w_matrix(c)}))
        .collect();
    serde_json::json!({
        "camera_model": "OPENCV",
        "fl_x": c0.fx, "fl_y": c0.fy, "cx": c0.cx, "cy": c0.cy, "w": c0.w, "h": c0.h,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "near": near, "far": far,
        "frames": frames,
    })
}

/// Parsed `transforms.json`: cameras, file paths (as written), near/far if given.
#[derive(Debug)]
pub struct Transforms {
    pub cameras: Vec<Camera>,
    pub file_paths: Vec<String>,
    pub near_far: Option<(f64, f64)>,
}

fn num(v: &Value, frame: &Value, key: &str, ctx: &str) -> Result<f64> {
    let x = frame
        .get(key)
        .or_else(|| v.get(key))
        .with_context(|| format!("{ctx}: missing `{key}` (top level or per frame)"))?;
    let x = x
        .as_f64()
        .with_context(|| format!("{ctx}: `{key}` is not a number"))?;
    if !x.is_finite() {
        bail!("{ctx}: `{key}` is not finite");
    }
    Ok(x)
}

/// Reads `transforms.json`: intrinsics at top level or per frame; `fl_y` defaults to `fl_x`,
/// `cx`/`cy` to the image centre; rotations must be orthonormal.
pub fn parse_transforms(text: &str, what: &str) -> Result<Transforms> {
    let v: Value = serde_json::from_str(text).with_context(|| format!("{what}: not JSON"))?;
    let frames = v
        .get("frames")
        .and_then(Value::as_array)
        .with_context(|| format!("{what}: missing `frames` array"))?;
    if frames.is_empty() {
        bail!("{what}: `frames` is empty");
    }
    let mut cameras = Vec::new();
    let mut file_paths = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let ctx = format!("{what}: frames[{i}]");
        let w = num(&v, f, "w", &ctx)?;
        let h = num(&v, f, "h", &ctx)?;
        if !(1.0..=16384.0).contains(&w)
            || !(1.0..=16384.0).contains(&h)
            || w.fract() != 0.0
            || h.fract() != 0.0
        {
            bail!("{ctx}: image size {w}x{h} is not a positive whole number of pixels");
        }
        let fx = num(&v, f, "fl_x", &ctx)?;
        let fy = num(&v, f, "fl_y", &ctx).unwrap_or(fx);
        if fx <= 0.0 || fy <= 0.0 {
            bail!("{ctx}: focal length must be positive (fl_x {fx}, fl_y {fy})");
        }
        let cx = num(&v, f, "cx", &ctx).unwrap_or(w / 2.0);
        let cy = num(&v, f, "cy", &ctx).unwrap_or(h / 2.0);
        let path = f
            .get("file_path")
            .and_then(Value::as_str)
            .with_context(|| format!("{ctx}: missing `file_path`"))?;
        let m = f
            .get("transform_matrix")
            .with_context(|| format!("{ctx}: missing `transform_matrix`"))?;
        let m: [[f64; 4]; 4] = serde_json::from_value(m.clone())
            .with_context(|| format!("{ctx}: `transform_matrix` must be 4x4 numbers"))?;
        if m.iter().flatten().any(|x| !x.is_finite()) {
            bail!("{ctx}: `transform_matrix` has a non-finite entry");
        }
        let r = Matrix3::from_fn(|a, b| m[a][b]);
        if (r.transpose() * r - Matrix3::identity()).abs().max() > 1e-4
            || (r.determinant() - 1.0).abs() > 1e-4
        {
            bail!("{ctx}: `transform_matrix` rotation is not orthonormal (degenerate camera)");
        }
        let rot = Rotation3::from_matrix_unchecked(r);
        cameras.push(Camera {
            c2w: Isometry3::from_parts(
                Translation3::new(m[0][3], m[1][3], m[2][3]),
                UnitQuaternion::from_rotation_matrix(&rot),
            ),
            fx,
            fy,
            cx,
            cy,
            w: w as usize,
            h: h as usize,
        });
        file_paths.push(path.to_string());
    }
    let near_far = match (
        v.get("near").and_then(Value::as_f64),
        v.get("far").and_then(Value::as_f64),
    ) {
        (Some(n), Some(f)) if n.is_finite() && f.is_finite() && 0.0 <= n && n < f => Some((n, f)),
        (None, None) => None,
        _ => bail!("{what}: `near`/`far` must be finite with 0 <= near < far"),
    };
    Ok(Transforms {
        cameras,
        file_paths,
        near_far,
    })
}

/// Resolves a frame's `file_path` (with or without its extension: PNG or JPEG) against a set of
/// known files.
pub fn resolve_frame_path<'a>(
    path: &str,
    known: impl Iterator<Item = &'a str> + Clone,
) -> Option<&'a str> {
    let p = path.trim_start_matches("./");
    const EXTENSIONS: [&str; 6] = [".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG"];
    known.clone().find(|k| *k == p).or_else(|| {
        known
            .clone()
            .find(|k| EXTENSIONS.iter().any(|e| k.strip_suffix(e) == Some(p)))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_inverts_the_pixel_ray() {
        let c = Camera::look_at(
            Point3::new(1.0, -0.5, 0.8),
            Point3::new(0.1, 0.2, 0.0),
            64,
            48,
            55.0,
        )
        .unwrap();
        for (u, v) in [(0, 0), (63, 47), (20, 30)] {
            let (o, d) = c.ray(u, v);
            let p = o + d * 0.7;
            let (pu, pv, z) = c.project(&p).unwrap();
            assert!((pu - (u as f64 + 0.5)).abs() < 1e-9 && (pv - (v as f64 + 0.5)).abs() < 1e-9);
            assert!(z > 0.0);
        }
        // The target is at the image centre.
        let (u, v, _) = c.project(&Point3::new(0.1, 0.2, 0.0)).unwrap();
        assert!((u - 32.0).abs() < 1e-9 && (v - 24.0).abs() < 1e-9);
    }

    #[test]
    fn transforms_json_round_trips() {
        let c =
            Camera::look_at(Point3::new(1.0, 0.0, 1.0), Point3::origin(), 32, 32, 60.0).unwrap();
        let j = transforms_json(
            std::slice::from_ref(&c),
            &["images/000.png".into()],
            0.1,
            3.0,
        );
        let t = parse_transforms(&j.to_string(), "t.json").unwrap();
        assert!((t.cameras[0].c2w.translation.vector - c.c2w.translation.vector).norm() < 1e-12);
        assert!(t.cameras[0].c2w.rotation.angle_to(&c.c2w.rotation) < 1e-9);
        assert_eq!(t.near_far, Some((0.1, 3.0)));
        let bad = j.to_string().replace("\"fl_x\"", "\"fl_q\"");
        assert!(parse_transforms(&bad, "t.json")
            .unwrap_err()
            .to_string()
            .contains("fl_x"));
        assert_eq!(
            resolve_frame_path("images/000", ["images/000.png"].into_iter()),
            Some("images/000.png")
        );
    }
}
