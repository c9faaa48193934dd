//! The local executor: runs a closed set of plan nodes, independent ones in parallel.
//!
//! Each node: compute its key from its inputs' output hashes → use the cached record if it is
//! intact (every blob re-hashed once per run) → otherwise take the node's lock, run the stage in a
//! staging directory, publish blobs, then the record. A failed node skips its dependents and the
//! rest go on (unless `fail_fast`); cancellation (Ctrl-C) lets running stages stop at their next
//! progress report and publishes nothing partial.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::{self, File};
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use petgraph::graph::NodeIndex;

use crate::host::hostname;
use crate::key::{node_key, source_key, Hash, Outputs};
use crate::nodelock::{self, Acquired};
use crate::plan::{Node, NodeKind, Plan};
use crate::stage::{InputFiles, RunProgress, StageCtx};
use crate::store::{hash_file, now_ms, walk_files, InputRecord, Record, Store};

/// Receives each node's result as soon as it is known.
pub type ResultSink = Arc<dyn Fn(&NodeResult) + Send + Sync>;

#[derive(Clone)]
pub struct RunOptions {
    pub jobs: usize,
    pub fail_fast: bool,
    /// Where progress goes (none: nothing is drawn).
    pub progress: Option<Arc<dyn RunProgress>>,
    /// One stderr line per node start and finish (for logs that are not a terminal, where the
    /// progress bars do not draw).
    pub node_lines: bool,
    pub cancel: Arc<AtomicBool>,
    /// Called with each node's result as soon as it is known (for streaming `--json`), in the
    /// order nodes finish.
    pub on_result: Option<ResultSink>,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            jobs: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            fail_fast: false,
            progress: None,
            node_lines: false,
            cancel: Arc::new(AtomicBool::new(false)),
            on_result: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Ran,
    Cached,
    Failed,
    /// Not run because an input failed (or the run was stopped).
    Skipped,
    /// Stopped by a cancellation (Ctrl-C) while running: not a failure of the node.
    Cancelled,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeResult {
    #[serde(skip)]
    pub ix: NodeIndex,
    pub name: String,
    pub status: Status,
    pub key: Option<Hash>,
    pub outputs: Option<Outputs>,
    pub error: Option<String>,
    pub log: Option<PathBuf>,
    /// When a worker took it up, since the run started (0 for a node never started).
    pub started_ms: f64,
    pub elapsed_ms: f64,
}

#[derive(Debug, Clone, Default)]
pub struct RunReport {
    pub results: Vec<NodeResult>,
    /// Damaged cache entries found (and recomputed), one line each.
    pub damaged: Vec<String>,
    pub cancelled: bool,
    /// Nodes run at once.
    pub jobs: usize,
    pub wall_ms: f64,
    /// The process's CPU time over the run (see [`crate::timings`]).
    pub cpu_samples: Vec<crate::timings::CpuSample>,
}

impl RunReport {
    pub fn count(&self, s: Status) -> usize {
        self.results.iter().filter(|r| r.status == s).count()
    }
    pub fn ok(&self) -> bool {
        !self.cancelled && self.count(Status::Failed) == 0 && self.count(Status::Skipped) == 0
    }
    pub fn summary(&self) -> String {
        let mut s = format!(
            "ran {}, cached {}, failed {}",
            self.count(Status::Ran),
            self.count(Status::Cached),
            self.count(Status::Failed)
        );
        let skipped = self.count(Status::Skipped);
        if skipped > 0 {
            s.push_str(&format!(", skipped {skipped}"));
        }
        let cancelled = self.count(Status::Cancelled);
        if cancelled > 0 {
            s.push_str(&format!(", cancelled {cancelled}"));
        }
        if self.cancelled {
            s.push_str(" (cancelled)");
        }
        s
    }
    pub fn get(&self, ix: NodeIndex) -> Option<&NodeResult> {
        self.results.iter().find(|r| r.ix == ix)
    }
}

struct Shared {
    store: Store,
    verified: Mutex<HashSet<Hash>>,
    damaged: Mutex<Vec<String>>,
    cancel: Arc<AtomicBool>,
    progress: Option<Arc<dyn RunProgress>>,
    node_lines: bool,
}

struct Done {
    key: Hash,
    outputs: Outputs,
    ran: bool,
}

/// What a worker needs to run one node.
#[derive(Clone)]
struct Job {
    ix: NodeIndex,
    node: Node,
    inputs: BTreeMap<String, InputRecord>,
}

impl NodeResult {
    /// A node not run: an input failed, or the run stopped first.
    fn skipped(ix: NodeIndex, name: String, why: String) -> NodeResult {
        NodeResult {
            ix,
            name,
            status: Status::Skipped,
            key: None,
            outputs: None,
            error: Some(why),
            log: None,
            started_ms: 0.0,
            elapsed_ms: 0.0,
        }
    }
}

/// When a node ran: its start since the run started and its wall time, in ms.
#[derive(Clone, Copy)]
struct Span {
    start_ms: f64,
    wall_ms: f64,
}

/// A worker's answer: the node, its outcome (None: not started, the run having stopped while it
/// was queued) and when it ran.
type Answer = (NodeIndex, Option<Result<Done>>, Span);

/// Starts `n` workers that take jobs from one queue and answer on another.
fn spawn_workers(
    n: usize,
    shared: &Arc<Shared>,
    run_start: Instant,
) -> (
    mpsc::Sender<Job>,
    mpsc::Receiver<Answer>,
    Vec<std::thread::JoinHandle<()>>,
) {
    let (job_tx, job_rx) = mpsc::channel::<Job>();
    let job_rx = Arc::new(Mutex::new(job_rx));
    let (res_tx, res_rx) = mpsc::channel::<Answer>();
    let handles = (0..n)
        .map(|_| {
            let rx = job_rx.clone();
            let tx = res_tx.clone();
            let sh = shared.clone();
            std::thread::spawn(move || loop {
                let job = match rx.lock().expect("job queue").recv() {
                    Ok(j) => j,
                    Err(_) => break,
                };
                // Every ready node is queued at once (so that no worker waits on the scheduler);
                // after a stop the queue drains without starting any of them.
                if sh.cancel.load(Ordering::Relaxed) {
                    let none = Span {
                        start_ms: 0.0,
                        wall_ms: 0.0,
                    };
                    if tx.send((job.ix, None, none)).is_err() {
                        break;
                    }
                    continue;
                }
                let t0 = Instant::now();
                let r = std::panic::catch_unwind(AssertUnwindSafe(|| run_node(&sh, &job)))
                    .unwrap_or_else(|p| Err(anyhow!("stage panicked: {}", panic_message(&p))));
                let span = Span {
                    start_ms: (t0 - run_start).as_secs_f64() * 1e3,
                    wall_ms: t0.elapsed().as_secs_f64() * 1e3,
                };
                if tx.send((job.ix, Some(r), span)).is_err() {
                    break;
                }
            })
        })
        .collect();
    (job_tx, res_rx, handles)
}

/// The run's bookkeeping: which nodes wait on how many inputs, which are ready, and every
/// result in the order it became known.
struct Schedule<'a> {
    plan: &'a Plan,
    waiting: HashMap<NodeIndex, usize>,
    dependents: HashMap<NodeIndex, Vec<NodeIndex>>,
    done: HashMap<NodeIndex, (Hash, Outputs)>,
    results: HashMap<NodeIndex, NodeResult>,
    /// Popped from the end: kept in reverse topological order.
    ready: Vec<NodeIndex>,
    finished: Vec<NodeIndex>,
}

impl<'a> Schedule<'a> {
    fn new(plan: &'a Plan, nodes: &[NodeIndex]) -> Schedule<'a> {
        let in_set: HashSet<NodeIndex> = nodes.iter().copied().collect();
        let mut waiting = HashMap::new();
        let mut dependents: HashMap<NodeIndex, Vec<NodeIndex>> = HashMap::new();
        for &n in nodes {
            let ups: HashSet<NodeIndex> = plan
                .node(n)
                .inputs
                .iter()
                .map(|(_, i)| *i)
                .filter(|i| in_set.contains(i))
                .collect();
            waiting.insert(n, ups.len());
            for u in ups {
                dependents.entry(u).or_default().push(n);
            }
        }
        let mut ready: Vec<NodeIndex> = nodes.iter().copied().filter(|n| waiting[n] == 0).collect();
        ready.reverse();
        Schedule {
            plan,
            waiting,
            dependents,
            done: HashMap::new(),
            results: HashMap::new(),
            ready,
            finished: Vec::new(),
        }
    }

    /// The job for ready node `n`: its inputs' keys and outputs, all known by now.
    fn job(&self, n: NodeIndex) -> Job {
        let node = self.plan.node(n).clone();
        let inputs = node
            .inputs
            .iter()
            .map(|(slot, up)| {
                let (key, outputs) = self.done[up].clone();
                let name = self.plan.node(*up).name.clone();
                (slot.clone(), InputRecord { name, key, outputs })
            })
            .collect();
        Job {
            ix: n,
            node,
            inputs,
        }
    }

    fn dependents_of(&self, n: NodeIndex) -> Vec<NodeIndex> {
        self.dependents.get(&n).cloned().unwrap_or_default()
    }

    /// Records a node that ran or was cached, and readies the dependents it was the last input of.
    fn succeeded(&mut self, n: NodeIndex, d: Done, span: Span) {
        let status = if d.ran { Status::Ran } else { Status::Cached };
        let result = NodeResult {
            ix: n,
            name: self.plan.node(n).name.clone(),
            status,
            key: Some(d.key.clone()),
            outputs: Some(d.outputs.clone()),
            error: None,
            log: None,
            started_ms: span.start_ms,
            elapsed_ms: span.wall_ms,
        };
        self.results.insert(n, result);
        self.finished.push(n);
        self.done.insert(n, (d.key, d.outputs));
        for dep in self.dependents_of(n) {
            let w = self.waiting.get_mut(&dep).expect("dependent tracked");
            *w -= 1;
            if *w == 0 && !self.results.contains_key(&dep) {
                self.ready.push(dep);
            }
        }
    }

    /// Records a node that failed (or was cancelled) and skips everything downstream of it.
    fn failed(&mut self, n: NodeIndex, e: anyhow::Error, span: Span) {
        let failure = e.downcast_ref::<StageFailure>();
        let log = failure.map(|f| f.log.clone());
        let cancelled = failure
            .map(|f| f.cancelled)
            .unwrap_or_else(|| crate::stage::is_cancelled(&e));
        let name = self.plan.node(n).name.clone();
        let result = NodeResult {
            ix: n,
            name: name.clone(),
            status: if cancelled {
                Status::Cancelled
            } else {
                Status::Failed
            },
            key: None,
            outputs: None,
            error: Some(format!("{e:#}")),
            log,
            started_ms: span.start_ms,
            elapsed_ms: span.wall_ms,
        };
        self.results.insert(n, result);
        self.finished.push(n);
        let mut stack = self.dependents_of(n);
        while let Some(d) = stack.pop() {
            if self.results.contains_key(&d) {
                continue;
            }
            let why = format!("input `{name}` failed");
            let skipped = NodeResult::skipped(d, self.plan.node(d).name.clone(), why);
            self.results.insert(d, skipped);
            self.finished.push(d);
            stack.extend(self.dependents_of(d));
        }
        let results = &self.results;
        self.ready.retain(|r| !results.contains_key(r));
    }
}

/// Runs `nodes` (which must be closed under inputs and topologically sorted).
pub fn execute(plan: &Plan, nodes: &[NodeIndex], store: &Store, opts: &RunOptions) -> RunReport {
    let run_start = Instant::now();
    let sampler =
        crate::timings::CpuSampler::start(run_start, std::time::Duration::from_millis(100));
    store.clean_stale_staging();
    let main_bar = opts
        .progress
        .as_ref()
        .map(|p| p.overall("nodes", nodes.len() as u64));
    let shared = Arc::new(Shared {
        store: store.clone(),
        verified: Mutex::new(HashSet::new()),
        damaged: Mutex::new(Vec::new()),
        cancel: opts.cancel.clone(),
        progress: opts.progress.clone(),
        node_lines: opts.node_lines,
    });
    let mut sched = Schedule::new(plan, nodes);
    let workers = opts.jobs.max(1).min(nodes.len().max(1));
    let (job_tx, res_rx, handles) = spawn_workers(workers, &shared, run_start);
    let mut running = 0usize;
    let mut stopping = false;
    // `streamed` of the finished results were handed to `on_result`.
    let mut streamed = 0usize;
    loop {
        if opts.cancel.load(Ordering::Relaxed) {
            stopping = true;
        }
        while let Some(n) = if stopping { None } else { sched.ready.pop() } {
            job_tx.send(sched.job(n)).expect("workers alive");
            running += 1;
        }
        if running == 0 {
            break;
        }
        let Ok((n, r, span)) = res_rx.recv() else {
            break;
        };
        running -= 1;
        match r {
            // Left out of the results: reported as not started, below.
            None => {}
            Some(Ok(d)) => sched.succeeded(n, d, span),
            Some(Err(e)) => {
                sched.failed(n, e, span);
                if opts.fail_fast {
                    stopping = true;
                    opts.cancel.store(true, Ordering::Relaxed);
                }
            }
        }
        if let Some(f) = &opts.on_result {
            for n in &sched.finished[streamed..] {
                f(&sched.results[n]);
            }
            streamed = sched.finished.len();
        }
        if let Some(b) = &main_bar {
            b.set(sched.results.len() as u64, nodes.len() as u64, "");
        }
    }
    drop(job_tx);
    for h in handles {
        let _ = h.join();
    }
    if let Some(b) = main_bar {
        b.finish();
    }
    let cancelled = opts.cancel.load(Ordering::Relaxed) && !opts.fail_fast;
    let out = results_in_order(plan, nodes, &mut sched, opts);
    let damaged = std::mem::take(&mut *shared.damaged.lock().expect("damaged list"));
    RunReport {
        results: out,
        damaged,
        cancelled,
        jobs: workers,
        wall_ms: run_start.elapsed().as_secs_f64() * 1e3,
        cpu_samples: sampler.finish(),
    }
}

/// Every node's result in the order of `nodes`, those never started (the run was stopped)
/// as skipped, and handed to `on_result` (which saw the others as they finished).
fn results_in_order(
    plan: &Plan,
    nodes: &[NodeIndex],
    sched: &mut Schedule<'_>,
    opts: &RunOptions,
) -> Vec<NodeResult> {
    let mut out = Vec::new();
    for &n in nodes {
        let result = sched.results.remove(&n);
        let known = result.is_some();
        out.push(result.unwrap_or_else(|| {
            let why = "not started: run stopped".to_string();
            NodeResult::skipped(n, plan.node(n).name.clone(), why)
        }));
        if let (false, Some(f)) = (known, &opts.on_result) {
            f(out.last().expect("just pushed"));
        }
    }
    out
}

/// A node's output folder must hold exactly what its stage declares.
fn check_written(node: &str, declared: &[crate::outputs::Output], out: &Path) -> Result<()> {
    let written = if out.exists() {
        walk_files(out)?.into_iter().map(|(rel, _)| rel).collect()
    } else {
        Default::default()
    };
    crate::outputs::check(&format!("`{node}`"), declared, &written)
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// A stage error with the node's log file.
#[derive(Debug)]
pub struct StageFailure {
    pub log: PathBuf,
    pub message: String,
    /// The stage stopped because the run was cancelled.
    pub cancelled: bool,
}
impl std::fmt::Display for StageFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}
impl std::error::Error for StageFailure {}

impl Shared {
    /// The cached record of `key` if it and all its blobs are intact; damage is reported and the
    /// entry discarded so that it is recomputed.
    fn cached(&self, name: &str, key: &str) -> Option<Record> {
        let rec = match self.store.read_record(key) {
            Ok(Some(r)) => r,
            Ok(None) => return None,
            Err(d) => {
                self.damaged
                    .lock()
                    .expect("damaged")
                    .push(format!("{name}: {d}"));
                self.store.discard(key, &d);
                return None;
            }
        };
        if let Err(d) = self.store.verify_outputs(&rec.outputs, &self.verified) {
            self.damaged
                .lock()
                .expect("damaged")
                .push(format!("{name}: {d}; recomputing"));
            self.store.discard(key, &d);
            return None;
        }
        Some(rec)
    }
}

fn run_node(sh: &Shared, job: &Job) -> Result<Done> {
    let node = &job.node;
    match &node.kind {
        NodeKind::Source { path } => {
            let (files, outputs) = read_source(node, path)?;
            let key = source_key(&node.step, &outputs);
            once(sh, &node.name, &key, || {
                ingest_source(sh, node, &key, &files, &outputs)
            })
        }
        NodeKind::Stage(stage) => {
            let mut input_outputs: BTreeMap<String, Outputs> = job
                .inputs
                .iter()
                .map(|(k, v)| (k.clone(), v.outputs.clone()))
                .collect();
            let names = job
                .inputs
                .iter()
                .map(|(k, v)| (k.clone(), v.name.clone()))
                .collect();
            crate::stage::narrow_inputs(stage.as_ref(), &mut input_outputs, &names, |_, _, h| {
                sh.store.blob_path(h)
            });
            // The stage is handed (and its record names) only the files it reads.
            let mut job = job.clone();
            for (slot, rec) in job.inputs.iter_mut() {
                rec.outputs = input_outputs[slot].clone();
            }
            let key = node_key(&node.stage, node.version, &node.key_params, &input_outputs);
            once(sh, &node.name, &key, || {
                compute(sh, &job, stage.as_ref(), &key)
            })
        }
    }
}

/// The cached result of `key`, or `make`'s, run under the node's lock so that however many
/// runners share the store, one computes it and the others take its record.
fn once(sh: &Shared, name: &str, key: &str, make: impl FnOnce() -> Result<Done>) -> Result<Done> {
    let cached = |rec: Record| Done {
        key: key.to_string(),
        outputs: rec.output_hashes(),
        ran: false,
    };
    loop {
        if let Some(rec) = sh.cached(name, key) {
            return Ok(cached(rec));
        }
        let record_path = sh.store.record_path(key);
        match nodelock::acquire(&sh.store.lock_path(key), &sh.cancel, || {
            record_path.exists()
        })? {
            Acquired::DoneByOther => continue,
            Acquired::Locked(lock) => {
                if let Some(rec) = sh.cached(name, key) {
                    return Ok(cached(rec));
                }
                let r = make();
                drop(lock);
                return r;
            }
        }
    }
}

/// A source's files as they are now, and their hashes.
fn read_source(node: &Node, path: &std::path::Path) -> Result<(Vec<(String, PathBuf)>, Outputs)> {
    let files = walk_files(path).with_context(|| format!("source `{}`", node.name))?;
    let mut outputs = Outputs::new();
    for (rel, p) in &files {
        outputs.insert(
            rel.clone(),
            hash_file(p).with_context(|| format!("reading {}", p.display()))?,
        );
    }
    Ok((files, outputs))
}

/// Copies a source's files into the store and records them (counted as run: `status` called
/// the source missing).
fn ingest_source(
    sh: &Shared,
    node: &Node,
    key: &str,
    files: &[(String, PathBuf)],
    outputs: &Outputs,
) -> Result<Done> {
    let staging = sh.store.staging_dir(key)?;
    for (rel, p) in files {
        let dest = staging.join("out").join(rel);
        fs::create_dir_all(dest.parent().expect("parent"))?;
        fs::copy(p, &dest)?;
    }
    let published = sh.store.publish_blobs(&staging.join("out"));
    let _ = fs::remove_dir_all(&staging);
    let published = published?;
    let actual: Outputs = published
        .iter()
        .map(|(k, v)| (k.clone(), v.hash.clone()))
        .collect();
    if actual != *outputs {
        bail!("source `{}` changed while it was being read", node.name);
    }
    sh.store.write_record(&Record {
        key: key.to_string(),
        name: node.name.clone(),
        stage: node.stage.clone(),
        version: node.version,
        params: node.key_params.clone(),
        inputs: BTreeMap::new(),
        outputs: published,
        host: hostname(),
        tool: tool_version(),
        started_unix_ms: now_ms(),
        elapsed_ms: 0.0,
        log: String::new(),
        metrics: BTreeMap::new(),
        checksum: String::new(),
    })?;
    Ok(Done {
        key: key.to_string(),
        outputs: outputs.clone(),
        ran: true,
    })
}

pub fn tool_version() -> String {
    format!("flow {}", env!("CARGO_PKG_VERSION"))
}

fn compute(sh: &Shared, job: &Job, stage: &dyn crate::stage::Stage, key: &str) -> Result<Done> {
    let node = &job.node;
    let inputs = verified_inputs(sh, job)?;
    let staging = sh.store.staging_dir(key)?;
    let log_rel = sh.store.log_rel(key);
    let log_path = sh.store.root.join(&log_rel);
    let log_file =
        File::create(&log_path).with_context(|| format!("creating log {}", log_path.display()))?;
    let sink = sh.progress.as_ref().map(|p| p.node(&node.name));
    let mut ctx = StageCtx::new(
        node.name.clone(),
        node.params.clone(),
        inputs,
        staging.join("out"),
        sink.clone(),
        sh.cancel.clone(),
    );
    let started = now_ms();
    let t0 = Instant::now();
    if sh.node_lines {
        eprintln!("     Running {}", node.name);
    }
    let result = run_logged(stage, &mut ctx, &node.name, key, log_file);
    if let Some(b) = sink {
        b.finish();
    }
    let cancelled = result
        .as_ref()
        .err()
        .is_some_and(crate::stage::is_cancelled);
    if sh.node_lines {
        let secs = t0.elapsed().as_secs_f64();
        match &result {
            Ok(()) => eprintln!("    Finished {} in {secs:.1} s", node.name),
            Err(_) if cancelled => eprintln!("   Cancelled {} after {secs:.1} s", node.name),
            Err(_) => eprintln!("      FAILED {} after {secs:.1} s", node.name),
        }
    }
    if let Err(e) = result {
        let _ = fs::remove_dir_all(&staging);
        return Err(StageFailure {
            log: log_path,
            message: format!("{e:#}"),
            cancelled,
        }
        .into());
    }
    let elapsed_ms = t0.elapsed().as_secs_f64() * 1e3;
    let published = sh.store.publish_blobs(&staging.join("out"));
    let _ = fs::remove_dir_all(&staging);
    let published = published?;
    for e in published.values() {
        sh.verified.lock().expect("verified").insert(e.hash.clone());
    }
    let rec = Record {
        key: key.to_string(),
        name: node.name.clone(),
        stage: node.stage.clone(),
        version: node.version,
        params: node.key_params.clone(),
        inputs: job.inputs.clone(),
        outputs: published,
        host: hostname(),
        tool: tool_version(),
        started_unix_ms: started,
        elapsed_ms,
        log: log_rel,
        metrics: std::mem::take(&mut ctx.metrics),
        checksum: String::new(),
    };
    sh.store.write_record(&rec)?;
    Ok(Done {
        key: key.to_string(),
        outputs: rec.output_hashes(),
        ran: true,
    })
}

/// The job's inputs as read-only blob paths, each blob verified against its hash once a run.
fn verified_inputs(sh: &Shared, job: &Job) -> Result<BTreeMap<String, InputFiles>> {
    let mut inputs = BTreeMap::new();
    for (slot, rec) in &job.inputs {
        let mut files = BTreeMap::new();
        for (rel, hash) in &rec.outputs {
            if !sh.verified.lock().expect("verified").contains(hash) {
                sh.store.verify_blob(rel, hash).map_err(|d| {
                    anyhow!(
                        "input `{}` of `{}`: {d}; run again to recompute it",
                        rec.name,
                        job.node.name
                    )
                })?;
                sh.verified.lock().expect("verified").insert(hash.clone());
            }
            files.insert(rel.clone(), sh.store.blob_path(hash));
        }
        inputs.insert(
            slot.clone(),
            InputFiles {
                node_name: rec.name.clone(),
                files,
            },
        );
    }
    Ok(inputs)
}

/// Runs the stage with its tracing going to the node's log, a panic turned into an error, and
/// its output folder checked against what it declares.
fn run_logged(
    stage: &dyn crate::stage::Stage,
    ctx: &mut StageCtx,
    name: &str,
    key: &str,
    log_file: File,
) -> Result<()> {
    let subscriber = tracing_subscriber::fmt()
        .with_writer(Mutex::new(log_file))
        .with_ansi(false)
        .with_target(false)
        .with_max_level(tracing::Level::DEBUG)
        .finish();
    let t0 = Instant::now();
    tracing::subscriber::with_default(subscriber, || {
        tracing::info!(node = %name, key, "start");
        let r = std::panic::catch_unwind(AssertUnwindSafe(|| stage.run(ctx)))
            .unwrap_or_else(|p| Err(anyhow!("stage panicked: {}", panic_message(&p))))
            .and_then(|()| check_written(name, &stage.outputs(), ctx.out_dir()));
        match &r {
            Ok(()) => tracing::info!("done in {:.1} ms", t0.elapsed().as_secs_f64() * 1e3),
            Err(e) => tracing::error!("failed: {e:#}"),
        }
        r
    })
}
