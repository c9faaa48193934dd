//! Voxel grids: silhouette carving (the visual hull), the exact 3D distance transform for
//! inflation, the geodesic distance D by Dijkstra on the 26-neighbourhood, and trilinear
//! queries of D and its central-difference gradient.
//!
//! Layout: index (i, j, k) along (x, y, z) is `(i * ny + j) * nz + k`; voxel centres at
//! `origin + voxel * (i, j, k)`.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::edt::{envelope_1d, INF};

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

/// Silhouette carving: a voxel is free when some view that sees its centre projects it outside
/// every obstacle mask; a voxel no view sees stays occupied (conservative). `masks[v]` is the
/// union of obstacle masks of view v (row-major w × h). Returns 1 = occupied, 0 = free, and
/// 2 = occupied and seen by no view.
pub fn carve(grid: &Grid, cams: &[Camera], masks: &[Vec<bool>]) -> Vec<u8> {
    let [_, ny, nz] = grid.dims;
    let mut occ = vec![1u8; grid.len()];
    occ.par_chunks_mut(ny * nz)
        .enumerate()
        .for_each(|(i, slab)| {
            for j in 0..ny {
                for k in 0..nz {
                    let p = grid.centre(i, j, k);
                    let mut seen = false;
                    let mut free = false;
                    for (c, m) in cams.iter().zip(masks) {
                        if let Some((px, _)) = c.pixel(&p) {
                            seen = true;
                            if !m[px] {
                                free = true;
                                break;
                            }
                        }
                    }
                    slab[j * nz + k] = if free {
                        0
                    } else if seen {
                        1
                    } else {
                        2
                    };
                }
            }
        });
    occ
}

/// Occlusion-aware carving for an object that is not an obstacle but hides obstacles behind it
/// (the goal). `obstacle[v]` is the union of obstacle masks, `goal[v]` the goal mask (empty when
/// undetected). First the goal's own hull is carved; its depth per pixel (a z-buffer of its
/// voxels) tells, for a voxel that projects onto the goal, whether it lies in front of the goal
/// (the view saw through to the goal: free evidence) or behind it (hidden: no evidence). Goal
/// hull voxels are free, and so is a voxel that no view shows on an obstacle's pixels (every
/// view that sees it sees the goal in front of it). Returns 0 free, 1 occupied, 2 occupied and
/// seen by no view.
///
/// The goal's hull is carved from its masks dilated by `goal_dilate_px`: a thin goal's interior
/// voxels would otherwise be carved by grazing views and, hidden behind its front surface,
/// reappear as obstacles around x*. Voxels within `goal_shell` (m) of the goal hull are freed
/// too: views cannot tell them from the goal's silhouette, and a real obstacle that close to
/// the goal would leave no room for the gripper anyway.
pub fn carve_with_occluder(
    grid: &Grid,
    cams: &[Camera],
    obstacle: &[Vec<bool>],
    goal: &[Vec<bool>],
    goal_dilate_px: i32,
    goal_shell: f64,
) -> Vec<u8> {
    let with_goal: Vec<usize> = (0..cams.len())
        .filter(|&v| goal[v].iter().any(|b| *b))
        .collect();
    let gcams: Vec<Camera> = with_goal.iter().map(|&v| cams[v].clone()).collect();
    let goal: Vec<Vec<bool>> = (0..cams.len())
        .map(|v| crate::fields::morph(&goal[v], cams[v].w, cams[v].h, goal_dilate_px))
        .collect();
    // The goal's hull: an obstacle in front of the goal hides part of its silhouette, so a view
    // carves only through pixels that are neither goal nor obstacle; of what remains, a voxel
    // is the goal's when most views that see it show the goal (an obstacle's voxels show the
    // obstacle in most views).
    let gmasks: Vec<Vec<bool>> = with_goal
        .iter()
        .map(|&v| {
            goal[v]
                .iter()
                .zip(&obstacle[v])
                .map(|(g, o)| *g || *o)
                .collect()
        })
        .collect();
    let mut goal_hull = carve(grid, &gcams, &gmasks);
    goal_hull.par_iter_mut().enumerate().for_each(|(n, g)| {
        if *g != 1 {
            return;
        }
        let [i, j, k] = grid.ijk(n);
        let p = grid.centre(i, j, k);
        let (mut seen, mut on) = (0usize, 0usize);
        for &v in &with_goal {
            if let Some((px, _)) = cams[v].pixel(&p) {
                seen += 1;
                on += usize::from(goal[v][px]);
            }
        }
        if on * 2 < seen {
            *g = 0;
        }
    });
    // Per view: the nearest goal-hull depth at each pixel (splatted over the voxel's footprint).
    let depth: Vec<Vec<f32>> = cams
        .par_iter()
        .map(|c| {
            let mut zb = vec![f32::INFINITY; c.w * c.h];
            for n in 0..grid.len() {
                if goal_hull[n] != 1 {
                    continue;
                }
                let [i, j, k] = grid.ijk(n);
                if let Some((u, v, z)) = c.project(&grid.centre(i, j, k)) {
                    let r = (0.5 * grid.voxel * 1.7321 * c.fx / z).ceil() as i64;
                    for dv in -r..=r {
                        for du in -r..=r {
                            let (x, y) = (u as i64 + du, v as i64 + dv);
                            if x >= 0 && y >= 0 && (x as usize) < c.w && (y as usize) < c.h {
                                let p = &mut zb[y as usize * c.w + x as usize];
                                *p = p.min((z - grid.voxel) as f32);
                            }
                        }
                    }
                }
            }
            zb
        })
        .collect();
    let [_, ny, nz] = grid.dims;
    let mut occ = vec![1u8; grid.len()];
    occ.par_chunks_mut(ny * nz)
        .enumerate()
        .for_each(|(i, slab)| {
            for j in 0..ny {
                for k in 0..nz {
                    let n = grid.idx(i, j, k);
                    if goal_hull[n] == 1 {
                        slab[j * nz + k] = 0;
                        continue;
                    }
                    let p = grid.centre(i, j, k);
                    let (mut seen, mut free, mut evidence) = (false, false, false);
                    for (vi, c) in cams.iter().enumerate() {
                        let Some((px, z)) = c.pixel(&p) else {
                            continue;
                        };
                        seen = true;
                        evidence |= obstacle[vi][px];
                        let visible =
                            !obstacle[vi][px] && (!goal[vi][px] || (z as f32) < depth[vi][px]);
                        if visible {
                            free = true;
                            break;
                        }
                    }
                    // Seen, never free, and on no view's obstacle pixels: every view that sees
                    // it sees the goal in front of it — the goal's own hidden volume (its
                    // underside, its back), not an obstacle.
                    slab[j * nz + k] = if free || (seen && !evidence) {
                        0
                    } else if seen {
                        1
                    } else {
                        2
                    };
                }
            }
        });
    let near_goal = squared_edt_3d(
        &goal_hull.iter().map(|&g| g == 1).collect::<Vec<_>>(),
        grid.dims,
    );
    let shell2 = ((goal_shell / grid.voxel).powi(2)) as f32;
    for (o, d) in occ.iter_mut().zip(&near_goal) {
        if *o == 1 && *d <= shell2 {
            *o = 0;
        }
    }
    occ
}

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

/// Geodesic distance (m) from `start` through `free` voxels, Dijkstra on the 26-neighbourhood
/// (edge lengths voxel·{1, √2, √3}). Unreachable and blocked voxels get `f32::INFINITY`.
pub fn dijkstra(free: &[bool], grid: &Grid, start: [usize; 3]) -> Vec<f32> {
    let [nx, ny, nz] = grid.dims;
    let mut dist = vec![f32::INFINITY; grid.len()];
    let s = grid.idx(start[0], start[1], start[2]);
    if !free[s] {
        return dist;
    }
    let mut nbrs: Vec<(isize, isize, isize, f32)> = Vec::with_capacity(26);
    for di in -1isize..=1 {
        for dj in -1isize..=1 {
            for dk in -1isize..=1 {
                let m = di.abs() + dj.abs() + dk.abs();
                if m > 0 {
                    nbrs.push((di, dj, dk, (grid.voxel * (m as f64).sqrt()) as f32));
                }
            }
        }
    }
    let mut heap = BinaryHeap::new();
    dist[s] = 0.0;
    heap.push(Reverse((0u32, s as u32)));
    while let Some(Reverse((dbits, u))) = heap.pop() {
        let u = u as usize;
        let du = f32::from_bits(dbits);
        if du > dist[u] {
            continue;
        }
        let k = u % nz;
        let j = (u / nz) % ny;
        let i = u / (ny * nz);
        for &(di, dj, dk, w) in &nbrs {
            let (a, b, c) = (i as isize + di, j as isize + dj, k as isize + dk);
            if a < 0 || b < 0 || c < 0 || a >= nx as isize || b >= ny as isize || c >= nz as isize {
                continue;
            }
            let v = (a as usize * ny + b as usize) * nz + c as usize;
            if !free[v] {
                continue;
            }
            let nd = du + w;
            if nd < dist[v] {
                dist[v] = nd;
                // Non-negative floats order like their bit patterns.
                heap.push(Reverse((nd.to_bits(), v as u32)));
            }
        }
    }
    dist
}

/// Geodesic distance (m) from `start` through `free` voxels by first-order fast marching: the
/// eikonal equation |∇D| = 1 solved upwind on the 6-neighbourhood (Sethian), so D grows at
/// the same rate in every direction instead of along the 26 lattice directions Dijkstra's
/// paths take (worst relative error beyond 10 voxels in open space: 13 % for Dijkstra, 6 %
/// here; tested). The free voxels within 4 voxels of the start that see it are seeded with
/// their exact distances. Unreachable and blocked voxels get `f32::INFINITY`.
/// Single-threaded and ordered by (distance bits, index), so deterministic.
pub fn fast_marching(free: &[bool], grid: &Grid, start: [usize; 3]) -> Vec<f32> {
    let [nx, ny, nz] = grid.dims;
    let h = grid.voxel;
    let mut dist = vec![f32::INFINITY; grid.len()];
    let mut done = vec![false; grid.len()];
    let s = grid.idx(start[0], start[1], start[2]);
    if !free[s] {
        return dist;
    }
    let mut heap = BinaryHeap::new();
    // The voxel at start + (di, dj, dk), if it is in the grid.
    let offset = |di: isize, dj: isize, dk: isize| -> Option<usize> {
        let (a, b, c) = (
            start[0] as isize + di,
            start[1] as isize + dj,
            start[2] as isize + dk,
        );
        if a < 0 || b < 0 || c < 0 || a >= nx as isize || b >= ny as isize || c >= nz as isize {
            return None;
        }
        Some((a as usize * ny + b as usize) * nz + c as usize)
    };
    // Seed the ball of SEED_R voxels round the start with exact distances where the straight
    // segment stays free: first-order marching from a single point is least accurate near
    // the source, and its error there is carried outwards.
    const SEED_R: isize = 4;
    for di in -SEED_R..=SEED_R {
        for dj in -SEED_R..=SEED_R {
            for dk in -SEED_R..=SEED_R {
                let r2 = di * di + dj * dj + dk * dk;
                if r2 > SEED_R * SEED_R {
                    continue;
                }
                let Some(v) = offset(di, dj, dk) else {
                    continue;
                };
                let steps = 2 * SEED_R;
                let visible = (0..=steps).all(|t| {
                    let f = t as f64 / steps as f64;
                    let at = |o: isize| (o as f64 * f).round() as isize;
                    offset(at(di), at(dj), at(dk)).is_some_and(|w| free[w])
                });
                if visible {
                    let d = (h * (r2 as f64).sqrt()) as f32;
                    dist[v] = d;
                    heap.push(Reverse((d.to_bits(), v as u32)));
                }
            }
        }
    }
    let strides = [ny * nz, nz, 1];
    let dims = [nx, ny, nz];
    // The smallest accepted neighbour value along each axis (∞ if none).
    let upwind = |v: usize, dist: &[f32], done: &[bool]| -> [f64; 3] {
        let ijk = grid.ijk(v);
        let mut m = [f64::INFINITY; 3];
        for ax in 0..3 {
            if ijk[ax] > 0 && done[v - strides[ax]] {
                m[ax] = m[ax].min(dist[v - strides[ax]] as f64);
            }
            if ijk[ax] + 1 < dims[ax] && done[v + strides[ax]] {
                m[ax] = m[ax].min(dist[v + strides[ax]] as f64);
            }
        }
        m
    };
    while let Some(Reverse((dbits, u))) = heap.pop() {
        let u = u as usize;
        if done[u] || f32::from_bits(dbits) > dist[u] {
            continue;
        }
        done[u] = true;
        let ijk = grid.ijk(u);
        for ax in 0..3 {
            for dir in [-1isize, 1] {
                let c = ijk[ax] as isize + dir;
                if c < 0 || c >= dims[ax] as isize {
                    continue;
                }
                let v = (u as isize + dir * strides[ax] as isize) as usize;
                if !free[v] || done[v] {
                    continue;
                }
                let t = eikonal_update(upwind(v, &dist, &done), h) as f32;
                if t < dist[v] {
                    dist[v] = t;
                    heap.push(Reverse((t.to_bits(), v as u32)));
                }
            }
        }
    }
    dist
}

/// The upwind solution T of Σ_axes max(0, T − a_ax)² = h², given the smallest accepted
/// neighbour value a_ax on each axis.
fn eikonal_update(mut a: [f64; 3], h: f64) -> f64 {
    a.sort_by(f64::total_cmp);
    let mut t = a[0] + h;
    if t > a[1] {
        let (p, q) = (a[0], a[1]);
        t = 0.5 * (p + q + (2.0 * h * h - (p - q) * (p - q)).sqrt());
        if t > a[2] {
            let sum = a[0] + a[1] + a[2];
            let sq = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
            t = (sum + (sum * sum - 3.0 * (sq - h * h)).max(0.0).sqrt()) / 3.0;
        }
    }
    t
}

/// Centres of the occupied voxels with a free (or out-of-grid) 6-neighbour: the surface of an
/// occupancy grid, as the reconstruction baseline samples it.
pub fn boundary_voxels(grid: &Grid, occ: &[bool]) -> Vec<[usize; 3]> {
    let [nx, ny, nz] = grid.dims;
    let mut out = Vec::new();
    for n in 0..grid.len() {
        if !occ[n] {
            continue;
        }
        let [i, j, k] = grid.ijk(n);
        let boundary = [
            (-1i64, 0i64, 0i64),
            (1, 0, 0),
            (0, -1, 0),
            (0, 1, 0),
            (0, 0, -1),
            (0, 0, 1),
        ]
        .iter()
        .any(|&(a, b, c)| {
            let (x, y, z) = (i as i64 + a, j as i64 + b, k as i64 + c);
            x < 0
                || y < 0
                || z < 0
                || x >= nx as i64
                || y >= ny as i64
                || z >= nz as i64
                || !occ[grid.idx(x as usize, y as usize, z as usize)]
        });
        if boundary {
            out.push([i, j, k]);
        }
    }
    out
}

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

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize) -> Grid {
        Grid {
            origin: [0.0; 3],
            voxel: 0.01,
            dims: [n, n, n],
        }
    }

    #[test]
    fn boundary_of_a_thresholded_sphere_density_is_its_surface_within_a_voxel() {
        let g = grid(40);
        let c = g.centre(20, 20, 20);
        let r = 0.12;
        // A smooth density that is high inside the sphere.
        let sigma = |p: Point3<f64>| 50.0 / (1.0 + ((p - c).norm() - r).exp().powi(40));
        let occ: Vec<bool> = (0..g.len())
            .map(|n| {
                let [i, j, k] = g.ijk(n);
                sigma(g.centre(i, j, k)) > 25.0
            })
            .collect();
        let surf = boundary_voxels(&g, &occ);
        assert!(surf.len() > 100);
        for s in &surf {
            let d = ((g.centre(s[0], s[1], s[2]) - c).norm() - r).abs();
            assert!(d <= g.voxel + 1e-9, "sample {s:?} is {d} m off the surface");
        }
        // Every point of the true surface has a sample within a voxel (1.1: diagonal steps).
        let mut rng = crate::rng::Rng::new(2);
        for _ in 0..500 {
            let q = c + rng.unit_vector() * r;
            let near = surf
                .iter()
                .map(|s| (g.centre(s[0], s[1], s[2]) - q).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(near <= 1.1 * g.voxel, "{near}");
        }
    }

    #[test]
    fn edt_3d_matches_brute_force() {
        let g = grid(9);
        let mut feat = vec![false; g.len()];
        for &n in &[5usize, 100, 333, 700] {
            feat[n] = true;
        }
        let d = squared_edt_3d(&feat, g.dims);
        for n in 0..g.len() {
            let a = g.ijk(n);
            let best = (0..g.len())
                .filter(|&m| feat[m])
                .map(|m| {
                    let b = g.ijk(m);
                    (0..3)
                        .map(|x| (a[x] as f32 - b[x] as f32).powi(2))
                        .sum::<f32>()
                })
                .fold(f32::INFINITY, f32::min);
            assert_eq!(d[n], best, "voxel {a:?}");
        }
    }

    #[test]
    fn inflating_a_sphere_by_r_gives_a_sphere_of_radius_plus_r() {
        let g = grid(41);
        let c = g.centre(20, 20, 20);
        let occ: Vec<bool> = (0..g.len())
            .map(|n| {
                let [i, j, k] = g.ijk(n);
                (g.centre(i, j, k) - c).norm() <= 0.06
            })
            .collect();
        let d2 = squared_edt_3d(&occ, g.dims);
        let r = 0.07;
        for n in 0..g.len() {
            let [i, j, k] = g.ijk(n);
            let dist_c = (g.centre(i, j, k) - c).norm();
            let blocked = (d2[n] as f64).sqrt() * g.voxel <= r;
            // Exact up to the voxelisation of the sphere itself (half a voxel diagonal).
            if dist_c < 0.13 - 0.009 {
                assert!(blocked, "{dist_c}");
            }
            if dist_c > 0.13 + 0.009 {
                assert!(!blocked, "{dist_c}");
            }
        }
    }

    /// Free space on a 30³ grid but for a wall at i = 15 with a gap at j ≥ 22.
    fn wall_with_gap(g: &Grid) -> Vec<bool> {
        (0..g.len())
            .map(|n| {
                let [i, j, _] = g.ijk(n);
                !(i == 15 && j < 22)
            })
            .collect()
    }

    #[test]
    fn geodesic_distance_bounds_and_no_spurious_minimum() {
        let g = grid(30);
        let free = wall_with_gap(&g);
        let start = [5, 5, 15];
        let d = dijkstra(&free, &g, start);
        let s = g.centre(5, 5, 15);
        for n in 0..g.len() {
            if !free[n] {
                assert!(d[n].is_infinite());
                continue;
            }
            let [i, j, k] = g.ijk(n);
            let e = (g.centre(i, j, k) - s).norm() as f32;
            assert!(
                d[n] >= e - 1e-5,
                "D below the Euclidean distance at {:?}",
                [i, j, k]
            );
            if i < 15 {
                // Same side of the wall: open space, within the 26-neighbourhood metrication bound.
                assert!(d[n] <= e * 1.13 + 1e-5, "{} vs {e}", d[n]);
            }
            // Every free voxel but the start has a neighbour with smaller D.
            if n != g.idx(start[0], start[1], start[2]) {
                let mut lower = false;
                for di in -1i32..=1 {
                    for dj in -1i32..=1 {
                        for dk in -1i32..=1 {
                            let (a, b, c) = (i as i32 + di, j as i32 + dj, k as i32 + dk);
                            if a >= 0 && b >= 0 && c >= 0 && a < 30 && b < 30 && c < 30 {
                                let m = g.idx(a as usize, b as usize, c as usize);
                                if d[m] < d[n] {
                                    lower = true;
                                }
                            }
                        }
                    }
                }
                assert!(lower, "local minimum at {:?}", [i, j, k]);
            }
        }
        // Behind the wall the path bends through the gap: longer than straight.
        let behind = g.idx(25, 5, 15);
        assert!(d[behind] > (g.centre(25, 5, 15) - s).norm() as f32 * 1.3);
    }

    #[test]
    fn fast_marching_is_close_to_euclidean_in_open_space_and_bends_round_walls() {
        let g = grid(40);
        let open = vec![true; g.len()];
        let start = [20, 20, 20];
        let s = g.centre(20, 20, 20);
        let (fm, dj) = (fast_marching(&open, &g, start), dijkstra(&open, &g, start));
        let (mut worst_fm, mut worst_dj) = (0f64, 0f64);
        for n in 0..g.len() {
            let [i, j, k] = g.ijk(n);
            let e = (g.centre(i, j, k) - s).norm();
            if e < 0.1 {
                continue;
            }
            worst_fm = worst_fm.max((fm[n] as f64 - e).abs() / e);
            worst_dj = worst_dj.max((dj[n] as f64 - e).abs() / e);
            // First-order FMM from a point source overestimates, never by more than ~1.5 voxels
            // at this range.
            assert!(fm[n] as f64 >= e - 1e-4, "{} vs {e}", fm[n]);
        }
        // More isotropic than the 26-neighbourhood Dijkstra (measured: worst relative error
        // beyond 10 voxels 5.8 % against 12.8 %).
        assert!(
            worst_fm < 0.07 && worst_fm < 0.5 * worst_dj,
            "fmm {worst_fm}, dijkstra {worst_dj}"
        );
        // A wall with a gap: blocked voxels stay infinite, the far side is reached round it,
        // and every free voxel but the start has a 6-neighbour with smaller D.
        let g = grid(30);
        let free = wall_with_gap(&g);
        let d = fast_marching(&free, &g, [5, 5, 15]);
        let behind = g.idx(25, 5, 15);
        assert!(d[behind] > (g.centre(25, 5, 15) - g.centre(5, 5, 15)).norm() as f32 * 1.3);
        for n in 0..g.len() {
            if !free[n] {
                assert!(d[n].is_infinite());
                continue;
            }
            assert!(d[n].is_finite());
            if n == g.idx(5, 5, 15) {
                continue;
            }
            let [i, j, k] = g.ijk(n);
            let mut lower = false;
            for (a, b, c) in [
                (i as i32 - 1, j as i32, k as i32),
                (i as i32 + 1, j as i32, k as i32),
                (i as i32, j as i32 - 1, k as i32),
                (i as i32, j as i32 + 1, k as i32),
                (i as i32, j as i32, k as i32 - 1),
                (i as i32, j as i32, k as i32 + 1),
            ] {
                if a >= 0 && b >= 0 && c >= 0 && a < 30 && b < 30 && c < 30 {
                    lower |= d[g.idx(a as usize, b as usize, c as usize)] < d[n];
                }
            }
            assert!(lower, "local minimum at {:?}", [i, j, k]);
        }
    }

    #[test]
    fn hull_of_a_box_contains_it_and_shrinks_with_more_views() {
        use crate::camera::Camera;
        let g = Grid {
            origin: [-0.15, -0.15, 0.0],
            voxel: 0.01,
            dims: [31, 31, 25],
        };
        let inside = |p: &Point3<f64>| p.x.abs() <= 0.05 && p.y.abs() <= 0.03 && p.z <= 0.1;
        let mut excess = Vec::new();
        for views in [4usize, 12, 36] {
            let cams: Vec<Camera> = (0..views)
                .map(|v| {
                    let a = v as f64 * 2.0 * std::f64::consts::PI / views as f64;
                    let el: f64 = if v % 2 == 0 { 0.5 } else { 1.0 };
                    Camera::look_at(
                        Point3::new(
                            0.6 * el.cos() * a.cos(),
                            0.6 * el.cos() * a.sin(),
                            0.05 + 0.6 * el.sin(),
                        ),
                        Point3::new(0.0, 0.0, 0.05),
                        64,
                        64,
                        60.0,
                    )
                    .unwrap()
                })
                .collect();
            // Masks by ray casting the box analytically (sampling along each pixel ray).
            let masks: Vec<Vec<bool>> = cams
                .iter()
                .map(|c| {
                    (0..c.h)
                        .flat_map(|v| (0..c.w).map(move |u| (u, v)))
                        .map(|(u, v)| {
                            let (o, d) = c.ray(u, v);
                            (0..400).any(|s| inside(&(o + d * (s as f64 * 0.003))))
                        })
                        .collect()
                })
                .collect();
            let occ = carve(&g, &cams, &masks);
            let mut extra = 0;
            for n in 0..g.len() {
                let [i, j, k] = g.ijk(n);
                let p = g.centre(i, j, k);
                // Voxel centres on the surface itself project onto mask boundaries, where pixel
                // sampling decides: check the ones at least half a voxel inside.
                let deep = p.x.abs() <= 0.045 && p.y.abs() <= 0.025 && p.z <= 0.095;
                if deep {
                    assert_ne!(
                        occ[n],
                        0,
                        "true box voxel {:?} carved away with {views} views",
                        [i, j, k]
                    );
                }
                if inside(&p) {
                } else if occ[n] != 0 {
                    extra += 1;
                }
            }
            excess.push(extra);
        }
        assert!(
            excess[0] > excess[1] && excess[1] >= excess[2],
            "excess should fall with views: {excess:?}"
        );
    }
}
