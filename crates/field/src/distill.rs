//! Distillation of the navigation function D into the image-trained field (paper Sec. IV-F):
//! point-sampled losses at poses in the free set, no rendering.
//!
//! At random poses (x, q) with x in the free, reachable voxels:
//! - direction: 1 − cos(∇_x φ, ∇D);
//! - descent progress: max(0, 1 − ∇_x φ · ∇̂D)², a minimum slope along the navigation direction;
//!   after each round the hardest poses (smallest slope) are re-sampled preferentially;
//! - scale: (‖∇_x φ‖ − s₀)², s₀ the image-trained field's mean slope;
//! - goal-basin anchor: (φ − φ₀)² within `anchor_radius` of x*, φ₀ the image-trained field;
//! - the SE(3) goal losses of training stay on.
//!
//! The paper's repulsive clearance head is trained beside this, by the distill stage, as its own
//! network ([`crate::clearance`]).

use anyhow::{bail, Result};
use autodiff::optim::{clip_global_norm, Adam, WeightAverage};
use autodiff::{Mat, Tape, Var};
use geom::checks::{at_least, non_negative, positive, within};
use geom::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::body::{body_term, BlockedDistance, BodyConfig};
use crate::goal::{dot_and_norm, goal_terms, mean_one_minus_cos, q_star, sample_pose, GoalConfig};
use crate::model::Model;
pub use crate::navfield::Extension;
use crate::navfield::NavField;
use crate::orient::{orient_term, still_term, turn_term, OrientConfig};
use crate::rollout::{rollouts, KeptRounds, RolloutConfig, RolloutFigures, VisitedPose};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct DistillConfig {
    /// Rounds of distillation; after each the hardest poses are drawn again preferentially
    /// and, with `rollout` on, the field's own descents add their examples.
    pub rounds: usize,
    /// Optimiser steps (Adam) per round.
    pub steps_per_round: usize,
    /// Free-space poses per step.
    pub poses: usize,
    /// Fraction of each batch drawn from the previous round's hardest poses.
    pub hard_fraction: f32,
    /// Fraction of each batch drawn from the band of blocked voxels within `band_m` of the free
    /// set (the inflated hull's outer layer and the floor), where ∇φ is taught to follow the
    /// extended D′ that rises into the obstacle, so that descent leads back out (beyond the
    /// paper: D is undefined there, and a path that strayed in met the image field's straight
    /// bowl and went on into the obstacle).
    pub band_fraction: f32,
    /// The band's depth (m) on either side of the free set's boundary.
    pub band_m: f32,
    /// Fraction of each batch drawn from the free voxels within `band_m` of the inflated hull,
    /// the band's free side, where the fit cuts corners into the margin (beyond the paper).
    pub near_fraction: f32,
    /// How steeply the extended navigation function D′ rises into the blocked voxels (per metre
    /// of path): steep enough that its gradient there leans outwards, shallow enough that it
    /// still runs along D beside the obstacle, so descent slides out and on.
    pub extension_slope: f32,
    /// How D′ is extended into the blocked voxels (see [`Extension`]).
    pub extension: Extension,
    /// On-policy examples: the poses the field's own descents visit where they go astray
    /// ([`crate::rollout`]).
    pub rollout: RolloutConfig,
    /// The orientation basin at the grasp ([`OrientConfig`]).
    pub orient: OrientConfig,
    /// The gripper's body kept out of the hull by the descent ([`BodyConfig`]).
    pub body: BodyConfig,
    /// Adam's learning rate (at the first step, with `lr_final`).
    pub lr: f32,
    /// The learning rate at the last step (beyond the paper; none: `lr` throughout): it falls
    /// linearly from `lr` at the first step to this at the last, so that the fit ends settled
    /// instead of at one draw of a constant rate's jitter (the rounds' own descents swing:
    /// on dense 9–71 % of them reached from one round to the next).
    pub lr_final: Option<f32>,
    /// The distillation ends with an average of its iterates (beyond the paper; none: the last
    /// iterate): after every step avg ← d·avg + (1 − d)·weights, d = min(this, (1 + n)/(10 + n))
    /// at step n ([`autodiff::optim::WeightAverage`]). Over 16 rounds of 200 steps the second
    /// bound stays below 0.997, so from 0.997 up the value does not bind and the average weighs
    /// step k of N about as (k/N)⁸: the steps' mean age in it is a tenth of the run. The
    /// on-policy descents after each round use the iterate itself.
    pub average: Option<f32>,
    /// Global-norm gradient clipping.
    pub clip: f32,
    /// Seed of every draw (poses, batches, descents).
    pub seed: u64,
    /// Weight of the direction term 1 − cos(∇_x φ, ∇D).
    pub w_direction: f32,
    /// Weight of the descent-progress term max(0, m − ∇_x φ · ∇̂D)².
    pub w_progress: f32,
    /// A steeper progress term far from x* (beyond the paper; none: m = 1 per metre
    /// everywhere; [`SteepProgress`]).
    pub progress_slope: Option<SteepProgress>,
    /// Weight of the scale term (‖∇_x φ‖ − s₀)², s₀ the image-trained field's mean slope.
    pub w_scale: f32,
    /// Weight of the goal-basin anchor (φ − φ₀)² within `anchor_radius` of x*.
    pub w_anchor: f32,
    /// The anchor's radius (m) about x*, where the image-trained field's basin is kept.
    pub anchor_radius: f32,
    /// Weight of the turn term (beyond the paper; 0: off): at
    /// every batch pose, turned from q* by the rotation vector r, 1 − cos(∇_r φ, r), so that
    /// the field itself turns the gripper back towards q* wherever it is, as the paper's L_align
    /// asks over 𝓑, instead of wherever ψ's curvature beside the obstacles torques it.
    pub w_turn: f32,
    /// The orientation terms' targets (the turn term's and the orientation basin's) are the
    /// nearest of q* and its twins (beyond the paper; false: q* alone): the orientations q*·H
    /// for each half turn H about a tool axis that maps the model's points onto themselves
    /// (about tool z for `palm_and_tips`). φ cannot tell a twin from q* anywhere, so a pose
    /// nearer a twin asked to turn towards q* asks the opposite of its twin pose's request for
    /// the same ∇_r φ: over 𝓑's orientations, or an orientation basin wider than a quarter
    /// turn, the two cancel.
    pub twin_targets: bool,
    /// Weight of the stillness term (beyond the paper; 0: off): at `still_poses` of the batch's
    /// positions farther than `still_beyond_m` from x*, each in an orientation drawn uniformly
    /// (a descent that has turned once must not go on turning), (‖∇_r φ‖ / s₀)² with s₀ the
    /// image-trained field's mean slope: far from the goal the field itself leaves the
    /// gripper's orientation alone, as the planner's turn gate does, and the goal basin alone
    /// turns it to q*.
    pub w_still: f32,
    /// The stillness term's poses lie farther than this from x* (m).
    pub still_beyond_m: f32,
    /// Poses of the stillness term per step.
    pub still_poses: usize,
    /// Weights, sampler and constants of the SE(3) goal losses (as in training).
    pub goal: GoalConfig,
    /// Validation points for the agreement figure.
    pub val_points: usize,
}
/// The progress term's slope m: a share of s₀, the image-trained field's mean slope, instead of
/// 1 per metre. φ's fit ripples: on wall its slope across x wanders by ±0.6 about D's 1 per
/// metre in front of the wall, and where a ripple cancels the slope φ has a minimum; a slope
/// along ∇̂D near s₀ leaves the ripple less to cancel. The default asks for s₀/2 everywhere
/// (at s₀/5 highwall's field kept a minimum 20 cm round the wall's end, study `steep`);
/// `beyond_m` and `ramp_m` keep m at 1 near x* (tried when the planners' clip tumbled bridge's
/// descents, study `progress_slope`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SteepProgress {
    /// m = this × s₀ from `beyond_m` + `ramp_m` from x* on.
    pub share: f32,
    /// Within this distance of x* (m) m = 1.
    pub beyond_m: f32,
    /// Over this length (m) beyond `beyond_m` m rises linearly (0: a step; with `beyond_m` 0,
    /// the steep slope everywhere).
    pub ramp_m: f32,
    /// How a slope short of m is counted ([`Hinge`]).
    pub hinge: Hinge,
}

/// The progress hinge at a slope m.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Hinge {
    /// max(0, m − ∇ₓφ·∇̂D)²: a shortfall counts in φ's units, so at m ≈ 5 per metre the term
    /// outweighs the orientation terms it stood beside at m = 1 (bridge's descents then reach
    /// x* at its half turn).
    Absolute,
    /// max(0, 1 − ∇ₓφ·∇̂D / m)²: a shortfall counts as a share of m, and the term weighs
    /// against the others as it did at m = 1.
    Relative,
}

impl Default for SteepProgress {
    /// Half s₀ everywhere (studies `progress_slope`, `steep`).
    fn default() -> Self {
        SteepProgress {
            share: 0.5,
            beyond_m: 0.0,
            ramp_m: 0.0,
            hinge: Hinge::Absolute,
        }
    }
}

impl SteepProgress {
    /// m at a pose `d` metres from x*, s₀ = `mean_norm`.
    pub fn slope(&self, d: f32, mean_norm: f32) -> f32 {
        let far = self.share * mean_norm;
        match d - self.beyond_m {
            e if e >= self.ramp_m => far,
            e if e <= 0.0 && self.beyond_m > 0.0 => 1.0,
            e => 1.0 + (e / self.ramp_m) * (far - 1.0),
        }
    }
}

impl DistillConfig {
    /// Ranges serde cannot check: every field, the first one out of range named.
    pub fn validate(&self) -> anyhow::Result<()> {
        let name = |field: &str| format!("distill.{field}");
        for (field, v) in [
            ("rounds", self.rounds),
            ("steps_per_round", self.steps_per_round),
            ("poses", self.poses),
            ("val_points", self.val_points),
        ] {
            at_least(&name(field), v, 1)?;
        }
        if self.w_still != 0.0 {
            at_least(&name("still_poses"), self.still_poses, 1)?;
        }
        for (field, v) in [
            ("hard_fraction", self.hard_fraction),
            ("band_fraction", self.band_fraction),
            ("near_fraction", self.near_fraction),
        ] {
            within(&name(field), v as f64, 0.0, 1.0)?;
        }
        for (field, v) in [
            ("lr", self.lr),
            ("clip", self.clip),
            ("extension_slope", self.extension_slope),
        ] {
            positive(&name(field), v as f64)?;
        }
        for (field, v) in [
            ("band_m", self.band_m),
            ("anchor_radius", self.anchor_radius),
            ("still_beyond_m", self.still_beyond_m),
            ("w_direction", self.w_direction),
            ("w_progress", self.w_progress),
            ("w_scale", self.w_scale),
            ("w_anchor", self.w_anchor),
            ("w_turn", self.w_turn),
            ("w_still", self.w_still),
        ] {
            non_negative(&name(field), v as f64)?;
        }
        if let Some(v) = self.progress_slope {
            positive(&name("progress_slope.share"), v.share as f64)?;
            non_negative(&name("progress_slope.beyond_m"), v.beyond_m as f64)?;
            non_negative(&name("progress_slope.ramp_m"), v.ramp_m as f64)?;
        }
        if let Some(v) = self.lr_final {
            positive(&name("lr_final"), v as f64)?;
        }
        if let Some(v) = self.average {
            let ok = (0.0..1.0).contains(&v);
            geom::checks::require(ok, &name("average"), "in [0, 1)", v)?;
            let alone = !self.rollout.keep_best;
            let why = "false while distill.average is set (both choose the final weights)";
            geom::checks::require(alone, &name("rollout.keep_best"), why, true)?;
        }
        self.rollout.validate()?;
        self.orient.validate()?;
        self.body.validate()?;
        self.goal.validate("distill.goal")
    }

    /// Adam's learning rate at step `i` of `total` (from 0): `lr`, or with `lr_final` the line
    /// from `lr` at the first step to `lr_final` at the last.
    pub fn lr_at(&self, i: usize, total: usize) -> f32 {
        match self.lr_final {
            None => self.lr,
            Some(last) => {
                let t = i as f32 / (total.max(2) - 1) as f32;
                self.lr + (last - self.lr) * t
            }
        }
    }
}

impl Default for DistillConfig {
    fn default() -> Self {
        let goal = GoalConfig {
            poses: 128,
            ..Default::default()
        };
        // The defaults beyond the paper (docs/method.md §5), each measured against the one
        // before it by a row of `main`, `generalise` and `probe` that pins the older value.
        DistillConfig {
            // 16: on-policy examples need rounds to act on (`orient=0,rounds=8`); 8 instead of
            // 3 already took orange8's CF_GT from 93 to 100 % (`navfn_ablation`, rounds=K).
            rounds: 16,
            steps_per_round: 200,
            poses: 512,
            hard_fraction: 0.5,
            band_fraction: 0.3,
            band_m: 0.1,
            near_fraction: 0.0,
            // 4, not 2: the gradient inside leans outwards more (row `slope=2`).
            extension_slope: 4.0,
            extension: Extension::MinCost,
            rollout: RolloutConfig::default(),
            // The orientation basin over the whole of SO(3) (study `average_turn`).
            orient: OrientConfig {
                radius_rad: std::f32::consts::PI,
                ..OrientConfig::default()
            },
            body: BodyConfig::off(),
            lr: 5e-4,
            lr_final: None,
            // The average of the iterates: the last iterate is one draw of Adam's jitter
            // (row `field=before` and study `average_turn`).
            average: Some(0.999),
            clip: 1.0,
            seed: 0,
            // 20, not 10: at 10 the SE(3) goal losses bent the fit in front of `wall` towards
            // the straight bowl (row `dir=10`); at 1 they dominated and the field stayed nearly
            // the image field's bowl.
            w_direction: 20.0,
            w_progress: 20.0,
            // Steeper than 1 per metre: wall's far minima are φ's ripple against too shallow
            // a slope (study `progress_slope`).
            progress_slope: Some(SteepProgress::default()),
            w_scale: 0.1,
            w_anchor: 10.0,
            // The turn term, aimed at the nearer of q* and its twin (study `average_turn`).
            w_turn: 10.0,
            twin_targets: true,
            w_still: 0.0,
            still_beyond_m: 0.2,
            still_poses: 128,
            anchor_radius: 0.1,
            goal,
            val_points: 2048,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct DistillReport {
    /// Per term, the mean loss of each round.
    pub curves: std::collections::BTreeMap<String, Vec<f32>>,
    /// Fraction of validation free points where −∇_x φ agrees with −∇D (cos > 0): before, after.
    pub agreement_before: f32,
    pub agreement_after: f32,
    /// Mean cos(∇_x φ, ∇D) on the validation points: before, after.
    pub mean_cos_before: f32,
    pub mean_cos_after: f32,
    pub slope_target: f32,
    /// The same agreement on the validation points where D's path bends (∇̂D more than 30° from
    /// the straight line away from x*): behind obstacles, where the image field alone stalls.
    pub bent_points: usize,
    pub agreement_bent_before: f32,
    pub agreement_bent_after: f32,
    /// The validation points within 10 cm of the inflated hull, where clearance is decided:
    /// the mean cos(∇ₓφ, ∇D) and the fraction with cos > 0.9 there, before and after.
    pub near_points: usize,
    pub mean_cos_near_before: f32,
    pub mean_cos_near_after: f32,
    pub frac_cos09_near_before: f32,
    pub frac_cos09_near_after: f32,
    /// With on-policy examples: what the field's own descents did after each round.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rollouts: Vec<RolloutFigures>,
    /// With `rollout.keep_best`: the round (from 0) whose weights the distillation kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kept_round: Option<usize>,
}

/// A free pose: position, orientation (rotation matrix), ∇̂D at the position.
type FreePose = ([f32; 3], [[f32; 3]; 3], [f32; 3]);

/// Draws a pose: a voxel centre of `pool` jittered within its voxel, q from 𝓑's orientation
/// sampler, with ∇̂D′ there (the extended D, so also in the band's blocked voxels).
fn draw(
    nav: &NavField,
    pool: &[[f32; 3]],
    rng: &mut Rng,
    model: &Model,
    goal: &GoalConfig,
) -> Option<FreePose> {
    let base = pool[(rng.next_u64() % pool.len() as u64) as usize];
    let x = jitter(nav, base, rng);
    let dir = nav.direction(&x)?;
    let (_, rot, _) = sample_pose(rng, &model.grasp.x, &q_star(model), goal);
    Some((x, rot, dir))
}

/// Draws a visited pose (its rotation kept), jittered within its voxel, with ∇̂D′ there.
fn draw_visited(nav: &NavField, pool: &[VisitedPose], rng: &mut Rng) -> Option<FreePose> {
    let (base, rot) = pool[(rng.next_u64() % pool.len() as u64) as usize];
    let x = jitter(nav, base, rng);
    Some((x, rot, nav.direction(&x)?))
}

/// A uniform point in the voxel centred at `base`.
fn jitter(nav: &NavField, base: [f32; 3], rng: &mut Rng) -> [f32; 3] {
    let h = nav.grid.voxel as f32 / 2.0;
    std::array::from_fn(|j| base[j] + (rng.uniform() as f32 * 2.0 - 1.0) * h)
}

fn slopes(
    model: &Model,
    xs: &[[f32; 3]],
    rots: &[[[f32; 3]; 3]],
    dirs: &[[f32; 3]],
) -> (Vec<f32>, Vec<f32>) {
    let mut t = Tape::new();
    let vars = model.ps.bind(&mut t);
    let ev = model.se3(&mut t, &vars, xs, rots);
    let mut slope = Vec::new();
    let mut cosv = Vec::new();
    for i in 0..xs.len() {
        let g: [f32; 3] = std::array::from_fn(|j| t.val(ev.gx[j]).d[i]);
        let s = g[0] * dirs[i][0] + g[1] * dirs[i][1] + g[2] * dirs[i][2];
        let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        slope.push(s);
        cosv.push(if n > 0.0 { s / n } else { 0.0 });
    }
    (slope, cosv)
}

/// The distillation's loss terms, in the order of the report's curves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Term {
    Direction,
    Progress,
    Scale,
    Anchor,
    Pot,
    Mag,
    Align,
    Bowl,
    Basin,
    Stat,
    /// The orientation basin: its curve is written only when it is on, so that the reports of
    /// distillations made before it are unchanged.
    Orient,
    /// The turn term: likewise written only when it is on.
    Turn,
    /// The stillness term: likewise.
    Still,
    /// The body term: likewise.
    Body,
}

crate::goal::from_goal_term!(Term);

impl Term {
    const ALL: [Term; 14] = [
        Term::Direction,
        Term::Progress,
        Term::Scale,
        Term::Anchor,
        Term::Pot,
        Term::Mag,
        Term::Align,
        Term::Bowl,
        Term::Basin,
        Term::Stat,
        Term::Orient,
        Term::Turn,
        Term::Still,
        Term::Body,
    ];

    /// Its curve's name in the report.
    fn name(self) -> &'static str {
        match self {
            Term::Direction => "direction",
            Term::Progress => "progress",
            Term::Scale => "scale",
            Term::Anchor => "anchor",
            Term::Pot => "pot",
            Term::Mag => "mag",
            Term::Align => "align",
            Term::Bowl => "bowl",
            Term::Basin => "basin",
            Term::Stat => "stat",
            Term::Orient => "orient",
            Term::Turn => "turn",
            Term::Still => "still",
            Term::Body => "body",
        }
    }
}

/// Held-out free poses on which the agreement of −∇ₓφ with −∇D is measured before and after.
struct Validation {
    xs: Vec<[f32; 3]>,
    rots: Vec<[[f32; 3]; 3]>,
    dirs: Vec<[f32; 3]>,
    /// Those where D's path bends: ∇̂D more than 30° from the straight line away from x*.
    bent: Vec<usize>,
    /// Those within [`NEAR_HULL_M`] of the inflated hull.
    near: Vec<usize>,
}

/// "Next to the inflated hull", for the agreement figures.
const NEAR_HULL_M: f32 = 0.10;

/// Agreement figures on the validation poses.
struct Agreement {
    all: f32,
    bent: f32,
    mean_cos: f32,
    mean_cos_near: f32,
    frac_cos09_near: f32,
}

impl Validation {
    fn draw(nav: &NavField, model: &Model, cfg: &DistillConfig, rng: &mut Rng) -> Validation {
        let mut val = Vec::new();
        while val.len() < cfg.val_points.max(1) {
            if let Some(p) = draw(nav, &nav.free, rng, model, &cfg.goal) {
                val.push(p);
            }
        }
        let xs: Vec<[f32; 3]> = val.iter().map(|p| p.0).collect();
        let dirs: Vec<[f32; 3]> = val.iter().map(|p| p.2).collect();
        let bent = (0..xs.len())
            .filter(|&i| {
                let r: [f32; 3] = std::array::from_fn(|j| xs[i][j] - model.grasp.x[j]);
                let n = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt().max(1e-9);
                (r[0] * dirs[i][0] + r[1] * dirs[i][1] + r[2] * dirs[i][2]) / n
                    < 30f32.to_radians().cos()
            })
            .collect();
        let near = (0..xs.len())
            .filter(|&i| {
                nav.distance_to_blocked(&xs[i])
                    .is_some_and(|d| d <= NEAR_HULL_M)
            })
            .collect();
        Validation {
            xs,
            rots: val.iter().map(|p| p.1).collect(),
            dirs,
            bent,
            near,
        }
    }

    /// Mean ‖∇ₓφ‖ of the image-trained field: the slope target s₀.
    fn mean_norm(&self, model: &Model) -> f32 {
        let mut t = Tape::new();
        let vars = model.ps.bind(&mut t);
        let ev = model.se3(&mut t, &vars, &self.xs, &self.rots);
        (0..self.xs.len())
            .map(|i| {
                (0..3)
                    .map(|j| t.val(ev.gx[j]).d[i].powi(2))
                    .sum::<f32>()
                    .sqrt()
            })
            .sum::<f32>()
            / self.xs.len() as f32
    }

    fn agreement(&self, model: &Model) -> Agreement {
        let (_, c) = slopes(model, &self.xs, &self.rots, &self.dirs);
        let positive = |ix: &mut dyn Iterator<Item = usize>| ix.filter(|&i| c[i] > 0.0).count();
        Agreement {
            all: positive(&mut (0..c.len())) as f32 / c.len() as f32,
            bent: if self.bent.is_empty() {
                f32::NAN
            } else {
                positive(&mut self.bent.iter().copied()) as f32 / self.bent.len() as f32
            },
            mean_cos: c.iter().sum::<f32>() / c.len() as f32,
            mean_cos_near: self.near.iter().map(|&i| c[i]).sum::<f32>() / self.near.len() as f32,
            frac_cos09_near: self.near.iter().filter(|&&i| c[i] > 0.9).count() as f32
                / self.near.len() as f32,
        }
    }
}

/// The pools a batch is drawn from besides every free voxel.
struct Pools {
    /// The previous round's poses of smallest slope along ∇̂D.
    hard: Vec<[f32; 3]>,
    band: Vec<[f32; 3]>,
    near: Vec<[f32; 3]>,
    /// The previous round's descents' poses that went astray.
    visited: Vec<VisitedPose>,
}

/// One step's poses: from the band with probability `band_fraction`, else from the band's free
/// side with probability `near_fraction`, else from the visited poses with probability
/// `rollout.fraction`, else from the hard pool with probability `hard_fraction` after the first
/// round, otherwise from every free voxel.
fn draw_batch(
    nav: &NavField,
    pools: &Pools,
    round: usize,
    model: &Model,
    cfg: &DistillConfig,
    rng: &mut Rng,
) -> Result<Vec<FreePose>> {
    let mut batch = Vec::with_capacity(cfg.poses);
    let mut guard = 0;
    while batch.len() < cfg.poses && guard < cfg.poses * 20 {
        guard += 1;
        let pool = if (rng.uniform() as f32) < cfg.band_fraction && !pools.band.is_empty() {
            &pools.band
        // No draw at near_fraction 0 (nor at rollout.fraction 0), so that the stream (and
        // every earlier result) holds.
        } else if cfg.near_fraction > 0.0
            && (rng.uniform() as f32) < cfg.near_fraction
            && !pools.near.is_empty()
        {
            &pools.near
        } else if cfg.rollout.fraction > 0.0
            && (rng.uniform() as f32) < cfg.rollout.fraction
            && !pools.visited.is_empty()
        {
            if let Some(p) = draw_visited(nav, &pools.visited, rng) {
                batch.push(p);
            }
            continue;
        } else if (rng.uniform() as f32) < cfg.hard_fraction && round > 0 {
            &pools.hard
        } else {
            &nav.free
        };
        if let Some(p) = draw(nav, pool, rng, model, &cfg.goal) {
            batch.push(p);
        }
    }
    if batch.is_empty() {
        bail!("distill: no free pose with a defined ∇D");
    }
    Ok(batch)
}

/// The terms that make −∇ₓφ follow ∇̂D on the batch: direction (1 − cos), progress (a hinge
/// on the slope along ∇̂D) and scale (‖∇ₓφ‖ near s₀).
fn direction_terms(
    t: &mut Tape,
    gx: [Var; 3],
    batch: &[FreePose],
    (goal, mean_norm): (&[f32; 3], f32),
    cfg: &DistillConfig,
    terms: &mut Vec<(Term, f32, Var)>,
) {
    let dirs: Vec<[f32; 3]> = batch.iter().map(|p| p.2).collect();
    let (dot, norm) = dot_and_norm(t, gx, &dirs);
    if cfg.w_direction != 0.0 {
        terms.push((
            Term::Direction,
            cfg.w_direction,
            mean_one_minus_cos(t, dot, norm),
        ));
    }
    if cfg.w_progress != 0.0 {
        let neg = t.scale(dot, -1.0);
        let h = match cfg.progress_slope {
            None => t.add_scalar(neg, 1.0),
            Some(steep) => {
                let slopes: Vec<f32> = batch
                    .iter()
                    .map(|p| {
                        let d = (0..3).map(|j| (p.0[j] - goal[j]).powi(2)).sum::<f32>();
                        steep.slope(d.sqrt(), mean_norm)
                    })
                    .collect();
                match steep.hinge {
                    Hinge::Absolute => {
                        let slopes = t.leaf(Mat::from_vec(batch.len(), 1, slopes));
                        t.add(neg, slopes)
                    }
                    Hinge::Relative => {
                        let inv = slopes.iter().map(|m| 1.0 / m).collect();
                        let inv = t.leaf(Mat::from_vec(batch.len(), 1, inv));
                        let share = t.mul(neg, inv);
                        t.add_scalar(share, 1.0)
                    }
                }
            }
        };
        let r = t.relu(h);
        let r2 = t.mul(r, r);
        terms.push((Term::Progress, cfg.w_progress, t.mean(r2)));
    }
    if cfg.w_scale != 0.0 {
        let d = t.add_scalar(norm, -mean_norm);
        let d2 = t.mul(d, d);
        terms.push((Term::Scale, cfg.w_scale, t.mean(d2)));
    }
}

/// Poses within `anchor_radius` of x*, with the frozen image-trained field's φ as targets:
/// distillation must not move the goal.
fn anchor_term(
    t: &mut Tape,
    vars: &[Var],
    model: &Model,
    frozen: &Model,
    cfg: &DistillConfig,
    rng: &mut Rng,
) -> Option<Var> {
    let mut axs = Vec::new();
    let mut ars = Vec::new();
    let qs = q_star(model);
    let mut tries = 0;
    while axs.len() < 64 && tries < 10_000 {
        tries += 1;
        let (x, r, _) = sample_pose(rng, &model.grasp.x, &qs, &cfg.goal);
        let d: f32 = (0..3)
            .map(|j| (x[j] - model.grasp.x[j]).powi(2))
            .sum::<f32>()
            .sqrt();
        if d <= cfg.anchor_radius {
            axs.push(x);
            ars.push(r);
        }
    }
    if axs.is_empty() {
        return None;
    }
    let target = {
        let mut ft = Tape::new();
        let fv = frozen.ps.bind(&mut ft);
        let e = frozen.se3(&mut ft, &fv, &axs, &ars);
        ft.val(e.phi).clone()
    };
    let e = model.se3(t, vars, &axs, &ars);
    let tv = t.leaf(target);
    let d = t.sub(e.phi, tv);
    let d2 = t.mul(d, d);
    Some(t.mean(d2))
}

/// The weighted sum of `terms`; each term's value is added to `sums`, and a non-finite one
/// stops the run naming it.
fn weighted_total(
    t: &mut Tape,
    terms: Vec<(Term, f32, Var)>,
    sums: &mut [f64; Term::ALL.len()],
    round: usize,
    step: usize,
) -> Result<Var> {
    let mut total: Option<Var> = None;
    for (term, wt, v) in terms {
        let x = t.val(v).d[0];
        if !x.is_finite() {
            bail!(
                "distill round {round} step {step}: loss term `{}` is {x}",
                term.name()
            );
        }
        sums[term as usize] += x as f64;
        let s = t.scale(v, wt);
        total = Some(match total {
            None => s,
            Some(a) => t.add(a, s),
        });
    }
    total.ok_or_else(|| anyhow::anyhow!("distill: every weight is 0"))
}

/// Hard examples for the next round: of 4,096 fresh free poses, the quarter with the smallest
/// slope along ∇̂D.
fn hard_examples(
    nav: &NavField,
    model: &Model,
    cfg: &DistillConfig,
    rng: &mut Rng,
) -> Vec<[f32; 3]> {
    let mut cand = Vec::new();
    while cand.len() < 4096 {
        if let Some(p) = draw(nav, &nav.free, rng, model, &cfg.goal) {
            cand.push(p);
        }
    }
    let (s, _) = slopes(
        model,
        &cand.iter().map(|p| p.0).collect::<Vec<_>>(),
        &cand.iter().map(|p| p.1).collect::<Vec<_>>(),
        &cand.iter().map(|p| p.2).collect::<Vec<_>>(),
    );
    let mut idx: Vec<usize> = (0..cand.len()).collect();
    idx.sort_by(|&a, &b| s[a].total_cmp(&s[b]).then(a.cmp(&b)));
    idx[..cand.len() / 4].iter().map(|&i| cand[i].0).collect()
}

/// The twins the orientation terms aim at beside q* (none unless `twin_targets`).
fn twins(model: &Model, cfg: &DistillConfig) -> Vec<nalgebra::Matrix3<f64>> {
    if cfg.twin_targets {
        model.grasp.half_turn_twins()
    } else {
        Vec::new()
    }
}

/// One batch's loss terms, each with its weight: the direction terms and the turn term on the
/// batch, then the anchor and the goal terms (the order their weighted sum is taken in).
#[allow(clippy::too_many_arguments)]
fn step_terms(
    t: &mut Tape,
    vars: &[Var],
    ev: &crate::model::Se3Eval,
    batch: &[FreePose],
    rots: &[[[f32; 3]; 3]],
    model: &Model,
    frozen: &Model,
    mean_norm: f32,
    cfg: &DistillConfig,
    (nav, dist): (&NavField, Option<&BlockedDistance>),
    rng: &mut Rng,
) -> Vec<(Term, f32, Var)> {
    let mut terms: Vec<(Term, f32, Var)> = Vec::new();
    let twins = twins(model, cfg);
    direction_terms(
        t,
        ev.gx,
        batch,
        (&model.grasp.x, mean_norm),
        cfg,
        &mut terms,
    );
    if cfg.w_turn != 0.0 && !model.cfg.position_only {
        let v = turn_term(t, ev.gr, rots, &model.grasp.rot, &twins);
        terms.push((Term::Turn, cfg.w_turn, v));
    }
    if cfg.w_still != 0.0 && !model.cfg.position_only {
        if let Some(v) = still_term(
            t,
            vars,
            model,
            batch.iter().map(|p| p.0),
            mean_norm,
            (cfg.still_beyond_m, cfg.still_poses),
            rng,
        ) {
            terms.push((Term::Still, cfg.w_still, v));
        }
    }
    if cfg.w_anchor != 0.0 {
        if let Some(a) = anchor_term(t, vars, model, frozen, cfg, rng) {
            terms.push((Term::Anchor, cfg.w_anchor, a));
        }
    }
    for (term, wt, v) in goal_terms(model, t, vars, rng, &cfg.goal) {
        terms.push((Term::from(term), wt, v));
    }
    if let Some(v) = orient_term(model, t, vars, &cfg.orient, &twins, rng) {
        terms.push((Term::Orient, cfg.orient.weight, v));
    }
    if let Some(dist) = dist {
        let xs: Vec<[f32; 3]> = batch.iter().map(|p| p.0).collect();
        let g = (ev.gx, ev.gr);
        if let Some(v) = body_term(t, g, (&xs, rots), (nav, dist), &cfg.body, mean_norm) {
            terms.push((Term::Body, cfg.body.weight, v));
        }
    }
    terms
}

/// One step's gradients of the weighted loss on `batch`, clipped (each term's value added to
/// `sums`); a non-finite one stops the run.
fn step_gradients(
    (model, frozen): (&Model, &Model),
    batch: &[FreePose],
    mean_norm: f32,
    cfg: &DistillConfig,
    geometry: (&NavField, Option<&BlockedDistance>),
    (sums, round, step): (&mut [f64; Term::ALL.len()], usize, usize),
    rng: &mut Rng,
) -> Result<Vec<Mat>> {
    let xs: Vec<[f32; 3]> = batch.iter().map(|p| p.0).collect();
    let rots: Vec<[[f32; 3]; 3]> = batch.iter().map(|p| p.1).collect();
    let mut t = Tape::new();
    let vars = model.ps.bind(&mut t);
    let ev = model.se3(&mut t, &vars, &xs, &rots);
    let terms = step_terms(
        &mut t, &vars, &ev, batch, &rots, model, frozen, mean_norm, cfg, geometry, rng,
    );
    let loss = weighted_total(&mut t, terms, sums, round, step)?;
    let g = t.backward_to(loss, &vars);
    let mut grads = g.of_leaves(&vars, &model.ps.mats);
    if grads.iter().any(|g| g.d.iter().any(|x| !x.is_finite())) {
        bail!("distill round {round} step {step}: non-finite gradient");
    }
    clip_global_norm(&mut grads, cfg.clip);
    Ok(grads)
}

pub fn distill(
    model: &mut Model,
    nav: &NavField,
    cfg: &DistillConfig,
    progress: &mut dyn FnMut(usize, usize) -> Result<()>,
) -> Result<DistillReport> {
    let frozen = model.clone();
    let mut rng = Rng::new(cfg.seed ^ 0xD157);
    let val = Validation::draw(nav, model, cfg, &mut rng);
    let mean_norm = val.mean_norm(model);
    let mut report = report_before(&val, model, mean_norm);
    let mut opt = Adam::new(cfg.lr, &model.ps.mats);
    let mut pools = Pools {
        hard: nav.free.clone(),
        band: nav.band(cfg.band_m),
        near: nav.near(cfg.band_m),
        visited: Vec::new(),
    };
    let goal = (
        model.grasp.x.map(|v| v as f64),
        geom::arm::quat_to_wxyz(&q_star(model)),
    );
    let total = cfg.rounds * cfg.steps_per_round;
    let mut kept = KeptRounds::default();
    let mut best = BestRound::default();
    let mut average = cfg.average.map(|d| WeightAverage::new(d, &model.ps.mats));
    let body = (cfg.body.weight != 0.0 || cfg.rollout.body_touch_beyond_m.is_some())
        .then(|| BlockedDistance::new(nav));
    for round in 0..cfg.rounds {
        let mut sums = [0f64; Term::ALL.len()];
        for step in 0..cfg.steps_per_round {
            let batch = draw_batch(nav, &pools, round, model, cfg, &mut rng)?;
            let geometry = (nav, body.as_ref());
            let grads = step_gradients(
                (model, &frozen),
                &batch,
                mean_norm,
                cfg,
                geometry,
                (&mut sums, round, step),
                &mut rng,
            )?;
            let done = round * cfg.steps_per_round + step;
            opt.lr = cfg.lr_at(done, total);
            opt.step(&mut model.ps.mats, &grads);
            if let Some(a) = average.as_mut() {
                a.update(&model.ps.mats);
            }
            progress(done + 1, total)?;
        }
        push_curves(&mut report, &sums, cfg);
        pools.hard = hard_examples(nav, model, cfg, &mut rng);
        if cfg.rollout.fraction > 0.0 {
            let eval = crate::eval::PsiEval::new(model);
            let touch = body.as_ref().map(|d| (d, &cfg.body));
            let (visited, figures) = rollouts(&eval, nav, &goal, &cfg.rollout, touch, &mut rng);
            if let Some(score) = figures.reached_clear {
                best.offer(round, score, &model.ps.mats);
            }
            report.rollouts.push(figures);
            pools.visited = kept.push(visited, cfg.rollout.keep_rounds);
        }
    }
    if let Some((round, mats)) = best.take() {
        model.ps.mats = mats;
        report.kept_round = Some(round);
    }
    if let Some(a) = average {
        model.ps.mats = a.into_mats();
    }
    let after = val.agreement(model);
    report.agreement_after = after.all;
    report.agreement_bent_after = after.bent;
    report.mean_cos_after = after.mean_cos;
    report.mean_cos_near_after = after.mean_cos_near;
    report.frac_cos09_near_after = after.frac_cos09_near;
    Ok(report)
}

/// Each term's mean loss over the round (`sums` over its steps) onto the report's curves; the
/// terms that are off have none.
fn push_curves(report: &mut DistillReport, sums: &[f64], cfg: &DistillConfig) {
    for term in Term::ALL {
        if (term == Term::Orient && cfg.orient.weight == 0.0)
            || (term == Term::Turn && cfg.w_turn == 0.0)
            || (term == Term::Still && cfg.w_still == 0.0)
            || (term == Term::Body && cfg.body.weight == 0.0)
        {
            continue;
        }
        report
            .curves
            .entry(term.name().to_string())
            .or_default()
            .push((sums[term as usize] / cfg.steps_per_round.max(1) as f64) as f32);
    }
}

/// The weights of the round with the highest score so far (the first of equals).
#[derive(Default)]
struct BestRound {
    best: Option<(usize, f32, Vec<Mat>)>,
}

impl BestRound {
    fn offer(&mut self, round: usize, score: f32, mats: &[Mat]) {
        if self.best.as_ref().is_none_or(|b| score > b.1) {
            self.best = Some((round, score, mats.to_vec()));
        }
    }
    fn take(self) -> Option<(usize, Vec<Mat>)> {
        self.best.map(|(round, _, mats)| (round, mats))
    }
}

/// The report's figures before distillation, on the held-out poses.
fn report_before(val: &Validation, model: &Model, mean_norm: f32) -> DistillReport {
    let before = val.agreement(model);
    DistillReport {
        slope_target: mean_norm,
        bent_points: val.bent.len(),
        agreement_before: before.all,
        agreement_bent_before: before.bent,
        mean_cos_before: before.mean_cos,
        near_points: val.near.len(),
        mean_cos_near_before: before.mean_cos_near,
        frac_cos09_near_before: before.frac_cos09_near,
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::navfield::fixtures;

    const SLOPE: f32 = 2.0;

    fn half_blocked() -> NavField {
        fixtures::half_blocked(SLOPE)
    }

    #[test]
    fn inside_a_thin_wall_min_cost_points_through_it_and_min_cost_rising_out_by_the_nearer_face() {
        // A 5-voxel wall (rows 13..=17) with the goal behind it: round its end is ~30 cm
        // longer than through it, more than slope 2 × 5 cm, so min-cost's D′ falls through it.
        let (cost, _) = fixtures::behind_a_wall(13..=17, Extension::MinCost);
        let (rising, _) = fixtures::behind_a_wall(13..=17, Extension::MinCostRising);
        let at = |nav: &NavField, i: usize, j: usize| {
            let c = nav.grid.centre(i, j, 1);
            nav.direction(&[c.x as f32 + 0.002, c.y as f32, c.z as f32 + 0.002])
                .expect("defined")
        };
        // ∇D′'s y component: + rises towards the goal's side, so descent (−∇) goes back out.
        let high_face = 13;
        let low_face = 17;
        assert!(
            at(&cost, 10, high_face)[1] < -0.5,
            "min-cost tunnels: {:?}",
            at(&cost, 10, high_face)
        );
        assert!(
            at(&rising, 10, high_face)[1] > 0.5,
            "{:?}",
            at(&rising, 10, high_face)
        );
        assert!(
            at(&rising, 10, low_face)[1] < -0.5,
            "{:?}",
            at(&rising, 10, low_face)
        );
        // The sliding along the wall towards its end is kept inside it: D falls by 1 per metre
        // of +x there, beside the rise of 2 into the wall, so ∇̂D′ ≈ (−1, 2, 0)/√5.
        assert!(
            at(&rising, 10, high_face)[0] < -0.35,
            "{:?}",
            at(&rising, 10, high_face)
        );
        // In free space the two are one field.
        for (i, j) in [(5, 5), (10, 11), (20, 25), (27, 15)] {
            assert_eq!(at(&cost, i, j), at(&rising, i, j), "({i}, {j})");
        }
        assert_eq!(cost.d_ext, rising.d_ext);
    }

    /// A small model whose grasp lies in `half_blocked`'s free half.
    fn small_model() -> Model {
        use crate::model::{GraspBuffer, ModelConfig};
        let cfg = ModelConfig {
            width: 8,
            depth: 1,
            psi_width: 16,
            psi_depth: 2,
            features: 2,
            colour_width: 4,
            centre: [0.1, 0.1, 0.1],
            scale: 0.2,
            ..Default::default()
        };
        let grasp = GraspBuffer {
            x: [0.15, 0.1, 0.1],
            rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            o_c: [0.0, 0.0, -0.02],
            o_l: [0.0, 0.02, 0.0],
            o_r: [0.0, -0.02, 0.0],
        };
        Model::new(cfg, grasp, 5).unwrap()
    }

    /// A few short rounds with descents after each (with seed 1 the descents' share reached
    /// swings as the real ones do: 0, 0, 0, 6, 69, 69 % of 16).
    fn short(rounds: usize, keep_best: bool) -> DistillConfig {
        DistillConfig {
            rounds,
            seed: 1,
            steps_per_round: 40,
            poses: 64,
            val_points: 64,
            goal: GoalConfig {
                poses: 16,
                ..Default::default()
            },
            rollout: RolloutConfig {
                starts: 16,
                min_start_m: 0.02,
                tilt_deg: 10.0,
                keep_best,
                ..Default::default()
            },
            // Keeping a round's weights and averaging the iterates exclude each other.
            average: None,
            ..Default::default()
        }
    }

    #[test]
    fn keeping_the_best_round_ends_with_the_weights_of_a_distillation_stopped_after_it() {
        let nav = half_blocked();
        let mut kept = small_model();
        let report = distill(&mut kept, &nav, &short(6, true), &mut |_, _| Ok(())).unwrap();
        let scores: Vec<f32> = report
            .rollouts
            .iter()
            .map(|r| r.reached_clear.expect("recorded with keep_best"))
            .collect();
        let round = report.kept_round.expect("a round kept");
        let first_best = scores
            .iter()
            .position(|s| *s == scores.iter().copied().fold(f32::MIN, f32::max))
            .unwrap();
        assert_eq!(round, first_best, "{scores:?}");
        // Not the last: its descents reached as often as that round's, and the first is kept.
        assert!(round + 1 < scores.len(), "{scores:?}");
        // The same distillation stopped after that round: every draw before it is the same.
        let mut stopped = small_model();
        let plain = distill(&mut stopped, &nav, &short(round + 1, false), &mut |_, _| {
            Ok(())
        });
        assert!(plain.unwrap().kept_round.is_none());
        for (a, b) in kept.ps.mats.iter().zip(&stopped.ps.mats) {
            assert!(a
                .d
                .iter()
                .zip(&b.d)
                .all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }

    #[test]
    fn the_best_round_is_the_first_of_the_highest_scores() {
        let mats = |v: f32| vec![Mat::from_vec(1, 1, vec![v])];
        let mut best = BestRound::default();
        for (round, score) in [(0, 0.2), (1, 0.5), (2, 0.5), (3, 0.1)] {
            best.offer(round, score, &mats(round as f32));
        }
        let (round, m) = best.take().unwrap();
        assert_eq!((round, m[0].d[0]), (1, 1.0));
        assert!(BestRound::default().take().is_none());
    }

    #[test]
    fn the_learning_rate_falls_on_a_line_from_lr_at_the_first_step_to_lr_final_at_the_last() {
        let cfg = DistillConfig {
            lr: 1e-3,
            lr_final: Some(1e-4),
            ..Default::default()
        };
        let total = 11;
        assert_eq!(cfg.lr_at(0, total), 1e-3);
        assert!((cfg.lr_at(10, total) - 1e-4).abs() < 1e-9);
        assert!((cfg.lr_at(5, total) - 5.5e-4).abs() < 1e-9);
        assert!((1..total).all(|i| cfg.lr_at(i, total) < cfg.lr_at(i - 1, total)));
        let constant = DistillConfig::default();
        assert!((0..total).all(|i| constant.lr_at(i, total) == constant.lr));
    }

    #[test]
    fn an_average_at_decay_zero_is_the_last_iterate_and_a_longer_one_is_not() {
        let nav = half_blocked();
        let run = |average: Option<f32>| {
            let mut model = small_model();
            let cfg = DistillConfig {
                average,
                ..short(2, false)
            };
            distill(&mut model, &nav, &cfg, &mut |_, _| Ok(())).unwrap();
            model.ps.mats
        };
        let bits = |m: &[Mat]| -> Vec<u32> {
            m.iter()
                .flat_map(|x| x.d.iter().map(|v| v.to_bits()))
                .collect()
        };
        let (plain, last, averaged) = (run(None), run(Some(0.0)), run(Some(0.99)));
        assert_eq!(bits(&plain), bits(&last));
        assert_ne!(bits(&plain), bits(&averaged));
        assert!(averaged
            .iter()
            .flat_map(|m| m.d.iter())
            .all(|v| v.is_finite()));
    }

    #[test]
    fn the_config_refuses_an_average_beside_keep_best_and_a_decay_out_of_range() {
        let err = |cfg: DistillConfig| cfg.validate().unwrap_err().to_string();
        let mut both = short(2, true);
        both.average = Some(0.9);
        assert!(err(both).contains("distill.rollout.keep_best"));
        for bad in [1.0, -0.1, f32::NAN] {
            let cfg = DistillConfig {
                average: Some(bad),
                ..Default::default()
            };
            assert!(err(cfg).contains("distill.average"));
        }
        let cfg = DistillConfig {
            lr_final: Some(0.0),
            ..Default::default()
        };
        assert!(err(cfg).contains("distill.lr_final"));
    }

    #[test]
    fn the_progress_term_asks_for_one_per_metre_near_x_star_and_its_share_of_s0_far_from_it() {
        // Four gradients against ∇̂D = x̂ (slopes along it 0.5, 1.5, 2.5 and −1), the first
        // three 0.5 m from x*, the last 5 cm from it.
        let g = [
            [0.5f32, 0.3, 0.0],
            [1.5, 0.0, -2.0],
            [2.5, 1.0, 1.0],
            [-1.0, 0.0, 0.0],
        ];
        let at = [0.5f32, 0.5, 0.5, 0.05];
        let goal = [0.1f32, -0.2, 0.3];
        let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let batch: Vec<FreePose> = at
            .iter()
            .map(|d| ([goal[0], goal[1] + d, goal[2]], eye, [1.0, 0.0, 0.0]))
            .collect();
        let progress = |slope: Option<SteepProgress>, mean_norm: f32| {
            let mut t = Tape::new();
            let gx: [Var; 3] = std::array::from_fn(|j| {
                t.leaf(Mat::from_vec(g.len(), 1, g.iter().map(|v| v[j]).collect()))
            });
            let cfg = DistillConfig {
                w_direction: 0.0,
                w_scale: 0.0,
                w_progress: 1.0,
                progress_slope: slope,
                ..DistillConfig::default()
            };
            let mut terms = Vec::new();
            direction_terms(&mut t, gx, &batch, (&goal, mean_norm), &cfg, &mut terms);
            assert_eq!(terms.len(), 1);
            t.val(terms[0].2).d[0]
        };
        let by_hand = |far: f32| {
            let m = |d: f32| if d > 0.3 { far } else { 1.0 };
            let h = |(v, d): (&[f32; 3], &f32)| (m(*d) - v[0]).max(0.0).powi(2);
            g.iter().zip(&at).map(h).sum::<f32>() / 4.0
        };
        let relative_by_hand = |far: f32| {
            let m = |d: f32| if d > 0.3 { far } else { 1.0 };
            let h = |(v, d): (&[f32; 3], &f32)| (1.0 - v[0] / m(*d)).max(0.0).powi(2);
            g.iter().zip(&at).map(h).sum::<f32>() / 4.0
        };
        let steep = SteepProgress {
            share: 0.8,
            beyond_m: 0.25,
            ramp_m: 0.1,
            hinge: Hinge::Absolute,
        };
        assert_eq!(progress(None, 2.5), by_hand(1.0));
        let (got, want) = (progress(Some(steep), 2.5), by_hand(2.0));
        assert!((got - want).abs() < 1e-6, "{got} against {want}");
        assert!(by_hand(2.0) > by_hand(1.0) + 0.5);
        let relative = SteepProgress {
            hinge: Hinge::Relative,
            ..steep
        };
        let (got, want) = (progress(Some(relative), 2.5), relative_by_hand(2.0));
        assert!((got - want).abs() < 1e-6, "{got} against {want}");
        assert!((want - by_hand(2.0)).abs() > 0.3, "{want} {}", by_hand(2.0));
        // Between beyond_m and 0.1 m farther m rises on a line.
        assert_eq!(steep.slope(0.25, 2.5), 1.0);
        assert!((steep.slope(0.30, 2.5) - 1.5).abs() < 1e-6);
        assert_eq!(steep.slope(0.35, 2.5), 2.0);
        // With neither a distance nor a ramp, the steep slope everywhere, x* included.
        let everywhere = SteepProgress {
            beyond_m: 0.0,
            ramp_m: 0.0,
            ..steep
        };
        assert_eq!(everywhere.slope(0.0, 2.5), 2.0);
        assert_eq!(everywhere.slope(0.05, 2.5), 2.0);
    }

    #[test]
    fn every_loss_term_is_listed_once_at_its_own_index_with_its_own_name() {
        for (i, t) in Term::ALL.iter().enumerate() {
            assert_eq!(*t as usize, i, "{t:?}");
        }
        let names: std::collections::HashSet<&str> = Term::ALL.iter().map(|t| t.name()).collect();
        assert_eq!(names.len(), Term::ALL.len());
    }

    #[test]
    fn the_band_and_its_free_side_hold_the_voxels_within_its_width_of_the_wall() {
        let nav = half_blocked();
        let band = nav.band(0.03);
        // Blocked columns i = 7, 8, 9 lie within 3 cm of the free column i = 10.
        assert_eq!(band.len(), 3 * 20 * 20);
        assert!(
            band.iter().all(|p| (0.065..0.095).contains(&p[0])),
            "{band:?}"
        );
        assert!((nav.to_free[nav.grid.idx(9, 5, 5)] - 0.01).abs() < 1e-6);
        assert!((nav.to_blocked[nav.grid.idx(12, 5, 5)] - 0.03).abs() < 1e-6);
        // Its free side: the reachable columns i = 10, 11, 12, within 3 cm of the wall.
        let near = nav.near(0.03);
        assert_eq!(near.len(), 3 * 20 * 20);
        assert!(
            near.iter().all(|p| (0.095..0.125).contains(&p[0])),
            "{near:?}"
        );
    }

    #[test]
    fn the_extended_navigation_function_rises_into_the_obstacle_so_that_descent_leads_out() {
        let nav = half_blocked();
        // D′ = D at the free face (i = 10: 0.09) + slope × distance from it.
        for i in [9, 7, 3] {
            let want = 0.09 + SLOPE * (10 - i) as f32 * 0.01;
            let got = nav.d_ext[nav.grid.idx(i, 5, 5)];
            assert!((got - want).abs() < 1e-5, "i = {i}: {got} vs {want}");
        }
        assert_eq!(
            nav.d_ext[nav.grid.idx(15, 5, 5)],
            nav.d[nav.grid.idx(15, 5, 5)]
        );
        // Ascent points into the wall inside it and away from x* outside: −x in both.
        for p in [[0.08, 0.1, 0.1], [0.15, 0.1, 0.1], [0.095, 0.1, 0.1]] {
            let g = nav.direction(&p).expect("defined");
            assert!(g[0] < -0.99, "{p:?}: {g:?}");
        }
    }
}
