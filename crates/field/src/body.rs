//! The body term (beyond the paper; docs/method.md §5): the gripper's body, not its TCP alone,
//! kept out of the hull by the field's own descent. The field's three points and D are the
//! TCP's; the capsule from the flange to the TCP is nowhere in them, so a descent may turn the
//! gripper while the TCP slides past an obstacle and swing the capsule into it. As CHOMP's body
//! points, points along that capsule carry the obstacles' distance: wherever one of them is
//! within `margin_m` of touching, the descent step −∇φ must not move it closer.
//!
//! A descent step moves the pose by (−α ∇ₓφ, −β ∇_r φ) (α, β the planner's position and
//! rotation rates), and a body point a from the TCP (world frame) by −α ∇ₓφ − β ∇_r φ × a; its
//! approach along the outward normal n is α (∇ₓφ·n + ρ ∇_r φ·(a × n)), ρ = β/α. The term is the
//! mean over the batch poses of Σ_k max(0, (∇ₓφ·n_k + ρ ∇_r φ·(a_k × n_k))/s₀ + push·(1 −
//! c_k/margin))² over the near points k, c_k their clearance: with `push` 0 a near point must
//! not approach; above it, it must move away the faster the closer it is.

use autodiff::{Tape, Var};
use geom::checks::{at_least, non_negative, positive};
use geom::voxel::{gradient, trilinear};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::goal::col;
use crate::navfield::NavField;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct BodyConfig {
    /// Weight of the term (0: off).
    pub weight: f32,
    /// The capsule's length (m) from the flange to the TCP along tool z: the scene's
    /// `gripper.tcp_offset`.
    pub length_m: f32,
    /// The capsule's radius (m): the audit's ([`geom::arm_body::GRIPPER_RADIUS`]).
    pub radius_m: f32,
    /// How far the navigation function's blocked set reaches beyond the hull (m): navfn's
    /// `inflation`. A point's distance to the hull is this plus its distance to the blocked set.
    pub inflation_m: f32,
    /// Body points per pose, evenly from the flange (at the far end) towards the TCP (left out:
    /// D keeps the TCP itself clear).
    pub points: usize,
    /// Clearance (m) under which a point's approach is asked to stop.
    pub margin_m: f32,
    /// The outward speed asked of a point at zero clearance, per s₀ (0: only no approach).
    pub push: f32,
    /// ρ: the planner's rotation rate over its position rate (`plan.rot_lr` / `plan.lr`,
    /// 0.3 rad / 0.01 m), which weighs a turn's motion of a body point against a move's.
    pub turn_ratio: f32,
}

impl Default for BodyConfig {
    fn default() -> Self {
        BodyConfig::off()
    }
}

impl BodyConfig {
    /// The term off (weight 0: no draws, no change to any result). The distill stage's key
    /// leaves `body` out at exactly this value.
    pub fn off() -> Self {
        BodyConfig {
            weight: 0.0,
            length_m: 0.15,
            radius_m: geom::arm_body::GRIPPER_RADIUS as f32,
            inflation_m: 0.085,
            points: 4,
            margin_m: 0.03,
            push: 0.0,
            turn_ratio: 30.0,
        }
    }

    /// Ranges serde cannot check: every field, the first one out of range named.
    pub fn validate(&self) -> anyhow::Result<()> {
        let name = |field: &str| format!("distill.body.{field}");
        for (field, v) in [
            ("weight", self.weight),
            ("push", self.push),
            ("turn_ratio", self.turn_ratio),
            ("inflation_m", self.inflation_m),
        ] {
            non_negative(&name(field), v as f64)?;
        }
        for (field, v) in [
            ("length_m", self.length_m),
            ("radius_m", self.radius_m),
            ("margin_m", self.margin_m),
        ] {
            positive(&name(field), v as f64)?;
        }
        at_least(&name("points"), self.points, 1)
    }

    /// `n` ≥ 2 points evenly along the capsule's axis at the pose (`x`, `rot`), from the flange
    /// to the TCP: the body head's focus at the grasp.
    pub fn axis_points(&self, x: &[f32; 3], rot: &[[f32; 3]; 3], n: usize) -> Vec<[f32; 3]> {
        (0..n)
            .map(|k| {
                let s = -self.length_m * (1.0 - k as f32 / (n - 1).max(1) as f32);
                std::array::from_fn(|j| x[j] + rot[j][2] * s)
            })
            .collect()
    }

    /// The body points' offsets from the TCP along tool z (m, negative: behind it).
    fn offsets(&self) -> Vec<f32> {
        let n = self.points as f32;
        (0..self.points)
            .map(|k| -self.length_m * (n - k as f32) / n)
            .collect()
    }
}

/// The distance of every voxel to the boundary of the navigation field's blocked set (m,
/// negative inside it; [`geom::voxel::signed_distance`]).
pub struct BlockedDistance {
    signed: Vec<f32>,
}

impl BlockedDistance {
    pub fn new(nav: &NavField) -> BlockedDistance {
        let blocked: Vec<bool> = nav.d.iter().map(|v| !v.is_finite()).collect();
        BlockedDistance {
            signed: geom::voxel::signed_distance(&blocked, &nav.grid),
        }
    }

    /// At every voxel centre of `nav`'s grid, a capsule point's clearance there, as
    /// [`BlockedDistance::clearance`] gives it: the body head's target.
    pub fn capsule_clearance(&self, nav: &NavField, cfg: &BodyConfig) -> Vec<f32> {
        let g = &nav.grid;
        (0..g.len())
            .map(|n| {
                let [i, j, k] = g.ijk(n);
                let to_table = g.centre(i, j, k).z as f32 - cfg.radius_m;
                (cfg.inflation_m + self.signed[n] - cfg.radius_m).min(to_table)
            })
            .collect()
    }

    /// A capsule point's clearance c (m; below 0 it touches) and the unit direction in which
    /// c grows, the nearer of the hull and the table top (z = 0); None outside the grid or
    /// where the direction vanishes.
    pub(crate) fn clearance(
        &self,
        nav: &NavField,
        cfg: &BodyConfig,
        p: [f32; 3],
    ) -> Option<(f32, [f32; 3])> {
        let at = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        nav.grid.locate(&at)?;
        let to_table = p[2] - cfg.radius_m;
        let to_hull =
            cfg.inflation_m + trilinear(&self.signed, &nav.grid, &at)? as f32 - cfg.radius_m;
        if to_table <= to_hull {
            return Some((to_table, [0.0, 0.0, 1.0]));
        }
        let g = gradient(&self.signed, &nav.grid, &at)?;
        let len = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        (len > 1e-6).then(|| (to_hull, g.map(|v| (v / len) as f32)))
    }
}

impl BlockedDistance {
    /// Whether any of the body points of the pose (`x`, `rot`) touches the hull or the table.
    pub(crate) fn touches(
        &self,
        nav: &NavField,
        cfg: &BodyConfig,
        x: &[f32; 3],
        rot: &[[f32; 3]; 3],
    ) -> bool {
        cfg.offsets().into_iter().any(|s| {
            let p: [f32; 3] = std::array::from_fn(|j| x[j] + rot[j][2] * s);
            self.clearance(nav, cfg, p).is_some_and(|(c, _)| c < 0.0)
        })
    }
}

/// The coefficients of one body point per pose: ∇ₓφ·`nx` + ∇_r φ·`nr` + `offset` is its
/// hinge's argument (all 0 where the point is not near).
struct NearPoint {
    nx: [Vec<f32>; 3],
    nr: [Vec<f32>; 3],
    offset: Vec<f32>,
}

/// The body term (see the module); None when it is off or no body point of the batch is
/// within the margin.
pub(crate) fn body_term(
    t: &mut Tape,
    (gx, gr): ([Var; 3], [Var; 3]),
    (xs, rots): (&[[f32; 3]], &[[[f32; 3]; 3]]),
    (nav, dist): (&NavField, &BlockedDistance),
    cfg: &BodyConfig,
    mean_norm: f32,
) -> Option<Var> {
    if cfg.weight == 0.0 {
        return None;
    }
    let n = xs.len();
    let mut near = Vec::new();
    for s in cfg.offsets() {
        let mut pt = NearPoint {
            nx: std::array::from_fn(|_| vec![0.0; n]),
            nr: std::array::from_fn(|_| vec![0.0; n]),
            offset: vec![0.0; n],
        };
        let mut any = false;
        for (i, (x, r)) in xs.iter().zip(rots).enumerate() {
            // a = R·(0, 0, s): tool z is the approach axis.
            let a: [f32; 3] = std::array::from_fn(|j| r[j][2] * s);
            let p: [f32; 3] = std::array::from_fn(|j| x[j] + a[j]);
            let Some((c, nv)) = dist.clearance(nav, cfg, p) else {
                continue;
            };
            if c >= cfg.margin_m {
                continue;
            }
            any = true;
            let m = cross(a, nv);
            for j in 0..3 {
                pt.nx[j][i] = nv[j] / mean_norm;
                pt.nr[j][i] = cfg.turn_ratio * m[j] / mean_norm;
            }
            pt.offset[i] = cfg.push * (1.0 - c / cfg.margin_m);
        }
        if any {
            near.push(pt);
        }
    }
    if near.is_empty() {
        return None;
    }
    let mut total: Option<Var> = None;
    for pt in near {
        let mut arg = col(t, pt.offset);
        for (g, c) in gx.iter().zip(pt.nx).chain(gr.iter().zip(pt.nr)) {
            let cv = col(t, c);
            let p = t.mul(*g, cv);
            arg = t.add(arg, p);
        }
        let h = t.relu(arg);
        let h2 = t.mul(h, h);
        let s = t.sum(h2);
        total = Some(total.map_or(s, |a| t.add(a, s)));
    }
    Some(t.scale(total.expect("a near point"), 1.0 / n as f32))
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::rot_f32;
    use crate::model::{GraspBuffer, Model, ModelConfig};
    use crate::navfield::fixtures::half_blocked;
    use autodiff::optim::Adam;
    use autodiff::Mat;
    use geom::rng::Rng;
    use nalgebra::{Unit, UnitQuaternion, Vector3};

    // half_blocked: voxel centres blocked for x ≤ 0.09, free from 0.10, so the blocked set's
    // boundary is the plane x = 0.095 and, with navfn's 8.5 cm inflation, the hull's face
    // x = 0.01: a capsule point's clearance is x − 0.01 − 0.04.
    fn wall_clearance(p: [f32; 3]) -> f32 {
        (p[0] - 0.05).min(p[2] - 0.04)
    }

    #[test]
    fn a_body_points_clearance_is_its_distance_to_the_hull_or_the_table_less_the_radius() {
        let nav = half_blocked(4.0);
        let dist = BlockedDistance::new(&nav);
        let cfg = BodyConfig::off();
        for p in [
            [0.13, 0.1, 0.15],
            [0.07, 0.1, 0.15],
            [0.02, 0.07, 0.12],
            [0.124, 0.033, 0.117],
        ] {
            let (c, n) = dist.clearance(&nav, &cfg, p).unwrap();
            assert!((c - wall_clearance(p)).abs() < 1e-4, "{p:?}: {c}");
            assert!(
                (n[0] - 1.0).abs() < 1e-4 && n[1].abs() < 1e-4,
                "{p:?}: {n:?}"
            );
        }
        // Nearer the table top than the hull: the table's clearance, growing upwards.
        let low = [0.16, 0.1, 0.05];
        let (c, n) = dist.clearance(&nav, &cfg, low).unwrap();
        assert!((c - 0.01).abs() < 1e-6 && n == [0.0, 0.0, 1.0], "{c} {n:?}");
        assert!(dist.clearance(&nav, &cfg, [0.3, 0.1, 0.1]).is_none());
    }

    #[test]
    fn the_body_heads_target_is_a_capsule_points_clearance_at_every_voxel_centre() {
        let nav = half_blocked(4.0);
        let cfg = BodyConfig::off();
        let target = BlockedDistance::new(&nav).capsule_clearance(&nav, &cfg);
        for (n, c) in target.iter().enumerate() {
            let [i, j, k] = nav.grid.ijk(n);
            let p = nav.grid.centre(i, j, k);
            let want = wall_clearance([p.x as f32, p.y as f32, p.z as f32]);
            assert!(
                (c - want).abs() < 1e-5,
                "voxel {:?}: {c} against {want}",
                [i, j, k]
            );
        }
    }

    /// The body term's value at one pose for given ∇ₓφ and ∇_r φ, with one body point at the
    /// flange and push 0: (approach / s₀)² when that point approaches, else 0.
    fn term_at(x: [f32; 3], r: [[f32; 3]; 3], gx: [f32; 3], gr: [f32; 3], s0: f32) -> f32 {
        let nav = half_blocked(4.0);
        let dist = BlockedDistance::new(&nav);
        let cfg = BodyConfig {
            weight: 1.0,
            points: 1,
            margin_m: 0.2,
            ..BodyConfig::off()
        };
        let mut t = Tape::new();
        let leaf = |t: &mut Tape, v: f32| t.leaf(Mat::from_vec(1, 1, vec![v]));
        let gx = gx.map(|v| leaf(&mut t, v));
        let gr = gr.map(|v| leaf(&mut t, v));
        let v = body_term(&mut t, (gx, gr), (&[x], &[r]), (&nav, &dist), &cfg, s0).unwrap();
        t.val(v).d[0]
    }

    #[test]
    fn the_approach_it_penalises_is_the_fall_of_the_flanges_clearance_along_a_descent_step() {
        let mut rng = Rng::new(5);
        let cfg = BodyConfig::off();
        let s0 = 0.7;
        let mut checked = 0;
        for _ in 0..40 {
            // The TCP 10–18 cm from the wall's plane, the tool leaning towards the wall.
            let x = [0.14 + 0.04 * rng.uniform() as f32, 0.1, 0.16];
            let q = UnitQuaternion::from_axis_angle(
                &Unit::new_normalize(Vector3::new(0.2, 1.0, 0.1)),
                0.5 + 0.5 * rng.uniform(),
            );
            let r = rot_f32(&q);
            let gx: [f32; 3] = std::array::from_fn(|_| rng.normal() as f32);
            let gr: [f32; 3] = std::array::from_fn(|_| 0.03 * rng.normal() as f32);
            // The flange, and where one small descent step (−ε∇ₓφ, −ερ∇_r φ) puts it.
            let flange = |x: [f32; 3], q: &UnitQuaternion<f64>| -> [f32; 3] {
                let z = q * Vector3::z() * -(cfg.length_m as f64);
                std::array::from_fn(|j| x[j] + z[j] as f32)
            };
            let eps = 1e-3f32;
            let x1: [f32; 3] = std::array::from_fn(|j| x[j] - eps * gx[j]);
            let turn =
                Vector3::new(gr[0], gr[1], gr[2]).map(|v| (-eps * cfg.turn_ratio * v) as f64);
            let q1 = UnitQuaternion::from_scaled_axis(turn) * q;
            let (c0, c1) = (
                wall_clearance(flange(x, &q)),
                wall_clearance(flange(x1, &q1)),
            );
            let approach = (c0 - c1) / eps;
            let got = term_at(x, r, gx, gr, s0);
            if approach > 0.05 {
                let want = (approach / s0).powi(2);
                assert!(
                    (got - want).abs() < 2e-3 * want.max(1.0),
                    "{got} against {want}"
                );
                checked += 1;
            } else if approach < -0.05 {
                assert_eq!(got, 0.0, "a receding flange (by {approach}) is penalised");
            }
        }
        assert!(checked >= 10, "{checked} approaching draws");
    }

    fn model_beside_the_wall() -> Model {
        let cfg = ModelConfig {
            width: 16,
            depth: 2,
            psi_width: 32,
            psi_depth: 2,
            features: 2,
            colour_width: 4,
            centre: [0.12, 0.1, 0.1],
            ..Default::default()
        };
        let grasp = GraspBuffer {
            x: [0.15, 0.1, 0.1],
            rot: rot_f32(&UnitQuaternion::from_euler_angles(0.3, -1.2, 0.2)),
            o_c: [0.0, 0.0, -0.045],
            o_l: [0.0, 0.045, 0.0],
            o_r: [0.0, -0.045, 0.0],
        };
        Model::new(cfg, grasp, 3).unwrap()
    }

    #[test]
    fn it_teaches_the_field_to_stop_driving_the_capsule_into_the_hull() {
        let nav = half_blocked(4.0);
        let dist = BlockedDistance::new(&nav);
        let cfg = BodyConfig {
            weight: 1.0,
            margin_m: 0.05,
            ..BodyConfig::off()
        };
        let mut model = model_beside_the_wall();
        let mut rng = Rng::new(9);
        let poses = |rng: &mut Rng, n: usize| {
            let xs: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    [
                        0.12 + 0.06 * rng.uniform() as f32,
                        0.03 + 0.14 * rng.uniform() as f32,
                        0.06 + 0.08 * rng.uniform() as f32,
                    ]
                })
                .collect();
            let rots = xs
                .iter()
                .map(|_| rot_f32(&crate::orient::uniform_rotation(rng)))
                .collect::<Vec<_>>();
            (xs, rots)
        };
        let held_out = poses(&mut rng, 256);
        // Judged by the clearance itself: of the near body points, the share whose clearance a
        // small step of the field's own descent lowers.
        let approaching = |m: &Model| {
            let (xs, rots) = &held_out;
            let mut t = Tape::new();
            let vars = m.ps.bind(&mut t);
            let ev = m.se3(&mut t, &vars, xs, rots);
            let (mut near, mut closer) = (0, 0);
            for i in 0..xs.len() {
                let gx: [f32; 3] = std::array::from_fn(|j| t.val(ev.gx[j]).d[i]);
                let gr: [f32; 3] = std::array::from_fn(|j| t.val(ev.gr[j]).d[i]);
                let eps = 1e-3;
                let x1: [f32; 3] = std::array::from_fn(|j| xs[i][j] - eps * gx[j]);
                let turn =
                    Vector3::new(gr[0], gr[1], gr[2]).map(|v| (-eps * cfg.turn_ratio * v) as f64);
                let r0 = nalgebra::Matrix3::from_fn(|a, b| rots[i][a][b] as f64);
                let r1 = UnitQuaternion::from_scaled_axis(turn)
                    .to_rotation_matrix()
                    .matrix()
                    * r0;
                for s in cfg.offsets() {
                    let at = |x: [f32; 3], r: &nalgebra::Matrix3<f64>| -> [f32; 3] {
                        std::array::from_fn(|j| x[j] + (r[(j, 2)] * s as f64) as f32)
                    };
                    let c0 = wall_clearance(at(xs[i], &r0));
                    if c0 < cfg.margin_m && at(xs[i], &r0)[0] > 0.0 {
                        near += 1;
                        closer += usize::from(wall_clearance(at(x1, &r1)) < c0);
                    }
                }
            }
            closer as f32 / near.max(1) as f32
        };
        let before = approaching(&model);
        let mut opt = Adam::new(3e-3, &model.ps.mats);
        for _ in 0..300 {
            let (xs, rots) = poses(&mut rng, 128);
            let mut t = Tape::new();
            let vars = model.ps.bind(&mut t);
            let ev = model.se3(&mut t, &vars, &xs, &rots);
            let g = (ev.gx, ev.gr);
            let l = body_term(&mut t, g, (&xs, &rots), (&nav, &dist), &cfg, 0.7).unwrap();
            let back = t.backward(l);
            let grads = back.of_leaves(&vars, &model.ps.mats);
            opt.step(&mut model.ps.mats, &grads);
        }
        let after = approaching(&model);
        assert!(
            before > 0.2,
            "the random field drove {before} of the near points closer"
        );
        assert!(
            after < 0.05,
            "{after} of the near points driven closer (before: {before})"
        );
    }
}
