//! `npf plan` and `npf field` against independent truths: the pipeline's own plans for the same
//! start, and finite differences of the potential the command writes.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

mod common;

use common::{npf, npf_ok, output_path};

/// A copy of the project with `ci`'s planning nodes computed (once for all tests here).
fn project() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = common::copy_project("queries");
        npf_ok(&dir, &["run", "ci", "--only", "plan_npf", "--no-report"]);
        npf_ok(&dir, &["run", "ci", "--only", "plan_arm", "--no-report"]);
        dir
    })
}

fn stdout_of(dir: &Path, args: &[&str]) -> String {
    String::from_utf8(npf_ok(dir, args).stdout).unwrap()
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

/// A float64 `.npy` as numpy writes it (version 1.0, header padded to 64 bytes).
fn npy_f64(shape: &[usize], data: &[f64]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let mut header = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': ({},), }}",
        dims.join(", ")
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend((header.len() as u16).to_le_bytes());
    b.extend(header.as_bytes());
    for v in data {
        b.extend(v.to_le_bytes());
    }
    b
}

fn read_f32(p: &Path, ndim: usize) -> (Vec<usize>, Vec<f32>) {
    geom::io::decode_npy_f32(&std::fs::read(p).unwrap(), &p.display().to_string(), ndim).unwrap()
}

/// `npf plan NODE --json --start …` from a start of `starts.json`.
fn plan_from(dir: &Path, node: &str, start: &serde_json::Value) -> std::process::Output {
    let pose: Vec<String> = start["position"]
        .as_array()
        .unwrap()
        .iter()
        .chain(start["quat_wxyz"].as_array().unwrap())
        .map(|v| v.to_string())
        .collect();
    let mut args = vec!["plan", node, "--json", "--start"];
    args.extend(pose.iter().map(String::as_str));
    npf(dir, &args)
}

const PLAN_NODE: &str = "plan_npf_nav[scene=ci,variant=clean]";
const MODEL_NODE: &str = "distill[scene=ci,variant=clean]";

#[test]
fn npf_plan_from_a_pipeline_start_reproduces_the_pipelines_plan() {
    let dir = project();
    let starts = read_json(&output_path(dir, "starts[scene=ci]", "starts.json"));
    let plans = read_json(&output_path(dir, PLAN_NODE, "plans.json"));
    for (i, s) in starts.as_array().unwrap().iter().enumerate() {
        let out = plan_from(dir, PLAN_NODE, s);
        let q: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let want = &plans["plans"][i];
        assert_eq!(q["plan"]["status"], want["status"], "start {i}");
        // Exit 0 only for a plan that reached.
        assert_eq!(
            out.status.success(),
            want["status"] == "Reached",
            "start {i}"
        );
        assert_eq!(
            q["plan"]["path"], want["path"],
            "start {i}: the same descent"
        );
    }
}

#[test]
fn npf_plan_on_a_whole_arm_node_reproduces_its_plan_joints_included() {
    let dir = project();
    let node = "plan_arm_nav[scene=ci,variant=clean]";
    let starts = read_json(&output_path(dir, "starts[scene=ci]", "starts.json"));
    let plans = read_json(&output_path(dir, node, "plans.json"));
    for (i, s) in starts.as_array().unwrap().iter().enumerate() {
        let q: serde_json::Value = serde_json::from_slice(&plan_from(dir, node, s).stdout).unwrap();
        let want = &plans["plans"][i];
        assert_eq!(q["plan"]["path"], want["path"], "start {i}");
        assert_eq!(
            q["plan"]["arm"]["joints"], want["arm"]["joints"],
            "start {i}"
        );
        assert!(
            !want["arm"]["joints"].as_array().unwrap().is_empty(),
            "start {i}"
        );
    }
}

#[test]
fn npf_plan_refuses_a_node_it_cannot_plan_on_and_a_zero_quaternion() {
    let dir = project();
    let out = npf(
        dir,
        &[
            "plan",
            "grasp[scene=ci]",
            "--start",
            "0.6",
            "0",
            "0.3",
            "0",
            "1",
            "0",
            "0",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("is a `grasp` node"),
        "{err}"
    );
    let out = npf(
        dir,
        &[
            "plan", PLAN_NODE, "--start", "0.6", "0", "0.3", "0", "0", "0", "0",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("quaternion (QW QX QY QZ) is zero"), "{err}");
}

/// `npf field` on the rows of `data` (N×`cols`): φ (N) and its gradients (N×3 or N×6).
fn field_at(dir: &Path, tag: &str, cols: usize, data: &[f64]) -> (Vec<f32>, Vec<f32>, PathBuf) {
    let n = data.len() / cols;
    let file = dir.join(format!("{tag}.npy"));
    std::fs::write(&file, npy_f64(&[n, cols], data)).unwrap();
    let out = dir.join(format!("{tag}-out"));
    let (file, out_s) = (file.to_str().unwrap(), out.to_str().unwrap());
    stdout_of(
        dir,
        &["field", MODEL_NODE, "--points", file, "--out", out_s],
    );
    let (shape, phi) = read_f32(&out.join("phi.npy"), 1);
    assert_eq!(shape, [n]);
    let (gshape, grad) = read_f32(&out.join("grad.npy"), 2);
    assert_eq!(gshape, [n, if cols == 3 { 3 } else { 6 }]);
    (phi, grad, out)
}

/// φ at `poses` (N×7) by `npf field`.
fn phi_at(dir: &Path, tag: &str, poses: &[[f64; 7]]) -> (Vec<f32>, Vec<f32>, PathBuf) {
    let flat: Vec<f64> = poses.iter().flatten().copied().collect();
    field_at(dir, tag, 7, &flat)
}

#[test]
fn npf_field_gradients_match_finite_differences_of_the_potential_it_writes() {
    let dir = project();
    let q = nalgebra::UnitQuaternion::from_euler_angles(0.3, -2.6, 0.8);
    let base = [0.62, -0.12, 0.21];
    let pose =
        |x: [f64; 3], q: &nalgebra::UnitQuaternion<f64>| [x[0], x[1], x[2], q.w, q.i, q.j, q.k];
    let h = 2e-3;
    let mut poses = vec![pose(base, &q)];
    for k in 0..3 {
        for s in [1.0, -1.0] {
            let mut x = base;
            x[k] += s * h;
            poses.push(pose(x, &q));
        }
    }
    for k in 0..3 {
        for s in [1.0, -1.0] {
            // A world-frame rotation by ±h about axis k, applied on the left.
            let mut axis = nalgebra::Vector3::zeros();
            axis[k] = s * h;
            let dq = nalgebra::UnitQuaternion::from_scaled_axis(axis);
            poses.push(pose(base, &(dq * q)));
        }
    }
    let (phi, grad, out) = phi_at(dir, "fd", &poses);
    for k in 0..6 {
        let fd = (phi[1 + 2 * k] as f64 - phi[2 + 2 * k] as f64) / (2.0 * h);
        let g = grad[k] as f64;
        assert!(
            // f32 rounding of φ over 2h is below 5e-4 here; the rotational components are
            // small (≈ 0.01), so the floor must be too.
            (fd - g).abs() <= 0.03 * g.abs() + 5e-4,
            "component {k}: finite difference {fd}, npf field {g}"
        );
    }
    // ci's distill trains the clearance head: ρ̂ is written too, in [0, 1].
    let (_, rho) = read_f32(&out.join("rho.npy"), 1);
    assert_eq!(rho.len(), poses.len());
    assert!(rho.iter().all(|r| (0.0..=1.0).contains(r)), "{rho:?}");
}

#[test]
fn npf_field_refuses_arrays_that_are_neither_points_nor_poses() {
    let dir = project();
    let file = dir.join("bad.npy");
    std::fs::write(&file, npy_f64(&[2, 4], &[0.5; 8])).unwrap();
    let out = npf(
        dir,
        &[
            "field",
            MODEL_NODE,
            "--points",
            file.to_str().unwrap(),
            "--out",
            "x",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("shape 2×4; want N×3 points or N×7 poses"),
        "{err}"
    );
}

#[test]
fn npf_field_at_points_sums_to_the_pose_potential_over_the_three_gripper_points() {
    let dir = project();
    // The model's points (model.json), not the grasp file's finger tips: the palm-and-tips
    // triangle is centred on the TCP.
    let model = read_json(&output_path(dir, MODEL_NODE, "model.json"));
    let off = |k: &str| -> nalgebra::Vector3<f64> {
        let v: Vec<f64> = serde_json::from_value(model["grasp"][k].clone()).unwrap();
        nalgebra::Vector3::new(v[0], v[1], v[2])
    };
    assert!(off("o_c").norm() > 0.01, "the centre point is off the TCP");
    let q = nalgebra::UnitQuaternion::from_euler_angles(2.9, 0.2, -1.1);
    let x = nalgebra::Vector3::new(0.7, 0.1, 0.18);
    let (phi, _, _) = phi_at(dir, "pose", &[[x.x, x.y, x.z, q.w, q.i, q.j, q.k]]);
    let pts: Vec<nalgebra::Vector3<f64>> = ["o_c", "o_l", "o_r"]
        .iter()
        .map(|k| x + q * off(k))
        .collect();
    let flat: Vec<f64> = pts.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
    let (psi, _, _) = field_at(dir, "points", 3, &flat);
    let sum: f64 = psi.iter().map(|&v| v as f64).sum();
    assert!(
        (sum - phi[0] as f64).abs() < 1e-4 * sum.abs().max(1.0),
        "Σψ {sum} vs φ {}",
        phi[0]
    );
}

#[test]
fn npf_plan_exits_non_zero_without_a_plan_and_warns_of_a_start_in_an_object_below_the_table_or_out_of_reach(
) {
    let dir = project();
    let plan = |xyz: [&str; 3]| {
        let mut args = vec!["plan", PLAN_NODE, "--start"];
        args.extend(xyz);
        args.extend(["0", "1", "0", "0"]);
        let out = npf(dir, &args);
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    // ci's wall is the box 0.60–0.80 × −0.22…−0.18 × 0–0.16 m: its centre is in collision.
    let (code, err) = plan(["0.70", "-0.20", "0.08"]);
    assert!(err.contains("inside `wall`"), "{err}");
    assert_ne!(code, Some(2), "a warning, not an error: {err}");
    let (_, err) = plan(["0.70", "0.30", "-0.05"]);
    assert!(
        err.contains("inside `table`") || err.contains("below the table"),
        "{err}"
    );
    let (code, err) = plan(["15.0", "0.0", "0.30"]);
    assert!(err.contains("cannot reach the start"), "{err}");
    // The field does not lead back from 15 m within the iteration budget: no plan, exit 1.
    assert_eq!(code, Some(1), "{err}");
    // A free start within reach warns of nothing.
    let (_, err) = plan(["0.70", "0.30", "0.20"]);
    assert!(!err.contains("warning"), "{err}");
}
