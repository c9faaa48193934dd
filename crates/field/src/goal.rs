//! The SE(3) goal losses (paper Sec. IV-E) and their pose sampler 𝓑, shared by training and
//! distillation: L_pot pins φ(x*, q*) to zero, L_mag, L_align and L_bowl shape φ over poses
//! drawn about the grasp, and (beyond the paper) the goal basin and the stationarity at the grasp.
//!
//! L_align uses the corrected sign: 1 − cos(−g, t), g = [∇_x φ; s ∇_r φ], t = [x* − x; −s r].

use autodiff::{Mat, Tape, Var};
use geom::checks::{at_least, non_negative, positive, require, within};
use geom::rng::Rng;
use nalgebra::{Unit, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::eval::rot_f32;
use crate::model::{Model, Se3Eval};

/// The goal losses' weights.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct GoalWeights {
    /// L_pot (the paper's λ_pot): φ(x*, q*)² pinned to zero.
    pub pot: f32,
    /// L_mag (λ_mag): the hinge on a weak combined gradient at poses from 𝓑.
    pub mag: f32,
    /// L_align (λ_align): 1 − cos of the gradient against the way back to the grasp.
    pub align: f32,
    /// L_bowl: the hinge φ ≥ ‖x − x*‖ + d_q(q, q*) over the full orientation ball.
    pub bowl: f32,
    /// The goal basin (beyond the paper): near x*, −∇ψ follows the direction of the model's
    /// `basin` shape (the anisotropic bowl about x* by default, under which the three-point φ has
    /// its orientation minimum at q*).
    pub basin: f32,
    /// Stationarity at the grasp (beyond the paper): ‖∇_x φ‖² + ‖∇_r φ‖²/s² at (x*, q*), so that
    /// φ's minimum sits at q* and not a few degrees off it.
    pub stat: f32,
}

impl Default for GoalWeights {
    fn default() -> Self {
        GoalWeights {
            pot: 50.0,
            mag: 10.0,
            align: 50.0,
            bowl: 20.0,
            basin: 100.0,
            stat: 10.0,
        }
    }
}

/// The goal losses' sampler, constants and weights.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct GoalConfig {
    /// Poses from 𝓑 per mini-batch (and points of the goal basin).
    pub poses: usize,
    /// γ_min of L_mag.
    pub gamma_min: f32,
    /// Position–rotation coupling s (m/rad).
    pub s: f32,
    /// 𝓑: the position std (m) of its poses about x* (the paper's s_p).
    pub sample_pos_std: f32,
    /// 𝓑: the radius (rad) of its orientations' geodesic ball about q* (the paper's s_q).
    pub sample_rot_radius: f32,
    /// The share of 𝓑's poses drawn locally, with `local_pos_std` and `local_radius`.
    pub local_fraction: f32,
    /// The local poses' position std (m) about x*.
    pub local_pos_std: f32,
    /// The local poses' orientation radius (rad) about q*.
    pub local_radius: f32,
    /// The goal basin's points: x* + N(0, basin_std² I) (m), `poses` of them per mini-batch.
    pub basin_std: f32,
    /// The loss weights.
    pub weights: GoalWeights,
}

impl Default for GoalConfig {
    fn default() -> Self {
        GoalConfig {
            poses: 256,
            gamma_min: 0.1,
            s: 0.2,
            sample_pos_std: 0.5,
            sample_rot_radius: std::f32::consts::PI,
            // The local poses are what teaches φ the grasp's orientation: with every position
            // drawn at 0.5 m std, fewer than 1 pose in 1,000 came within 5 cm of x*, where the
            // three points' ψ values differ enough to tell orientations apart.
            local_fraction: 0.3,
            local_pos_std: 0.05,
            local_radius: 0.7,
            basin_std: 0.05,
            weights: GoalWeights::default(),
        }
    }
}

impl GoalConfig {
    /// Ranges serde cannot check: every field, the first one out of range named (`what`: where
    /// the config sits, e.g. `train` or `distill.goal`).
    pub fn validate(&self, what: &str) -> anyhow::Result<()> {
        let name = |field: &str| format!("{what}.{field}");
        at_least(&name("poses"), self.poses, 1)?;
        for (field, v) in [
            ("s", self.s),
            ("sample_pos_std", self.sample_pos_std),
            ("local_pos_std", self.local_pos_std),
            ("basin_std", self.basin_std),
        ] {
            positive(&name(field), v as f64)?;
        }
        non_negative(&name("gamma_min"), self.gamma_min as f64)?;
        let w = &self.weights;
        for (field, v) in [
            ("weights.pot", w.pot),
            ("weights.mag", w.mag),
            ("weights.align", w.align),
            ("weights.bowl", w.bowl),
            ("weights.basin", w.basin),
            ("weights.stat", w.stat),
        ] {
            non_negative(&name(field), v as f64)?;
        }
        let pi = std::f32::consts::PI;
        for (field, v) in [
            ("sample_rot_radius", self.sample_rot_radius),
            ("local_radius", self.local_radius),
        ] {
            require(v > 0.0 && v <= pi, &name(field), "in (0, π]", v)?;
        }
        within(
            &name("local_fraction"),
            self.local_fraction as f64,
            0.0,
            1.0,
        )
    }
}

/// `From<GoalTerm>` for a loss-term enum that has a variant of each goal term's name.
macro_rules! from_goal_term {
    ($term:ident) => {
        impl From<$crate::goal::GoalTerm> for $term {
            fn from(t: $crate::goal::GoalTerm) -> $term {
                use $crate::goal::GoalTerm as G;
                match t {
                    G::Pot => $term::Pot,
                    G::Mag => $term::Mag,
                    G::Align => $term::Align,
                    G::Bowl => $term::Bowl,
                    G::Basin => $term::Basin,
                    G::Stat => $term::Stat,
                }
            }
        }
    };
}
pub(crate) use from_goal_term;

/// The goal losses, each where its weight is not 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GoalTerm {
    Pot,
    Mag,
    Align,
    Bowl,
    Basin,
    Stat,
}

/// The goal losses on one mini-batch as (term, weight, unweighted value), in the order they
/// are summed (L_pot, L_mag, L_align, L_bowl, the basin, the stationarity); each where its
/// weight is not 0.
pub fn goal_terms(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    rng: &mut Rng,
    cfg: &GoalConfig,
) -> Vec<(GoalTerm, f32, Var)> {
    let w = &cfg.weights;
    let mut terms = Vec::new();
    if w.pot != 0.0 {
        let ev = model.se3(t, vars, &[model.grasp.x], &[model.grasp.rot]);
        let p2 = t.mul(ev.phi, ev.phi);
        terms.push((GoalTerm::Pot, w.pot, t.sum(p2)));
    }
    let [mag, align, bowl] = pose_losses(model, t, vars, rng, cfg);
    for (term, wt, v) in [
        (GoalTerm::Mag, w.mag, mag),
        (GoalTerm::Align, w.align, align),
        (GoalTerm::Bowl, w.bowl, bowl),
    ] {
        if let Some(v) = v {
            terms.push((term, wt, v));
        }
    }
    if let Some(v) = basin_loss(model, t, vars, rng, cfg) {
        terms.push((GoalTerm::Basin, w.basin, v));
    }
    if let Some(v) = stationarity(model, t, vars, cfg) {
        terms.push((GoalTerm::Stat, w.stat, v));
    }
    terms
}

/// A pose from 𝓑: position ~ N(x*, std² I), orientation q = exp(r) q* with |r| uniform in
/// [0, radius] (the local fraction with `local_pos_std` and `local_radius`). Returns (x, R(q), r).
pub fn sample_pose(
    rng: &mut Rng,
    x_star: &[f32; 3],
    q_star: &UnitQuaternion<f64>,
    cfg: &GoalConfig,
) -> ([f32; 3], [[f32; 3]; 3], [f32; 3]) {
    let local = rng.uniform() < cfg.local_fraction as f64;
    let (pos_std, radius) = if local {
        (cfg.local_pos_std, cfg.local_radius)
    } else {
        (cfg.sample_pos_std, cfg.sample_rot_radius)
    };
    let x = std::array::from_fn(|j| x_star[j] + pos_std * rng.normal() as f32);
    let radius = radius as f64;
    let axis = rng.unit_vector();
    let angle = rng.uniform() * radius;
    let r = axis * angle;
    let q = UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), angle) * q_star;
    (x, rot_f32(&q), [r.x as f32, r.y as f32, r.z as f32])
}

/// The grasp's orientation q*.
pub fn q_star(model: &Model) -> UnitQuaternion<f64> {
    let r = model.grasp.rot;
    let m = nalgebra::Matrix3::from_fn(|i, j| r[i][j] as f64);
    UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
}

/// The stationarity term at (x*, q*): ‖∇_x φ‖² + ‖∇_r φ‖²/s² (None at weight 0 or in
/// position-only mode, whose ablation keeps the paper's losses).
fn stationarity(model: &Model, t: &mut Tape, vars: &[Var], cfg: &GoalConfig) -> Option<Var> {
    if cfg.weights.stat == 0.0 || model.cfg.position_only {
        return None;
    }
    let ev = model.se3(t, vars, &[model.grasp.x], &[model.grasp.rot]);
    let inv_s2 = 1.0 / (cfg.s * cfg.s);
    let mut total: Option<Var> = None;
    for (g, w) in ev
        .gx
        .iter()
        .map(|g| (*g, 1.0))
        .chain(ev.gr.iter().map(|g| (*g, inv_s2)))
    {
        let g2 = t.mul(g, g);
        let g2 = t.scale(g2, w);
        total = Some(total.map_or(g2, |s| t.add(s, g2)));
    }
    total.map(|v| t.sum(v))
}

/// The goal basin term: mean 1 − cos(∇ψ(p), the basin's direction at p) at points around x*
/// (None at weight 0 or in position-only mode, where there is no orientation to fix).
fn basin_loss(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    rng: &mut Rng,
    cfg: &GoalConfig,
) -> Option<Var> {
    if cfg.weights.basin == 0.0 || model.cfg.position_only {
        return None;
    }
    let x_star = model.grasp.x;
    let pts: Vec<[f32; 3]> = (0..cfg.poses)
        .map(|_| std::array::from_fn(|j| x_star[j] + cfg.basin_std * rng.normal() as f32))
        .collect();
    let dirs = model.grasp.basin_directions(model.cfg.basin, &pts);
    let m = Mat::from_vec(pts.len(), 3, pts.into_iter().flatten().collect());
    let (_, g) = model.psi_grad(t, vars, &m);
    let (dot, norm) = dot_and_norm(t, g, &dirs);
    Some(mean_one_minus_cos(t, dot, norm))
}

/// The SE(3) goal losses on a batch of poses; returns (L_mag, L_align, L_bowl) as tape scalars
/// (unweighted; None where the weight is 0).
fn pose_losses(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    rng: &mut Rng,
    cfg: &GoalConfig,
) -> [Option<Var>; 3] {
    let w = &cfg.weights;
    if w.mag == 0.0 && w.align == 0.0 && w.bowl == 0.0 {
        return [None, None, None];
    }
    let qs = q_star(model);
    let x_star = model.grasp.x;
    let mut xs = Vec::new();
    let mut rots = Vec::new();
    let mut rv = Vec::new();
    for _ in 0..cfg.poses {
        let (x, r, v) = sample_pose(rng, &x_star, &qs, cfg);
        xs.push(x);
        rots.push(r);
        rv.push(v);
    }
    let pos_only = model.cfg.position_only;
    let ev = model.se3(t, vars, &xs, &rots);
    let s = if pos_only { 0.0 } else { cfg.s };
    let sq = |t: &mut Tape, v: [Var; 3]| {
        let a = t.mul(v[0], v[0]);
        let b = t.mul(v[1], v[1]);
        let c = t.mul(v[2], v[2]);
        let ab = t.add(a, b);
        t.add(ab, c)
    };
    let gx2 = sq(t, ev.gx);
    let gr2 = sq(t, ev.gr);
    let gr2s = t.scale(gr2, s * s);
    let g2 = t.add(gx2, gr2s);
    let g2e = t.add_scalar(g2, 1e-12);
    let gnorm = t.sqrt(g2e);
    let mag = (w.mag != 0.0).then(|| {
        let neg = t.scale(gnorm, -1.0);
        let h = t.add_scalar(neg, cfg.gamma_min);
        let r = t.relu(h);
        t.mean(r)
    });
    let align = (w.align != 0.0).then(|| align_loss(t, &ev, gnorm, &xs, &rv, &x_star, s));
    let bowl = (w.bowl != 0.0).then(|| {
        let floor: Vec<f32> = xs
            .iter()
            .zip(&rv)
            .map(|(x, r)| {
                let dx = (0..3)
                    .map(|j| (x[j] - x_star[j]).powi(2))
                    .sum::<f32>()
                    .sqrt();
                let dq = if pos_only {
                    0.0
                } else {
                    (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt()
                };
                dx + dq
            })
            .collect();
        let f = col(t, floor);
        let d = t.sub(f, ev.phi);
        let r = t.relu(d);
        t.mean(r)
    });
    [mag, align, bowl]
}

/// L_align: mean (1 − cos(−g, t)) over poses (xs, rotation vectors rv to q*), g = ∇φ of
/// norm `gnorm` and t = [x* − x; −s r] the way to the goal.
fn align_loss(
    t: &mut Tape,
    ev: &Se3Eval,
    gnorm: Var,
    xs: &[[f32; 3]],
    rv: &[[f32; 3]],
    x_star: &[f32; 3],
    s: f32,
) -> Var {
    // cos(−g, t) = −(g·t) / (|g| |t|), t = [x* − x; −s r].
    let tx: Vec<[f32; 3]> = xs
        .iter()
        .map(|x| std::array::from_fn(|j| x_star[j] - x[j]))
        .collect();
    let tr: Vec<[f32; 3]> = rv
        .iter()
        .map(|r| std::array::from_fn(|j| -s * r[j]))
        .collect();
    let tnorm: Vec<f32> = tx
        .iter()
        .zip(&tr)
        .map(|(a, b)| {
            (a.iter().chain(b).map(|v| v * v).sum::<f32>())
                .sqrt()
                .max(1e-9)
        })
        .collect();
    let mut dot: Option<Var> = None;
    for j in 0..3 {
        let cx = col(t, tx.iter().zip(&tnorm).map(|(v, n)| v[j] / n).collect());
        let cr = col(
            t,
            tr.iter().zip(&tnorm).map(|(v, n)| s * v[j] / n).collect(),
        );
        let a = t.mul(ev.gx[j], cx);
        let b = t.mul(ev.gr[j], cr);
        let ab = t.add(a, b);
        dot = Some(match dot {
            None => ab,
            Some(d) => t.add(d, ab),
        });
    }
    let cosv = t.div(dot.expect("3 axes"), gnorm); // = g·t̂ / |g| = −cos(−g, t)
    let one_minus = t.add_scalar(cosv, 1.0); // 1 − cos(−g, t) = 1 + g·t̂/|g|
    t.mean(one_minus)
}

/// An n×1 column on the tape.
pub(crate) fn col(t: &mut Tape, v: Vec<f32>) -> Var {
    let n = v.len();
    t.leaf(Mat::from_vec(n, 1, v))
}

/// Per row, g·d̂ and ‖g‖ (softened by 1e-12 under the root) of the n×1 columns `g` against the
/// unit directions `dirs`.
pub(crate) fn dot_and_norm(t: &mut Tape, g: [Var; 3], dirs: &[[f32; 3]]) -> (Var, Var) {
    let mut dot: Option<Var> = None;
    let mut n2: Option<Var> = None;
    for (j, &gj) in g.iter().enumerate() {
        let dj = col(t, dirs.iter().map(|d| d[j]).collect());
        let a = t.mul(gj, dj);
        dot = Some(dot.map_or(a, |s| t.add(s, a)));
        let b = t.mul(gj, gj);
        n2 = Some(n2.map_or(b, |s| t.add(s, b)));
    }
    let n2 = t.add_scalar(n2.expect("3 axes"), 1e-12);
    (dot.expect("3 axes"), t.sqrt(n2))
}

/// The mean of 1 − dot/norm: a direction loss from [`dot_and_norm`].
pub(crate) fn mean_one_minus_cos(t: &mut Tape, dot: Var, norm: Var) -> Var {
    let cos = t.div(dot, norm);
    let neg = t.scale(cos, -1.0);
    let one_minus = t.add_scalar(neg, 1.0);
    t.mean(one_minus)
}
