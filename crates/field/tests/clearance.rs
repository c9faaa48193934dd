//! The repulsive clearance head: fitted to ρ(sdf) of a box on a floor, it predicts clearance
//! on held-out points, its fused evaluator agrees with the tape, and −∇ρ̂ points away.

use field::clearance::{fit, signed_distance, Clearance, ClearanceConfig, HeadOutput};
use geom::voxel::Grid;

fn scene() -> (Grid, Vec<bool>) {
    let grid = Grid {
        origin: [0.0, 0.0, 0.0],
        voxel: 0.01,
        dims: [40, 40, 30],
    };
    let blocked: Vec<bool> = (0..grid.len())
        .map(|n| {
            let [i, j, k] = grid.ijk(n);
            k == 0 || ((15..25).contains(&i) && (15..25).contains(&j) && k < 15)
        })
        .collect();
    (grid, blocked)
}

/// The evaluator's ρ̂ at `p` against the tape's, and its gradient against central differences
/// of the tape's; returns the gradient.
fn assert_evaluator_is_the_tape_and_its_gradient_finite_differences(
    head: &Clearance,
    p: [f32; 3],
) -> [f32; 3] {
    let (v, g) = head.eval().value_grad(&p);
    let tape = head.values(&[p])[0];
    assert!((v - tape).abs() < 1e-5, "{v} vs {tape}");
    let h = 1e-3f32;
    for j in 0..3 {
        let (mut a, mut b) = (p, p);
        a[j] += h;
        b[j] -= h;
        let fd = (head.values(&[a])[0] - head.values(&[b])[0]) / (2.0 * h);
        assert!(
            (fd - g[j]).abs() < 2e-2 * (1.0 + fd.abs()),
            "axis {j}: {fd} vs {}",
            g[j]
        );
    }
    g
}

#[test]
fn signed_distance_is_the_distance_to_the_box_faces() {
    let (grid, blocked) = scene();
    let sdf = signed_distance(&blocked, &grid);
    // 5 voxels beside the box face at i = 24 (face at 24.5), well above the floor.
    let n = grid.idx(30, 20, 8);
    assert!((sdf[n] - 0.055).abs() < 1e-6, "{}", sdf[n]);
    assert!(sdf[grid.idx(20, 20, 5)] < 0.0);
}

#[test]
fn the_head_predicts_clearance_and_repels() {
    let (grid, blocked) = scene();
    let cfg = ClearanceConfig {
        width: 32,
        steps: 400,
        batch: 512,
        val_points: 2000,
        ..Default::default()
    };
    let (head, rep) = fit(&cfg, &grid, &blocked, [0.2, 0.2, 0.15], &|| Ok(())).unwrap();
    eprintln!("{rep:?}");
    assert!(rep.rmse_after < 0.5 * rep.rmse_before, "{rep:?}");
    assert!(rep.rmse_after < 0.12, "{rep:?}");
    assert!(
        rep.near_recall > 0.85 && rep.far_specificity > 0.85,
        "{rep:?}"
    );
    // The evaluator against the tape, and its gradient against finite differences.
    let p = [0.29f32, 0.21, 0.09];
    let g = assert_evaluator_is_the_tape_and_its_gradient_finite_differences(&head, p);
    // Beside the box's +x face, −∇ρ̂ points away from it (+x).
    assert!(g[0] < 0.0 && g[0].abs() > g[1].abs(), "{g:?}");
    // Stale config: a wrong width is refused with the file named.
    let bytes = field::clearance::to_safetensors(&head).unwrap();
    let err = field::clearance::from_safetensors(
        &ClearanceConfig {
            width: 16,
            ..cfg.clone()
        },
        [0.2, 0.2, 0.15],
        &bytes,
        "x/clearance.safetensors",
    )
    .unwrap_err();
    assert!(
        format!("{err:#}").contains("x/clearance.safetensors"),
        "{err:#}"
    );
}

#[test]
fn a_distance_head_reads_exactly_zero_beyond_d_max_and_its_gradient_is_its_finite_differences() {
    let (grid, blocked) = scene();
    let cfg = ClearanceConfig {
        d_max: 0.05,
        width: 32,
        steps: 600,
        batch: 512,
        val_points: 2000,
        output: HeadOutput::Distance,
        ..Default::default()
    };
    let (head, rep) = fit(&cfg, &grid, &blocked, [0.2, 0.2, 0.15], &|| Ok(())).unwrap();
    eprintln!("{rep:?}");
    assert!(
        rep.near_recall > 0.85 && rep.far_specificity > 0.85,
        "{rep:?}"
    );
    assert!(rep.distance_mae_in_band < 0.01, "{rep:?}");
    // Far from the box and the floor (sdf ≥ 9 cm): ρ̂ and its gradient are exactly 0.
    let ev = head.eval();
    for p in [[0.05f32, 0.05, 0.2], [0.35, 0.3, 0.25], [0.2, 0.2, 0.27]] {
        let (v, g) = ev.value_grad(&p);
        assert!(v == 0.0 && g == [0.0; 3], "{p:?}: {v} {g:?}");
        assert_eq!(head.values(&[p])[0], 0.0);
    }
    // In the band, 2.5 cm off the box's +x face: the tape's value and finite differences.
    let p = [0.27f32, 0.2, 0.09];
    let v = ev.value_grad(&p).0;
    assert!(v > 0.05 && v < 0.6, "{v}");
    let g = assert_evaluator_is_the_tape_and_its_gradient_finite_differences(&head, p);
    assert!(g[0] < 0.0 && g[0].abs() > g[1].abs(), "{g:?}");
}

#[test]
fn a_fit_told_to_stop_ends_within_a_hundred_steps_with_the_error_it_was_given() {
    let (grid, blocked) = scene();
    let cfg = ClearanceConfig {
        width: 16,
        steps: 10_000,
        batch: 64,
        val_points: 100,
        ..Default::default()
    };
    let asked = std::sync::atomic::AtomicUsize::new(0);
    let go_on = || {
        let n = asked.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        if n < 3 {
            Ok(())
        } else {
            anyhow::bail!("stopped by the test")
        }
    };
    let err = fit(&cfg, &grid, &blocked, [0.2, 0.2, 0.15], &go_on).unwrap_err();
    assert_eq!(err.to_string(), "stopped by the test");
    // Asked after steps 100, 200 and 300: the third answer ended it.
    assert_eq!(asked.load(std::sync::atomic::Ordering::Relaxed), 3);
}
