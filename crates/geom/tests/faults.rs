//! Numerical and format faults in user input stop with an error naming the file and the field:
//! a degenerate camera, a corrupted image. (NaN and zero-size objects in scene files: scenes.rs;
//! NaN in training: field's training.rs.)

use geom::camera::parse_transforms;

const GOOD: &str = r#"{"w": 64, "h": 48, "fl_x": 50.0, "fl_y": 50.0, "cx": 32.0, "cy": 24.0,
  "frames": [{"file_path": "images/000.png", "transform_matrix": [[1,0,0,0.5],[0,1,0,0],[0,0,1,1.2],[0,0,0,1]]}]}"#;

fn err(text: &str) -> String {
    format!(
        "{:#}",
        parse_transforms(text, "cap/transforms.json").unwrap_err()
    )
}

#[test]
fn degenerate_cameras_are_refused_with_the_file_and_field() {
    assert!(parse_transforms(GOOD, "cap/transforms.json").is_ok());
    let e = err(&GOOD.replace("[[1,0,0,0.5]", "[[2,0,0,0.5]"));
    assert!(
        e.contains("cap/transforms.json") && e.contains("orthonormal"),
        "{e}"
    );
    let e = err(&GOOD.replace("\"fl_x\": 50.0", "\"fl_x\": 0.0"));
    assert!(
        e.contains("cap/transforms.json") && e.contains("focal"),
        "{e}"
    );
    let e = err(&GOOD.replace("[0,0,1,1.2]", "[0,0,1,1e999]"));
    assert!(e.contains("cap/transforms.json"), "{e}");
    let e = err(&GOOD.replace("\"w\": 64", "\"w\": 0"));
    assert!(
        e.contains("cap/transforms.json") && e.contains("image size"),
        "{e}"
    );
}

#[test]
fn a_truncated_image_is_an_error_naming_it() {
    let png = geom::io::encode_png(4, 4, 3, &[7u8; 48]).unwrap();
    for cut in [8, png.len() / 2, png.len() - 13] {
        let e = geom::io::decode_png(&png[..cut], "cap/images/000.png").unwrap_err();
        assert!(e.to_string().contains("cap/images/000.png"), "{e}");
    }
}
