//! A fused evaluator of ψ and ∇ψ at a few points (the planner's queries), with plain loops
//! instead of the tape: the value by a forward pass, ∇ψ by one reverse sweep (half the work of
//! carrying three tangents), the three points of the SE(3) potential sharing every pass over the
//! weights, compiled for the CPU's widest vector unit (`autodiff::fastmath::dispatch`; no fused
//! multiply-adds, fixed summation order, so the bits do not depend on it). Tested against the
//! tape path.

use crate::model::{rot_apply, Model};

pub struct PsiEval {
    pub net: MlpEval,
    pub position_only: bool,
    pub grasp: crate::model::GraspBuffer,
}

/// An encoding → softplus MLP → 1 network read out of a parameter set by its prefix
/// (`psi`, `rho`): value and gradient in world units at a few points.
pub struct MlpEval {
    levels: usize,
    centre: [f32; 3],
    inv_scale: f32,
    layers: Vec<Layer>,
}

struct Layer {
    /// in × out, row-major (z = h W + b).
    w: Vec<f32>,
    /// out × in: the transpose, so the gradient sweep is also a sum of contiguous rows.
    wt: Vec<f32>,
    b: Vec<f32>,
    inp: usize,
    out: usize,
}

impl MlpEval {
    /// The layers `{prefix}.{l}.weight` / `.bias` of `ps`, on points mapped to
    /// (p − centre) / scale before the encoding with `levels` levels.
    pub fn from_params(
        ps: &autodiff::nn::ParamSet,
        prefix: &str,
        levels: usize,
        centre: [f32; 3],
        scale: f32,
    ) -> MlpEval {
        let mut layers = Vec::new();
        let mut l = 0;
        while let Some(wi) = ps.index(&format!("{prefix}.{l}.weight")) {
            let bi = ps
                .index(&format!("{prefix}.{l}.bias"))
                .expect("bias beside weight");
            let w = &ps.mats[wi];
            let mut wt = vec![0f32; w.d.len()];
            for i in 0..w.r {
                for o in 0..w.c {
                    wt[o * w.r + i] = w.d[i * w.c + o];
                }
            }
            layers.push(Layer {
                w: w.d.clone(),
                wt,
                b: ps.mats[bi].d.clone(),
                inp: w.r,
                out: w.c,
            });
            l += 1;
        }
        MlpEval {
            levels,
            centre,
            inv_scale: 1.0 / scale,
            layers,
        }
    }

    /// The value and gradient at N points at once (they share every pass over the weights):
    /// forward through the layers, then ∂/∂γ by one reverse sweep, then through the encoding's
    /// Jacobian.
    pub fn value_grad_n<const N: usize>(&self, ps: &[[f32; 3]; N]) -> [(f32, [f32; 3]); N] {
        autodiff::fastmath::dispatch(Query { ev: self, ps })
    }
}

/// A pose in the evaluator's form: f32 position and rotation matrix.
pub fn pose_f32(x: &[f64; 3], q: &nalgebra::UnitQuaternion<f64>) -> ([f32; 3], [[f32; 3]; 3]) {
    ([x[0] as f32, x[1] as f32, x[2] as f32], rot_f32(q))
}

/// A rotation as the f32 row-major matrix the model and the evaluator take.
pub fn rot_f32(q: &nalgebra::UnitQuaternion<f64>) -> [[f32; 3]; 3] {
    let m = q.to_rotation_matrix();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)] as f32))
}

impl PsiEval {
    pub fn new(model: &Model) -> PsiEval {
        PsiEval {
            net: MlpEval::from_params(
                &model.ps,
                "psi",
                model.cfg.levels,
                model.cfg.centre,
                model.cfg.psi_scale,
            ),
            position_only: model.cfg.position_only,
            grasp: model.grasp.clone(),
        }
    }

    /// ψ(p) and ∇ψ(p) (world units).
    pub fn psi_grad(&self, p: &[f32; 3]) -> (f32, [f32; 3]) {
        self.net.value_grad_n(&[*p])[0]
    }
}

struct Query<'a, const N: usize> {
    ev: &'a MlpEval,
    ps: &'a [[f32; 3]; N],
}

impl<const N: usize> autodiff::fastmath::Kernel for Query<'_, N> {
    type Out = [(f32, [f32; 3]); N];
    #[inline(always)]
    fn run(self) -> Self::Out {
        let ev = self.ev;
        let dim = 3 + 6 * ev.levels;
        // γ(p) per point, and the encoding's (sparse) derivative: coordinate j moves columns
        // j, 3+6k+j and 3+6k+3+j only.
        let mut h: [Vec<f32>; N] = std::array::from_fn(|_| vec![0f32; dim]);
        let mut dg = vec![[0f32; 3]; N * (1 + 2 * ev.levels)];
        for (q, p) in self.ps.iter().enumerate() {
            for j in 0..3 {
                let x = (p[j] - ev.centre[j]) * ev.inv_scale;
                h[q][j] = x;
                for k in 0..ev.levels {
                    let f = (1u32 << k) as f32 * std::f32::consts::PI;
                    let (s, c) = (f * x).sin_cos();
                    h[q][3 + 6 * k + j] = s;
                    h[q][3 + 6 * k + 3 + j] = c;
                    let base = q * (1 + 2 * ev.levels);
                    dg[base + 1 + 2 * k][j] = f * c;
                    dg[base + 2 + 2 * k][j] = -f * s;
                }
            }
        }
        let n = ev.layers.len();
        let mut sig: Vec<Vec<Vec<f32>>> = Vec::with_capacity(n);
        let mut psi = [0f32; N];
        for (l, lay) in ev.layers.iter().enumerate() {
            let mut z = rows_times(&h, &lay.w, lay.inp, lay.out, Some(&lay.b));
            if l + 1 == n {
                for q in 0..N {
                    psi[q] = z[q][0];
                }
                break;
            }
            let mut s_l = Vec::with_capacity(N);
            for zq in z.iter_mut() {
                let mut s = vec![0f32; zq.len()];
                for (zo, so) in zq.iter_mut().zip(s.iter_mut()) {
                    let (sp, sg) = autodiff::fastmath::softplus_sigmoid(*zo);
                    *zo = sp;
                    *so = sg;
                }
                s_l.push(s);
            }
            sig.push(s_l);
            h = z;
        }
        // Reverse sweep: g = W_lastᵀ, then g ← (s ⊙ g) Wᵀ down to the encoding.
        let last = &ev.layers[n - 1];
        let mut g: [Vec<f32>; N] = std::array::from_fn(|_| last.w.clone());
        for l in (0..n - 1).rev() {
            let lay = &ev.layers[l];
            let u: [Vec<f32>; N] =
                std::array::from_fn(|q| sig[l][q].iter().zip(&g[q]).map(|(a, b)| a * b).collect());
            let gn = rows_times(&u, &lay.wt, lay.out, lay.inp, None);
            g = gn;
        }
        std::array::from_fn(|q| {
            let base = q * (1 + 2 * ev.levels);
            let mut grad = [0f32; 3];
            for j in 0..3 {
                let mut acc = g[q][j];
                for k in 0..ev.levels {
                    acc += g[q][3 + 6 * k + j] * dg[base + 1 + 2 * k][j];
                    acc += g[q][3 + 6 * k + 3 + j] * dg[base + 2 + 2 * k][j];
                }
                grad[j] = acc * ev.inv_scale;
            }
            (psi[q], grad)
        })
    }
}

/// y_q = init + x_q M for each of the N row vectors x_q (M is inp × out, row-major), with the
/// outputs in register-held column tiles: each row of M is loaded once for all N vectors. Every
/// y_q[o] is summed in the order i = 0, 1, …, whatever the tiling or vector width.
#[inline(always)]
fn rows_times<const N: usize>(
    x: &[Vec<f32>; N],
    m: &[f32],
    inp: usize,
    out: usize,
    init: Option<&[f32]>,
) -> [Vec<f32>; N] {
    let mut y: [Vec<f32>; N] =
        std::array::from_fn(|_| init.map_or_else(|| vec![0f32; out], |b| b.to_vec()));
    let mut o0 = 0;
    while o0 + 64 <= out {
        tile::<64, N>(x, m, inp, out, o0, &mut y);
        o0 += 64;
    }
    while o0 + 16 <= out {
        tile::<16, N>(x, m, inp, out, o0, &mut y);
        o0 += 16;
    }
    while o0 < out {
        tile::<1, N>(x, m, inp, out, o0, &mut y);
        o0 += 1;
    }
    y
}

#[inline(always)]
fn tile<const C: usize, const N: usize>(
    x: &[Vec<f32>; N],
    m: &[f32],
    inp: usize,
    out: usize,
    o0: usize,
    y: &mut [Vec<f32>; N],
) {
    let xs: [&[f32]; N] = std::array::from_fn(|q| &x[q][..inp]);
    let mut acc = [[0f32; C]; N];
    for q in 0..N {
        acc[q].copy_from_slice(&y[q][o0..o0 + C]);
    }
    for i in 0..inp {
        let row: &[f32; C] = m[i * out + o0..i * out + o0 + C].try_into().unwrap();
        for q in 0..N {
            let xi = xs[q][i];
            for c in 0..C {
                acc[q][c] += xi * row[c];
            }
        }
    }
    for q in 0..N {
        y[q][o0..o0 + C].copy_from_slice(&acc[q]);
    }
}

impl PsiEval {
    /// φ(x, q), ∇_x φ and ∇_r φ (world rotation vector) of the three-point potential.
    pub fn se3(&self, x: &[f32; 3], rot: &[[f32; 3]; 3]) -> (f32, [f32; 3], [f32; 3]) {
        if self.position_only {
            let (p0, g0) = self.psi_grad(x);
            return (p0, g0, [0.0; 3]);
        }
        let a = self.grasp.offsets().map(|o| rot_apply(rot, &o));
        let at = |k: usize| [x[0] + a[k][0], x[1] + a[k][1], x[2] + a[k][2]];
        let r = self.net.value_grad_n(&[at(0), at(1), at(2)]);
        let (mut phi, mut gx, mut gr) = (0f32, [0f32; 3], [0f32; 3]);
        for (a, (v, g)) in a.iter().zip(&r) {
            phi += v;
            for j in 0..3 {
                gx[j] += g[j];
            }
            gr[0] += a[1] * g[2] - a[2] * g[1];
            gr[1] += a[2] * g[0] - a[0] * g[2];
            gr[2] += a[0] * g[1] - a[1] * g[0];
        }
        (phi, gx, gr)
    }
}
