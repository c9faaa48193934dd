use autodiff::nn::{encode, Mlp, ParamSet};
use autodiff::{Mat, Tape};
fn main() {
    let mut ps = ParamSet::default();
    let mlp = Mlp::new(&mut ps, "psi", &[39, 128, 128, 128, 128, 1], 1);
    let p = Mat::from_vec(
        192,
        3,
        (0..192 * 3)
            .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
            .collect(),
    );
    let t0 = std::time::Instant::now();
    let mut tm = [0f64; 3];
    for _ in 0..200 {
        let a = std::time::Instant::now();
        let (enc, denc) = encode(&p, 6);
        let mut t = Tape::new();
        let vars = ps.bind(&mut t);
        let b = std::time::Instant::now();
        let x = t.leaf(enc);
        let dx: Vec<_> = denc.into_iter().map(|d| t.leaf(d)).collect();
        let (psi, g) = mlp.forward_with_tangents(&mut t, &vars, x, &dx);
        std::hint::black_box((t.val(psi).d[0], t.val(g[0]).d[0]));
        let c = std::time::Instant::now();
        tm[0] += (b - a).as_secs_f64();
        tm[1] += (c - b).as_secs_f64();
    }
    println!(
        "total {:.1} us/call: setup {:.1} us, mlp {:.1} us",
        t0.elapsed().as_secs_f64() * 1e6 / 200.0,
        tm[0] * 1e6 / 200.0,
        tm[1] * 1e6 / 200.0
    );
    let a = Mat::from_vec(192, 128, vec![0.5; 192 * 128]);
    let w = Mat::from_vec(128, 128, vec![0.01; 128 * 128]);
    let t0 = std::time::Instant::now();
    for _ in 0..1000 {
        std::hint::black_box(autodiff::matmul_ab(&a, &w));
    }
    println!(
        "matmul 192x128x128: {:.1} us",
        t0.elapsed().as_secs_f64() * 1e3
    );
    let mut t = Tape::new();
    let av = t.leaf(a.clone());
    let t0 = std::time::Instant::now();
    for _ in 0..1000 {
        t.softplus(av);
    }
    println!("softplus 24k: {:.1} us", t0.elapsed().as_secs_f64() * 1e3);
}
