//! How a path runs on a navigation function: how much of it lies in the blocked voxels and how
//! much D it climbs. A descent that follows D exactly enters no blocked voxel and never climbs;
//! what a distilled field's path does instead tells its fit's errors apart from the geometry's.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::{trilinear, Grid};

/// A path measured against D.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathOnD {
    /// Samples taken (every half voxel of arc length, both ends included) inside the grid.
    pub samples: usize,
    /// Share of those samples in a blocked or unreachable voxel (the inflated hull, the floor).
    pub blocked_share: f64,
    /// Σ max(0, D(next) − D(this)) over consecutive samples both reachable (m of D): 0 for a
    /// path that only descends D.
    pub ascent: f64,
    /// D at the first and last reachable sample (None when no sample is reachable).
    pub d_first: Option<f64>,
    pub d_last: Option<f64>,
}

/// `d`: D on `grid`, negative (or non-finite) where blocked or unreachable. D between voxel
/// centres is trilinear where all eight corners are reachable, else the voxel's own value.
pub fn path_on_d(d: &[f32], grid: &Grid, path: &[Point3<f64>]) -> PathOnD {
    let finite: Vec<f32> = d
        .iter()
        .map(|&v| if v >= 0.0 { v } else { f32::INFINITY })
        .collect();
    let value = |p: &Point3<f64>| -> Option<Option<f64>> {
        let [i, j, k] = grid.locate(p)?;
        let own = finite[grid.idx(i, j, k)];
        Some(
            own.is_finite()
                .then(|| trilinear(&finite, grid, p).unwrap_or(own as f64)),
        )
    };
    let mut samples = 0usize;
    let mut blocked = 0usize;
    let mut ascent = 0.0;
    let mut prev: Option<f64> = None;
    let mut d_first = None;
    let mut d_last = None;
    for p in resample(path, grid.voxel / 2.0) {
        let Some(v) = value(&p) else {
            prev = None;
            continue;
        };
        samples += 1;
        match v {
            None => {
                blocked += 1;
                prev = None;
            }
            Some(v) => {
                if let Some(u) = prev {
                    ascent += (v - u).max(0.0);
                }
                d_first.get_or_insert(v);
                d_last = Some(v);
                prev = Some(v);
            }
        }
    }
    PathOnD {
        samples,
        blocked_share: blocked as f64 / samples.max(1) as f64,
        ascent,
        d_first,
        d_last,
    }
}

/// Points along the polyline every `step` of arc length, its first and last point included.
fn resample(path: &[Point3<f64>], step: f64) -> Vec<Point3<f64>> {
    let mut out: Vec<Point3<f64>> = path.first().into_iter().copied().collect();
    for w in path.windows(2) {
        let len = (w[1] - w[0]).norm();
        let n = (len / step).ceil() as usize;
        for s in 1..=n {
            out.push(w[0] + (w[1] - w[0]) * (s as f64 / n as f64));
        }
    }
    out
}
