//! The network: density σ(x) and view-dependent colour c(x, d) (the NeRF part), and the
//! potential ψ(p); each input through the sinusoidal encoding. The SE(3) potential is the
//! three-point sum φ(x, q) = ψ(x) + ψ(x + R(q) o_l) + ψ(x + R(q) o_r), with
//! ∇_x φ = Σ_k ∇ψ(p_k) and the world-frame rotation-vector gradient ∇_r φ = Σ_k (R o_k) × ∇ψ(p_k)
//! (docs/method.md §2: no autodiff through quaternions). Position-only mode: φ = ψ(x).
//!
//! Points are normalised as (p − centre) / scale before encoding; gradients are returned in world
//! units (the tangents carry the 1/scale).

use anyhow::{bail, Context, Result};
use autodiff::nn::{encode, encoding_dim, Mlp, ParamSet};
use autodiff::{Mat, Tape, Var};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Sinusoidal encoding levels L for positions.
    pub levels: usize,
    /// Encoding levels for view directions.
    pub dir_levels: usize,
    /// Density trunk: `depth` hidden layers of `width`.
    pub width: usize,
    pub depth: usize,
    /// Feature size from the density trunk to the colour head.
    pub features: usize,
    pub colour_width: usize,
    /// ψ: `psi_depth` hidden layers of `psi_width`.
    pub psi_width: usize,
    pub psi_depth: usize,
    /// The paper's earlier formulation: one point, no orientation.
    pub position_only: bool,
    /// Normalisation: points are mapped to (p − centre) / scale for σ and c. The centre is set
    /// from the grasp.
    pub centre: [f32; 3],
    pub scale: f32,
    /// ψ's own normalisation scale (m): larger means a smoother potential — the highest encoding
    /// frequency has wavelength psi_scale / 2^(L−1).
    pub psi_scale: f32,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            levels: 6,
            dir_levels: 2,
            width: 64,
            depth: 4,
            features: 16,
            colour_width: 32,
            psi_width: 64,
            psi_depth: 4,
            position_only: false,
            centre: [0.0; 3],
            scale: 0.5,
            psi_scale: 1.5,
        }
    }
}

/// The grasp as the model's fixed buffer.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct GraspBuffer {
    pub x: [f32; 3],
    /// q* as a rotation matrix, row-major.
    pub rot: [[f32; 3]; 3],
    pub o_l: [f32; 3],
    pub o_r: [f32; 3],
}

#[derive(Clone)]
pub struct Model {
    pub cfg: ModelConfig,
    pub ps: ParamSet,
    density: Mlp,
    colour: Mlp,
    psi: Mlp,
    pub grasp: GraspBuffer,
}

pub fn rot_apply(r: &[[f32; 3]; 3], v: &[f32; 3]) -> [f32; 3] {
    std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

/// Results of the SE(3) potential on a batch of poses (tape values).
pub struct Se3Eval {
    pub phi: Var,
    /// ∇_x φ, one n×1 column per axis.
    pub gx: [Var; 3],
    /// ∇_r φ (world rotation vector), one n×1 column per axis.
    pub gr: [Var; 3],
}

impl Model {
    pub fn new(cfg: ModelConfig, grasp: GraspBuffer, seed: u64) -> Result<Model> {
        if cfg.levels > 12
            || cfg.width == 0
            || cfg.depth == 0
            || cfg.psi_width == 0
            || cfg.psi_depth == 0
            || !(cfg.scale > 0.0)
            || !(cfg.psi_scale > 0.0)
        {
            bail!(
                "model config: widths and depths must be positive, levels ≤ 12, scale > 0: {cfg:?}"
            );
        }
        let mut ps = ParamSet::default();
        let e = encoding_dim(cfg.levels);
        let ed = encoding_dim(cfg.dir_levels);
        let mut sizes = vec![e];
        sizes.extend(std::iter::repeat_n(cfg.width, cfg.depth));
        sizes.push(1 + cfg.features);
        let density = Mlp::new(&mut ps, "density", &sizes, seed);
        let colour = Mlp::new(
            &mut ps,
            "colour",
            &[cfg.features + ed, cfg.colour_width, 3],
            seed.wrapping_add(1),
        );
        let mut psizes = vec![e];
        psizes.extend(std::iter::repeat_n(cfg.psi_width, cfg.psi_depth));
        psizes.push(1);
        let psi = Mlp::new(&mut ps, "psi", &psizes, seed.wrapping_add(2));
        Ok(Model {
            cfg,
            ps,
            density,
            colour,
            psi,
            grasp,
        })
    }

    /// Tensor names and shapes of the model (safetensors layout: `density.L.weight` (in × out),
    /// `density.L.bias` (1 × out), likewise `colour.*` and `psi.*`).
    pub fn tensor_names(&self) -> &[String] {
        &self.ps.names
    }

    fn normalise(&self, p: &Mat) -> Mat {
        self.normalise_with(p, self.cfg.scale)
    }

    fn normalise_with(&self, p: &Mat, s: f32) -> Mat {
        let c = self.cfg.centre;
        let mut out = p.clone();
        for row in out.d.chunks_mut(3) {
            for j in 0..3 {
                row[j] = (row[j] - c[j]) / s;
            }
        }
        out
    }

    /// σ (n×1, ≥ 0) and rgb (n×3, in (0, 1)) at world points `pts` seen along unit `dirs`.
    pub fn density_colour(&self, t: &mut Tape, vars: &[Var], pts: &Mat, dirs: &Mat) -> (Var, Var) {
        let (g, _) = encode(&self.normalise(pts), self.cfg.levels);
        let x = t.leaf(g);
        let out = self.density.forward(t, vars, x);
        let raw = t.col_slice(out, 0, 1);
        let sigma = t.softplus(raw);
        let feat = t.col_slice(out, 1, self.cfg.features);
        let (gd, _) = encode(dirs, self.cfg.dir_levels);
        let dv = t.leaf(gd);
        let inp = t.concat_cols(&[feat, dv]);
        let c = self.colour.forward(t, vars, inp);
        let rgb = t.sigmoid(c);
        (sigma, rgb)
    }

    /// ψ (n×1) and its world gradient (three n×1 columns) at world points.
    pub fn psi_grad(&self, t: &mut Tape, vars: &[Var], pts: &Mat) -> (Var, [Var; 3]) {
        let (g, dg) = encode(
            &self.normalise_with(pts, self.cfg.psi_scale),
            self.cfg.levels,
        );
        let inv = 1.0 / self.cfg.psi_scale;
        let x = t.leaf(g);
        let dx: Vec<Var> = dg
            .into_iter()
            .map(|mut d| {
                for v in d.d.iter_mut() {
                    *v *= inv;
                }
                t.leaf(d)
            })
            .collect();
        let (psi, grads) = self.psi.value_and_tangents(t, vars, x, &dx);
        (psi, [grads[0], grads[1], grads[2]])
    }

    /// ψ alone (no tangents): cheaper, for values.
    pub fn psi(&self, t: &mut Tape, vars: &[Var], pts: &Mat) -> Var {
        let (g, _) = encode(
            &self.normalise_with(pts, self.cfg.psi_scale),
            self.cfg.levels,
        );
        let x = t.leaf(g);
        self.psi.forward(t, vars, x)
    }

    /// The SE(3) potential at poses (positions `xs`, rotation matrices `rots`).
    pub fn se3(
        &self,
        t: &mut Tape,
        vars: &[Var],
        xs: &[[f32; 3]],
        rots: &[[[f32; 3]; 3]],
    ) -> Se3Eval {
        let n = xs.len();
        if self.cfg.position_only {
            let pts = Mat::from_vec(n, 3, xs.iter().flatten().copied().collect());
            let (phi, gx) = self.psi_grad(t, vars, &pts);
            let zero = t.leaf(Mat::zeros(n, 1));
            return Se3Eval {
                phi,
                gx,
                gr: [zero, zero, zero],
            };
        }
        let offsets = [self.grasp.o_l, self.grasp.o_r];
        let mut d = Vec::with_capacity(9 * n);
        d.extend(xs.iter().flatten().copied());
        let mut arms: Vec<Vec<[f32; 3]>> = Vec::new();
        for o in offsets {
            let a: Vec<[f32; 3]> = rots.iter().map(|r| rot_apply(r, &o)).collect();
            for (x, ak) in xs.iter().zip(&a) {
                d.extend([x[0] + ak[0], x[1] + ak[1], x[2] + ak[2]]);
            }
            arms.push(a);
        }
        let pts = Mat::from_vec(3 * n, 3, d);
        let (psi, g) = self.psi_grad(t, vars, &pts);
        let rows = |k: usize| -> Vec<usize> { (k * n..(k + 1) * n).collect() };
        let part = |t: &mut Tape, v: Var, k: usize| t.gather_rows(v, &rows(k));
        let mut phi = part(t, psi, 0);
        for k in 1..3 {
            let pk = part(t, psi, k);
            phi = t.add(phi, pk);
        }
        let gk: Vec<[Var; 3]> = (0..3)
            .map(|k| [part(t, g[0], k), part(t, g[1], k), part(t, g[2], k)])
            .collect();
        let gx: [Var; 3] = std::array::from_fn(|j| {
            let s = t.add(gk[0][j], gk[1][j]);
            t.add(s, gk[2][j])
        });
        // ∇_r φ = Σ_{k=l,r} a_k × g_k (the centre point has a_c = 0).
        let mut gr: Option<[Var; 3]> = None;
        for (arm, gkk) in arms.iter().zip(&gk[1..]) {
            let col = |t: &mut Tape, j: usize| {
                t.leaf(Mat::from_vec(n, 1, arm.iter().map(|a| a[j]).collect()))
            };
            let (ax, ay, az) = (col(t, 0), col(t, 1), col(t, 2));
            let cross = |t: &mut Tape, a1: Var, g2: Var, a2: Var, g1: Var| {
                let p = t.mul(a1, g2);
                let q = t.mul(a2, g1);
                t.sub(p, q)
            };
            let c = [
                cross(t, ay, gkk[2], az, gkk[1]),
                cross(t, az, gkk[0], ax, gkk[2]),
                cross(t, ax, gkk[1], ay, gkk[0]),
            ];
            gr = Some(match gr {
                None => c,
                Some(prev) => std::array::from_fn(|j| t.add(prev[j], c[j])),
            });
        }
        Se3Eval {
            phi,
            gx,
            gr: gr.expect("two arms"),
        }
    }

    /// Saves the weights as safetensors (f32, the shapes above) plus the config and grasp in a
    /// JSON sidecar written by the caller.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        params_to_safetensors(&self.ps)
    }

    /// Loads weights saved by [`Model::to_safetensors`] into a model built with the same config.
    pub fn load_safetensors(&mut self, bytes: &[u8], what: &str) -> Result<()> {
        load_params(&mut self.ps, bytes, what)
    }
}

/// A parameter set as safetensors: one F32 tensor per parameter, [rows, cols], by name.
pub fn params_to_safetensors(ps: &ParamSet) -> Result<Vec<u8>> {
    let bytes: Vec<Vec<u8>> = ps
        .mats
        .iter()
        .map(|m| m.d.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = ps
        .names
        .iter()
        .zip(&ps.mats)
        .zip(&bytes)
        .map(|((n, m), b)| {
            Ok((
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![m.r, m.c], b)?,
            ))
        })
        .collect::<Result<_, safetensors::SafeTensorError>>()?;
    Ok(safetensors::tensor::serialize(views, None)?)
}

/// Fills every parameter of `ps` from safetensors bytes (names and shapes must match; values
/// must be finite). `what` names the file in errors.
pub fn load_params(ps: &mut ParamSet, bytes: &[u8], what: &str) -> Result<()> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .with_context(|| format!("{what}: not a safetensors file"))?;
    for (name, m) in ps.names.iter().zip(ps.mats.iter_mut()) {
        let tv = st
            .tensor(name)
            .with_context(|| format!("{what}: tensor `{name}` missing"))?;
        if tv.dtype() != safetensors::Dtype::F32 || tv.shape() != [m.r, m.c] {
            bail!(
                "{what}: tensor `{name}` is {:?} {:?}, expected F32 [{}, {}]",
                tv.dtype(),
                tv.shape(),
                m.r,
                m.c
            );
        }
        let d: Vec<f32> = tv
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(i) = d.iter().position(|x| !x.is_finite()) {
            bail!("{what}: tensor `{name}` has a non-finite value at {i}");
        }
        m.d = d;
    }
    Ok(())
}
