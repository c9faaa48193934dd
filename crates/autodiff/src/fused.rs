//! A fused, hand-derived op for the one network shape whose *input gradient* enters the loss: a
//! softplus MLP with one output. Forward: ψ(x) and the directional derivatives
//! tᵏ = ∂ψ/∂x · dxᵏ; backward: the adjoints of x, of every dxᵏ and of every weight, second
//! derivatives included. The generic path ([`crate::nn::Mlp::forward_with_tangents`]) carries
//! one tangent per direction through every layer (4 products per layer forward, 8 back); this
//! op takes ∂ψ/∂x by one reverse sweep inside the forward (2 products) and differentiates that
//! sweep by hand (4 more) — the work PyTorch's double backward does — with the elementwise
//! steps fused per row block and vectorised ([`crate::fastmath`]). Tests check it against the
//! generic tape and finite differences.
//!
//! Notation (rows are points, y = x W + b): h₀ = x; z_l = h_l W_l + b_l, h_{l+1} = sp(z_l),
//! s_l = σ(z_l) for the hidden layers l < L−1; ψ = h_{L−1} W_{L−1} + b_{L−1}. Input gradient:
//! g_{L−1} = W_{L−1}ᵀ (broadcast), u_l = s_l ⊙ g_{l+1}, g_l = u_l W_lᵀ, so ∂ψ/∂x = g₀.
//!
//! Determinism: rows are split into fixed blocks of [`crate::BLOCK`]; each block's products
//! run on one thread and the weight-gradient partials are summed in block order.

use crate::fastmath::{biased_softplus_sigmoid_slices, dispatch, Kernel};
use crate::{mm, mm_new_packed, Accumulate, Layout, PackedB, BLOCK};
use rayon::prelude::*;

/// What one row block keeps from the forward for the backward.
#[derive(Debug, Clone)]
pub(crate) struct BlockSaved {
    rows: usize,
    /// h_l for l = 1..L−1 (h₀ is the input).
    h: Vec<Vec<f32>>,
    /// s_l = σ(z_l) for the hidden layers.
    s: Vec<Vec<f32>>,
    /// g_l for l = 0..L−1 (g₀ = ∂ψ/∂x).
    g: Vec<Vec<f32>>,
    /// u_l = s_l ⊙ g_{l+1} for the hidden layers (kept: the backward multiplies by it again).
    u: Vec<Vec<f32>>,
}

#[derive(Debug, Clone)]
pub(crate) struct Saved {
    blocks: Vec<BlockSaved>,
}

/// The network as slices: `w[l]` is sizes[l] × sizes[l+1] row-major, `b[l]` has sizes[l+1];
/// each W_l and W_lᵀ packed once for the products of every row block.
pub(crate) struct Net<'a> {
    pub sizes: Vec<usize>,
    pub w: Vec<&'a [f32]>,
    pub b: Vec<&'a [f32]>,
    /// W_l as it is, and W_lᵀ.
    packed: Vec<[PackedB<'a>; 2]>,
}

impl<'a> Net<'a> {
    pub(crate) fn new(sizes: Vec<usize>, w: Vec<&'a [f32]>, b: Vec<&'a [f32]>) -> Net<'a> {
        let packed = w
            .iter()
            .enumerate()
            .map(|(l, w)| {
                let (r, c) = (sizes[l], sizes[l + 1]);
                [
                    PackedB::new(w, r, c, Layout::AsIs),
                    PackedB::new(w, r, c, Layout::Transposed),
                ]
            })
            .collect();
        Net {
            sizes,
            w,
            b,
            packed,
        }
    }
}

/// Gradients of one call's inputs.
pub(crate) struct Adjoints {
    pub x: Vec<f32>,
    pub dx: Vec<Vec<f32>>,
    pub w: Vec<Vec<f32>>,
    pub b: Vec<Vec<f32>>,
}

fn rows_of(v: &[f32], r0: usize, rows: usize, c: usize) -> &[f32] {
    &v[r0 * c..(r0 + rows) * c]
}

struct Forward<'a> {
    net: &'a Net<'a>,
    x: &'a [f32],
    dx: Vec<&'a [f32]>,
    rows: usize,
    out: &'a mut [f32],
}

impl Kernel for Forward<'_> {
    type Out = BlockSaved;
    #[inline(always)]
    fn run(self) -> BlockSaved {
        let Forward {
            net,
            x,
            dx,
            rows,
            out,
        } = self;
        let n = net.sizes.len() - 1;
        let mut h: Vec<Vec<f32>> = Vec::with_capacity(n);
        let mut s: Vec<Vec<f32>> = Vec::with_capacity(n);
        for l in 0..n {
            let input: &[f32] = if l == 0 { x } else { &h[l - 1] };
            let z = times_w(net, l, input, rows, Layout::AsIs);
            if l + 1 == n {
                for (r, o) in out.chunks_mut(1 + dx.len()).enumerate() {
                    o[0] = z[r] + net.b[l][0];
                }
            } else {
                let (sp, sg) = biased_softplus_sigmoid(&z, net.b[l]);
                h.push(sp);
                s.push(sg);
            }
        }
        // The input gradient, top down.
        let top = net.sizes[n - 1];
        let mut g: Vec<Vec<f32>> = vec![Vec::new(); n];
        let mut gl = Vec::with_capacity(rows * top);
        for _ in 0..rows {
            gl.extend_from_slice(net.w[n - 1]);
        }
        g[n - 1] = gl;
        let mut u: Vec<Vec<f32>> = vec![Vec::new(); n - 1];
        for l in (0..n - 1).rev() {
            u[l] = s[l].iter().zip(&g[l + 1]).map(|(a, b)| a * b).collect();
            g[l] = times_w(net, l, &u[l], rows, Layout::Transposed);
        }
        let d0 = net.sizes[0];
        for (k, d) in dx.iter().enumerate() {
            for (r, o) in out.chunks_mut(1 + dx.len()).enumerate() {
                let (gr, dr) = (&g[0][r * d0..(r + 1) * d0], &d[r * d0..(r + 1) * d0]);
                let mut acc = 0f32;
                for (a, b) in gr.iter().zip(dr) {
                    acc += a * b;
                }
                o[1 + k] = acc;
            }
        }
        BlockSaved { rows, h, s, g, u }
    }
}

struct Backward<'a> {
    net: &'a Net<'a>,
    x: &'a [f32],
    dx: Vec<&'a [f32]>,
    saved: &'a BlockSaved,
    /// rows × (1 + K): the adjoints of ψ and of each tᵏ.
    adj: &'a [f32],
    /// Whether the adjoints of x and of every dxᵏ are wanted (else only the weights').
    inputs: bool,
}

impl Kernel for Backward<'_> {
    type Out = Adjoints;
    #[inline(always)]
    fn run(self) -> Adjoints {
        let Backward {
            net,
            x,
            dx,
            saved,
            adj,
            inputs,
        } = self;
        let (rows, kk) = (saved.rows, dx.len());
        let n = net.sizes.len() - 1;
        let stride = 1 + kk;
        let mut dw: Vec<Vec<f32>> = (0..n)
            .map(|l| vec![0f32; net.sizes[l] * net.sizes[l + 1]])
            .collect();
        let mut db: Vec<Vec<f32>> = (0..n).map(|l| vec![0f32; net.sizes[l + 1]]).collect();
        let (gbar, ddx) = tangent_adjoints(net, &dx, saved, adj, inputs);
        let (gbar, mut zbar) = through_gradient_sweep(net, saved, gbar, &mut dw);
        // g_{L−1} is W_{L−1}ᵀ on every row.
        let top = net.sizes[n - 1];
        for row in gbar.chunks(top) {
            for (a, b) in dw[n - 1].iter_mut().zip(row) {
                *a += b;
            }
        }
        // Through the forward, top down.
        let psibar: Vec<f32> = (0..rows).map(|r| adj[r * stride]).collect();
        let h_top: &[f32] = if n == 1 { x } else { &saved.h[n - 2] };
        mm(
            &mut dw[n - 1],
            h_top,
            rows,
            top,
            &psibar,
            1,
            Layout::Transposed,
            Layout::AsIs,
            Accumulate::Add,
        );
        db[n - 1][0] = psibar.iter().sum();
        let mut hbar = Vec::with_capacity(rows * top);
        for &p in &psibar {
            hbar.extend(net.w[n - 1].iter().map(|w| p * w));
        }
        for l in (0..n - 1).rev() {
            hbar = through_layer(
                net,
                x,
                saved,
                l,
                &mut zbar[l],
                &hbar,
                &mut dw[l],
                &mut db[l],
                l > 0 || inputs,
            );
        }
        Adjoints {
            x: hbar,
            dx: ddx,
            w: dw,
            b: db,
        }
    }
}

/// h = softplus(z + b) and s = σ(z + b) of each row of `z` (b broadcast down the rows), each
/// written once.
#[inline(always)]
fn biased_softplus_sigmoid(z: &[f32], b: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let n = z.len();
    let (mut h, mut s) = (Vec::with_capacity(n), Vec::with_capacity(n));
    biased_softplus_sigmoid_slices(
        z,
        b,
        &mut h.spare_capacity_mut()[..n],
        &mut s.spare_capacity_mut()[..n],
    );
    // SAFETY: the rows cover all n elements of both, each written once above.
    unsafe {
        h.set_len(n);
        s.set_len(n);
    }
    (h, s)
}

/// `a` times layer `l`'s weights W_l (sizes[l] × sizes[l + 1]) as `op` reads them: `a` is
/// rows × sizes[l] for W_l itself, rows × sizes[l + 1] for W_lᵀ.
#[inline(always)]
fn times_w(net: &Net, l: usize, a: &[f32], rows: usize, op: Layout) -> Vec<f32> {
    let k = match op {
        Layout::AsIs => net.sizes[l],
        Layout::Transposed => net.sizes[l + 1],
    };
    let packed = &net.packed[l][usize::from(op == Layout::Transposed)];
    mm_new_packed(a, rows, k, Layout::AsIs, packed)
}

/// ḡ₀ = Σ_k t̄ᵏ dxᵏ, and with `inputs` the adjoint of each dxᵏ, t̄ᵏ g₀ (t̄ᵏ: column 1 + k of
/// `adj`).
#[inline(always)]
fn tangent_adjoints(
    net: &Net,
    dx: &[&[f32]],
    saved: &BlockSaved,
    adj: &[f32],
    inputs: bool,
) -> (Vec<f32>, Vec<Vec<f32>>) {
    let (rows, kk) = (saved.rows, dx.len());
    let d0 = net.sizes[0];
    let stride = 1 + kk;
    let mut gbar = vec![0f32; rows * d0];
    let mut ddx = Vec::with_capacity(kk);
    for (k, d) in dx.iter().enumerate() {
        let mut dd = Vec::with_capacity(rows * d0);
        for r in 0..rows {
            let t = adj[r * stride + 1 + k];
            let sl = r * d0..(r + 1) * d0;
            for (gb, &dv) in gbar[sl.clone()].iter_mut().zip(&d[sl.clone()]) {
                *gb += t * dv;
            }
            if inputs {
                dd.extend(saved.g[0][sl].iter().map(|&gv| t * gv));
            }
        }
        if inputs {
            ddx.push(dd);
        }
    }
    (gbar, ddx)
}

/// Through the gradient sweep, bottom up: g_l = u_l W_lᵀ, u_l = s_l ⊙ g_{l+1}. From ḡ₀, adds
/// each layer's share to `dw` and returns ḡ at the top and every z̄_l so far.
#[inline(always)]
fn through_gradient_sweep(
    net: &Net,
    saved: &BlockSaved,
    mut gbar: Vec<f32>,
    dw: &mut [Vec<f32>],
) -> (Vec<f32>, Vec<Vec<f32>>) {
    let rows = saved.rows;
    let n = net.sizes.len() - 1;
    let mut zbar: Vec<Vec<f32>> = Vec::with_capacity(n.saturating_sub(1));
    for l in 0..n - 1 {
        let (din, dout) = (net.sizes[l], net.sizes[l + 1]);
        let (s, g_up, u) = (&saved.s[l], &saved.g[l + 1], &saved.u[l]);
        let mut ubar = times_w(net, l, &gbar, rows, Layout::AsIs);
        mm(
            &mut dw[l],
            &gbar,
            rows,
            din,
            u,
            dout,
            Layout::Transposed,
            Layout::AsIs,
            Accumulate::Add,
        );
        // ḡ_{l+1} = s_l ⊙ ū_l; z̄_l = g_{l+1} ⊙ ū_l ⊙ σ'(z_l), σ' = s(1 − s); one pass.
        let zb: Vec<f32> = ubar
            .iter_mut()
            .zip(s)
            .zip(g_up)
            .map(|((ub, &sv), &gu)| {
                let z = gu * *ub * (sv * (1.0 - sv));
                *ub *= sv;
                z
            })
            .collect();
        gbar = ubar;
        zbar.push(zb);
    }
    (gbar, zbar)
}

/// Through forward layer `l`, top down: z̄_l gains h̄ ⊙ s_l; W_l's and b_l's adjoints gain
/// their share; returns h̄ of the layer's input if `input_wanted` (else nothing).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn through_layer(
    net: &Net,
    x: &[f32],
    saved: &BlockSaved,
    l: usize,
    zb: &mut [f32],
    hbar: &[f32],
    dw: &mut [f32],
    db: &mut [f32],
    input_wanted: bool,
) -> Vec<f32> {
    let rows = saved.rows;
    let (din, dout) = (net.sizes[l], net.sizes[l + 1]);
    // z̄_l += h̄ ⊙ s_l, and b_l's adjoint gains each row of it in row order; one pass.
    for ((zr, hr), sr) in zb
        .chunks_mut(dout)
        .zip(hbar.chunks(dout))
        .zip(saved.s[l].chunks(dout))
    {
        for (((z, hb), sv), d) in zr.iter_mut().zip(hr).zip(sr).zip(db.iter_mut()) {
            *z += hb * sv;
            *d += *z;
        }
    }
    let input: &[f32] = if l == 0 { x } else { &saved.h[l - 1] };
    mm(
        dw,
        input,
        rows,
        din,
        zb,
        dout,
        Layout::Transposed,
        Layout::AsIs,
        Accumulate::Add,
    );
    if !input_wanted {
        return Vec::new();
    }
    times_w(net, l, zb, rows, Layout::Transposed)
}

/// Forward over all rows: returns rows × (1 + K) values [ψ, t¹..tᴷ] and what the backward needs.
pub(crate) fn forward(net: &Net, x: &[f32], dx: &[&[f32]], rows: usize) -> (Vec<f32>, Saved) {
    let stride = 1 + dx.len();
    let d0 = net.sizes[0];
    let mut out = vec![0f32; rows * stride];
    let blocks: Vec<BlockSaved> = out
        .par_chunks_mut(BLOCK * stride)
        .enumerate()
        .map(|(bi, o)| {
            let r0 = bi * BLOCK;
            let nr = o.len() / stride;
            dispatch(Forward {
                net,
                x: rows_of(x, r0, nr, d0),
                dx: dx.iter().map(|d| rows_of(d, r0, nr, d0)).collect(),
                rows: nr,
                out: o,
            })
        })
        .collect();
    (out, Saved { blocks })
}

/// Backward over all rows given the adjoint of the forward's output; the adjoints of x and dx
/// only with `inputs` (else empty).
pub(crate) fn backward(
    net: &Net,
    x: &[f32],
    dx: &[&[f32]],
    saved: &Saved,
    adj: &[f32],
    inputs: bool,
) -> Adjoints {
    let stride = 1 + dx.len();
    let d0 = net.sizes[0];
    let parts: Vec<Adjoints> = saved
        .blocks
        .par_iter()
        .enumerate()
        .map(|(bi, bs)| {
            let r0 = bi * BLOCK;
            dispatch(Backward {
                net,
                x: rows_of(x, r0, bs.rows, d0),
                dx: dx.iter().map(|d| rows_of(d, r0, bs.rows, d0)).collect(),
                saved: bs,
                adj: rows_of(adj, r0, bs.rows, stride),
                inputs,
            })
        })
        .collect();
    let n = net.sizes.len() - 1;
    Adjoints {
        x: if inputs {
            in_block_order(&parts, x.len(), d0, |p| &p.x)
        } else {
            Vec::new()
        },
        dx: (0..if inputs { dx.len() } else { 0 })
            .map(|k| in_block_order(&parts, x.len(), d0, |p| &p.dx[k]))
            .collect(),
        w: (0..n)
            .map(|l| sum_in_block_order(&parts, net.sizes[l] * net.sizes[l + 1], |p| &p.w[l]))
            .collect(),
        b: (0..n)
            .map(|l| sum_in_block_order(&parts, net.sizes[l + 1], |p| &p.b[l]))
            .collect(),
    }
}

/// The blocks' `part`s (each its block's rows × `width` floats) one after the other, `len`
/// floats in all: copied in parallel, one block to a task (on the calling thread alone this
/// was 2–3 % of a step's time with the workers idle).
fn in_block_order(
    parts: &[Adjoints],
    len: usize,
    width: usize,
    part: impl Fn(&Adjoints) -> &Vec<f32> + Sync,
) -> Vec<f32> {
    let mut out = vec![0f32; len];
    out.par_chunks_mut(BLOCK * width)
        .zip(parts.par_iter())
        .for_each(|(o, p)| o.copy_from_slice(part(p)));
    out
}

/// Σ over the blocks' `part`s (each `len` floats), every element summed from the first block to
/// the last whatever the thread count: elements in parallel, blocks in order within each.
fn sum_in_block_order(
    parts: &[Adjoints],
    len: usize,
    part: impl Fn(&Adjoints) -> &Vec<f32> + Sync,
) -> Vec<f32> {
    const CHUNK: usize = 1 << 14;
    let mut out = vec![0f32; len];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, o)| {
        let (at, n) = (c * CHUNK, o.len());
        let mut blocks = parts.iter().map(&part);
        if let Some(first) = blocks.next() {
            o.copy_from_slice(&first[at..at + n]);
        }
        for p in blocks {
            for (a, b) in o.iter_mut().zip(&p[at..at + n]) {
                *a += b;
            }
        }
    });
    out
}
