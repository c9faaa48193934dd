//! `npf view`'s recording against the artifacts it is drawn from, counted independently: one
//! mesh per scene object, one camera (with its image and instance ids) per view, a point per
//! occupied hull voxel and per blocked voxel on navfn's free boundary, and every executed trial's (and whole-arm plan's) arm on the timeline up to its last state.
//! (The `.rrd` itself is read back with the Rerun SDK in CI: `scripts/check_rrd.py`.)

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use common::{npf, npf_ok, output_path};

/// One `--list` line: path components, kind, count, step.
struct Line {
    parts: Vec<String>,
    kind: String,
    count: usize,
    step: Option<usize>,
}

fn listing(dir: &Path) -> Vec<Line> {
    let out = String::from_utf8(npf_ok(dir, &["view", "ci", "--list"]).stdout).unwrap();
    out.lines()
        .map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            assert_eq!(f.len(), 3, "a --list line has path, kind, count: {l}");
            let (count, step) = match f[2].split_once(" @step ") {
                Some((c, s)) => (c, Some(s.parse().unwrap())),
                None => (f[2], None),
            };
            Line {
                parts: f[0]
                    .trim_start_matches('/')
                    .split('/')
                    .map(String::from)
                    .collect(),
                kind: f[1].to_string(),
                count: count.parse().unwrap(),
                step,
            }
        })
        .collect()
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

/// The node names of `stage` in the listing (path: /scene/stage/node/...).
fn nodes_of<'a>(lines: &'a [Line], stage: &str) -> BTreeSet<&'a str> {
    lines
        .iter()
        .filter(|l| l.parts[1] == stage)
        .map(|l| l.parts[2].as_str())
        .collect()
}

#[test]
fn the_ci_recording_holds_what_its_artifacts_hold() {
    let dir = common::copy_project("view");
    npf_ok(&dir, &["run", "ci", "--no-report"]);
    let lines = listing(&dir);
    assert!(
        lines.iter().all(|l| l.parts[0] == "ci"),
        "every entity is under its scene"
    );

    // One mesh per object of the scene (and the table), with vertices.
    let render = *nodes_of(&lines, "render").first().expect("a render node");
    let objects = json(&output_path(&dir, render, "objects.json"));
    let want: BTreeSet<String> = objects["objects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["name"].as_str().unwrap().to_string())
        .collect();
    let meshes: BTreeSet<String> = lines
        .iter()
        .filter(|l| l.parts[1] == "scene" && l.parts.get(3).map(String::as_str) == Some("objects"))
        .inspect(|l| assert!(l.kind == "Mesh3D" && l.count > 0, "{:?}", l.parts))
        .map(|l| l.parts[4].clone())
        .collect();
    assert_eq!(meshes, want, "one mesh per scene object");
    assert!(lines
        .iter()
        .any(|l| l.parts[1] == "scene" && l.parts[3] == "table"));

    // One camera per frame of transforms.json, each with its image and instances.
    let frames = json(&output_path(&dir, render, "transforms.json"))["frames"]
        .as_array()
        .unwrap()
        .len();
    let cams = |kind: &str, leaf: Option<&str>| {
        lines
            .iter()
            .filter(|l| l.parts[2] == render && l.parts[3] == "cameras" && l.kind == kind)
            .filter(|l| l.parts.get(5).map(String::as_str) == leaf)
            .count()
    };
    assert_eq!(cams("Pinhole", None), frames);
    assert_eq!(cams("Image", Some("image")), frames);
    assert_eq!(cams("SegmentationImage", Some("instances")), frames);
    // Each masks node's masks under the same cameras, one per view.
    let masks = nodes_of(&lines, "masks");
    let under: BTreeSet<&str> = lines
        .iter()
        .filter(|l| l.parts[2] == render && l.parts.get(5).map(String::as_str) == Some("masks"))
        .inspect(|l| assert_eq!(l.kind, "SegmentationImage"))
        .map(|l| l.parts[6].as_str())
        .collect();
    assert!(
        masks.is_empty(),
        "masks are listed under the cameras, not their own node"
    );
    assert!(!under.is_empty(), "the ci study has masks nodes");
    assert_eq!(
        cams("SegmentationImage", Some("masks")),
        frames * under.len(),
        "one mask image per view and masks node"
    );

    // A point per occupied hull voxel, counted from hull.npy itself.
    for hull in nodes_of(&lines, "hull") {
        let p = output_path(&dir, hull, "hull.npy");
        let (_, occ) = geom::io::decode_npy_u8(&std::fs::read(&p).unwrap(), "hull.npy", 3).unwrap();
        let occupied = occ.iter().filter(|&&v| v == 1).count();
        let l = lines
            .iter()
            .find(|l| l.parts[2] == hull && l.parts[3] == "occupied")
            .unwrap();
        assert_eq!(l.count, occupied, "{hull}: points vs occupied voxels");
    }

    // navfn's blocked voxels shown by their surface: those with a free face neighbour.
    for nav in nodes_of(&lines, "navfn") {
        let p = output_path(&dir, nav, "free.npy");
        let (d, s) = geom::io::decode_npy_u8(&std::fs::read(&p).unwrap(), "free.npy", 3).unwrap();
        let at = |i: isize, j: isize, k: isize| -> Option<u8> {
            let ok = |v: isize, n: usize| v >= 0 && (v as usize) < n;
            (ok(i, d[0]) && ok(j, d[1]) && ok(k, d[2]))
                .then(|| s[((i as usize * d[1]) + j as usize) * d[2] + k as usize])
        };
        let mut surface = 0;
        for i in 0..d[0] as isize {
            for j in 0..d[1] as isize {
                for k in 0..d[2] as isize {
                    let faces = [
                        (1, 0, 0),
                        (-1, 0, 0),
                        (0, 1, 0),
                        (0, -1, 0),
                        (0, 0, 1),
                        (0, 0, -1),
                    ];
                    if at(i, j, k) == Some(0)
                        && faces
                            .iter()
                            .any(|(a, b, c)| at(i + a, j + b, k + c).is_some_and(|v| v != 0))
                    {
                        surface += 1;
                    }
                }
            }
        }
        let l = lines
            .iter()
            .find(|l| l.parts[2] == nav && l.parts[3] == "blocked_surface")
            .unwrap();
        assert!(surface > 0, "{nav}: no blocked voxel next to a free one");
        assert_eq!(
            l.count, surface,
            "{nav}: points vs blocked voxels with a free neighbour"
        );
    }

    // Every executed trial with a motion: the arm on the timeline, from state 0 to its last.
    let execs = nodes_of(&lines, "execute");
    assert!(!execs.is_empty(), "the ci study executes plans");
    for ex in execs {
        let trials = json(&output_path(&dir, ex, "executed.json"));
        let mut want = BTreeMap::new();
        for t in trials["trials"].as_array().unwrap() {
            let n = t["joints"].as_array().unwrap().len();
            if n > 1 {
                want.insert(format!("start_{}", t["start_id"]), n - 1);
            }
        }
        let mut got: BTreeMap<String, (usize, usize)> = BTreeMap::new();
        for l in lines
            .iter()
            .filter(|l| l.parts[2] == ex && l.parts[3] == "arm")
        {
            let step = l.step.expect("the arm is on the timeline");
            assert_eq!((l.kind.as_str(), l.count), ("LineStrips3D", 1));
            let e = got.entry(l.parts[4].clone()).or_insert((usize::MAX, 0));
            *e = (e.0.min(step), e.1.max(step));
        }
        let firsts: BTreeSet<usize> = got.values().map(|v| v.0).collect();
        let lasts: BTreeMap<String, usize> = got.into_iter().map(|(k, v)| (k, v.1)).collect();
        assert_eq!(
            lasts, want,
            "{ex}: each trial's last logged state is its last joint state"
        );
        assert_eq!(
            firsts,
            BTreeSet::from([0]),
            "{ex}: each trial starts at state 0"
        );
    }

    // Every whole-arm plan: its planned arm on the timeline, up to its last planned state.
    let arm_plans: Vec<&str> = ["plan_arm", "plan_rrt_arm"]
        .iter()
        .flat_map(|st| nodes_of(&lines, st))
        .collect();
    assert!(!arm_plans.is_empty(), "the ci study plans the whole arm");
    for node in arm_plans {
        let plans = json(&output_path(&dir, node, "plans.json"));
        let want: BTreeMap<String, usize> = plans["plans"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|p| {
                let n = p["arm"]["joints"].as_array()?.len();
                Some((format!("start_{}", p["start_id"]), n - 1))
            })
            .collect();
        let mut got: BTreeMap<String, usize> = BTreeMap::new();
        for l in lines
            .iter()
            .filter(|l| l.parts[2] == node && l.parts[3] == "arm")
        {
            let e = got.entry(l.parts[4].clone()).or_insert(0);
            *e = (*e).max(l.step.expect("the planned arm is on the timeline"));
        }
        assert!(!want.is_empty(), "{node}: no plan with joints");
        assert_eq!(got, want, "{node}: each plan's arm up to its last state");
    }
}

#[test]
fn an_unknown_target_an_uncomputed_study_and_a_recording_without_the_view_feature_are_refused_by_name(
) {
    let dir = common::copy_project("view_refusals");
    let out = npf(&dir, &["view", "no_such_study"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("neither a study nor a node"), "{err}");
    // Nothing computed yet: refused, not an empty recording.
    let out = npf(&dir, &["view", "ci", "--list"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("nothing of `ci` is computed"), "{err}");
    npf_ok(&dir, &["run", "ci", "--only", "scene", "--no-report"]);
    if !cfg!(feature = "view") {
        let out = npf(&dir, &["view", "ci", "--out", "ci.rrd"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(err.contains("--features view"), "{err}");
        assert!(!dir.join("ci.rrd").exists());
    }
}
