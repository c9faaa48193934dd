//! The signed distance to a voxel set, as a queryable field: values and gradients anywhere,
//! inside the grid by trilinear interpolation, outside it by a lower bound. The whole-arm
//! planner keeps the arm's body points off the visual hull with it.

use nalgebra::{Point3, Vector3};

use super::{squared_edt_3d, Grid};

/// Signed distance (m) to the blocked voxels: from each free voxel centre to the nearest
/// blocked centre less half a voxel (the blocked voxel's face), negative inside likewise.
pub fn signed_distance(blocked: &[bool], grid: &Grid) -> Vec<f32> {
    let out = squared_edt_3d(blocked, grid.dims);
    let free: Vec<bool> = blocked.iter().map(|b| !b).collect();
    let inside = squared_edt_3d(&free, grid.dims);
    let h = grid.voxel as f32;
    (0..grid.len())
        .map(|n| {
            if blocked[n] {
                -(inside[n].sqrt() * h - 0.5 * h)
            } else {
                out[n].sqrt() * h - 0.5 * h
            }
        })
        .collect()
}

/// [`signed_distance`] of a voxel set, with its grid.
#[derive(Debug, Clone)]
pub struct DistanceField {
    grid: Grid,
    sdf: Vec<f32>,
    /// Whether any voxel is blocked (none: every distance is +∞).
    any: bool,
}

impl DistanceField {
    pub fn new(blocked: &[bool], grid: &Grid) -> DistanceField {
        assert_eq!(blocked.len(), grid.len(), "one flag per voxel");
        DistanceField {
            grid: grid.clone(),
            sdf: signed_distance(blocked, grid),
            any: blocked.iter().any(|b| *b),
        }
    }

    /// The signed distance at `p` and its gradient. Inside the grid's box of voxel centres:
    /// trilinear in the voxel values, with the gradient of that interpolant. Outside it, with
    /// `c` the nearest point of the box: every blocked voxel `o` lies in the box, so
    /// (p − c)·(o − c) ≤ 0 and |p − o|² ≥ |p − c|² + |c − o|²; hence √(|p − c|² + d(c)²)
    /// bounds the distance from below (for d(c) ≤ 0, |p − c| + d(c) does).
    pub fn at(&self, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        if !self.any {
            return (f64::INFINITY, Vector3::zeros());
        }
        let g = &self.grid;
        let mut c = *p;
        let mut clamped = [false; 3];
        for a in 0..3 {
            let lo = g.origin[a];
            let hi = g.origin[a] + g.voxel * (g.dims[a] - 1) as f64;
            if c[a] < lo || c[a] > hi {
                c[a] = c[a].clamp(lo, hi);
                clamped[a] = true;
            }
        }
        let (d, grad) = self.trilinear(&c);
        let off = p - c;
        if off.norm_squared() == 0.0 {
            return (d, grad);
        }
        let mut tangential = grad;
        for a in 0..3 {
            if clamped[a] {
                tangential[a] = 0.0;
            }
        }
        if d <= 0.0 {
            return (off.norm() + d, off / off.norm() + tangential);
        }
        let v = (off.norm_squared() + d * d).sqrt();
        (v, (off + tangential * d) / v)
    }

    /// Trilinear value and its exact gradient at a point of the box of voxel centres.
    fn trilinear(&self, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        let g = &self.grid;
        let mut base = [0usize; 3];
        let mut t = [0f64; 3];
        for a in 0..3 {
            if g.dims[a] == 1 {
                continue;
            }
            let f = ((p[a] - g.origin[a]) / g.voxel).clamp(0.0, (g.dims[a] - 1) as f64);
            let b = (f.floor() as usize).min(g.dims[a] - 2);
            base[a] = b;
            t[a] = f - b as f64;
        }
        let mut value = 0.0;
        let mut grad = Vector3::zeros();
        for corner in 0..8 {
            let o = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
            let mut ix = [0usize; 3];
            let mut w = [0f64; 3];
            let mut dw = [0f64; 3];
            for a in 0..3 {
                ix[a] = (base[a] + o[a]).min(g.dims[a] - 1);
                (w[a], dw[a]) = if o[a] == 1 {
                    (t[a], 1.0)
                } else {
                    (1.0 - t[a], -1.0)
                };
                if g.dims[a] == 1 {
                    (w[a], dw[a]) = (if o[a] == 0 { 1.0 } else { 0.0 }, 0.0);
                }
            }
            let v = self.sdf[g.idx(ix[0], ix[1], ix[2])] as f64;
            value += w[0] * w[1] * w[2] * v;
            grad.x += dw[0] * w[1] * w[2] * v;
            grad.y += w[0] * dw[1] * w[2] * v;
            grad.z += w[0] * w[1] * dw[2] * v;
        }
        (value, grad / g.voxel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn box_grid() -> (Grid, Vec<bool>) {
        let grid = Grid {
            origin: [0.005, 0.005, 0.005],
            voxel: 0.01,
            dims: [40, 30, 20],
        };
        // Blocked: the cube of voxel centres in [0.15, 0.25]³ (i, j, k in 15..25).
        let blocked = (0..grid.len())
            .map(|n| {
                let [i, j, k] = grid.ijk(n);
                (15..25).contains(&i) && (10..20).contains(&j) && (5..15).contains(&k)
            })
            .collect();
        (grid, blocked)
    }

    #[test]
    fn the_gradient_is_the_finite_difference_of_the_value_inside_and_outside_the_grid() {
        let (grid, blocked) = box_grid();
        let f = DistanceField::new(&blocked, &grid);
        let points = [
            Point3::new(0.083, 0.121, 0.077),
            Point3::new(0.31, 0.07, 0.18),
            Point3::new(0.21, 0.16, 0.41),  // above the grid
            Point3::new(-0.2, 0.12, 0.1),   // beside it
            Point3::new(0.6, -0.3, 0.5),    // beyond a corner
            Point3::new(0.202, 0.153, 0.1), // inside the box
        ];
        for p in points {
            let (_, g) = f.at(&p);
            let h = 1e-6;
            for a in 0..3 {
                let (mut pp, mut pm) = (p, p);
                pp[a] += h;
                pm[a] -= h;
                let fd = (f.at(&pp).0 - f.at(&pm).0) / (2.0 * h);
                assert!(
                    (fd - g[a]).abs() < 1e-5,
                    "at {p}, axis {a}: {fd} vs {}",
                    g[a]
                );
            }
        }
    }

    #[test]
    fn outside_the_grid_the_value_never_exceeds_the_true_distance_to_the_blocked_voxels() {
        let (grid, blocked) = box_grid();
        let f = DistanceField::new(&blocked, &grid);
        // The blocked voxels' faces span [0.15, 0.25] × [0.10, 0.20] × [0.05, 0.15].
        let truth = |p: &Point3<f64>| {
            let lo = [0.15, 0.10, 0.05];
            let hi = [0.25, 0.20, 0.15];
            (0..3)
                .map(|a| (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let mut s = 7u64;
        for _ in 0..2000 {
            let mut r = || {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64
            };
            let p = Point3::new(r() * 1.4 - 0.5, r() * 1.2 - 0.45, r() * 0.9 - 0.2);
            let (d, _) = f.at(&p);
            // A voxel's worth of interpolation slack, no more.
            assert!(d <= truth(&p) + 0.011, "at {p}: {d} > {}", truth(&p));
            if truth(&p) > 0.02 {
                assert!(d > 0.0, "at {p}: {d}");
            }
        }
    }

    #[test]
    fn an_empty_set_is_infinitely_far() {
        let (grid, _) = box_grid();
        let f = DistanceField::new(&vec![false; grid.len()], &grid);
        assert_eq!(f.at(&Point3::new(0.1, 0.1, 0.1)).0, f64::INFINITY);
    }
}
