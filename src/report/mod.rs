//! `npf report STUDY` (and the step after every successful `npf run`): the study's audits read
//! back from the store, pooled per table row (scene × method × protocol × variant row), written
//! as Markdown and CSV in the paper's layout with the paper's numbers beside ours, JSON lines
//! with `--json`, and figures as SVG and PNG (`figures/`).
//!
//! Why not a cached stage: a report carries planning times, which are run-dependent and live in
//! the records' `metrics`, outside every hash; and it spans a whole study, whose nodes a stage
//! cannot see. It is cheap (seconds) and remade from the store each time.

pub(crate) mod figures;
mod paper;
pub mod readme;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use flow::cli::{Common, Ctx, StoreArg};
use flow::results::Results;
use flow::Store;
use geom::audit::{Band, TrialAudit};
use petgraph::graph::NodeIndex;
use serde::Serialize;
use stages::artifacts::audit::{aggregate, AuditJson, MeanStd, Protocol};
use stages::artifacts::fidelity::TrialFidelity;
use stages::artifacts::Method;

#[derive(Args, Debug, Clone)]
pub struct ReportArgs {
    /// The study (default: the pipeline's default study).
    study: Option<String>,
    #[command(flatten)]
    common: Common,
    #[command(flatten)]
    store: StoreArg,
    /// Where the report goes (default: reports/STUDY beside the pipeline). With --json, nothing
    /// is written unless --out is given.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `npf run` writes the report of each study it ran.
pub struct ReportHook;

impl flow::cli::Hooks for ReportHook {
    /// Beside the study's report; a run of several studies, in `reports/` under their names.
    fn timings_dir(&self, ctx: &Ctx, studies: &[String]) -> std::path::PathBuf {
        let reports = ctx.spec.dir().join("reports");
        match studies {
            [one] => reports.join(one),
            many => reports.join(format!("timings-{}", many.join("+"))),
        }
    }
    fn after_run(&self, ctx: &Ctx, store: &Store, study: &str) -> Result<()> {
        let out = ctx.spec.dir().join("reports").join(study);
        let c = write_report(ctx, store, study, &out)?;
        eprintln!(
            "report: {} ({} rows)",
            out.join("README.md").display(),
            c.rows.len()
        );
        for (name, f) in &c.recons {
            eprintln!(
                "{name}: Chamfer {:.4} m, {:.1} % of the true surface within 2 cm{}",
                f.chamfer_m,
                f.true_surface_within_2cm * 100.0,
                if f.meets_2cm_80pct {
                    ""
                } else {
                    " (below the 2 cm / 80 % mark)"
                }
            );
        }
        for r in c.rows.iter().filter(|r| r.method.is_field()) {
            eprintln!("{}", row_line(r));
        }
        warn_missing(study, &c);
        Ok(())
    }
}

/// One field row in a line, for `npf run`'s log: how the field fared as a planner.
fn row_line(r: &Row) -> String {
    let cm = |v: Option<f64>| v.map_or("–".to_string(), |m| format!("{:.1} cm", m * 100.0));
    format!(
        "{} · {} · {}{}: N {}, SR_CF {} % (alone {} %), SR {} %, stall {} % (before escapes {} %), CF_GT {} %, clearance to GT mean {} (min {}), OE {}°",
        r.scene,
        r.method,
        r.protocol,
        if r.variant.is_empty() { String::new() } else { format!(" · {}", r.variant) },
        r.n,
        pct(r.sr_cf),
        pct(r.sr_alone),
        pct(r.sr),
        pct(r.stall),
        pct(r.stall_first),
        pct(r.cf_gt),
        cm(r.clearance_m),
        cm(r.clearance_min_m),
        r.oe_deg.map_or("–".to_string(), |v| format!("{v:.1}")),
    )
}

pub fn run(a: ReportArgs, registry: &flow::Registry) -> Result<i32> {
    let ctx = flow::cli::load(&a.common, registry)?;
    let study = match a.study.clone().or_else(|| ctx.plan.default_study.clone()) {
        Some(s) => s,
        None => anyhow::bail!("name a study"),
    };
    let store = Store::read_only(&flow::cli::store_dir(&a.store.store, &a.common));
    let c = if a.common.json {
        let c = match &a.out {
            Some(out) => write_report(&ctx, &store, &study, out)?,
            None => collect(&ctx, &open_results(&ctx, &store, &study)?, &study)?,
        };
        for r in &c.rows {
            println!("{}", serde_json::to_string(r)?);
        }
        c
    } else {
        let out = a
            .out
            .clone()
            .unwrap_or_else(|| ctx.spec.dir().join("reports").join(&study));
        let c = write_report(&ctx, &store, &study, &out)?;
        println!(
            "{} rows; report in {}",
            c.rows.len(),
            out.join("README.md").display()
        );
        c
    };
    // Missing rows: the report is written (naming them) but the command fails.
    warn_missing(&study, &c);
    Ok(i32::from(!c.missing.is_empty()))
}

/// One table row: a (scene, method, protocol, variant row) pool of audited trials.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub study: String,
    pub scene: String,
    pub method: Method,
    pub protocol: Protocol,
    pub variant: String,
    pub n: usize,
    pub sr: f64,
    /// Reached and collision-free against ground truth (TCP and, executed, arm links): our
    /// headline metric; the paper's SR counts reaching alone.
    pub sr_cf: f64,
    /// Success by position alone (within 3 cm): the position-only field's success.
    pub sr_position: f64,
    pub n_exec: usize,
    pub cf_gt: f64,
    /// CF_GT among the obstacle-blocked starts (the loss ablation's "CF_GT blk").
    pub cf_gt_blocked: Option<f64>,
    pub clearance_m: Option<f64>,
    pub clearance_m_std: Option<f64>,
    /// The smallest TCP clearance to ground truth over every trial with a trajectory (m).
    pub clearance_min_m: Option<f64>,
    pub band_collide: f64,
    pub band_graze: f64,
    pub band_clear: f64,
    pub link_coll: Option<f64>,
    pub link_coll_std: Option<f64>,
    /// Share of states with the gripper touching an obstacle or the table (mean over
    /// successful trials).
    pub gripper_coll: Option<f64>,
    pub stall: f64,
    /// Reached and collision-free with no rescue (escape, retried branch, fallback): the field
    /// alone.
    pub sr_alone: f64,
    /// The first descent stalled, before any escape.
    pub stall_first: f64,
    /// A rescue made the trajectory.
    pub rescued: f64,
    pub plan_s: Option<f64>,
    pub plan_s_std: Option<f64>,
    pub exec_s: Option<f64>,
    pub exec_s_std: Option<f64>,
    pub traj_m: Option<f64>,
    pub traj_m_std: Option<f64>,
    pub oe_deg: Option<f64>,
    pub oe_deg_std: Option<f64>,
    /// Mean |orientation error| about tool x, y, z (°), over trials with a trajectory.
    pub oe_axes_deg: Option<[f64; 3]>,
    /// Validation gradient alignment of the field that planned (npf rows).
    pub grad_q: Option<f64>,
    /// The same for the position gradient alone (the position-only field's score).
    pub grad_q_position: Option<f64>,
    /// Audit nodes pooled into the row (RRT* seeds).
    pub nodes: usize,
    /// Trials without a trajectory (refused, no path), with the reason: failures, counted in N.
    pub refusals: Vec<String>,
    /// How the row's paths run on D (rows whose plans have a fidelity step).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub on_d: Option<OnD>,
}

/// A row's paths on the navigation function D (`stages::fidelity`), beside the audit.
#[derive(Debug, Clone, Serialize)]
pub struct OnD {
    #[serde(flatten)]
    pub aggregate: stages::artifacts::fidelity::FidelityAggregate,
    /// Of the paths the audit puts in the collide band, the share that entered D's blocked
    /// voxels: a collision the field's fit made (the rest stayed in D's free set: the hull's).
    pub collide_entered: Option<f64>,
}

/// A table row's identity: (scene, method, protocol, variant row).
pub type Key = (String, Method, Protocol, String);

/// What the figures need besides the rows.
pub struct Collected {
    pub rows: Vec<Row>,
    /// (scene, method, protocol, variant row) -> the audit nodes pooled there.
    pub nodes: BTreeMap<Key, Vec<NodeIndex>>,
    pub missing: Vec<String>,
    /// The reconstructions the study's RRT*-on-recon rows planned on, by node name.
    pub recons: BTreeMap<String, stages::artifacts::ReconJson>,
}

fn split(m: &MeanStd) -> (Option<f64>, Option<f64>) {
    (m.mean, m.std)
}

/// The stages that write `plans.json`: a row's planner is the nearest of them upstream.
const PLANNER_STAGES: &[&str] = &["plan_npf", "plan_arm", "plan_rrt", "plan_rrt_arm"];

/// The study's finished nodes, resolved once for the tables and the figures.
fn open_results<'a>(ctx: &'a Ctx, store: &'a Store, study: &str) -> Result<Results<'a>> {
    let lock = flow::lock::LockFile::read(&ctx.lock_path)?;
    Results::open(&ctx.plan, store, &lock, study)
}

/// What [`collect`] pools per row key while it walks the study's audits.
#[derive(Default)]
struct Pools {
    /// The keys in the order of their first audit.
    order: Vec<Key>,
    nodes: BTreeMap<Key, Vec<NodeIndex>>,
    trials: BTreeMap<Key, Vec<TrialAudit>>,
    plan_ms: BTreeMap<Key, Vec<f64>>,
    grad_q: BTreeMap<Key, (Option<f64>, Option<f64>)>,
    on_d: BTreeMap<Key, Vec<(TrialFidelity, Option<Band>)>>,
    recons: BTreeMap<String, stages::artifacts::ReconJson>,
    missing: Vec<String>,
}

pub fn collect(ctx: &Ctx, res: &Results, study: &str) -> Result<Collected> {
    let mut pools = Pools::default();
    let mut seen: HashSet<(Key, NodeIndex)> = HashSet::new();
    let fidelity = fidelity_by_plan(ctx, res)?;
    for t in res.targets() {
        if ctx.plan.node(t.node).stage != "audit" {
            continue;
        }
        let Some(f) = res.get(t.node)? else {
            pools.missing.push(ctx.plan.node(t.node).name.clone());
            continue;
        };
        let audit: AuditJson = stages::artifacts::read_audit(&f.files)?;
        let key = (
            t.scene.clone().unwrap_or_default(),
            audit.method,
            audit.protocol,
            t.row.clone().unwrap_or_default(),
        );
        if !seen.insert((key.clone(), t.node)) {
            continue;
        }
        pools.add_audit(ctx, res, &fidelity, t.node, &key, &audit)?;
    }
    let rows = pools
        .order
        .iter()
        .map(|key| pools.row(study, key))
        .collect();
    Ok(Collected {
        rows,
        nodes: pools.nodes,
        missing: pools.missing,
        recons: pools.recons,
    })
}

impl Pools {
    /// Pools audit node `node` (of row `key`) with what lies upstream of it: its
    /// reconstruction, its planner's fidelity figures and planning times, its training's
    /// gradient alignment.
    fn add_audit(
        &mut self,
        ctx: &Ctx,
        res: &Results,
        fidelity: &HashMap<NodeIndex, stages::artifacts::FidelityJson>,
        node: NodeIndex,
        key: &Key,
        audit: &AuditJson,
    ) -> Result<()> {
        if !self.nodes.contains_key(key) {
            self.order.push(key.clone());
        }
        self.nodes.entry(key.clone()).or_default().push(node);
        self.trials
            .entry(key.clone())
            .or_default()
            .extend(audit.trials.iter().cloned());
        // Each reconstruction once, however many audits (seeds, protocols) sit below it.
        if let Some(r) = res
            .upstream(node, &["recon"])
            .filter(|r| !self.recons.contains_key(&ctx.plan.node(*r).name))
        {
            if let Some(rf) = res.get(r)? {
                let fig = stages::artifacts::read_recon(&rf.files)?;
                self.recons.insert(ctx.plan.node(r).name.clone(), fig);
            }
        }
        let Some(p) = res.upstream(node, PLANNER_STAGES) else {
            return Ok(());
        };
        // The planned paths' figures, so only on the rows that audit those paths.
        if let Some(f) = fidelity
            .get(&p)
            .filter(|_| audit.protocol == Protocol::Planning)
        {
            let band: HashMap<usize, Option<Band>> =
                audit.trials.iter().map(|t| (t.start_id, t.band)).collect();
            self.on_d.entry(key.clone()).or_default().extend(
                f.trials
                    .iter()
                    .map(|ft| (ft.clone(), band.get(&ft.start_id).copied().flatten())),
            );
        }
        if let Some(pf) = res.get(p)? {
            if let Some(v) = pf.record.metrics.get("plan_ms").and_then(|v| v.as_array()) {
                self.plan_ms
                    .entry(key.clone())
                    .or_default()
                    .extend(v.iter().filter_map(|x| x.as_f64()));
            }
        }
        if matches!(ctx.plan.node(p).stage.as_str(), "plan_npf" | "plan_arm") {
            if let Some(tf) = res.get_opt(res.upstream(p, &["train"]))? {
                let tr = stages::artifacts::read_train_report(&tf.files)?;
                self.grad_q.insert(
                    key.clone(),
                    (
                        Some(stages::artifacts::as_written(tr.grad_alignment)),
                        Some(stages::artifacts::as_written(tr.grad_alignment_position)),
                    ),
                );
            }
        }
        Ok(())
    }

    /// The table row of `key`: its pooled trials aggregated.
    fn row(&self, study: &str, key: &Key) -> Row {
        let tr = &self.trials[key];
        let a = aggregate(tr);
        let blocked: Vec<&TrialAudit> = tr.iter().filter(|t| t.blocked).collect();
        let (clearance_m, clearance_m_std) = split(&a.clearance_m);
        let (link_coll, link_coll_std) = split(&a.link_coll);
        let (gripper_coll, _) = split(&a.gripper_coll);
        let (exec_s, exec_s_std) = split(&a.exec_s);
        let (traj_m, traj_m_std) = split(&a.traj_m);
        let (oe_deg, oe_deg_std) = split(&a.oe_deg);
        let secs: Vec<f64> = self
            .plan_ms
            .get(key)
            .map(|v| v.iter().map(|m| m / 1e3).collect())
            .unwrap_or_default();
        let (plan_s, plan_s_std) = split(&stages::artifacts::audit::mean_std(&secs));
        let share = |n: usize, of: usize| n as f64 / of.max(1) as f64;
        Row {
            study: study.to_string(),
            scene: key.0.clone(),
            method: key.1,
            protocol: key.2,
            variant: key.3.clone(),
            n: a.n,
            sr: a.sr,
            sr_cf: a.sr_cf,
            sr_position: share(
                tr.iter()
                    .filter(|t| t.final_distance_m.is_some_and(|d| d < geom::audit::REACH_M))
                    .count(),
                tr.len(),
            ),
            n_exec: a.n_exec,
            cf_gt: a.cf_gt,
            cf_gt_blocked: (!blocked.is_empty()).then(|| {
                share(
                    blocked.iter().filter(|t| t.cf_gt == Some(true)).count(),
                    blocked.len(),
                )
            }),
            clearance_m,
            clearance_m_std,
            clearance_min_m: tr
                .iter()
                .filter_map(|t| t.clearance_m)
                .min_by(f64::total_cmp),
            band_collide: a.band_collide,
            band_graze: a.band_graze,
            band_clear: a.band_clear,
            link_coll,
            link_coll_std,
            gripper_coll,
            stall: a.stall,
            sr_alone: a.sr_alone,
            stall_first: a.stall_first,
            rescued: a.rescued,
            plan_s,
            plan_s_std,
            exec_s,
            exec_s_std,
            traj_m,
            traj_m_std,
            oe_deg,
            oe_deg_std,
            oe_axes_deg: a.oe_axes_deg,
            grad_q: self.grad_q.get(key).and_then(|g| g.0),
            grad_q_position: self.grad_q.get(key).and_then(|g| g.1),
            nodes: self.nodes[key].len(),
            refusals: a.refusals.clone(),
            on_d: self.on_d.get(key).map(|v| on_d_figures(v)),
        }
    }
}

/// The fidelity steps among the study's targets, by the plan node they measured.
fn fidelity_by_plan(
    ctx: &Ctx,
    res: &Results,
) -> Result<HashMap<NodeIndex, stages::artifacts::fidelity::FidelityJson>> {
    let mut out = HashMap::new();
    for t in res.targets() {
        if ctx.plan.node(t.node).stage != "fidelity" {
            continue;
        }
        let (Some(p), Some(f)) = (res.upstream(t.node, PLANNER_STAGES), res.get(t.node)?) else {
            continue;
        };
        out.insert(p, stages::artifacts::read_fidelity(&f.files)?);
    }
    Ok(out)
}

fn on_d_figures(v: &[(TrialFidelity, Option<Band>)]) -> OnD {
    let trials: Vec<TrialFidelity> = v.iter().map(|(t, _)| t.clone()).collect();
    let collide: Vec<&TrialFidelity> = v
        .iter()
        .filter(|(_, b)| *b == Some(Band::Collide))
        .map(|(t, _)| t)
        .collect();
    OnD {
        aggregate: stages::artifacts::fidelity::aggregate(&trials),
        collide_entered: (!collide.is_empty()).then(|| {
            collide.iter().filter(|t| t.blocked_share > 0.0).count() as f64 / collide.len() as f64
        }),
    }
}

fn on_d_table(rows: &[&Row]) -> String {
    let mut s = format!("| Scene | Method | Variant | N | Enter D's blocked voxels (%) | Share of a path in them (%) | Climb D > {:.0} cm (%) | Mean climb (cm) | Collide-band paths that entered (%) |\n|---|---|---|---|---|---|---|---|---|\n", stages::artifacts::fidelity::CLIMB_M * 100.0);
    for r in rows {
        let Some(o) = &r.on_d else { continue };
        let a = &o.aggregate;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {:.1} | {} | {:.1} | {} |",
            r.scene,
            r.method.title(),
            r.variant,
            a.n,
            pct(a.entered),
            a.blocked_share * 100.0,
            pct(a.climbing),
            a.ascent_m * 100.0,
            o.collide_entered.map_or("–".to_string(), pct),
        );
    }
    s
}

const CSV_HEADER: &str = "study,scene,method,protocol,variant,n,sr,sr_cf,sr_position,n_exec,cf_gt,cf_gt_blocked,clearance_m,clearance_m_std,band_collide,band_graze,band_clear,link_coll,link_coll_std,stall,plan_s,plan_s_std,exec_s,exec_s_std,traj_m,traj_m_std,oe_deg,oe_deg_std,grad_q,grad_q_position,nodes,clearance_min_m,sr_alone,stall_first,rescued,gripper_coll";

fn csv(rows: &[Row]) -> String {
    let o = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{},\"{}\",{},{:.6},{:.6},{:.6},{},{:.6},{},{},{},{:.6},{:.6},{:.6},{},{},{:.6},{},{},{},{},{},{},{},{},{},{},{},{},{:.6},{:.6},{:.6},{}",
            r.study, r.scene, r.method, r.protocol, r.variant, r.n, r.sr, r.sr_cf, r.sr_position, r.n_exec, r.cf_gt,
            o(r.cf_gt_blocked), o(r.clearance_m), o(r.clearance_m_std), r.band_collide,
            r.band_graze, r.band_clear, o(r.link_coll), o(r.link_coll_std), r.stall, o(r.plan_s),
            o(r.plan_s_std), o(r.exec_s), o(r.exec_s_std), o(r.traj_m), o(r.traj_m_std),
            o(r.oe_deg), o(r.oe_deg_std), o(r.grad_q), o(r.grad_q_position), r.nodes,
            o(r.clearance_min_m), r.sr_alone, r.stall_first, r.rescued, o(r.gripper_coll)
        );
    }
    s
}

/// A share of states in percent to one decimal, "–" where there is none.
fn share(x: Option<f64>) -> String {
    x.map_or_else(|| "–".into(), |v| format!("{:.1}", v * 100.0))
}

fn pct(x: f64) -> String {
    format!("{:.0}", x * 100.0)
}
fn pm(m: Option<f64>, s: Option<f64>, digits: usize) -> String {
    match (m, s) {
        (Some(m), Some(s)) => format!("{m:.digits$}±{s:.digits$}"),
        (Some(m), None) => format!("{m:.digits$}"),
        _ => "–".into(),
    }
}
/// "ours (paper)" when the paper has the number.
pub(crate) fn cell(ours: String, paper: Option<String>) -> String {
    match paper {
        Some(p) => format!("{ours} ({p})"),
        None => ours,
    }
}

fn executed_table(rows: &[&Row]) -> String {
    let mut s = String::from("| Scene | Method | Variant | **SR_CF (%)** | SR alone (%) | SR (%) | N_exec | CF_GT (%) | Plan. T. (s) | Exec. T. (s) | Traj. (m) | Link coll. (%) | Gripper coll. (%) | OE (°) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let p = |m: &str| paper::executed(&r.scene, r.method, m);
        let link = pm(
            r.link_coll.map(|x| x * 100.0),
            r.link_coll_std.map(|x| x * 100.0),
            1,
        );
        let _ = writeln!(
            s,
            "| {} | {} | {} | **{}** | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.scene,
            r.method.title(),
            r.variant,
            pct(r.sr_cf),
            pct(r.sr_alone),
            cell(pct(r.sr), p("SR")),
            cell(
                format!("{}/{}", r.n_exec, r.n),
                p("ExecN").map(|e| format!("{e}/{}", p("N").unwrap_or_else(|| "?".into())))
            ),
            cell(pct(r.cf_gt), p("CFGT")),
            cell(pm(r.plan_s, r.plan_s_std, 3), p("Plan")),
            cell(pm(r.exec_s, r.exec_s_std, 1), p("Exec")),
            cell(pm(r.traj_m, r.traj_m_std, 2), p("Traj")),
            cell(link, p("Link")),
            share(r.gripper_coll),
            cell(pm(r.oe_deg, r.oe_deg_std, 1), p("OE")),
        );
    }
    s
}

fn planning_table(rows: &[&Row]) -> String {
    let mut s = String::from("| Scene | Method | Variant | N | **SR_CF (%)** | SR alone (%) | SR (%) | CF_GT (%) | Gripper coll. (%) | Stall (%) | Stall before escapes (%) | Rescued (%) | Traj. (m) | Clear._GT (m) | Plan. T. (ms) | Collide / graze / clear | OE x / y / z (°) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let p = |m: &str| paper::planning(&r.scene, r.method, m);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | **{}** | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} / {} / {} | {} |",
            r.scene,
            r.method.title(),
            r.variant,
            cell(r.n.to_string(), p("N")),
            pct(r.sr_cf),
            pct(r.sr_alone),
            cell(pct(r.sr), p("SR")),
            cell(pct(r.cf_gt), p("CFGT")),
            share(r.gripper_coll),
            cell(pct(r.stall), p("Stall")),
            pct(r.stall_first),
            pct(r.rescued),
            cell(pm(r.traj_m, r.traj_m_std, 2), p("Traj")),
            cell(pm(r.clearance_m, r.clearance_m_std, 3), p("ClearGT")),
            cell(
                pm(r.plan_s.map(|x| x * 1e3), r.plan_s_std.map(|x| x * 1e3), 1),
                p("PlanMs")
            ),
            pct(r.band_collide),
            pct(r.band_graze),
            pct(r.band_clear),
            r.oe_axes_deg
                .map(|a| format!("{:.1} / {:.1} / {:.1}", a[0], a[1], a[2]))
                .unwrap_or_else(|| "–".into()),
        );
    }
    s
}

fn navfn_table(rows: &[&Row]) -> String {
    let mut s = String::from("Counts out of N planning-only trials of the nav field (paper's counts out of 10 in brackets). Reach + CF: reached and collision-free against ground truth (`sr_cf`).\n\n| Variant | **Reach + CF** | Reach | Collide | Graze | Clear | Stall |\n|---|---|---|---|---|---|---|\n");
    for r in rows {
        let n = r.n as f64;
        let c = |x: f64| format!("{:.0}", x * n);
        // Bands are fractions of the trials with a path.
        let ce = |x: f64| format!("{:.0}", x * r.n_exec as f64);
        let p = paper::navfn_ablation(&r.variant);
        let pi = |i: usize| p.map(|v| v[i].to_string());
        let _ = writeln!(
            s,
            "| {} | **{}/{}** | {} | {} | {} | {} | {} |",
            r.variant,
            c(r.sr_cf),
            r.n,
            cell(
                format!("{}/{}", c(r.sr), r.n),
                p.map(|v| format!("{}/10", v[0]))
            ),
            cell(ce(r.band_collide), pi(1)),
            cell(ce(r.band_graze), pi(2)),
            cell(ce(r.band_clear), pi(3)),
            c(r.stall),
        );
    }
    s
}

fn loss_table(rows: &[&Row]) -> String {
    let mut s = String::from("SR here is success by position (within 3 cm of x*): the field is position-only, so it does not plan orientation, and its plans and audits judge reach by position alone (`reach: position` in their JSON). SR_CF: reached by position and collision-free against ground truth.\n\n| Variant | SR (%) | **SR_CF (%)** | CF_GT (%) | CF_GT blk (%) | Grad. q. | Stall (%) |\n|---|---|---|---|---|---|---|\n");
    for r in rows {
        let p = |m: &str| paper::loss_ablation(&r.variant, m);
        let _ = writeln!(
            s,
            "| {} | {} | **{}** | {} | {} | {} | {} |",
            r.variant,
            cell(pct(r.sr_position), p("SR")),
            pct(r.sr_cf),
            cell(pct(r.cf_gt), p("CFGT")),
            cell(
                r.cf_gt_blocked.map(pct).unwrap_or_else(|| "–".into()),
                p("BlkCFGT")
            ),
            cell(
                r.grad_q_position
                    .map(|g| format!("{g:.3}"))
                    .unwrap_or_else(|| "–".into()),
                p("GQ")
            ),
            cell(pct(r.stall), p("Stall")),
        );
    }
    s
}

fn provenance(dir: &Path, lock: &Path) -> String {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .current_dir(if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            })
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit =
        git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown (not a git checkout)".into());
    // The reports' own previous output does not count as a change to the code.
    let dirty = git(&[
        "status",
        "--porcelain",
        "--untracked-files=no",
        "--",
        ".",
        ":!reports",
    ])
    .map(|s| !s.is_empty())
    .unwrap_or(false);
    let lock_hash = std::fs::read(lock)
        .map(|b| blake3::hash(&b).to_hex()[..16].to_string())
        .unwrap_or_else(|_| "none".into());
    format!(
        "Produced by commit `{commit}`{} with `{}` (blake3 {lock_hash}), by `{}`.",
        if dirty {
            " (with uncommitted changes)"
        } else {
            ""
        },
        lock.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        flow::exec::tool_version(),
    )
}

/// What the tables' columns mean, printed in every report.
const METRICS: &str = "**Metrics.** N: trials (starts × seeds). **SR_CF** (our headline): reached (within 3 cm of x* and 15° of q*) *and* collision-free against ground truth: the TCP path outside every obstacle and the table, the gripper's capsule (flange to TCP) touching neither at any state, and, where there are joint states (executed, or a whole-arm plan), no link (capsules fitted to the UR10's URDF collision meshes) touching either. The paper's SR_CF checks the TCP alone: ours is stricter. SR: the paper's success, reached, collisions aside. N_exec: trials with a trajectory (the others were refused by the executor or had no path: failures, listed under *Refused*). CF_GT: of the N_exec trajectories, the share whose TCP path stays outside every obstacle and the table. Bands (of N_exec): the TCP path's smallest distance to an obstacle, collide < 4.5 cm ≤ graze < 7 cm ≤ clear. Stall: the planner stopped short of the goal (a trial that reached is never a stall). **SR alone**: SR_CF without the planner's rescues — a trial counts only if no escape from a stall, no retried start branch and no fallback planner made its trajectory (the turn gate and the clearance guard, which shape every step, are settings of the row, not rescues of a trial: rows without them are named). Stall before escapes: the first descent stalled short of the goal (by the audit's 3 cm and 15°), whatever an escape did next. Rescued: the share of trials a rescue made (each plan's record in `plans.json`: the escapes it took, where and over what rise of φ; the whole arm's start branch and fallback). OE: final orientation error (mean ± std over successes); OE x / y / z: mean absolute rotation-vector component of the final error about each tool axis, over all trials with a trajectory (y is the finger axis). Link coll.: share of joint states with a link touching an obstacle or the table; Gripper coll.: share of states (joint states, or a gripper-only plan's poses) with the gripper touching one (both means over successful trials).";

/// Writes README.md, results.csv, results.jsonl and the figures into `out`.
pub fn write_report(ctx: &Ctx, store: &Store, study: &str, out: &Path) -> Result<Collected> {
    let res = open_results(ctx, store, study)?;
    let c = collect(ctx, &res, study)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut rows: Vec<&Row> = c.rows.iter().collect();
    rows.sort_by_key(|r| (r.scene.clone(), r.method));
    let mut md = report_header(ctx, study, &rows, &c);
    md.push_str(&report_tables(study, &rows, &c));
    let figs = figures::draw_all(&res, study, &c, out)?;
    if !figs.is_empty() {
        md.push_str("## Figures\n\n");
        for f in &figs {
            let _ = writeln!(
                md,
                "### {}\n\n![{}]({}) ([SVG]({}))\n\n{}\n",
                f.title,
                f.title,
                f.file,
                f.svg(),
                f.caption
            );
        }
    }
    std::fs::write(out.join("README.md"), md)?;
    std::fs::write(out.join("results.csv"), csv(&c.rows))?;
    let mut jl = String::new();
    for r in &c.rows {
        jl.push_str(&serde_json::to_string(r)?);
        jl.push('\n');
    }
    std::fs::write(out.join("results.jsonl"), jl)?;
    Ok(c)
}

/// The report's title, the study's description, provenance and metrics, and what is absent
/// from its tables (nodes not computed, trials refused).
fn report_header(ctx: &Ctx, study: &str, rows: &[&Row], c: &Collected) -> String {
    let desc = ctx
        .spec
        .decl
        .studies
        .get(study)
        .map(|s| s.description.clone())
        .unwrap_or_default();
    let mut md = format!(
        "# Report: `{study}`\n\n{desc}\n\n{}\n\nNumbers are ours; the paper's reported value, where it has one, follows in brackets. Rates are percentages; means ± std are over successful trials (planning time: over all queries). Regenerate with `npf report {study}` (after `npf run {study}`). Tables as data: [results.csv](results.csv), [results.jsonl](results.jsonl).\n\n{METRICS}\n\n",
        provenance(&ctx.spec.dir(), &ctx.lock_path)
    );
    let refused: Vec<String> = rows
        .iter()
        .flat_map(|r| {
            r.refusals.iter().map(move |why| {
                format!(
                    "- {} · {} · {} {}: {why}",
                    r.scene,
                    r.method.title(),
                    r.protocol,
                    r.variant
                )
            })
        })
        .collect();
    if !c.missing.is_empty() {
        let _ = writeln!(
            md,
            "**Not computed (failed or not run), so absent from the tables:** {}\n",
            c.missing.join(", ")
        );
    }
    if !refused.is_empty() {
        let _ = writeln!(
            md,
            "**Refused** (no trajectory; counted as failures in N): \n{}\n",
            refused.join("\n")
        );
    }
    md
}

/// The study's tables: its ablation table where it is one, the executed and planning-only
/// comparisons, the paths on D and the reconstructions.
fn report_tables(study: &str, rows: &[&Row], c: &Collected) -> String {
    let mut md = String::new();
    let of =
        |p: Protocol| -> Vec<&Row> { rows.iter().copied().filter(|r| r.protocol == p).collect() };
    let (exec, plan) = (of(Protocol::Executed), of(Protocol::Planning));
    if study == "navfn_ablation" {
        md.push_str("## Navigation-function ablation (paper Table: navfn ablation)\n\n");
        md.push_str(&navfn_table(&plan));
        md.push('\n');
    } else if study == "loss_ablation" {
        md.push_str("## Loss-term ablation (paper Table: loss ablation)\n\nThe position-only field (`train.model.position_only`), as in the paper; each variant retrained; planning-only audit on the study's starts (book: 10 obstacle-blocked + 4 unblocked; the paper used 20 + 20). Stall: the planner stopped more than 3 cm short of x*.\n\n");
        md.push_str(&loss_table(&plan));
        md.push('\n');
    }
    if !exec.is_empty() {
        md.push_str("## Executed protocol (paper Table: executed comparison)\n\nKinematic UR10 execution (our stand-in for Gazebo/MoveIt), audited against ground truth.\n\n");
        md.push_str(&executed_table(&exec));
        md.push('\n');
    }
    if !plan.is_empty() {
        md.push_str("## Planning-only protocol (paper Table: planning-only comparison)\n\nPlans audited directly (no executor); RRT* rows pool every seed of the row.\n\n");
        md.push_str(&planning_table(&plan));
        md.push('\n');
    }
    let on_d: Vec<&Row> = plan.iter().copied().filter(|r| r.on_d.is_some()).collect();
    if !on_d.is_empty() {
        md.push_str("## The paths on the navigation function\n\nEach planned path against D itself, the training geometry (not the ground truth): a descent that followed D exactly would enter none of D's blocked voxels (the inflated hull, the floor) and never climb D. Sampled every half voxel; a climb is counted on the free stretches only. The last column splits the audit's collide band: a collision on a path that entered the blocked voxels is the distilled field's (its fit left D); one on a path that stayed in D's free set is the hull's (it missed part of the obstacle).\n\n");
        md.push_str(&on_d_table(&on_d));
        md.push('\n');
    }
    if !c.recons.is_empty() {
        md.push_str("## Reconstructions (the geometry RRT* on recon plans on)\n\nAgainst ground-truth surface samples (20,000 per m²): Chamfer (mean of both directed mean distances) and the share of the true obstacle surface within 2 cm of a reconstructed sample. Our mark: Chamfer ≤ 2 cm and ≥ 80 %.\n\n| Node | Samples | Chamfer (m) | True surface within 2 cm (%) | Meets the mark |\n|---|---|---|---|---|\n");
        for (name, f) in &c.recons {
            let _ = writeln!(
                md,
                "| `{name}` | {} | {:.4} | {:.1} | {} |",
                f.samples,
                f.chamfer_m,
                f.true_surface_within_2cm * 100.0,
                if f.meets_2cm_80pct { "yes" } else { "**no**" }
            );
        }
        md.push('\n');
    }
    md
}

/// One stderr line when audits of the study are missing from its report (failed or not run).
fn warn_missing(study: &str, c: &Collected) {
    if !c.missing.is_empty() {
        eprintln!(
            "warning: the report of `{study}` lacks {} audit(s) (failed or not run): {}",
            c.missing.len(),
            c.missing.join(", ")
        );
    }
}
