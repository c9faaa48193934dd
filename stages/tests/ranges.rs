//! Every stage's `validate` refuses each of its fields out of range, naming it.

use serde_json::Value;

/// Every numeric leaf of `v` with its dotted path.
fn numeric_leaves(v: &Value, path: &str, out: &mut Vec<String>) {
    match v {
        Value::Object(o) => {
            for (k, x) in o {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                numeric_leaves(x, &p, out);
            }
        }
        Value::Number(_) => out.push(path.to_string()),
        _ => {}
    }
}

/// `path` set to `value` inside an otherwise empty override.
fn override_at(path: &str, value: Value) -> Value {
    path.rsplit('.').fold(value, |inner, k| {
        let mut o = serde_json::Map::new();
        o.insert(k.to_string(), inner);
        Value::Object(o)
    })
}

/// Fields whose every value is valid, or whose 0 means "none" — each with why.
const NO_RANGE: &[(&str, &str)] = &[
    ("seed", "any seed"),
    ("floor", "a height (m) above the table: any finite value"),
    ("levels", "0 sinusoidal levels: the raw input alone"),
    ("dir_levels", "0 sinusoidal levels: the raw direction alone"),
    ("tries", "0 escapes: the planner without them"),
    ("shortcuts", "0 shortcut passes: the path as found"),
    ("goal_dilate_px", "0 px: no dilation"),
    ("obstacle_dilate_px", "0 px: no dilation"),
    ("morph_px", "0 px: the masks as rendered (negative erodes)"),
];

/// Fields checked only while a switch is on, with the params that turn it on.
const CHECKED_WHEN: &[(&str, &str)] = &[(
    "distill.distill.still_poses",
    r#"{ "distill": { "w_still": 1.0 } }"#,
)];

/// Why the field at `path` has no range, if it has none.
fn no_range(path: &str) -> Option<&'static str> {
    let leaf = path.rsplit('.').next().unwrap_or(path);
    NO_RANGE
        .iter()
        .find(|(name, _)| *name == leaf)
        .map(|(_, why)| *why)
}

/// Every stage's numeric params: (stage, dotted path, the default value there).
fn numeric_fields() -> Vec<(&'static str, String, Value)> {
    let reg = stages::registry();
    let mut out = Vec::new();
    for name in reg.names() {
        let stage = reg.get(name).unwrap();
        let base = stage
            .normalize_params(&Value::Object(Default::default()))
            .unwrap();
        let mut paths = Vec::new();
        numeric_leaves(&base, "", &mut paths);
        for path in paths {
            let v = path.split('.').fold(&base, |v, k| &v[k]).clone();
            out.push((name, path, v));
        }
    }
    out
}

#[test]
fn every_stage_refuses_each_numeric_field_out_of_its_range_by_name() {
    // A float at -1 and a count at 0 lie outside every range but those listed in NO_RANGE.
    let reg = stages::registry();
    let mut wrong = Vec::new();
    let fields = numeric_fields();
    let checked: Vec<_> = fields.iter().filter(|f| no_range(&f.1).is_none()).collect();
    assert!(checked.len() > 150, "only {} fields checked", checked.len());
    for (name, path, default) in checked {
        let bad: Value = if default.is_u64() {
            0.into()
        } else {
            (-1.0).into()
        };
        let full = format!("{name}.{path}");
        let switch = CHECKED_WHEN.iter().find(|(p, _)| *p == full);
        let mut overrides: Value =
            switch.map_or(Value::Null, |(_, v)| serde_json::from_str(v).unwrap());
        flow::stage::merge_into(&mut overrides, &override_at(path, bad.clone()));
        match reg.get(name).unwrap().normalize_params(&overrides) {
            Ok(_) => wrong.push(format!("{full} = {bad}: accepted")),
            Err(e) => {
                let e = format!("{e:#}");
                let leaf = path.rsplit('.').next().unwrap();
                if !e.contains(leaf) {
                    wrong.push(format!("{full} = {bad}: refused without its name: {e}"));
                }
            }
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn every_field_listed_without_a_range_or_behind_a_switch_exists() {
    // A name left in a list after its field went would exempt nothing, silently.
    let fields = numeric_fields();
    for (listed, _) in NO_RANGE {
        let leaf_of = |p: &String| p.rsplit('.').next() == Some(*listed);
        assert!(
            fields.iter().any(|f| leaf_of(&f.1)),
            "{listed} names no field"
        );
    }
    for (listed, _) in CHECKED_WHEN {
        let found = fields.iter().any(|(s, p, _)| format!("{s}.{p}") == *listed);
        assert!(found, "{listed} names no field");
    }
}
