//! `npf capture check` on a hand-made capture: what it reports, and each problem named by file.

mod common;

use std::path::Path;

fn png(path: &Path, w: usize, h: usize, channels: usize, f: impl Fn(usize, usize) -> u8) {
    let data: Vec<u8> = (0..w * h)
        .flat_map(|i| std::iter::repeat_n(f(i % w, i / w), channels))
        .collect();
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, geom::io::encode_png(w, h, channels, &data).unwrap()).unwrap();
}

/// Two 8x6 views, a JPEG and a PNG in `images/`, named without extension; a goal and a box.
fn capture(dir: &Path) {
    let frame = |name: &str, x: f64| {
        serde_json::json!({"file_path": format!("images/{name}"),
            "transform_matrix": [[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1]]})
    };
    let t = serde_json::json!({"fl_x": 8.0, "fl_y": 8.0, "cx": 4.0, "cy": 3.0, "w": 8, "h": 6,
        "camera_model": "OPENCV", "k1": -0.01, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": [frame("a", 0.0), frame("b", 0.1)]});
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::write(dir.join("transforms.json"), t.to_string()).unwrap();
    std::fs::write(
        dir.join("objects.json"),
        r#"{"goal": "cup", "objects": ["cup", "box"]}"#,
    )
    .unwrap();
    let rgb = vec![128u8; 8 * 6 * 3];
    let mut jpeg = Vec::new();
    jpeg_encoder::Encoder::new(&mut jpeg, 90)
        .encode(&rgb, 8, 6, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    std::fs::write(dir.join("images/a.jpg"), jpeg).unwrap();
    png(&dir.join("images/b.png"), 8, 6, 3, |_, _| 90);
    for view in ["a", "b"] {
        png(
            &dir.join(format!("masks/{view}_cup.png")),
            8,
            6,
            1,
            |u, v| {
                if (2..4).contains(&u) && (2..4).contains(&v) {
                    255
                } else {
                    0
                }
            },
        );
    }
    png(&dir.join("masks/a_box.png"), 8, 6, 1, |u, _| {
        if u >= 6 {
            255
        } else {
            0
        }
    });
}

fn check(dir: &Path) -> (i32, String) {
    let out = common::npf(dir, &["capture", "check", "."]);
    (
        out.status.code().unwrap(),
        String::from_utf8(out.stdout).unwrap(),
    )
}

#[test]
fn capture_check_reports_views_lens_and_objects_and_names_each_problem() {
    let dir = std::env::temp_dir().join(format!("npf-capture-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    capture(&dir);
    // b has no mask of the box: one problem, naming the file.
    let (code, out) = check(&dir);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("views: 2"), "{out}");
    assert!(out.contains("OPENCV k1 -0.01"), "{out}");
    assert!(out.contains("masks/b_box.png: missing"), "{out}");
    assert!(out.contains("1 problem(s)"), "{out}");
    // With it (empty: the box is not seen in b), no problem; the counts per object.
    png(&dir.join("masks/b_box.png"), 8, 6, 1, |_, _| 0);
    let (code, out) = check(&dir);
    assert_eq!(code, 0, "{out}");
    assert!(
        out.contains("cup (id 1): in the masks of 2 of the 2 views read"),
        "{out}"
    );
    assert!(
        out.contains("box (id 2): in the masks of 1 of the 2 views read"),
        "{out}"
    );
    assert!(out.contains("no problems"), "{out}");
    // Overlapping masks, a wrong-size mask and an unsupported lens: each named.
    png(&dir.join("masks/b_box.png"), 8, 6, 1, |u, v| {
        if u == 2 && v == 2 {
            255
        } else {
            0
        }
    });
    let (code, out) = check(&dir);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("masks must not overlap"), "{out}");
    assert!(
        out.contains("pixel (x 2, y 2)"),
        "the overlap at x, y: {out}"
    );
    png(&dir.join("masks/b_box.png"), 4, 3, 1, |_, _| 0);
    let (_, out) = check(&dir);
    assert!(
        out.contains("masks/b_box.png: mask is 4x3, the view is 8x6"),
        "{out}"
    );
    let t = std::fs::read_to_string(dir.join("transforms.json")).unwrap();
    std::fs::write(
        dir.join("transforms.json"),
        t.replace("\"OPENCV\"", "\"OPENCV_FISHEYE\""),
    )
    .unwrap();
    let (code, out) = check(&dir);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.contains("camera_model `OPENCV_FISHEYE` is not supported (supported: PINHOLE, OPENCV"),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn capture_check_goes_on_past_a_missing_image_and_names_a_bad_rle_by_its_annotation() {
    let dir = std::env::temp_dir().join(format!("npf-capture-partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    capture(&dir);
    // b's image gone and a's box mask gone: both are listed, not only the first.
    std::fs::remove_file(dir.join("images/b.png")).unwrap();
    std::fs::remove_file(dir.join("masks/a_box.png")).unwrap();
    let (code, out) = check(&dir);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("images/b"), "the missing image: {out}");
    assert!(
        out.contains("masks/a_box.png: missing"),
        "the view that is there: {out}"
    );
    assert!(out.contains("2 problem(s)"), "{out}");
    // COCO annotations with an RLE whose counts are not numbers.
    capture(&dir);
    std::fs::remove_dir_all(dir.join("masks")).unwrap();
    let coco = serde_json::json!({
    "images": [{"id": 1, "file_name": "a.jpg", "width": 8, "height": 6},
               {"id": 2, "file_name": "b.png", "width": 8, "height": 6}],
    "categories": [{"id": 1, "name": "cup"}, {"id": 2, "name": "box"}],
    "annotations": [
        {"image_id": 1, "category_id": 1, "segmentation": [[2, 2, 4, 2, 4, 4]]},
        {"image_id": 2, "category_id": 1, "segmentation": {"size": [6, 8], "counts": [1, "x"]}}
    ]});
    std::fs::write(dir.join("annotations.json"), coco.to_string()).unwrap();
    let (code, out) = check(&dir);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.contains("annotations[1] (image_id 2, category_id 1)") && out.contains("`counts`"),
        "{out}"
    );
    assert!(!out.contains("untagged"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}
