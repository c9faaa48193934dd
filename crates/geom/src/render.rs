//! A ray-casting renderer: per pixel, the nearest hit among the table and the objects (parry3d
//! ray casts against the exact shapes), Lambertian shading under one directional light plus
//! ambient, per-object colour modulated by a procedural 2 cm checker in the object's own frame
//! (so photometric supervision has texture to lock onto). Also the instance buffer:
//! 0 = no object (background or table), k + 1 = object k.

use nalgebra::{Point3, Vector3};
use parry3d_f64::query::Ray;
use rayon::prelude::*;

use crate::camera::Camera;
use crate::scene::{Body, Scene};

pub struct View {
    pub rgb: Vec<u8>,
    pub instance: Vec<u8>,
}

fn checker(local: &Point3<f64>, cell: f64) -> f64 {
    let s = (local.x / cell).floor() + (local.y / cell).floor() + (local.z / cell).floor();
    if (s as i64).rem_euclid(2) == 0 {
        1.0
    } else {
        0.72
    }
}

fn to_u8(c: f64) -> u8 {
    // Linear to sRGB-ish gamma, then quantise.
    (c.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0 + 0.5) as u8
}

/// Nearest hit along a ray: (body index, distance, normal); the table is index `bodies.len()`.
pub fn cast(
    bodies: &[Body],
    table: &Body,
    origin: Point3<f64>,
    dir: Vector3<f64>,
    max: f64,
) -> Option<(usize, f64, Vector3<f64>)> {
    let ray = Ray::new(origin, dir);
    let mut best: Option<(usize, f64, Vector3<f64>)> = None;
    for (i, b) in bodies.iter().chain(std::iter::once(table)).enumerate() {
        let limit = best.as_ref().map(|x| x.1).unwrap_or(max);
        if let Some(hit) = b
            .shape
            .cast_ray_and_get_normal(&b.shape_pose, &ray, limit, true)
        {
            if hit.time_of_impact < limit {
                best = Some((i, hit.time_of_impact, hit.normal));
            }
        }
    }
    best
}

pub fn render_view(scene: &Scene, bodies: &[Body], table: &Body, cam: &Camera) -> View {
    let light = Vector3::new(0.35, 0.25, 1.0).normalize();
    let (w, h) = (cam.w, cam.h);
    let rows: Vec<(Vec<u8>, Vec<u8>)> = (0..h)
        .into_par_iter()
        .map(|v| {
            let mut rgb = Vec::with_capacity(w * 3);
            let mut inst = Vec::with_capacity(w);
            for u in 0..w {
                let (o, d) = cam.ray(u, v);
                let (colour, id) = match cast(bodies, table, o, d, 100.0) {
                    Some((i, t, n)) => {
                        let p = o + d * t;
                        let n = if n.dot(&d) > 0.0 { -n } else { n };
                        let shade = 0.35 + 0.65 * n.dot(&light).max(0.0);
                        if i == bodies.len() {
                            let c = scene.table.colour;
                            let tex = checker(&Point3::new(p.x, p.y, 0.0), 0.05);
                            (
                                [c[0] * shade * tex, c[1] * shade * tex, c[2] * shade * tex],
                                0u8,
                            )
                        } else {
                            let local = bodies[i].pose.inverse_transform_point(&p);
                            let c = scene.objects[i].colour;
                            let tex = checker(&local, 0.02);
                            (
                                [c[0] * shade * tex, c[1] * shade * tex, c[2] * shade * tex],
                                (i + 1) as u8,
                            )
                        }
                    }
                    None => {
                        let t = 0.5 * (d.z + 1.0);
                        ([0.55 + 0.2 * t, 0.62 + 0.2 * t, 0.75 + 0.2 * t], 0u8)
                    }
                };
                rgb.extend(colour.iter().map(|c| to_u8(*c)));
                inst.push(id);
            }
            (rgb, inst)
        })
        .collect();
    let mut out = View {
        rgb: Vec::with_capacity(w * h * 3),
        instance: Vec::with_capacity(w * h),
    };
    for (r, i) in rows {
        out.rgb.extend(r);
        out.instance.extend(i);
    }
    out
}
