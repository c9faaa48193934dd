//! Image-supervised training (paper Sec. IV-B–IV-E).
//!
//! Per step, `accum` mini-batches of `rays` pixel rays: stratified samples, volume-rendering
//! weights w_i = T_i α_i, photometric loss L_c; the projected-gradient loss L_g; and the SE(3)
//! goal losses on `poses` poses drawn from the sampler 𝓑. Gradients are averaged over the
//! mini-batches, clipped to a global norm, and applied with Adam.
//!
//! Choices where the paper is terse (all params):
//! - L_g uses the image-plane Jacobian (∂φ/∂u = Z g_c,x / f_x, ∂φ/∂v = −Z g_c,y / f_y; v points
//!   down), evaluates ∇ψ only at the `topk` samples of each ray with the largest rendering
//!   weight, and treats those weights and w_aniso as constants (L_g trains ψ, not σ).
//! - The 2D targets span orders of magnitude (β_g = 2000): `lg_mode = "direction"` compares
//!   softly normalised vectors v / sqrt(|v|² + ε²) (ε = `lg_eps_pred` for the prediction,
//!   `lg_eps_target` px⁻¹·potential for the target) — the direction of descent in the image is
//!   what the projection can observe; the magnitude is set by L_mag.
//! - L_mv (position-only): the rendered 2D gradient must vanish on the rays through the goal
//!   mask's centroid in every view, where the observed 2D field is flat.

use anyhow::{bail, Result};
use autodiff::optim::{clip_global_norm, Accumulator, Adam};
use autodiff::{Mat, Tape, Var};
use geom::camera::Camera;
use geom::checks::{at_least, non_negative, positive, require};
use geom::rng::Rng;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::goal::{col, goal_terms, q_star, sample_pose, GoalConfig, GoalWeights};
use crate::model::Model;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Weights {
    /// L_c: the NeRF colour loss (rendered against the views' pixels).
    pub c: f32,
    /// L_g: the rendered 3D gradient against the 2D potentials' gradients.
    pub g: f32,
    /// L_pot (the paper's λ_pot): φ(x*, q*)² pinned to zero.
    pub pot: f32,
    /// L_mag (λ_mag): the hinge on a weak combined gradient at poses from 𝓑.
    pub mag: f32,
    /// L_align (λ_align): 1 − cos of the gradient against the way back to the grasp.
    pub align: f32,
    /// L_bowl: the hinge φ ≥ ‖x − x*‖ + d_q(q, q*) over the full orientation ball.
    pub bowl: f32,
    /// L_mv: the multi-view projection consistency of the goal centre.
    pub mv: f32,
    /// The goal basin (beyond the paper): near x*, −∇ψ follows the direction of the model's
    /// `basin` shape (the anisotropic bowl about x* by default, under which the three-point φ has
    /// its orientation minimum at q*).
    pub basin: f32,
    /// Stationarity at the grasp (beyond the paper): ‖∇_x φ‖² + ‖∇_r φ‖²/s² at (x*, q*), so that
    /// φ's minimum sits at q* and not a few degrees off it.
    pub stat: f32,
}
impl Default for Weights {
    fn default() -> Self {
        let g = GoalWeights::default();
        Weights {
            c: 1.0,
            g: 2.0,
            pot: g.pot,
            mag: g.mag,
            align: g.align,
            bowl: g.bowl,
            mv: 1.0,
            basin: g.basin,
            stat: g.stat,
        }
    }
}

/// How L_g compares the rendered and the target 2D gradients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LgMode {
    /// Softly normalised directions (the targets span orders of magnitude).
    Direction,
    /// The raw vectors, as the paper writes L_g.
    Raw,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser steps (Adam).
    pub steps: usize,
    /// Rays per mini-batch.
    pub rays: usize,
    /// Mini-batches accumulated per optimiser step.
    pub accum: usize,
    /// Stratified samples per ray.
    pub samples: usize,
    /// Samples per ray (largest weights) where ∇ψ enters L_g.
    pub topk: usize,
    /// Poses from 𝓑 per mini-batch for the SE(3) goal losses.
    pub poses: usize,
    /// Adam's learning rate.
    pub lr: f32,
    /// Global-norm gradient clipping.
    pub clip: f32,
    /// Seed of the initial weights and of every draw (rays, poses).
    pub seed: u64,
    /// The loss weights.
    pub weights: Weights,
    /// β of w_aniso = exp(β(1 − (d̂·ĝ)²)); 0 switches w_aniso off.
    pub beta_aniso: f32,
    /// How L_g compares the rendered and the target 2D gradients.
    pub lg_mode: LgMode,
    /// ε of the rendered gradient's soft normalisation v / √(|v|² + ε²) in L_g.
    pub lg_eps_pred: f32,
    /// ε of the target gradient's soft normalisation (px⁻¹·potential) in L_g.
    pub lg_eps_target: f32,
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
    /// Every k-th view is held out for validation.
    pub holdout_every: usize,
    /// Loss curves record the mean over each block of this many steps.
    pub log_every: usize,
    /// Validation poses for the gradient-alignment score.
    pub val_poses: usize,
}
impl Default for TrainConfig {
    fn default() -> Self {
        let g = GoalConfig::default();
        TrainConfig {
            steps: 1500,
            rays: 256,
            accum: 1,
            samples: 32,
            topk: 4,
            poses: g.poses,
            lr: 5e-4,
            clip: 1.0,
            seed: 0,
            weights: Weights::default(),
            beta_aniso: 1.0,
            lg_mode: LgMode::Direction,
            lg_eps_pred: 1e-3,
            lg_eps_target: 1.0,
            gamma_min: g.gamma_min,
            s: g.s,
            sample_pos_std: g.sample_pos_std,
            sample_rot_radius: g.sample_rot_radius,
            local_fraction: g.local_fraction,
            local_pos_std: g.local_pos_std,
            local_radius: g.local_radius,
            basin_std: g.basin_std,
            holdout_every: 8,
            log_every: 50,
            val_poses: 1024,
        }
    }
}

impl TrainConfig {
    /// The goal losses' settings among these (training keeps them flat, as its params were
    /// first written).
    pub fn goal(&self) -> GoalConfig {
        let w = &self.weights;
        GoalConfig {
            poses: self.poses,
            gamma_min: self.gamma_min,
            s: self.s,
            sample_pos_std: self.sample_pos_std,
            sample_rot_radius: self.sample_rot_radius,
            local_fraction: self.local_fraction,
            local_pos_std: self.local_pos_std,
            local_radius: self.local_radius,
            basin_std: self.basin_std,
            weights: GoalWeights {
                pot: w.pot,
                mag: w.mag,
                align: w.align,
                bowl: w.bowl,
                basin: w.basin,
                stat: w.stat,
            },
        }
    }

    /// Ranges serde cannot check: every field, the first one out of range named (`what`: where
    /// the config sits, e.g. `train`).
    pub fn validate(&self, what: &str) -> anyhow::Result<()> {
        let name = |field: &str| format!("{what}.{field}");
        for (field, v) in [
            ("steps", self.steps),
            ("rays", self.rays),
            ("accum", self.accum),
            ("samples", self.samples),
            ("log_every", self.log_every),
            ("val_poses", self.val_poses),
        ] {
            at_least(&name(field), v, 1)?;
        }
        let topk_rule = format!("in 1..=samples ({})", self.samples);
        let topk_ok = (1..=self.samples).contains(&self.topk);
        require(topk_ok, &name("topk"), &topk_rule, self.topk)?;
        // Every k-th view held out: at 1 every view would be, and nothing trained on.
        at_least(&name("holdout_every"), self.holdout_every, 2)?;
        for (field, v) in [
            ("lr", self.lr),
            ("clip", self.clip),
            ("lg_eps_pred", self.lg_eps_pred),
            ("lg_eps_target", self.lg_eps_target),
        ] {
            positive(&name(field), v as f64)?;
        }
        let w = &self.weights;
        for (field, v) in [
            ("weights.c", w.c),
            ("weights.g", w.g),
            ("weights.mv", w.mv),
            ("beta_aniso", self.beta_aniso),
        ] {
            non_negative(&name(field), v as f64)?;
        }
        self.goal().validate(what)
    }
}

/// One posed view with its supervision.
pub struct View {
    pub cam: Camera,
    /// h×w×3 in [0, 1].
    pub rgb: Vec<f32>,
    /// h×w×2: ∂φ/∂u, ∂φ/∂v.
    pub grad: Vec<f32>,
    /// Centroid (u, v) of the goal mask, if the goal is visible.
    pub goal_centroid: Option<(f32, f32)>,
}

pub struct Dataset {
    pub views: Vec<View>,
    pub near: f32,
    pub far: f32,
}

/// Training's loss terms, in the order of the report's curves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Term {
    Colour,
    Gradient,
    Pot,
    Mag,
    Align,
    Bowl,
    Multiview,
    Basin,
    Stat,
}

crate::goal::from_goal_term!(Term);

impl Term {
    const ALL: [Term; 9] = [
        Term::Colour,
        Term::Gradient,
        Term::Pot,
        Term::Mag,
        Term::Align,
        Term::Bowl,
        Term::Multiview,
        Term::Basin,
        Term::Stat,
    ];

    /// Its curve's name in the report (L_c, L_g, …).
    fn name(self) -> &'static str {
        match self {
            Term::Colour => "c",
            Term::Gradient => "g",
            Term::Pot => "pot",
            Term::Mag => "mag",
            Term::Align => "align",
            Term::Bowl => "bowl",
            Term::Multiview => "mv",
            Term::Basin => "basin",
            Term::Stat => "stat",
        }
    }
}

/// Each term's value of one mini-batch, by [`Term`] (0 where it is off).
type TermValues = [f32; Term::ALL.len()];

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct TrainReport {
    /// Term -> mean per logging block.
    pub curves: std::collections::BTreeMap<String, Vec<f32>>,
    pub total: Vec<f32>,
    pub steps: usize,
    pub train_views: Vec<usize>,
    pub val_views: Vec<usize>,
    pub psnr_val: f32,
    pub psnr_train: f32,
    /// PSNR on the validation views of predicting the training views' mean colour everywhere:
    /// the floor a colour head that learned nothing would reach.
    pub psnr_val_mean_colour: f32,
    /// Mean cos(−g, t) in the coupled SE(3) space on validation poses ("Grad. q.").
    pub grad_alignment: f32,
    /// Mean cos(−∇_x φ, x* − x): position part only.
    pub grad_alignment_position: f32,
}

struct Ray {
    o: [f32; 3],
    d: [f32; 3],
    view: usize,
    u: usize,
    v: usize,
}

fn ray_of(data: &Dataset, view: usize, u: usize, v: usize) -> Ray {
    let (o, d) = data.views[view].cam.ray(u, v);
    Ray {
        o: [o.x as f32, o.y as f32, o.z as f32],
        d: [d.x as f32, d.y as f32, d.z as f32],
        view,
        u,
        v,
    }
}

/// Sample points of rays: R·N × 3 points, N × 3 dirs per ray, and depths t.
fn sample_points(
    rays: &[Ray],
    n: usize,
    near: f32,
    far: f32,
    jitter: Option<&mut Rng>,
) -> (Mat, Mat, Vec<f32>) {
    let mut pts = Vec::with_capacity(rays.len() * n * 3);
    let mut dirs = Vec::with_capacity(rays.len() * n * 3);
    let mut ts = Vec::with_capacity(rays.len() * n);
    let dt = (far - near) / n as f32;
    let mut jitter = jitter;
    for r in rays {
        for i in 0..n {
            let u = match jitter.as_deref_mut() {
                Some(rng) => rng.uniform() as f32,
                None => 0.5,
            };
            let t = near + (i as f32 + u) * dt;
            pts.extend([
                r.o[0] + t * r.d[0],
                r.o[1] + t * r.d[1],
                r.o[2] + t * r.d[2],
            ]);
            dirs.extend(r.d);
            ts.push(t);
        }
    }
    (
        Mat::from_vec(rays.len() * n, 3, pts),
        Mat::from_vec(rays.len() * n, 3, dirs),
        ts,
    )
}

/// The volume-rendering weights of rays of `n` samples `dt` apart, from their densities σ
/// (R·N × 1): w_i = T_i α_i with T_i = exp(−Σ_{j<i} σ_j dt) and α_i = 1 − exp(−σ_i dt).
pub fn rendering_weights(t: &mut Tape, sigma: Var, n: usize, dt: f32) -> Var {
    let sd = t.scale(sigma, dt);
    let cum = t.segment_cumsum_excl(sd, n);
    let neg = t.scale(cum, -1.0);
    let trans = t.exp(neg);
    let nsd = t.scale(sd, -1.0);
    let e = t.exp(nsd);
    let ne = t.scale(e, -1.0);
    let alpha = t.add_scalar(ne, 1.0);
    t.mul(trans, alpha)
}

/// Rendering weights w = T α (R·N × 1) and composited colour (R × 3).
fn render(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    pts: &Mat,
    dirs: &Mat,
    n: usize,
    dt: f32,
) -> (Var, Var) {
    let (sigma, rgb) = model.density_colour(t, vars, pts, dirs);
    let w = rendering_weights(t, sigma, n, dt);
    let wb = t.broadcast_cols(w, 3);
    let wc = t.mul(wb, rgb);
    let colour = t.segment_sum(wc, n);
    (w, colour)
}

/// Soft-normalised 2-vectors: (a, b) / sqrt(a² + b² + ε²).
fn soft_normalise(t: &mut Tape, a: Var, b: Var, eps: f32) -> (Var, Var) {
    let a2 = t.mul(a, a);
    let b2 = t.mul(b, b);
    let s = t.add(a2, b2);
    let s = t.add_scalar(s, eps * eps);
    let n = t.sqrt(s);
    (t.div(a, n), t.div(b, n))
}

/// mean((a_u − b_u)² + (a_v − b_v)²) over rows: L_g's comparison of 2D gradients.
fn mean_sq_diff(t: &mut Tape, a: (Var, Var), b: (Var, Var)) -> Var {
    let du = t.sub(a.0, b.0);
    let dv = t.sub(a.1, b.1);
    let du2 = t.mul(du, du);
    let dv2 = t.mul(dv, dv);
    let s = t.add(du2, dv2);
    t.mean(s)
}

/// The projected 2D gradient per ray (R × 1 each for u and v), from ∇φ at the top-k samples.
fn projected_gradient(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    data: &Dataset,
    rays: &[Ray],
    w: &Mat,
    ts: &[f32],
    n: usize,
    cfg: &TrainConfig,
) -> (Var, Var) {
    let k = cfg.topk.min(n).max(1);
    let mut xs = Vec::with_capacity(rays.len() * k);
    let mut coeff_u = [Vec::new(), Vec::new(), Vec::new()];
    let mut coeff_v = [Vec::new(), Vec::new(), Vec::new()];
    let mut wsel = Vec::with_capacity(rays.len() * k);
    let mut dirs = Vec::with_capacity(rays.len() * k);
    for (ri, r) in rays.iter().enumerate() {
        let mut idx: Vec<usize> = (0..n).collect();
        idx.sort_by(|&a, &b| w.d[ri * n + b].total_cmp(&w.d[ri * n + a]).then(a.cmp(&b)));
        let cam = &data.views[r.view].cam;
        let rot = cam.c2w.rotation;
        let right = rot * Vector3::x();
        let up = rot * Vector3::y();
        let fwd = -(rot * Vector3::z());
        let d = Vector3::new(r.d[0] as f64, r.d[1] as f64, r.d[2] as f64);
        for &i in &idx[..k] {
            let tt = ts[ri * n + i] as f64;
            let z = tt * d.dot(&fwd);
            xs.push([
                r.o[0] + ts[ri * n + i] * r.d[0],
                r.o[1] + ts[ri * n + i] * r.d[1],
                r.o[2] + ts[ri * n + i] * r.d[2],
            ]);
            for j in 0..3 {
                coeff_u[j].push((z * right[j] / cam.fx) as f32);
                coeff_v[j].push((-z * up[j] / cam.fy) as f32);
            }
            wsel.push(w.d[ri * n + i]);
            dirs.push(r.d);
        }
    }
    let rot = model.grasp.rot;
    let rots = vec![rot; xs.len()];
    let ev = model.se3(t, vars, &xs, &rots);
    let aniso = anisotropy(t, &ev, &dirs, cfg.beta_aniso);
    let wa = col(t, wsel.iter().zip(&aniso).map(|(a, b)| a * b).collect());
    let mut pu: Option<Var> = None;
    let mut pv: Option<Var> = None;
    for j in 0..3 {
        let cu = col(t, std::mem::take(&mut coeff_u[j]));
        let cv = col(t, std::mem::take(&mut coeff_v[j]));
        let tu = t.mul(ev.gx[j], cu);
        let tv = t.mul(ev.gx[j], cv);
        pu = Some(match pu {
            None => tu,
            Some(p) => t.add(p, tu),
        });
        pv = Some(match pv {
            None => tv,
            Some(p) => t.add(p, tv),
        });
    }
    let pu = t.mul(pu.expect("3 axes"), wa);
    let pv = t.mul(pv.expect("3 axes"), wa);
    (t.segment_sum(pu, k), t.segment_sum(pv, k))
}

/// w_aniso per sample from the current (detached) gradient direction against the ray's
/// direction: exp(β (1 − cos²)); 1 everywhere at β = 0.
fn anisotropy(t: &Tape, ev: &crate::model::Se3Eval, dirs: &[[f32; 3]], beta: f32) -> Vec<f32> {
    (0..dirs.len())
        .map(|i| {
            if beta == 0.0 {
                return 1.0;
            }
            let g = [
                t.val(ev.gx[0]).d[i],
                t.val(ev.gx[1]).d[i],
                t.val(ev.gx[2]).d[i],
            ];
            let gn = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1e-12);
            let c = (dirs[i][0] * g[0] + dirs[i][1] * g[1] + dirs[i][2] * g[2]) / gn;
            (beta * (1.0 - c * c)).exp()
        })
        .collect()
}

/// L_c (colour) and L_g (projected gradient against the images' 2D potentials) on `rays`, each
/// where its weight is not 0, pushed onto `terms` as (term, weight, value).
#[allow(clippy::too_many_arguments)]
fn image_terms(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    data: &Dataset,
    rays: &[Ray],
    rng: &mut Rng,
    cfg: &TrainConfig,
    terms: &mut Vec<(Term, f32, Var)>,
) {
    let w = &cfg.weights;
    let n = cfg.samples;
    let dt = (data.far - data.near) / n as f32;
    let (pts, dirs, ts) = sample_points(rays, n, data.near, data.far, Some(&mut *rng));
    let (wv, colour) = render(model, t, vars, &pts, &dirs, n, dt);
    if w.c != 0.0 {
        let gt: Vec<f32> = rays
            .iter()
            .flat_map(|r| {
                let v = &data.views[r.view];
                let i = (r.v * v.cam.w + r.u) * 3;
                [v.rgb[i], v.rgb[i + 1], v.rgb[i + 2]]
            })
            .collect();
        let g = t.leaf(Mat::from_vec(rays.len(), 3, gt));
        let d = t.sub(colour, g);
        let d2 = t.mul(d, d);
        terms.push((Term::Colour, w.c, t.mean(d2)));
    }
    if w.g != 0.0 {
        let wm = t.val(wv).clone();
        let (pu, pv) = projected_gradient(model, t, vars, data, rays, &wm, &ts, n, cfg);
        let (tu, tv): (Vec<f32>, Vec<f32>) = rays
            .iter()
            .map(|r| {
                let v = &data.views[r.view];
                let i = (r.v * v.cam.w + r.u) * 2;
                (v.grad[i], v.grad[i + 1])
            })
            .unzip();
        let (tu, tv) = (col(t, tu), col(t, tv));
        let lg = match cfg.lg_mode {
            LgMode::Direction => {
                let (au, av) = soft_normalise(t, pu, pv, cfg.lg_eps_pred);
                let (bu, bv) = soft_normalise(t, tu, tv, cfg.lg_eps_target);
                mean_sq_diff(t, (au, av), (bu, bv))
            }
            LgMode::Raw => mean_sq_diff(t, (pu, pv), (tu, tv)),
        };
        terms.push((Term::Gradient, w.g, lg));
    }
}

/// L_mv (position-only fields): the projected gradient's soft-normalised magnitude on the rays
/// through the goal's centroid in up to 16 training views (None when no view has one).
fn multiview_term(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    data: &Dataset,
    train: &[usize],
    cfg: &TrainConfig,
) -> Option<Var> {
    let n = cfg.samples;
    let dt = (data.far - data.near) / n as f32;
    let goal_rays: Vec<Ray> = train
        .iter()
        .filter_map(|&vi| {
            data.views[vi]
                .goal_centroid
                .map(|(u, v)| ray_of(data, vi, u as usize, v as usize))
        })
        .take(16)
        .collect();
    if goal_rays.is_empty() {
        return None;
    }
    let (pts, dirs, ts) = sample_points(&goal_rays, n, data.near, data.far, None);
    let (wv, _) = render(model, t, vars, &pts, &dirs, n, dt);
    let wm = t.val(wv).clone();
    let (pu, pv) = projected_gradient(model, t, vars, data, &goal_rays, &wm, &ts, n, cfg);
    let (au, av) = soft_normalise(t, pu, pv, cfg.lg_eps_pred);
    let a2 = t.mul(au, au);
    let b2 = t.mul(av, av);
    let s = t.add(a2, b2);
    Some(t.mean(s))
}

/// One mini-batch: the total loss and each term's (unweighted) value.
fn minibatch(
    model: &Model,
    t: &mut Tape,
    vars: &[Var],
    data: &Dataset,
    train: &[usize],
    rng: &mut Rng,
    cfg: &TrainConfig,
) -> Result<(Var, TermValues)> {
    let w = &cfg.weights;
    let rays: Vec<Ray> = (0..cfg.rays)
        .map(|_| {
            let view = train[(rng.next_u64() % train.len() as u64) as usize];
            let c = &data.views[view].cam;
            let u = (rng.next_u64() % c.w as u64) as usize;
            let v = (rng.next_u64() % c.h as u64) as usize;
            ray_of(data, view, u, v)
        })
        .collect();
    let mut terms: Vec<(Term, f32, Var)> = Vec::new();
    if w.c != 0.0 || w.g != 0.0 {
        image_terms(model, t, vars, data, &rays, rng, cfg, &mut terms);
    }
    for (term, wgt, v) in goal_terms(model, t, vars, rng, &cfg.goal()) {
        terms.push((Term::from(term), wgt, v));
    }
    if w.mv != 0.0 && model.cfg.position_only {
        if let Some(v) = multiview_term(model, t, vars, data, train, cfg) {
            terms.push((Term::Multiview, w.mv, v));
        }
    }
    weighted_total(t, terms)
}

/// Σ weight · term over `terms` (term, weight, value), and each term's value; a term that is
/// not finite is refused, naming it.
fn weighted_total(t: &mut Tape, terms: Vec<(Term, f32, Var)>) -> Result<(Var, TermValues)> {
    let mut values = [0f32; Term::ALL.len()];
    let mut total: Option<Var> = None;
    for (term, wgt, v) in terms {
        let x = t.val(v).d[0];
        if !x.is_finite() {
            bail!("loss term L_{} is {x}", term.name());
        }
        values[term as usize] = x;
        let wv = t.scale(v, wgt);
        total = Some(match total {
            None => wv,
            Some(s) => t.add(s, wv),
        });
    }
    let total = match total {
        Some(v) => v,
        None => bail!("train: every loss weight is 0"),
    };
    Ok((total, values))
}

/// The loss of mini-batch `step` and its gradient for every parameter (for gradient checks).
pub fn loss_and_grads(
    model: &Model,
    data: &Dataset,
    cfg: &TrainConfig,
    step: u64,
) -> Result<(f32, Vec<Mat>)> {
    let (train_v, _) = split_views(data.views.len(), cfg.holdout_every);
    let mut rng = Rng::new(step);
    let mut t = Tape::new();
    let vars = model.ps.bind(&mut t);
    let (loss, _) = minibatch(model, &mut t, &vars, data, &train_v, &mut rng, cfg)?;
    let l = t.val(loss).d[0];
    let g = t.backward_to(loss, &vars);
    Ok((l, g.of_leaves(&vars, &model.ps.mats)))
}

pub fn split_views(n: usize, every: usize) -> (Vec<usize>, Vec<usize>) {
    if every == 0 || n < 2 {
        return ((0..n).collect(), Vec::new());
    }
    (0..n).partition(|i| i % every != every - 1)
}

/// Clips the gradient of ψ and that of the radiance networks (σ, c) each to a global norm of
/// `max`: clipped together, every change to a ψ loss rescaled σ's steps too, and the
/// reconstruction built on σ moved with it.
fn clip_per_network(names: &[String], grads: &mut [Mat], max: f32) {
    // ψ's parameters are created last (Model::new), so they are the set's tail.
    let first_psi = names
        .iter()
        .position(|n| n.starts_with("psi."))
        .unwrap_or(names.len());
    assert!(
        names[first_psi..].iter().all(|n| n.starts_with("psi.")),
        "ψ's parameters are not the tail of the set: {names:?}"
    );
    let (radiance, psi) = grads.split_at_mut(first_psi);
    clip_global_norm(psi, max);
    clip_global_norm(radiance, max);
}

/// One optimiser step's gradients, the mean over its `accum` mini-batches, and its loss;
/// each term's value is added to `block` (the loss curves' running sums).
fn step_gradients(
    model: &Model,
    data: &Dataset,
    train_v: &[usize],
    cfg: &TrainConfig,
    step: usize,
    block: &mut [f64; Term::ALL.len()],
) -> Result<(Vec<Mat>, f32)> {
    let mut acc = Accumulator::new(&model.ps.mats);
    let mut step_total = 0f32;
    for mb in 0..cfg.accum {
        let mut rng = Rng::new(
            cfg.seed
                .wrapping_mul(0x9E37_79B9)
                .wrapping_add((step * cfg.accum + mb) as u64),
        );
        let mut t = Tape::new();
        let vars = model.ps.bind(&mut t);
        let (loss, values) = minibatch(model, &mut t, &vars, data, train_v, &mut rng, cfg)
            .map_err(|e| anyhow::anyhow!("step {step}: {e:#}"))?;
        let total = t.val(loss).d[0];
        step_total += total / cfg.accum as f32;
        let g = t.backward_to(loss, &vars);
        let grads = g.of_leaves(&vars, &model.ps.mats);
        if let Some((k, _)) = grads
            .iter()
            .enumerate()
            .find(|(_, g)| g.d.iter().any(|x| !x.is_finite()))
        {
            bail!(
                "step {step}: gradient of `{}` is not finite",
                model.ps.names[k]
            );
        }
        acc.add(&grads);
        for (b, v) in block.iter_mut().zip(values) {
            *b += v as f64 / cfg.accum as f64;
        }
    }
    Ok((acc.mean(), step_total))
}

/// Trains in place. `progress(step, total, loss)` may stop the run by returning an error.
pub fn train(
    model: &mut Model,
    data: &Dataset,
    cfg: &TrainConfig,
    progress: &mut dyn FnMut(usize, usize, f32) -> Result<()>,
) -> Result<TrainReport> {
    if data.views.is_empty() {
        bail!("train: no views");
    }
    cfg.validate("train")?;
    let (train_v, val_v) = split_views(data.views.len(), cfg.holdout_every);
    let mut opt = Adam::new(cfg.lr, &model.ps.mats);
    let mut report = TrainReport {
        train_views: train_v.clone(),
        val_views: val_v.clone(),
        ..Default::default()
    };
    let mut block = [0f64; Term::ALL.len()];
    let mut block_total = 0f64;
    let mut block_n = 0usize;
    for step in 0..cfg.steps {
        let (mut grads, step_total) = step_gradients(model, data, &train_v, cfg, step, &mut block)?;
        clip_per_network(&model.ps.names, &mut grads, cfg.clip);
        opt.step(&mut model.ps.mats, &grads);
        block_total += step_total as f64;
        block_n += 1;
        if block_n == cfg.log_every.max(1) || step + 1 == cfg.steps {
            for (i, term) in Term::ALL.iter().enumerate() {
                report
                    .curves
                    .entry(term.name().to_string())
                    .or_default()
                    .push((block[i] / block_n as f64) as f32);
            }
            report.total.push((block_total / block_n as f64) as f32);
            block = [0.0; Term::ALL.len()];
            block_total = 0.0;
            block_n = 0;
        }
        progress(step + 1, cfg.steps, step_total)?;
    }
    report.steps = cfg.steps;
    report.psnr_val = psnr(model, data, &val_v, cfg.samples);
    report.psnr_val_mean_colour = psnr_mean_colour(data, &train_v, &val_v);
    report.psnr_train = psnr(
        model,
        data,
        &train_v.iter().copied().step_by(8).collect::<Vec<_>>(),
        cfg.samples,
    );
    let (a, ap) = grad_alignment(model, cfg);
    report.grad_alignment = a;
    report.grad_alignment_position = ap;
    Ok(report)
}

/// PSNR (dB) of the rendered colour over whole views (midpoint samples).
pub fn psnr(model: &Model, data: &Dataset, views: &[usize], samples: usize) -> f32 {
    if views.is_empty() {
        return f32::NAN;
    }
    let vars_ps = &model.ps;
    let dt = (data.far - data.near) / samples as f32;
    let mut se = 0f64;
    let mut count = 0usize;
    for &vi in views {
        let v = &data.views[vi];
        let rays: Vec<Ray> = (0..v.cam.h)
            .flat_map(|y| (0..v.cam.w).map(move |x| (x, y)))
            .map(|(x, y)| ray_of(data, vi, x, y))
            .collect();
        for chunk in rays.chunks(2048) {
            let mut t = Tape::new();
            let vars = vars_ps.bind(&mut t);
            let (pts, dirs, _) = sample_points(chunk, samples, data.near, data.far, None);
            let (_, colour) = render(model, &mut t, &vars, &pts, &dirs, samples, dt);
            let c = t.val(colour);
            for (k, r) in chunk.iter().enumerate() {
                let i = (r.v * v.cam.w + r.u) * 3;
                for j in 0..3 {
                    let d = (c.d[k * 3 + j] - v.rgb[i + j]) as f64;
                    se += d * d;
                }
                count += 3;
            }
        }
    }
    let mse = se / count.max(1) as f64;
    (-10.0 * mse.max(1e-12).log10()) as f32
}

fn psnr_mean_colour(data: &Dataset, train: &[usize], val: &[usize]) -> f32 {
    let mut mean = [0f64; 3];
    let mut n = 0usize;
    for &v in train {
        for px in data.views[v].rgb.chunks(3) {
            for j in 0..3 {
                mean[j] += px[j] as f64;
            }
            n += 1;
        }
    }
    let mean = mean.map(|m| m / n.max(1) as f64);
    let (mut se, mut count) = (0f64, 0usize);
    for &v in val {
        for px in data.views[v].rgb.chunks(3) {
            for j in 0..3 {
                se += (px[j] as f64 - mean[j]).powi(2);
            }
            count += 3;
        }
    }
    (-10.0 * (se / count.max(1) as f64).max(1e-12).log10()) as f32
}

/// ("Grad. q.") mean cos(−g, t) in the coupled space, and the position-only mean
/// cos(−∇_x φ, x* − x), on validation poses from 𝓑 (a fixed seed).
pub fn grad_alignment(model: &Model, cfg: &TrainConfig) -> (f32, f32) {
    let mut rng = Rng::new(0xA11CE ^ cfg.seed);
    let goal = cfg.goal();
    let qs = q_star(model);
    let x_star = model.grasp.x;
    let s = if model.cfg.position_only { 0.0 } else { cfg.s };
    let mut sum = 0f64;
    let mut sum_p = 0f64;
    let n = cfg.val_poses.max(1);
    let poses: Vec<_> = (0..n)
        .map(|_| sample_pose(&mut rng, &x_star, &qs, &goal))
        .collect();
    for chunk in poses.chunks(512) {
        let mut t = Tape::new();
        let vars = model.ps.bind(&mut t);
        let xs: Vec<[f32; 3]> = chunk.iter().map(|p| p.0).collect();
        let rots: Vec<[[f32; 3]; 3]> = chunk.iter().map(|p| p.1).collect();
        let ev = model.se3(&mut t, &vars, &xs, &rots);
        for (i, (x, _, r)) in chunk.iter().enumerate() {
            let gx: [f32; 3] = std::array::from_fn(|j| t.val(ev.gx[j]).d[i]);
            let gr: [f32; 3] = std::array::from_fn(|j| t.val(ev.gr[j]).d[i]);
            let tx: [f32; 3] = std::array::from_fn(|j| x_star[j] - x[j]);
            let g: Vec<f32> = gx.iter().copied().chain(gr.iter().map(|v| s * v)).collect();
            let tv: Vec<f32> = tx.iter().copied().chain(r.iter().map(|v| -s * v)).collect();
            let cosf = |a: &[f32], b: &[f32]| {
                let d: f32 = a.iter().zip(b).map(|(x, y)| -x * y).sum();
                let na = a.iter().map(|x| x * x).sum::<f32>().sqrt();
                let nb = b.iter().map(|x| x * x).sum::<f32>().sqrt();
                if na * nb > 0.0 {
                    (d / (na * nb)) as f64
                } else {
                    0.0
                }
            };
            sum += cosf(&g, &tv);
            sum_p += cosf(&gx, &tx);
        }
    }
    ((sum / n as f64) as f32, (sum_p / n as f64) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_loss_term_is_stored_at_its_place_in_the_curves_order() {
        for (i, term) in Term::ALL.iter().enumerate() {
            assert_eq!(*term as usize, i, "{}", term.name());
        }
    }
}
