//! Products on AVX-512 in 6-row × 64-column register tiles, every element the same one chain
//! of fused multiply-adds from zero over k in order that faer computes — so the path changes
//! the speed and not a bit (tested against that chain written out, in `super::tests`).
//!
//! Why not faer here: its AVX-512 kernel computes 96 of our destination's columns at a time,
//! and the fused op's widths (64, 256, 512) leave remainders of 64 and 32 that its narrower
//! kernels take at well below its peak (in `perf` of a W = 256 step, faer's m64 and m32
//! kernels had as many samples as its m96 one). A tile of 64 columns divides every width the
//! networks use; 6 rows × 4 vectors is 24 accumulators, with B's 4 vectors and one broadcast
//! of A in the other 8 of the 32 registers. B is copied into a contiguous k × 64 panel (read
//! from wherever its layout keeps it), A is read in place either way: its 6 rows' element q
//! is a broadcast, from 6 rows of A or from one row of Aᵀ.

use std::arch::x86_64::*;
use std::cell::RefCell;

/// Rows of the destination per register tile.
const MR: usize = 6;
/// Columns of the destination per panel: 4 vectors of 16 lanes.
const NR: usize = 64;
const LANES: usize = 16;

thread_local! {
    /// B's panel, kept per thread between products (grown, never shrunk).
    static PANEL: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Whether this CPU runs [`product`].
pub(super) fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

/// How one operand is read: element (i, q) of op(X) at `x[i·row + q·col]`.
#[derive(Clone, Copy)]
pub(super) struct Strides {
    pub row: usize,
    pub col: usize,
}

/// Where a product's op(B) comes from.
pub(super) enum Source<'a> {
    /// Read through its strides (packed per product where it is not a panel already).
    Strided(&'a [f32], Strides),
    /// Packed beforehand.
    Packed(&'a Panels),
}

/// op(B) (k × n) as its 64-column panels one after the other, each k × 64 row-major: for a
/// B that many products read (a layer's weights, read by every row block).
pub(crate) struct Panels {
    k: usize,
    n: usize,
    data: Vec<f32>,
}

impl Panels {
    pub(super) fn new(b: &[f32], sb: Strides, k: usize, n: usize) -> Panels {
        check(b, sb, k, n, "B");
        let mut data = vec![0f32; n.div_ceil(NR) * k * NR];
        for (j0, panel) in (0..n).step_by(NR).zip(data.chunks_exact_mut(k * NR)) {
            pack(panel, b, sb, k, j0, NR.min(n - j0));
        }
        Panels { k, n, data }
    }
}

/// Panics unless element (r − 1, c − 1) of a matrix read through `s` lies within `x`.
fn check(x: &[f32], s: Strides, r: usize, c: usize, what: &str) {
    if r > 0 && c > 0 {
        let last = (r - 1) * s.row + (c - 1) * s.col;
        assert!(last < x.len(), "avx512::product: {what} too short");
    }
}

/// dst (m × n row-major) = op(A) · op(B), or dst += it with `add`; op(A) is m × k, read
/// through its [`Strides`], op(B) k × n from `b`.
///
/// # Safety
/// `dst` must address m·n floats of one allocation, valid for writes and not aliased; they
/// are read only with `add` (else they need not be initialised).
///
/// # Panics
/// If an operand is too short for its strides, or packed panels are of another shape.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn product(
    dst: *mut f32,
    a: &[f32],
    sa: Strides,
    b: Source,
    m: usize,
    k: usize,
    n: usize,
    add: bool,
) {
    assert!(available(), "avx512::product on a CPU without AVX-512");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !add {
            // SAFETY: as the caller promises.
            unsafe { std::ptr::write_bytes(dst, 0, m * n) };
        }
        return;
    }
    check(a, sa, m, k, "A");
    match b {
        Source::Strided(b, sb) => {
            check(b, sb, k, n, "B");
            PANEL.with_borrow_mut(|panel| {
                if panel.len() < k * NR {
                    panel.resize(k * NR, 0.0);
                }
                for j0 in (0..n).step_by(NR) {
                    let w = NR.min(n - j0);
                    // B 64 columns wide, row-major, is its own panel: read in place.
                    let p = if sb.col == 1 && sb.row == NR && w == NR {
                        &b[j0..]
                    } else {
                        pack(panel, b, sb, k, j0, w);
                        &panel[..]
                    };
                    // SAFETY: AVX-512F was detected above; every tile's reads lie within a
                    // and p by the checks and within dst by the caller's promise (rows below
                    // m, columns below n, q below k).
                    unsafe { panel_rows(dst, a, sa, p, m, k, n, j0, w, add) };
                }
            });
        }
        Source::Packed(panels) => {
            assert!(
                panels.k == k && panels.n == n,
                "avx512::product: panels of {}×{} for a product of {k}×{n}",
                panels.k,
                panels.n
            );
            for (j0, p) in (0..n).step_by(NR).zip(panels.data.chunks_exact(k * NR)) {
                // SAFETY: as above.
                unsafe { panel_rows(dst, a, sa, p, m, k, n, j0, NR.min(n - j0), add) };
            }
        }
    }
}

/// `panel[q·64 + c]` = op(B)[q][j0 + c] for c < w (the columns past w are never stored).
fn pack(panel: &mut [f32], b: &[f32], sb: Strides, k: usize, j0: usize, w: usize) {
    if sb.col == 1 {
        for (q, row) in panel.chunks_exact_mut(NR).enumerate().take(k) {
            let at = q * sb.row + j0;
            row[..w].copy_from_slice(&b[at..at + w]);
        }
    } else if sb.row == 1 && sb.col == k && w == NR {
        // Bᵀ stored n × k: its rows j0..j0 + 64, transposed, are the panel.
        super::transpose_into(&b[j0 * k..(j0 + w) * k], w, k, &mut panel[..k * NR]);
    } else {
        // Column j0 + c of op(B) is a run of B's storage at stride sb.row.
        for c in 0..w {
            let col = &b[(j0 + c) * sb.col..];
            for q in 0..k {
                panel[q * NR + c] = col[q * sb.row];
            }
        }
    }
}

/// Every row tile of one panel of columns j0..j0 + w.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn panel_rows(
    d: *mut f32,
    a: &[f32],
    sa: Strides,
    panel: &[f32],
    m: usize,
    k: usize,
    n: usize,
    j0: usize,
    w: usize,
    add: bool,
) {
    let vectors = w.div_ceil(LANES);
    let tail = w - (vectors - 1) * LANES;
    let mask: __mmask16 = if tail == LANES {
        0xffff
    } else {
        (1u16 << tail) - 1
    };
    let p = panel.as_ptr();
    for i0 in (0..m).step_by(MR) {
        let rows = MR.min(m - i0);
        let t = Tile {
            dst: d.add(i0 * n + j0),
            ldd: n,
            a: a.as_ptr().add(i0 * sa.row),
            sa,
            panel: p,
            k,
            mask,
            add,
        };
        // SAFETY: as the caller promises, for this tile's rows.
        unsafe {
            match rows {
                6 => t.run_rows::<6>(vectors),
                5 => t.run_rows::<5>(vectors),
                4 => t.run_rows::<4>(vectors),
                3 => t.run_rows::<3>(vectors),
                2 => t.run_rows::<2>(vectors),
                _ => t.run_rows::<1>(vectors),
            }
        }
    }
}

/// One register tile: R rows × V vectors of the destination, the last vector stored through
/// `mask`.
struct Tile {
    dst: *mut f32,
    ldd: usize,
    a: *const f32,
    sa: Strides,
    panel: *const f32,
    k: usize,
    mask: __mmask16,
    add: bool,
}

impl Tile {
    /// [`Tile::run`] with R rows and `vectors` (1 to 4) vectors.
    #[inline(always)]
    unsafe fn run_rows<const R: usize>(&self, vectors: usize) {
        // SAFETY: as the caller promises.
        unsafe {
            match vectors {
                4 => self.run::<R, 4>(),
                3 => self.run::<R, 3>(),
                2 => self.run::<R, 2>(),
                _ => self.run::<R, 1>(),
            }
        }
    }

    /// acc = 0; acc = fma(A[r][q], B[q][c], acc) for q = 0, 1, …, k − 1; dst = acc or dst + acc.
    #[inline(always)]
    unsafe fn run<const R: usize, const V: usize>(&self) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        let (mut aq, mut bq) = (self.a, self.panel);
        for _ in 0..self.k {
            let mut bv = [_mm512_setzero_ps(); V];
            for (v, x) in bv.iter_mut().enumerate() {
                *x = _mm512_loadu_ps(bq.add(v * LANES));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*aq.add(r * self.sa.row));
                for (x, &b) in row.iter_mut().zip(&bv) {
                    *x = _mm512_fmadd_ps(av, b, *x);
                }
            }
            aq = aq.add(self.sa.col);
            bq = bq.add(NR);
        }
        for (r, row) in acc.iter().enumerate() {
            let out = self.dst.add(r * self.ldd);
            for (v, &x) in row.iter().enumerate() {
                let at = out.add(v * LANES);
                let mask = if v + 1 == V { self.mask } else { 0xffff };
                let x = if self.add {
                    _mm512_add_ps(_mm512_maskz_loadu_ps(mask, at), x)
                } else {
                    x
                };
                _mm512_mask_storeu_ps(at, mask, x);
            }
        }
    }
}
