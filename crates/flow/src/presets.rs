//! Presets: named sets of `"step.param"` values that studies and their variants apply before
//! their own params, so a setting several studies share (a method as it was, a planner with its
//! rescues off) is written once.
//!
//! A preset may apply other presets before its own params. Layers merge in order, each
//! `"step.param"` value merged into the one before it field by field ([`merge_into`]): a row
//! that applies `slope=2` and sets `distill.distill.rounds` keeps the preset's other fields of
//! `distill.distill`.

use std::collections::BTreeMap;

use anyhow::{bail, Result};
use serde_json::Value;

use crate::spec::{split_dotted, Spec, UniqueMap};
use crate::stage::merge_into;

/// `"step.param"` -> value, as a study, a variant or a preset gives them.
pub type Params = BTreeMap<String, Value>;

/// Merges `layer` over `base`, `"step.param"` by `"step.param"`, each value field by field.
pub fn merge_layer(base: &mut Params, layer: &Params) {
    for (k, v) in layer {
        merge_entry(base, k, v);
    }
}

/// Merges `v` into `map[k]` field by field, or sets it where `map` has no `k`.
pub fn merge_entry(map: &mut BTreeMap<String, Value>, k: &str, v: &Value) {
    match map.get_mut(k) {
        Some(b) => merge_into(b, v),
        None => {
            map.insert(k.to_string(), v.clone());
        }
    }
}

/// Presets `names` applied in order, then `own` over them: the params a study, a variant or a
/// preset declares (`within` names it in errors).
pub fn layered(
    spec: &Spec,
    names: &[String],
    own: &UniqueMap<Value>,
    within: &str,
) -> Result<Params> {
    let mut out = expand(spec, names, within)?;
    merge_layer(&mut out, &to_params(own));
    Ok(out)
}

fn to_params(own: &UniqueMap<Value>) -> Params {
    own.iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect()
}

/// The params of presets `names` applied in order (each after the presets it applies), for a
/// study or variant `within` (named in errors): an unknown preset or a cycle is an error.
pub fn expand(spec: &Spec, names: &[String], within: &str) -> Result<Params> {
    let mut out = Params::new();
    for n in names {
        let mut stack = Vec::new();
        merge_layer(&mut out, &expand_one(spec, n, within, &mut stack)?);
    }
    Ok(out)
}

fn expand_one(spec: &Spec, name: &str, within: &str, stack: &mut Vec<String>) -> Result<Params> {
    let Some(p) = spec.decl.presets.get(name) else {
        let valid = spec.decl.presets.keys().collect::<Vec<_>>().join(", ");
        bail!(spec.err(
            None,
            name,
            format!("{within}: unknown preset `{name}` (presets: {valid})")
        ));
    };
    if stack.iter().any(|s| s == name) {
        stack.push(name.to_string());
        bail!(spec.err(
            None,
            name,
            format!(
                "presets apply each other in a cycle: {}",
                stack.join(" -> ")
            )
        ));
    }
    stack.push(name.to_string());
    let mut out = Params::new();
    for inner in &p.presets {
        merge_layer(&mut out, &expand_one(spec, inner, within, stack)?);
    }
    stack.pop();
    merge_layer(&mut out, &to_params(&p.params));
    Ok(out)
}

/// Every preset's params name declared steps (as `step.param`) and every preset it applies
/// exists, without cycles.
pub fn check(spec: &Spec) -> Result<()> {
    for (name, p) in spec.decl.presets.iter() {
        for (k, _) in p.params.iter() {
            let (step, _) = split_dotted(spec, name, k)?;
            if spec.decl.steps.get(step).is_none() {
                let valid = spec.decl.steps.keys().collect::<Vec<_>>().join(", ");
                bail!(spec.err(
                    Some(name),
                    k,
                    format!("preset `{name}`: unknown step `{step}` (valid: {valid})")
                ));
            }
        }
        expand(spec, &[name.to_string()], &format!("preset `{name}`"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;
    use std::path::Path;

    fn spec(presets: &str) -> Result<Spec> {
        let text =
            format!(r#"(steps: {{ "a": (), "b": () }}, presets: {{ {presets} }}, studies: {{}})"#);
        Spec::parse(Path::new("pipeline.ron"), &text)
    }

    #[test]
    fn presets_merge_in_order_field_by_field_each_after_those_it_applies() {
        let s = spec(
            r#""old": (params: { "a.x": { "p": 1, "q": 1 } }),
               "older": (presets: ["old"], params: { "a.x": { "q": 2 }, "b.y": 3 }),
               "other": (params: { "a.x": { "r": 4 } })"#,
        )
        .unwrap();
        let got = expand(&s, &["older".into(), "other".into()], "row").unwrap();
        assert_eq!(got["a.x"], json!({"p": 1, "q": 2, "r": 4}));
        assert_eq!(got["b.y"], json!(3));
    }

    #[test]
    fn an_unknown_preset_a_cycle_or_an_unknown_step_is_an_error_that_names_it() {
        let s = spec(r#""p": (params: { "a.x": 1 })"#).unwrap();
        let e = expand(&s, &["q".into()], "study `s`").unwrap_err();
        assert!(
            format!("{e:#}").contains("unknown preset `q` (presets: p)"),
            "{e:#}"
        );
        let e = spec(r#""p": (presets: ["r"]), "r": (presets: ["p"])"#).unwrap_err();
        assert!(format!("{e:#}").contains("cycle: p -> r -> p"), "{e:#}");
        let e = spec(r#""p": (params: { "c.x": 1 })"#).unwrap_err();
        assert!(
            format!("{e:#}").contains("preset `p`: unknown step `c`"),
            "{e:#}"
        );
    }
}
