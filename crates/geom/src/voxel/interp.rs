//! Queries of a voxel field between voxel centres: trilinear values and central-difference
//! gradients.

use nalgebra::Point3;

use super::Grid;

/// Trilinear interpolation of a voxel field at `p` (clamped to the grid); `None` when a corner
/// is not finite (blocked or unreachable).
pub fn trilinear(field: &[f32], grid: &Grid, p: &Point3<f64>) -> Option<f64> {
    let mut base = [0usize; 3];
    let mut frac = [0f64; 3];
    for a in 0..3 {
        let f = ((p[a] - grid.origin[a]) / grid.voxel).clamp(0.0, (grid.dims[a] - 1) as f64);
        let b = (f.floor() as usize).min(grid.dims[a].saturating_sub(2));
        base[a] = b;
        frac[a] = f - b as f64;
    }
    let mut acc = 0.0;
    for c in 0..8 {
        let o = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
        let mut w = 1.0;
        let mut ix = [0usize; 3];
        for a in 0..3 {
            ix[a] = (base[a] + o[a]).min(grid.dims[a] - 1);
            w *= if o[a] == 1 { frac[a] } else { 1.0 - frac[a] };
        }
        let v = field[grid.idx(ix[0], ix[1], ix[2])];
        if w > 0.0 {
            if !v.is_finite() {
                return None;
            }
            acc += w * v as f64;
        }
    }
    Some(acc)
}

/// ∇D at `p` by central differences of the trilinear field (one voxel apart).
pub fn gradient(field: &[f32], grid: &Grid, p: &Point3<f64>) -> Option<[f64; 3]> {
    let h = grid.voxel;
    let mut g = [0f64; 3];
    for a in 0..3 {
        let mut pp = *p;
        pp[a] += h;
        let mut pm = *p;
        pm[a] -= h;
        g[a] = (trilinear(field, grid, &pp)? - trilinear(field, grid, &pm)?) / (2.0 * h);
    }
    Some(g)
}
