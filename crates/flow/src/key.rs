//! Node keys: blake3 over a canonical encoding of (stage name, stage version, params, input
//! output hashes). Nothing else — no paths, timestamps, hosts or thread counts — enters a key.
//!
//! The canonical encoding is type-tagged and length-prefixed, object keys are sorted (serde_json's
//! map is a BTreeMap) and floats are written by their bit pattern, so `0.1` and `0.1000001` differ
//! and `1` (an integer) and `1.0` (a float) differ. Params are normalised through the stage's typed
//! params struct before they get here, so both spellings of one value reach the same key.
//!
//! A field added to a params struct after keys were made would change every key. A stage names
//! such fields with the value that computes what was computed before they existed
//! ([`crate::TypedStage::key_omits`]); [`omit`] leaves a field out of the key while it holds that
//! value, so every older key holds and the stage's defaults can be whatever the pipeline uses.
//! A field removed from a params struct (one the stage never read) likewise: the stage names it
//! with the value every older key holds ([`crate::TypedStage::key_retired`]) and [`restore`]
//! puts it back into the key at that value.

use std::collections::BTreeMap;

use serde_json::Value;

pub type Hash = String; // lowercase hex blake3

pub fn hash_bytes(bytes: &[u8]) -> Hash {
    blake3::hash(bytes).to_hex().to_string()
}

fn put(h: &mut blake3::Hasher, tag: u8, bytes: &[u8]) {
    h.update(&[tag]);
    h.update(&(bytes.len() as u64).to_le_bytes());
    h.update(bytes);
}

pub fn encode_value(h: &mut blake3::Hasher, v: &Value) {
    match v {
        Value::Null => put(h, b'n', &[]),
        Value::Bool(b) => put(h, b'b', &[*b as u8]),
        Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                put(h, b'i', &i.to_le_bytes())
            } else if let Some(u) = n.as_u64() {
                put(h, b'u', &u.to_le_bytes())
            } else {
                let f = n.as_f64().unwrap_or(f64::NAN);
                put(h, b'f', &f.to_bits().to_le_bytes())
            }
        }
        Value::String(s) => put(h, b's', s.as_bytes()),
        Value::Array(a) => {
            put(h, b'[', &(a.len() as u64).to_le_bytes());
            for x in a {
                encode_value(h, x);
            }
        }
        Value::Object(o) => {
            put(h, b'{', &(o.len() as u64).to_le_bytes());
            for (k, x) in o {
                put(h, b'k', k.as_bytes());
                encode_value(h, x);
            }
        }
    }
}

/// `params` without the fields `omits` names while they hold the values given: each is a dotted
/// path from the params' root (`distill.rollout`) and a value; a field equal to it is removed.
/// Shorter paths first, so a whole struct at its old value goes before its fields are looked at.
pub fn omit(params: &Value, omits: &[(&str, Value)]) -> Value {
    let mut out = params.clone();
    let mut omits: Vec<&(&str, Value)> = omits.iter().collect();
    omits.sort_by_key(|(path, _)| path.split('.').count());
    for (path, value) in omits {
        let parts: Vec<&str> = path.split('.').collect();
        remove_if_equal(&mut out, &parts, value);
    }
    out
}

/// `params` with the fields `retired` names put back where they are missing: each a dotted
/// path from the params' root (`distill.goal.steps`) and the value it had; a field whose parent
/// is missing stays out.
pub fn restore(params: &Value, retired: &[(&str, Value)]) -> Value {
    let mut out = params.clone();
    for (path, value) in retired {
        let parts: Vec<&str> = path.split('.').collect();
        insert_if_missing(&mut out, &parts, value);
    }
    out
}

/// Inserts `value` at `path` below `v` where that field is missing and its parent is an object.
fn insert_if_missing(v: &mut Value, path: &[&str], value: &Value) {
    let Value::Object(o) = v else { return };
    match path {
        [] => {}
        [field] => {
            o.entry(field.to_string()).or_insert_with(|| value.clone());
        }
        [first, rest @ ..] => {
            if let Some(inner) = o.get_mut(*first) {
                insert_if_missing(inner, rest, value);
            }
        }
    }
}

/// Removes the field at `path` below `v` if it equals `value`; nothing where the path is not.
fn remove_if_equal(v: &mut Value, path: &[&str], value: &Value) {
    let Value::Object(o) = v else { return };
    match path {
        [] => {}
        [field] => {
            if o.get(*field) == Some(value) {
                o.remove(*field);
            }
        }
        [first, rest @ ..] => {
            if let Some(inner) = o.get_mut(*first) {
                remove_if_equal(inner, rest, value);
            }
        }
    }
}

/// The output files of one node: relative path -> content hash.
pub type Outputs = BTreeMap<String, Hash>;

/// Key of a node computed by `stage` at `version` with canonical `params` from inputs whose
/// outputs are `inputs` (slot -> outputs). Input *output hashes* enter, not input keys: a node
/// whose inputs were recomputed to identical bytes keeps its key (early cut-off).
pub fn node_key(
    stage: &str,
    version: u32,
    params: &Value,
    inputs: &BTreeMap<String, Outputs>,
) -> Hash {
    let mut h = blake3::Hasher::new();
    put(&mut h, b'S', b"flow-node-key-v1");
    put(&mut h, b'S', stage.as_bytes());
    put(&mut h, b'V', &version.to_le_bytes());
    encode_value(&mut h, params);
    put(&mut h, b'I', &(inputs.len() as u64).to_le_bytes());
    for (slot, outs) in inputs {
        put(&mut h, b'k', slot.as_bytes());
        put(&mut h, b'O', &(outs.len() as u64).to_le_bytes());
        for (rel, hash) in outs {
            put(&mut h, b'p', rel.as_bytes());
            put(&mut h, b'h', hash.as_bytes());
        }
    }
    h.finalize().to_hex().to_string()
}

/// Key of a source node (a file or directory of the project): it depends only on content.
pub fn source_key(name: &str, outputs: &Outputs) -> Hash {
    let mut inputs = BTreeMap::new();
    inputs.insert("content".to_string(), outputs.clone());
    node_key(&format!("source:{name}"), 1, &Value::Null, &inputs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn omit_removes_a_field_only_at_its_given_value() {
        let p = json!({"a": {"x": 0.0, "y": 1}, "b": 2});
        let omits = [("a.x", json!(0.0)), ("b", json!(3))];
        assert_eq!(omit(&p, &omits), json!({"a": {"y": 1}, "b": 2}));
        // A path that is not there, or runs through a non-object, removes nothing.
        let none = [("c.b", json!(2)), ("b.x", json!(2))];
        assert_eq!(omit(&p, &none), p);
    }

    #[test]
    fn restore_puts_a_retired_field_back_only_where_it_is_missing() {
        let retired = [
            ("g.steps", json!(1500)),
            ("g.w.c", json!(0.0)),
            ("h.x", json!(1)),
        ];
        let p = json!({"g": {"poses": 128, "w": {"pot": 50.0}}, "k": 2});
        let want =
            json!({"g": {"poses": 128, "steps": 1500, "w": {"pot": 50.0, "c": 0.0}}, "k": 2});
        assert_eq!(restore(&p, &retired), want);
        // A value present is kept, and no parent is made up.
        let set = json!({"g": {"steps": 7, "w": {"c": 1.0}}});
        assert_eq!(
            restore(&set, &retired),
            json!({"g": {"steps": 7, "w": {"c": 1.0}}})
        );
    }

    #[test]
    fn a_struct_narrowed_to_what_it_reads_keys_as_the_whole_one_with_the_rest_restored() {
        // Sorted object keys make the restored key equal the old one whatever the order.
        let old = json!({"goal": {"a": 1, "lr": 0.5, "w": {"c": 0.0, "pot": 50.0}}});
        let narrow = json!({"goal": {"a": 1, "w": {"pot": 50.0}}});
        let retired = [("goal.lr", json!(0.5)), ("goal.w.c", json!(0.0))];
        let key = |p: &Value| node_key("s", 1, p, &BTreeMap::new());
        assert_eq!(key(&restore(&narrow, &retired)), key(&old));
        assert_ne!(key(&narrow), key(&old));
    }

    #[test]
    fn omit_looks_at_a_whole_struct_before_its_fields() {
        let off = json!({"fraction": 0.0, "ratio": 1.25});
        let omits = [("r.ratio", json!(1.25)), ("r", off.clone())];
        // At its old value the struct goes whole; on, only its own field at the old value.
        assert_eq!(omit(&json!({"r": off, "k": 1}), &omits), json!({"k": 1}));
        let on = json!({"r": {"fraction": 0.15, "ratio": 1.25}});
        assert_eq!(omit(&on, &omits), json!({"r": {"fraction": 0.15}}));
    }

    #[test]
    fn key_ignores_map_order_but_not_values_or_types() {
        let a = json!({"a": 1, "b": 0.5});
        let b: Value = serde_json::from_str(r#"{"b": 0.5, "a": 1}"#).unwrap();
        let none = BTreeMap::new();
        assert_eq!(node_key("s", 1, &a, &none), node_key("s", 1, &b, &none));
        assert_ne!(node_key("s", 1, &a, &none), node_key("s", 2, &a, &none));
        assert_ne!(node_key("s", 1, &a, &none), node_key("t", 1, &a, &none));
        assert_ne!(
            node_key("s", 1, &json!({"a": 1, "b": 0.5000001}), &none),
            node_key("s", 1, &a, &none)
        );
        assert_ne!(
            node_key("s", 1, &json!({"a": 1.0, "b": 0.5}), &none),
            node_key("s", 1, &a, &none)
        );
    }

    #[test]
    fn key_depends_on_input_output_hashes() {
        let p = json!({});
        let mut i1 = BTreeMap::new();
        i1.insert(
            "x".to_string(),
            Outputs::from([("f".to_string(), "aa".to_string())]),
        );
        let mut i2 = i1.clone();
        i2.get_mut("x")
            .unwrap()
            .insert("f".to_string(), "ab".to_string());
        assert_ne!(node_key("s", 1, &p, &i1), node_key("s", 1, &p, &i2));
    }
}
