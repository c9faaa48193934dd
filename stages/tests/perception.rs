//! The perception stages end to end on the bundled `ci` scene, through the runner.

use std::path::{Path, PathBuf};

use flow::exec::{execute, RunOptions, RunReport};
use flow::{Plan, Spec, Store};

const PIPELINE: &str = r#"(
    sources: { "scene_file": "scenes/{scene}.ron", "meshes": "scenes/meshes", "capture": "captures/{scene}" },
    steps: {
        "scene": (inputs: { "file": "scene_file", "meshes": "meshes" }),
        "render": (inputs: { "scene": "scene" }),
        "import": (inputs: { "capture": "capture" }),
        "masks": (inputs: { "views": "render" }),
        "fields2d": (inputs: { "masks": "masks" }),
        "grasp": (inputs: { "scene": "scene" }),
        "starts": (inputs: { "scene": "scene", "grasp": "grasp" }),
        "preview": (inputs: { "views": "render", "masks": "masks", "grasp": "grasp", "starts": "starts" }),
        "hull": (inputs: { "views": "render", "masks": "masks", "scene": "scene" }),
        "navfn": (inputs: { "hull": "hull", "grasp": "grasp", "scene": "scene" }),
        "train": (inputs: { "views": "render", "fields": "fields2d", "masks": "masks", "grasp": "grasp" }, params: {
            "model": { "width": 32, "depth": 2, "psi_width": 32, "psi_depth": 3, "features": 8, "colour_width": 16 },
            "train": { "steps": 60, "rays": 128, "samples": 16, "poses": 128, "log_every": 20, "val_poses": 256 },
        }),
        "distill": (inputs: { "model": "train", "navfn": "navfn" }, params: { "distill": { "rounds": 2, "steps_per_round": 20, "poses": 128, "val_points": 256 } }),
        "plan_npf": (inputs: { "model": "distill", "starts": "starts", "grasp": "grasp" }),
    },
    studies: {
        "rendered": (scenes: ["ci"], targets: ["fields2d", "preview"]),
        "imported": (scenes: ["ci"], targets: ["fields2d"], variants: [(name: "imp", inputs: { "masks.views": "import" })]),
        "nav": (scenes: ["ci"], targets: ["navfn", "starts"]),
        "distilled": (scenes: ["ci"], targets: ["distill"]),
        "planned": (scenes: ["ci"], targets: ["plan_npf"]),
        "fat": (scenes: ["ci"], targets: ["navfn"], variants: [(name: "fat", params: { "navfn.inflation": 0.3, "navfn.goal_margin": null })]),
        "near": (scenes: ["near"], targets: ["navfn"]),
        "margin": (scenes: ["near"], targets: ["navfn"], params: { "navfn.inflation": 0.12 }),
        "closed": (scenes: ["near"], targets: ["navfn"], params: { "navfn.inflation": 0.12, "navfn.goal_margin": null }),
        "wide": (scenes: ["wide"], targets: ["navfn"], params: { "navfn.inflation": 0.12 }),
        "hidden": (scenes: ["hidden"], targets: ["masks"]),
        "meshy": (scenes: ["meshy"], targets: ["grasp", "starts"]),
        "noisy": (scenes: ["ci"], targets: ["fields2d"], variants: [(name: "n", params: { "masks.morph_px": 2, "masks.drop_goal_pct": 50.0, "masks.seed": 4 })]),
    },
)"#;

struct Project {
    dir: PathBuf,
}

impl Project {
    fn new(name: &str) -> Project {
        let dir =
            std::env::temp_dir().join(format!("npf-perception-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("scenes/meshes")).unwrap();
        std::fs::create_dir_all(dir.join("captures/ci")).unwrap();
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        std::fs::copy(root.join("scenes/ci.ron"), dir.join("scenes/ci.ron")).unwrap();
        let ci = std::fs::read_to_string(root.join("scenes/ci.ron")).unwrap();
        // The wall 9 cm from x* (the grasp at [0.70, 0, 0.08]): more than the 7 cm inflation.
        let near = ci.replace("name: \"ci\"", "name: \"near\"").replace(
            "position: [0.70, -0.20, 0.08]",
            "position: [0.70, -0.11, 0.08]",
        );
        // The same with a gripper of radius 11.5 cm: x* is then nearer the hull than the
        // gripper's own radius.
        let wide = near.replace("name: \"near\"", "name: \"wide\"").replace(
            "robot: (position: [0.0, 0.0, 0.0]),",
            "robot: (position: [0.0, 0.0, 0.0]),\n    gripper: (width: 0.09, radius: 0.115, tcp_offset: 0.15),",
        );
        std::fs::write(dir.join("scenes/wide.ron"), wide).unwrap();
        std::fs::write(dir.join("scenes/near.ron"), near).unwrap();
        // A tall post between the goal and the low camera at azimuth 0: hidden in a few views.
        let wall = ci.lines().find(|l| l.contains("name: \"wall\"")).unwrap();
        let post = wall
            .replace("\"wall\"", "\"post\"")
            .replace("size: [0.20, 0.04, 0.16]", "size: [0.12, 0.14, 0.40]")
            .replace(
                "position: [0.70, -0.20, 0.08]",
                "position: [0.93, 0.0, 0.20]",
            );
        let hidden = ci
            .replace("name: \"ci\"", "name: \"hidden\"")
            .replace(wall, &format!("{wall}\n{post}"))
            .replace(
                "elevations_deg: [30.0, 60.0]",
                "elevations_deg: [12.0, 60.0]",
            );
        std::fs::write(dir.join("scenes/hidden.ron"), hidden).unwrap();
        std::fs::write(dir.join("scenes/meshes/README.md"), "meshes\n").unwrap();
        // The wall as a mesh in a sub-folder: a scene that names a mesh.
        let meshy = ci.replace("name: \"ci\"", "name: \"meshy\"").replace(
            "shape: Box(size: [0.20, 0.04, 0.16])",
            "shape: Mesh(path: \"sub/wall.obj\", scale: 1.0)",
        );
        std::fs::write(dir.join("scenes/meshy.ron"), meshy).unwrap();
        std::fs::create_dir_all(dir.join("scenes/meshes/sub")).unwrap();
        std::fs::write(
            dir.join("scenes/meshes/sub/wall.obj"),
            box_obj([0.10, 0.02, 0.08]),
        )
        .unwrap();
        std::fs::write(dir.join("captures/ci/placeholder.txt"), "").unwrap();
        std::fs::write(dir.join("pipeline.ron"), PIPELINE).unwrap();
        Project { dir }
    }
    fn run(&self, study: &str, threads: usize) -> (Plan, RunReport) {
        let spec = Spec::load(&self.dir.join("pipeline.ron")).unwrap();
        let plan = Plan::build(&spec, &stages::registry()).unwrap();
        let nodes = plan.nodes_of(&[study.to_string()]).unwrap();
        let store = Store::open(&self.dir.join("artifacts")).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let report = pool.install(|| {
            execute(
                &plan,
                &nodes,
                &store,
                &RunOptions {
                    jobs: threads,
                    ..Default::default()
                },
            )
        });
        for r in &report.results {
            assert!(r.error.is_none(), "{}: {:?}", r.name, r.error);
        }
        (plan, report)
    }
    fn outputs(&self, report: &RunReport, name: &str) -> flow::key::Outputs {
        report
            .results
            .iter()
            .find(|r| r.name == name)
            .unwrap_or_else(|| panic!("no node {name}"))
            .outputs
            .clone()
            .unwrap()
    }
    /// Runs `study` expecting a failure: the first node error, if any.
    fn first_error(&self, study: &str) -> Option<String> {
        let spec = Spec::load(&self.dir.join("pipeline.ron")).unwrap();
        let plan = Plan::build(&spec, &stages::registry()).unwrap();
        let nodes = plan.nodes_of(&[study.to_string()]).unwrap();
        let store = Store::open(&self.dir.join("artifacts")).unwrap();
        let rep = execute(&plan, &nodes, &store, &RunOptions::default());
        rep.results.iter().find_map(|r| r.error.clone())
    }
    fn files(&self, report: &RunReport, name: &str) -> flow::InputFiles {
        let store = Store::open(&self.dir.join("artifacts")).unwrap();
        flow::InputFiles {
            node_name: name.into(),
            files: self
                .outputs(report, name)
                .iter()
                .map(|(k, h)| (k.clone(), store.blob_path(h)))
                .collect(),
        }
    }
}

/// A closed box mesh of half sizes `h` centred at the origin, faces turned outwards.
fn box_obj(h: [f64; 3]) -> String {
    geom::scene::box_obj([0.0; 3], h.map(|x| 2.0 * x), 0, false)
}

/// A node's JSON output file, parsed.
fn read_json<T: serde::de::DeserializeOwned>(files: &flow::InputFiles, rel: &str) -> T {
    serde_json::from_slice(&std::fs::read(files.path(rel).unwrap()).unwrap()).unwrap()
}

impl Drop for Project {
    fn drop(&mut self) {
        for (_, p) in flow::store::walk_files(&self.dir).unwrap_or_default() {
            let _ = flow::store::make_writable(&p);
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[test]
fn ci_scene_renders_and_produces_fields() {
    let p = Project::new("fields");
    let (_, r) = p.run("rendered", 2);
    let render = p.outputs(&r, "render[scene=ci]");
    assert_eq!(
        render.keys().filter(|k| k.starts_with("images/")).count(),
        12
    );
    assert_eq!(
        render
            .keys()
            .filter(|k| k.starts_with("instances/"))
            .count(),
        12
    );
    let fields = p.files(&r, "fields2d[scene=ci]");
    let (shape, data) = geom::io::decode_npy_f32(
        &std::fs::read(fields.path("fields/000.npy").unwrap()).unwrap(),
        "f",
        3,
    )
    .unwrap();
    assert_eq!(shape, [32, 32, 3]);
    assert!(data.iter().all(|x| x.is_finite()));
    // The field is lowest on the goal.
    let masks = p.files(&r, "masks[scene=ci]");
    let goal = geom::io::decode_png(
        &std::fs::read(masks.path("masks/000_block.png").unwrap()).unwrap(),
        "m",
    )
    .unwrap();
    let (mut on, mut off) = (f32::INFINITY, f32::INFINITY);
    for (k, px) in goal.data.iter().enumerate() {
        if *px > 0 {
            on = on.min(data[k * 3])
        } else {
            off = off.min(data[k * 3])
        }
    }
    assert!(on < off, "goal pixels {on} vs elsewhere {off}");
    assert!(p
        .outputs(&r, "preview[scene=ci]")
        .contains_key("contact_sheet.png"));
}

#[test]
fn same_key_same_bytes_with_one_and_two_threads() {
    let a = Project::new("t1");
    let b = Project::new("t2");
    let (_, ra) = a.run("rendered", 1);
    let (_, rb) = b.run("rendered", 2);
    for name in [
        "render[scene=ci]",
        "masks[scene=ci]",
        "fields2d[scene=ci]",
        "starts[scene=ci]",
        "preview[scene=ci]",
    ] {
        assert_eq!(a.outputs(&ra, name), b.outputs(&rb, name), "{name}");
    }
}

#[test]
fn render_export_import_gives_the_same_downstream_hashes() {
    let p = Project::new("import");
    let (_, r) = p.run("rendered", 2);
    let cap = p.dir.join("captures/ci");
    std::fs::remove_file(cap.join("placeholder.txt")).unwrap();
    stages::import::export_capture(&p.files(&r, "render[scene=ci]"), &cap).unwrap();
    let (_, ri) = p.run("imported", 2);
    let imported = "masks[scene=ci,variant=imp]";
    assert_eq!(p.outputs(&r, "masks[scene=ci]"), p.outputs(&ri, imported));
    assert_eq!(
        p.outputs(&r, "fields2d[scene=ci]"),
        p.outputs(&ri, "fields2d[scene=ci,variant=imp]")
    );
    // A corrupt capture image is a clear error naming the file.
    let img = cap.join("images/003.png");
    std::fs::write(&img, b"not a png").unwrap();
    let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
    let plan = Plan::build(&spec, &stages::registry()).unwrap();
    let nodes = plan.nodes_of(&["imported".to_string()]).unwrap();
    let rep = execute(
        &plan,
        &nodes,
        &Store::open(&p.dir.join("artifacts")).unwrap(),
        &RunOptions::default(),
    );
    let err = rep.results.iter().find_map(|r| r.error.clone()).unwrap();
    assert!(
        err.contains("images/003.png") && err.contains("PNG"),
        "{err}"
    );
}

/// A wide-angle phone lens's barrel distortion: at `ci`'s 32 px views it moves the corners by
/// about 2 px, so that undistortion is needed to recover the clean masks.
const LENS: geom::capture::distortion::OpenCv = geom::capture::distortion::OpenCv {
    k1: -0.3,
    k2: 0.08,
    p1: 0.002,
    p2: -0.002,
};

/// What a phone and a segmenter would have left for the rendered views: JPEG images in a
/// sub-folder named without extension in transforms.json, per-frame OPENCV intrinsics with
/// [`LENS`] (images and masks distorted by it), and COCO masks (compressed RLE on even views,
/// raw counts on odd ones).
fn write_phone_capture(render: &flow::InputFiles, dir: &Path) {
    use geom::capture::{coco, distortion};
    let v = stages::artifacts::Views::read(render).unwrap();
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let mut frames = Vec::new();
    let (mut images, mut annotations) = (Vec::new(), Vec::new());
    for (i, name) in v.names.iter().enumerate() {
        let c = &v.transforms.cameras[i];
        let k = distortion::Intrinsics {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
        };
        let rgb = geom::io::decode_png(&render.read(&format!("images/{name}.png")).unwrap(), name)
            .unwrap();
        let rgb = distortion::distort_image(&rgb, &k, &LENS, distortion::Sampling::Bilinear);
        let mut jpeg = Vec::new();
        let (w, h) = (rgb.w as u16, rgb.h as u16);
        jpeg_encoder::Encoder::new(&mut jpeg, 95)
            .encode(&rgb.data, w, h, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        std::fs::write(dir.join(format!("images/frame_{name}.jpg")), jpeg).unwrap();
        let inst = distortion::distort_image(
            &v.instances(i).unwrap(),
            &k,
            &LENS,
            distortion::Sampling::Nearest,
        );
        frames.push(serde_json::json!({
            "file_path": format!("./images/frame_{name}"),
            "transform_matrix": geom::camera::c2w_matrix(c),
            "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.w, "h": c.h,
        }));
        images.push(serde_json::json!({"id": i + 1, "file_name": format!("images/frame_{name}.jpg"), "width": c.w, "height": c.h}));
        for o in &v.objects.objects {
            let m: Vec<bool> = inst.data.iter().map(|&x| x == o.id).collect();
            if !m.iter().any(|x| *x) {
                continue;
            }
            let runs = coco::mask_to_rle(&m, c.w, c.h);
            let counts = if i % 2 == 0 {
                serde_json::json!(coco::encode_counts(&runs))
            } else {
                serde_json::json!(runs)
            };
            annotations.push(serde_json::json!({
                "id": annotations.len() + 1, "image_id": i + 1, "category_id": o.id,
                "segmentation": {"size": [c.h, c.w], "counts": counts}, "iscrowd": 0,
            }));
        }
    }
    let (near, far) = v.transforms.near_far.unwrap();
    let transforms = serde_json::json!({
        "camera_model": "OPENCV", "k1": LENS.k1, "k2": LENS.k2, "p1": LENS.p1, "p2": LENS.p2,
        "near": near, "far": far, "frames": frames,
    });
    let categories: Vec<_> = v
        .objects
        .objects
        .iter()
        .map(|o| serde_json::json!({"id": o.id, "name": o.name}))
        .collect();
    let objects: Vec<&str> = v.objects.objects.iter().map(|o| o.name.as_str()).collect();
    let write = |f: &str, j: serde_json::Value| {
        std::fs::write(dir.join(f), serde_json::to_string_pretty(&j).unwrap()).unwrap()
    };
    write("transforms.json", transforms);
    write(
        "annotations.json",
        serde_json::json!({"images": images, "categories": categories, "annotations": annotations}),
    );
    write(
        "objects.json",
        serde_json::json!({"goal": v.objects.goal, "objects": objects}),
    );
}

/// The worst IoU of an imported object mask with the clean one, and the worst mean |Δφ| / range
/// of φ over the views.
fn compare_with_clean(p: &Project, r: &RunReport, ri: &RunReport) -> (f64, f64, f64) {
    let clean = p.files(r, "masks[scene=ci]");
    let phone = p.files(ri, "masks[scene=ci,variant=imp]");
    let (fc, fp) = (
        p.files(r, "fields2d[scene=ci]"),
        p.files(ri, "fields2d[scene=ci,variant=imp]"),
    );
    let meta: serde_json::Value = read_json(&clean, "masks.json");
    let mut worst_iou = 1.0f64;
    let mut worst_mean = 0.0f64;
    for view in meta["views"].as_array().unwrap() {
        let view = view.as_str().unwrap();
        for (rel, _) in clean.under(&format!("masks/{view}_")) {
            // The phone's views are named after its files (frame_NNN).
            let phone_rel = rel.replace("masks/", "masks/frame_");
            let read = |f: &flow::InputFiles, rel: &str| {
                let b = std::fs::read(f.path(rel).unwrap()).unwrap();
                geom::io::decode_png(&b, rel).unwrap().data
            };
            let (a, b) = (read(&clean, rel), read(&phone, &phone_rel));
            let inter = a.iter().zip(&b).filter(|(x, y)| **x > 0 && **y > 0).count();
            let union = a.iter().zip(&b).filter(|(x, y)| **x > 0 || **y > 0).count();
            if union > 0 {
                worst_iou = worst_iou.min(inter as f64 / union as f64);
            }
        }
        // φ, the 2D potential: its median difference relative to its range over the view.
        let read = |f: &flow::InputFiles, rel: &str| {
            let b = std::fs::read(f.path(rel).unwrap()).unwrap();
            geom::io::decode_npy_f32(&b, rel, 3).unwrap().1
        };
        let (a, b) = (
            read(&fc, &format!("fields/{view}.npy")),
            read(&fp, &format!("fields/frame_{view}.npy")),
        );
        let phi = |v: &[f32]| v.chunks(3).map(|c| c[0] as f64).collect::<Vec<_>>();
        let (a, b) = (phi(&a), phi(&b));
        let range = a.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - a.iter().cloned().fold(f64::INFINITY, f64::min);
        let mean = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>() / a.len() as f64;
        worst_mean = worst_mean.max(mean / range);
    }
    // The images: mean |Δ| per channel over every view (sub-pixel shifts show here).
    let (vc, vp) = (
        p.files(r, "render[scene=ci]"),
        p.files(ri, "import[scene=ci]"),
    );
    let (mut diff, mut n) = (0.0f64, 0usize);
    for (rel, path) in vc.under("images/") {
        let a = geom::io::decode_png(&std::fs::read(path).unwrap(), rel).unwrap();
        let prel = rel.replace("images/", "images/frame_");
        let b =
            geom::io::decode_png(&std::fs::read(vp.path(&prel).unwrap()).unwrap(), &prel).unwrap();
        diff += a
            .data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .sum::<f64>();
        n += a.data.len();
    }
    (worst_iou, worst_mean, diff / n as f64)
}

#[test]
fn a_phone_capture_with_jpeg_opencv_distortion_and_coco_masks_recovers_the_clean_fields() {
    let p = Project::new("phone");
    let (_, r) = p.run("rendered", 2);
    let cap = p.dir.join("captures/ci");
    std::fs::remove_file(cap.join("placeholder.txt")).unwrap();
    write_phone_capture(&p.files(&r, "render[scene=ci]"), &cap);
    let (_, ri) = p.run("imported", 2);
    let (worst_iou, worst_mean, rgb) = compare_with_clean(&p, &r, &ri);
    eprintln!("phone capture: worst mask IoU {worst_iou:.4}, worst mean |Δφ|/range {worst_mean:.5}, mean |Δrgb| {rgb:.2}");
    // The stated tolerance: every object mask's IoU with the clean one ≥ 0.9 and φ within 1 %
    // of its range on average in every view (measured: IoU 1.0000 and 0.00000 — at ci's 32 px
    // the lens moves only the outer pixels, where no object is; COCO decoding errors would show
    // here). The lens shows in the images: see the PINHOLE control below.
    assert!(
        worst_iou >= 0.9,
        "a mask's IoU with the clean one is {worst_iou}"
    );
    assert!(worst_mean <= 0.01, "mean |Δφ|/range {worst_mean}");
    // The same capture read as PINHOLE (the lens ignored) is measurably further from the clean
    // images (measured: mean |Δrgb| 15.97 undistorted, JPEG and two resamplings; 39.63 with the
    // lens ignored): the undistortion is what brings the views back.
    let t = std::fs::read_to_string(cap.join("transforms.json")).unwrap();
    std::fs::write(
        cap.join("transforms.json"),
        t.replace("\"OPENCV\"", "\"PINHOLE\""),
    )
    .unwrap();
    let (_, rp) = p.run("imported", 2);
    let (iou_pinhole, mean_pinhole, rgb_pinhole) = compare_with_clean(&p, &r, &rp);
    eprintln!("read as PINHOLE: worst mask IoU {iou_pinhole:.4}, worst mean |Δφ|/range {mean_pinhole:.5}, mean |Δrgb| {rgb_pinhole:.2}");
    assert!(
        rgb_pinhole > rgb * 1.5,
        "ignoring the lens: |Δrgb| {rgb_pinhole} against {rgb}"
    );
}

#[test]
fn mask_noise_is_exact_and_deterministic() {
    let p = Project::new("noise");
    let (_, clean) = p.run("rendered", 2);
    let (_, noisy) = p.run("noisy", 2);
    let c = p.files(&clean, "masks[scene=ci]");
    let n = p.files(&noisy, "masks[scene=ci,variant=n]");
    let meta: serde_json::Value = read_json(&n, "masks.json");
    let dropped: Vec<String> = meta["goal_dropped"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let want: Vec<String> = (0..12)
        .filter(|&i| stages::masks::drops_goal(4, i, 50.0))
        .map(|i| format!("{i:03}"))
        .collect();
    assert_eq!(dropped, want);
    assert!(!dropped.is_empty() && dropped.len() < 12);
    let read = |f: &flow::InputFiles, rel: &str| {
        let i = geom::io::decode_png(&std::fs::read(f.path(rel).unwrap()).unwrap(), rel).unwrap();
        (
            i.w,
            i.h,
            i.data.iter().map(|&x| x > 127).collect::<Vec<bool>>(),
        )
    };
    for v in 0..12 {
        let view = format!("{v:03}");
        let (w, h, wall) = read(&c, &format!("masks/{view}_wall.png"));
        let (_, _, wall_n) = read(&n, &format!("masks/{view}_wall.png"));
        assert_eq!(
            wall_n,
            geom::fields::morph(&wall, w, h, 2),
            "view {view}: dilation by exactly 2 px"
        );
        let (_, _, goal_n) = read(&n, &format!("masks/{view}_block.png"));
        if dropped.contains(&view) {
            assert!(goal_n.iter().all(|b| !b), "dropped goal mask must be empty");
        }
    }
}

#[test]
fn hull_covers_the_obstacles_and_navfn_is_a_least_cost_never_below_the_geodesic_distance() {
    let p = Project::new("nav");
    let (_, r) = p.run("nav", 2);
    let hull = p.files(&r, "hull[scene=ci]");
    let meta: serde_json::Value = read_json(&hull, "hull.json");
    assert!(meta["coverage"].as_f64().unwrap() >= 0.99, "{meta}");
    let nav = p.files(&r, "navfn[scene=ci]");
    let nj: stages::artifacts::NavfnJson = read_json(&nav, "navfn.json");
    let (shape, d) = geom::io::decode_npy_f32(
        &std::fs::read(nav.path("navfn.npy").unwrap()).unwrap(),
        "navfn.npy",
        3,
    )
    .unwrap();
    assert_eq!(shape, nj.grid.dims);
    let g = &nj.grid;
    let [gi, gj, gk] = nj.goal_voxel;
    assert_eq!(d[g.idx(gi, gj, gk)], 0.0);
    let x = g.centre(gi, gj, gk);
    // Never below the Euclidean distance; finite at every start.
    for (n, &dv) in d.iter().enumerate() {
        if dv >= 0.0 {
            let [i, j, k] = g.ijk(n);
            assert!(dv as f64 >= (g.centre(i, j, k) - x).norm() - 1e-4);
        }
    }
    // The clearance cost (on by default) is ≥ 1 per metre: D is never below the geodesic
    // distance through the same free voxels, and above it where paths pass near the hull.
    let (_, status) = geom::io::decode_npy_u8(
        &std::fs::read(nav.path("free.npy").unwrap()).unwrap(),
        "free.npy",
        3,
    )
    .unwrap();
    let free: Vec<bool> = status.iter().map(|&s| s != 0).collect();
    let geodesic = geom::voxel::dijkstra(&free, g, nj.goal_voxel);
    let mut dearer = 0;
    for (n, &dv) in d.iter().enumerate() {
        if dv >= 0.0 {
            assert!(dv >= geodesic[n] - 1e-5, "{dv} < {}", geodesic[n]);
            dearer += usize::from(dv > geodesic[n] * 1.01);
        }
    }
    assert!(dearer > 0, "the clearance cost changed no voxel's D");
    let starts = stages::artifacts::read_starts(&p.files(&r, "starts[scene=ci]")).unwrap();
    for s in &starts {
        let q = nalgebra::Point3::new(s.position[0], s.position[1], s.position[2]);
        let v = geom::voxel::trilinear(
            &d.iter()
                .map(|&v| if v < 0.0 { f32::INFINITY } else { v })
                .collect::<Vec<_>>(),
            g,
            &q,
        );
        assert!(
            v.is_some() || s.blocked,
            "start {} has no navigation value",
            s.id
        );
    }
    // An inflation that swallows x* (its margin kept hard near x* too) is an error naming the
    // nearest obstacle.
    let err = p.first_error("fat").expect("navfn must fail");
    assert!(
        err.contains("x* is not free") && err.contains("`wall`"),
        "{err}"
    );
}

#[test]
fn distillation_raises_the_agreement_with_the_navigation_function() {
    let p = Project::new("distill");
    let (_, r) = p.run("distilled", 2);
    let d = p.files(&r, "distill[scene=ci]");
    let rep: field::distill::DistillReport = read_json(&d, "distill.json");
    assert!(rep.agreement_after > rep.agreement_before, "{rep:?}");
    assert!(rep.mean_cos_after > rep.mean_cos_before + 0.1, "{rep:?}");
    // The distilled model loads back like the trained one.
    let m = stages::artifacts::load_model(&d).unwrap();
    assert!(m.ps.count() > 0);
}

#[test]
fn navfn_finds_x_star_free_with_a_wall_9_cm_away_and_7_cm_inflation() {
    let p = Project::new("near");
    let (_, r) = p.run("near", 2);
    let nav = p.files(&r, "navfn[scene=near]");
    let nj: stages::artifacts::NavfnJson = read_json(&nav, "navfn.json");
    assert!(nj.reachable_voxels > 1000, "{}", nj.reachable_voxels);
}

#[test]
fn a_grasp_inside_the_inflation_opens_the_margin_near_x_star_down_to_the_gripper_radius_only() {
    // The wall's face 9 cm from x* (the hull's 9–10 cm), the inflation 12 cm, the gripper's
    // radius 7 cm.
    let p = Project::new("margin");
    let err = p
        .first_error("closed")
        .expect("without the goal margin navfn must fail");
    assert!(
        err.contains("x* is not free") && err.contains("`wall`"),
        "{err}"
    );
    let (_, r) = p.run("margin", 2);
    let named = |stage: &str| {
        r.results
            .iter()
            .find(|n| n.name.starts_with(stage))
            .unwrap_or_else(|| panic!("no {stage} node"))
            .name
            .clone()
    };
    let nav = p.files(&r, &named("navfn["));
    let nj: stages::artifacts::NavfnJson = read_json(&nav, "navfn.json");
    let opened = nj.margin_voxels_opened.expect("x* lies in the margin");
    let (_, status) = geom::io::decode_npy_u8(
        &std::fs::read(nav.path("free.npy").unwrap()).unwrap(),
        "free.npy",
        3,
    )
    .unwrap();
    let (_, occ) = geom::io::decode_npy_u8(
        &std::fs::read(p.files(&r, &named("hull[")).path("hull.npy").unwrap()).unwrap(),
        "hull.npy",
        3,
    )
    .unwrap();
    let g = &nj.grid;
    let x = g.centre(nj.goal_voxel[0], nj.goal_voxel[1], nj.goal_voxel[2]);
    // Brute force: each voxel's squared distance (in voxels) to the nearest occupied voxel
    // within 12 voxels of it, by walking every occupied voxel's neighbourhood (145: farther).
    let mut near = vec![145i64; g.len()];
    let dims = g.dims.map(|d| d as i64);
    for n in (0..g.len()).filter(|&n| occ[n] != 0) {
        let o = g.ijk(n).map(|v| v as i64);
        for di in -12..=12i64 {
            for dj in -12..=12i64 {
                for dk in -12..=12i64 {
                    let v = [o[0] + di, o[1] + dj, o[2] + dk];
                    if (0..3).any(|a| v[a] < 0 || v[a] >= dims[a]) {
                        continue;
                    }
                    let m = g.idx(v[0] as usize, v[1] as usize, v[2] as usize);
                    near[m] = near[m].min(di * di + dj * dj + dk * dk);
                }
            }
        }
    }
    let (mut in_margin_free, mut far_in_margin_free) = (0, 0);
    for n in 0..g.len() {
        if status[n] == 0 {
            continue;
        }
        let v = g.ijk(n);
        let d2 = near[n];
        let c = g.centre(v[0], v[1], v[2]);
        // The gripper's 7 cm and the inflation's 12 cm are 7 and 12 voxels.
        assert!(d2 > 49, "a free voxel at {c} is {d2} voxels² from the hull");
        if d2 <= 144 {
            in_margin_free += 1;
            // x is the goal voxel's centre, within half a voxel's diagonal of x*.
            far_in_margin_free += usize::from((c - x).norm() > 0.25 + 0.0087);
        }
    }
    assert_eq!(in_margin_free, opened);
    assert_eq!(
        far_in_margin_free, 0,
        "the margin opened beyond 25 cm of x*"
    );
    assert_eq!(
        status[g.idx(nj.goal_voxel[0], nj.goal_voxel[1], nj.goal_voxel[2])],
        1
    );
    // A gripper wider than x*'s distance to the hull: refused, saying why.
    let err = p.first_error("wide").expect("navfn must fail");
    assert!(
        err.contains("x* is not free") && err.contains("gripper's own radius"),
        "{err}"
    );
}

#[test]
fn a_goal_hidden_in_some_views_gives_empty_goal_masks_there_not_a_refusal() {
    let p = Project::new("hidden");
    let (_, r) = p.run("hidden", 2);
    let masks = p.files(&r, "masks[scene=hidden]");
    let render = p.files(&r, "render[scene=hidden]");
    let v = stages::artifacts::Views::read(&render).unwrap();
    let goal: Vec<_> = v.objects.goal_info().cloned().into_iter().collect();
    let empty = v
        .names
        .iter()
        .filter(|name| {
            let m = stages::artifacts::read_masks(&masks, name, &goal).unwrap();
            !m.values().next().unwrap().2.iter().any(|b| *b)
        })
        .count();
    assert!(
        empty >= 1 && empty < v.names.len() / 2,
        "{empty} empty goal masks"
    );
    // Asking for more views of the goal than there are is refused with the counts.
    let text = std::fs::read_to_string(p.dir.join("pipeline.ron"))
        .unwrap()
        .replace(
            r#""hidden": (scenes: ["hidden"], targets: ["masks"]),"#,
            r#""hidden": (scenes: ["hidden"], targets: ["masks"], params: { "render.min_goal_views": 12 }),"#,
        );
    std::fs::write(p.dir.join("pipeline.ron"), text).unwrap();
    let err = p.first_error("hidden").expect("render must refuse");
    assert!(
        err.contains("visible in only")
            && err.contains("of 12 views")
            && err.contains("hidden in views"),
        "{err}"
    );
}

#[test]
fn bad_params_are_refused_when_the_plan_is_built_before_anything_runs() {
    let p = Project::new("badparams");
    let nav = r#""nav": (scenes: ["ci"], targets: ["navfn", "starts"]"#;
    let distilled = r#""distilled": (scenes: ["ci"], targets: ["distill"]"#;
    let planned = r#""planned": (scenes: ["ci"], targets: ["plan_npf"]"#;
    for (study, bad, says) in [
        (
            nav,
            r#""navfn.method": "astar""#,
            "unknown variant `astar`, expected `dijkstra` or `fmm`",
        ),
        (
            nav,
            r#""navfn.inflation": -0.1"#,
            "inflation and floor must be finite and non-negative",
        ),
        (
            nav,
            r#""navfn.method": "fmm""#,
            "clearance applies to method `dijkstra` only",
        ),
        (
            nav,
            r#""navfn.clearance": { "margin": 0.0, "weight": 5.0 }"#,
            "clearance.margin must be finite and positive",
        ),
        (
            distilled,
            r#""distill.clearance": { "lr": -1.0 }"#,
            "clearance.lr must be finite and positive",
        ),
        (
            planned,
            r#""plan_npf.escape": { "radii": [0.1, -0.05] }"#,
            "radii and turns_deg must be finite and positive",
        ),
        (
            planned,
            r#""plan_npf.escape": { "max_rise": -0.01 }"#,
            "max_rise finite and non-negative",
        ),
    ] {
        let text = PIPELINE.replace(study, &format!("{study}, params: {{ {bad} }}"));
        let path = p.dir.join("pipeline.ron");
        let err = Spec::parse(&path, &text)
            .and_then(|s| Plan::build(&s, &stages::registry()).map(|_| ()))
            .expect_err(bad);
        let err = format!("{err:#}");
        assert!(
            err.contains(says) && err.contains("study `"),
            "{bad}: {err}"
        );
    }
}

#[test]
fn a_mesh_no_scene_names_re_runs_only_the_scene_nodes_and_an_edited_one_re_runs_its_users() {
    let p = Project::new("meshes");
    let ran = |r: &RunReport| {
        let mut v: Vec<String> = r
            .results
            .iter()
            .filter(|x| x.status == flow::exec::Status::Ran)
            .map(|x| x.name.clone())
            .collect();
        v.sort();
        v
    };
    let (_, first) = p.run("meshy", 1);
    let scene = p.files(&first, "scene[scene=meshy]");
    assert_eq!(
        scene.files.keys().collect::<Vec<_>>(),
        ["meshes/sub/wall.obj", "meshy.ron"],
        "the scene node holds its file and the one mesh it names"
    );
    std::fs::write(p.dir.join("scenes/meshes/unused.obj"), box_obj([0.1; 3])).unwrap();
    let (_, second) = p.run("meshy", 1);
    // The folder is ingested again; the scene node reads only its own mesh, so its key holds.
    assert_eq!(ran(&second), ["meshes"]);
    // The wall 1 cm longer: everything that reads the scene runs again.
    std::fs::write(
        p.dir.join("scenes/meshes/sub/wall.obj"),
        box_obj([0.11, 0.02, 0.08]),
    )
    .unwrap();
    let (_, third) = p.run("meshy", 1);
    assert_eq!(
        ran(&third),
        [
            "grasp[scene=meshy]",
            "meshes",
            "scene[scene=meshy]",
            "starts[scene=meshy]"
        ]
    );
}
