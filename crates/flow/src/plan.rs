//! Expansion of a [`Spec`] into a petgraph DAG of nodes.
//!
//! A node is one step instantiated for one scene with concrete params. Nodes are identified
//! structurally (`sid` = hash of stage, version, canonical params and the sids of its inputs), so
//! identical nodes reached from different variants or studies are one node. The *key* of a node
//! (see [`crate::key`]) is only known once its inputs' outputs are, at run time.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Result};
use petgraph::graph::{DiGraph, NodeIndex};
use serde_json::Value;

use crate::command::{self, CommandStage};
use crate::key::{encode_value, Hash};
use crate::presets;
use crate::spec::{split_dotted, value_label, Resources, Spec, StudyDecl, SweepDecl};
use crate::stage::{merge_into, Stage};

/// The stages a binary offers.
#[derive(Default, Clone)]
pub struct Registry {
    stages: BTreeMap<&'static str, Arc<dyn Stage>>,
}

impl Registry {
    pub fn new() -> Self {
        Self::default()
    }
    /// Registers a stage. Panics when its output declaration could never be checked: that is a
    /// fault of the program, not of a pipeline.
    pub fn add<S: Stage + 'static>(&mut self, s: S) -> &mut Self {
        if let Err(e) = crate::outputs::validate(&s.outputs()) {
            panic!("stage `{}`: {e:#}", s.name());
        }
        self.stages.insert(s.name(), Arc::new(s));
        self
    }
    pub fn get(&self, name: &str) -> Option<&Arc<dyn Stage>> {
        self.stages.get(name)
    }
    pub fn names(&self) -> Vec<&'static str> {
        self.stages.keys().copied().collect()
    }
}

#[derive(Clone)]
pub enum NodeKind {
    /// A file or directory of the project, hashed by content.
    Source {
        path: PathBuf,
    },
    Stage(Arc<dyn Stage>),
}

#[derive(Clone)]
pub struct Node {
    /// Readable and unique: `step[scene=book,variant=nav]`.
    pub name: String,
    pub step: String,
    /// The code stage (or `source:NAME`); enters the key.
    pub stage: String,
    pub version: u32,
    /// The canonical params the stage runs with.
    pub params: Value,
    /// What of them enters the key, the lock and the store's record ([`Stage::key_params`]).
    pub key_params: Value,
    /// Slot -> upstream node, sorted by slot.
    pub inputs: Vec<(String, NodeIndex)>,
    pub kind: NodeKind,
    pub resources: Resources,
    pub sid: Hash,
}

pub struct Plan {
    pub graph: DiGraph<Node, String>,
    by_sid: HashMap<Hash, NodeIndex>,
    by_name: HashMap<String, NodeIndex>,
    /// Study -> its nodes (targets and everything upstream), topologically sorted.
    pub studies: BTreeMap<String, Vec<NodeIndex>>,
    /// Study -> its targets, one per (variant, scene, target step), in declaration order.
    pub targets: BTreeMap<String, Vec<Target>>,
    pub default_study: Option<String>,
}

/// One target of a study as instantiated: which variant and scene produced which node.
#[derive(Debug, Clone)]
pub struct Target {
    pub variant: Option<String>,
    /// The table row the variant reports in (its `row`, else its name).
    pub row: Option<String>,
    pub scene: Option<String>,
    pub step: String,
    pub node: NodeIndex,
}

struct Variant {
    name: Option<String>,
    row: Option<String>,
    params: BTreeMap<String, BTreeMap<String, Value>>, // step -> param -> value
    inputs: BTreeMap<String, BTreeMap<String, String>>, // step -> slot -> upstream
    targets: Vec<String>,
    /// The `step.param` overrides that come from the study's own `params` (not the variant's):
    /// a bad one is the study's to blame.
    from_study: std::collections::BTreeSet<String>,
}

impl Plan {
    pub fn node(&self, ix: NodeIndex) -> &Node {
        &self.graph[ix]
    }
    pub fn find(&self, name: &str) -> Option<NodeIndex> {
        self.by_name.get(name).copied()
    }
    pub fn all_nodes(&self) -> Vec<NodeIndex> {
        petgraph::algo::toposort(&self.graph, None).unwrap_or_default()
    }
    pub fn study_nodes(&self, study: &str) -> Result<&[NodeIndex]> {
        match self.studies.get(study) {
            Some(v) => Ok(v),
            None => bail!(
                "unknown study `{study}` (studies: {})",
                self.studies.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        }
    }
    /// Nodes of several studies, deduplicated, in topological order.
    pub fn nodes_of(&self, studies: &[String]) -> Result<Vec<NodeIndex>> {
        let mut want = std::collections::HashSet::new();
        for s in studies {
            want.extend(self.study_nodes(s)?.iter().copied());
        }
        Ok(self
            .all_nodes()
            .into_iter()
            .filter(|n| want.contains(n))
            .collect())
    }
    /// `roots` and every node upstream of them.
    fn upstream_set(&self, roots: Vec<NodeIndex>) -> std::collections::HashSet<NodeIndex> {
        let mut keep = std::collections::HashSet::new();
        let mut stack = roots;
        while let Some(n) = stack.pop() {
            if keep.insert(n) {
                stack.extend(self.graph[n].inputs.iter().map(|(_, i)| *i));
            }
        }
        keep
    }
    /// `roots` and everything they need, in topological order.
    pub fn closure(&self, roots: &[NodeIndex]) -> Vec<NodeIndex> {
        let keep = self.upstream_set(roots.to_vec());
        self.all_nodes()
            .into_iter()
            .filter(|n| keep.contains(n))
            .collect()
    }
    /// Restricts a node set to those of `stage` steps and what they need.
    pub fn only_stage(&self, nodes: &[NodeIndex], stage: &str) -> Vec<NodeIndex> {
        let keep = self.upstream_set(
            nodes
                .iter()
                .copied()
                .filter(|n| self.graph[*n].step == stage || self.graph[*n].stage == stage)
                .collect(),
        );
        nodes.iter().copied().filter(|n| keep.contains(n)).collect()
    }

    pub fn build(spec: &Spec, registry: &Registry) -> Result<Plan> {
        check_stages(spec, registry)?;
        let mut plan = Plan {
            graph: DiGraph::new(),
            by_sid: HashMap::new(),
            by_name: HashMap::new(),
            studies: BTreeMap::new(),
            targets: BTreeMap::new(),
            default_study: spec.decl.default.clone(),
        };
        for (sname, study) in spec.decl.studies.iter() {
            let mut nodes = Vec::new();
            let mut targets = Vec::new();
            let scenes: Vec<Option<String>> = if study.scenes.is_empty() {
                vec![None]
            } else {
                study.scenes.iter().cloned().map(Some).collect()
            };
            for variant in variants_of(spec, sname, study)? {
                for scene in &scenes {
                    let mut memo = HashMap::new();
                    let at = Within {
                        spec,
                        registry,
                        study: sname,
                        variant: &variant,
                        scene: scene.as_deref(),
                    };
                    for t in &variant.targets {
                        let ix = plan.instantiate(&at, t, &mut memo)?;
                        nodes.push(ix);
                        targets.push(Target {
                            variant: variant.name.clone(),
                            row: variant.row.clone().or_else(|| variant.name.clone()),
                            scene: scene.clone(),
                            step: t.clone(),
                            node: ix,
                        });
                    }
                }
            }
            let order = plan.closure(&nodes);
            plan.studies.insert(sname.to_string(), order);
            plan.targets.insert(sname.to_string(), targets);
        }
        Ok(plan)
    }

    fn instantiate(
        &mut self,
        at: &Within,
        step: &str,
        memo: &mut HashMap<String, (NodeIndex, bool)>,
    ) -> Result<NodeIndex> {
        let mut path = Vec::new();
        Ok(self.instantiate_inner(at, step, memo, &mut path)?.0)
    }

    /// Returns the node and whether the variant affected it (for its label).
    fn instantiate_inner(
        &mut self,
        at: &Within,
        step: &str,
        memo: &mut HashMap<String, (NodeIndex, bool)>,
        path: &mut Vec<String>,
    ) -> Result<(NodeIndex, bool)> {
        if let Some(r) = memo.get(step) {
            return Ok(*r);
        }
        // Steps being instantiated above this one: meeting one again is a cycle, which only a
        // variant's rewiring can create (Spec::parse rejects cycles between declared steps).
        if let Some(i) = path.iter().position(|p| p == step) {
            let cycle = path[i..].join(" -> ");
            let variant_name = at.variant.name.as_deref().unwrap_or("(default)");
            bail!(at.spec.err(
                Some(at.study),
                step,
                format!(
                    "study `{}`, variant `{variant_name}`: its input rewiring makes a cycle: {cycle} -> {step}",
                    at.study
                )
            ));
        }
        let (node, affected) = if let Some(tmpl) = at.spec.decl.sources.get(step) {
            (at.source_node(step, tmpl)?, false)
        } else {
            let (wiring, rewired) = at.wiring(step)?;
            let mut affected = rewired;
            let mut inputs = Vec::new();
            path.push(step.to_string());
            for (slot, up) in &wiring {
                let (ix, a) = self.instantiate_inner(at, up, memo, path)?;
                affected |= a;
                inputs.push((slot.clone(), ix));
            }
            path.pop();
            let (stage_name, stage) = stage_of(at.spec, at.registry, step)?;
            let (params, overridden) = at.params(step, stage.as_ref())?;
            affected |= overridden;
            let key_params = stage.key_params(&params);
            let sid = step_sid(&stage_name, stage.as_ref(), &key_params, &inputs, |ix| {
                &self.graph[ix].sid
            });
            (
                at.step_node(
                    step,
                    stage_name,
                    stage,
                    (params, key_params),
                    inputs,
                    sid,
                    affected,
                ),
                affected,
            )
        };
        let ix = self.add(node, at.study);
        memo.insert(step.to_string(), (ix, affected));
        Ok((ix, affected))
    }

    /// The node with `node`'s content, added unless one with the same content exists.
    fn add(&mut self, node: Node, study: &str) -> NodeIndex {
        if let Some(&ix) = self.by_sid.get(&node.sid) {
            return ix;
        }
        let mut node = node;
        if self.by_name.contains_key(&node.name) {
            // Same label, different content (e.g. variants of two studies sharing a name).
            node.name = format!("{}@{}", node.name, &node.sid[..8]);
            node.name = node.name.replacen('[', &format!("[study={study},"), 1);
        }
        let inputs = node.inputs.clone();
        let name = node.name.clone();
        let sid = node.sid.clone();
        let ix = self.graph.add_node(node);
        for (slot, up) in inputs {
            self.graph.add_edge(up, ix, slot);
        }
        self.by_sid.insert(sid, ix);
        self.by_name.insert(name, ix);
        ix
    }
}

/// Where a step is being instantiated: in which study, variant and scene.
struct Within<'a> {
    spec: &'a Spec,
    registry: &'a Registry,
    study: &'a str,
    variant: &'a Variant,
    scene: Option<&'a str>,
}

impl Within<'_> {
    fn decl(&self, step: &str) -> &crate::spec::StepDecl {
        self.spec
            .decl
            .steps
            .get(step)
            .expect("checked by Spec::parse")
    }

    fn scene_label(&self) -> Option<String> {
        self.scene.map(|s| format!("scene={s}"))
    }

    /// A source node: the file or folder `tmpl` names, with `{scene}` filled in.
    fn source_node(&self, step: &str, tmpl: &str) -> Result<Node> {
        let (spec, study, scene) = (self.spec, self.study, self.scene);
        if tmpl.contains("{scene}") && scene.is_none() {
            bail!(spec.err(
                Some(study),
                study,
                format!("study `{study}` uses source `{step}` ({tmpl}) but names no scenes")
            ));
        }
        let rel = tmpl.replace("{scene}", scene.unwrap_or(""));
        let path = spec.dir().join(&rel);
        if !path.exists() {
            let what = scene.map(|s| format!(", scene `{s}`")).unwrap_or_default();
            bail!(spec.err(
                Some(study),
                scene.unwrap_or(study),
                format!(
                    "study `{study}`{what}: source `{step}`: `{}` does not exist",
                    path.display()
                )
            ));
        }
        let mut h = blake3::Hasher::new();
        h.update(b"source\0");
        h.update(step.as_bytes());
        h.update(b"\0");
        h.update(rel.as_bytes());
        let name = if tmpl.contains("{scene}") {
            format!("{step}[{}]", self.scene_label().unwrap_or_default())
        } else {
            step.to_string()
        };
        Ok(Node {
            name,
            step: step.to_string(),
            stage: format!("source:{step}"),
            version: 1,
            key_params: Value::String(rel.clone()),
            params: Value::String(rel),
            inputs: Vec::new(),
            kind: NodeKind::Source { path },
            resources: Resources::default(),
            sid: h.finalize().to_hex().to_string(),
        })
    }

    /// The step's input wiring with the variant's rewiring, and whether it rewired any.
    fn wiring(&self, step: &str) -> Result<(BTreeMap<String, String>, bool)> {
        let decl = self.decl(step);
        let mut wiring: BTreeMap<String, String> = decl
            .inputs
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
        let Some(rw) = self.variant.inputs.get(step) else {
            return Ok((wiring, false));
        };
        for (slot, up) in rw {
            if !wiring.contains_key(slot) {
                bail!(self.spec.err(
                    Some(self.study),
                    &format!("{step}.{slot}"),
                    format!(
                        "study `{}`: step `{step}` has no input `{slot}` (inputs: {})",
                        self.study,
                        wiring.keys().cloned().collect::<Vec<_>>().join(", ")
                    )
                ));
            }
            wiring.insert(slot.clone(), up.clone());
        }
        Ok((wiring, !rw.is_empty()))
    }

    /// The step's canonical params (declared, then the variant's overrides), and whether the
    /// variant overrode any. An error points at the override to blame.
    fn params(&self, step: &str, stage: &dyn Stage) -> Result<(Value, bool)> {
        let decl = self.decl(step);
        let declared = decl
            .params
            .clone()
            .unwrap_or(Value::Object(Default::default()));
        let overrides = self.variant.params.get(step);
        let mut params = declared.clone();
        if let Some(ov) = overrides {
            let ov = Value::Object(ov.iter().map(|(k, v)| (k.clone(), v.clone())).collect());
            merge_into(&mut params, &ov);
        }
        let params = stage.normalize_params(&params).map_err(|e| {
            let Some(ov) = overrides else {
                return self
                    .spec
                    .err(Some(step), step, format!("step `{step}`: {e:#}"));
            };
            // The override to blame: the first that fails on its own over the declared
            // params (else the first of the step's overrides).
            let culprit = ov
                .iter()
                .find(|(k, v)| {
                    let mut one = declared.clone();
                    let single =
                        Value::Object([((*k).clone(), (*v).clone())].into_iter().collect());
                    merge_into(&mut one, &single);
                    stage.normalize_params(&one).is_err()
                })
                .or_else(|| ov.iter().next())
                .map(|(k, _)| k.clone())
                .unwrap_or_default();
            let key = format!("{step}.{culprit}");
            // The study's own params are the study's to blame, whichever variant met them.
            let variant = match self.variant.from_study.contains(&key) {
                true => None,
                false => self.variant.name.as_deref(),
            };
            let within = match (variant, self.variant.from_study.contains(&key)) {
                (Some(v), _) => format!(", variant `{v}`"),
                (None, true) => ", its params".to_string(),
                (None, false) => String::new(),
            };
            anyhow::anyhow!(
                "{}: study `{}`{within}: `{key}`: {e:#}",
                self.spec.pos_in_study(self.study, variant, &key),
                self.study
            )
        })?;
        Ok((params, overrides.is_some()))
    }

    /// A stage node, labelled by scene and (when it affected the node) variant.
    #[allow(clippy::too_many_arguments)]
    fn step_node(
        &self,
        step: &str,
        stage_name: String,
        stage: Arc<dyn Stage>,
        (params, key_params): (Value, Value),
        inputs: Vec<(String, NodeIndex)>,
        sid: String,
        affected: bool,
    ) -> Node {
        let decl = self.decl(step);
        let mut label: Vec<String> = self.scene_label().into_iter().collect();
        if affected {
            if let Some(v) = &self.variant.name {
                label.push(format!("variant={v}"));
            }
        }
        let name = if label.is_empty() {
            step.to_string()
        } else {
            format!("{step}[{}]", label.join(","))
        };
        Node {
            name,
            step: step.to_string(),
            stage: stage_name,
            version: stage.version(),
            params,
            key_params,
            inputs,
            kind: NodeKind::Stage(stage),
            resources: decl
                .resources
                .clone()
                .unwrap_or_default()
                .over(&self.spec.decl.resources.clone().unwrap_or_default()),
            sid,
        }
    }
}

/// A stage node's structural id: its stage, version, params and its inputs' ids by slot.
fn step_sid<'g>(
    stage_name: &str,
    stage: &dyn Stage,
    params: &Value,
    inputs: &[(String, NodeIndex)],
    sid_of: impl Fn(NodeIndex) -> &'g String,
) -> String {
    let mut h = blake3::Hasher::new();
    h.update(b"step\0");
    h.update(stage_name.as_bytes());
    h.update(&stage.version().to_le_bytes());
    encode_value(&mut h, params);
    for (slot, ix) in inputs {
        h.update(slot.as_bytes());
        h.update(sid_of(*ix).as_bytes());
    }
    h.finalize().to_hex().to_string()
}

/// The stage a step instantiates (its name as keyed, and the stage): a registered stage, or a
/// [`CommandStage`] built from the step's `cmd`.
fn stage_of(spec: &Spec, registry: &Registry, step: &str) -> Result<(String, Arc<dyn Stage>)> {
    let decl = spec.decl.steps.get(step).expect("checked by Spec::parse");
    match decl.command() {
        Some(c) => {
            let inputs = decl.inputs.keys().map(String::from).collect();
            let stage = CommandStage::new(step, &c, inputs, decl.params.as_ref(), &spec.dir())
                .map_err(|e| spec.err(Some(step), step, format!("command step `{step}`: {e:#}")))?;
            Ok((command::STAGE.to_string(), Arc::new(stage)))
        }
        None => {
            let name = decl.stage.clone().unwrap_or_else(|| step.to_string());
            let stage = registry
                .get(&name)
                .expect("checked by check_stages")
                .clone();
            Ok((name, stage))
        }
    }
}

fn check_stages(spec: &Spec, registry: &Registry) -> Result<()> {
    for (name, step) in spec.decl.steps.iter() {
        if step.cmd.is_some() {
            if let Some(stage) = &step.stage {
                bail!(spec.err(
                    Some(name),
                    name,
                    format!("step `{name}` has both `stage: \"{stage}\"` and `cmd`: a step runs one or the other")
                ));
            }
            stage_of(spec, registry, name)?;
            continue;
        }
        if let Some(field) = [
            ("outputs", step.outputs.is_some()),
            ("code", step.code.is_some()),
            ("env", step.env.is_some()),
        ]
        .iter()
        .find_map(|(f, set)| set.then_some(*f))
        {
            bail!(spec.err(
                Some(name),
                name,
                format!("step `{name}`: `{field}` belongs to command steps (those with `cmd`); a stage declares its own")
            ));
        }
        let stage_name = step.stage.clone().unwrap_or_else(|| name.to_string());
        let Some(stage) = registry.get(&stage_name) else {
            bail!(spec.err(
                Some(name),
                &stage_name,
                format!(
                    "step `{name}`: unknown stage `{stage_name}` (stages: {})",
                    registry.names().join(", ")
                )
            ));
        };
        let declared: Vec<&str> = step.inputs.keys().collect();
        let mut want: Vec<&str> = stage.inputs().to_vec();
        want.sort();
        let mut have = declared.clone();
        have.sort();
        if want != have {
            bail!(spec.err(
                Some(name),
                name,
                format!(
                    "step `{name}`: stage `{stage_name}` takes inputs [{}], pipeline gives [{}]",
                    want.join(", "),
                    have.join(", ")
                )
            ));
        }
    }
    Ok(())
}

fn variants_of(spec: &Spec, study: &str, decl: &StudyDecl) -> Result<Vec<Variant>> {
    let mut base = Variant {
        name: None,
        row: None,
        params: BTreeMap::new(),
        inputs: BTreeMap::new(),
        targets: decl.targets.clone(),
        from_study: decl.params.iter().map(|(k, _)| k.to_string()).collect(),
    };
    // The study's presets, then its own params; a variant's presets and params over those.
    let study_params = presets::layered(
        spec,
        &decl.presets,
        &decl.params,
        &format!("study `{study}`"),
    )?;
    add_params(spec, study, &mut base, &study_params)?;
    let mut out = Vec::new();
    for v in &decl.variants {
        let mut var = Variant {
            name: Some(v.name.clone()),
            row: v.row.clone(),
            params: base.params.clone(),
            inputs: BTreeMap::new(),
            targets: v.targets.clone().unwrap_or_else(|| decl.targets.clone()),
            from_study: base
                .from_study
                .iter()
                .filter(|k| v.params.get(k.as_str()).is_none())
                .cloned()
                .collect(),
        };
        let within = format!("study `{study}`, variant `{}`", v.name);
        let layer = presets::layered(spec, &v.presets, &v.params, &within)?;
        add_params(spec, study, &mut var, &layer)?;
        for (k, up) in v.inputs.iter() {
            let (s, slot) = split_dotted(spec, study, k)?;
            var.inputs
                .entry(s.to_string())
                .or_default()
                .insert(slot.to_string(), up.clone());
        }
        out.push(var);
    }
    for sw in &decl.sweeps {
        out.extend(sweep_variants(spec, study, decl, &base, sw)?);
    }
    if out.is_empty() {
        out.push(base);
    }
    Ok(out)
}

/// Merges `layer` (`"step.param"` -> value) into `var`'s params, each value field by field.
fn add_params(spec: &Spec, study: &str, var: &mut Variant, layer: &presets::Params) -> Result<()> {
    for (k, val) in layer {
        let (s, p) = split_dotted(spec, study, k)?;
        presets::merge_entry(var.params.entry(s.to_string()).or_default(), p, val);
    }
    Ok(())
}

/// One variant per value of sweep `sw`, named `param=value`, over the study's `base`.
fn sweep_variants(
    spec: &Spec,
    study: &str,
    decl: &StudyDecl,
    base: &Variant,
    sw: &SweepDecl,
) -> Result<Vec<Variant>> {
    let mut out = Vec::new();
    let (s, p) = split_dotted(spec, study, &sw.param)?;
    for val in &sw.values {
        let name = format!("{}={}", sw.param, value_label(val));
        if let Err(why) = crate::spec::check_variant_name(&name) {
            bail!(spec.err(
                Some(study),
                &sw.param,
                format!(
                    "study `{study}`: sweep of `{}`: variant {name:?}: {why}",
                    sw.param
                )
            ));
        }
        let mut var = Variant {
            name: Some(name),
            row: None,
            params: base.params.clone(),
            inputs: BTreeMap::new(),
            targets: decl.targets.clone(),
            from_study: base
                .from_study
                .iter()
                .filter(|k| **k != sw.param)
                .cloned()
                .collect(),
        };
        var.params
            .entry(s.to_string())
            .or_default()
            .insert(p.to_string(), val.clone());
        out.push(var);
    }
    Ok(out)
}
