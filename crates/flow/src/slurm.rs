//! The Slurm executor: every node that is not cached becomes one `sbatch` job running
//! `WORKER exec-node NAME --pipeline P --store S`, with `--dependency=afterok:` on the jobs of
//! its inputs. The worker ([`exec_node`]) rebuilds the plan, checks that the node's inputs are in
//! the store and runs the node through the local executor, so publishing is the same atomic
//! rename as a local run: a killed job leaves nothing half-written.
//!
//! Why a name and not a key: a node's key hashes its inputs' *outputs* (early cut-off), so
//! downstream keys are unknown until the inputs exist; the worker computes the key itself.
//!
//! Failure: jobs are submitted with `--kill-on-invalid-dep=yes` (works on clusters without
//! `kill_invalid_depend`), and the waiting submitter also `scancel`s every descendant of a
//! failed job itself, so nothing stays PENDING on DependencyNeverSatisfied. Completion is read
//! from `squeue -t all` (no accounting needed); a job squeue has forgotten is judged by the store.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use petgraph::graph::NodeIndex;

use crate::exec::{execute, NodeResult, RunOptions, RunReport, Status};
use crate::inspect::{resolve, NodeState, State};
use crate::lock::LockFile;
use crate::plan::{NodeKind, Plan};
use crate::stage::RunProgress;
use crate::store::Store;

#[derive(Clone)]
pub struct SlurmOptions {
    /// The worker command before `exec-node ...` (default: this executable).
    pub worker: Vec<String>,
    /// Absolute paths: the job's working directory, the pipeline and the store.
    pub workdir: PathBuf,
    pub pipeline: PathBuf,
    pub store: PathBuf,
    pub wait: bool,
    pub dry_run: bool,
    pub poll: Duration,
    /// Where progress goes (none: a line on stderr whenever the counts change).
    pub progress: Option<Arc<dyn RunProgress>>,
    /// Job names are `PREFIX:NODE` (the calling tool's name).
    pub job_prefix: String,
}

/// One submitted node.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Submitted {
    pub node: String,
    pub job: String,
    #[serde(skip)]
    pub ix: NodeIndex,
}

fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// `PREFIX:NODE` as a Slurm job name: Slurm allows any printable characters but spaces, and a
/// line break would end the `#SBATCH` line.
fn job_name(prefix: &str, node: &str) -> String {
    let printable: String = node
        .chars()
        .map(|c| {
            if c.is_whitespace() || c.is_control() {
                '_'
            } else {
                c
            }
        })
        .collect();
    format!("{prefix}:{printable}")
}

/// The batch script of one node; `deps` are job ids (or placeholders in a dry run).
pub fn batch_script(plan: &Plan, ix: NodeIndex, deps: &[String], o: &SlurmOptions) -> String {
    let node = plan.node(ix);
    let r = &node.resources;
    let mut s = String::from("#!/bin/bash\n");
    let mut opt = |k: &str| s.push_str(&format!("#SBATCH {k}\n"));
    opt(&format!(
        "--job-name={}",
        job_name(&o.job_prefix, &node.name)
    ));
    opt(&format!("--chdir={}", o.workdir.display()));
    opt(&format!(
        "--output={}",
        o.store.join("logs/slurm/%j.out").display()
    ));
    opt("--kill-on-invalid-dep=yes");
    if !deps.is_empty() {
        opt(&format!("--dependency=afterok:{}", deps.join(":")));
    }
    if let Some(c) = r.cpus {
        opt(&format!("--cpus-per-task={c}"));
    }
    if let Some(m) = &r.mem {
        opt(&format!("--mem={m}"));
    }
    if let Some(t) = &r.time {
        opt(&format!("--time={t}"));
    }
    if let Some(p) = &r.partition {
        opt(&format!("--partition={p}"));
    }
    for e in &r.extra {
        opt(e);
    }
    if let Some(c) = r.cpus {
        s.push_str(&format!("export RAYON_NUM_THREADS={c}\n"));
    }
    let mut cmd: Vec<String> = o.worker.iter().map(|w| quote(w)).collect();
    cmd.extend([
        "exec-node".into(),
        quote(&node.name),
        "--pipeline".into(),
        quote(&o.pipeline.to_string_lossy()),
        "--store".into(),
        quote(&o.store.to_string_lossy()),
    ]);
    s.push_str(&format!("exec {}\n", cmd.join(" ")));
    s
}

fn sbatch(script: &str) -> Result<String> {
    let mut child = Command::new("sbatch")
        .arg("--parsable")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("running sbatch (is Slurm installed and on PATH?)")?;
    child
        .stdin
        .take()
        .expect("piped")
        .write_all(script.as_bytes())?;
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!(
            "sbatch failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let id = String::from_utf8_lossy(&out.stdout)
        .trim()
        .split(';')
        .next()
        .unwrap_or("")
        .to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!("sbatch printed no job id: {id:?}");
    }
    Ok(id)
}

fn scancel(ids: &[String]) {
    if !ids.is_empty() {
        let _ = Command::new("scancel")
            .args(ids)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }
}

/// Job id -> (state, reason) for the jobs squeue still knows.
fn squeue(ids: &[String]) -> Result<HashMap<String, (String, String)>> {
    let out = Command::new("squeue")
        .args(["-h", "-t", "all", "-o", "%i|%T|%r", "-j", &ids.join(",")])
        .output()
        .context("running squeue")?;
    if !out.status.success() {
        bail!(
            "squeue failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let mut f = l.split('|');
            Some((
                f.next()?.trim().to_string(),
                (
                    f.next()?.trim().to_string(),
                    f.next().unwrap_or("").trim().to_string(),
                ),
            ))
        })
        .collect())
}

const FAILED_STATES: [&str; 7] = [
    "FAILED",
    "TIMEOUT",
    "NODE_FAIL",
    "OUT_OF_MEMORY",
    "BOOT_FAIL",
    "DEADLINE",
    "PREEMPTED",
];

/// Submits the uncached nodes of `nodes` (closed under inputs, topologically sorted) and, when
/// `o.wait`, follows them to the end. Returns the run's report and the submitted jobs.
pub fn run(
    plan: &Plan,
    nodes: &[NodeIndex],
    store: &Store,
    lock: &LockFile,
    o: &SlurmOptions,
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<(RunReport, Vec<Submitted>)> {
    let mut report = RunReport::default();
    let (jobs, submitted) = submit(plan, nodes, store, lock, o, &mut report)?;
    if o.dry_run || !o.wait || submitted.is_empty() {
        return Ok((report, submitted));
    }
    let follow = Follow {
        plan,
        store,
        lock,
        jobs: &jobs,
        submitted: &submitted,
    };
    let final_state = follow.until_done(o, cancel, &mut report)?;
    let after = resolve(plan, nodes, store, lock);
    for s in &submitted {
        report.results.push(job_result(
            s,
            &after[&s.ix],
            final_state.get(&s.ix),
            store,
            o,
        ));
    }
    Ok((report, submitted))
}

/// Ingests the uncached sources here, reports cached nodes, and submits one job per remaining
/// node with `afterok` dependencies on its inputs' jobs (or prints the scripts, with `dry_run`).
fn submit(
    plan: &Plan,
    nodes: &[NodeIndex],
    store: &Store,
    lock: &LockFile,
    o: &SlurmOptions,
    report: &mut RunReport,
) -> Result<(BTreeMap<NodeIndex, String>, Vec<Submitted>)> {
    let states = resolve(plan, nodes, store, lock);
    let mut jobs: BTreeMap<NodeIndex, String> = BTreeMap::new();
    let mut submitted = Vec::new();
    if !o.dry_run {
        std::fs::create_dir_all(o.store.join("logs/slurm"))?;
    }
    for &ix in nodes {
        let node = plan.node(ix);
        let st = &states[&ix];
        let source = matches!(node.kind, NodeKind::Source { .. });
        if source && st.state != State::Cached && !o.dry_run {
            // Sources are hashed where the project is: ingest them here, before any job.
            let r = execute(plan, &[ix], store, &RunOptions::default());
            report.results.extend(r.results);
            continue;
        }
        if st.state == State::Cached || source {
            report.results.push(NodeResult {
                ix,
                name: node.name.clone(),
                status: Status::Cached,
                key: st.key.clone(),
                outputs: st.outputs.clone(),
                error: None,
                log: None,
                started_ms: 0.0,
                elapsed_ms: 0.0,
            });
            continue;
        }
        let deps: Vec<String> = node
            .inputs
            .iter()
            .filter_map(|(_, up)| jobs.get(up).cloned())
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        if o.dry_run {
            println!("# ---- {}\n{}", node.name, batch_script(plan, ix, &deps, o));
            jobs.insert(ix, format!("<job of {}>", node.name));
            continue;
        }
        let id = sbatch(&batch_script(plan, ix, &deps, o))
            .with_context(|| format!("submitting `{}`", node.name))?;
        jobs.insert(ix, id.clone());
        submitted.push(Submitted {
            node: node.name.clone(),
            job: id,
            ix,
        });
    }
    Ok((jobs, submitted))
}

/// What following the submitted jobs needs.
struct Follow<'a> {
    plan: &'a Plan,
    store: &'a Store,
    lock: &'a LockFile,
    jobs: &'a BTreeMap<NodeIndex, String>,
    submitted: &'a [Submitted],
}

/// A finished job's status and why.
type Verdict = (Status, String);

impl Follow<'_> {
    /// Polls squeue until every job has a verdict (or the run is cancelled: then the open jobs
    /// are cancelled and have none). A failed job's descendants are cancelled at once.
    fn until_done(
        &self,
        o: &SlurmOptions,
        cancel: &std::sync::atomic::AtomicBool,
        report: &mut RunReport,
    ) -> Result<HashMap<NodeIndex, Verdict>> {
        let by_job: HashMap<&str, NodeIndex> = self
            .submitted
            .iter()
            .map(|s| (s.job.as_str(), s.ix))
            .collect();
        let mut final_state: HashMap<NodeIndex, Verdict> = HashMap::new();
        let mut doomed: HashSet<NodeIndex> = HashSet::new();
        let total = self.submitted.len();
        let bar = o
            .progress
            .as_ref()
            .map(|p| p.overall("slurm jobs", total as u64));
        let mut last_line = String::new();
        let started = Instant::now();
        loop {
            let open: Vec<String> = self
                .submitted
                .iter()
                .filter(|s| !final_state.contains_key(&s.ix))
                .map(|s| s.job.clone())
                .collect();
            if cancel.load(Ordering::SeqCst) {
                scancel(&open);
                report.cancelled = true;
                break;
            }
            if open.is_empty() {
                break;
            }
            let q = squeue(&open)?;
            let mut running = 0;
            for id in &open {
                let ix = by_job[id.as_str()];
                let Some((status, why)) = self.verdict(id, ix, q.get(id), &doomed, &mut running)
                else {
                    continue;
                };
                if status == Status::Failed {
                    self.cancel_descendants(ix, &mut doomed);
                }
                final_state.insert(ix, (status, why));
            }
            let failed = final_state
                .values()
                .filter(|(s, _)| *s == Status::Failed)
                .count();
            let done = final_state.len();
            let line = format!("{done} of {total} jobs done, {running} running, {failed} failed");
            if let Some(b) = &bar {
                b.set(done as u64, total as u64, &line);
            } else if line != last_line {
                eprintln!("slurm: {line} ({:.0} s)", started.elapsed().as_secs_f64());
                last_line = line;
            }
            if done < total {
                std::thread::sleep(o.poll);
            }
        }
        if let Some(b) = bar {
            b.finish();
        }
        Ok(final_state)
    }

    /// The verdict on job `id` from its squeue line, if it has ended; counts it in `running`
    /// when it runs.
    fn verdict(
        &self,
        id: &str,
        ix: NodeIndex,
        line: Option<&(String, String)>,
        doomed: &HashSet<NodeIndex>,
        running: &mut usize,
    ) -> Option<Verdict> {
        match line {
            Some((st, _)) if st == "COMPLETED" => Some((Status::Ran, String::new())),
            Some((st, reason)) if FAILED_STATES.contains(&st.as_str()) => {
                Some((Status::Failed, format!("job {id} ended {st} ({reason})")))
            }
            Some((st, reason)) if st == "CANCELLED" => Some(if doomed.contains(&ix) {
                (Status::Skipped, "an input failed".to_string())
            } else {
                (Status::Failed, format!("job {id} was cancelled ({reason})"))
            }),
            Some((st, reason)) if st == "PENDING" && reason == "DependencyNeverSatisfied" => {
                scancel(&[id.to_string()]);
                Some((Status::Skipped, "an input failed".to_string()))
            }
            Some((st, _)) => {
                *running += usize::from(st == "RUNNING");
                None
            }
            // squeue forgot it (MinJobAge): the store says whether it finished.
            None => {
                // Resolved with its upstream: a key needs its inputs' outputs.
                let done = resolve(self.plan, &self.plan.closure(&[ix]), self.store, self.lock)
                    .get(&ix)
                    .is_some_and(|s| s.state == State::Cached);
                Some(if done {
                    (Status::Ran, String::new())
                } else {
                    (
                        Status::Failed,
                        format!("job {id} is unknown to squeue and published nothing"),
                    )
                })
            }
        }
    }

    /// Cancels every submitted descendant of `ix` ourselves: not every cluster kills jobs whose
    /// dependencies can never be met.
    fn cancel_descendants(&self, ix: NodeIndex, doomed: &mut HashSet<NodeIndex>) {
        let mut stack = vec![ix];
        let mut cancel_ids = Vec::new();
        while let Some(n) = stack.pop() {
            for s in self.submitted {
                let reads_n = self.plan.node(s.ix).inputs.iter().any(|(_, up)| *up == n);
                if reads_n && doomed.insert(s.ix) {
                    stack.push(s.ix);
                    if let Some(j) = self.jobs.get(&s.ix) {
                        cancel_ids.push(j.clone());
                    }
                }
            }
        }
        scancel(&cancel_ids);
    }
}

/// One submitted node's result: its verdict checked against the store (a job that completed
/// without publishing a record failed), with the end of its Slurm output when it failed.
fn job_result(
    s: &Submitted,
    st: &NodeState,
    verdict: Option<&Verdict>,
    store: &Store,
    o: &SlurmOptions,
) -> NodeResult {
    let (status, why) = verdict
        .cloned()
        .unwrap_or((Status::Skipped, "cancelled".into()));
    let slurm_out = o.store.join(format!("logs/slurm/{}.out", s.job));
    let (status, error) = match status {
        Status::Ran if st.state != State::Cached => (
            Status::Failed,
            Some(format!(
                "job {} completed but the store has no record of the node",
                s.job
            )),
        ),
        Status::Failed => {
            let text = std::fs::read_to_string(&slurm_out).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            let tail = lines[lines.len().saturating_sub(6)..].join("\n");
            (Status::Failed, Some(format!("{why}\n{tail}")))
        }
        Status::Skipped => (Status::Skipped, Some(why)),
        other => (other, None),
    };
    let log = match (&status, &st.key) {
        (Status::Failed, Some(k)) if store.root.join(store.log_rel(k)).exists() => {
            Some(store.root.join(store.log_rel(k)))
        }
        (Status::Failed, _) => Some(slurm_out),
        _ => None,
    };
    NodeResult {
        ix: s.ix,
        name: s.node.clone(),
        status,
        key: st.key.clone(),
        outputs: st.outputs.clone(),
        error,
        log,
        started_ms: 0.0,
        elapsed_ms: 0.0,
    }
}

/// The worker: runs one node whose inputs are in the store, through the local executor.
pub fn exec_node(plan: &Plan, name: &str, store: &Store, lock: &LockFile) -> Result<RunReport> {
    let Some(ix) = plan.find(name) else {
        bail!("no node `{name}` in this pipeline (was pipeline.ron changed after submission?)")
    };
    let nodes = plan.closure(&[ix]);
    let states = resolve(plan, &nodes, store, lock);
    let missing: Vec<&str> = plan
        .node(ix)
        .inputs
        .iter()
        .filter(|(_, up)| {
            states[up].state != State::Cached
                && !matches!(plan.node(*up).kind, NodeKind::Source { .. })
        })
        .map(|(_, up)| plan.node(*up).name.as_str())
        .collect();
    if !missing.is_empty() {
        bail!(
            "`{name}`: inputs not in the store: {} (their jobs did not complete)",
            missing.join(", ")
        );
    }
    let opts = RunOptions {
        jobs: 1,
        ..Default::default()
    };
    Ok(execute(plan, &nodes, store, &opts))
}

/// Absolute form of a path (the jobs run elsewhere).
pub fn absolute(p: &Path) -> Result<PathBuf> {
    if p.is_absolute() {
        return Ok(p.to_path_buf());
    }
    Ok(std::env::current_dir()?.join(p))
}

#[cfg(test)]
mod job_name_tests {
    use super::*;

    #[test]
    fn a_job_name_is_one_printable_token() {
        assert_eq!(
            job_name("tool", "a[variant=x y\nz]"),
            "tool:a[variant=x_y_z]"
        );
    }
}
