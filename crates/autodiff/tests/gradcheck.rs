//! Every op and the MLP's tangent path against central finite differences, first and second
//! order; determinism with 1 and 2 threads.

use autodiff::nn::{encode, Mlp, ParamSet, Rng};
use autodiff::{Mat, Tape, Var};

fn rand_mat(rng: &mut Rng, r: usize, c: usize, lo: f32, hi: f32) -> Mat {
    Mat::from_vec(
        r,
        c,
        (0..r * c).map(|_| lo + (hi - lo) * rng.uniform()).collect(),
    )
}

/// Checks ∂loss/∂input for every element of every input, where `build` maps input vars to a
/// matrix whose weighted sum (fixed random weights) is the loss.
fn check(
    name: &str,
    inputs: Vec<Mat>,
    build: impl Fn(&mut Tape, &[Var]) -> Var,
    eps: f32,
    tol: f64,
) {
    let mut rng = Rng::new(99);
    let eval = |ins: &[Mat], want_grads: bool| -> (f64, Vec<Mat>) {
        let mut t = Tape::new();
        let vars: Vec<Var> = ins.iter().map(|m| t.leaf(m.clone())).collect();
        let out = build(&mut t, &vars);
        let shape = t.val(out).clone();
        let mut wr = Rng::new(7);
        let w = Mat::from_vec(
            shape.r,
            shape.c,
            (0..shape.d.len())
                .map(|_| wr.uniform() * 2.0 - 1.0)
                .collect(),
        );
        let wv = t.leaf(w);
        let prod = t.mul(out, wv);
        let loss = t.sum(prod);
        let l = t.val(loss).d[0] as f64;
        if !want_grads {
            return (l, vec![]);
        }
        let g = t.backward(loss);
        (l, g.of_leaves(&vars, ins))
    };
    let (_, grads) = eval(&inputs, true);
    let _ = &mut rng;
    for (k, m) in inputs.iter().enumerate() {
        for i in 0..m.d.len() {
            let mut plus = inputs.clone();
            plus[k].d[i] += eps;
            let mut minus = inputs.clone();
            minus[k].d[i] -= eps;
            let fd = (eval(&plus, false).0 - eval(&minus, false).0) / (2.0 * eps as f64);
            let an = grads[k].d[i] as f64;
            let err = (fd - an).abs() / (1.0 + fd.abs().max(an.abs()));
            assert!(
                err < tol,
                "{name}: input {k} element {i}: analytic {an}, finite difference {fd}"
            );
        }
    }
}

#[test]
fn elementwise_ops_match_finite_differences() {
    let mut r = Rng::new(1);
    let a = rand_mat(&mut r, 3, 4, -1.5, 1.5);
    let b = rand_mat(&mut r, 3, 4, 0.5, 2.0);
    check(
        "add",
        vec![a.clone(), b.clone()],
        |t, v| t.add(v[0], v[1]),
        1e-2,
        2e-3,
    );
    check(
        "sub",
        vec![a.clone(), b.clone()],
        |t, v| t.sub(v[0], v[1]),
        1e-2,
        2e-3,
    );
    check(
        "mul",
        vec![a.clone(), b.clone()],
        |t, v| t.mul(v[0], v[1]),
        1e-2,
        2e-3,
    );
    check(
        "div",
        vec![a.clone(), b.clone()],
        |t, v| t.div(v[0], v[1]),
        1e-3,
        5e-3,
    );
    check(
        "scale",
        vec![a.clone()],
        |t, v| t.scale(v[0], -2.5),
        1e-2,
        2e-3,
    );
    check(
        "add_scalar",
        vec![a.clone()],
        |t, v| t.add_scalar(v[0], 3.0),
        1e-2,
        2e-3,
    );
    check(
        "softplus",
        vec![a.clone()],
        |t, v| t.softplus(v[0]),
        1e-2,
        2e-3,
    );
    check(
        "sigmoid",
        vec![a.clone()],
        |t, v| t.sigmoid(v[0]),
        1e-2,
        2e-3,
    );
    check("sin", vec![a.clone()], |t, v| t.sin(v[0]), 1e-2, 2e-3);
    check("cos", vec![a.clone()], |t, v| t.cos(v[0]), 1e-2, 2e-3);
    check("exp", vec![a.clone()], |t, v| t.exp(v[0]), 1e-3, 2e-3);
    check("log", vec![b.clone()], |t, v| t.log(v[0]), 1e-3, 2e-3);
    check("sqrt", vec![b.clone()], |t, v| t.sqrt(v[0]), 1e-3, 2e-3);
    // relu away from its kink
    let away = Mat::from_vec(1, 4, vec![-1.0, -0.3, 0.4, 1.2]);
    check("relu", vec![away], |t, v| t.relu(v[0]), 1e-2, 2e-3);
}

#[test]
fn structural_ops_match_finite_differences() {
    let mut r = Rng::new(2);
    let a = rand_mat(&mut r, 6, 4, -1.0, 1.0);
    let w = rand_mat(&mut r, 4, 3, -1.0, 1.0);
    let bias = rand_mat(&mut r, 1, 4, -1.0, 1.0);
    let col = rand_mat(&mut r, 6, 1, -1.0, 1.0);
    check(
        "matmul",
        vec![a.clone(), w.clone()],
        |t, v| t.matmul(v[0], v[1]),
        1e-2,
        2e-3,
    );
    check(
        "add_bias",
        vec![a.clone(), bias.clone()],
        |t, v| t.add_bias(v[0], v[1]),
        1e-2,
        2e-3,
    );
    check("sum", vec![a.clone()], |t, v| t.sum(v[0]), 1e-2, 2e-3);
    check("mean", vec![a.clone()], |t, v| t.mean(v[0]), 1e-2, 2e-3);
    check(
        "sum_cols",
        vec![a.clone()],
        |t, v| t.sum_cols(v[0]),
        1e-2,
        2e-3,
    );
    check(
        "broadcast_cols",
        vec![col.clone()],
        |t, v| t.broadcast_cols(v[0], 5),
        1e-2,
        2e-3,
    );
    check(
        "broadcast_rows",
        vec![bias.clone()],
        |t, v| t.broadcast_rows(v[0], 3),
        1e-2,
        2e-3,
    );
    check(
        "col_slice",
        vec![a.clone()],
        |t, v| t.col_slice(v[0], 1, 2),
        1e-2,
        2e-3,
    );
    check(
        "concat_cols",
        vec![a.clone(), col.clone()],
        |t, v| t.concat_cols(&[v[0], v[1], v[0]]),
        1e-2,
        2e-3,
    );
    check(
        "gather_rows",
        vec![a.clone()],
        |t, v| t.gather_rows(v[0], &[5, 0, 0, 3]),
        1e-2,
        2e-3,
    );
    check(
        "segment_sum",
        vec![a.clone()],
        |t, v| t.segment_sum(v[0], 3),
        1e-2,
        2e-3,
    );
    check(
        "repeat_rows",
        vec![col.clone()],
        |t, v| t.repeat_rows(v[0], 2),
        1e-2,
        2e-3,
    );
    check(
        "segment_cumsum_excl",
        vec![a.clone()],
        |t, v| t.segment_cumsum_excl(v[0], 3),
        1e-2,
        2e-3,
    );
}

fn mlp_setup(width: usize, seed: u64) -> (ParamSet, Mlp) {
    let mut ps = ParamSet::default();
    let mlp = Mlp::new(
        &mut ps,
        "psi",
        &[autodiff::nn::encoding_dim(2), width, width, 1],
        seed,
    );
    (ps, mlp)
}

#[test]
fn mlp_tangents_are_the_input_gradient() {
    // The tangent outputs equal finite differences of the MLP output in the input points.
    let (ps, mlp) = mlp_setup(16, 5);
    let mut r = Rng::new(4);
    let p = rand_mat(&mut r, 5, 3, -0.5, 0.5);
    let value = |p: &Mat| -> Vec<f32> {
        let mut t = Tape::new();
        let vars = ps.bind(&mut t);
        let (g, _) = encode(p, 2);
        let x = t.leaf(g);
        let y = mlp.forward(&mut t, &vars, x);
        t.val(y).d.clone()
    };
    let mut t = Tape::new();
    let vars = ps.bind(&mut t);
    let (g, dg) = encode(&p, 2);
    let x = t.leaf(g);
    let dx: Vec<Var> = dg.iter().map(|d| t.leaf(d.clone())).collect();
    let (_, dy) = mlp.forward_with_tangents(&mut t, &vars, x, &dx);
    let eps = 1e-3;
    for j in 0..3 {
        let mut pp = p.clone();
        let mut pm = p.clone();
        for i in 0..p.r {
            pp.d[i * 3 + j] += eps;
            pm.d[i * 3 + j] -= eps;
        }
        let (vp, vm) = (value(&pp), value(&pm));
        for i in 0..p.r {
            let fd = (vp[i] - vm[i]) as f64 / (2.0 * eps as f64);
            let an = t.val(dy[j]).d[i] as f64;
            assert!(
                (fd - an).abs() < 2e-3 * (1.0 + fd.abs()),
                "∂ψ/∂p_{j} at point {i}: tangent {an}, finite difference {fd}"
            );
        }
    }
}

#[test]
fn second_order_loss_on_input_gradients_matches_finite_differences() {
    // loss = Σ_i (‖∇_p ψ(p_i)‖² - 1)² + Σ ψ(p_i)²: its parameter gradient needs ∂²ψ/∂p∂θ.
    let (ps, mlp) = mlp_setup(8, 6);
    let mut r = Rng::new(8);
    let p = rand_mat(&mut r, 4, 3, -0.5, 0.5);
    let loss_of = |ps: &ParamSet, grads: bool| -> (f64, Vec<Mat>) {
        let mut t = Tape::new();
        let vars = ps.bind(&mut t);
        let (g, dg) = encode(&p, 2);
        let x = t.leaf(g);
        let dx: Vec<Var> = dg.iter().map(|d| t.leaf(d.clone())).collect();
        let (y, dy) = mlp.forward_with_tangents(&mut t, &vars, x, &dx);
        let sq: Vec<Var> = dy.iter().map(|d| t.mul(*d, *d)).collect();
        let n2 = t.add(sq[0], sq[1]);
        let n2 = t.add(n2, sq[2]);
        let c = t.add_scalar(n2, -1.0);
        let c2 = t.mul(c, c);
        let y2 = t.mul(y, y);
        let s = t.add(c2, y2);
        let loss = t.sum(s);
        let l = t.val(loss).d[0] as f64;
        if !grads {
            return (l, vec![]);
        }
        let g = t.backward(loss);
        (l, g.of_leaves(&vars, &ps.mats))
    };
    let (_, an) = loss_of(&ps, true);
    let eps = 1e-3f32;
    let mut checked = 0;
    for k in 0..ps.mats.len() {
        for i in (0..ps.mats[k].d.len()).step_by(3) {
            let mut a = ps.clone();
            a.mats[k].d[i] += eps;
            let mut b = ps.clone();
            b.mats[k].d[i] -= eps;
            let fd = (loss_of(&a, false).0 - loss_of(&b, false).0) / (2.0 * eps as f64);
            let g = an[k].d[i] as f64;
            assert!(
                (fd - g).abs() < 1e-2 * (1.0 + fd.abs()),
                "{}[{i}]: analytic {g}, finite difference {fd}",
                ps.names[k]
            );
            checked += 1;
        }
    }
    assert!(checked > 50);
}

#[test]
fn large_products_are_bit_identical_with_one_and_two_threads() {
    let mut r = Rng::new(11);
    let a = rand_mat(&mut r, 3000, 64, -1.0, 1.0);
    let b = rand_mat(&mut r, 64, 48, -1.0, 1.0);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut t = Tape::new();
            let va = t.leaf(a.clone());
            let vb = t.leaf(b.clone());
            let c = t.matmul(va, vb);
            let s = t.softplus(c);
            let l = t.sum(s);
            let g = t.backward(l);
            (
                t.val(c).clone(),
                g.get(va).unwrap().clone(),
                g.get(vb).unwrap().clone(),
            )
        })
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn adam_and_clipping() {
    use autodiff::optim::{clip_global_norm, Adam};
    // Adam minimises a quadratic.
    let mut p = vec![Mat::from_vec(1, 2, vec![3.0, -2.0])];
    let mut opt = Adam::new(0.1, &p);
    for _ in 0..500 {
        let g = vec![Mat::from_vec(1, 2, vec![2.0 * p[0].d[0], 2.0 * p[0].d[1]])];
        opt.step(&mut p, &g);
    }
    assert!(p[0].d.iter().all(|x| x.abs() < 1e-2), "{:?}", p[0].d);
    let mut g = vec![Mat::from_vec(1, 2, vec![3.0, 4.0])];
    assert_eq!(clip_global_norm(&mut g, 1.0), 5.0);
    assert!((g[0].d[0] - 0.6).abs() < 1e-6 && (g[0].d[1] - 0.8).abs() < 1e-6);
}

#[test]
fn encoding_on_tape_matches_the_constant_encoding_and_finite_differences() {
    let mut r = Rng::new(12);
    let p = rand_mat(&mut r, 3, 3, -0.5, 0.5);
    let (g, dg) = encode(&p, 3);
    let mut t = Tape::new();
    let pv = t.leaf(p.clone());
    let (gv, dgv) = autodiff::nn::encode_on_tape(&mut t, pv, 3);
    assert_eq!(t.val(gv).c, g.c);
    for (a, b) in t.val(gv).d.iter().zip(&g.d) {
        assert!((a - b).abs() < 1e-6);
    }
    for j in 0..3 {
        for (a, b) in t.val(dgv[j]).d.iter().zip(&dg[j].d) {
            assert!((a - b).abs() < 1e-5);
        }
    }
    check(
        "encode_on_tape",
        vec![p.clone()],
        |t, v| autodiff::nn::encode_on_tape(t, v[0], 3).0,
        1e-3,
        3e-3,
    );
    check(
        "encode_on_tape d/dp",
        vec![p],
        |t, v| autodiff::nn::encode_on_tape(t, v[0], 3).1[1],
        1e-3,
        3e-3,
    );
}

/// An MLP with the given sizes on a fresh parameter set, and a tape holding everything.
fn fused_case(sizes: &[usize], rows: usize, seed: u64) -> (ParamSet, Mlp, Mat, [Mat; 2]) {
    let mut ps = ParamSet::default();
    let mlp = Mlp::new(&mut ps, "psi", sizes, seed);
    // Non-zero biases, so every term of the backward is exercised.
    for k in 0..ps.mats.len() {
        if ps.names[k].ends_with("bias") {
            let mut r = Rng::new(seed + k as u64);
            for v in ps.mats[k].d.iter_mut() {
                *v = r.uniform() - 0.5;
            }
        }
    }
    let mut r = Rng::new(seed + 100);
    let x = rand_mat(&mut r, rows, sizes[0], -1.0, 1.0);
    let dx = [
        rand_mat(&mut r, rows, sizes[0], -1.0, 1.0),
        rand_mat(&mut r, rows, sizes[0], -1.0, 1.0),
    ];
    (ps, mlp, x, dx)
}

/// loss = Σ (t¹ − 0.3)² + Σ t¹ t² + Σ ψ² on either path; returns (ψ, tangents, gradients of
/// every parameter, of x and of both tangent inputs).
fn fused_or_generic(
    fused: bool,
    ps: &ParamSet,
    mlp: &Mlp,
    x: &Mat,
    dx: &[Mat; 2],
) -> (Vec<Mat>, Vec<Mat>) {
    let mut t = Tape::new();
    let vars = ps.bind(&mut t);
    let xv = t.leaf(x.clone());
    let dv: Vec<Var> = dx.iter().map(|d| t.leaf(d.clone())).collect();
    let (y, ts) = if fused {
        mlp.value_and_tangents(&mut t, &vars, xv, &dv)
    } else {
        mlp.forward_with_tangents(&mut t, &vars, xv, &dv)
    };
    let a = t.add_scalar(ts[0], -0.3);
    let a2 = t.mul(a, a);
    let b = t.mul(ts[0], ts[1]);
    let y2 = t.mul(y, y);
    let s = t.add(a2, b);
    let s = t.add(s, y2);
    let loss = t.sum(s);
    let g = t.backward(loss);
    let values = vec![t.val(y).clone(), t.val(ts[0]).clone(), t.val(ts[1]).clone()];
    let mut grads: Vec<Mat> = vars.iter().map(|v| g.get(*v).unwrap().clone()).collect();
    grads.push(g.get(xv).unwrap().clone());
    grads.extend(dv.iter().map(|v| g.get(*v).unwrap().clone()));
    (values, grads)
}

#[test]
fn fused_mlp_matches_the_generic_tape() {
    // One to four layers; 1100 rows span three row blocks.
    for (sizes, rows) in [
        (vec![5usize, 1], 7usize),
        (vec![5, 12, 1], 1100),
        (vec![15, 32, 32, 32, 1], 1100),
    ] {
        let (ps, mlp, x, dx) = fused_case(&sizes, rows, 3);
        let (va, ga) = fused_or_generic(true, &ps, &mlp, &x, &dx);
        let (vb, gb) = fused_or_generic(false, &ps, &mlp, &x, &dx);
        for (what, a, b) in va
            .iter()
            .zip(&vb)
            .map(|(a, b)| ("value", a, b))
            .chain(ga.iter().zip(&gb).map(|(a, b)| ("gradient", a, b)))
        {
            assert_eq!((a.r, a.c), (b.r, b.c));
            let scale = b.d.iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
            for (i, (p, q)) in a.d.iter().zip(&b.d).enumerate() {
                assert!(
                    (p - q).abs() <= 2e-5 * scale,
                    "{sizes:?} {what} element {i}: fused {p}, generic {q}"
                );
            }
        }
    }
}

#[test]
fn fused_mlp_matches_finite_differences_in_every_input() {
    // Weights, biases, the input and the tangents: first derivatives of the op's outputs,
    // which for the tangent outputs are the second derivatives ∂²ψ/∂x∂θ.
    let (ps, mlp, x, dx) = fused_case(&[4, 6, 5, 1], 3, 8);
    let mut inputs = ps.mats.clone();
    inputs.push(x);
    inputs.extend(dx);
    let nl = mlp.idx.len();
    check(
        "mlp_grad",
        inputs,
        |t, v| {
            let params: Vec<(Var, Var)> = (0..nl).map(|l| (v[2 * l], v[2 * l + 1])).collect();
            t.mlp_grad(v[2 * nl], &v[2 * nl + 1..], &params)
        },
        1e-3,
        3e-3,
    );
}

#[test]
fn fused_mlp_is_bit_identical_with_one_and_two_threads() {
    let (ps, mlp, x, dx) = fused_case(&[15, 48, 48, 1], 2100, 9);
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| fused_or_generic(true, &ps, &mlp, &x, &dx))
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn a_backward_to_the_parameters_gives_their_bits_and_no_gradient_to_the_inputs() {
    // The fused op and the generic tangent path on the same encoded points (both with
    // constant inputs), over more rows than one block, and a product with a constant factor.
    let (ps, mlp) = mlp_setup(8, 3);
    let mut r = Rng::new(9);
    let p = rand_mat(&mut r, 700, 3, -0.5, 0.5);
    let target = rand_mat(&mut r, 700, 1, -1.0, 1.0);
    let mut t = Tape::new();
    let vars = ps.bind(&mut t);
    let (g, dg) = encode(&p, 2);
    let x = t.leaf(g);
    let dx: Vec<Var> = dg.iter().map(|d| t.leaf(d.clone())).collect();
    let (y, dy) = mlp.value_and_tangents(&mut t, &vars, x, &dx);
    let (y2, dy2) = mlp.forward_with_tangents(&mut t, &vars, x, &dx);
    let tv = t.leaf(target);
    let e = t.sub(y, tv);
    let e2 = t.mul(e, e);
    let w = t.mul(dy[0], dy2[1]);
    let s = t.add(e2, w);
    let s = t.add(s, y2);
    let s = t.add(s, dy[2]);
    let loss = t.sum(s);
    let full = t.backward(loss);
    let pruned = t.backward_to(loss, &vars);
    for (v, name) in vars.iter().zip(&ps.names) {
        let (a, b) = (full.get(*v).unwrap(), pruned.get(*v).unwrap());
        assert!(
            a.d.iter()
                .zip(&b.d)
                .all(|(u, w)| u.to_bits() == w.to_bits()),
            "{name} differs"
        );
    }
    for input in std::iter::once(x).chain(dx.iter().copied()).chain([tv]) {
        assert!(full.get(input).is_some());
        assert!(pruned.get(input).is_none());
    }
}
