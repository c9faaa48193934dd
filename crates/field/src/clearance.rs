//! The repulsive head (paper Sec. IV-F): a small network ρ̂(x) trained to a bounded distance
//! potential of the obstacles, ρ(sdf) = clamp(1 − sdf / d_max, 0, 1)² — 1 on and inside an
//! obstacle, 0 beyond d_max. It is a clearance predictor: the planner can add w·∇ρ̂ to its
//! descent direction (`plan_npf`'s `repulsive`, 0 by default: off for steering, as in the
//! paper), and distill.json reports how well it predicts clearance on held-out points.
//!
//! The obstacles are the navigation function's blocked voxels (the hull inflated by the
//! gripper radius, and the floor), so sdf is the distance the gripper's centre keeps from
//! touching something. ρ̂ is its own network with its own optimiser and random stream:
//! training it changes no bit of ψ.

use anyhow::{bail, Result};
use autodiff::nn::{encode, encoding_dim, Mlp, ParamSet};
use autodiff::optim::{clip_global_norm, Adam};
use autodiff::{Mat, Tape, Var};
use geom::rng::Rng;
use geom::voxel::{trilinear, Grid};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::eval::MlpEval;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ClearanceConfig {
    /// Train the head at all.
    pub enabled: bool,
    /// ρ falls from 1 at the obstacle surface to 0 at this distance (m).
    pub d_max: f32,
    /// The head's hidden width (softplus layers).
    pub width: usize,
    /// The head's number of hidden layers.
    pub depth: usize,
    /// Sinusoidal encoding levels of its input.
    pub levels: usize,
    /// Normalisation scale (m) of its input positions.
    pub scale: f32,
    /// Optimiser steps (Adam).
    pub steps: usize,
    /// Points per mini-batch.
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f32,
    /// Fraction of each batch drawn within d_max of the obstacles (the rest uniform).
    pub band_fraction: f32,
    /// Seed of the initial weights and the draws.
    pub seed: u64,
    /// Held-out points for its validation error.
    pub val_points: usize,
    /// What the network puts out: `Potential` (ρ̂ itself, through a sigmoid) or `Distance` (the
    /// truncated clearance, ρ̂ computed from it).
    pub output: HeadOutput,
    /// With `Distance`: the clearance is clamped to ±this (m) and divided by it.
    pub truncate_m: f32,
    /// Fraction of each batch drawn about focus points (the body head's: its capsule at the
    /// grasp; the clearance head has none), before the band and the uniform draws share the
    /// rest. 0: no focus.
    pub focus_fraction: f32,
    /// The spread (m, per axis, normal) of the draws about a focus point.
    pub focus_sigma_m: f32,
}

/// What the head's network puts out.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
pub enum HeadOutput {
    /// ρ̂ itself, through a sigmoid (the paper's repulsive head).
    Potential,
    /// The clearance clamped to ±`truncate_m` and divided by it, a truncated signed distance;
    /// ρ̂ = ρ(ĉ). ρ̂ is then exactly 0 wherever ĉ ≥ d_max, where a fitted sigmoid is only near
    /// 0 and blurs a narrow free band between two obstacles' ramps.
    Distance,
}

impl ClearanceConfig {
    /// Ranges serde cannot check: every field, the first one out of range named.
    pub fn validate(&self) -> anyhow::Result<()> {
        use geom::checks::{at_least, positive, require, within};
        let name = |field: &str| format!("clearance.{field}");
        for (field, v) in [
            ("lr", self.lr),
            ("d_max", self.d_max),
            ("scale", self.scale),
        ] {
            positive(&name(field), v as f64)?;
        }
        for (field, v) in [
            ("width", self.width),
            ("depth", self.depth),
            ("steps", self.steps),
            ("batch", self.batch),
            ("val_points", self.val_points),
        ] {
            at_least(&name(field), v, 1)?;
        }
        require(
            self.levels <= 12,
            &name("levels"),
            "at most 12",
            self.levels,
        )?;
        positive(&name("truncate_m"), self.truncate_m as f64)?;
        positive(&name("focus_sigma_m"), self.focus_sigma_m as f64)?;
        within(
            &name("focus_fraction"),
            self.focus_fraction as f64,
            0.0,
            1.0,
        )?;
        within(&name("band_fraction"), self.band_fraction as f64, 0.0, 1.0)
    }

    /// ρ̂ and dρ̂/d(raw) from the network's raw output.
    fn rho_of_raw(&self, raw: f32) -> (f32, f32) {
        match self.output {
            HeadOutput::Potential => {
                let s = autodiff::sigmoid(raw);
                (s, s * (1.0 - s))
            }
            HeadOutput::Distance => {
                let k = self.truncate_m / self.d_max;
                let u = 1.0 - raw * k;
                if u <= 0.0 {
                    (0.0, 0.0)
                } else if u >= 1.0 {
                    (1.0, 0.0)
                } else {
                    (u * u, -2.0 * u * k)
                }
            }
        }
    }
}

impl Default for ClearanceConfig {
    fn default() -> Self {
        ClearanceConfig {
            enabled: true,
            d_max: 0.10,
            width: 64,
            depth: 3,
            levels: 6,
            scale: 1.0,
            steps: 800,
            batch: 1024,
            lr: 1e-3,
            band_fraction: 0.5,
            seed: 0,
            val_points: 4096,
            output: HeadOutput::Potential,
            truncate_m: 0.1,
            focus_fraction: 0.0,
            focus_sigma_m: 0.03,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq)]
pub struct ClearanceReport {
    pub d_max: f32,
    /// Mean loss per 100 steps.
    pub curve: Vec<f32>,
    /// RMSE of ρ̂ against ρ(sdf) on held-out points (half uniform, half in the band).
    pub rmse_before: f32,
    pub rmse_after: f32,
    /// Mean |sdf̂ − sdf| (m) where sdf < d_max, sdf̂ inverted from ρ̂.
    pub distance_mae_in_band: f32,
    /// Held-out points within d_max / 2 of an obstacle that ρ̂ says are (ρ̂ > 0.25), and points
    /// beyond that ρ̂ says are beyond.
    pub near_recall: f32,
    pub far_specificity: f32,
}

/// The head: encoding → softplus MLP → σ, on points (p − centre) / scale.
#[derive(Debug, Clone)]
pub struct Clearance {
    pub cfg: ClearanceConfig,
    pub centre: [f32; 3],
    pub ps: ParamSet,
    mlp: Mlp,
}

impl Clearance {
    pub fn new(cfg: &ClearanceConfig, centre: [f32; 3]) -> Result<Clearance> {
        if cfg.width == 0 || cfg.depth == 0 || !(cfg.d_max > 0.0) || !(cfg.scale > 0.0) {
            bail!("clearance: width, depth, d_max and scale must be positive");
        }
        let mut sizes = vec![encoding_dim(cfg.levels)];
        sizes.extend(std::iter::repeat_n(cfg.width, cfg.depth));
        sizes.push(1);
        let mut ps = ParamSet::default();
        let mlp = Mlp::new(&mut ps, "rho", &sizes, cfg.seed ^ 0x0C1E);
        Ok(Clearance {
            cfg: cfg.clone(),
            centre,
            ps,
            mlp,
        })
    }

    /// ρ(sdf): 1 at and inside the surface, 0 beyond d_max.
    pub fn target(&self, sdf: f32) -> f32 {
        let u = (1.0 - sdf / self.cfg.d_max).clamp(0.0, 1.0);
        u * u
    }

    fn encoded(&self, pts: &[[f32; 3]]) -> Mat {
        let mut m = Mat::from_vec(pts.len(), 3, pts.iter().flatten().copied().collect());
        for row in m.d.chunks_mut(3) {
            for j in 0..3 {
                row[j] = (row[j] - self.centre[j]) / self.cfg.scale;
            }
        }
        encode(&m, self.cfg.levels).0
    }

    /// ρ̂ at world points.
    pub fn values(&self, pts: &[[f32; 3]]) -> Vec<f32> {
        let mut t = Tape::new();
        let vars = self.ps.bind(&mut t);
        let x = t.leaf(self.encoded(pts));
        let raw = self.mlp.forward(&mut t, &vars, x);
        match self.cfg.output {
            HeadOutput::Potential => {
                let r = t.sigmoid(raw);
                t.val(r).d.clone()
            }
            HeadOutput::Distance => {
                let raw = t.val(raw).d.iter();
                raw.map(|&r| self.cfg.rho_of_raw(r).0).collect()
            }
        }
    }

    /// The planner's evaluator: ρ̂ and ∇ρ̂ at one point.
    pub fn eval(&self) -> ClearanceEval {
        ClearanceEval(
            MlpEval::from_params(
                &self.ps,
                "rho",
                self.cfg.levels,
                self.centre,
                self.cfg.scale,
            ),
            self.cfg.clone(),
        )
    }
}

pub struct ClearanceEval(MlpEval, ClearanceConfig);

impl ClearanceEval {
    pub fn value_grad(&self, p: &[f32; 3]) -> (f32, [f32; 3]) {
        let (r, g) = self.0.value_grad_n(&[*p])[0];
        let (rho, d) = self.1.rho_of_raw(r);
        (rho, g.map(|v| v * d))
    }
}

pub use geom::voxel::signed_distance;

struct Sampler<'a> {
    grid: &'a Grid,
    sdf: &'a [f32],
    band: Vec<usize>,
    band_fraction: f32,
    focus: &'a [[f32; 3]],
    focus_fraction: f32,
    focus_sigma: f64,
}

impl Sampler<'_> {
    /// A training point and its sdf: about a focus point with probability `focus_fraction`,
    /// else as [`Sampler::draw`] draws.
    fn draw_focused(&self, rng: &mut Rng) -> ([f32; 3], f32) {
        // Without focus no number is drawn here, so the stream stays the plain draw's.
        if self.focus.is_empty()
            || self.focus_fraction == 0.0
            || (rng.uniform() as f32) >= self.focus_fraction
        {
            return self.draw(rng);
        }
        let g = self.grid;
        let f = self.focus[(rng.next_u64() % self.focus.len() as u64) as usize];
        let at = |a: usize, rng: &mut Rng| {
            let hi = g.origin[a] + g.voxel * (g.dims[a] - 1) as f64;
            (f[a] as f64 + self.focus_sigma * rng.normal()).clamp(g.origin[a], hi)
        };
        self.at(Point3::new(at(0, rng), at(1, rng), at(2, rng)))
    }

    /// A point and its sdf: within the band with probability `band_fraction`, else uniform.
    fn draw(&self, rng: &mut Rng) -> ([f32; 3], f32) {
        let g = self.grid;
        let p = if !self.band.is_empty() && (rng.uniform() as f32) < self.band_fraction {
            let n = self.band[(rng.next_u64() % self.band.len() as u64) as usize];
            let [i, j, k] = g.ijk(n);
            let c = g.centre(i, j, k);
            let h = g.voxel / 2.0;
            Point3::new(
                c.x + rng.range(-h, h),
                c.y + rng.range(-h, h),
                c.z + rng.range(-h, h),
            )
        } else {
            let at = |a: usize, rng: &mut Rng| {
                g.origin[a] + rng.uniform() * g.voxel * (g.dims[a] - 1) as f64
            };
            Point3::new(at(0, rng), at(1, rng), at(2, rng))
        };
        self.at(p)
    }

    fn at(&self, p: Point3<f64>) -> ([f32; 3], f32) {
        let s = trilinear(self.sdf, self.grid, &p).unwrap_or(0.0) as f32;
        ([p.x as f32, p.y as f32, p.z as f32], s)
    }
}

/// What a fit asks every 100 steps whether to go on (an error stops it with that error).
pub type GoOn<'a> = &'a (dyn Fn() -> Result<()> + Sync);

/// Trains the head on the blocked voxels of `grid`.
pub fn fit(
    cfg: &ClearanceConfig,
    grid: &Grid,
    blocked: &[bool],
    centre: [f32; 3],
    go_on: GoOn,
) -> Result<(Clearance, ClearanceReport)> {
    if blocked.len() != grid.len() {
        bail!(
            "clearance: {} blocked flags for a {:?} grid",
            blocked.len(),
            grid.dims
        );
    }
    if !blocked.iter().any(|&b| b) {
        bail!("clearance: the grid has no blocked voxel to keep clear of");
    }
    fit_to(
        cfg,
        grid,
        &signed_distance(blocked, grid),
        centre,
        &[],
        go_on,
    )
}

/// Trains the head on a given signed distance `sdf` per voxel of `grid` (m, below 0 inside):
/// [`fit`]'s, or a capsule point's clearance for the body head. `focus`: points where the fit
/// matters most (the body head's: the capsule at the grasp, which must read clear), a share
/// `focus_fraction` of each batch drawn about them; the held-out points are drawn without.
pub fn fit_to(
    cfg: &ClearanceConfig,
    grid: &Grid,
    sdf: &[f32],
    centre: [f32; 3],
    focus: &[[f32; 3]],
    go_on: GoOn,
) -> Result<(Clearance, ClearanceReport)> {
    if sdf.len() != grid.len() {
        bail!(
            "clearance: {} distances for a {:?} grid",
            sdf.len(),
            grid.dims
        );
    }
    let mut head = Clearance::new(cfg, centre)?;
    let sampler = Sampler {
        grid,
        band: (0..grid.len())
            .filter(|&n| sdf[n].abs() < cfg.d_max)
            .collect(),
        sdf,
        band_fraction: cfg.band_fraction,
        focus,
        focus_fraction: cfg.focus_fraction,
        focus_sigma: cfg.focus_sigma_m as f64,
    };
    let mut rng = Rng::new(cfg.seed ^ 0xC1EA);
    let val: Vec<([f32; 3], f32)> = (0..cfg.val_points.max(1))
        .map(|_| sampler.draw(&mut rng))
        .collect();
    let vx: Vec<[f32; 3]> = val.iter().map(|v| v.0).collect();
    let rmse = |h: &Clearance, pred: &[f32]| {
        let se: f32 = pred
            .iter()
            .zip(&val)
            .map(|(p, v)| (p - h.target(v.1)).powi(2))
            .sum();
        (se / val.len() as f32).sqrt()
    };
    let mut report = ClearanceReport {
        d_max: cfg.d_max,
        rmse_before: rmse(&head, &head.values(&vx)),
        ..Default::default()
    };
    let mut opt = Adam::new(cfg.lr, &head.ps.mats);
    let mut acc = 0f64;
    for step in 0..cfg.steps {
        let batch: Vec<([f32; 3], f32)> = (0..cfg.batch.max(1))
            .map(|_| sampler.draw_focused(&mut rng))
            .collect();
        let mut t = Tape::new();
        let vars = head.ps.bind(&mut t);
        let loss = head.squared_error(&mut t, &vars, &batch);
        let lv = t.val(loss).d[0];
        if !lv.is_finite() {
            bail!("clearance step {step}: loss is {lv}");
        }
        acc += lv as f64;
        if (step + 1) % 100 == 0 || step + 1 == cfg.steps {
            let n = if (step + 1) % 100 == 0 {
                100
            } else {
                (step + 1) % 100
            };
            report.curve.push((acc / n as f64) as f32);
            acc = 0.0;
            go_on()?;
        }
        let g = t.backward_to(loss, &vars);
        let mut grads = g.of_leaves(&vars, &head.ps.mats);
        clip_global_norm(&mut grads, 1.0);
        opt.step(&mut head.ps.mats, &grads);
    }
    let pred = head.values(&vx);
    report.rmse_after = rmse(&head, &pred);
    held_out_figures(&mut report, cfg, &pred, &val);
    Ok((head, report))
}

/// The held-out points' recall near the obstacles, specificity far from them and the distance
/// error in the band, from the head's predictions `pred` at points `val` (point, distance).
fn held_out_figures(
    report: &mut ClearanceReport,
    cfg: &ClearanceConfig,
    pred: &[f32],
    val: &[([f32; 3], f32)],
) {
    let (mut near, mut near_ok, mut far, mut far_ok) = (0usize, 0usize, 0usize, 0usize);
    let (mut mae, mut in_band) = (0f64, 0usize);
    for (p, v) in pred.iter().zip(val) {
        if v.1 < 0.5 * cfg.d_max {
            near += 1;
            near_ok += (*p > 0.25) as usize;
        } else {
            far += 1;
            far_ok += (*p <= 0.25) as usize;
        }
        if v.1 >= 0.0 && v.1 < cfg.d_max {
            // Invert ρ = (1 − s/d)²: s = d (1 − √ρ).
            let s_hat = cfg.d_max * (1.0 - p.clamp(0.0, 1.0).sqrt());
            mae += (s_hat - v.1).abs() as f64;
            in_band += 1;
        }
    }
    let frac = |a: usize, b: usize| {
        if b == 0 {
            f32::NAN
        } else {
            a as f32 / b as f32
        }
    };
    report.near_recall = frac(near_ok, near);
    report.far_specificity = frac(far_ok, far);
    report.distance_mae_in_band = if in_band == 0 {
        f32::NAN
    } else {
        (mae / in_band as f64) as f32
    };
}

impl Clearance {
    /// mean (ρ̂ − ρ)² over `batch` (point, signed distance) on the tape, the head's weights bound
    /// as `vars`.
    /// With [`HeadOutput::Distance`], mean (raw − clamp(sdf, ±T) / T)² instead: the network
    /// regresses the truncated distance.
    fn squared_error(&self, t: &mut Tape, vars: &[Var], batch: &[([f32; 3], f32)]) -> Var {
        let pts: Vec<[f32; 3]> = batch.iter().map(|b| b.0).collect();
        let trunc = self.cfg.truncate_m;
        let target_of = |sdf: f32| match self.cfg.output {
            HeadOutput::Potential => self.target(sdf),
            HeadOutput::Distance => sdf.clamp(-trunc, trunc) / trunc,
        };
        let target = Mat::from_vec(
            batch.len(),
            1,
            batch.iter().map(|b| target_of(b.1)).collect(),
        );
        let x = t.leaf(self.encoded(&pts));
        let raw = self.mlp.forward(t, vars, x);
        let r = match self.cfg.output {
            HeadOutput::Potential => t.sigmoid(raw),
            HeadOutput::Distance => raw,
        };
        let tv = t.leaf(target);
        let d = t.sub(r, tv);
        let d2 = t.mul(d, d);
        t.mean(d2)
    }
}

/// Saves the head's weights (`rho.L.weight` in × out, `rho.L.bias` 1 × out) as safetensors.
pub fn to_safetensors(head: &Clearance) -> Result<Vec<u8>> {
    crate::model::params_to_safetensors(&head.ps)
}

/// Loads a head saved by [`to_safetensors`] with its config and centre.
pub fn from_safetensors(
    cfg: &ClearanceConfig,
    centre: [f32; 3],
    bytes: &[u8],
    what: &str,
) -> Result<Clearance> {
    let mut head = Clearance::new(cfg, centre)?;
    crate::model::load_params(&mut head.ps, bytes, what)?;
    Ok(head)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sampler<'a>(grid: &'a Grid, sdf: &'a [f32], focus: &'a [[f32; 3]], f: f32) -> Sampler<'a> {
        Sampler {
            grid,
            sdf,
            band: (0..grid.len()).filter(|&n| sdf[n] < 0.02).collect(),
            band_fraction: 0.5,
            focus,
            focus_fraction: f,
            focus_sigma: 0.01,
        }
    }

    #[test]
    fn a_focused_draw_lies_about_a_focus_point_as_often_as_its_fraction_and_no_focus_draws_as_before(
    ) {
        let grid = Grid {
            origin: [0.0, 0.0, 0.0],
            voxel: 0.01,
            dims: [30, 30, 30],
        };
        let sdf: Vec<f32> = (0..grid.len())
            .map(|n| grid.ijk(n)[0] as f32 * 0.01 - 0.05)
            .collect();
        let focus = [[0.2f32, 0.2, 0.2]];
        let near = |p: [f32; 3]| (0..3).all(|j| (p[j] - focus[0][j]).abs() < 0.04);
        let s = sampler(&grid, &sdf, &focus, 0.3);
        let mut rng = Rng::new(7);
        let draws: Vec<_> = (0..4000).map(|_| s.draw_focused(&mut rng)).collect();
        let share = draws.iter().filter(|d| near(d.0)).count() as f32 / 4000.0;
        // 30 % about the point, and the uniform draws' own share of that 8 cm cube (≈ 1 %).
        assert!((share - 0.3).abs() < 0.04, "{share}");
        // Each draw's distance is the field's at the point drawn (sdf = x − 5 cm), where the
        // point is inside the grid (a band draw can lie half a voxel beyond its edge).
        for (p, v) in draws.iter().filter(|d| d.0[0] >= 0.0) {
            assert!((v - (p[0] - 0.05)).abs() < 1e-6, "{p:?}: {v}");
        }
        // Without focus, the same stream as the plain draw, bit for bit.
        let (plain, none) = (
            sampler(&grid, &sdf, &[], 0.3),
            sampler(&grid, &sdf, &focus, 0.0),
        );
        let (mut a, mut b, mut c) = (Rng::new(3), Rng::new(3), Rng::new(3));
        for _ in 0..500 {
            let d = plain.draw(&mut a);
            assert_eq!(d, plain.draw_focused(&mut b));
            assert_eq!(d, none.draw_focused(&mut c));
        }
    }
}
