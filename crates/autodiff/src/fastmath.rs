//! Vectorisable elementwise maths for the hot loops: softplus and σ from one branch-free
//! exponential, and a dispatcher that compiles a kernel for the CPU's widest vector unit.
//!
//! Why: libm's `expf`/`log1pf` are scalar calls, and a softplus MLP step spends more time in
//! them than in its matrix products. These versions use only +, −, ×, ÷, comparisons and bit
//! operations, so LLVM vectorises the loops that call them, and — with no fused multiply-adds
//! (Rust never contracts) and no reductions — every element's bits are the same whatever the
//! vector width the dispatcher picks. Accuracy: within 3 ulp of the exact values over the
//! range a network sees (tested against f64).

/// e^a for a ≤ 0 (values below −87 give e^−87; a softplus never needs smaller).
#[inline(always)]
pub fn exp_nonpos(a: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5·2²³: adding it rounds to an integer and leaves that integer in the low mantissa bits.
    const SHIFTER: f32 = 12_582_912.0;
    let a = a.max(-87.0);
    let v = a * LOG2E + SHIFTER;
    let n = v - SHIFTER;
    let ni = (v.to_bits() as i32).wrapping_sub(SHIFTER.to_bits() as i32);
    let r = (a - n * LN2_HI) - n * LN2_LO;
    // e^r on |r| ≤ ln2/2: Taylor to degree 7 (truncation < 1e-8 relative).
    let p = 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    let scale = f32::from_bits((ni.wrapping_add(127) << 23) as u32);
    p * scale
}

/// ln(1 + e) for e in [0, 1].
#[inline(always)]
pub fn ln_1p_unit(e: f32) -> f32 {
    const LN2: f32 = std::f32::consts::LN_2;
    let u = 1.0 + e;
    // u in [1, 2]: bring it to [√½, √2] so the atanh series converges fast.
    let big = u > std::f32::consts::SQRT_2;
    let m = if big { u * 0.5 } else { u };
    let k = if big { LN2 } else { 0.0 };
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let s2 = s * s;
    let q = 1.0 / 9.0;
    let q = q * s2 + 1.0 / 7.0;
    let q = q * s2 + 1.0 / 5.0;
    let q = q * s2 + 1.0 / 3.0;
    let ln_m = 2.0 * s + 2.0 * s * s2 * q;
    // u = 1 + e rounded; (e − (u − 1)) / u restores what the rounding lost (exact for tiny e).
    k + ln_m + (e - (u - 1.0)) / u
}

/// softplus(x) = ln(1 + eˣ) and σ(x), from one exponential. A NaN stays NaN in both (so a
/// training run that diverges is caught by its loss check, not hidden by a clamp).
#[inline(always)]
pub fn softplus_sigmoid(x: f32) -> (f32, f32) {
    let e = exp_nonpos(-x.abs());
    softplus_sigmoid_given(x, e, ln_1p_unit(e))
}

/// [`softplus_sigmoid`] of x given e = e^−|x| and ln(1 + e).
#[inline(always)]
fn softplus_sigmoid_given(x: f32, e: f32, ln_1p_e: f32) -> (f32, f32) {
    let pos = if x > 0.0 { x } else { 0.0 };
    let sp = pos + ln_1p_e;
    let num = if x >= 0.0 { 1.0 } else { e };
    let s = num / (1.0 + e);
    if x.is_nan() {
        (x, x)
    } else {
        (sp, s)
    }
}

/// σ(x) = 1 / (1 + e⁻ˣ), from one exponential (NaN stays NaN).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    let e = exp_nonpos(-x.abs());
    let num = if x >= 0.0 { 1.0 } else { e };
    if x.is_nan() {
        x
    } else {
        num / (1.0 + e)
    }
}

/// A loop to compile for the widest vector unit available: implement `run` with
/// `#[inline(always)]` so it is compiled inside the dispatcher's target-feature function.
pub trait Kernel {
    type Out;
    fn run(self) -> Self::Out;
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma,avx")]
unsafe fn run_avx512<K: Kernel>(k: K) -> K::Out {
    k.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx")]
unsafe fn run_avx2<K: Kernel>(k: K) -> K::Out {
    k.run()
}

/// Runs `k` compiled for AVX-512, else AVX2, else the baseline. The kernels contain no fused
/// multiply-adds and no reordered sums, so the choice never changes a bit of the result.
#[inline]
pub fn dispatch<K: Kernel>(k: K) -> K::Out {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
        {
            // SAFETY: the features the function enables were detected on this CPU.
            return unsafe { run_avx512(k) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above.
            return unsafe { run_avx2(k) };
        }
    }
    k.run()
}

/// Writes softplus(z) and σ(z) of every element into `sp` and `s` (each z's length; what was
/// there need not be initialised).
pub fn softplus_sigmoid_into(
    z: &[f32],
    sp: &mut [std::mem::MaybeUninit<f32>],
    s: &mut [std::mem::MaybeUninit<f32>],
) {
    assert!(
        sp.len() == z.len() && s.len() == z.len(),
        "softplus_sigmoid_into: {} inputs, {} and {} outputs",
        z.len(),
        sp.len(),
        s.len()
    );
    struct K<'a>(
        &'a [f32],
        &'a mut [std::mem::MaybeUninit<f32>],
        &'a mut [std::mem::MaybeUninit<f32>],
    );
    impl Kernel for K<'_> {
        type Out = ();
        #[inline(always)]
        fn run(self) {
            softplus_sigmoid_slices(self.0, self.1, self.2);
        }
    }
    dispatch(K(z, sp, s))
}

/// softplus(x) and σ(x) of every element of `x` into `sp` and `s` (each x's length), in two
/// passes over pieces of [`PIECE`] elements: the exponentials, then the rest. Why: one pass
/// per element is a chain of about 120 cycles (two divisions on it), and the out-of-order
/// window holds only about three such iterations, so the loop waited on its own latency (54
/// cycles per 8 lanes on an AMD EPYC core, 34 in two passes); shorter chains let more overlap.
/// The same operations on the same values: every bit as [`softplus_sigmoid`]'s.
#[inline(always)]
pub(crate) fn softplus_sigmoid_slices(
    x: &[f32],
    sp: &mut [std::mem::MaybeUninit<f32>],
    s: &mut [std::mem::MaybeUninit<f32>],
) {
    for ((xp, spp), sg) in x
        .chunks(PIECE)
        .zip(sp.chunks_mut(PIECE))
        .zip(s.chunks_mut(PIECE))
    {
        softplus_sigmoid_piece(xp, spp, sg);
    }
}

/// [`softplus_sigmoid_slices`] of z + b, b added to each row of `z` (rows of b's length).
#[inline(always)]
pub(crate) fn biased_softplus_sigmoid_slices(
    z: &[f32],
    b: &[f32],
    sp: &mut [std::mem::MaybeUninit<f32>],
    s: &mut [std::mem::MaybeUninit<f32>],
) {
    let mut x = [0f32; PIECE];
    let rows = z
        .chunks(b.len())
        .zip(sp.chunks_mut(b.len()))
        .zip(s.chunks_mut(b.len()));
    for ((zr, spr), sr) in rows {
        let pieces = zr.chunks(PIECE).zip(b.chunks(PIECE));
        for ((zp, bp), (spp, sg)) in pieces.zip(spr.chunks_mut(PIECE).zip(sr.chunks_mut(PIECE))) {
            for ((xv, &zv), &bv) in x.iter_mut().zip(zp).zip(bp) {
                *xv = zv + bv;
            }
            softplus_sigmoid_piece(&x[..zp.len()], spp, sg);
        }
    }
}

/// The two passes of [`softplus_sigmoid_slices`] over at most [`PIECE`] elements.
#[inline(always)]
fn softplus_sigmoid_piece(
    x: &[f32],
    sp: &mut [std::mem::MaybeUninit<f32>],
    s: &mut [std::mem::MaybeUninit<f32>],
) {
    let mut e = [0f32; PIECE];
    for (ev, &xv) in e.iter_mut().zip(x) {
        *ev = exp_nonpos(-xv.abs());
    }
    for (((&xv, &ev), p), g) in x.iter().zip(&e).zip(sp).zip(s) {
        let (a, b) = softplus_sigmoid_given(xv, ev, ln_1p_unit(ev));
        p.write(a);
        g.write(b);
    }
}

/// Elements per piece of [`softplus_sigmoid_slices`]: their exponentials stay in L1 (128: 4.3
/// cycles an element on that core; 32: 4.8; 256: as 128).
const PIECE: usize = 128;

/// softplus(z) and σ(z) of every element, as two new vectors (written once, never zeroed).
pub fn softplus_sigmoid_vecs(z: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let n = z.len();
    let (mut sp, mut s) = (Vec::with_capacity(n), Vec::with_capacity(n));
    softplus_sigmoid_into(
        z,
        &mut sp.spare_capacity_mut()[..n],
        &mut s.spare_capacity_mut()[..n],
    );
    // SAFETY: `softplus_sigmoid_into` wrote all n elements of both (it checks the lengths).
    unsafe {
        sp.set_len(n);
        s.set_len(n);
    }
    (sp, s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f32, b: f64) -> f64 {
        let b32 = b as f32;
        let ulp = (f32::from_bits(b32.abs().to_bits() + 1) - b32.abs()) as f64;
        ((a as f64) - b).abs() / ulp
    }

    #[test]
    fn exp_softplus_and_sigmoid_are_within_three_ulp_of_f64() {
        let mut worst = (0f64, 0f64, 0f64);
        for i in 0..=200_000 {
            let x = -30.0 + 60.0 * i as f64 / 200_000.0;
            let xf = x as f32;
            let xd = xf as f64;
            if xd <= 0.0 {
                worst.0 = worst.0.max(ulps(exp_nonpos(xf), xd.exp()));
            }
            let (sp, s) = softplus_sigmoid(xf);
            let sp_true = xd.max(0.0) + (-xd.abs()).exp().ln_1p();
            let s_true = 1.0 / (1.0 + (-xd).exp());
            worst.1 = worst.1.max(ulps(sp, sp_true));
            assert_eq!(sigmoid(xf).to_bits(), s.to_bits());
            worst.2 = worst.2.max(ulps(s, s_true));
        }
        assert!(
            worst.0 <= 3.0 && worst.1 <= 3.0 && worst.2 <= 3.0,
            "{worst:?}"
        );
    }

    #[test]
    fn extremes_stay_finite() {
        for x in [-1e30f32, -200.0, -87.5, 0.0, -0.0, 87.5, 200.0, 1e30] {
            let (sp, s) = softplus_sigmoid(x);
            assert!(sp.is_finite() && s.is_finite() && sp >= 0.0 && (0.0..=1.0).contains(&s));
        }
        assert_eq!(softplus_sigmoid(1e30).0, 1e30);
        assert!(sigmoid(f32::NAN).is_nan());
        let (sp, s) = softplus_sigmoid(f32::NAN);
        assert!(sp.is_nan() && s.is_nan());
    }

    #[test]
    fn the_biased_rows_match_the_scalar_bits_of_each_sum() {
        // Rows narrower than a piece, and wider with a ragged last piece.
        for width in [39, 300] {
            let b: Vec<f32> = (0..width).map(|j| (j as f32 - 20.0) * 0.11).collect();
            let z: Vec<f32> = (0..7 * width).map(|i| (i as f32 - 900.0) * 0.013).collect();
            let n = z.len();
            let (mut sp, mut s) = (Vec::with_capacity(n), Vec::with_capacity(n));
            biased_softplus_sigmoid_slices(
                &z,
                &b,
                &mut sp.spare_capacity_mut()[..n],
                &mut s.spare_capacity_mut()[..n],
            );
            // SAFETY: the call wrote all n elements of both.
            unsafe {
                sp.set_len(n);
                s.set_len(n);
            }
            for i in 0..n {
                let (a, g) = softplus_sigmoid(z[i] + b[i % width]);
                assert_eq!(
                    (sp[i].to_bits(), s[i].to_bits()),
                    (a.to_bits(), g.to_bits())
                );
            }
        }
    }

    #[test]
    fn the_dispatched_slice_matches_the_scalar_bits() {
        let z: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) * 0.037).collect();
        let (sp, s) = softplus_sigmoid_vecs(&z);
        for i in 0..1000 {
            let (a, b) = softplus_sigmoid(z[i]);
            assert_eq!(
                (sp[i].to_bits(), s[i].to_bits()),
                (a.to_bits(), b.to_bits())
            );
        }
    }
}
