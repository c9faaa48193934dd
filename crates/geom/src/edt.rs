//! Exact signed Euclidean distance transform of binary masks, in linear time.
//!
//! Distances are between pixel centres: outside the mask, the distance to the nearest mask
//! pixel; inside, minus the distance to the nearest background pixel — so boundary pixels are
//! ±1, as `scipy.ndimage.distance_transform_edt` gives. Column pass: two linear scans per column
//! (done row-wise, so memory is walked in order); row pass: Felzenszwalb–Huttenlocher's lower
//! envelope of parabolas. An empty feature set gives +∞ (no mask: outside everywhere).

/// "Infinite" squared distance (no feature); finite so that the envelope arithmetic stays exact.
pub const INF: f32 = 1e20;

/// Squared distance to the nearest `feature` pixel, per pixel (row-major `w × h`).
pub fn squared_edt(feature: &[bool], w: usize, h: usize) -> Vec<f32> {
    assert_eq!(feature.len(), w * h);
    let mut g = vec![0f32; w * h];
    squared_edt_into(
        feature,
        w,
        h,
        true,
        &mut g,
        &mut Scratch::new(w.max(h)),
        None,
    );
    g
}

pub struct Scratch {
    v: Vec<usize>,
    z: Vec<f32>,
    f: Vec<f32>,
    d: Vec<f32>,
}

impl Scratch {
    pub fn new(n: usize) -> Scratch {
        Scratch {
            v: vec![0; n],
            z: vec![0.0; n + 1],
            f: vec![0.0; n],
            d: vec![0.0; n],
        }
    }
}

/// `g` <- squared distance to the nearest pixel where `mask == want`. With `only_where =
/// Some(v)`, rows with no pixel `mask == v` are left unfinished: the caller reads only those
/// pixels (the signed transform reads inside distances only inside the mask).
fn squared_edt_into(
    mask: &[bool],
    w: usize,
    h: usize,
    want: bool,
    g: &mut [f32],
    s: &mut Scratch,
    only_where: Option<bool>,
) {
    // Column pass as row sweeps: distance (in rows) to the nearest feature above, then below.
    let big = (w + h) as f32 * 2.0 + 1.0;
    for x in 0..w {
        g[x] = if mask[x] == want { 0.0 } else { big };
    }
    for y in 1..h {
        let (prev, cur) = g.split_at_mut(y * w);
        let prev = &prev[(y - 1) * w..];
        let m = &mask[y * w..(y + 1) * w];
        for x in 0..w {
            cur[x] = if m[x] == want { 0.0 } else { prev[x] + 1.0 };
        }
    }
    for y in (0..h.saturating_sub(1)).rev() {
        let (cur, next) = g.split_at_mut((y + 1) * w);
        let cur = &mut cur[y * w..];
        for x in 0..w {
            let b = next[x] + 1.0;
            if b < cur[x] {
                cur[x] = b;
            }
        }
    }
    // Squares (∞ where the column has no feature at all), then the row pass.
    for v in g.iter_mut() {
        *v = if *v >= big { INF } else { *v * *v };
    }
    for y in 0..h {
        if let Some(v) = only_where {
            if !mask[y * w..(y + 1) * w].contains(&v) {
                continue;
            }
        }
        let row = &mut g[y * w..(y + 1) * w];
        s.f[..w].copy_from_slice(row);
        envelope_1d(&s.f[..w], &mut s.d[..w], &mut s.v, &mut s.z);
        row.copy_from_slice(&s.d[..w]);
    }
}

/// 1D squared distance transform of sampled function `f` (Felzenszwalb & Huttenlocher 2012).
pub fn envelope_1d(f: &[f32], d: &mut [f32], v: &mut [usize], z: &mut [f32]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    // Skip leading infinite samples: they never form the envelope.
    let Some(first) = f.iter().position(|&x| x < INF) else {
        d.fill(INF);
        return;
    };
    let mut k = 0usize;
    v[0] = first;
    z[0] = f32::NEG_INFINITY;
    z[1] = f32::INFINITY;
    for q in first + 1..n {
        if f[q] >= INF {
            continue;
        }
        let fq = f[q] + (q * q) as f32;
        loop {
            let p = v[k];
            let s = (fq - (f[p] + (p * p) as f32)) / (2.0 * (q - p) as f32);
            if s <= z[k] && k > 0 {
                k -= 1;
                continue;
            }
            if s <= z[k] {
                // k == 0 and the new parabola dominates everywhere.
                v[0] = q;
                z[1] = f32::INFINITY;
                break;
            }
            k += 1;
            v[k] = q;
            z[k] = s;
            z[k + 1] = f32::INFINITY;
            break;
        }
    }
    let mut k = 0usize;
    for (q, dq) in d.iter_mut().enumerate() {
        while z[k + 1] < q as f32 {
            k += 1;
        }
        let p = v[k];
        let dx = q as f32 - p as f32;
        *dq = dx * dx + f[p];
    }
}

/// Signed EDT of `mask` (row-major `w × h`): negative inside, positive outside, ±∞ when the
/// mask is full or empty.
pub fn signed_edt(mask: &[bool], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0f32; w * h];
    let mut tmp = vec![0f32; w * h];
    let mut s = Scratch::new(w.max(h));
    signed_edt_with(mask, w, h, &mut out, &mut tmp, &mut s);
    out
}

/// [`signed_edt`] into caller buffers (for benchmarks and batch use).
pub fn signed_edt_with(
    mask: &[bool],
    w: usize,
    h: usize,
    out: &mut [f32],
    tmp: &mut [f32],
    s: &mut Scratch,
) {
    squared_edt_into(mask, w, h, true, out, s, Some(false)); // distance to the mask, read outside it
    squared_edt_into(mask, w, h, false, tmp, s, Some(true)); // distance to the background, read inside
    for i in 0..w * h {
        out[i] = if mask[i] {
            if tmp[i] >= INF {
                f32::NEG_INFINITY
            } else {
                -tmp[i].sqrt()
            }
        } else if out[i] >= INF {
            f32::INFINITY
        } else {
            out[i].sqrt()
        };
    }
}

/// Brute force, O(n²): the independent truth the tests compare against.
pub fn signed_edt_brute(mask: &[bool], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let inside = mask[y * w + x];
            let mut best = f64::INFINITY;
            for yy in 0..h {
                for xx in 0..w {
                    if mask[yy * w + xx] != inside {
                        let d = ((x as f64 - xx as f64).powi(2) + (y as f64 - yy as f64).powi(2))
                            .sqrt();
                        best = best.min(d);
                    }
                }
            }
            out[y * w + x] = if inside { -best as f32 } else { best as f32 };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_mask(w: usize, h: usize, seed: u64, density: f64) -> Vec<bool> {
        let mut s = seed;
        (0..w * h)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) < density
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_exactly_on_random_masks() {
        for (i, &(w, h, dens)) in [
            (1, 1, 0.5),
            (7, 5, 0.3),
            (32, 17, 0.05),
            (40, 40, 0.5),
            (23, 31, 0.01),
            (50, 20, 0.9),
        ]
        .iter()
        .enumerate()
        {
            for seed in 0..8u64 {
                let m = random_mask(w, h, seed * 31 + i as u64, dens);
                let fast = signed_edt(&m, w, h);
                let slow = signed_edt_brute(&m, w, h);
                for k in 0..w * h {
                    // Squared distances are small integers: exact in f32, and so is their sqrt.
                    assert_eq!(
                        fast[k], slow[k],
                        "pixel {k} of {w}x{h} seed {seed}: {} vs {}",
                        fast[k], slow[k]
                    );
                }
            }
        }
    }

    #[test]
    fn boundary_pixels_are_plus_minus_one_and_empty_is_infinite() {
        let (w, h) = (9, 9);
        let mut m = vec![false; w * h];
        for y in 3..6 {
            for x in 3..6 {
                m[y * w + x] = true;
            }
        }
        let d = signed_edt(&m, w, h);
        assert_eq!(d[3 * w + 3], -1.0);
        assert_eq!(d[4 * w + 4], -2.0);
        assert_eq!(d[3 * w + 2], 1.0);
        assert_eq!(d[0], (18f32).sqrt());
        let empty = signed_edt(&[false; 16], 4, 4);
        assert!(empty.iter().all(|v| *v == f32::INFINITY));
        let full = signed_edt(&[true; 16], 4, 4);
        assert!(full.iter().all(|v| *v == f32::NEG_INFINITY));
    }
}
