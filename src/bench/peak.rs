//! This CPU's f32 FMA peak: cores × FMA units × vector lanes × 2 flops × clock, with the vector
//! unit detected at run time, the clock timed (a chain of dependent integer adds, one cycle
//! each, on every core at once: a virtual machine's `cpu MHz` is often the base clock, not the
//! one it runs at), and the FMA units per core found by timing independent FMAs on every core
//! (no table of CPU models).

use std::time::Instant;

/// What the peak is made of.
#[derive(Debug, Clone)]
pub struct Peak {
    pub model: String,
    /// The widest vector FMA unit found ("avx512f", "avx2+fma", or "scalar").
    pub unit: &'static str,
    /// f32 lanes per FMA of that unit.
    pub lanes: usize,
    pub cores: usize,
    /// The clock timed on every core at once (MHz).
    pub mhz: f64,
    /// The clock the kernel reports (`cpu MHz`, mean over cores), for comparison.
    pub reported_mhz: f64,
    /// FMA units per core: the timed FMA loop's rate over cores × lanes × 2 × clock, rounded.
    pub fma_units: usize,
    /// What the FMA loop reached on all cores at once (GFLOP/s).
    pub fma_loop_gflops: f64,
}

impl Peak {
    /// cores × FMA units × lanes × 2 × clock (GFLOP/s).
    pub fn gflops(&self) -> f64 {
        (self.cores * self.fma_units * self.lanes * 2) as f64 * self.mhz / 1e3
    }

    pub fn measure(cores: usize) -> Peak {
        let (unit, lanes) = vector_unit();
        let mhz = timed_mhz(cores);
        // The best of three: one loop slowed by another process would halve the FMA units
        // found, and with them the peak, and inflate every share of it.
        let fma_loop_gflops = (0..3)
            .map(|_| fma_loop(cores, unit, lanes))
            .fold(0.0, f64::max);
        let per_unit = cores as f64 * lanes as f64 * 2.0 * mhz / 1e3;
        let fma_units = if per_unit.is_finite() && per_unit > 0.0 {
            (fma_loop_gflops / per_unit).round().max(1.0) as usize
        } else {
            1
        };
        Peak {
            model: cpu_model(),
            unit,
            lanes,
            cores,
            mhz,
            reported_mhz: reported_mhz().unwrap_or(f64::NAN),
            fma_units,
            fma_loop_gflops,
        }
    }
}

/// Dependent adds per loop iteration in [`add_chain`].
const ADDS: u64 = 64;

/// The clock (MHz): `threads` threads each run a chain of dependent register adds (latency one
/// cycle on every x86 core since the Pentium) and the median rate is taken.
fn timed_mhz(threads: usize) -> f64 {
    let iters = 2_000_000u64;
    let mut rates: Vec<f64> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(move || {
                    add_chain(iters / 10);
                    let t0 = Instant::now();
                    let cycles = add_chain(iters);
                    cycles as f64 / t0.elapsed().as_secs_f64() / 1e6
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or(f64::NAN))
            .collect()
    });
    rates.sort_by(f64::total_cmp);
    rates.get(rates.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Runs `iters` × [`ADDS`] dependent adds; returns that count (the cycles they take).
#[cfg(target_arch = "x86_64")]
fn add_chain(iters: u64) -> u64 {
    let mut x = 0u64;
    for _ in 0..iters {
        // SAFETY: register arithmetic only.
        unsafe {
            std::arch::asm!(
                ".rept 64",
                "add {x}, 1",
                ".endr",
                x = inout(reg) x,
                options(nomem, nostack, pure),
            );
        }
    }
    std::hint::black_box(x);
    iters * ADDS
}

#[cfg(not(target_arch = "x86_64"))]
fn add_chain(iters: u64) -> u64 {
    // No portable one-cycle chain: the reported clock stands in (NaN when there is none).
    let _ = iters;
    0
}

fn vector_unit() -> (&'static str, usize) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return ("avx512f", 16);
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return ("avx2+fma", 8);
        }
    }
    ("scalar", 1)
}

fn cpuinfo() -> String {
    std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default()
}

fn cpu_model() -> String {
    cpuinfo()
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

fn reported_mhz() -> Option<f64> {
    let v: Vec<f64> = cpuinfo()
        .lines()
        .filter_map(|l| l.strip_prefix("cpu MHz"))
        .filter_map(|l| l.split_once(':'))
        .filter_map(|(_, v)| v.trim().parse().ok())
        .collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Independent FMA chains: enough to cover the FMA latency (4–5 cycles) on two units.
const CHAINS: usize = 12;
const ITERS: usize = 20_000_000;

/// GFLOP/s of `CHAINS` independent vector FMA chains (of `lanes` f32 each) per thread, `threads`
/// threads at once.
fn fma_loop(threads: usize, unit: &'static str, lanes: usize) -> f64 {
    // Warm the cores up (clock ramps) before timing.
    let run = |iters: usize| {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|t| s.spawn(move || chains(unit, iters, t as f32)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or(0.0))
                .sum::<f32>()
        })
    };
    std::hint::black_box(run(ITERS / 10));
    let t0 = Instant::now();
    std::hint::black_box(run(ITERS));
    let secs = t0.elapsed().as_secs_f64();
    (threads * ITERS * CHAINS * lanes * 2) as f64 / secs / 1e9
}

fn chains(unit: &str, iters: usize, seed: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: each is called only where its features were detected.
        if unit == "avx512f" {
            return unsafe { chains_avx512(iters, seed) };
        }
        if unit == "avx2+fma" {
            return unsafe { chains_avx2(iters, seed) };
        }
    }
    let mut acc = [seed; CHAINS];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = a.mul_add(0.999_999, 1e-7);
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn chains_avx2(iters: usize, seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let m = _mm256_set1_ps(0.999_999);
    let c = _mm256_set1_ps(1e-7);
    let mut acc = [_mm256_set1_ps(seed); CHAINS];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, m, c);
        }
    }
    let mut out = [0f32; 8];
    let mut sum = _mm256_setzero_ps();
    for a in acc {
        sum = _mm256_add_ps(sum, a);
    }
    // SAFETY: `out` holds 8 f32.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), sum) };
    out.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn chains_avx512(iters: usize, seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let m = _mm512_set1_ps(0.999_999);
    let c = _mm512_set1_ps(1e-7);
    let mut acc = [_mm512_set1_ps(seed); CHAINS];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_ps(*a, m, c);
        }
    }
    let mut sum = _mm512_setzero_ps();
    for a in acc {
        sum = _mm512_add_ps(sum, a);
    }
    _mm512_reduce_add_ps(sum)
}

/// The analytic FLOP count of one fused training step of ψ (`Tape::mlp_grad` forward and
/// backward) for layer sizes `sizes` and `rows` points: the matrix products alone, 2 flops per
/// multiply-add. Per hidden layer (din × dout) 6 products of rows × din × dout — the forward
/// z = hW and the input-gradient sweep g = (s ⊙ g′)Wᵀ, then in the backward the sweep's
/// adjoint ū = ḡW, its weight gradient ḡᵀu, the forward's weight gradient hᵀz̄ and the input
/// adjoint z̄Wᵀ — but for the first layer, whose input (the encoded points) wants no adjoint
/// (`Tape::backward_to` the parameters): 5; for the output layer (din × 1) the forward and its
/// weight gradient. The elementwise work (softplus, σ, the losses, Adam) is not counted.
pub fn fused_step_flops(sizes: &[usize], rows: usize) -> f64 {
    let n = sizes.len() - 1;
    let mut per_row = 0.0;
    for l in 0..n {
        let (din, dout) = (sizes[l] as f64, sizes[l + 1] as f64);
        let products = match l {
            _ if l + 1 == n => 2.0,
            0 => 5.0,
            _ => 6.0,
        };
        per_row += products * 2.0 * din * dout;
    }
    per_row * rows as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flop_count_of_a_small_net_is_the_sum_of_its_products_by_hand() {
        // 3 → 4 → 1: the first (hidden) layer 5 × 2 × 3 × 4 = 120 (no adjoint of its input),
        // the output 2 × 2 × 4 = 16, per row.
        assert_eq!(fused_step_flops(&[3, 4, 1], 10), 1360.0);
    }

    #[test]
    fn the_peak_is_its_factors_multiplied() {
        let p = Peak {
            model: "test".into(),
            unit: "avx2+fma",
            lanes: 8,
            cores: 2,
            mhz: 2500.0,
            reported_mhz: 2400.0,
            fma_units: 2,
            fma_loop_gflops: 150.0,
        };
        assert_eq!(p.gflops(), 160.0);
    }
}
