//! Triangle meshes: the Wavefront .obj reader and inside/outside by the generalised winding
//! number (parry tests surfaces only).

use anyhow::{anyhow, bail, Result};
use nalgebra::Point3;
use parry3d_f64::shape::{TriMesh, TriMeshFlags};

/// The generalised winding number of a triangle mesh about `p` (its local frame): the sum of
/// the triangles' signed solid angles over 4π (Van Oosterom and Strackee's formula). For a closed
/// mesh it is ±1 inside (the sign is the faces' orientation) and 0 outside; for a mesh with small
/// holes it degrades gracefully, which a ray-parity test does not.
pub fn winding_number(mesh: &TriMesh, p: &Point3<f64>) -> f64 {
    let v = mesh.vertices();
    let mut total = 0.0;
    for t in mesh.indices() {
        let (a, b, c) = (
            v[t[0] as usize] - p,
            v[t[1] as usize] - p,
            v[t[2] as usize] - p,
        );
        let (la, lb, lc) = (a.norm(), b.norm(), c.norm());
        let num = a.dot(&b.cross(&c));
        let den = la * lb * lc + a.dot(&b) * lc + b.dot(&c) * la + c.dot(&a) * lb;
        total += 2.0 * num.atan2(den);
    }
    total / (4.0 * std::f64::consts::PI)
}

/// Whether `p` (the mesh's local frame) is inside a closed mesh, whichever way its faces turn.
pub fn mesh_contains(mesh: &TriMesh, p: &Point3<f64>) -> bool {
    let a = mesh.local_aabb();
    (0..3).all(|k| p[k] >= a.mins[k] && p[k] <= a.maxs[k]) && winding_number(mesh, p).abs() > 0.5
}

/// Parses a Wavefront OBJ (v and f lines; polygons are fanned).
pub fn parse_obj(text: &str, scale: f64, what: &str) -> Result<TriMesh> {
    let mut verts = Vec::new();
    let mut faces = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it
                    .take(3)
                    .map(|s| s.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|e| anyhow!("{what}:{}: bad vertex: {e}", ln + 1))?;
                if c.len() != 3 || c.iter().any(|x| !x.is_finite()) {
                    bail!("{what}:{}: a vertex needs 3 finite coordinates", ln + 1);
                }
                verts.push(Point3::new(c[0] * scale, c[1] * scale, c[2] * scale));
            }
            Some("f") => {
                let idx: Vec<u32> = it
                    .map(|s| s.split('/').next().unwrap_or("").parse::<i64>())
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| anyhow!("{what}:{}: bad face: {e}", ln + 1))?
                    .into_iter()
                    .map(|i| if i < 0 { verts.len() as i64 + i } else { i - 1 })
                    .map(|i| {
                        if i < 0 || i as usize >= verts.len() {
                            u32::MAX
                        } else {
                            i as u32
                        }
                    })
                    .collect();
                if idx.len() < 3 || idx.contains(&u32::MAX) {
                    bail!(
                        "{what}:{}: a face needs 3 or more valid vertex indices",
                        ln + 1
                    );
                }
                for k in 1..idx.len() - 1 {
                    faces.push([idx[0], idx[k], idx[k + 1]]);
                }
            }
            _ => {}
        }
    }
    if faces.is_empty() {
        bail!("{what}: no faces");
    }
    TriMesh::with_flags(
        verts,
        faces,
        // No ORIENTED: inside/outside comes from the winding number, whatever the faces' turn.
        TriMeshFlags::MERGE_DUPLICATE_VERTICES,
    )
    .map_err(|e| anyhow!("{what}: invalid mesh: {e:?}"))
}

/// An axis-aligned box as OBJ text (faces turned outward unless `inward`), centred at `c`, its
/// vertices numbered from `first + 1`: for writing test scenes and meshes (it is how
/// `scenes/meshes/bridge.obj` was made), parsed back by [`parse_obj`].
pub fn box_obj(c: [f64; 3], size: [f64; 3], first: usize, inward: bool) -> String {
    let h = size.map(|s| s / 2.0);
    let mut t = String::new();
    for k in 0..8 {
        let s = |b: usize, i: usize| {
            if k >> b & 1 == 1 {
                c[i] + h[i]
            } else {
                c[i] - h[i]
            }
        };
        t += &format!("v {} {} {}\n", s(0, 0), s(1, 1), s(2, 2));
    }
    // Quads of the unit cube's corners (bit 0 = x, 1 = y, 2 = z), counter-clockwise from outside.
    for f in [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ] {
        let mut f = f.map(|i| i + first + 1);
        if inward {
            f.reverse();
        }
        t += &format!("f {} {} {} {}\n", f[0], f[1], f[2], f[3]);
    }
    t
}
