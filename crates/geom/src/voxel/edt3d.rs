//! The exact 3D Euclidean distance transform (for inflating the hull by the gripper radius).

use crate::edt::{envelope_1d, INF};

/// Exact squared Euclidean distance (in voxels²) from every voxel to the nearest `feature`
/// voxel: three separable 1D passes of the lower-envelope transform.
pub fn squared_edt_3d(feature: &[bool], dims: [usize; 3]) -> Vec<f32> {
    let [nx, ny, nz] = dims;
    let mut g: Vec<f32> = feature.iter().map(|&f| if f { 0.0 } else { INF }).collect();
    let n = nx.max(ny).max(nz);
    let mut f = vec![0f32; n];
    let mut d = vec![0f32; n];
    let mut v = vec![0usize; n];
    let mut z = vec![0f32; n + 1];
    let mut pass = |g: &mut Vec<f32>, len: usize, stride: usize, starts: Vec<usize>| {
        for s in starts {
            for t in 0..len {
                f[t] = g[s + t * stride];
            }
            envelope_1d(&f[..len], &mut d[..len], &mut v, &mut z);
            for t in 0..len {
                g[s + t * stride] = d[t].min(INF);
            }
        }
    };
    pass(&mut g, nz, 1, (0..nx * ny).map(|q| q * nz).collect());
    pass(
        &mut g,
        ny,
        nz,
        (0..nx)
            .flat_map(|i| (0..nz).map(move |k| i * ny * nz + k))
            .collect(),
    );
    pass(&mut g, nx, ny * nz, (0..ny * nz).collect());
    g
}
