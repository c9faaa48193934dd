//! `npf report`'s figures: every figure comes as PNG and SVG, with axes in metres, the methods
//! it draws named in its key, colour bars on the field slices and a log axis on the losses; the
//! Markdown links both files.

mod common;

use std::path::Path;

fn svg(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// The width and height in a PNG's IHDR chunk.
fn png_size(dir: &Path, name: &str) -> (u32, u32) {
    let b = std::fs::read(dir.join(name)).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "{name} is not a PNG");
    let be = |i: usize| u32::from_be_bytes(b[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn the_ci_reports_figures_have_axes_keys_and_colour_bars_in_svg_and_png() {
    let dir = common::copy_project("report");
    common::npf_ok(&dir, &["run", "ci"]);
    let out = dir.join("reports/ci");
    let md = std::fs::read_to_string(out.join("README.md")).unwrap();
    for stem in ["trajectories_ci", "potential_ci", "losses_ci"] {
        assert!(
            md.contains(&format!("({stem}.png) ([SVG]({stem}.svg))")),
            "README.md does not link {stem} as PNG and SVG"
        );
        let (w, h) = png_size(&out, &format!("{stem}.png"));
        let doc = svg(&out, &format!("{stem}.svg"));
        assert!(
            doc.contains(&format!(r#"width="{w}" height="{h}""#)),
            "{stem}: the SVG and the PNG differ in size ({w}x{h})"
        );
    }
    let t = svg(&out, "trajectories_ci.svg");
    for text in [
        "x (m)",
        "y (m)",
        "z (m)",
        "top view",
        "side view",
        "NPF SE(3) + nav. function",
        "GT geometry + RRT*",
        "grasp position x*",
        "blocked start",
    ] {
        assert!(t.contains(text), "trajectories_ci.svg lacks `{text}`");
    }
    let p = svg(&out, "potential_ci.svg");
    for text in ["x (m)", "y (m)", "D (m)", "φ (2nd–98th percentile)"] {
        assert!(p.contains(text), "potential_ci.svg lacks `{text}`");
    }
    // The fields' planning rows say how their paths ran on D (the ci study has fidelity steps
    // on both fields' plans), and the executed rows do not (their paths are not the plans').
    assert!(
        md.contains("## The paths on the navigation function")
            && md.contains("| ci | NPF SE(3) + nav. function | clean | 3 |")
            && md.contains("| ci | NPF SE(3), image only | clean | 3 |"),
        "README.md lacks the fields' paths on D"
    );
    let jsonl = std::fs::read_to_string(out.join("results.jsonl")).unwrap();
    let rows: Vec<serde_json::Value> = jsonl
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    for r in &rows {
        // The two fields' plans have fidelity steps in `ci`; the whole-arm plans have none.
        let on_d = ["npf_nav", "npf_img"].contains(&r["method"].as_str().unwrap())
            && r["protocol"] == "planning";
        assert_eq!(
            r.get("on_d").is_some(),
            on_d,
            "on_d on the fields' planning rows only: {r}"
        );
        if on_d {
            let e = r["on_d"]["entered"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&e), "{r}");
        }
    }
    let l = svg(&out, "losses_ci.svg");
    for text in ["training step", "log scale", "L_c", "L_g"] {
        assert!(l.contains(text), "losses_ci.svg lacks `{text}`");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_report_refuses_an_edited_audit_naming_the_node_and_the_file() {
    let dir = common::copy_project("report-tamper");
    common::npf_ok(&dir, &["run", "ci"]);
    let node = "audit_plan_rrt_gt[scene=ci]";
    let audit = common::output_path(&dir, node, "audit.json");
    let text = std::fs::read_to_string(&audit).unwrap();
    let edited = text.replacen("\"cf_gt\": true", "\"cf_gt\": false", 1);
    assert_ne!(text, edited, "no cf_gt to edit in {}", audit.display());
    let mut perm = std::fs::metadata(&audit).unwrap().permissions();
    #[allow(clippy::permissions_set_readonly_false)]
    perm.set_readonly(false);
    std::fs::set_permissions(&audit, perm).unwrap();
    std::fs::write(&audit, edited).unwrap();
    let out_dir = dir.join("tampered-report");
    let out = common::npf(&dir, &["report", "ci", "--out", out_dir.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "published an edited audit: {err}");
    assert!(err.contains(node) && err.contains("audit.json"), "{err}");
    assert!(
        !out_dir.join("results.csv").exists(),
        "a results table was written"
    );
    // A run recomputes the damaged node; the report then reads.
    common::npf_ok(&dir, &["run", "ci", "--locked"]);
    common::npf_ok(&dir, &["report", "ci", "--out", out_dir.to_str().unwrap()]);
}
