//! A fused, allocation-free evaluator of ψ and ∇ψ at a few points (the planner's queries), with
//! plain loops instead of the tape: a 3-point query costs microseconds, where the tape's
//! per-op overhead costs ~100 µs. Tested against the tape path.

use crate::model::{rot_apply, Model};

pub struct PsiEval {
    levels: usize,
    centre: [f32; 3],
    inv_scale: f32,
    /// (weights in × out row-major, bias, in, out) per layer.
    layers: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
    pub position_only: bool,
    pub grasp: crate::model::GraspBuffer,
}

fn softplus_sigmoid(x: f32) -> (f32, f32) {
    let e = (-x.abs()).exp();
    let sp = x.max(0.0) + e.ln_1p();
    let s = if x >= 0.0 {
        1.0 / (1.0 + e)
    } else {
        e / (1.0 + e)
    };
    (sp, s)
}

impl PsiEval {
    pub fn new(model: &Model) -> PsiEval {
        let mut layers = Vec::new();
        let names = &model.ps.names;
        let mut l = 0;
        while let Some(wi) = names.iter().position(|n| *n == format!("psi.{l}.weight")) {
            let bi = names
                .iter()
                .position(|n| *n == format!("psi.{l}.bias"))
                .expect("bias beside weight");
            let w = &model.ps.mats[wi];
            layers.push((w.d.clone(), model.ps.mats[bi].d.clone(), w.r, w.c));
            l += 1;
        }
        PsiEval {
            levels: model.cfg.levels,
            centre: model.cfg.centre,
            inv_scale: 1.0 / model.cfg.psi_scale,
            layers,
            position_only: model.cfg.position_only,
            grasp: model.grasp.clone(),
        }
    }

    /// ψ(p) and ∇ψ(p) (world units).
    pub fn psi_grad(&self, p: &[f32; 3]) -> (f32, [f32; 3]) {
        let dim = 3 + 6 * self.levels;
        let mut g = vec![0f32; dim];
        // Tangent j of the encoding is non-zero only in the columns of coordinate j.
        let mut dg: [Vec<f32>; 3] = [vec![0f32; dim], vec![0f32; dim], vec![0f32; dim]];
        for j in 0..3 {
            let x = (p[j] - self.centre[j]) * self.inv_scale;
            g[j] = x;
            dg[j][j] = self.inv_scale;
            for k in 0..self.levels {
                let f = (1u32 << k) as f32 * std::f32::consts::PI;
                let (s, c) = (f * x).sin_cos();
                g[3 + 6 * k + j] = s;
                g[3 + 6 * k + 3 + j] = c;
                dg[j][3 + 6 * k + j] = f * c * self.inv_scale;
                dg[j][3 + 6 * k + 3 + j] = -f * s * self.inv_scale;
            }
        }
        let mut h = g;
        let mut dh = dg;
        let n = self.layers.len();
        for (l, (w, b, inp, out)) in self.layers.iter().enumerate() {
            let mut z = b.clone();
            let mut dz = [vec![0f32; *out], vec![0f32; *out], vec![0f32; *out]];
            for i in 0..*inp {
                let row = &w[i * out..(i + 1) * out];
                let hi = h[i];
                let d = [dh[0][i], dh[1][i], dh[2][i]];
                if l > 0 && d.iter().all(|&v| v != 0.0) {
                    // Dense tangents (every layer after the encoding): one pass over the row
                    // for the value and the three tangents — the same sums in the same order.
                    let [d0, d1, d2] = &mut dz;
                    for o in 0..*out {
                        let r = row[o];
                        z[o] += hi * r;
                        d0[o] += d[0] * r;
                        d1[o] += d[1] * r;
                        d2[o] += d[2] * r;
                    }
                    continue;
                }
                for o in 0..*out {
                    z[o] += hi * row[o];
                }
                for j in 0..3 {
                    if d[j] != 0.0 {
                        for o in 0..*out {
                            dz[j][o] += d[j] * row[o];
                        }
                    }
                }
            }
            if l + 1 < n {
                for o in 0..*out {
                    let (sp, s) = softplus_sigmoid(z[o]);
                    z[o] = sp;
                    for d in dz.iter_mut() {
                        d[o] *= s;
                    }
                }
            }
            h = z;
            dh = dz;
        }
        (h[0], [dh[0][0], dh[1][0], dh[2][0]])
    }

    /// φ(x, q), ∇_x φ and ∇_r φ (world rotation vector) of the three-point potential.
    pub fn se3(&self, x: &[f32; 3], rot: &[[f32; 3]; 3]) -> (f32, [f32; 3], [f32; 3]) {
        let (p0, g0) = self.psi_grad(x);
        if self.position_only {
            return (p0, g0, [0.0; 3]);
        }
        let mut phi = p0;
        let mut gx = g0;
        let mut gr = [0f32; 3];
        for o in [self.grasp.o_l, self.grasp.o_r] {
            let a = rot_apply(rot, &o);
            let pk = [x[0] + a[0], x[1] + a[1], x[2] + a[2]];
            let (v, g) = self.psi_grad(&pk);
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
