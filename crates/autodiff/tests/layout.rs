//! The layout ops (broadcast, slice, concatenation, gather, segment sums and scans, repeat) and
//! their adjoints run row by row in parallel: over several parallel chunks they must give
//! exactly the bits of one plain loop in row order, the definition written out below.

use autodiff::{Mat, Tape, Var};

/// A deterministic r×c matrix of values spread over several binades (sums round differently
/// in a different order, so a reordered sum would show).
fn values(r: usize, c: usize, seed: u32) -> Mat {
    let d = (0..r * c)
        .map(|i| {
            let x = (i as f32 * 0.618_034 + seed as f32).sin();
            x * (1.0 + (i % 7) as f32 * 3.0)
        })
        .collect();
    Mat::from_vec(r, c, d)
}

/// The gradient of Σ (op(x) ⊙ w) with respect to `x`: the op's adjoint of `w`.
fn adjoint_of(t: &mut Tape, x: Var, y: Var, w: &Mat) -> Mat {
    let wv = t.leaf(w.clone());
    let p = t.mul(y, wv);
    let s = t.sum(p);
    t.backward(s).get(x).unwrap().clone()
}

fn assert_bits(got: &Mat, want: &Mat, what: &str) {
    assert_eq!((got.r, got.c), (want.r, want.c), "{what}: shape");
    for (i, (a, b)) in got.d.iter().zip(&want.d).enumerate() {
        assert_eq!(a.to_bits(), b.to_bits(), "{what}: element {i}: {a} vs {b}");
    }
}

// Rows enough for several 32,768-float chunks at three columns, in groups of 8.
const R: usize = 8 * 5_003;
const C: usize = 3;
const N: usize = 8;

#[test]
fn broadcasts_and_row_sums_equal_one_loop_bit_for_bit() {
    let mut t = Tape::new();
    let col = values(R, 1, 1);
    let x = t.leaf(col.clone());
    let y = t.broadcast_cols(x, C);
    let want = Mat::from_vec(R, C, col.d.iter().flat_map(|&v| [v; C]).collect());
    assert_bits(t.val(y), &want, "broadcast_cols");
    let w = values(R, C, 2);
    let want: Vec<f32> = w.d.chunks(C).map(|r| r.iter().sum()).collect();
    assert_bits(
        &adjoint_of(&mut t, x, y, &w),
        &Mat::from_vec(R, 1, want),
        "broadcast_cols adjoint",
    );

    let mut t = Tape::new();
    let row = values(1, C, 3);
    let x = t.leaf(row.clone());
    let y = t.broadcast_rows(x, R);
    let want = Mat::from_vec(R, C, (0..R).flat_map(|_| row.d.clone()).collect());
    assert_bits(t.val(y), &want, "broadcast_rows");
    let mut sums = vec![0f32; C];
    for r in w.d.chunks(C) {
        for (s, v) in sums.iter_mut().zip(r) {
            *s += v;
        }
    }
    assert_bits(
        &adjoint_of(&mut t, x, y, &w),
        &Mat::from_vec(1, C, sums),
        "broadcast_rows adjoint",
    );

    let mut t = Tape::new();
    let m = values(R, C, 4);
    let x = t.leaf(m.clone());
    let y = t.sum_cols(x);
    let w = values(R, 1, 5);
    let want = Mat::from_vec(R, C, w.d.iter().flat_map(|&v| [v; C]).collect());
    assert_bits(&adjoint_of(&mut t, x, y, &w), &want, "sum_cols adjoint");
}

#[test]
fn slices_concatenations_and_gathers_equal_one_loop_bit_for_bit() {
    let (a, b) = (values(R, C, 6), values(R, 2, 7));
    let mut t = Tape::new();
    let (xa, xb) = (t.leaf(a.clone()), t.leaf(b.clone()));
    let y = t.concat_cols(&[xa, xb]);
    let want: Vec<f32> = (0..R)
        .flat_map(|i| [&a.d[i * C..(i + 1) * C], &b.d[i * 2..(i + 1) * 2]].concat())
        .collect();
    assert_bits(t.val(y), &Mat::from_vec(R, C + 2, want), "concat_cols");
    let w = values(R, C + 2, 8);
    let wv = t.leaf(w.clone());
    let p = t.mul(y, wv);
    let s = t.sum(p);
    let g = t.backward(s);
    let part = |off: usize, c: usize| {
        let d = (0..R).flat_map(|i| w.d[i * (C + 2) + off..i * (C + 2) + off + c].to_vec());
        Mat::from_vec(R, c, d.collect())
    };
    assert_bits(
        g.get(xa).unwrap(),
        &part(0, C),
        "concat_cols adjoint, first part",
    );
    assert_bits(
        g.get(xb).unwrap(),
        &part(C, 2),
        "concat_cols adjoint, second part",
    );

    let mut t = Tape::new();
    let x = t.leaf(a.clone());
    let y = t.col_slice(x, 1, 2);
    let want: Vec<f32> = a.d.chunks(C).flat_map(|r| r[1..3].to_vec()).collect();
    assert_bits(t.val(y), &Mat::from_vec(R, 2, want), "col_slice");
    let w = values(R, 2, 9);
    let mut want = Mat::zeros(R, C);
    for i in 0..R {
        want.d[i * C + 1..i * C + 3].copy_from_slice(&w.d[i * 2..i * 2 + 2]);
    }
    assert_bits(&adjoint_of(&mut t, x, y, &w), &want, "col_slice adjoint");

    // Every row gathered, some twice and some not at all: the repeats' adjoints add in order.
    let idx: Vec<usize> = (0..R + 100).map(|k| (k * 7_919) % R).collect();
    let mut t = Tape::new();
    let x = t.leaf(a.clone());
    let y = t.gather_rows(x, &idx);
    let want: Vec<f32> = idx
        .iter()
        .flat_map(|&i| a.d[i * C..(i + 1) * C].to_vec())
        .collect();
    assert_bits(t.val(y), &Mat::from_vec(idx.len(), C, want), "gather_rows");
    let w = values(idx.len(), C, 10);
    let mut want = Mat::zeros(R, C);
    for (k, &i) in idx.iter().enumerate() {
        for j in 0..C {
            want.d[i * C + j] += w.d[k * C + j];
        }
    }
    assert_bits(&adjoint_of(&mut t, x, y, &w), &want, "gather_rows adjoint");
}

#[test]
fn segment_sums_scans_and_repeats_equal_one_loop_bit_for_bit() {
    let a = values(R, C, 11);
    let mut t = Tape::new();
    let x = t.leaf(a.clone());
    let y = t.segment_sum(x, N);
    let mut want = Mat::zeros(R / N, C);
    for i in 0..R {
        for j in 0..C {
            want.d[(i / N) * C + j] += a.d[i * C + j];
        }
    }
    assert_bits(t.val(y), &want, "segment_sum");
    let w = values(R / N, C, 12);
    let want: Vec<f32> = (0..R)
        .flat_map(|i| w.d[(i / N) * C..(i / N + 1) * C].to_vec())
        .collect();
    assert_bits(
        &adjoint_of(&mut t, x, y, &w),
        &Mat::from_vec(R, C, want),
        "segment_sum adjoint",
    );

    let g = values(R / N, C, 13);
    let mut t = Tape::new();
    let x = t.leaf(g.clone());
    let y = t.repeat_rows(x, N);
    let want: Vec<f32> = (0..R)
        .flat_map(|i| g.d[(i / N) * C..(i / N + 1) * C].to_vec())
        .collect();
    assert_bits(t.val(y), &Mat::from_vec(R, C, want), "repeat_rows");
    let w = values(R, C, 14);
    let mut want = Mat::zeros(R / N, C);
    for i in 0..R {
        for j in 0..C {
            want.d[(i / N) * C + j] += w.d[i * C + j];
        }
    }
    assert_bits(&adjoint_of(&mut t, x, y, &w), &want, "repeat_rows adjoint");

    let mut t = Tape::new();
    let x = t.leaf(a.clone());
    let y = t.segment_cumsum_excl(x, N);
    let scan = |m: &Mat, reverse: bool| {
        let mut d = vec![0f32; R * C];
        for grp in 0..R / N {
            for j in 0..C {
                let mut acc = 0f32;
                let ks: Vec<usize> = if reverse {
                    (0..N).rev().collect()
                } else {
                    (0..N).collect()
                };
                for k in ks {
                    let i = (grp * N + k) * C + j;
                    d[i] = acc;
                    acc += m.d[i];
                }
            }
        }
        Mat::from_vec(R, C, d)
    };
    assert_bits(t.val(y), &scan(&a, false), "segment_cumsum_excl");
    let w = values(R, C, 15);
    assert_bits(
        &adjoint_of(&mut t, x, y, &w),
        &scan(&w, true),
        "segment_cumsum_excl adjoint",
    );
}
