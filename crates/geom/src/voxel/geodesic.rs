//! Geodesic distance through the free voxels: Dijkstra on the 26-neighbourhood and first-order
//! fast marching on the 6-neighbourhood.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use super::Grid;

/// Geodesic distance (m) from `start` through `free` voxels, Dijkstra on the 26-neighbourhood
/// (edge lengths voxel·{1, √2, √3}). Unreachable and blocked voxels get `f32::INFINITY`.
pub fn dijkstra(free: &[bool], grid: &Grid, start: [usize; 3]) -> Vec<f32> {
    march_26(free, grid, start, |_, _, len| len)
}

/// Least cost (m) from `start` through `free` voxels, Dijkstra on the 26-neighbourhood, where
/// `cost[v]` (≥ 1) is voxel v's cost per metre and an edge costs its length times the mean of
/// its two ends' costs: where `cost` is 1 this is [`dijkstra`]'s geodesic distance.
pub fn dijkstra_with_cost(free: &[bool], cost: &[f32], grid: &Grid, start: [usize; 3]) -> Vec<f32> {
    march_26(free, grid, start, |u, v, len| {
        len * 0.5 * (cost[u] + cost[v])
    })
}

fn march_26(
    free: &[bool],
    grid: &Grid,
    start: [usize; 3],
    edge: impl Fn(usize, usize, f32) -> f32,
) -> Vec<f32> {
    let mut dist = vec![f32::INFINITY; grid.len()];
    let s = grid.idx(start[0], start[1], start[2]);
    if !free[s] {
        return dist;
    }
    let mut heap = BinaryHeap::new();
    dist[s] = 0.0;
    heap.push(Reverse((0u32, s as u32)));
    relax(&mut dist, &mut heap, grid, edge, |v| free[v], |_, _| {});
    dist
}

/// The 26 neighbour offsets with their edge lengths (m).
fn neighbours_26(grid: &Grid) -> Vec<(isize, isize, isize, f32)> {
    let mut nbrs = Vec::with_capacity(26);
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
    nbrs
}

/// `d` (finite on the reachable voxels, ∞ elsewhere) extended into every other voxel as
/// min over reachable q of d(q) + `slope`·(path length from q), Dijkstra on the
/// 26-neighbourhood: a navigation function that keeps rising into the obstacles, so its
/// gradient leads out of them and, where it can, on along D.
pub fn extend_outward(d: &[f32], grid: &Grid, slope: f32) -> Vec<f32> {
    let mut dist = d.to_vec();
    let mut heap = BinaryHeap::new();
    for (n, v) in d.iter().enumerate() {
        if v.is_finite() {
            heap.push(Reverse((v.max(0.0).to_bits(), n as u32)));
        }
    }
    relax(
        &mut dist,
        &mut heap,
        grid,
        |_, _, len| len * slope,
        |v| !d[v].is_finite(),
        |_, _| {},
    );
    dist
}

/// `d` extended into every other voxel v as d(q) + `slope`·(path length from q to v), q the
/// reachable voxel nearest v by path length (Dijkstra on the 26-neighbourhood, ties to the
/// first settled): D′ rises into an obstacle from each of its faces, so a thin wall between a
/// high and a low D is a ridge, where [`extend_outward`]'s min lets the low side win inside it.
pub fn extend_from_nearest(d: &[f32], grid: &Grid, slope: f32) -> Vec<f32> {
    let mut length: Vec<f32> = d
        .iter()
        .map(|v| if v.is_finite() { 0.0 } else { f32::INFINITY })
        .collect();
    let mut base = d.to_vec();
    let mut heap = BinaryHeap::new();
    for (n, v) in d.iter().enumerate() {
        if v.is_finite() {
            heap.push(Reverse((0u32, n as u32)));
        }
    }
    relax(
        &mut length,
        &mut heap,
        grid,
        |_, _, len| len,
        |v| !d[v].is_finite(),
        |u, v| base[v] = base[u],
    );
    base.iter()
        .zip(&length)
        .map(|(b, l)| {
            if l.is_finite() {
                b + slope * l
            } else {
                f32::INFINITY
            }
        })
        .collect()
}

/// Dijkstra's main loop: settles the heap's voxels, entering only those `enter` allows; an
/// edge from u to v of length `len` costs `edge(u, v, len)`; `improved(u, v)` is told each
/// time v's distance improves through u.
fn relax(
    dist: &mut [f32],
    heap: &mut BinaryHeap<Reverse<(u32, u32)>>,
    grid: &Grid,
    edge: impl Fn(usize, usize, f32) -> f32,
    enter: impl Fn(usize) -> bool,
    mut improved: impl FnMut(usize, usize),
) {
    let [nx, ny, nz] = grid.dims;
    let nbrs = neighbours_26(grid);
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
            if !enter(v) {
                continue;
            }
            let nd = du + edge(u, v, w);
            if nd < dist[v] {
                dist[v] = nd;
                improved(u, v);
                // Non-negative floats order like their bit patterns.
                heap.push(Reverse((nd.to_bits(), v as u32)));
            }
        }
    }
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
    seed_ball(free, grid, start, &mut dist, &mut heap);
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

/// Seeds the ball of SEED_R voxels round the start with exact distances where the straight
/// segment stays free: first-order marching from a single point is least accurate near the
/// source, and its error there is carried outwards.
fn seed_ball(
    free: &[bool],
    grid: &Grid,
    start: [usize; 3],
    dist: &mut [f32],
    heap: &mut BinaryHeap<Reverse<(u32, u32)>>,
) {
    let [nx, ny, nz] = grid.dims;
    let h = grid.voxel;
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
