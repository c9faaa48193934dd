//! Training on a synthetic two-view dataset: losses are finite and fall, NaN inputs stop with an
//! error naming the step and the term, weights round-trip through safetensors, and the same
//! seed gives bit-identical weights with 1 and 2 threads.

use field::model::{GraspBuffer, Model, ModelConfig};
use field::train::{train, Dataset, TrainConfig, View};
use geom::camera::Camera;
use nalgebra::Point3;

fn dataset() -> Dataset {
    let views = (0..4)
        .map(|i| {
            let a = i as f64 * 1.6;
            let cam = Camera::look_at(
                Point3::new(0.6 + 0.5 * a.cos(), 0.5 * a.sin(), 0.4),
                Point3::new(0.6, 0.0, 0.05),
                12,
                12,
                50.0,
            )
            .unwrap();
            let n = 12 * 12;
            let rgb = (0..n * 3)
                .map(|k| ((k * 37 + i * 11) % 100) as f32 / 100.0)
                .collect();
            let grad = (0..n * 2)
                .map(|k| (((k * 13) % 7) as f32 - 3.0) * 10.0)
                .collect();
            View {
                cam,
                rgb,
                grad,
                goal_centroid: Some((6.0, 6.0)),
            }
        })
        .collect();
    Dataset {
        views,
        near: 0.2,
        far: 1.0,
    }
}

fn grasp() -> GraspBuffer {
    GraspBuffer {
        x: [0.6, 0.0, 0.05],
        rot: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        o_c: [0.0, 0.0, -0.045],
        o_l: [0.0, 0.045, 0.0],
        o_r: [0.0, -0.045, 0.0],
    }
}

fn small() -> (ModelConfig, TrainConfig) {
    let m = ModelConfig {
        width: 16,
        depth: 2,
        psi_width: 16,
        psi_depth: 2,
        features: 4,
        colour_width: 8,
        centre: [0.6, 0.0, 0.05],
        ..Default::default()
    };
    let t = TrainConfig {
        steps: 30,
        rays: 32,
        samples: 8,
        topk: 2,
        poses: 32,
        log_every: 10,
        val_poses: 64,
        holdout_every: 4,
        lr: 3e-3,
        ..Default::default()
    };
    (m, t)
}

#[test]
fn losses_fall_and_report_is_complete() {
    let (mc, tc) = small();
    let mut m = Model::new(mc, grasp(), 1).unwrap();
    let r = train(&mut m, &dataset(), &tc, &mut |_, _, _| Ok(())).unwrap();
    let total = &r.total;
    assert_eq!(total.len(), 3);
    assert!(total.iter().all(|x| x.is_finite()));
    assert!(total[2] < total[0], "total loss should fall: {total:?}");
    for term in ["c", "g", "pot", "mag", "align", "bowl", "basin", "stat"] {
        assert_eq!(r.curves[term].len(), 3, "{term}");
    }
    assert!(r.psnr_val.is_finite() && r.grad_alignment.is_finite());
    assert_eq!(r.val_views, vec![3]);
}

#[test]
fn nan_input_stops_with_the_step_and_term() {
    let (mc, tc) = small();
    let mut m = Model::new(mc, grasp(), 1).unwrap();
    let mut d = dataset();
    for v in &mut d.views {
        v.rgb.iter_mut().for_each(|x| *x = f32::NAN);
    }
    let e = train(&mut m, &d, &tc, &mut |_, _, _| Ok(())).expect_err("NaN must stop training");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("step 0") && msg.contains("L_c") && msg.contains("NaN"),
        "{msg}"
    );
}

#[test]
fn safetensors_round_trip() {
    let (mc, tc) = small();
    let mut m = Model::new(mc.clone(), grasp(), 1).unwrap();
    train(
        &mut m,
        &dataset(),
        &TrainConfig { steps: 3, ..tc },
        &mut |_, _, _| Ok(()),
    )
    .unwrap();
    let bytes = m.to_safetensors().unwrap();
    let mut m2 = Model::new(mc.clone(), grasp(), 99).unwrap();
    assert_ne!(m2.ps.mats, m.ps.mats);
    m2.load_safetensors(&bytes, "model.safetensors").unwrap();
    assert_eq!(m2.ps.mats, m.ps.mats);
    // Names and shapes as documented.
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(
        st.tensor("psi.0.weight").unwrap().shape(),
        [autodiff::nn::encoding_dim(6), 16]
    );
    assert_eq!(st.tensor("density.2.bias").unwrap().shape(), [1, 5]);
    // A wrong shape is an error naming the tensor.
    let other = Model::new(ModelConfig { psi_width: 8, ..mc }, grasp(), 1).unwrap();
    let mut m3 = Model::new(small().0, grasp(), 1).unwrap();
    let e = m3
        .load_safetensors(&other.to_safetensors().unwrap(), "x.safetensors")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("x.safetensors") && e.contains("psi.0.weight"),
        "{e}"
    );
}

#[test]
fn same_seed_same_weights_with_one_and_two_threads() {
    let (mc, tc) = small();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut m = Model::new(mc.clone(), grasp(), 1).unwrap();
            train(
                &mut m,
                &dataset(),
                &TrainConfig {
                    steps: 5,
                    ..tc.clone()
                },
                &mut |_, _, _| Ok(()),
            )
            .unwrap();
            m.to_safetensors().unwrap()
        })
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn se3_gradients_match_finite_differences_of_phi() {
    // ∇_x φ and ∇_r φ (world rotation vector) of the three-point potential against central
    // differences of φ itself.
    use autodiff::Tape;
    use nalgebra::{Rotation3, Vector3};
    let (mc, _) = small();
    let m = Model::new(mc, grasp(), 3).unwrap();
    let x = [0.55f32, 0.05, 0.2];
    let r0 = Rotation3::from_euler_angles(0.3, -0.2, 0.5);
    let rot = |r: &Rotation3<f64>| -> [[f32; 3]; 3] {
        std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)] as f32))
    };
    let eval = |x: [f32; 3], r: &Rotation3<f64>| {
        let mut t = Tape::new();
        let vars = m.ps.bind(&mut t);
        let e = m.se3(&mut t, &vars, &[x], &[rot(r)]);
        let gx: [f32; 3] = std::array::from_fn(|j| t.val(e.gx[j]).d[0]);
        let gr: [f32; 3] = std::array::from_fn(|j| t.val(e.gr[j]).d[0]);
        (t.val(e.phi).d[0] as f64, gx, gr)
    };
    let (_, gx, gr) = eval(x, &r0);
    let h = 1e-3;
    for j in 0..3 {
        let mut xp = x;
        xp[j] += h as f32;
        let mut xm = x;
        xm[j] -= h as f32;
        let fd = (eval(xp, &r0).0 - eval(xm, &r0).0) / (2.0 * h);
        assert!(
            (fd - gx[j] as f64).abs() < 2e-2 * (1.0 + fd.abs()),
            "∇x[{j}]: {} vs {fd}",
            gx[j]
        );
        let mut axis = Vector3::zeros();
        axis[j] = h;
        let rp = Rotation3::new(axis) * r0;
        let rm = Rotation3::new(-axis) * r0;
        let fd = (eval(x, &rp).0 - eval(x, &rm).0) / (2.0 * h);
        assert!(
            (fd - gr[j] as f64).abs() < 2e-2 * (1.0 + fd.abs()),
            "∇r[{j}]: {} vs {fd}",
            gr[j]
        );
    }
}

#[test]
fn every_loss_term_matches_finite_differences_in_the_potential_weights() {
    use field::train::{loss_and_grads, Weights};
    let (mc, tc) = small();
    let d = dataset();
    let zero = Weights {
        c: 0.0,
        g: 0.0,
        pot: 0.0,
        mag: 0.0,
        align: 0.0,
        bowl: 0.0,
        mv: 0.0,
        basin: 0.0,
        stat: 0.0,
    };
    let cases: Vec<(&str, Weights, bool)> = vec![
        (
            "L_c",
            Weights {
                c: 1.0,
                ..zero.clone()
            },
            false,
        ),
        (
            "L_g",
            Weights {
                g: 1.0,
                ..zero.clone()
            },
            false,
        ),
        (
            "L_pot",
            Weights {
                pot: 1.0,
                ..zero.clone()
            },
            false,
        ),
        (
            "L_mag",
            Weights {
                mag: 1.0,
                ..zero.clone()
            },
            false,
        ),
        (
            "L_align",
            Weights {
                align: 1.0,
                ..zero.clone()
            },
            false,
        ),
        (
            "L_bowl",
            Weights {
                bowl: 1.0,
                ..zero.clone()
            },
            false,
        ),
        (
            "L_mv",
            Weights {
                mv: 1.0,
                ..zero.clone()
            },
            true,
        ),
        (
            "L_basin",
            Weights {
                basin: 1.0,
                ..zero.clone()
            },
            false,
        ),
        (
            "L_stat",
            Weights {
                stat: 1.0,
                ..zero.clone()
            },
            false,
        ),
    ];
    for (name, w, pos_only) in cases {
        // L_mag is a hinge below γ_min: raise γ_min so that it is active. w_aniso is a constant
        // by design (computed from detached gradients), so the check runs with β = 0.
        let tc = TrainConfig {
            weights: w,
            gamma_min: 50.0,
            beta_aniso: 0.0,
            ..tc.clone()
        };
        let m = Model::new(
            ModelConfig {
                position_only: pos_only,
                ..mc.clone()
            },
            grasp(),
            5,
        )
        .unwrap();
        let (_, an) = loss_and_grads(&m, &d, &tc, 7).unwrap();
        let mut checked = 0;
        for (k, pname) in m.ps.names.iter().enumerate() {
            let want = if name == "L_c" {
                pname.starts_with("density") || pname.starts_with("colour")
            } else {
                pname.starts_with("psi")
            };
            if !want {
                continue;
            }
            for i in (0..m.ps.mats[k].d.len()).step_by(17).take(4) {
                let h = 2e-3f32;
                let mut mp = Model::new(
                    ModelConfig {
                        position_only: pos_only,
                        ..mc.clone()
                    },
                    grasp(),
                    5,
                )
                .unwrap();
                mp.ps.mats[k].d[i] += h;
                let lp = loss_and_grads(&mp, &d, &tc, 7).unwrap().0 as f64;
                mp.ps.mats[k].d[i] -= 2.0 * h;
                let lm = loss_and_grads(&mp, &d, &tc, 7).unwrap().0 as f64;
                let fd = (lp - lm) / (2.0 * h as f64);
                let g = an[k].d[i] as f64;
                assert!(
                    (fd - g).abs() < 3e-2 * (1.0 + fd.abs().max(g.abs())),
                    "{name}: {pname}[{i}]: analytic {g}, finite difference {fd}"
                );
                checked += 1;
            }
        }
        assert!(checked >= 8, "{name}: only {checked} parameters checked");
    }
}

#[test]
fn fused_evaluator_matches_the_tape() {
    use autodiff::Tape;
    let (mc, _) = small();
    let m = Model::new(mc, grasp(), 11).unwrap();
    let ev = field::eval::PsiEval::new(&m);
    let rot = [[0.8f32, -0.6, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 1.0]];
    for x in [[0.6f32, 0.0, 0.1], [0.3, -0.2, 0.4], [0.9, 0.3, 0.05]] {
        let mut t = Tape::new();
        let vars = m.ps.bind(&mut t);
        let e = m.se3(&mut t, &vars, &[x], &[rot]);
        let (phi, gx, gr) = ev.se3(&x, &rot);
        assert!((phi - t.val(e.phi).d[0]).abs() < 1e-4 * (1.0 + phi.abs()));
        for j in 0..3 {
            assert!(
                (gx[j] - t.val(e.gx[j]).d[0]).abs() < 1e-4 * (1.0 + gx[j].abs()),
                "gx"
            );
            assert!(
                (gr[j] - t.val(e.gr[j]).d[0]).abs() < 1e-4 * (1.0 + gr[j].abs()),
                "gr"
            );
        }
    }
}

#[test]
fn rendering_weights_telescope_and_match_finite_differences() {
    use autodiff::{Mat, Tape};
    // Two rays of four samples; densities as the field would give them.
    let sigma: Vec<f32> = vec![0.1, 2.0, 0.5, 3.0, 1.2, 0.0, 4.0, 0.3];
    let (n, dt) = (4, 0.3f32);
    let weights = |s: &[f32]| -> Vec<f32> {
        let mut t = Tape::new();
        let v = t.leaf(Mat::from_vec(s.len(), 1, s.to_vec()));
        let w = field::train::rendering_weights(&mut t, v, n, dt);
        t.val(w).d.clone()
    };
    // Independent truth: the weights of a ray sum to 1 − exp(−Σ σ dt) (they telescope).
    let w = weights(&sigma);
    for ray in 0..2 {
        let sum: f32 = w[ray * n..(ray + 1) * n].iter().sum();
        let total: f32 = sigma[ray * n..(ray + 1) * n].iter().sum::<f32>() * dt;
        assert!(
            (sum - (1.0 - (-total).exp())).abs() < 1e-6,
            "ray {ray}: {sum}"
        );
    }
    // The tape's gradient of Σ c_i w_i against central differences.
    let c: Vec<f32> = (0..sigma.len()).map(|i| 0.3 + 0.1 * i as f32).collect();
    let mut t = Tape::new();
    let v = t.leaf(Mat::from_vec(sigma.len(), 1, sigma.clone()));
    let w = field::train::rendering_weights(&mut t, v, n, dt);
    let cv = t.leaf(Mat::from_vec(c.len(), 1, c.clone()));
    let prod = t.mul(w, cv);
    let loss = t.sum(prod);
    let g = t.backward(loss).get(v).unwrap().d.clone();
    let f = |s: &[f32]| -> f64 { weights(s).iter().zip(&c).map(|(a, b)| (a * b) as f64).sum() };
    for i in 0..sigma.len() {
        let h = 1e-3;
        let (mut p, mut m) = (sigma.clone(), sigma.clone());
        p[i] += h;
        m[i] -= h;
        let fd = (f(&p) - f(&m)) / (2.0 * h as f64);
        assert!(
            (fd - g[i] as f64).abs() < 2e-3,
            "σ[{i}]: tape {}, finite difference {fd}",
            g[i]
        );
    }
}

#[test]
fn a_collinear_gripper_point_set_is_refused_by_name_unless_it_is_the_papers() {
    use field::model::GripperPoints;
    let (mc, _) = small();
    let collinear = GraspBuffer {
        o_c: [0.0; 3],
        ..grasp()
    };
    assert_eq!(collinear.blind_axis(), Some([0.0, 1.0, 0.0]));
    assert_eq!(grasp().blind_axis(), None);
    let err = Model::new(mc.clone(), collinear.clone(), 1)
        .err()
        .expect("a collinear set with palm_and_tips is refused");
    let msg = format!("{err:#}");
    assert!(
        msg.contains("collinear") && msg.contains("o_c") && msg.contains("[0.0, 1.0, 0.0]"),
        "{msg}"
    );
    // The paper's set, asked for by name, is built (its stage warns).
    let paper = ModelConfig {
        points: GripperPoints::TcpAndTips,
        ..mc
    };
    assert!(Model::new(paper, collinear, 1).is_ok());
}

#[test]
fn palm_and_tips_points_are_centred_on_the_tcp_and_span_a_plane() {
    use field::model::GripperPoints;
    let pts = GripperPoints::PalmAndTips.offsets([0.0, 0.045, 0.0], [0.0, -0.045, 0.0]);
    for j in 0..3 {
        let c: f32 = pts.iter().map(|p| p[j]).sum();
        assert!(c.abs() < 1e-7, "centroid axis {j}: {c}");
    }
    // The tips keep their spacing; the palm sits 0.6 w behind their line.
    assert!((pts[1][1] - pts[2][1] - 0.09).abs() < 1e-7);
    assert!((pts[1][2] - pts[0][2] - 0.054).abs() < 1e-6, "{pts:?}");
    let tcp = GripperPoints::TcpAndTips.offsets([0.0, 0.045, 0.0], [0.0, -0.045, 0.0]);
    assert_eq!(tcp[0], [0.0; 3]);
}

/// The largest distance between a point set turned by `r` and the set itself, matched as well
/// as any relabelling of the points can (0 when the turn maps the set onto itself).
fn mismatch_under(r: &nalgebra::Rotation3<f64>, pts: &[[f32; 3]; 3]) -> f64 {
    use nalgebra::Vector3;
    let v: Vec<Vector3<f64>> = pts
        .iter()
        .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    perms
        .iter()
        .map(|p| {
            (0..3)
                .map(|k| (r * v[k] - v[p[k]]).norm())
                .fold(0.0, f64::max)
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn the_scalene_points_make_a_3_4_5_triangle_on_the_tcp_that_no_half_turn_maps_onto_itself() {
    use field::model::GripperPoints;
    use nalgebra::{Rotation3, Vector3};
    let (o_l, o_r) = ([0.0, 0.045, 0.0], [0.0, -0.045, 0.0]);
    let pts = GripperPoints::Scalene.offsets(o_l, o_r);
    for j in 0..3 {
        let c: f32 = pts.iter().map(|p| p[j]).sum();
        assert!(c.abs() < 1e-7, "centroid axis {j}: {c}");
    }
    let d = |a: usize, b: usize| {
        (0..3)
            .map(|j| (pts[a][j] - pts[b][j]).powi(2))
            .sum::<f32>()
            .sqrt()
    };
    // palm–o_l 0.6 w, palm–o_r 0.8 w, the tips w = 9 cm apart.
    assert!((d(0, 1) - 0.054).abs() < 1e-6, "{}", d(0, 1));
    assert!((d(0, 2) - 0.072).abs() < 1e-6, "{}", d(0, 2));
    assert!((d(1, 2) - 0.09).abs() < 1e-6, "{}", d(1, 2));
    // The half turn about the approach axis maps palm_and_tips onto itself (the tips swap);
    // no turn by 180° about any axis — nor by 90° — maps the scalene set onto itself.
    let half_z = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
    let symmetric = GripperPoints::PalmAndTips.offsets(o_l, o_r);
    assert!(mismatch_under(&half_z, &symmetric) < 1e-7);
    let mut rng = geom::rng::Rng::new(7);
    for i in 0..500 {
        let axis = nalgebra::Unit::new_normalize(rng.unit_vector());
        let angle = if i % 2 == 0 {
            std::f64::consts::PI
        } else {
            std::f64::consts::FRAC_PI_2
        };
        let r = Rotation3::from_axis_angle(&axis, angle);
        assert!(mismatch_under(&r, &pts) > 0.01, "{axis:?} {angle}");
    }
}

/// ψ of [`field::model::BasinShape::Wells`], written here from its definition:
/// −Σ_k exp(−|p − t_k|² / 2σ²) over the points' places t_k at the grasp.
fn wells_psi(g: &GraspBuffer, p: [f64; 3]) -> f64 {
    let (places, sigma) = g.wells();
    places
        .iter()
        .map(|t| {
            let d2: f64 = (0..3).map(|j| (p[j] - t[j] as f64).powi(2)).sum();
            -(-d2 / (2.0 * (sigma as f64).powi(2))).exp()
        })
        .sum()
}

/// Σ_k ψ(x* + R o_k) for `psi`, at x* turned from q* by `r` (tool frame).
fn phi_at_goal(
    g: &GraspBuffer,
    r: &nalgebra::Rotation3<f64>,
    psi: impl Fn([f64; 3]) -> f64,
) -> f64 {
    let rot = nalgebra::Matrix3::from_fn(|i, j| g.rot[i][j] as f64);
    g.offsets()
        .iter()
        .map(|o| {
            let o = nalgebra::Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64);
            let p =
                nalgebra::Vector3::new(g.x[0] as f64, g.x[1] as f64, g.x[2] as f64) + rot * (r * o);
            psi([p.x, p.y, p.z])
        })
        .sum()
}

#[test]
fn the_wells_direction_is_the_descent_of_three_wells_and_only_a_scalene_set_is_lowest_at_q_star_alone(
) {
    use field::model::{BasinShape, GripperPoints};
    use nalgebra::{Rotation3, Vector3};
    let (o_l, o_r) = ([0.0, 0.045, 0.0], [0.0, -0.045, 0.0]);
    let buffer = |points: GripperPoints| {
        let [o_c, o_l, o_r] = points.offsets(o_l, o_r);
        GraspBuffer {
            o_c,
            o_l,
            o_r,
            ..grasp()
        }
    };
    let scalene = buffer(GripperPoints::Scalene);
    // The direction the basin loss asks of ∇ψ is that of the wells' gradient, by central
    // differences, at points around x*.
    let mut rng = geom::rng::Rng::new(3);
    for _ in 0..200 {
        let p: [f32; 3] = std::array::from_fn(|j| scalene.x[j] + 0.05 * rng.normal() as f32);
        let dir = scalene.basin_directions(BasinShape::Wells, &[p])[0];
        let h = 1e-5;
        let grad: [f64; 3] = std::array::from_fn(|j| {
            let mut a = p.map(f64::from);
            let mut b = a;
            a[j] += h;
            b[j] -= h;
            (wells_psi(&scalene, a) - wells_psi(&scalene, b)) / (2.0 * h)
        });
        let n = grad.iter().map(|v| v * v).sum::<f64>().sqrt();
        if n < 1e-3 {
            continue; // far out in every well's tail: the direction is the nearest well's
        }
        let cos: f64 = (0..3).map(|j| dir[j] as f64 * grad[j] / n).sum();
        assert!(cos > 0.999, "at {p:?}: cos {cos}");
    }
    // At x*, φ of the wells is lower at q* than at every half turn about a tool axis for the
    // scalene set (a global minimum, not the only local one: descended from a half turn, φ
    // settles near it with two points in wells); palm_and_tips has the same φ at the half
    // turn about z as at q*.
    let id = Rotation3::identity();
    let half = |axis: Vector3<f64>| {
        Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), std::f64::consts::PI)
    };
    let at = |g: &GraspBuffer, r: &Rotation3<f64>| phi_at_goal(g, r, |p| wells_psi(g, p));
    for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
        assert!(
            at(&scalene, &half(axis)) > at(&scalene, &id) + 0.3,
            "scalene, half turn about {axis:?}"
        );
    }
    let symmetric = buffer(GripperPoints::PalmAndTips);
    assert!((at(&symmetric, &half(Vector3::z())) - at(&symmetric, &id)).abs() < 1e-9);
    // The bowl is even about x*: for any planar set through the TCP, the half turn about the
    // plane's normal (tool x) maps every point to its opposite and leaves φ at x* unchanged.
    let a = scalene.basin_stiffness();
    let bowl = |p: [f64; 3]| {
        let d: [f64; 3] = std::array::from_fn(|j| p[j] - scalene.x[j] as f64);
        (0..3)
            .map(|i| (0..3).map(|j| d[i] * a[i][j] as f64 * d[j]).sum::<f64>())
            .sum::<f64>()
    };
    let bowl_at = |r: &Rotation3<f64>| phi_at_goal(&scalene, r, bowl);
    assert!((bowl_at(&half(Vector3::x())) - bowl_at(&id)).abs() < 1e-9);
}

#[test]
fn a_train_or_model_config_out_of_range_is_refused_naming_the_field() {
    use field::train::Weights;
    assert!(TrainConfig::default().validate("train").is_ok());
    assert!(ModelConfig::default().validate().is_ok());
    let d = TrainConfig::default;
    let cases: Vec<(&str, TrainConfig)> = vec![
        (
            "train.steps must be at least 1",
            TrainConfig { steps: 0, ..d() },
        ),
        (
            "train.topk must be in 1..=samples (32)",
            TrainConfig { topk: 33, ..d() },
        ),
        (
            "train.holdout_every must be at least 2",
            TrainConfig {
                holdout_every: 1,
                ..d()
            },
        ),
        (
            "train.lr must be finite and positive",
            TrainConfig {
                lr: f32::NAN,
                ..d()
            },
        ),
        (
            "train.weights.basin must be finite and non-negative",
            TrainConfig {
                weights: Weights {
                    basin: -1.0,
                    ..Weights::default()
                },
                ..d()
            },
        ),
        (
            "train.sample_rot_radius must be in (0, π]",
            TrainConfig {
                sample_rot_radius: 4.0,
                ..d()
            },
        ),
        (
            "train.local_fraction must be in [0, 1]",
            TrainConfig {
                local_fraction: 1.5,
                ..d()
            },
        ),
    ];
    for (message, cfg) in cases {
        let e = cfg.validate("train").expect_err(message).to_string();
        assert!(e.starts_with(message), "{e}");
    }
    let m = ModelConfig::default;
    for (message, cfg) in [
        ("width must be at least 1", ModelConfig { width: 0, ..m() }),
        (
            "levels must be at most 12",
            ModelConfig { levels: 13, ..m() },
        ),
        (
            "psi_scale must be finite and positive",
            ModelConfig {
                psi_scale: 0.0,
                ..m()
            },
        ),
    ] {
        let e = cfg.validate().expect_err(message).to_string();
        assert!(e.starts_with(message), "{e}");
    }
}
