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
    let l = svg(&out, "losses_ci.svg");
    for text in ["training step", "log scale", "L_c", "L_g"] {
        assert!(l.contains(text), "losses_ci.svg lacks `{text}`");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
