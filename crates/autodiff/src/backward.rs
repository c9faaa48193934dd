//! The tape's reverse pass: each op's adjoints from its output's gradient.

use rayon::prelude::*;

use crate::{
    fused, matmul_abt, matmul_atb, rows_filled, segment_scan, sigmoid, zeros_par, Grads, Mat, Op,
    Scan, Tape, Var,
};

/// Σ over rows of `m`, per column (1 × c), each column's sum in row order: groups of columns in
/// parallel.
fn column_sums(m: &Mat) -> Mat {
    const COLS: usize = 16;
    let c = m.c.max(1);
    let mut d = vec![0f32; m.c];
    d.par_chunks_mut(COLS).enumerate().for_each(|(k, out)| {
        let j0 = k * COLS;
        for row in m.d.chunks(c) {
            for (a, r) in out.iter_mut().zip(&row[j0..]) {
                *a += r;
            }
        }
    });
    Mat::from_vec(1, m.c, d)
}

impl Tape {
    /// Gradients of the scalar `loss` with respect to every node (None where it does not reach).
    pub fn backward(&self, loss: Var) -> Grads {
        self.sweep(loss, &vec![true; self.nodes.len()])
    }

    /// Gradients of the scalar `loss` with respect to the leaves `wanted` (a training step's
    /// parameters) and the nodes between them and the loss; no other node's. An op's adjoint
    /// towards an operand that depends on none of `wanted` (the input points, their encoding,
    /// the targets) is not computed, or dropped where it comes with one that is: each wanted
    /// gradient gains the same terms in the same order as in [`Tape::backward`], so its bits
    /// are those.
    pub fn backward_to(&self, loss: Var, wanted: &[Var]) -> Grads {
        let mut needed = vec![false; self.nodes.len()];
        for v in wanted {
            needed[v.0] = true;
        }
        for i in 0..self.nodes.len() {
            if !needed[i] {
                needed[i] = self.operands(i).iter().any(|o| needed[o.0]);
            }
        }
        self.sweep(loss, &needed)
    }

    /// The reverse sweep from `loss`, into the nodes marked `needed` alone.
    fn sweep(&self, loss: Var, needed: &[bool]) -> Grads {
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
            for (v, m) in self.adjoints(i, gi, needed) {
                if !needed[v.0] {
                    continue;
                }
                match &mut g[v.0] {
                    Some(x) => x.add_assign(&m),
                    slot => *slot = Some(m),
                }
            }
        }
        Grads(g)
    }

    /// What node `i` contributes to its operands' gradients, given its own gradient `gi`; the
    /// products and the fused op skip the adjoints of operands not `needed` (the others may
    /// come back and are dropped).
    fn adjoints(&self, i: usize, gi: Mat, needed: &[bool]) -> Vec<(Var, Mat)> {
        let node = &self.nodes[i];
        let mut out = Vec::with_capacity(2);
        match &node.op {
            Op::Leaf => {}
            Op::MatMul(a, b) => {
                // C = A B: dA = dC Bᵀ, dB = Aᵀ dC.
                if needed[a.0] {
                    out.push((*a, matmul_abt(&gi, self.val(*b))));
                }
                if needed[b.0] {
                    out.push((*b, matmul_atb(self.val(*a), &gi)));
                }
            }
            Op::AddBias(x, b) => {
                out.push((*b, column_sums(&gi)));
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
            } => {
                let inputs = needed[x.0] || dx.iter().any(|d| needed[d.0]);
                self.mlp_adjoints(*x, dx, params, saved, &gi, inputs, &mut out)
            }
            op => self.layout_adjoints(op, gi, &mut out),
        }
        out
    }

    /// Ops that only move, repeat or sum entries: their adjoints scatter or gather `gi`.
    fn layout_adjoints(&self, op: &Op, gi: Mat, out: &mut Vec<(Var, Mat)>) {
        match op {
            Op::Sum(a) => {
                let m = self.val(*a);
                out.push((*a, rows_filled(m.r, m.c, |_, o| o.fill(gi.d[0]))));
            }
            Op::SumCols(a) => {
                let m = self.val(*a);
                out.push((*a, rows_filled(m.r, m.c, |i, o| o.fill(gi.d[i]))));
            }
            Op::BroadcastCols(a) => {
                let c = gi.c.max(1);
                let sums =
                    rows_filled(gi.r, 1, |i, o| o[0] = gi.d[i * c..(i + 1) * c].iter().sum());
                out.push((*a, sums));
            }
            Op::BroadcastRows(a) => out.push((*a, column_sums(&gi))),
            op => self.index_adjoints(op, gi, out),
        }
    }

    /// Ops that select, concatenate or repeat rows and columns: their adjoints scatter `gi`
    /// back.
    fn index_adjoints(&self, op: &Op, gi: Mat, out: &mut Vec<(Var, Mat)>) {
        match op {
            Op::ColSlice(a, start, len) => {
                let (m, (s, l)) = (self.val(*a), (*start, *len));
                let d = rows_filled(m.r, m.c, |i, o| {
                    o[s..s + l].copy_from_slice(&gi.d[i * l..(i + 1) * l])
                });
                out.push((*a, d));
            }
            Op::ConcatCols(parts) => {
                let mut off = 0;
                for p in parts {
                    let c = self.val(*p).c;
                    let at = off;
                    let d = rows_filled(gi.r, c, |i, o| {
                        o.copy_from_slice(&gi.d[i * gi.c + at..i * gi.c + at + c])
                    });
                    out.push((*p, d));
                    off += c;
                }
            }
            Op::GatherRows(a, idx) => {
                // A row gathered twice gets both adjoints, in gather order: one loop.
                let m = self.val(*a);
                let mut d = Mat::from_vec(m.r, m.c, zeros_par(m.r * m.c));
                for (k, &i) in idx.iter().enumerate() {
                    for j in 0..m.c {
                        d.d[i * m.c + j] += gi.d[k * m.c + j];
                    }
                }
                out.push((*a, d));
            }
            Op::SegmentSum(a, n) => {
                let m = self.val(*a);
                let d = rows_filled(m.r, m.c, |i, o| {
                    o.copy_from_slice(&gi.d[(i / n) * m.c..(i / n + 1) * m.c])
                });
                out.push((*a, d));
            }
            Op::RepeatRows(a, n) => {
                let m = self.val(*a);
                let d = rows_filled(m.r, m.c, |g, o| {
                    for i in g * n..(g + 1) * n {
                        for (x, y) in o.iter_mut().zip(&gi.d[i * m.c..(i + 1) * m.c]) {
                            *x += y;
                        }
                    }
                });
                out.push((*a, d));
            }
            Op::SegmentCumsumExcl(a, n) => {
                // out_k = Σ_{j<k} x_j  =>  dx_j = Σ_{k>j} dout_k (reverse exclusive cumsum).
                let m = self.val(*a);
                out.push((*a, segment_scan(&gi.d, m.r, m.c, *n, Scan::Reverse)));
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
        inputs: bool,
        out: &mut Vec<(Var, Mat)>,
    ) {
        let net = self.net(params);
        let xv = self.val(x);
        let dxs: Vec<&[f32]> = dx.iter().map(|d| self.val(*d).d.as_slice()).collect();
        let adj = fused::backward(&net, &xv.d, &dxs, saved, &gi.d, inputs);
        if inputs {
            out.push((x, Mat::from_vec(xv.r, xv.c, adj.x)));
            for (d, m) in dx.iter().zip(adj.dx) {
                out.push((*d, Mat::from_vec(xv.r, xv.c, m)));
            }
        }
        for ((&(w, b), mw), mb) in params.iter().zip(adj.w).zip(adj.b) {
            let (wr, wc) = (self.val(w).r, self.val(w).c);
            out.push((w, Mat::from_vec(wr, wc, mw)));
            out.push((b, Mat::from_vec(1, wc, mb)));
        }
    }
}
