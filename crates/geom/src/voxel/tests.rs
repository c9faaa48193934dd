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
    let surf = boundary_voxels(&g, &occ, Outside::Free);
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

#[test]
fn a_cost_of_one_gives_the_geodesic_distance_and_a_uniform_cost_scales_it() {
    let g = grid(20);
    let free = wall_with_gap(&g);
    let start = [3, 4, 10];
    let d = dijkstra(&free, &g, start);
    let ones = vec![1.0f32; g.len()];
    assert_eq!(dijkstra_with_cost(&free, &ones, &g, start), d);
    // Doubling is exact in binary floating point, so the match is exact too.
    let twos = vec![2.0f32; g.len()];
    let d2 = dijkstra_with_cost(&free, &twos, &g, start);
    for n in 0..g.len() {
        assert!(d2[n] == 2.0 * d[n] || (d2[n].is_infinite() && d[n].is_infinite()));
    }
}

/// Least costs on the 26-neighbourhood graph by Bellman–Ford: relax every edge until nothing
/// changes (a second method, no priority queue).
fn bellman_ford(free: &[bool], cost: &[f32], g: &Grid, start: [usize; 3]) -> Vec<f64> {
    let mut d = vec![f64::INFINITY; g.len()];
    d[g.idx(start[0], start[1], start[2])] = 0.0;
    loop {
        let mut changed = false;
        for u in 0..g.len() {
            if !free[u] || !d[u].is_finite() {
                continue;
            }
            let [i, j, k] = g.ijk(u);
            for di in -1i64..=1 {
                for dj in -1i64..=1 {
                    for dk in -1i64..=1 {
                        let m = di.abs() + dj.abs() + dk.abs();
                        let (a, b, c) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                        if m == 0
                            || [a, b, c]
                                .iter()
                                .zip(g.dims)
                                .any(|(x, n)| *x < 0 || *x >= n as i64)
                        {
                            continue;
                        }
                        let v = g.idx(a as usize, b as usize, c as usize);
                        let len = g.voxel * (m as f64).sqrt();
                        let nd = d[u] + len * 0.5 * (cost[u] as f64 + cost[v] as f64);
                        if free[v] && nd < d[v] - 1e-12 {
                            d[v] = nd;
                            changed = true;
                        }
                    }
                }
            }
        }
        if !changed {
            return d;
        }
    }
}

#[test]
fn least_costs_match_bellman_ford_and_detour_round_an_expensive_band() {
    let g = Grid {
        origin: [0.0; 3],
        voxel: 0.01,
        dims: [16, 16, 3],
    };
    let free: Vec<bool> = (0..g.len()).map(|n| g.ijk(n) != [8, 8, 1]).collect();
    // An expensive band (cost 20) across x = 6..=9 except a cheap lane at y = 15, and mild
    // pseudo-random costs elsewhere.
    let cost: Vec<f32> = (0..g.len())
        .map(|n| {
            let [i, j, k] = g.ijk(n);
            if (6..=9).contains(&i) && j < 15 {
                20.0
            } else {
                1.0 + ((i * 7 + j * 13 + k * 5) % 11) as f32 / 10.0
            }
        })
        .collect();
    let start = [1, 1, 1];
    let d = dijkstra_with_cost(&free, &cost, &g, start);
    let want = bellman_ford(&free, &cost, &g, start);
    for n in 0..g.len() {
        if want[n].is_infinite() {
            assert!(d[n].is_infinite());
        } else {
            assert!(
                (d[n] as f64 - want[n]).abs() <= 1e-5 * want[n].max(1.0),
                "{:?}",
                g.ijk(n)
            );
        }
    }
    // Across the band, the path takes the lane: dearer than the straight line's length (0.13 m),
    // which a plain geodesic would give, as it climbs 14 voxels to y = 15 and back, but cheaper
    // than the straight line through the band (4 voxels at cost 20).
    let far = g.idx(14, 1, 1);
    let straight = 0.13 * 2.0 + 0.04 * 20.0;
    assert!(
        d[far] > 0.28 && d[far] < straight as f32,
        "{} vs {straight}",
        d[far]
    );
}

/// A 5-voxel-thick wall (i = 8..13) across a 20³ grid; D is low in front of it (i ≥ 13) and
/// high behind it (i < 8), as round a thin wall whose far side the goal is on.
fn thin_wall_with_unequal_sides() -> (Grid, Vec<f32>) {
    let g = grid(20);
    let d: Vec<f32> = (0..g.len())
        .map(|n| {
            let [i, _, _] = g.ijk(n);
            match i {
                0..=7 => 1.0 + (7 - i) as f32 * 0.01,
                8..=12 => f32::INFINITY,
                _ => 0.1 + (i - 13) as f32 * 0.01,
            }
        })
        .collect();
    (g, d)
}

#[test]
fn extending_from_the_nearest_face_makes_a_thin_wall_a_ridge_where_the_min_cuts_through() {
    let (g, d) = thin_wall_with_unequal_sides();
    let slope = 2.0;
    let nearest = extend_from_nearest(&d, &g, slope);
    let min_cost = extend_outward(&d, &g, slope);
    for (j, k) in [(3, 4), (10, 10), (17, 15)] {
        // Brute force: each blocked voxel takes the D of its own face (the plane i = 7 or
        // i = 13, whichever is nearer; the middle i = 10 settles from the lower index first)
        // plus slope × the distance to it.
        for i in 8..=12 {
            let (face, face_d) = if i - 7 <= 13 - i { (7, 1.0) } else { (13, 0.1) };
            let want = face_d + slope * (i as f32 - face as f32).abs() * 0.01;
            let got = nearest[g.idx(i, j, k)];
            assert!((got - want).abs() < 1e-5, "i = {i}: {got} vs {want}");
        }
        // Just inside each face D′ is above the free D beside it: descent leads out on both
        // sides. The min-cost extension falls below the high side's D there (0.2 < 1.0).
        assert!(nearest[g.idx(8, j, k)] > d[g.idx(7, j, k)]);
        assert!(nearest[g.idx(12, j, k)] > d[g.idx(13, j, k)]);
        assert!(min_cost[g.idx(8, j, k)] < d[g.idx(7, j, k)]);
        assert_eq!(nearest[g.idx(3, j, k)], d[g.idx(3, j, k)]);
    }
}

/// D = the distance to (0.2, 0.2, 0.2) on a 40³ grid of 1 cm voxels, blocked (−1) in the box
/// of voxels i in 25..35, j and k in 15..25.
fn radial_d_with_a_box() -> (Grid, Vec<f32>) {
    let g = grid(40);
    let c = Point3::new(0.2, 0.2, 0.2);
    let d = (0..g.len())
        .map(|n| {
            let [i, j, k] = g.ijk(n);
            if (25..35).contains(&i) && (15..25).contains(&j) && (15..25).contains(&k) {
                -1.0
            } else {
                (g.centre(i, j, k) - c).norm() as f32
            }
        })
        .collect();
    (g, d)
}

#[test]
fn a_path_straight_down_d_climbs_nothing_and_one_straight_up_climbs_its_length() {
    let (g, d) = radial_d_with_a_box();
    // Along −y from (0.2, 0.35, 0.2) to 2 cm from the goal: clear of the box (j < 15 is not
    // crossed; the box spans y 0.145–0.245 only for x ≥ 0.245).
    let down = [Point3::new(0.2, 0.35, 0.2), Point3::new(0.2, 0.22, 0.2)];
    let r = path_on_d(&d, &g, &down);
    assert_eq!(r.blocked_share, 0.0);
    assert!(r.ascent < 1e-3, "ascent {}", r.ascent);
    assert!((r.d_first.unwrap() - 0.15).abs() < 2e-3 && (r.d_last.unwrap() - 0.02).abs() < 2e-3);
    let up: Vec<Point3<f64>> = down.iter().rev().copied().collect();
    let r = path_on_d(&d, &g, &up);
    assert!((r.ascent - 0.13).abs() < 2e-3, "ascent {}", r.ascent);
}

#[test]
fn a_path_through_the_blocked_box_spends_the_share_of_its_length_inside_it() {
    let (g, d) = radial_d_with_a_box();
    // Along +x at the box's middle (y = z = 0.195), from x = 0.05 to 0.38: the box's voxels
    // cover x in [0.245, 0.345), 10 cm of 33.
    let path = [
        Point3::new(0.05, 0.195, 0.195),
        Point3::new(0.38, 0.195, 0.195),
    ];
    let r = path_on_d(&d, &g, &path);
    let want = 0.10 / 0.33;
    assert!(
        (r.blocked_share - want).abs() < 0.02,
        "{} vs {want}",
        r.blocked_share
    );
    // Climbing D before the box and after it counts, the jump across it does not. Next to the
    // box D is its free voxel's own value (a trilinear corner is blocked), so the climb ends at
    // the last free centre before it (x = 0.24, D ≈ 0.040, from D ≈ 0.007 at x = 0.2) and
    // restarts at the first after it (x = 0.35, D ≈ 0.150, up to 0.180 at x = 0.38): 0.063.
    assert!((r.ascent - 0.063).abs() < 0.003, "ascent {}", r.ascent);
    // A point outside the grid is not a sample.
    let out = [Point3::new(-0.5, 0.2, 0.2), Point3::new(-0.4, 0.2, 0.2)];
    assert_eq!(path_on_d(&d, &g, &out).samples, 0);
}
