//! `autodiff`: reverse-mode automatic differentiation on f32 matrices, with faer doing the matrix
//! products. It knows nothing of fields, rays or robots.
//!
//! A [`Tape`] records ops; each op's forward and backward stand side by side in [`Tape::backward`]
//! and the constructors below. Losses on *input gradients* (∂ψ/∂p) are handled without a second
//! backward pass: forward-mode tangents are carried through a network as ordinary recorded ops
//! ([`nn::Mlp::forward_with_tangents`]), so one reverse sweep gives ∂/∂θ of functions of ∂ψ/∂p —
//! second derivatives included.
//!
//! Determinism: every reduction runs in a fixed order; matrix products are split into fixed row
//! blocks (never by thread count) and each block uses `Par::Seq`, so results are bit-identical
//! with 1 or N threads.

mod backward;
pub mod fastmath;
pub mod fused;
pub mod nn;
pub mod optim;
mod product;

pub(crate) use product::{mm, mm_new_packed, Accumulate, Layout, PackedB, BLOCK};
use rayon::prelude::*;

/// A dense row-major f32 matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct Mat {
    pub r: usize,
    pub c: usize,
    pub d: Vec<f32>,
}

impl Mat {
    pub fn zeros(r: usize, c: usize) -> Mat {
        Mat {
            r,
            c,
            d: vec![0.0; r * c],
        }
    }
    pub fn from_vec(r: usize, c: usize, d: Vec<f32>) -> Mat {
        assert_eq!(
            d.len(),
            r * c,
            "Mat::from_vec: {r}x{c} needs {} values",
            r * c
        );
        Mat { r, c, d }
    }
    pub fn scalar(x: f32) -> Mat {
        Mat {
            r: 1,
            c: 1,
            d: vec![x],
        }
    }
    pub fn get(&self, i: usize, j: usize) -> f32 {
        self.d[i * self.c + j]
    }
    fn same_shape(&self, o: &Mat, what: &str) {
        assert!(
            self.r == o.r && self.c == o.c,
            "{what}: shapes {}x{} and {}x{} differ",
            self.r,
            self.c,
            o.r,
            o.c
        );
    }
    // Elementwise maps run in parallel over fixed chunks: each element's value does not depend
    // on the schedule, so this stays bit-identical at any thread count. Each chunk's loop is
    // compiled for the CPU's widest vector unit ([`fastmath::dispatch`]: the same bits at any
    // width) and writes its output once (no zeroing first).
    fn map(&self, f: impl Fn(f32) -> f32 + Sync) -> Mat {
        let d = filled(self.d.len(), ELEM_CHUNK, |start, out| {
            let a = &self.d[start..start + out.len()];
            fastmath::dispatch(Elementwise(|| {
                for (o, &x) in out.iter_mut().zip(a) {
                    o.write(f(x));
                }
            }))
        });
        Mat {
            r: self.r,
            c: self.c,
            d,
        }
    }
    fn zip(&self, o: &Mat, f: impl Fn(f32, f32) -> f32 + Sync) -> Mat {
        self.same_shape(o, "zip");
        let d = filled(self.d.len(), ELEM_CHUNK, |start, out| {
            let (a, b) = (
                &self.d[start..start + out.len()],
                &o.d[start..start + out.len()],
            );
            fastmath::dispatch(Elementwise(|| {
                for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
                    o.write(f(x, y));
                }
            }))
        });
        Mat {
            r: self.r,
            c: self.c,
            d,
        }
    }
    fn add_assign(&mut self, o: &Mat) {
        self.same_shape(o, "add_assign");
        self.d
            .par_chunks_mut(ELEM_CHUNK)
            .zip(o.d.par_chunks(ELEM_CHUNK))
            .for_each(|(a, b)| {
                for (a, b) in a.iter_mut().zip(b) {
                    *a += b;
                }
            });
    }
}

const ELEM_CHUNK: usize = 1 << 15;

/// A loop for [`fastmath::dispatch`]: the closure's body is compiled inside the dispatcher's
/// target-feature function.
pub(crate) struct Elementwise<F: FnOnce()>(pub(crate) F);

impl<F: FnOnce()> fastmath::Kernel for Elementwise<F> {
    type Out = ();
    #[inline(always)]
    fn run(self) {
        (self.0)()
    }
}

/// A vector of `n` floats, each written exactly once by `fill(start, out)` over fixed chunks
/// of `chunk` floats in parallel (`out` is the output from index `start`).
fn filled(
    n: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [std::mem::MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    let mut d: Vec<f32> = Vec::with_capacity(n);
    d.spare_capacity_mut()[..n]
        .par_chunks_mut(chunk)
        .enumerate()
        .for_each(|(i, out)| fill(i * chunk, out));
    // SAFETY: the chunks cover 0..n and every caller's `fill` writes every element of its chunk
    // (map, zip and add_bias one value per input element; the others through `zeroed` first).
    unsafe { d.set_len(n) };
    d
}

/// `out` with every element set to 0.0, as initialised floats.
pub(crate) fn zeroed(out: &mut [std::mem::MaybeUninit<f32>]) -> &mut [f32] {
    for o in out.iter_mut() {
        o.write(0.0);
    }
    // SAFETY: every element was just written; MaybeUninit<f32> has f32's layout.
    unsafe { &mut *(out as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) }
}

/// `n` zeros, written in parallel over fixed chunks (a large `vec![0.0; n]` is one thread's
/// memset, while the other core waits).
pub(crate) fn zeros_par(n: usize) -> Vec<f32> {
    filled(n, ELEM_CHUNK, |_, out| {
        zeroed(out);
    })
}

/// An `r`×`c` matrix whose row `i` is `row(i, out)`'s writing of all of `out` (c floats), rows in
/// parallel over fixed blocks of about one elementwise chunk: each row's values its own.
fn rows_filled(r: usize, c: usize, row: impl Fn(usize, &mut [f32]) + Sync) -> Mat {
    if c == 0 {
        return Mat::zeros(r, c);
    }
    let per = (ELEM_CHUNK / c).max(1);
    let d = filled(r * c, per * c, |start, out| {
        let out = zeroed(out);
        for (k, o) in out.chunks_mut(c).enumerate() {
            row(start / c + k, o);
        }
    });
    Mat::from_vec(r, c, d)
}

/// C = A · B, parallel over fixed row blocks of A.
pub fn matmul_ab(a: &Mat, b: &Mat) -> Mat {
    assert_eq!(a.c, b.r, "matmul: {}x{} · {}x{}", a.r, a.c, b.r, b.c);
    row_blocked(a, b, b.c, Layout::AsIs)
}

/// C = A · Bᵀ (B is n×k), parallel over fixed row blocks of A.
pub fn matmul_abt(a: &Mat, b: &Mat) -> Mat {
    assert_eq!(a.c, b.c, "matmul_abt: {}x{} · ({}x{})ᵀ", a.r, a.c, b.r, b.c);
    row_blocked(a, b, b.r, Layout::Transposed)
}

/// C = A · op(B) with `cols` columns, each fixed block of A's rows on its own thread: every
/// output element is one dot product, so the thread count cannot change a bit.
fn row_blocked(a: &Mat, b: &Mat, cols: usize, b_layout: Layout) -> Mat {
    if a.r == 0 || cols == 0 || a.c == 0 {
        return Mat::zeros(a.r, cols);
    }
    // Each block zeroes its own output (faer's kernels may read it) just before the product
    // writes it: in parallel, and in cache.
    let d = filled(a.r * cols, BLOCK * cols, |start, out| {
        let (r0, rows) = (start / cols, out.len() / cols);
        let ab = &a.d[r0 * a.c..(r0 + rows) * a.c];
        let (ka, kb) = (Layout::AsIs, b_layout);
        mm(
            zeroed(out),
            ab,
            rows,
            a.c,
            &b.d,
            b.c,
            ka,
            kb,
            Accumulate::Replace,
        );
    });
    Mat::from_vec(a.r, cols, d)
}

/// C = Aᵀ · B (A is m×k, B is m×n): per-block partial products summed in block order.
pub fn matmul_atb(a: &Mat, b: &Mat) -> Mat {
    assert_eq!(a.r, b.r, "matmul_atb: ({}x{})ᵀ · {}x{}", a.r, a.c, b.r, b.c);
    let (k, n) = (a.c, b.c);
    if a.r == 0 || k == 0 || n == 0 {
        return Mat::zeros(k, n);
    }
    let parts: Vec<Vec<f32>> =
        a.d.par_chunks(BLOCK * k)
            .zip(b.d.par_chunks(BLOCK * n))
            .map(|(ab, bb)| {
                let rows = ab.len() / k;
                let mut o = vec![0f32; k * n];
                mm(
                    &mut o,
                    ab,
                    rows,
                    k,
                    bb,
                    n,
                    Layout::Transposed,
                    Layout::AsIs,
                    Accumulate::Replace,
                );
                o
            })
            .collect();
    let mut out = Mat::zeros(k, n);
    for p in parts {
        for (o, x) in out.d.iter_mut().zip(&p) {
            *o += x;
        }
    }
    out
}

/// Which way [`segment_scan`] runs down a group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Scan {
    /// out_k = Σ_{j<k} x_j.
    Forward,
    /// out_k = Σ_{j>k} x_j (the forward scan's adjoint).
    Reverse,
}

/// The exclusive cumulative sum of `x` (r×c) down each consecutive group of `n` rows, column by
/// column, groups in parallel (each group's sums its own, in the same order as one loop).
pub(crate) fn segment_scan(x: &[f32], r: usize, c: usize, n: usize, dir: Scan) -> Mat {
    // One group of n rows is one row of n·c values for `rows_filled`.
    let groups = rows_filled(r / n, n * c, |g, o| {
        let xg = &x[g * n * c..(g + 1) * n * c];
        for j in 0..c {
            let mut acc = 0f32;
            let mut step = |k: usize| {
                o[k * c + j] = acc;
                acc += xg[k * c + j];
            };
            match dir {
                Scan::Forward => (0..n).for_each(&mut step),
                Scan::Reverse => (0..n).rev().for_each(&mut step),
            }
        }
    });
    Mat::from_vec(r, c, groups.d)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Var(pub usize);

#[derive(Debug, Clone)]
enum Op {
    Leaf,
    MatMul(Var, Var),
    AddBias(Var, Var),
    Add(Var, Var),
    Sub(Var, Var),
    Mul(Var, Var),
    Div(Var, Var),
    Scale(Var, f32),
    AddScalar(Var),
    Softplus(Var),
    /// Softplus whose σ(x) is the value of the given sigmoid node.
    SoftplusWithSig(Var, Var),
    Sigmoid(Var),
    Sin(Var),
    Cos(Var),
    Exp(Var),
    Log(Var),
    Sqrt(Var),
    Relu(Var),
    Sum(Var),
    /// Row sums: r×c -> r×1.
    SumCols(Var),
    /// r×1 -> r×c, each row's value repeated.
    BroadcastCols(Var),
    /// 1×c -> r×c.
    BroadcastRows(Var),
    ColSlice(Var, usize, usize),
    ConcatCols(Vec<Var>),
    GatherRows(Var, Vec<usize>),
    /// Sum of consecutive groups of `n` rows: (g·n)×c -> g×c.
    SegmentSum(Var, usize),
    /// Each row repeated `n` times: g×c -> (g·n)×c.
    RepeatRows(Var, usize),
    /// Exclusive cumulative sum down each consecutive group of `n` rows (transmittance).
    SegmentCumsumExcl(Var, usize),
    /// A softplus MLP's value and directional input derivatives, fused ([`fused`]).
    MlpGrad {
        x: Var,
        dx: Vec<Var>,
        params: Vec<(Var, Var)>,
        saved: Box<fused::Saved>,
    },
}

struct Node {
    val: Mat,
    op: Op,
}

/// Records a computation; values are kept for the backward sweep.
#[derive(Default)]
pub struct Tape {
    nodes: Vec<Node>,
}

impl Tape {
    pub fn new() -> Tape {
        Tape { nodes: Vec::new() }
    }
    pub fn len(&self) -> usize {
        self.nodes.len()
    }
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }
    fn push(&mut self, val: Mat, op: Op) -> Var {
        self.nodes.push(Node { val, op });
        Var(self.nodes.len() - 1)
    }
    pub fn val(&self, v: Var) -> &Mat {
        &self.nodes[v.0].val
    }
    /// A leaf: a constant or a parameter (its gradient is reported by `backward`).
    pub fn leaf(&mut self, m: Mat) -> Var {
        self.push(m, Op::Leaf)
    }
    pub fn scalar(&mut self, x: f32) -> Var {
        self.leaf(Mat::scalar(x))
    }

    // ---- forward constructors (backward rules in `backward`, same order) ----
    pub fn matmul(&mut self, a: Var, b: Var) -> Var {
        let v = matmul_ab(self.val(a), self.val(b));
        self.push(v, Op::MatMul(a, b))
    }
    pub fn add_bias(&mut self, x: Var, b: Var) -> Var {
        let (xv, bv) = (self.val(x), self.val(b));
        assert!(
            bv.r == 1 && bv.c == xv.c,
            "add_bias: bias {}x{} for {}x{}",
            bv.r,
            bv.c,
            xv.r,
            xv.c
        );
        let c = xv.c.max(1);
        // Whole rows per task, about one elementwise chunk of them.
        let d = filled(xv.d.len(), (ELEM_CHUNK / c).max(1) * c, |start, out| {
            let x = &xv.d[start..start + out.len()];
            fastmath::dispatch(Elementwise(|| {
                for (orow, xrow) in out.chunks_mut(c).zip(x.chunks(c)) {
                    for ((o, &a), &b) in orow.iter_mut().zip(xrow).zip(&bv.d) {
                        o.write(a + b);
                    }
                }
            }))
        });
        let v = Mat::from_vec(xv.r, xv.c, d);
        self.push(v, Op::AddBias(x, b))
    }
    pub fn add(&mut self, a: Var, b: Var) -> Var {
        let v = self.val(a).zip(self.val(b), |x, y| x + y);
        self.push(v, Op::Add(a, b))
    }
    pub fn sub(&mut self, a: Var, b: Var) -> Var {
        let v = self.val(a).zip(self.val(b), |x, y| x - y);
        self.push(v, Op::Sub(a, b))
    }
    pub fn mul(&mut self, a: Var, b: Var) -> Var {
        let v = self.val(a).zip(self.val(b), |x, y| x * y);
        self.push(v, Op::Mul(a, b))
    }
    pub fn div(&mut self, a: Var, b: Var) -> Var {
        let v = self.val(a).zip(self.val(b), |x, y| x / y);
        self.push(v, Op::Div(a, b))
    }
    pub fn scale(&mut self, a: Var, s: f32) -> Var {
        let v = self.val(a).map(|x| x * s);
        self.push(v, Op::Scale(a, s))
    }
    pub fn add_scalar(&mut self, a: Var, s: f32) -> Var {
        let v = self.val(a).map(|x| x + s);
        self.push(v, Op::AddScalar(a))
    }
    pub fn softplus(&mut self, a: Var) -> Var {
        let v = self.val(a).map(softplus);
        self.push(v, Op::Softplus(a))
    }
    /// softplus(a) and σ(a) from one exponential per element; the softplus node's backward
    /// reads σ from the sigmoid node instead of recomputing it.
    pub fn softplus_sigmoid(&mut self, a: Var) -> (Var, Var) {
        let m = self.val(a);
        let n = m.d.len();
        let (mut sp, mut sg) = (Vec::with_capacity(n), Vec::with_capacity(n));
        sp.spare_capacity_mut()[..n]
            .par_chunks_mut(ELEM_CHUNK)
            .zip(sg.spare_capacity_mut()[..n].par_chunks_mut(ELEM_CHUNK))
            .zip(m.d.par_chunks(ELEM_CHUNK))
            .for_each(|((p, g), x)| fastmath::softplus_sigmoid_into(x, p, g));
        // SAFETY: the chunks cover 0..n of both, and each call wrote all of its chunk's.
        unsafe {
            sp.set_len(n);
            sg.set_len(n);
        }
        let (r, c) = (m.r, m.c);
        let sig = self.push(Mat::from_vec(r, c, sg), Op::Sigmoid(a));
        let spv = self.push(Mat::from_vec(r, c, sp), Op::SoftplusWithSig(a, sig));
        (spv, sig)
    }
    pub fn sigmoid(&mut self, a: Var) -> Var {
        let v = self.val(a).map(sigmoid);
        self.push(v, Op::Sigmoid(a))
    }
    pub fn sin(&mut self, a: Var) -> Var {
        let v = self.val(a).map(f32::sin);
        self.push(v, Op::Sin(a))
    }
    pub fn cos(&mut self, a: Var) -> Var {
        let v = self.val(a).map(f32::cos);
        self.push(v, Op::Cos(a))
    }
    pub fn exp(&mut self, a: Var) -> Var {
        let v = self.val(a).map(f32::exp);
        self.push(v, Op::Exp(a))
    }
    pub fn log(&mut self, a: Var) -> Var {
        let v = self.val(a).map(f32::ln);
        self.push(v, Op::Log(a))
    }
    pub fn sqrt(&mut self, a: Var) -> Var {
        let v = self.val(a).map(f32::sqrt);
        self.push(v, Op::Sqrt(a))
    }
    /// max(0, x): for hinge losses (its second derivative is zero, so never inside a network).
    pub fn relu(&mut self, a: Var) -> Var {
        let v = self.val(a).map(|x| x.max(0.0));
        self.push(v, Op::Relu(a))
    }
    pub fn sum(&mut self, a: Var) -> Var {
        let s: f64 = self.val(a).d.iter().map(|&x| x as f64).sum();
        self.push(Mat::scalar(s as f32), Op::Sum(a))
    }
    pub fn mean(&mut self, a: Var) -> Var {
        let n = self.val(a).d.len().max(1) as f32;
        let s = self.sum(a);
        self.scale(s, 1.0 / n)
    }
    pub fn sum_cols(&mut self, a: Var) -> Var {
        let m = self.val(a);
        let d: Vec<f32> = m.d.chunks(m.c.max(1)).map(|r| r.iter().sum()).collect();
        let r = m.r;
        self.push(Mat::from_vec(r, 1, d), Op::SumCols(a))
    }
    // The layout ops below write each output row from its own inputs, rows in parallel
    // ([`rows_filled`]); a sum over rows runs in row order inside its output row.
    pub fn broadcast_cols(&mut self, a: Var, c: usize) -> Var {
        let m = self.val(a);
        assert_eq!(m.c, 1, "broadcast_cols needs a column");
        let v = rows_filled(m.r, c, |i, o| o.fill(m.d[i]));
        self.push(v, Op::BroadcastCols(a))
    }
    pub fn broadcast_rows(&mut self, a: Var, r: usize) -> Var {
        let m = self.val(a);
        assert_eq!(m.r, 1, "broadcast_rows needs a row");
        let v = rows_filled(r, m.c, |_, o| o.copy_from_slice(&m.d));
        self.push(v, Op::BroadcastRows(a))
    }
    pub fn col_slice(&mut self, a: Var, start: usize, len: usize) -> Var {
        let m = self.val(a);
        assert!(start + len <= m.c, "col_slice out of range");
        let v = rows_filled(m.r, len, |i, o| {
            o.copy_from_slice(&m.d[i * m.c + start..i * m.c + start + len])
        });
        self.push(v, Op::ColSlice(a, start, len))
    }
    pub fn concat_cols(&mut self, parts: &[Var]) -> Var {
        let r = self.val(parts[0]).r;
        let ms: Vec<&Mat> = parts.iter().map(|p| self.val(*p)).collect();
        for m in &ms {
            assert_eq!(m.r, r, "concat_cols: row counts differ");
        }
        let c: usize = ms.iter().map(|m| m.c).sum();
        let v = rows_filled(r, c, |i, o| {
            let mut off = 0;
            for m in &ms {
                o[off..off + m.c].copy_from_slice(&m.d[i * m.c..(i + 1) * m.c]);
                off += m.c;
            }
        });
        self.push(v, Op::ConcatCols(parts.to_vec()))
    }
    pub fn gather_rows(&mut self, a: Var, idx: &[usize]) -> Var {
        let m = self.val(a);
        let v = rows_filled(idx.len(), m.c, |k, o| {
            let i = idx[k];
            o.copy_from_slice(&m.d[i * m.c..(i + 1) * m.c])
        });
        self.push(v, Op::GatherRows(a, idx.to_vec()))
    }
    pub fn segment_sum(&mut self, a: Var, n: usize) -> Var {
        let m = self.val(a);
        assert!(
            n > 0 && m.r.is_multiple_of(n),
            "segment_sum: {} rows in groups of {n}",
            m.r
        );
        let v = rows_filled(m.r / n, m.c, |g, o| {
            for i in g * n..(g + 1) * n {
                for (x, y) in o.iter_mut().zip(&m.d[i * m.c..(i + 1) * m.c]) {
                    *x += y;
                }
            }
        });
        self.push(v, Op::SegmentSum(a, n))
    }
    pub fn repeat_rows(&mut self, a: Var, n: usize) -> Var {
        let m = self.val(a);
        let v = rows_filled(m.r * n, m.c, |i, o| {
            o.copy_from_slice(&m.d[(i / n) * m.c..(i / n + 1) * m.c])
        });
        self.push(v, Op::RepeatRows(a, n))
    }
    pub fn segment_cumsum_excl(&mut self, a: Var, n: usize) -> Var {
        let m = self.val(a);
        assert!(
            n > 0 && m.r.is_multiple_of(n),
            "segment_cumsum_excl: {} rows in groups of {n}",
            m.r
        );
        let v = segment_scan(&m.d, m.r, m.c, n, Scan::Forward);
        self.push(v, Op::SegmentCumsumExcl(a, n))
    }

    /// ψ(x) and tᵏ = ∂ψ/∂x · dxᵏ of the MLP with layers `params` = [(W (in×out), b (1×out))],
    /// softplus between layers and one output: rows × (1 + K) values [ψ, t¹..tᴷ]. Exactly what
    /// [`nn::Mlp::forward_with_tangents`] computes, at about half the work ([`fused`]).
    pub fn mlp_grad(&mut self, x: Var, dx: &[Var], params: &[(Var, Var)]) -> Var {
        let xv = self.val(x);
        let rows = xv.r;
        let (out, saved) = {
            let net = self.net(params);
            assert_eq!(net.sizes[0], xv.c, "mlp_grad: input has {} columns", xv.c);
            assert_eq!(*net.sizes.last().unwrap(), 1, "mlp_grad needs one output");
            let dxs: Vec<&[f32]> = dx
                .iter()
                .map(|d| {
                    let m = self.val(*d);
                    assert!(m.r == rows && m.c == xv.c, "mlp_grad: tangent shape");
                    m.d.as_slice()
                })
                .collect();
            fused::forward(&net, &xv.d, &dxs, rows)
        };
        let op = Op::MlpGrad {
            x,
            dx: dx.to_vec(),
            params: params.to_vec(),
            saved: Box::new(saved),
        };
        self.push(Mat::from_vec(rows, 1 + dx.len(), out), op)
    }
    /// The nodes node `i`'s value is computed from.
    fn operands(&self, i: usize) -> Vec<Var> {
        match &self.nodes[i].op {
            Op::Leaf => Vec::new(),
            Op::MatMul(a, b)
            | Op::AddBias(a, b)
            | Op::Add(a, b)
            | Op::Sub(a, b)
            | Op::Mul(a, b)
            | Op::Div(a, b)
            | Op::SoftplusWithSig(a, b) => vec![*a, *b],
            Op::Scale(a, _)
            | Op::AddScalar(a)
            | Op::Softplus(a)
            | Op::Sigmoid(a)
            | Op::Sin(a)
            | Op::Cos(a)
            | Op::Exp(a)
            | Op::Log(a)
            | Op::Sqrt(a)
            | Op::Relu(a)
            | Op::Sum(a)
            | Op::SumCols(a)
            | Op::BroadcastCols(a)
            | Op::BroadcastRows(a)
            | Op::ColSlice(a, _, _)
            | Op::GatherRows(a, _)
            | Op::SegmentSum(a, _)
            | Op::RepeatRows(a, _)
            | Op::SegmentCumsumExcl(a, _) => vec![*a],
            Op::ConcatCols(parts) => parts.clone(),
            Op::MlpGrad { x, dx, params, .. } => std::iter::once(*x)
                .chain(dx.iter().copied())
                .chain(params.iter().flat_map(|&(w, b)| [w, b]))
                .collect(),
        }
    }
    fn net(&self, params: &[(Var, Var)]) -> fused::Net<'_> {
        assert!(!params.is_empty(), "mlp_grad needs a layer");
        let mut sizes = vec![self.val(params[0].0).r];
        for (l, &(w, b)) in params.iter().enumerate() {
            let (wv, bv) = (self.val(w), self.val(b));
            assert_eq!(wv.r, sizes[l], "mlp_grad: layer {l} weight rows");
            assert!(bv.r == 1 && bv.c == wv.c, "mlp_grad: layer {l} bias shape");
            sizes.push(wv.c);
        }
        fused::Net::new(
            sizes,
            params.iter().map(|p| self.val(p.0).d.as_slice()).collect(),
            params.iter().map(|p| self.val(p.1).d.as_slice()).collect(),
        )
    }
}

/// softplus(x) = ln(1 + eˣ), computed stably as max(x, 0) + ln(1 + e^−|x|) by the vectorisable
/// [`fastmath`] routines (the fused op uses the same, so both paths agree to the bit here).
#[inline]
pub fn softplus(x: f32) -> f32 {
    fastmath::softplus_sigmoid(x).0
}
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    fastmath::sigmoid(x)
}

pub struct Grads(Vec<Option<Mat>>);

impl Grads {
    /// The gradient of leaf `v` (None when the loss does not depend on it). Gradients of inner
    /// nodes are consumed by the sweep.
    pub fn get(&self, v: Var) -> Option<&Mat> {
        self.0.get(v.0).and_then(|g| g.as_ref())
    }
    /// The gradients of the leaves `vars` bound from `mats` (as [`nn::ParamSet::bind`] does), in
    /// order: zeros shaped like the leaf where the loss does not reach it.
    pub fn of_leaves(&self, vars: &[Var], mats: &[Mat]) -> Vec<Mat> {
        vars.iter()
            .zip(mats)
            .map(|(v, m)| {
                self.get(*v)
                    .cloned()
                    .unwrap_or_else(|| Mat::zeros(m.r, m.c))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elementwise_ops_over_several_chunks_equal_the_scalar_functions_bit_for_bit() {
        // Two whole chunks and a ragged third: every element written, by the vectorised loop,
        // with the bits of the scalar function (no fused multiply-add, no reordering).
        let n = 2 * ELEM_CHUNK + 77;
        let x: Vec<f32> = (0..n)
            .map(|i| (i as f32 * 0.618_034).sin() * 40.0)
            .collect();
        let y: Vec<f32> = (0..n)
            .map(|i| 0.5 + (i as f32 * 0.414_214).cos().abs())
            .collect();
        let mut t = Tape::new();
        let a = t.leaf(Mat::from_vec(1, n, x.clone()));
        let b = t.leaf(Mat::from_vec(1, n, y.clone()));
        let sp = t.softplus(a);
        let sg = t.sigmoid(a);
        let (sp2, sg2) = t.softplus_sigmoid(a);
        let q = t.div(a, b);
        let s = t.scale(a, 0.3);
        // (op, its node, the scalar function of (x, y) it must equal).
        type Scalar<'a> = &'a dyn Fn(f32, f32) -> f32;
        let expected: [(&str, Var, Scalar); 6] = [
            ("softplus", sp, &|x, _| softplus(x)),
            ("sigmoid", sg, &|x, _| sigmoid(x)),
            ("fused softplus", sp2, &|x, _| softplus(x)),
            ("fused sigmoid", sg2, &|x, _| sigmoid(x)),
            ("div", q, &|x, y| x / y),
            ("scale", s, &|x, _| x * 0.3),
        ];
        for (name, v, f) in expected {
            for i in 0..n {
                let want = f(x[i], y[i]);
                assert_eq!(t.val(v).d[i].to_bits(), want.to_bits(), "{name} at {i}");
            }
        }
    }
}
