//! The one entry point for matrix products: row-major slices in, our AVX-512 tiles or faer's
//! kernels underneath.
//!
//! Where the CPU has AVX-512 the products run on [`avx512`]'s register tiles (6 rows × 64
//! columns): faer's AVX-512 kernel computes 96 destination columns at a time, so the ψ widths
//! (64, 256, 512) ran with 64- and 32-wide remainders; and the tiles read a transposed operand
//! in place, pack a layer's weights once per call ([`PackedB`]) and read a 64-wide right
//! operand as it is stored. Elsewhere faer's kernels run near the FMA peak when the left
//! operand is read as it is stored (512³ on one AMD EPYC core: 93–96 GFLOP/s of 101), but at
//! about 70 when it is read transposed — the weight gradients Xᵀ·Ȳ, two of the fused op's six
//! products per layer; such an operand is copied into its transpose first and multiplied as
//! it is stored. On every path each element is dst (+)= one chain of fused multiply-adds from
//! zero over k in order, whichever way an operand is read, so the tiles, the copy and the
//! column pieces on AVX2 ([`column_piece`]) change the speed and not a bit (tested below
//! against that chain written out, and the tiles against faer).

#[cfg(target_arch = "x86_64")]
mod avx512;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use std::cell::RefCell;

/// Rows per block for matrix products: fixed, so the summation order never depends on threads.
pub(crate) const BLOCK: usize = 512;

/// How [`mm`] reads an operand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Layout {
    AsIs,
    /// The operand's transpose (the row-major slice is read column by column).
    Transposed,
}

/// Whether [`mm`] overwrites its destination or adds to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Accumulate {
    Replace,
    Add,
}

/// Below this many output columns a transposed left operand is read in place: the copy would
/// not pay for itself, and a one-column product is faer's matrix–vector path, whose reduction
/// order is its own.
const COPY_MIN_COLS: usize = 16;

thread_local! {
    /// The transposed copy of a left operand, kept per thread between products.
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// dst (m×n) = op(A) · op(B), or dst += op(A) · op(B); op(X) is X or Xᵀ by its [`Layout`].
/// Row-major views; one thread (callers parallelise over fixed row blocks).
#[allow(clippy::too_many_arguments)]
pub(crate) fn mm(
    dst: &mut [f32],
    a: &[f32],
    ar: usize,
    ac: usize,
    b: &[f32],
    bc: usize,
    op_a: Layout,
    op_b: Layout,
    acc: Accumulate,
) {
    let shape = Shape::of(ar, ac, b, bc, op_a, op_b);
    let len = shape.m * shape.n;
    // Exactly m·n where faer multiplies (its slice views asserted that), at least m·n else.
    if len > 0 && shape.k > 0 {
        assert_eq!(dst.len(), len, "mm: destination of another size");
    }
    assert!(dst.len() >= len, "mm: destination too short");
    // SAFETY: dst holds m·n initialised floats, row-major.
    unsafe { product(dst.as_mut_ptr(), a, ar, ac, b, bc, &shape, op_a, op_b, acc) };
}

/// A new row-major m×n destination holding op(A) · op(B), written once: faer's `Replace` does
/// not read what it overwrites (its documented contract), so the buffer is never zeroed first
/// (zeroing it was about 2 % of a training step at ψ width 256).
pub(crate) fn mm_new(
    a: &[f32],
    ar: usize,
    ac: usize,
    b: &[f32],
    bc: usize,
    op_a: Layout,
    op_b: Layout,
) -> Vec<f32> {
    let shape = Shape::of(ar, ac, b, bc, op_a, op_b);
    let len = shape.m * shape.n;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    if len > 0 {
        // SAFETY: out's capacity holds the m·n floats; a replacing product writes every one
        // of them and reads none.
        unsafe {
            product(
                out.as_mut_ptr(),
                a,
                ar,
                ac,
                b,
                bc,
                &shape,
                op_a,
                op_b,
                Accumulate::Replace,
            )
        };
    }
    // SAFETY: all len elements were written above.
    unsafe { out.set_len(len) };
    out
}

/// The sizes of op(A) · op(B): m × k times k × n.
#[derive(Clone, Copy)]
struct Shape {
    m: usize,
    k: usize,
    n: usize,
    /// B's row count as it is stored.
    br: usize,
}

impl Shape {
    fn of(ar: usize, ac: usize, b: &[f32], bc: usize, op_a: Layout, op_b: Layout) -> Shape {
        let (m, k) = if op_a == Layout::Transposed {
            (ac, ar)
        } else {
            (ar, ac)
        };
        // B is k×bc as it is stored, or n×bc read transposed (then n is its row count).
        let br = match op_b {
            Layout::AsIs => k,
            Layout::Transposed => b.len() / bc.max(1),
        };
        let n = if op_b == Layout::Transposed { br } else { bc };
        Shape { m, k, n, br }
    }
}

/// A row-major m×n view of `ptr` for faer.
///
/// # Safety
/// `ptr` must address m·n floats of one allocation, valid for writes, and not aliased for the
/// view's life; faer reads them only where the caller's `Accumulate::Add` asks it to.
unsafe fn row_major_mut<'a>(ptr: *mut f32, m: usize, n: usize) -> MatMut<'a, f32> {
    // SAFETY: as the caller promises.
    unsafe { MatMut::from_raw_parts_mut(ptr, m, n, n as isize, 1) }
}

/// dst (+)= op(A) · op(B), dst m×n row-major as `shape` says: by the AVX-512 tiles where the
/// CPU has them and the product has several rows, columns and terms, else by faer.
///
/// # Safety
/// `dst` must address m·n floats of one allocation, valid for writes and not aliased; they
/// are read only with `Accumulate::Add` (else they need not be initialised: faer's `Replace`
/// and the tiles write every one and read none, and faer's views may address memory not yet
/// initialised so long as nothing reads it before it is written).
#[allow(clippy::too_many_arguments)]
unsafe fn product(
    dst: *mut f32,
    a: &[f32],
    ar: usize,
    ac: usize,
    b: &[f32],
    bc: usize,
    shape: &Shape,
    op_a: Layout,
    op_b: Layout,
    acc: Accumulate,
) {
    let Shape { m, k, n, br } = *shape;
    if m == 0 || n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if m > 1 && tiles_take(k, n) {
        let (sa, sb) = (strides(ac, op_a), strides(bc, op_b));
        let add = acc == Accumulate::Add;
        let b = avx512::Source::Strided(b, sb);
        // SAFETY: as the caller promises.
        unsafe { avx512::product(dst, a, sa, b, m, k, n, add) };
        return;
    }
    // SAFETY: as the caller promises.
    let mut dv = unsafe { row_major_mut(dst, m, n) };
    if k == 0 {
        if acc == Accumulate::Replace {
            dv.fill(0.0);
        }
        return;
    }
    let bv = view(b, br, bc, op_b);
    if op_a == Layout::Transposed && n >= COPY_MIN_COLS && m > 1 && k > 1 {
        SCRATCH.with_borrow_mut(|scratch| {
            // Grown, never shrunk or cleared: every element of the part used is written below.
            if scratch.len() < m * k {
                scratch.resize(m * k, 0.0);
            }
            let at = &mut scratch[..m * k];
            transpose_into(a, ar, ac, at);
            faer_product(dv, view(at, m, k, Layout::AsIs), bv, acc);
        });
    } else {
        faer_product(dv, view(a, ar, ac, op_a), bv, acc);
    }
}

/// Whether the AVX-512 tiles compute a product of k terms into n columns (of more than one
/// row: the callers check that): this CPU has them, and the product is one that faer, too,
/// computes as one FMA chain per element (a one-term `Add` faer fuses into the destination).
#[cfg(target_arch = "x86_64")]
fn tiles_take(k: usize, n: usize) -> bool {
    k > 1 && n >= COPY_MIN_COLS && avx512::available()
}

/// How the AVX-512 tiles read a row-major operand of `cols` columns through `op`.
#[cfg(target_arch = "x86_64")]
fn strides(cols: usize, op: Layout) -> avx512::Strides {
    match op {
        Layout::AsIs => avx512::Strides { row: cols, col: 1 },
        Layout::Transposed => avx512::Strides { row: 1, col: cols },
    }
}

/// A right operand that many products read (a layer's weights, read by every row block):
/// packed once into the AVX-512 tiles' panels where the CPU has them, else kept as it is.
pub(crate) struct PackedB<'a> {
    b: &'a [f32],
    bc: usize,
    op: Layout,
    #[cfg(target_arch = "x86_64")]
    panels: Option<avx512::Panels>,
}

impl<'a> PackedB<'a> {
    /// op(B) for the r×c row-major `b`.
    pub(crate) fn new(b: &'a [f32], r: usize, c: usize, op: Layout) -> PackedB<'a> {
        assert_eq!(b.len(), r * c, "PackedB: {r}×{c} needs {} values", r * c);
        let (k, n) = match op {
            Layout::AsIs => (r, c),
            Layout::Transposed => (c, r),
        };
        PackedB {
            b,
            bc: c,
            op,
            #[cfg(target_arch = "x86_64")]
            panels: tiles_take(k, n).then(|| avx512::Panels::new(b, strides(c, op), k, n)),
        }
    }
}

/// A new row-major destination holding op(A) · op(B) for a packed op(B), written once; the
/// bits of [`mm_new`] with B as it is stored.
pub(crate) fn mm_new_packed(
    a: &[f32],
    ar: usize,
    ac: usize,
    op_a: Layout,
    b: &PackedB,
) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if let Some(panels) = &b.panels {
        let shape = Shape::of(ar, ac, b.b, b.bc, op_a, b.op);
        if shape.m > 1 {
            let len = shape.m * shape.n;
            let mut out: Vec<f32> = Vec::with_capacity(len);
            let src = avx512::Source::Packed(panels);
            let sa = strides(ac, op_a);
            // SAFETY: out's capacity holds the m·n floats; a replacing product writes every
            // one of them and reads none; then all are set.
            unsafe {
                avx512::product(
                    out.as_mut_ptr(),
                    a,
                    sa,
                    src,
                    shape.m,
                    shape.k,
                    shape.n,
                    false,
                );
                out.set_len(len);
            }
            return out;
        }
    }
    mm_new(a, ar, ac, b.b, b.bc, op_a, b.op)
}

/// The r×c row-major slice `x` as faer reads it: itself, or its transpose.
fn view(x: &[f32], r: usize, c: usize, op: Layout) -> MatRef<'_, f32> {
    let v = MatRef::from_row_major_slice(x, r, c);
    match op {
        Layout::AsIs => v,
        Layout::Transposed => v.transpose(),
    }
}

/// dv (av's rows × bv's columns) = av · bv, or += it, by faer on this thread, in column pieces
/// of [`column_piece`] while more than [`WHOLE_UP_TO`] columns are left.
fn faer_product(
    mut dv: MatMut<'_, f32>,
    av: MatRef<'_, f32>,
    bv: MatRef<'_, f32>,
    acc: Accumulate,
) {
    let (m, n) = (av.nrows(), bv.ncols());
    let accum = match acc {
        Accumulate::Replace => Accum::Replace,
        Accumulate::Add => Accum::Add,
    };
    let piece = match column_piece() {
        Some(p) if m > 1 && av.ncols() > 1 => p,
        _ => n,
    };
    let mut c0 = 0;
    while c0 < n {
        let w = if n - c0 > WHOLE_UP_TO { piece } else { n - c0 };
        let d = dv.as_mut().subcols_mut(c0, w);
        matmul(d, accum, av, bv.subcols(c0, w), 1.0f32, Par::Seq);
        c0 += w;
    }
    clear_upper_simd_state();
}

/// Up to this many destination columns go to faer in one call.
const WHOLE_UP_TO: usize = 64;

/// How many destination columns one faer call gets, where that is fewer than all of them.
/// faer's AVX2 kernel computes 24 of its rows at a time — our destination's columns, as it
/// reads a row-major destination — and its cache blocking cuts them every 64 or 128 (at
/// k = 512 and 256 on these AMD EPYC cores), so 256 columns ran as 2 × (5 × 24 + 8), the
/// 8-wide rest at a third of the kernel's width: 90 GFLOP/s at 512 × 256 × 256 on one core,
/// 95 in pieces of 48 (2 × 24, within either cut). Each element is still the one FMA chain
/// over k (tested below), so the pieces change the speed and not a bit. Not where faer runs
/// its AVX-512 kernel (96 rows at a time).
fn column_piece() -> Option<usize> {
    #[cfg(target_arch = "x86_64")]
    if !std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma")
    {
        return Some(48);
    }
    None
}

/// `out` (r·c floats) becomes the transpose of `a` (r×c row-major), c×r row-major: by 8×8 tiles
/// transposed in AVX registers where the CPU has them (a copy moves bits, so the path never
/// changes one).
fn transpose_into(a: &[f32], r: usize, c: usize, out: &mut [f32]) {
    assert!(
        a.len() == r * c && out.len() == r * c,
        "transpose_into: {r}×{c} needs {} values, got {} in and {} out",
        r * c,
        a.len(),
        out.len()
    );
    let (r8, c8) = (r / 8 * 8, c / 8 * 8);
    #[cfg(target_arch = "x86_64")]
    let tiled = std::arch::is_x86_feature_detected!("avx");
    #[cfg(not(target_arch = "x86_64"))]
    let tiled = false;
    if tiled {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX was detected above; the tiles lie within [0, r8) × [0, c8).
        unsafe {
            transpose_tiles_avx(a, r, c, r8, c8, out)
        };
    } else {
        transpose_scalar(a, r, c, 0..r8, 0..c8, out);
    }
    transpose_scalar(a, r, c, r8..r, 0..c, out);
    transpose_scalar(a, r, c, 0..r8, c8..c, out);
}

/// dst[j·r + i] = a[i·c + j] for i in `rows`, j in `cols`.
fn transpose_scalar(
    a: &[f32],
    r: usize,
    c: usize,
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
    dst: &mut [f32],
) {
    for i in rows {
        for j in cols.clone() {
            dst[j * r + i] = a[i * c + j];
        }
    }
}

/// The [0, r8) × [0, c8) part of [`transpose_into`] by 8×8 tiles, each transposed in eight
/// AVX registers (unpack, shuffle, lane permute), down each column of tiles in turn.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn transpose_tiles_avx(
    a: &[f32],
    r: usize,
    c: usize,
    r8: usize,
    c8: usize,
    dst: &mut [f32],
) {
    use std::arch::x86_64::*;
    assert!(r8 <= r && c8 <= c && a.len() >= r * c && dst.len() >= r * c);
    let (src, out) = (a.as_ptr(), dst.as_mut_ptr());
    for j0 in (0..c8).step_by(8) {
        for i0 in (0..r8).step_by(8) {
            // SAFETY: rows i0..i0+8 and columns j0..j0+8 lie within a (r×c) and, transposed,
            // within dst (c×r), as asserted above.
            unsafe {
                let p = src.add(i0 * c + j0);
                let l = |k: usize| _mm256_loadu_ps(p.add(k * c));
                let (r0, r1, r2, r3) = (l(0), l(1), l(2), l(3));
                let (r4, r5, r6, r7) = (l(4), l(5), l(6), l(7));
                let (t0, t1) = (_mm256_unpacklo_ps(r0, r1), _mm256_unpackhi_ps(r0, r1));
                let (t2, t3) = (_mm256_unpacklo_ps(r2, r3), _mm256_unpackhi_ps(r2, r3));
                let (t4, t5) = (_mm256_unpacklo_ps(r4, r5), _mm256_unpackhi_ps(r4, r5));
                let (t6, t7) = (_mm256_unpacklo_ps(r6, r7), _mm256_unpackhi_ps(r6, r7));
                let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
                let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
                let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
                let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
                let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
                let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
                let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
                let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
                let q = out.add(j0 * r + i0);
                let s = |k: usize, v: __m256| _mm256_storeu_ps(q.add(k * r), v);
                s(0, _mm256_permute2f128_ps::<0x20>(u0, u4));
                s(1, _mm256_permute2f128_ps::<0x20>(u1, u5));
                s(2, _mm256_permute2f128_ps::<0x20>(u2, u6));
                s(3, _mm256_permute2f128_ps::<0x20>(u3, u7));
                s(4, _mm256_permute2f128_ps::<0x31>(u0, u4));
                s(5, _mm256_permute2f128_ps::<0x31>(u1, u5));
                s(6, _mm256_permute2f128_ps::<0x31>(u2, u6));
                s(7, _mm256_permute2f128_ps::<0x31>(u3, u7));
            }
        }
    }
    _mm256_zeroupper();
}

/// faer's AVX kernels can leave the upper halves of the vector registers dirty; legacy-SSE code
/// that runs next on the thread (libm's expf/log1pf, our elementwise loops) then pays a
/// false-dependency penalty on every instruction — measured here as a 15× slowdown of
/// softplus after a matmul. `vzeroupper` resets that state.
#[inline]
fn clear_upper_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        unsafe fn zeroupper() {
            std::arch::x86_64::_mm256_zeroupper();
        }
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX (checked above); vzeroupper only clears upper halves.
            unsafe { zeroupper() }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
            })
            .collect()
    }

    /// dst (+)= one fused multiply-add chain from zero over k, written out element by element.
    #[allow(clippy::too_many_arguments)]
    fn chain(
        dst: &mut [f32],
        a: &[f32],
        b: &[f32],
        m: usize,
        k: usize,
        n: usize,
        ta: bool,
        tb: bool,
        add: bool,
    ) {
        for i in 0..m {
            for j in 0..n {
                let mut s = 0f32;
                for q in 0..k {
                    let x = if ta { a[q * m + i] } else { a[i * k + q] };
                    let y = if tb { b[j * k + q] } else { b[q * n + j] };
                    s = x.mul_add(y, s);
                }
                let d = &mut dst[i * n + j];
                *d = if add { *d + s } else { s };
            }
        }
    }

    /// Every pair of layouts of A and B.
    const LAYOUTS: [(Layout, Layout); 4] = [
        (Layout::AsIs, Layout::AsIs),
        (Layout::AsIs, Layout::Transposed),
        (Layout::Transposed, Layout::AsIs),
        (Layout::Transposed, Layout::Transposed),
    ];

    /// The stored shapes (rows, columns) of A and B for op(A) m×k and op(B) k×n.
    fn stored(m: usize, k: usize, n: usize, la: Layout, lb: Layout) -> [(usize, usize); 2] {
        let a = if la == Layout::Transposed {
            (k, m)
        } else {
            (m, k)
        };
        let b = if lb == Layout::Transposed {
            (n, k)
        } else {
            (k, n)
        };
        [a, b]
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Every layout, replacing and adding, of the `m`×`k`×`n` product: `mm`'s result and
    /// `want`'s for the same operands and starting destination.
    fn each_layout(
        m: usize,
        k: usize,
        n: usize,
        want: impl Fn(&mut [f32], &[f32], &[f32], Layout, Layout, Accumulate),
    ) {
        for (la, lb) in LAYOUTS {
            for acc in [Accumulate::Replace, Accumulate::Add] {
                let (a, b) = (values(m * k, 1), values(k * n, 2));
                let start = values(m * n, 3);
                let [(ar, ac), (_, bc)] = stored(m, k, n, la, lb);
                let mut got = start.clone();
                mm(&mut got, &a, ar, ac, &b, bc, la, lb, acc);
                let mut expected = start;
                want(&mut expected, &a, &b, la, lb, acc);
                let differ = got
                    .iter()
                    .zip(&expected)
                    .filter(|(x, y)| x.to_bits() != y.to_bits())
                    .count();
                assert_eq!(
                    differ, 0,
                    "{m}×{k}×{n}, A {la:?}, B {lb:?}, {acc:?}: {differ} elements differ"
                );
            }
        }
    }

    /// The fused op's shapes (a 512-row block, the 39-wide encoding, widths 64, 256 and 512) and
    /// ragged ones (every remainder of the AVX-512 tiles' 6 rows and 16-wide vectors), one-column
    /// products included.
    const SHAPES: [(usize, usize, usize); 12] = [
        (512, 512, 512),
        (512, 256, 256),
        (39, 512, 64),
        (512, 39, 64),
        (64, 512, 39),
        (17, 33, 16),
        (16, 5, 40),
        (5, 7, 3),
        (70, 3, 1),
        (1, 9, 20),
        (7, 1, 130),
        (13, 70, 100),
    ];

    #[test]
    fn a_product_by_tiles_or_the_transposed_copy_has_the_bits_of_faer_reading_in_place() {
        for &(m, k, n) in &SHAPES {
            each_layout(m, k, n, |dst, a, b, la, lb, acc| {
                let [(ar, ac), (br, bc)] = stored(m, k, n, la, lb);
                let dv = MatMut::from_row_major_slice_mut(dst, m, n);
                faer_product(dv, view(a, ar, ac, la), view(b, br, bc, lb), acc)
            });
        }
    }

    #[test]
    fn every_element_of_a_product_of_several_rows_and_columns_is_one_fma_chain_from_zero() {
        // A one-term product stays with faer, whose `Add` fuses it into the destination
        // (dst = a·b + dst in one rounding): the tiles take it up only from two terms on.
        for &(m, k, n) in SHAPES.iter().filter(|s| s.0 > 1 && s.1 > 1 && s.2 > 1) {
            each_layout(m, k, n, |dst, a, b, la, lb, acc| {
                let (ta, tb) = (la == Layout::Transposed, lb == Layout::Transposed);
                chain(dst, a, b, m, k, n, ta, tb, acc == Accumulate::Add)
            });
        }
    }

    /// `mm_new` writes into memory it never zeroed, on faer's word that `Replace` reads
    /// nothing there: a destination full of NaN must come out as the product into zeros, bit
    /// for bit (a kernel that scaled the old values by 0 would leave NaN), and so must
    /// `mm_new`'s.
    #[test]
    fn a_replacing_product_never_reads_its_destination() {
        for &(m, k, n) in &SHAPES {
            for (la, lb) in LAYOUTS {
                let (a, b) = (values(m * k, 1), values(k * n, 2));
                let [(ar, ac), (_, bc)] = stored(m, k, n, la, lb);
                let mut zeros = vec![0f32; m * n];
                mm(&mut zeros, &a, ar, ac, &b, bc, la, lb, Accumulate::Add);
                let mut nans = vec![f32::NAN; m * n];
                mm(&mut nans, &a, ar, ac, &b, bc, la, lb, Accumulate::Replace);
                let new = mm_new(&a, ar, ac, &b, bc, la, lb);
                assert_eq!(bits(&nans), bits(&zeros), "{m}×{k}×{n}, A {la:?}, B {lb:?}");
                assert_eq!(bits(&new), bits(&zeros), "{m}×{k}×{n}, A {la:?}, B {lb:?}");
            }
        }
    }

    #[test]
    fn a_product_with_a_packed_right_operand_has_the_bits_of_one_without() {
        for &(m, k, n) in &SHAPES {
            for (la, lb) in LAYOUTS {
                let (a, b) = (values(m * k, 1), values(k * n, 2));
                let [(ar, ac), (br, bc)] = stored(m, k, n, la, lb);
                let packed = PackedB::new(&b, br, bc, lb);
                assert_eq!(
                    bits(&mm_new_packed(&a, ar, ac, la, &packed)),
                    bits(&mm_new(&a, ar, ac, &b, bc, la, lb)),
                    "{m}×{k}×{n}, A {la:?}, B {lb:?}"
                );
            }
        }
    }

    #[test]
    fn the_transposed_copy_is_the_transpose_on_whole_tiles_and_ragged_edges() {
        for (r, c) in [(37, 21), (512, 64), (16, 39), (3, 5), (8, 8)] {
            let a = values(r * c, 4);
            // Filled with a value no element has, so an element left unwritten shows.
            let mut t = vec![7.0; r * c];
            transpose_into(&a, r, c, &mut t);
            for i in 0..r {
                for j in 0..c {
                    assert_eq!(t[j * r + i], a[i * c + j], "{r}×{c} at ({i}, {j})");
                }
            }
        }
    }
}
