//! The distillation's orientation terms (beyond the paper; docs/method.md §5): the orientation
//! basin at the grasp, the turn term and the stillness term, each shaping ∇_r φ where the
//! position terms leave it free.

use autodiff::{Tape, Var};
use geom::checks::{at_least, non_negative, require};
use geom::rng::Rng;
use nalgebra::{Unit, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::eval::rot_f32;
use crate::goal::{dot_and_norm, mean_one_minus_cos, q_star};
use crate::model::Model;

/// The orientation basin (beyond the paper; docs/method.md §5): at x* itself, poses turned
/// from q* by up to `radius_rad` about random axes, with 1 − cos(∇_r φ, r̂) as the loss, so that
/// descent in orientation leads back to q* from every side. The goal losses sample x and q
/// together (x within 5 cm, q within 0.7 rad), where a few degrees of orientation weigh little
/// against the position offset in the target direction [x* − x; −s r]: fits left φ's
/// orientation minimum 4–9° off q* on some scenes (orange8, clutter).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct OrientConfig {
    /// Weight of the term (0: off).
    pub weight: f32,
    /// Largest turn from q* of its poses (rad).
    pub radius_rad: f32,
    /// Poses per mini-batch.
    pub poses: usize,
}

impl Default for OrientConfig {
    fn default() -> Self {
        OrientConfig {
            weight: 50.0,
            ..OrientConfig::off()
        }
    }
}

impl OrientConfig {
    /// The term off (weight 0: no draws), as distillation was before it. The distill stage's
    /// key leaves `orient` out at exactly this value, so its fields stay as they are.
    pub fn off() -> Self {
        OrientConfig {
            weight: 0.0,
            radius_rad: 0.3,
            poses: 64,
        }
    }

    /// Ranges serde cannot check: every field, the first one out of range named.
    pub fn validate(&self) -> anyhow::Result<()> {
        let name = |field: &str| format!("distill.orient.{field}");
        non_negative(&name("weight"), self.weight as f64)?;
        let r = self.radius_rad;
        let pi = std::f32::consts::PI;
        require(r > 0.0 && r <= pi, &name("radius_rad"), "in (0, π]", r)?;
        at_least(&name("poses"), self.poses, 1)
    }
}

/// The orientation-basin term (see [`OrientConfig`]); None when its weight is 0 (no draws, so
/// the random stream is the one before it existed) or in position-only mode.
pub(crate) fn orient_term(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    cfg: &OrientConfig,
    twins: &[nalgebra::Matrix3<f64>],
    rng: &mut Rng,
) -> Option<Var> {
    if cfg.weight == 0.0 || model.cfg.position_only {
        return None;
    }
    let qs = q_star(model);
    let mut rots = Vec::with_capacity(cfg.poses);
    let mut axes = Vec::with_capacity(cfg.poses);
    for _ in 0..cfg.poses {
        let axis = rng.unit_vector();
        // Not at q* itself, where ∇_r φ vanishes and has no direction to teach.
        let angle = (0.05 + 0.95 * rng.uniform()) * cfg.radius_rad as f64;
        let q = UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), angle) * qs;
        rots.push(rot_f32(&q));
        axes.push([axis.x as f32, axis.y as f32, axis.z as f32]);
    }
    // With twins, each pose leads back to the nearest of q* and its twins.
    if !twins.is_empty() {
        axes = turn_directions(&rots, &model.grasp.rot, twins);
    }
    let xs = vec![model.grasp.x; cfg.poses];
    let ev = model.se3(t, vars, &xs, &rots);
    // φ rises along r at a minimum: ∇_r φ leans along +r̂ (the goal losses' sign).
    let (dot, norm) = dot_and_norm(t, ev.gr, &axes);
    Some(mean_one_minus_cos(t, dot, norm))
}

/// The turn term (see the distillation's `w_turn`): mean 1 − cos(∇_r φ, r) over the poses
/// `rots`, r as [`turn_directions`] gives it.
pub(crate) fn turn_term(
    t: &mut Tape,
    gr: [Var; 3],
    rots: &[[[f32; 3]; 3]],
    r_star: &[[f32; 3]; 3],
    twins: &[nalgebra::Matrix3<f64>],
) -> Var {
    let dirs = turn_directions(rots, r_star, twins);
    let (dot, norm) = dot_and_norm(t, gr, &dirs);
    mean_one_minus_cos(t, dot, norm)
}

/// Per pose of `rots`, the unit world-frame rotation vector r to it from the nearest of q*
/// (`r_star`) and its `twins` (tool-frame half turns H: the orientations R*·H). Poses within
/// 0.05 rad of that orientation or a half turn from it, where r has no direction to teach, get
/// zero: they add a constant and no gradient.
pub(crate) fn turn_directions(
    rots: &[[[f32; 3]; 3]],
    r_star: &[[f32; 3]; 3],
    twins: &[nalgebra::Matrix3<f64>],
) -> Vec<[f32; 3]> {
    let star = nalgebra::Matrix3::from_fn(|i, j| r_star[i][j] as f64);
    let goals: Vec<nalgebra::Matrix3<f64>> = std::iter::once(star)
        .chain(twins.iter().map(|h| star * h))
        .collect();
    rots.iter()
        .map(|r| {
            let r = nalgebra::Matrix3::from_fn(|i, j| r[i][j] as f64);
            let v = goals
                .iter()
                .map(|g| {
                    nalgebra::Rotation3::from_matrix_unchecked(r * g.transpose()).scaled_axis()
                })
                .min_by(|a, b| a.norm().total_cmp(&b.norm()))
                .expect("q* is always a goal");
            let angle = v.norm();
            if (0.05..std::f64::consts::PI - 0.05).contains(&angle) {
                let u = v / angle;
                [u.x as f32, u.y as f32, u.z as f32]
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

/// The stillness term (see the distillation's `w_still`): the mean of
/// (‖∇_r φ‖ / s₀)² over up to `max_poses` of `positions` farther than `beyond_m` from x*, each
/// in a uniformly drawn orientation; None when no position is that far.
pub(crate) fn still_term(
    t: &mut Tape,
    vars: &[Var],
    model: &Model,
    positions: impl Iterator<Item = [f32; 3]>,
    mean_norm: f32,
    (beyond_m, max_poses): (f32, usize),
    rng: &mut Rng,
) -> Option<Var> {
    let x_star = model.grasp.x;
    let xs: Vec<[f32; 3]> = positions
        .filter(|x| {
            let d2: f32 = (0..3).map(|j| (x[j] - x_star[j]).powi(2)).sum();
            d2.sqrt() > beyond_m
        })
        .take(max_poses)
        .collect();
    if xs.is_empty() {
        return None;
    }
    let rots: Vec<[[f32; 3]; 3]> = xs.iter().map(|_| rot_f32(&uniform_rotation(rng))).collect();
    let ev = model.se3(t, vars, &xs, &rots);
    let mut n2: Option<Var> = None;
    for g in ev.gr {
        let b = t.mul(g, g);
        n2 = Some(n2.map_or(b, |s| t.add(s, b)));
    }
    let total = t.sum(n2.expect("3 axes"));
    Some(t.scale(total, 1.0 / (xs.len() as f32 * mean_norm * mean_norm)))
}

/// A rotation drawn uniformly (Haar): a unit quaternion of four normal draws.
pub(crate) fn uniform_rotation(rng: &mut Rng) -> UnitQuaternion<f64> {
    let q = nalgebra::Quaternion::new(rng.normal(), rng.normal(), rng.normal(), rng.normal());
    UnitQuaternion::from_quaternion(q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use autodiff::optim::Adam;

    /// A small model with a tilted grasp; its ψ is random until trained.
    fn small_model() -> Model {
        use crate::model::{GraspBuffer, ModelConfig};
        let cfg = ModelConfig {
            width: 8,
            depth: 1,
            psi_width: 32,
            psi_depth: 2,
            features: 2,
            colour_width: 4,
            centre: [0.5, 0.0, 0.2],
            ..Default::default()
        };
        let grasp = GraspBuffer {
            x: [0.5, 0.05, 0.2],
            rot: rot_f32(&UnitQuaternion::from_euler_angles(2.6, 0.4, -0.7)),
            o_c: [0.0, 0.0, -0.045],
            o_l: [0.0, 0.045, 0.0],
            o_r: [0.0, -0.045, 0.0],
        };
        Model::new(cfg, grasp, 3).unwrap()
    }

    /// 300 Adam steps on `loss` alone; its first and last values.
    fn fit(
        model: &mut Model,
        mut loss: impl FnMut(&Model, &mut Tape, &[Var]) -> Var,
    ) -> (f32, f32) {
        let mut opt = Adam::new(3e-3, &model.ps.mats);
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..300 {
            let mut t = Tape::new();
            let vars = model.ps.bind(&mut t);
            let l = loss(model, &mut t, &vars);
            last = t.val(l).d[0];
            first.get_or_insert(last);
            let g = t.backward(l);
            let grads = g.of_leaves(&vars, &model.ps.mats);
            opt.step(&mut model.ps.mats, &grads);
        }
        (first.expect("300 steps"), last)
    }

    /// φ at x*, turned from q* by `angle` about each of `axes`.
    fn phi_turned(model: &Model, axes: &[nalgebra::Vector3<f64>], angle: f64) -> Vec<f32> {
        let qs = q_star(model);
        let rots: Vec<[[f32; 3]; 3]> = axes
            .iter()
            .map(|a| {
                rot_f32(&(UnitQuaternion::from_axis_angle(&Unit::new_normalize(*a), angle) * qs))
            })
            .collect();
        let mut t = Tape::new();
        let vars = model.ps.bind(&mut t);
        let ev = model.se3(&mut t, &vars, &vec![model.grasp.x; axes.len()], &rots);
        t.val(ev.phi).d.clone()
    }

    #[test]
    fn the_orientation_basin_makes_phi_rise_on_every_turn_away_from_the_grasp() {
        let mut model = small_model();
        let cfg = OrientConfig {
            weight: 1.0,
            ..Default::default()
        };
        let mut rng = Rng::new(11);
        let axes: Vec<_> = (0..32).map(|_| rng.unit_vector()).collect();
        // Judged on φ's values, not on the gradient the term uses: a turn of 0.25 rad from q*
        // must cost more than one of 0.1 rad about the same axis.
        let rising = |m: &Model| {
            let near = phi_turned(m, &axes, 0.1);
            let far = phi_turned(m, &axes, 0.25);
            near.iter().zip(&far).filter(|(a, b)| b > a).count()
        };
        let before = rising(&model);
        let (first, last) = fit(&mut model, |m, t, vars| {
            orient_term(m, t, vars, &cfg, &[], &mut rng).expect("on")
        });
        let after = rising(&model);
        assert!(
            before < 28,
            "the random field already rose on {before} of 32 turns"
        );
        assert!(after >= 31, "{after} of 32 turns rose (before: {before})");
        assert!(last < 0.2 * first, "loss {first} -> {last}");
    }

    #[test]
    fn the_turn_term_makes_phi_rise_on_turns_away_from_the_grasp_far_from_it() {
        let mut model = small_model();
        let qs = q_star(&model);
        let mut rng = Rng::new(13);
        let x_star = model.grasp.x;
        // Poses 20–30 cm from x*, turned from q* by 0.2–1.2 rad about random axes.
        let pose = |rng: &mut Rng| {
            let u = rng.unit_vector() * (0.2 + 0.1 * rng.uniform());
            let x: [f32; 3] = std::array::from_fn(|j| x_star[j] + u[j] as f32);
            let axis = rng.unit_vector();
            (x, axis, 0.2 + rng.uniform())
        };
        // The poses' positions and rotations, each turned `extra` rad further about its axis.
        let placed = |poses: &[([f32; 3], nalgebra::Vector3<f64>, f64)], extra: f64| {
            let xs: Vec<[f32; 3]> = poses.iter().map(|p| p.0).collect();
            let rots: Vec<[[f32; 3]; 3]> = poses
                .iter()
                .map(|(_, a, angle)| {
                    let q =
                        UnitQuaternion::from_axis_angle(&Unit::new_normalize(*a), angle + extra);
                    rot_f32(&(q * qs))
                })
                .collect();
            (xs, rots)
        };
        let held_out: Vec<_> = (0..32).map(|_| pose(&mut rng)).collect();
        // Judged on φ's values, not on the gradient the term uses: 0.1 rad further from q*
        // about the same axis, at the same position, must cost more.
        let rising = |m: &Model| {
            let turned = |extra: f64| -> Vec<f32> {
                let (xs, rots) = placed(&held_out, extra);
                let mut t = Tape::new();
                let vars = m.ps.bind(&mut t);
                let ev = m.se3(&mut t, &vars, &xs, &rots);
                t.val(ev.phi).d.clone()
            };
            let (near, far) = (turned(0.0), turned(0.1));
            near.iter().zip(&far).filter(|(a, b)| b > a).count()
        };
        let before = rising(&model);
        let (first, last) = fit(&mut model, |m, t, vars| {
            let batch: Vec<_> = (0..64).map(|_| pose(&mut rng)).collect();
            let (xs, rots) = placed(&batch, 0.0);
            let ev = m.se3(t, vars, &xs, &rots);
            turn_term(t, ev.gr, &rots, &m.grasp.rot, &[])
        });
        let after = rising(&model);
        assert!(
            before < 28,
            "the random field already rose on {before} of 32 turns"
        );
        assert!(after >= 30, "{after} of 32 turns rose (before: {before})");
        assert!(last < 0.5 * first, "loss {first} -> {last}");
    }

    #[test]
    fn the_turn_term_teaches_nothing_at_q_star_or_a_half_turn_from_it() {
        let model = small_model();
        let qs = q_star(&model);
        let axis = Unit::new_normalize(nalgebra::Vector3::new(0.3, -0.5, 0.8));
        let rots: Vec<[[f32; 3]; 3]> = [0.0, 0.01, std::f64::consts::PI]
            .iter()
            .map(|a| rot_f32(&(UnitQuaternion::from_axis_angle(&axis, *a) * qs)))
            .collect();
        let xs = vec![[0.3, 0.2, 0.3]; rots.len()];
        let mut t = Tape::new();
        let vars = model.ps.bind(&mut t);
        let ev = model.se3(&mut t, &vars, &xs, &rots);
        let loss = turn_term(&mut t, ev.gr, &rots, &model.grasp.rot, &[]);
        assert_eq!(t.val(loss).d[0], 1.0);
        let g = t.backward(loss);
        let grads = g.of_leaves(&vars, &model.ps.mats);
        assert!(grads.iter().all(|g| g.d.iter().all(|v| *v == 0.0)));
    }

    #[test]
    fn the_palm_and_tips_have_one_twin_the_half_turn_about_the_approach_axis_and_a_scalene_none() {
        use crate::model::GripperPoints;
        let model = small_model();
        let twins = model.grasp.half_turn_twins();
        let rz = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(-1.0, -1.0, 1.0));
        assert_eq!(twins, vec![rz]);
        let (o_l, o_r) = ([0.0, 0.045, 0.0], [0.0, -0.045, 0.0]);
        let [o_c, l, r] = GripperPoints::Scalene.offsets(o_l, o_r);
        let scalene = crate::model::GraspBuffer {
            o_c,
            o_l: l,
            o_r: r,
            ..model.grasp.clone()
        };
        assert!(scalene.half_turn_twins().is_empty());
    }

    #[test]
    fn with_twins_a_pose_nearer_the_half_turn_is_turned_towards_it_and_one_nearer_q_star_is_not() {
        let model = small_model();
        let qs = q_star(&model);
        let r_star = nalgebra::Matrix3::from_fn(|i, j| model.grasp.rot[i][j] as f64);
        // Tool z in the world frame: turns about it are turns about the approach axis.
        let z = Unit::new_normalize(r_star.column(2).into_owned());
        let turned =
            |deg: f64| rot_f32(&(UnitQuaternion::from_axis_angle(&z, deg.to_radians()) * qs));
        let rots = [turned(150.0), turned(30.0)];
        let twins = model.grasp.half_turn_twins();
        let alone = turn_directions(&rots, &model.grasp.rot, &[]);
        let with = turn_directions(&rots, &model.grasp.rot, &twins);
        let along_z = |d: [f32; 3]| (0..3).map(|j| d[j] as f64 * z[j]).sum::<f64>();
        // 150° from q* is 30° short of its twin, the other way round.
        assert!((along_z(alone[0]) - 1.0).abs() < 1e-5, "{:?}", alone[0]);
        assert!((along_z(with[0]) + 1.0).abs() < 1e-5, "{:?}", with[0]);
        assert_eq!(alone[1], with[1]);
        assert!((along_z(with[1]) - 1.0).abs() < 1e-5);
    }

    #[test]
    fn the_stillness_term_is_the_far_poses_mean_squared_torque_over_the_slope_squared() {
        let model = small_model();
        let x = model.grasp.x;
        // Two positions within 20 cm of x*, three beyond.
        let batch: Vec<[f32; 3]> = [0.05f32, 0.15, 0.25, 0.3, 0.4]
            .iter()
            .map(|&d| [x[0] + d, x[1], x[2]])
            .collect();
        let far = (0.2, 128);
        let s0 = 0.7f32;
        let mut t = Tape::new();
        let vars = model.ps.bind(&mut t);
        let all = batch.iter().copied();
        let v = still_term(&mut t, &vars, &model, all, s0, far, &mut Rng::new(3)).unwrap();
        // By hand: the same three far positions in the same draws of orientation.
        let mut rng = Rng::new(3);
        let xs: Vec<_> = batch[2..].to_vec();
        let rots: Vec<_> = xs
            .iter()
            .map(|_| rot_f32(&uniform_rotation(&mut rng)))
            .collect();
        let ev = model.se3(&mut t, &vars, &xs, &rots);
        let torque2 = |i: usize| (0..3).map(|j| t.val(ev.gr[j]).d[i].powi(2)).sum::<f32>();
        let want = (0..3).map(torque2).sum::<f32>() / (3.0 * s0 * s0);
        let got = t.val(v).d[0];
        assert!(
            (got - want).abs() <= 1e-5 * want.abs().max(1e-6),
            "{got} vs {want}"
        );
        // No position that far: no term.
        let near = batch[..2].iter().copied();
        assert!(still_term(&mut t, &vars, &model, near, s0, far, &mut rng).is_none());
    }

    #[test]
    fn the_orientation_basin_off_draws_nothing_and_is_refused_out_of_range_by_name() {
        let model = small_model();
        let mut rng = Rng::new(5);
        let mut t = Tape::new();
        let vars = model.ps.bind(&mut t);
        let off = OrientConfig::off();
        assert!(orient_term(&model, &mut t, &vars, &off, &[], &mut rng).is_none());
        assert_eq!(rng.uniform(), Rng::new(5).uniform(), "the stream moved");
        for (bad, field) in [
            (
                OrientConfig {
                    weight: -1.0,
                    ..off.clone()
                },
                "orient.weight",
            ),
            (
                OrientConfig {
                    weight: f32::NAN,
                    ..off.clone()
                },
                "orient.weight",
            ),
            (
                OrientConfig {
                    radius_rad: 0.0,
                    ..off.clone()
                },
                "orient.radius_rad",
            ),
            (
                OrientConfig {
                    radius_rad: 4.0,
                    ..off.clone()
                },
                "orient.radius_rad",
            ),
            (
                OrientConfig {
                    poses: 0,
                    ..off.clone()
                },
                "orient.poses",
            ),
        ] {
            let err = bad.validate().unwrap_err().to_string();
            assert!(err.contains(field), "{err}");
        }
    }
}
