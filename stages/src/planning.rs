//! What the planning stages share: the field planner's params, its gradient and one query, the
//! per-query timings, and the seed a start pose gives a search.

use std::cell::Cell;

use anyhow::{bail, Result};
use field::clearance::ClearanceEval;
use field::eval::{pose_f32, PsiEval};
use field::plan::{descend_with_escapes, EscapeConfig, GuardConfig, PlanConfig, PlanResult};
use flow::StageCtx;
use geom::audit::Reach;
use nalgebra::UnitQuaternion;
use serde::{Deserialize, Serialize};

use crate::artifacts::{load_body_head, load_clearance, Method, Planner};

/// The clearance head the planner steers with when `repulsive` ≠ 0 or guards with when
/// `guard` is set (None otherwise).
pub fn planner_head(
    input: &flow::InputFiles,
    p: &PlanNpfParams,
) -> Result<Option<field::clearance::Clearance>> {
    if p.repulsive == 0.0 && p.guard.is_none() {
        return Ok(None);
    }
    if !p.repulsive.is_finite() {
        bail!("plan_npf: repulsive must be finite, got {}", p.repulsive);
    }
    load_clearance(input).map(Some)
}

/// The body head the planner sums along the capsule when `body` is set (None otherwise).
pub fn planner_body_head(
    input: &flow::InputFiles,
    p: &PlanNpfParams,
) -> Result<Option<field::clearance::Clearance>> {
    match p.body {
        None => Ok(None),
        Some(_) => load_body_head(input).map(Some),
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanNpfParams {
    pub planner: PlanConfig,
    /// Escapes from stalls (beyond the paper).
    pub escape: EscapeConfig,
    /// Weight w of the repulsive clearance head: descent on φ + w·ρ̂ (0, the default, leaves
    /// it off for steering, as the paper does). Needs a distill output with the head.
    pub repulsive: f64,
    /// The clearance guard (beyond the paper; [`GuardConfig`]): descent may not climb ρ̂ in the
    /// inflation margin. Needs the head.
    pub guard: Option<GuardConfig>,
    /// The body potential (beyond the paper; none: off): descent on φ + w·Σ_k β̂(x + R a_k),
    /// β̂ the body head (distill's `body_head`) at points a_k along the gripper's capsule.
    /// Needs a distill output with that head.
    pub body: Option<BodyPotential>,
    /// The method in plans and audits: `npf_nav` or `npf_img` (`npf_arm` in plan_arm).
    pub method: Method,
}

/// The body potential's weight and points ([`PlanNpfParams::body`]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct BodyPotential {
    /// w: the weight of Σ_k β̂ beside φ.
    pub weight: f64,
    /// Points along the capsule, evenly from the flange towards the TCP (the TCP left out).
    pub points: usize,
    /// Also the capsule's point at the TCP: φ keeps the TCP out of navfn's inflated hull only
    /// as well as it is fitted, and where it cuts a corner the capsule's end touches first.
    pub with_tcp: bool,
    /// The capsule's length (m) from the flange to the TCP: the scene's `gripper.tcp_offset`.
    pub length_m: f64,
    /// β̂ below this counts as 0 (above it, (β̂ − floor)/(1 − floor)): the head's fit errs by
    /// a few hundredths in free space, and its gradient there would turn the gripper at the
    /// goal, where φ's own torque vanishes.
    pub floor: f64,
    /// Each point's floor is also its β̂ at the goal pose: a point is not kept clearer than the
    /// grasp itself leaves it (a low grasp has the TCP's point within d_max of the table, and
    /// its push would stop the descent short of x*).
    pub floor_at_goal: bool,
}

impl Default for BodyPotential {
    fn default() -> Self {
        BodyPotential {
            weight: 0.05,
            points: 4,
            with_tcp: false,
            length_m: 0.15,
            floor: 0.1,
            floor_at_goal: false,
        }
    }
}

impl BodyPotential {
    /// The offsets a_k = R·(0, 0, s_k) of the summed points from the TCP, flange first.
    fn offsets(&self, rot: &[[f32; 3]; 3]) -> impl Iterator<Item = [f64; 3]> + '_ {
        let n = self.points as f64;
        let rot = *rot;
        (0..self.points + self.with_tcp as usize).map(move |k| {
            let s = -self.length_m * (n - k as f64) / n;
            std::array::from_fn(|j| rot[j][2] as f64 * s)
        })
    }

    /// The floor below which each point's β̂ counts as 0: `floor`, or with `floor_at_goal`
    /// the larger of it and the point's β̂ at the goal pose.
    pub fn floors(&self, head: &ClearanceEval, goal: &([f64; 3], [f64; 4])) -> Vec<f64> {
        let (x, rot) = pose_f32(&goal.0, &geom::grasp::quat_from_wxyz(goal.1));
        self.offsets(&rot)
            .map(|a| {
                let p: [f32; 3] = std::array::from_fn(|j| x[j] + a[j] as f32);
                match self.floor_at_goal {
                    true => self.floor.max(head.value_grad(&p).0 as f64),
                    false => self.floor,
                }
            })
            .collect()
    }

    /// Σ_k β̂(x + a_k) at the pose (`x`, `rot`), each point's β̂ counted above its floor
    /// ([`Self::floors`]), and its gradients (∇ₓ, ∇_r): a point's turn δω moves it by δω × a_k,
    /// so its ∇_r is a_k × ∇β̂.
    pub fn at(
        &self,
        head: &ClearanceEval,
        floors: &[f64],
        x: &[f32; 3],
        rot: &[[f32; 3]; 3],
    ) -> (f64, [f64; 3], [f64; 3]) {
        let (mut v, mut gx, mut gr) = (0.0, [0.0; 3], [0.0; 3]);
        for (a, &floor) in self.offsets(rot).zip(floors) {
            let p: [f32; 3] = std::array::from_fn(|j| x[j] + a[j] as f32);
            let (b, g) = head.value_grad(&p);
            // A point touching at the goal itself (floor 1) is where the grasp puts it.
            if (b as f64) <= floor || floor >= 1.0 {
                continue;
            }
            let scale = 1.0 / (1.0 - floor);
            let g = g.map(|c| c as f64 * scale);
            v += (b as f64 - floor) * scale;
            let axg = nalgebra::Vector3::from(a).cross(&nalgebra::Vector3::from(g));
            for j in 0..3 {
                gx[j] += g[j];
                gr[j] += axg[j];
            }
        }
        (v, gx, gr)
    }
}

/// The body potential of one query: its head and each point's floor, found once per goal.
pub struct BodyTerm<'a> {
    head: &'a ClearanceEval,
    potential: &'a BodyPotential,
    floors: Vec<f64>,
}

impl<'a> BodyTerm<'a> {
    /// The term `p.body` asks for with the body head `head` (None where either is absent).
    pub fn new(
        head: Option<&'a ClearanceEval>,
        p: &'a PlanNpfParams,
        goal: &([f64; 3], [f64; 4]),
    ) -> Option<Self> {
        let (head, potential) = head.zip(p.body.as_ref())?;
        let floors = potential.floors(head, goal);
        Some(BodyTerm {
            head,
            potential,
            floors,
        })
    }

    /// w·Σ_k β̂ at the pose and its gradients (∇ₓ, ∇_r) ([`BodyPotential::at`]).
    fn at(&self, x: &[f32; 3], rot: &[[f32; 3]; 3]) -> (f64, [f64; 3], [f64; 3]) {
        let w = self.potential.weight;
        let (v, gx, gr) = self.potential.at(self.head, &self.floors, x, rot);
        (w * v, gx.map(|g| w * g), gr.map(|g| w * g))
    }
}

/// The navigation field's planner as deployed (beyond the paper, docs/method.md §6): the
/// paper's damped descent, escaping a stall across a rise of φ of at most 0.02, with the body
/// potential. The turn gate and the clearance guard (`planner.turn_within_m`, `guard`) are off:
/// on the field-alone default they made stalls the escapes then won back (study `clip`). The
/// paper's plain damped descent is this with no escapes and no body potential (rows
/// `field_alone` keep the body potential: it is the field's own head).
impl Default for PlanNpfParams {
    fn default() -> Self {
        PlanNpfParams {
            planner: PlanConfig::default(),
            escape: EscapeConfig {
                max_rise: 0.02,
                ..EscapeConfig::default()
            },
            repulsive: 0.0,
            // Each capsule point above its clearance at the grasp, the TCP's included (study
            // `body_potential`).
            body: Some(BodyPotential {
                weight: 0.2,
                floor: 0.0,
                with_tcp: true,
                floor_at_goal: true,
                ..BodyPotential::default()
            }),
            guard: None,
            method: Method::NpfNav,
        }
    }
}

/// The turn gate and the clearance guard of the planner before the field-alone default (the
/// whole-arm planner's still): turning only within 20 cm of x*, and not climbing ρ̂ in the
/// inflation margin farther than 20 cm from x*.
pub fn gated_and_guarded(planner: PlanConfig) -> (PlanConfig, Option<GuardConfig>) {
    (
        PlanConfig {
            turn_within_m: Some(0.2),
            ..planner
        },
        Some(GuardConfig {
            above: 0.5,
            outside_m: 0.2,
        }),
    )
}

impl PlanNpfParams {
    /// Every field with a range, the first one out of range named; `stage` names the stage
    /// and `planner` the planner its method must use.
    pub fn validate(&self, planner: Planner, stage: &str) -> Result<()> {
        self.method.check_planner(planner, stage)?;
        self.planner.validate()?;
        if let Some(g) = &self.guard {
            g.validate()?;
        }
        self.escape.validate()?;
        if let Some(b) = &self.body {
            geom::checks::non_negative("body.weight", b.weight)?;
            geom::checks::positive("body.length_m", b.length_m)?;
            geom::checks::at_least("body.points", b.points, 1)?;
            geom::checks::require(
                (0.0..1.0).contains(&b.floor),
                "body.floor",
                "in [0, 1)",
                b.floor,
            )?;
        }
        geom::checks::non_negative("repulsive", self.repulsive)
    }
}

/// The gradient the planner descends at a TCP pose: ∇φ of the field (plus `w`·∇ρ̂ when
/// `p.repulsive` = w ≠ 0, and guarded by ρ̂ when `p.guard` is set, both of which need the head),
/// as (∇ₓ, ∇_r). Each step the guard changes counts one in `guarded`.
pub fn planner_gradient<'a>(
    eval: &'a PsiEval,
    (head, body): (Option<&'a ClearanceEval>, Option<&'a BodyTerm<'a>>),
    p: &'a PlanNpfParams,
    goal: &'a ([f64; 3], [f64; 4]),
    guarded: &'a Cell<usize>,
) -> impl Fn(&[f64; 3], &UnitQuaternion<f64>) -> ([f64; 3], [f64; 3]) + 'a {
    // The head is evaluated once a step, for the weight and the guard alike.
    let steer = head.filter(|_| p.repulsive != 0.0 || p.guard.is_some());
    move |x: &[f64; 3], q: &UnitQuaternion<f64>| {
        let (xf, rot) = pose_f32(x, q);
        let (_, gx, gr) = eval.se3(&xf, &rot);
        let mut gx = gx.map(|v| v as f64);
        let mut gr = gr.map(|v| v as f64);
        if let Some(b) = body {
            let (_, bx, br) = b.at(&xf, &rot);
            for j in 0..3 {
                gx[j] += bx[j];
                gr[j] += br[j];
            }
        }
        if let Some((rho, grad_rho)) = steer.map(|h| h.value_grad(&xf)) {
            let grad_rho = grad_rho.map(|v| v as f64);
            if p.repulsive != 0.0 {
                for j in 0..3 {
                    gx[j] += p.repulsive * grad_rho[j];
                }
            }
            if let Some(g) = &p.guard {
                let to_goal = (0..3)
                    .map(|j| (x[j] - goal.0[j]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let kept = g.apply(gx, rho as f64, grad_rho, to_goal);
                if kept != gx {
                    guarded.set(guarded.get() + 1);
                }
                gx = kept;
            }
        }
        (gx, gr)
    }
}

/// The planner's settings for a field: a position-only field cannot turn the gripper, so its
/// reach and progress are judged by position alone.
pub fn planner_config(eval: &PsiEval, planner: &PlanConfig) -> PlanConfig {
    match reach_of(eval) {
        Reach::Pose => planner.clone(),
        Reach::Position => PlanConfig {
            eps_rot_deg: f64::INFINITY,
            c: 0.0,
            ..planner.clone()
        },
    }
}

/// One query: descent on the field ([`planner_gradient`]) from a start to the goal pose, with
/// `p.escape`'s escapes from stalls.
pub fn plan_one(
    eval: &PsiEval,
    (head, body): (Option<&ClearanceEval>, Option<&ClearanceEval>),
    p: &PlanNpfParams,
    s: &geom::grasp::Start,
    goal: &([f64; 3], [f64; 4]),
) -> PlanResult {
    // The head steers only at a non-zero weight.
    let repel = head
        .filter(|_| p.repulsive != 0.0)
        .map(|h| (h, p.repulsive));
    let guarded = Cell::new(0);
    let body = BodyTerm::new(body, p, goal);
    let grad = planner_gradient(eval, (head, body.as_ref()), p, goal, &guarded);
    let value = |x: &[f64; 3], q: &UnitQuaternion<f64>| {
        let (xf, rot) = pose_f32(x, q);
        let mut v = eval.se3(&xf, &rot).0 as f64;
        if let Some((h, w)) = repel {
            v += w * h.value_grad(&xf).0 as f64;
        }
        if let Some(b) = &body {
            v += b.at(&xf, &rot).0;
        }
        v
    };
    let mut plan = descend_with_escapes(
        &grad,
        &value,
        &(s.position, s.quat_wxyz),
        goal,
        &planner_config(eval, &p.planner),
        &p.escape,
    );
    plan.rescues.guarded_steps = guarded.get();
    plan
}

/// Records per-query planning times (ms) in the node's metrics (`plan_ms`, `median_ms`: they
/// depend on the machine, so they stay out of the artifact) and returns the median.
pub fn record_plan_times(ctx: &mut StageCtx, mut ms: Vec<f64>) -> f64 {
    ctx.metric("plan_ms", ms.clone());
    ms.sort_by(f64::total_cmp);
    let median = ms.get(ms.len() / 2).copied().unwrap_or(f64::NAN);
    ctx.metric("median_ms", median);
    median
}

/// What a field's plans must reach: a position-only field cannot turn the gripper.
pub fn reach_of(eval: &PsiEval) -> Reach {
    if eval.position_only {
        Reach::Position
    } else {
        Reach::Pose
    }
}

/// The fallback's seed: from the start pose's bits, so that a query from the same pose
/// (`npf plan`) searches as the pipeline did.
pub fn pose_seed(s: &geom::grasp::Start) -> u64 {
    s.position
        .iter()
        .chain(&s.quat_wxyz)
        .fold(0x9E37_79B9_7F4A_7C15u64, |h, v| {
            (h ^ v.to_bits()).wrapping_mul(0x0000_0100_0000_01B3)
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use field::clearance::{Clearance, ClearanceConfig};
    use nalgebra::Vector3;

    /// A random head (its weights untrained), and the capsule's points from the pose's own
    /// rotation matrix: the floors and the sum are checked point by point.
    fn random_head() -> ClearanceEval {
        let cfg = ClearanceConfig {
            d_max: 0.03,
            ..ClearanceConfig::default()
        };
        Clearance::new(&cfg, [0.5, 0.0, 0.2]).unwrap().eval()
    }

    fn capsule_points(body: &BodyPotential, x: [f64; 3], q: &UnitQuaternion<f64>) -> Vec<[f32; 3]> {
        let axis = q.to_rotation_matrix() * Vector3::z();
        let n = body.points as f64;
        (0..body.points + body.with_tcp as usize)
            .map(|k| {
                let s = -body.length_m * (1.0 - k as f64 / n);
                std::array::from_fn(|j| (x[j] + s * axis[j]) as f32)
            })
            .collect()
    }

    /// Five points, the TCP's included, each counted above its β̂ at the goal.
    fn every_point_above_its_goal_floor() -> BodyPotential {
        BodyPotential {
            floor: 0.0,
            with_tcp: true,
            floor_at_goal: true,
            ..BodyPotential::default()
        }
    }

    #[test]
    fn a_point_counts_only_above_its_clearance_at_the_goal_and_the_goal_itself_costs_nothing() {
        let head = random_head();
        let body = every_point_above_its_goal_floor();
        let goal_q = UnitQuaternion::from_euler_angles(0.2, 0.9, -1.3);
        let goal = ([0.52, 0.02, 0.21], [goal_q.w, goal_q.i, goal_q.j, goal_q.k]);
        let floors = body.floors(&head, &goal);
        let beta = |p: &[f32; 3]| head.value_grad(p).0 as f64;
        let at_goal = capsule_points(&body, goal.0, &goal_q);
        assert_eq!(floors.len(), 5);
        for (f, p) in floors.iter().zip(&at_goal) {
            // The points here are summed in f64, the planner's in f32: an ulp apart.
            assert!((f - beta(p)).abs() < 1e-5, "{f} against {}", beta(p));
        }
        let (xf, rot) = pose_f32(&goal.0, &goal_q);
        assert_eq!(
            body.at(&head, &floors, &xf, &rot),
            (0.0, [0.0; 3], [0.0; 3])
        );
        // Elsewhere each point counts (β̂ − f)/(1 − f) above its own floor f.
        let mut above = 0;
        for (i, dx) in [[0.03, 0.0, -0.02], [-0.04, 0.05, 0.01], [0.0, -0.03, 0.04]]
            .iter()
            .enumerate()
        {
            let q = UnitQuaternion::from_euler_angles(0.3 * i as f64, 0.8, -1.0);
            let x: [f64; 3] = std::array::from_fn(|j| goal.0[j] + dx[j]);
            let points = capsule_points(&body, x, &q);
            let brute: f64 = points
                .iter()
                .zip(&floors)
                .map(|(p, f)| ((beta(p) - f) / (1.0 - f)).max(0.0))
                .sum();
            above += points
                .iter()
                .zip(&floors)
                .filter(|(p, f)| beta(p) > **f)
                .count();
            let (xf, rot) = pose_f32(&x, &q);
            let v = body.at(&head, &floors, &xf, &rot).0;
            assert!(
                (v - brute).abs() < 1e-6 * brute.max(1.0),
                "{v} against {brute}"
            );
        }
        assert!(
            above > 0 && above < 15,
            "{above} of 15 points above their floors"
        );
        // Without the option every floor is `floor`.
        let plain = BodyPotential {
            floor_at_goal: false,
            ..body.clone()
        };
        assert_eq!(plain.floors(&head, &goal), vec![0.0; 5]);
    }

    #[test]
    fn the_body_potentials_gradients_are_its_finite_differences_in_position_and_turn() {
        // The sum and its chain rule alone are tested, each point above its floor at a goal.
        let head = random_head();
        let body = every_point_above_its_goal_floor();
        let q = UnitQuaternion::from_euler_angles(0.7, -0.4, 2.1);
        let x = [0.55, -0.03, 0.24];
        let floors = body.floors(&head, &([0.53, -0.01, 0.25], [1.0, 0.0, 0.0, 0.0]));
        let at = |x: [f64; 3], q: &UnitQuaternion<f64>| {
            let (xf, rot) = pose_f32(&x, q);
            body.at(&head, &floors, &xf, &rot)
        };
        let (_, gx, gr) = at(x, &q);
        let h = 1e-3;
        for j in 0..3 {
            let shifted = |d: f64| {
                let mut y = x;
                y[j] += d;
                at(y, &q).0
            };
            let fd = (shifted(h) - shifted(-h)) / (2.0 * h);
            assert!(
                (fd - gx[j]).abs() < 2e-3 * gx[j].abs().max(1.0),
                "x{j}: {fd} against {}",
                gx[j]
            );
            // A world-frame turn δω about axis j: R ← exp(δω)·R.
            let turned = |d: f64| {
                let w = Vector3::from_fn(|i, _| if i == j { d } else { 0.0 });
                at(x, &(UnitQuaternion::from_scaled_axis(w) * q)).0
            };
            let fd = (turned(h) - turned(-h)) / (2.0 * h);
            assert!(
                (fd - gr[j]).abs() < 2e-3 * gr[j].abs().max(1.0),
                "r{j}: {fd} against {}",
                gr[j]
            );
        }
        assert!(
            gx.iter().chain(&gr).any(|v| v.abs() > 1e-3),
            "{gx:?} {gr:?}"
        );
    }
}
