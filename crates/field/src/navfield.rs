//! The navigation function as the distillation and the on-policy descents read it: D on its
//! grid, the reachable voxel centres, the distances to the blocked and the free sets, and D′,
//! D extended into the blocked voxels (the target direction there).

use anyhow::{bail, Result};
use geom::voxel::{gradient, Grid};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// How the navigation function is extended into the blocked voxels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Extension {
    /// min over reachable q of D(q) + slope·ℓ (`geom::voxel::extend_outward`): inside a wall
    /// thinner than the detour round it divided by the slope, the low side wins.
    #[default]
    MinCost,
    /// D of the nearest reachable voxel + slope·ℓ (`geom::voxel::extend_from_nearest`): every
    /// face rises into its obstacle, so a thin wall is a ridge.
    NearestFace,
    /// The min-cost values, but inside the blocked voxels the target direction is
    /// `nearest-face`'s with its component along the obstacle's normal (∇ of the distance to the
    /// free set) set to `slope` rising inwards: every face rises into its obstacle and the
    /// sliding along it (D's tangential part at the nearest face) is kept, without the cliff
    /// where two faces' D meet in `nearest-face` (its jump's gradient points through a thin
    /// wall).
    MinCostRising,
}

/// D on its grid (−1 or ∞ where blocked/unreachable) and the reachable voxel centres.
pub struct NavField {
    pub grid: Grid,
    pub d: Vec<f32>,
    pub free: Vec<[f32; 3]>,
    /// Per voxel, the distance (m) to the nearest blocked or unreachable voxel centre: how far
    /// a point is from the inflated hull.
    pub to_blocked: Vec<f32>,
    /// Per voxel, the distance (m) to the nearest reachable voxel centre (0 on them).
    pub to_free: Vec<f32>,
    /// D extended into the blocked voxels, rising at `slope` per metre away from the free set
    /// (`geom::voxel::extend_outward`): the distillation's target direction.
    pub d_ext: Vec<f32>,
    /// With [`Extension::MinCostRising`]: how directions inside the blocked voxels are made.
    pub rising: Option<Rising>,
}

impl NavField {
    /// `marked`: D on the grid, negative where blocked or unreachable; `slope`: how steeply D′
    /// rises into the blocked voxels (see [`DistillConfig::extension_slope`]), `extension` how.
    pub fn new(grid: Grid, marked: &[f32], slope: f32, extension: Extension) -> Result<NavField> {
        if marked.len() != grid.len() {
            bail!("navfn: {} values for a {:?} grid", marked.len(), grid.dims);
        }
        let d: Vec<f32> = marked
            .iter()
            .map(|&v| if v < 0.0 { f32::INFINITY } else { v })
            .collect();
        let free: Vec<[f32; 3]> = (0..grid.len())
            .filter(|&n| d[n].is_finite())
            .map(|n| {
                let [i, j, k] = grid.ijk(n);
                let c = grid.centre(i, j, k);
                [c.x as f32, c.y as f32, c.z as f32]
            })
            .collect();
        if free.is_empty() {
            bail!("navfn has no reachable voxel");
        }
        let blocked: Vec<bool> = d.iter().map(|v| !v.is_finite()).collect();
        let reachable: Vec<bool> = blocked.iter().map(|b| !b).collect();
        let metres = |sq: Vec<f32>| -> Vec<f32> {
            sq.into_iter()
                .map(|v| v.sqrt() * grid.voxel as f32)
                .collect()
        };
        let to_blocked = metres(geom::voxel::squared_edt_3d(&blocked, grid.dims));
        let to_free = metres(geom::voxel::squared_edt_3d(&reachable, grid.dims));
        let d_ext = match extension {
            Extension::MinCost | Extension::MinCostRising => {
                geom::voxel::extend_outward(&d, &grid, slope)
            }
            Extension::NearestFace => geom::voxel::extend_from_nearest(&d, &grid, slope),
        };
        let rising = (extension == Extension::MinCostRising).then(|| Rising {
            d_nearest: geom::voxel::extend_from_nearest(&d, &grid, slope),
            slope,
        });
        Ok(NavField {
            grid,
            d,
            free,
            to_blocked,
            to_free,
            d_ext,
            rising,
        })
    }

    /// The centres of the blocked voxels within `band_m` of the free set.
    pub fn band(&self, band_m: f32) -> Vec<[f32; 3]> {
        self.centres(|n| self.to_free[n] > 0.0 && self.to_free[n] <= band_m)
    }

    /// The centres of the reachable voxels within `band_m` of the inflated hull.
    pub fn near(&self, band_m: f32) -> Vec<[f32; 3]> {
        self.centres(|n| self.d[n].is_finite() && self.to_blocked[n] <= band_m)
    }

    fn centres(&self, keep: impl Fn(usize) -> bool) -> Vec<[f32; 3]> {
        (0..self.grid.len())
            .filter(|&n| keep(n))
            .map(|n| {
                let [i, j, k] = self.grid.ijk(n);
                let c = self.grid.centre(i, j, k);
                [c.x as f32, c.y as f32, c.z as f32]
            })
            .collect()
    }

    /// The distance (m) from `p`'s voxel to the inflated hull (∞ when the grid has no blocked
    /// voxel; None outside the grid).
    pub fn distance_to_blocked(&self, p: &[f32; 3]) -> Option<f32> {
        let [i, j, k] = self
            .grid
            .locate(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))?;
        Some(self.to_blocked[self.grid.idx(i, j, k)])
    }
    /// Whether `p`'s voxel is blocked or unreachable (false outside the grid).
    pub fn is_blocked(&self, p: &[f32; 3]) -> bool {
        self.voxel_of(p).is_some_and(|n| !self.d[n].is_finite())
    }

    /// D′ at `p`'s voxel (None outside the grid).
    pub fn extended_value(&self, p: &[f32; 3]) -> Option<f32> {
        self.voxel_of(p).map(|n| self.d_ext[n])
    }

    fn voxel_of(&self, p: &[f32; 3]) -> Option<usize> {
        let [i, j, k] = self
            .grid
            .locate(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))?;
        Some(self.grid.idx(i, j, k))
    }

    /// ∇D′ / ‖∇D′‖ at p (D′ the extended navigation function), if defined: every interpolation
    /// corner inside the grid and reached, a non-zero gradient.
    pub fn direction(&self, p: &[f32; 3]) -> Option<[f32; 3]> {
        let at = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        let mut g = gradient(&self.d_ext, &self.grid, &at)?;
        if let Some(r) = self.rising.as_ref().filter(|_| self.is_blocked(p)) {
            let tangential = gradient(&r.d_nearest, &self.grid, &at)?;
            let normal = gradient(&self.to_free, &self.grid, &at)?;
            g = rising_inwards(tangential, normal, r.slope as f64)?;
        }
        let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        (n > 1e-9).then(|| [(g[0] / n) as f32, (g[1] / n) as f32, (g[2] / n) as f32])
    }
}

/// Directions inside the blocked voxels for [`Extension::MinCostRising`].
#[derive(Debug, Clone)]
pub struct Rising {
    /// D′ extended from each blocked voxel's nearest reachable one: its tangential part.
    pub d_nearest: Vec<f32>,
    /// The rise along the inward normal (per metre).
    pub slope: f32,
}

/// `g` with its component along the inward normal `normal` (unnormalised) replaced by `slope`;
/// None where the normal vanishes (midway between two faces).
fn rising_inwards(g: [f64; 3], normal: [f64; 3], slope: f64) -> Option<[f64; 3]> {
    let len = (normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2]).sqrt();
    if len < 1e-6 {
        return None;
    }
    let n = normal.map(|v| v / len);
    let along = g[0] * n[0] + g[1] * n[1] + g[2] * n[2];
    Some([0, 1, 2].map(|j| g[j] - along * n[j] + slope * n[j]))
}

/// Navigation fields with known answers, for this crate's tests.
#[cfg(test)]
pub(crate) mod fixtures {
    use super::*;
    use geom::voxel::Grid;

    /// A 20³ grid of 1 cm voxels, blocked for x < 10 (a wall face at x = 9.5 voxels), D = the
    /// distance to the far side.
    pub(crate) fn half_blocked(slope: f32) -> NavField {
        let grid = Grid {
            origin: [0.0; 3],
            voxel: 0.01,
            dims: [20, 20, 20],
        };
        let marked: Vec<f32> = (0..grid.len())
            .map(|n| {
                let [i, _, _] = grid.ijk(n);
                if i < 10 {
                    -1.0
                } else {
                    (19 - i) as f32 * 0.01
                }
            })
            .collect();
        NavField::new(grid, &marked, slope, Extension::MinCost).unwrap()
    }

    /// A 30 × 30 × 4 grid of 1 cm voxels with a wall across rows `wall` (for i < 24) and the
    /// goal voxel behind it at (15, 25, 1): D is the geodesic distance round the wall's end.
    /// Returns the field (slope 2) and the goal voxel's centre.
    pub(crate) fn behind_a_wall(
        wall: std::ops::RangeInclusive<usize>,
        extension: Extension,
    ) -> (NavField, [f64; 3]) {
        let grid = Grid {
            origin: [0.0; 3],
            voxel: 0.01,
            dims: [30, 30, 4],
        };
        let free: Vec<bool> = (0..grid.len())
            .map(|n| {
                let [i, j, _] = grid.ijk(n);
                !(wall.contains(&j) && i < 24)
            })
            .collect();
        let d = geom::voxel::dijkstra(&free, &grid, [15, 25, 1]);
        let marked: Vec<f32> = d
            .iter()
            .map(|v| if v.is_finite() { *v } else { -1.0 })
            .collect();
        let c = grid.centre(15, 25, 1);
        let nav = NavField::new(grid, &marked, 2.0, extension).unwrap();
        (nav, [c.x, c.y, c.z])
    }
}
