//! The tape's reverse pass: each op's adjoints from its output's gradient.

use crate::{fused, matmul_abt, matmul_atb, sigmoid, Grads, Mat, Op, Tape, Var};

impl Tape {
    /// Gradients of the scalar `loss` with respect to every node (None where it does not reach).
    pub fn backward(&self, loss: Var) -> Grads {
        let lv = self.val(loss);
        assert!(
            lv.r == 1 && lv.c == 1,
            "backward needs a scalar loss, got {}x{}",
            lv.r,
            lv.c
        );
        let mut g: Vec<Option<Mat>> = vec![None; self.nodes.len()];
        g[loss.0] = Some(Mat::scalar(1.0));
        for i in (0..=loss.0).rev() {
            if matches!(self.nodes[i].op, Op::Leaf) {
                continue; // leaves keep their gradient
            }
            let Some(gi) = g[i].take() else { continue };
            // Accumulated in the order the op lists its operands: the sum's order is fixed.
            for (v, m) in self.adjoints(i, gi) {
                match &mut g[v.0] {
                    Some(x) => x.add_assign(&m),
                    slot => *slot = Some(m),
                }
            }
        }
        Grads(g)
    }

    /// What node `i` contributes to its operands' gradients, given its own gradient `gi`.
    fn adjoints(&self, i: usize, gi: Mat) -> Vec<(Var, Mat)> {
        let node = &self.nodes[i];
        let mut out = Vec::with_capacity(2);
        match &node.op {
            Op::Leaf => {}
            Op::MatMul(a, b) => {
                // C = A B: dA = dC Bᵀ, dB = Aᵀ dC.
                out.push((*a, matmul_abt(&gi, self.val(*b))));
                out.push((*b, matmul_atb(self.val(*a), &gi)));
            }
            Op::AddBias(x, b) => {
                let mut db = vec![0f32; gi.c];
                for row in gi.d.chunks(gi.c.max(1)) {
                    for (a, r) in db.iter_mut().zip(row) {
                        *a += r;
                    }
                }
                out.push((*b, Mat::from_vec(1, gi.c, db)));
                out.push((*x, gi));
            }
            Op::Add(a, b) => {
                out.push((*a, gi.clone()));
                out.push((*b, gi));
            }
            Op::Sub(a, b) => {
                let neg = gi.map(|x| -x);
                out.push((*a, gi));
                out.push((*b, neg));
            }
            Op::Mul(a, b) => {
                out.push((*a, gi.zip(self.val(*b), |g, y| g * y)));
                out.push((*b, gi.zip(self.val(*a), |g, x| g * x)));
            }
            Op::Div(a, b) => {
                let bv = self.val(*b);
                out.push((*a, gi.zip(bv, |g, y| g / y)));
                let t = gi.zip(&node.val, |g, q| g * q);
                out.push((*b, t.zip(bv, |gq, y| -gq / y)));
            }
            Op::Scale(a, s) => out.push((*a, gi.map(|x| x * s))),
            Op::AddScalar(a) => out.push((*a, gi)),
            Op::Softplus(a) => out.push((*a, gi.zip(self.val(*a), |g, x| g * sigmoid(x)))),
            Op::SoftplusWithSig(a, sig) => out.push((*a, gi.zip(self.val(*sig), |g, s| g * s))),
            Op::Sigmoid(a) => out.push((*a, gi.zip(&node.val, |g, s| g * s * (1.0 - s)))),
            Op::Sin(a) => out.push((*a, gi.zip(self.val(*a), |g, x| g * x.cos()))),
            Op::Cos(a) => out.push((*a, gi.zip(self.val(*a), |g, x| -g * x.sin()))),
            Op::Exp(a) => out.push((*a, gi.zip(&node.val, |g, e| g * e))),
            Op::Log(a) => out.push((*a, gi.zip(self.val(*a), |g, x| g / x))),
            Op::Sqrt(a) => out.push((*a, gi.zip(&node.val, |g, s| g * 0.5 / s))),
            Op::Relu(a) => out.push((
                *a,
                gi.zip(self.val(*a), |g, x| if x > 0.0 { g } else { 0.0 }),
            )),
            Op::MlpGrad {
                x,
                dx,
                params,
                saved,
            } => self.mlp_adjoints(*x, dx, params, saved, &gi, &mut out),
            op => self.layout_adjoints(op, gi, &mut out),
        }
        out
    }

    /// Ops that only move, repeat or sum entries: their adjoints scatter or gather `gi`.
    fn layout_adjoints(&self, op: &Op, gi: Mat, out: &mut Vec<(Var, Mat)>) {
        match op {
            Op::Sum(a) => {
                let m = self.val(*a);
                out.push((*a, Mat::from_vec(m.r, m.c, vec![gi.d[0]; m.r * m.c])));
            }
            Op::SumCols(a) => {
                let m = self.val(*a);
                let d: Vec<f32> =
                    gi.d.iter()
                        .flat_map(|&x| std::iter::repeat_n(x, m.c))
                        .collect();
                out.push((*a, Mat::from_vec(m.r, m.c, d)));
            }
            Op::BroadcastCols(a) => {
                let d: Vec<f32> = gi.d.chunks(gi.c.max(1)).map(|r| r.iter().sum()).collect();
                out.push((*a, Mat::from_vec(gi.r, 1, d)));
            }
            Op::BroadcastRows(a) => {
                let mut d = vec![0f32; gi.c];
                for row in gi.d.chunks(gi.c.max(1)) {
                    for (x, r) in d.iter_mut().zip(row) {
                        *x += r;
                    }
                }
                out.push((*a, Mat::from_vec(1, gi.c, d)));
            }
            op => self.index_adjoints(op, gi, out),
        }
    }

    /// Ops that select, concatenate or repeat rows and columns: their adjoints scatter `gi`
    /// back.
    fn index_adjoints(&self, op: &Op, gi: Mat, out: &mut Vec<(Var, Mat)>) {
        match op {
            Op::ColSlice(a, start, len) => {
                let m = self.val(*a);
                let mut d = Mat::zeros(m.r, m.c);
                for i in 0..m.r {
                    d.d[i * m.c + start..i * m.c + start + len]
                        .copy_from_slice(&gi.d[i * len..(i + 1) * len]);
                }
                out.push((*a, d));
            }
            Op::ConcatCols(parts) => {
                let mut off = 0;
                for p in parts {
                    let c = self.val(*p).c;
                    let mut d = Vec::with_capacity(gi.r * c);
                    for i in 0..gi.r {
                        d.extend_from_slice(&gi.d[i * gi.c + off..i * gi.c + off + c]);
                    }
                    out.push((*p, Mat::from_vec(gi.r, c, d)));
                    off += c;
                }
            }
            Op::GatherRows(a, idx) => {
                let m = self.val(*a);
                let mut d = Mat::zeros(m.r, m.c);
                for (k, &i) in idx.iter().enumerate() {
                    for j in 0..m.c {
                        d.d[i * m.c + j] += gi.d[k * m.c + j];
                    }
                }
                out.push((*a, d));
            }
            Op::SegmentSum(a, n) => {
                let m = self.val(*a);
                let mut d = Vec::with_capacity(m.r * m.c);
                for i in 0..m.r {
                    d.extend_from_slice(&gi.d[(i / n) * m.c..(i / n + 1) * m.c]);
                }
                out.push((*a, Mat::from_vec(m.r, m.c, d)));
            }
            Op::RepeatRows(a, n) => {
                let m = self.val(*a);
                let mut d = vec![0f32; m.r * m.c];
                for i in 0..gi.r {
                    for j in 0..m.c {
                        d[(i / n) * m.c + j] += gi.d[i * m.c + j];
                    }
                }
                out.push((*a, Mat::from_vec(m.r, m.c, d)));
            }
            Op::SegmentCumsumExcl(a, n) => {
                // out_k = Σ_{j<k} x_j  =>  dx_j = Σ_{k>j} dout_k (reverse exclusive cumsum).
                let m = self.val(*a);
                let mut d = vec![0f32; m.r * m.c];
                for grp in 0..m.r / n {
                    for j in 0..m.c {
                        let mut accum = 0f32;
                        for k in (0..*n).rev() {
                            let i = (grp * n + k) * m.c + j;
                            d[i] = accum;
                            accum += gi.d[i];
                        }
                    }
                }
                out.push((*a, Mat::from_vec(m.r, m.c, d)));
            }
            _ => unreachable!("an elementwise or fused op reached layout_adjoints"),
        }
    }

    /// The fused MLP-gradient op: its hand-derived backward (`fused::backward`).
    fn mlp_adjoints(
        &self,
        x: Var,
        dx: &[Var],
        params: &[(Var, Var)],
        saved: &fused::Saved,
        gi: &Mat,
        out: &mut Vec<(Var, Mat)>,
    ) {
        let net = self.net(params);
        let xv = self.val(x);
        let dxs: Vec<&[f32]> = dx.iter().map(|d| self.val(*d).d.as_slice()).collect();
        let adj = fused::backward(&net, &xv.d, &dxs, saved, &gi.d);
        out.push((x, Mat::from_vec(xv.r, xv.c, adj.x)));
        for (d, m) in dx.iter().zip(adj.dx) {
            out.push((*d, Mat::from_vec(xv.r, xv.c, m)));
        }
        for ((&(w, b), mw), mb) in params.iter().zip(adj.w).zip(adj.b) {
            let (wr, wc) = (self.val(w).r, self.val(w).c);
            out.push((w, Mat::from_vec(wr, wc, mw)));
            out.push((b, Mat::from_vec(1, wc, mb)));
        }
    }
}
