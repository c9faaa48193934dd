//! Voxel grids: silhouette carving (the visual hull), the exact 3D distance transform for
//! inflation, the geodesic distance D (Dijkstra on the 26-neighbourhood, or fast marching), and
//! trilinear queries of D and its central-difference gradient, how a path runs on D, and the
//! signed distance to a voxel set as a field — one file each.
//!
//! Layout: index (i, j, k) along (x, y, z) is `(i * ny + j) * nz + k`; voxel centres at
//! `origin + voxel * (i, j, k)`.

mod along;
mod carve;
mod distance;
mod edt3d;
mod geodesic;
mod interp;

pub use along::{path_on_d, PathOnD};
pub use carve::{boundary_voxels, carve, carve_with_occluder, Outside};
pub use distance::{signed_distance, DistanceField};
pub use edt3d::squared_edt_3d;
pub use geodesic::{
    dijkstra, dijkstra_with_cost, extend_from_nearest, extend_outward, fast_marching,
};
pub use interp::{gradient, trilinear};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Grid {
    /// Centre of voxel (0, 0, 0), m.
    pub origin: [f64; 3],
    pub voxel: f64,
    pub dims: [usize; 3],
}

impl Grid {
    /// A grid of `voxel`-sized cells over the scene's table top, from z = 0 up to `z_max`.
    pub fn over_table(table: &crate::scene::Table, voxel: f64, z_max: f64) -> Grid {
        let n = |len: f64| ((len / voxel).floor() as usize).max(1);
        Grid {
            origin: [
                table.center[0] - table.size[0] / 2.0 + voxel / 2.0,
                table.center[1] - table.size[1] / 2.0 + voxel / 2.0,
                voxel / 2.0,
            ],
            voxel,
            dims: [n(table.size[0]), n(table.size[1]), n(z_max)],
        }
    }
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.dims[1] + j) * self.dims[2] + k
    }
    pub fn ijk(&self, n: usize) -> [usize; 3] {
        let k = n % self.dims[2];
        let j = (n / self.dims[2]) % self.dims[1];
        [n / (self.dims[1] * self.dims[2]), j, k]
    }
    pub fn centre(&self, i: usize, j: usize, k: usize) -> Point3<f64> {
        Point3::new(
            self.origin[0] + self.voxel * i as f64,
            self.origin[1] + self.voxel * j as f64,
            self.origin[2] + self.voxel * k as f64,
        )
    }
    /// The voxel containing `p`, if inside the grid.
    pub fn locate(&self, p: &Point3<f64>) -> Option<[usize; 3]> {
        let mut out = [0usize; 3];
        for a in 0..3 {
            let f = ((p[a] - self.origin[a]) / self.voxel).round();
            if !(f >= 0.0 && f < self.dims[a] as f64) {
                return None;
            }
            out[a] = f as usize;
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests;
