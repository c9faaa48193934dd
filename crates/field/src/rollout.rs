//! On-policy examples for the distillation (beyond the paper; docs/method.md §5): descents on
//! the field as it is after a round, from random free poses, and the poses they visit where
//! they leave D — in a blocked voxel, against ∇D′, or circling where they stall. A fit of D is
//! wrong exactly where its own descents go astray, and random free poses rarely land there
//! (DAgger's argument: train on the states the learner visits).

use nalgebra::{Unit, UnitQuaternion};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use geom::arm::quat_from_wxyz;
use geom::checks::{at_least, non_negative, require, within};
use geom::rng::Rng;

use crate::body::{BlockedDistance, BodyConfig};
use crate::eval::{pose_f32, PsiEval};
use crate::navfield::NavField;
use crate::plan::{descend, PlanConfig, Pose, Status, StepClip};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RolloutConfig {
    /// Fraction of each batch, from the second round on, drawn from the visited poses that
    /// went astray (0: no descents, as distillation was before them).
    pub fraction: f32,
    /// Descents after each round.
    pub starts: usize,
    /// Their starts: free voxels at least this far from x* (m), tilted from q* by up to
    /// `tilt_deg` about a random axis (the probe's ±40°).
    pub min_start_m: f32,
    /// The largest tilt (degrees) of their starts from q*.
    pub tilt_deg: f32,
    /// Fraction of the starts drawn instead from the far free voxels where D's path bends
    /// round an obstacle (D at least `bent_ratio` times the straight distance to x*): behind a
    /// wall, where a fit's spurious minima lie, which uniform starts over the whole workspace
    /// seldom reach (wall's start side is a tenth of its free space).
    pub bent_fraction: f32,
    /// A far voxel is one where D bends: D at least this many times the straight distance to x*.
    pub bent_ratio: f32,
    /// A visited pose goes astray when ∇ₓφ there is more than this angle from ∇D′.
    pub max_angle_deg: f32,
    /// A visited pose also goes astray when its orientation is more than this angle (degrees)
    /// from q* (none: never by its orientation). Descents that end at x* turned by a half turn
    /// tumble on the way, 26–42 cm from x* on bridge, where their positions go nowhere astray.
    pub turned_deg: Option<f32>,
    /// A visited pose also goes astray when the gripper's capsule (the body term's points,
    /// `distill.body`) touches the hull there, if it lies farther than this from x* (m; none:
    /// never by the body). A reach whose capsule swings into a box while the TCP's path stays
    /// clear goes astray nowhere else, and most of those touches lie within
    /// `goal_exclusion_m` of x* (8–10 cm on narrow and dense), hence a limit of its own.
    pub body_touch_beyond_m: Option<f32>,
    /// Visited poses within this distance of x* (m) are not kept: there the goal-basin
    /// anchor and the goal losses shape φ, and a descent that stalls there stalls on
    /// orientation, which ∇D′ (a direction for the position) cannot teach. Kept, they bent
    /// the basin: narrow's orientation error rose from 2.0 to 11.3° (docs/method.md §5).
    pub goal_exclusion_m: f32,
    /// At most this many poses are kept each round (a fixed stride through them).
    pub max_poses: usize,
    /// The examples are the astray poses of this many latest rounds' descents together (1:
    /// the last round's alone). A round's fit mends the minima the last descents found and
    /// may open those mended before: kept longer, the older examples hold them shut.
    pub keep_rounds: usize,
    /// The distillation ends with the weights of the round whose descents most often reached
    /// without entering a blocked voxel (the first such round), instead of the last round's:
    /// the descents' share swings from round to round (on dense 9–71 % over 16 rounds), and
    /// the last round is one draw of that swing. Chosen on the distillation's own descents
    /// from its own starts, so the figures of the probe, whose starts are drawn apart, judge it.
    pub keep_best: bool,
    /// How the descents clip their steps ([`StepClip`]; as the planners' `planner.clip`: the
    /// other planner settings are the library's, without turn gate, guard or escapes).
    pub clip: StepClip,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        RolloutConfig {
            fraction: 0.15,
            // The descents the field alone is judged by (study `clip`).
            clip: StepClip::Together,
            ..RolloutConfig::off()
        }
    }
}

impl RolloutConfig {
    /// No on-policy examples (fraction 0: no descents, no draws), as distillation was before
    /// them. The distill stage's key leaves `rollout` out at exactly this value, so its fields
    /// stay as they are.
    pub fn off() -> Self {
        RolloutConfig {
            fraction: 0.0,
            starts: 128,
            min_start_m: 0.2,
            tilt_deg: 40.0,
            bent_fraction: 0.0,
            bent_ratio: 1.25,
            max_angle_deg: 60.0,
            turned_deg: None,
            body_touch_beyond_m: None,
            goal_exclusion_m: 0.1,
            max_poses: 16_384,
            keep_rounds: 1,
            keep_best: false,
            clip: StepClip::Each,
        }
    }

    /// Ranges serde cannot check: every field, the first one out of range named.
    pub fn validate(&self) -> anyhow::Result<()> {
        let name = |field: &str| format!("distill.rollout.{field}");
        within(&name("fraction"), self.fraction as f64, 0.0, 1.0)?;
        within(&name("bent_fraction"), self.bent_fraction as f64, 0.0, 1.0)?;
        let ratio_ok = self.bent_ratio.is_finite() && self.bent_ratio >= 1.0;
        require(
            ratio_ok,
            &name("bent_ratio"),
            "finite and at least 1",
            self.bent_ratio,
        )?;
        for (field, v) in [
            ("min_start_m", self.min_start_m),
            ("goal_exclusion_m", self.goal_exclusion_m),
            ("tilt_deg", self.tilt_deg),
        ] {
            non_negative(&name(field), v as f64)?;
        }
        within(
            &name("max_angle_deg"),
            self.max_angle_deg as f64,
            0.0,
            180.0,
        )?;
        if let Some(v) = self.turned_deg {
            within(&name("turned_deg"), v as f64, 0.0, 180.0)?;
        }
        if let Some(v) = self.body_touch_beyond_m {
            non_negative(&name("body_touch_beyond_m"), v as f64)?;
        }
        if self.fraction > 0.0 {
            at_least(&name("starts"), self.starts, 1)?;
            at_least(&name("max_poses"), self.max_poses, 1)?;
            at_least(&name("keep_rounds"), self.keep_rounds, 1)?;
        }
        require(
            !self.keep_best || self.fraction > 0.0,
            &name("keep_best"),
            "false while distill.rollout.fraction is 0 (the rounds are scored by their descents)",
            self.keep_best,
        )?;
        Ok(())
    }
}

/// A visited pose: position and rotation matrix.
pub type VisitedPose = ([f32; 3], [[f32; 3]; 3]);

/// What one round's descents did: the figures the distillation reports per round.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, Default, PartialEq)]
pub struct RolloutFigures {
    pub starts: usize,
    /// Fractions of the descents that reached (x*, q*), stalled, entered a blocked voxel.
    pub reached: f32,
    pub stalled: f32,
    pub entered_blocked: f32,
    /// Mean over descents of the fraction of steps along which D′ rose.
    pub d_rising_steps: f32,
    /// Visited poses kept as examples.
    pub poses: usize,
    /// With `keep_best`: the fraction that reached without entering a blocked voxel, by which
    /// the round is chosen (absent otherwise, as in the reports made before it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reached_clear: Option<f32>,
}

/// Whether the gripper's body touches the hull at a pose (position, rotation).
type Touching<'a> = &'a (dyn Fn(&[f32; 3], &[[f32; 3]; 3]) -> bool + Sync);

/// One descent, as the round's figures need it.
struct Descent {
    /// Its poses that went astray (see [`astray`]).
    astray: Vec<VisitedPose>,
    /// Its other poses where the gripper's body touches the hull (see [`astray`]).
    touching: Vec<VisitedPose>,
    status: Status,
    entered_blocked: bool,
    /// The fraction of its steps on which D′ rose.
    d_rising: f32,
}

/// The astray poses of the latest `keep` rounds, oldest first: the examples a round draws from.
#[derive(Debug, Clone, Default)]
pub struct KeptRounds {
    rounds: std::collections::VecDeque<Vec<VisitedPose>>,
}

impl KeptRounds {
    /// Adds a round's poses, drops the rounds beyond the latest `keep`, and returns the pool.
    pub fn push(&mut self, poses: Vec<VisitedPose>, keep: usize) -> Vec<VisitedPose> {
        self.rounds.push_back(poses);
        while self.rounds.len() > keep.max(1) {
            self.rounds.pop_front();
        }
        self.rounds.iter().flatten().copied().collect()
    }
}

/// Descends the field `eval` from `cfg.starts` random free poses towards `goal` and returns the
/// visited poses that went astray (see the module), with the round's figures.
pub fn rollouts(
    eval: &PsiEval,
    nav: &NavField,
    goal: &Pose,
    cfg: &RolloutConfig,
    body: Option<(&BlockedDistance, &BodyConfig)>,
    rng: &mut Rng,
) -> (Vec<VisitedPose>, RolloutFigures) {
    let starts = draw_starts(nav, goal, cfg, rng);
    let plan = PlanConfig {
        clip: cfg.clip,
        ..PlanConfig::default()
    };
    let cos_min = cfg.max_angle_deg.to_radians().cos();
    let turned = cfg
        .turned_deg
        .map(|deg| (quat_from_wxyz(goal.1), (deg as f64).to_radians()));
    let touching = |x: &[f32; 3], rot: &[[f32; 3]; 3]| {
        body.is_some_and(|(dist, b)| dist.touches(nav, b, x, rot))
    };
    let touching =
        (cfg.body_touch_beyond_m.is_some() && body.is_some()).then_some(&touching as Touching);
    let per_start: Vec<Descent> = starts
        .par_iter()
        .map(|s| {
            let grad = |x: &[f64; 3], q: &UnitQuaternion<f64>| {
                let (xf, rot) = pose_f32(x, q);
                let (_, gx, gr) = eval.se3(&xf, &rot);
                (gx.map(|v| v as f64), gr.map(|v| v as f64))
            };
            let r = descend(&grad, s, goal, &plan);
            astray(
                eval,
                nav,
                &r.path,
                r.status,
                plan.stall_window,
                cos_min,
                turned,
                touching,
            )
        })
        .collect();
    let n = per_start.len().max(1) as f32;
    let share = |f: &dyn Fn(&Descent) -> bool| per_start.iter().filter(|p| f(p)).count() as f32 / n;
    let mut figures = RolloutFigures {
        starts: per_start.len(),
        reached: share(&|p| p.status == Status::Reached),
        stalled: share(&|p| p.status == Status::Stall),
        entered_blocked: share(&|p| p.entered_blocked),
        d_rising_steps: per_start.iter().map(|p| p.d_rising).sum::<f32>() / n,
        poses: 0,
        reached_clear: cfg
            .keep_best
            .then(|| share(&|p| p.status == Status::Reached && !p.entered_blocked)),
    };
    let near_goal = |x: &[f32; 3]| to_goal(x, goal) < cfg.goal_exclusion_m as f64;
    let body_beyond = cfg.body_touch_beyond_m.unwrap_or(0.0) as f64;
    let all: Vec<VisitedPose> = per_start
        .into_iter()
        .flat_map(|p| {
            let astray = p.astray.into_iter().filter(|p| !near_goal(&p.0));
            let touching = p.touching.into_iter();
            astray.chain(touching.filter(|p| to_goal(&p.0, goal) >= body_beyond))
        })
        .collect();
    let stride = all.len().div_ceil(cfg.max_poses.max(1)).max(1);
    let kept: Vec<VisitedPose> = all.into_iter().step_by(stride).collect();
    figures.poses = kept.len();
    (kept, figures)
}

/// Starts: free voxel centres at least `min_start_m` from x* (a `bent_fraction` of them where
/// D's path bends, see [`RolloutConfig::bent_fraction`]), each tilted from q* by a uniform
/// angle up to `tilt_deg` about a uniform axis.
fn draw_starts(nav: &NavField, goal: &Pose, cfg: &RolloutConfig, rng: &mut Rng) -> Vec<Pose> {
    let far: Vec<&[f32; 3]> = nav
        .free
        .iter()
        .filter(|p| to_goal(p, goal) >= cfg.min_start_m as f64)
        .collect();
    if far.is_empty() {
        return Vec::new();
    }
    let bent: Vec<&[f32; 3]> = if cfg.bent_fraction > 0.0 {
        far.iter()
            .copied()
            .filter(|p| {
                nav.extended_value(p)
                    .is_some_and(|d| d as f64 >= cfg.bent_ratio as f64 * to_goal(p, goal))
            })
            .collect()
    } else {
        Vec::new()
    };
    let n_bent = if bent.is_empty() {
        0
    } else {
        ((cfg.starts as f32 * cfg.bent_fraction).round() as usize).min(cfg.starts)
    };
    let q_goal = quat_from_wxyz(goal.1);
    let mut tilted = |pool: &[&[f32; 3]]| {
        let p = pool[(rng.next_u64() % pool.len() as u64) as usize];
        let axis = Unit::new_normalize(rng.unit_vector());
        let angle = rng.uniform() * (cfg.tilt_deg as f64).to_radians();
        let q = UnitQuaternion::from_axis_angle(&axis, angle) * q_goal;
        (
            [p[0] as f64, p[1] as f64, p[2] as f64],
            [q.w, q.i, q.j, q.k],
        )
    };
    // The uniform starts first, so that at bent_fraction 0 the stream is the one before it.
    let mut starts: Vec<Pose> = (0..cfg.starts - n_bent).map(|_| tilted(&far)).collect();
    starts.extend((0..n_bent).map(|_| tilted(&bent)));
    starts
}

/// The straight distance (m) from `p` to x*.
fn to_goal(p: &[f32; 3], goal: &Pose) -> f64 {
    let d2: f64 = (0..3).map(|j| (p[j] as f64 - goal.0[j]).powi(2)).sum();
    d2.sqrt()
}

/// The poses of one descent's `path` that went astray: in a blocked voxel, with ∇ₓφ more than
/// the angle of `cos_min` from ∇D′, with `turned` (q*, an angle in rad) turned further than
/// that from q*, or in the last `stall_window` steps of a descent that did not reach; apart
/// from them, those where `touching` says the gripper's body touches the hull.
fn astray(
    eval: &PsiEval,
    nav: &NavField,
    path: &[Pose],
    status: Status,
    stall_window: usize,
    cos_min: f32,
    turned: Option<(UnitQuaternion<f64>, f64)>,
    touching: Option<Touching>,
) -> Descent {
    let tail_from = if status == Status::Reached {
        usize::MAX
    } else {
        path.len().saturating_sub(stall_window)
    };
    let mut out = Vec::new();
    let mut touched = Vec::new();
    let mut entered = false;
    let mut rising = 0usize;
    let mut last_d: Option<f32> = None;
    for (i, (x, q)) in path.iter().enumerate() {
        let q = quat_from_wxyz(*q);
        let (xf, rot) = pose_f32(x, &q);
        let far_turned = turned.is_some_and(|(q_goal, limit)| q.angle_to(&q_goal) > limit);
        let blocked = nav.is_blocked(&xf);
        entered |= blocked;
        if let Some(d) = nav.extended_value(&xf) {
            if last_d.is_some_and(|l| d > l) {
                rising += 1;
            }
            last_d = Some(d);
        }
        let against = nav.direction(&xf).is_some_and(|dir| {
            let (_, g, _) = eval.se3(&xf, &rot);
            let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            n > 0.0 && (g[0] * dir[0] + g[1] * dir[1] + g[2] * dir[2]) / n < cos_min
        });
        if blocked || against || far_turned || i >= tail_from {
            out.push((xf, rot));
        } else if touching.is_some_and(|f| f(&xf, &rot)) {
            touched.push((xf, rot));
        }
    }
    let steps = path.len().saturating_sub(1).max(1) as f32;
    Descent {
        astray: out,
        touching: touched,
        status,
        entered_blocked: entered,
        d_rising: rising as f32 / steps,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pool_holds_the_latest_rounds_poses_oldest_first_and_one_round_at_keep_one() {
        let pose = |x: f32| {
            (
                [x, 0.0, 0.0],
                [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            )
        };
        let firsts = |pool: &[VisitedPose]| pool.iter().map(|p| p.0[0]).collect::<Vec<_>>();
        let mut two = KeptRounds::default();
        let mut one = KeptRounds::default();
        for round in 0..4 {
            let poses = vec![pose(round as f32), pose(round as f32 + 0.5)];
            let pool = two.push(poses.clone(), 2);
            let last = one.push(poses, 1);
            let want: Vec<f32> = (round.max(1) - 1..=round)
                .flat_map(|r| [r as f32, r as f32 + 0.5])
                .collect();
            assert_eq!(firsts(&pool), want, "round {round}");
            assert_eq!(firsts(&last), [round as f32, round as f32 + 0.5]);
        }
    }
    use crate::model::{GraspBuffer, Model, ModelConfig};

    /// Blocked for x < 10 cm, D the distance to the face at x = 19.5 cm (a 20 cm cube).
    fn half_blocked() -> NavField {
        crate::navfield::fixtures::half_blocked(2.0)
    }

    fn eval() -> PsiEval {
        let cfg = ModelConfig {
            width: 8,
            depth: 1,
            psi_width: 8,
            psi_depth: 1,
            features: 2,
            colour_width: 4,
            centre: [0.1; 3],
            ..Default::default()
        };
        let grasp = GraspBuffer {
            x: [0.19, 0.1, 0.1],
            rot: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
            o_c: [0.0, 0.0, -0.045],
            o_l: [0.0, 0.045, 0.0],
            o_r: [0.0, -0.045, 0.0],
        };
        PsiEval::new(&Model::new(cfg, grasp, 0).unwrap())
    }

    fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
        (0..3).map(|j| (a[j] - b[j]).powi(2)).sum::<f64>().sqrt()
    }

    fn point(x: &[f64; 3]) -> [f32; 3] {
        pose_f32(x, &UnitQuaternion::identity()).0
    }

    /// A straight path along x at y = z = 10.5 cm, one pose per centimetre from x = 0.5 cm.
    fn path_across_the_wall() -> Vec<Pose> {
        (0..20)
            .map(|i| {
                (
                    [0.005 + 0.01 * i as f64, 0.105, 0.105],
                    [1.0, 0.0, 0.0, 0.0],
                )
            })
            .collect()
    }

    #[test]
    fn a_reaching_descent_keeps_exactly_its_poses_in_blocked_voxels() {
        let (nav, ev) = (half_blocked(), eval());
        // cos_min −1: no pose is "against ∇D′", so only the blocked ones count.
        let d = astray(
            &ev,
            &nav,
            &path_across_the_wall(),
            Status::Reached,
            5,
            -1.0,
            None,
            None,
        );
        assert!(d.entered_blocked);
        assert_eq!(d.astray.len(), 10, "the poses at i < 10: {:?}", d.astray);
        assert!(d.astray.iter().all(|p| p.0[0] < 0.1));
        // D′ falls all along the path (it rises into the wall, away from the path's direction).
        assert_eq!(d.d_rising, 0.0);
    }

    #[test]
    fn a_stalled_descent_also_keeps_its_last_window_of_poses() {
        let (nav, ev) = (half_blocked(), eval());
        let kept = astray(
            &ev,
            &nav,
            &path_across_the_wall(),
            Status::Stall,
            5,
            -1.0,
            None,
            None,
        )
        .astray;
        // The 10 blocked ones and the last 5 (i = 15..19), all free.
        assert_eq!(kept.len(), 15);
        assert!(kept[10..].iter().all(|p| p.0[0] > 0.15));
    }

    #[test]
    fn a_path_against_d_is_kept_when_the_field_points_the_other_way() {
        let (nav, ev) = (half_blocked(), eval());
        let path: Vec<Pose> = path_across_the_wall().into_iter().skip(10).collect();
        // At max angle 0° every free pose where ∇D′ is defined (and ∇ₓφ is not exactly along
        // it) is kept; at 180° none.
        let defined = path
            .iter()
            .filter(|p| nav.direction(&point(&p.0)).is_some())
            .count();
        assert!(defined >= 8, "{defined}");
        let all = astray(&ev, &nav, &path, Status::Reached, 5, 1.0, None, None)
            .astray
            .len();
        let none = astray(&ev, &nav, &path, Status::Reached, 5, -1.0, None, None)
            .astray
            .len();
        assert_eq!((all, none), (defined, 0));
    }

    #[test]
    fn a_free_reaching_descent_keeps_exactly_its_poses_where_the_gripper_body_touches_the_hull() {
        let (nav, ev) = (half_blocked(), eval());
        let dist = BlockedDistance::new(&nav);
        let body = BodyConfig::off();
        // The free half of the path at z = 18 cm, the tool leaning 30° towards +x: body points
        // at s ≤ 0 along tool z lie at x + s/2, z + 0.866 s, and with the hull's face at
        // x = 1 cm (see the body term's tests) a point's clearance is x + s/2 − 5 cm; the
        // table's (z − 4 cm) stays above 1 cm. Touching: the flange (s = −15 cm) for
        // x < 12.5 cm, and the point at −11.25 cm for x < 10.6 cm.
        let tilt =
            UnitQuaternion::from_axis_angle(&nalgebra::Vector3::y_axis(), 30f64.to_radians());
        let path: Vec<Pose> = path_across_the_wall()
            .into_iter()
            .skip(10)
            .map(|(x, _)| ([x[0], x[1], 0.18], [tilt.w, tilt.i, tilt.j, tilt.k]))
            .collect();
        let touches = |x: &[f32; 3], r: &[[f32; 3]; 3]| dist.touches(&nav, &body, x, r);
        let kept =
            |t: Option<Touching>| astray(&ev, &nav, &path, Status::Reached, 5, -1.0, None, t);
        let d = kept(Some(&touches));
        assert!(d.astray.is_empty());
        let xs: Vec<f32> = d.touching.iter().map(|p| p.0[0]).collect();
        assert_eq!(xs.len(), 2, "{xs:?}");
        assert!(
            (xs[0] - 0.105).abs() < 1e-6 && (xs[1] - 0.115).abs() < 1e-6,
            "{xs:?}"
        );
        assert!(kept(None).touching.is_empty());
    }

    #[test]
    fn a_free_reaching_descent_keeps_exactly_its_poses_turned_further_than_the_limit_from_q_star() {
        let (nav, ev) = (half_blocked(), eval());
        // The free half of the path, turned about z by 0°, 10°, …, 90° pose by pose.
        let path: Vec<Pose> = path_across_the_wall()
            .into_iter()
            .skip(10)
            .enumerate()
            .map(|(i, (x, _))| {
                let q = UnitQuaternion::from_axis_angle(
                    &nalgebra::Vector3::z_axis(),
                    (10.0 * i as f64).to_radians(),
                );
                (x, [q.w, q.i, q.j, q.k])
            })
            .collect();
        let q_star = UnitQuaternion::identity();
        let limit = |deg: f64| Some((q_star, deg.to_radians()));
        let kept = |turned| astray(&ev, &nav, &path, Status::Reached, 5, -1.0, turned, None).astray;
        // More than 55°: the turns of 60° to 90°.
        let far = kept(limit(55.0));
        assert_eq!(far.len(), 4, "{far:?}");
        assert!(far.iter().all(|p| p.0[0] > 0.16));
        assert!(kept(limit(95.0)).is_empty());
        assert!(kept(None).is_empty());
    }

    #[test]
    fn starts_keep_their_distance_from_the_goal_and_their_tilt() {
        let nav = half_blocked();
        let goal: Pose = ([0.19, 0.1, 0.1], [0.0, 1.0, 0.0, 0.0]);
        let cfg = RolloutConfig {
            starts: 200,
            min_start_m: 0.08,
            tilt_deg: 30.0,
            ..Default::default()
        };
        let starts = draw_starts(&nav, &goal, &cfg, &mut Rng::new(1));
        assert_eq!(starts.len(), 200);
        let qg = quat_from_wxyz(goal.1);
        let mut widest = 0f64;
        for (x, q) in &starts {
            let d = distance(x, &goal.0);
            assert!(d >= 0.08 - 1e-6 && !nav.is_blocked(&point(x)), "{x:?}");
            let q = quat_from_wxyz(*q);
            widest = widest.max(q.angle_to(&qg).to_degrees());
        }
        assert!(
            widest <= 30.0 + 1e-9 && widest > 25.0,
            "widest tilt {widest}°"
        );
    }

    /// A one-voxel wall at j = 15 with the goal behind it (see the fixture).
    fn behind_a_wall() -> (NavField, Pose) {
        let (nav, goal) =
            crate::navfield::fixtures::behind_a_wall(15..=15, crate::navfield::Extension::MinCost);
        (nav, (goal, [0.0, 1.0, 0.0, 0.0]))
    }

    #[test]
    fn bent_starts_lie_where_d_bends_round_the_wall_and_none_are_drawn_at_fraction_zero() {
        let (nav, goal) = behind_a_wall();
        let ratio =
            |x: &[f64; 3]| nav.extended_value(&point(x)).unwrap() as f64 / distance(x, &goal.0);
        let cfg = RolloutConfig {
            starts: 100,
            min_start_m: 0.05,
            bent_fraction: 0.4,
            ..Default::default()
        };
        let starts = draw_starts(&nav, &goal, &cfg, &mut Rng::new(3));
        assert_eq!(starts.len(), 100);
        // The last 40 are bent, all on the wall's far side from the goal (j < 15).
        for (x, _) in &starts[60..] {
            assert!(
                ratio(x) >= 1.25 - 1e-4 && x[1] < 0.15,
                "{x:?}: {}",
                ratio(x)
            );
        }
        // At fraction 0 the starts are exactly the uniform ones drawn before the option existed.
        let uniform = RolloutConfig {
            bent_fraction: 0.0,
            ..cfg.clone()
        };
        let a = draw_starts(&nav, &goal, &uniform, &mut Rng::new(3));
        let mut rng = Rng::new(3);
        let far: Vec<[f64; 3]> = nav
            .free
            .iter()
            .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
            .filter(|p| distance(p, &goal.0) >= 0.05)
            .collect();
        for (x, _) in &a {
            let want = far[(rng.next_u64() % far.len() as u64) as usize];
            rng.unit_vector();
            rng.uniform();
            assert_eq!(*x, want);
        }
        // Uniform starts mostly lie where D is straight: the bent ones are a choice, not chance.
        let bent_by_chance = a.iter().filter(|(x, _)| ratio(x) >= 1.25).count();
        assert!(bent_by_chance < 40, "{bent_by_chance}");
    }

    #[test]
    fn descents_keep_the_same_poses_in_the_same_order_on_one_and_two_threads() {
        let (nav, ev) = (half_blocked(), eval());
        let goal: Pose = ([0.19, 0.1, 0.1], [0.0, 1.0, 0.0, 0.0]);
        let cfg = RolloutConfig {
            fraction: 0.2,
            starts: 24,
            min_start_m: 0.05,
            ..Default::default()
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| rollouts(&ev, &nav, &goal, &cfg, None, &mut Rng::new(7)))
        };
        let (a, fa) = run(1);
        let (b, fb) = run(2);
        assert!(!a.is_empty() && fa.starts == 24);
        assert_eq!(fa, fb);
        let bits = |v: &[VisitedPose]| -> Vec<u32> {
            v.iter()
                .flat_map(|(x, r)| x.iter().chain(r.iter().flatten()).map(|f| f.to_bits()))
                .collect()
        };
        assert_eq!(bits(&a), bits(&b));
        // None is kept within the goal's exclusion radius.
        assert!(a.iter().all(|(x, _)| {
            let d: f32 = (0..3).map(|j| (x[j] - goal.0[j] as f32).powi(2)).sum();
            d.sqrt() >= cfg.goal_exclusion_m - 1e-6
        }));
    }

    #[test]
    fn the_config_refuses_out_of_range_values_by_name() {
        let bad = RolloutConfig {
            fraction: 1.5,
            ..Default::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("rollout.fraction"));
        let bad = RolloutConfig {
            max_angle_deg: 200.0,
            ..Default::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("max_angle_deg"));
        let bad = RolloutConfig {
            bent_fraction: -0.1,
            ..Default::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("rollout.bent_fraction"));
        let unscored = RolloutConfig {
            keep_best: true,
            ..RolloutConfig::off()
        };
        assert!(unscored
            .validate()
            .unwrap_err()
            .to_string()
            .contains("rollout.keep_best"));
    }
}
