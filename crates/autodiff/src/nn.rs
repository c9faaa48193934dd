//! Small network pieces on the tape: a parameter set, an MLP with smooth (softplus) hidden
//! activations and forward-mode tangents, and the sinusoidal encoding with its Jacobian.

use crate::{Mat, Tape, Var};
use rayon::prelude::*;

/// The workspace's SplitMix64 ([`rng`]) for deterministic initialisation and sampling; its seed
/// constant is part of every trained artifact's bits.
pub struct Rng(rng::SplitMix64);
impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(rng::SplitMix64::from_state(seed ^ 0x5851_F42D_4C95_7F2D))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
    pub fn uniform(&mut self) -> f32 {
        self.0.uniform_f32()
    }
}

/// Named parameter tensors (the model's state; saved as safetensors by the caller).
#[derive(Debug, Clone, Default)]
pub struct ParamSet {
    pub names: Vec<String>,
    pub mats: Vec<Mat>,
}

impl ParamSet {
    pub fn add(&mut self, name: &str, m: Mat) -> usize {
        assert!(
            !self.names.iter().any(|n| n == name),
            "duplicate parameter {name}"
        );
        self.names.push(name.to_string());
        self.mats.push(m);
        self.mats.len() - 1
    }
    pub fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
    /// Puts every parameter on the tape as a leaf; returns their vars in order.
    pub fn bind(&self, tape: &mut Tape) -> Vec<Var> {
        self.mats.iter().map(|m| tape.leaf(m.clone())).collect()
    }
    pub fn count(&self) -> usize {
        self.mats.iter().map(|m| m.d.len()).sum()
    }
}

/// An MLP: `sizes[0]` inputs, softplus hidden layers, a linear output layer. Weights are
/// (in × out), so a batch is rows: y = x W + b.
#[derive(Debug, Clone)]
pub struct Mlp {
    pub prefix: String,
    pub sizes: Vec<usize>,
    /// Indices of (W, b) per layer in the ParamSet.
    pub idx: Vec<(usize, usize)>,
}

impl Mlp {
    /// Adds the layers' parameters to `ps` (uniform ±sqrt(6 / (in + out)), zero biases).
    pub fn new(ps: &mut ParamSet, prefix: &str, sizes: &[usize], seed: u64) -> Mlp {
        let mut rng = Rng::new(seed);
        let mut idx = Vec::new();
        for l in 0..sizes.len() - 1 {
            let (i, o) = (sizes[l], sizes[l + 1]);
            let lim = (6.0 / (i + o) as f32).sqrt();
            let w: Vec<f32> = (0..i * o)
                .map(|_| (rng.uniform() * 2.0 - 1.0) * lim)
                .collect();
            let wi = ps.add(&format!("{prefix}.{l}.weight"), Mat::from_vec(i, o, w));
            let bi = ps.add(&format!("{prefix}.{l}.bias"), Mat::zeros(1, o));
            idx.push((wi, bi));
        }
        Mlp {
            prefix: prefix.to_string(),
            sizes: sizes.to_vec(),
            idx,
        }
    }

    pub fn forward(&self, tape: &mut Tape, vars: &[Var], x: Var) -> Var {
        let mut h = x;
        let n = self.idx.len();
        for (l, &(wi, bi)) in self.idx.iter().enumerate() {
            let z = tape.matmul(h, vars[wi]);
            let z = tape.add_bias(z, vars[bi]);
            h = if l + 1 < n { tape.softplus(z) } else { z };
        }
        h
    }

    /// The output and its directional derivatives along each tangent `dx[k]` (same shape as x),
    /// all as recorded ops: reverse mode over them differentiates functions of ∂y/∂x.
    pub fn forward_with_tangents(
        &self,
        tape: &mut Tape,
        vars: &[Var],
        x: Var,
        dx: &[Var],
    ) -> (Var, Vec<Var>) {
        let mut h = x;
        let mut dh: Vec<Var> = dx.to_vec();
        let n = self.idx.len();
        for (l, &(wi, bi)) in self.idx.iter().enumerate() {
            let z = tape.matmul(h, vars[wi]);
            let z = tape.add_bias(z, vars[bi]);
            let dz: Vec<Var> = dh.iter().map(|d| tape.matmul(*d, vars[wi])).collect();
            if l + 1 < n {
                let (sp, s) = tape.softplus_sigmoid(z);
                h = sp;
                dh = dz.iter().map(|d| tape.mul(s, *d)).collect();
            } else {
                h = z;
                dh = dz;
            }
        }
        (h, dh)
    }

    /// [`Mlp::forward_with_tangents`] for a one-output MLP through the fused op
    /// ([`Tape::mlp_grad`]): the same values, about half the work.
    pub fn value_and_tangents(
        &self,
        tape: &mut Tape,
        vars: &[Var],
        x: Var,
        dx: &[Var],
    ) -> (Var, Vec<Var>) {
        let params: Vec<(Var, Var)> = self.idx.iter().map(|&(w, b)| (vars[w], vars[b])).collect();
        let out = tape.mlp_grad(x, dx, &params);
        let psi = tape.col_slice(out, 0, 1);
        let t = (0..dx.len())
            .map(|k| tape.col_slice(out, 1 + k, 1))
            .collect();
        (psi, t)
    }
}

/// γ(p) = [p, sin(2^k π p), cos(2^k π p)]_{k<L} per row, and ∂γ/∂p_j for j = 0..2 (constants:
/// the encoding has no parameters). Returns (γ, [∂γ/∂p_0, ∂γ/∂p_1, ∂γ/∂p_2]), each n × (3 + 6L).
pub fn encode(p: &Mat, levels: usize) -> (Mat, [Mat; 3]) {
    assert_eq!(p.c, 3, "encode needs n×3 points");
    let dim = 3 + 6 * levels;
    let n = p.r * dim;
    let mut out: [Vec<f32>; 4] = std::array::from_fn(|_| Vec::with_capacity(n));
    let [g, d0, d1, d2] = &mut out;
    // Rows in parallel, a fixed number at a time: each row's values are its own. Each task
    // zeroes its own rows first (most of ∂γ/∂p_j is zero).
    let chunk = ENCODE_ROWS * dim;
    g.spare_capacity_mut()[..n]
        .par_chunks_mut(chunk)
        .zip(d0.spare_capacity_mut()[..n].par_chunks_mut(chunk))
        .zip(d1.spare_capacity_mut()[..n].par_chunks_mut(chunk))
        .zip(d2.spare_capacity_mut()[..n].par_chunks_mut(chunk))
        .zip(p.d.par_chunks(ENCODE_ROWS * 3))
        .for_each(|((((g, d0), d1), d2), p)| {
            let g = crate::zeroed(g);
            let mut dg = [crate::zeroed(d0), crate::zeroed(d1), crate::zeroed(d2)];
            for (i, x3) in p.chunks_exact(3).enumerate() {
                encode_row(x3, levels, &mut g[i * dim..(i + 1) * dim], &mut dg, i * dim);
            }
        });
    // SAFETY: the chunks cover 0..n of each, and `zeroed` wrote every element of its chunk.
    for v in &mut out {
        unsafe { v.set_len(n) };
    }
    let [g, d0, d1, d2] = out.map(|d| Mat::from_vec(p.r, dim, d));
    (g, [d0, d1, d2])
}

/// Points encoded per parallel task.
const ENCODE_ROWS: usize = 1024;

/// One point's γ into `g` (its row) and ∂γ/∂p_j into row `at..` of `dg[j]`.
#[inline]
fn encode_row(x3: &[f32], levels: usize, g: &mut [f32], dg: &mut [&mut [f32]; 3], at: usize) {
    for (j, &x) in x3.iter().enumerate() {
        g[j] = x;
        dg[j][at + j] = 1.0;
        for k in 0..levels {
            let f = (1u32 << k) as f32 * std::f32::consts::PI;
            let (s, c) = (f * x).sin_cos();
            let si = 3 + 6 * k + j;
            let ci = 3 + 6 * k + 3 + j;
            g[si] = s;
            g[ci] = c;
            dg[j][at + si] = f * c;
            dg[j][at + ci] = -f * s;
        }
    }
}

pub fn encoding_dim(levels: usize) -> usize {
    3 + 6 * levels
}

/// [`encode`] as recorded ops, for points that are themselves parameters (a learnable goal):
/// returns γ(p) and ∂γ/∂p_j as tape values that depend on `p` (n×3).
pub fn encode_on_tape(tape: &mut Tape, p: Var, levels: usize) -> (Var, [Var; 3]) {
    let n = tape.val(p).r;
    let mut parts = vec![p];
    let mut dparts: [Vec<Var>; 3] = [vec![], vec![], vec![]];
    for j in 0..3 {
        let mut e = Mat::zeros(n, 3);
        for i in 0..n {
            e.d[i * 3 + j] = 1.0;
        }
        dparts[j].push(tape.leaf(e));
    }
    for k in 0..levels {
        let f = (1u32 << k) as f32 * std::f32::consts::PI;
        let fp = tape.scale(p, f);
        let s = tape.sin(fp);
        let c = tape.cos(fp);
        parts.push(s);
        parts.push(c);
        for j in 0..3 {
            // ∂ sin(f p)/∂p_j = f cos(f p) on column j only; likewise −f sin for cos.
            let mut mask = Mat::zeros(n, 3);
            for i in 0..n {
                mask.d[i * 3 + j] = f;
            }
            let m = tape.leaf(mask);
            let ds = tape.mul(c, m);
            let neg = tape.scale(s, -1.0);
            let dc = tape.mul(neg, m);
            dparts[j].push(ds);
            dparts[j].push(dc);
        }
    }
    let g = tape.concat_cols(&parts);
    let dg = [
        tape.concat_cols(&dparts[0]),
        tape.concat_cols(&dparts[1]),
        tape.concat_cols(&dparts[2]),
    ];
    (g, dg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoding_many_points_in_parallel_puts_every_row_where_the_formula_says() {
        let n = 2 * ENCODE_ROWS + 5;
        let p = Mat::from_vec(n, 3, (0..n * 3).map(|i| (i as f32 * 0.37).sin()).collect());
        let (g, dg) = encode(&p, 3);
        let dim = encoding_dim(3);
        for i in 0..n {
            for j in 0..3 {
                let x = p.d[i * 3 + j];
                assert_eq!(g.d[i * dim + j], x);
                for (jj, d) in dg.iter().enumerate() {
                    assert_eq!(d.d[i * dim + j], if jj == j { 1.0 } else { 0.0 });
                }
                for k in 0..3 {
                    let f = (1u32 << k) as f32 * std::f32::consts::PI;
                    let (s, c) = (f * x).sin_cos();
                    let (si, ci) = (3 + 6 * k + j, 3 + 6 * k + 3 + j);
                    assert_eq!(g.d[i * dim + si].to_bits(), s.to_bits(), "row {i}");
                    assert_eq!(g.d[i * dim + ci].to_bits(), c.to_bits(), "row {i}");
                    assert_eq!(dg[j].d[i * dim + si].to_bits(), (f * c).to_bits());
                    assert_eq!(dg[j].d[i * dim + ci].to_bits(), (-f * s).to_bits());
                }
            }
        }
    }
}
