//! The runner's commands (`run`, `status`, `dag`, `explain`, `show`, `verify`, `gc`), generic
//! over a [`Registry`]. A binary flattens [`Command`] into its own clap parser and calls
//! [`dispatch`].

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use serde_json::json;

use crate::exec::{execute, RunOptions, RunReport, Status};
use crate::inspect::{explain, resolve, resolve_through_lock, State};
use crate::lock::LockFile;
use crate::plan::{Plan, Registry};
use crate::spec::Spec;
use crate::stage::InputFiles;
use crate::store::Store;

#[derive(Args, Debug, Clone)]
pub struct Common {
    /// The pipeline spec.
    #[arg(long, default_value = "pipeline.ron")]
    pub pipeline: PathBuf,
    /// The lock file (default: pipeline.lock beside the pipeline).
    #[arg(long)]
    pub lock: Option<PathBuf>,
    /// Machine-readable output (JSON lines).
    #[arg(long)]
    pub json: bool,
}

impl Common {
    /// The folder the pipeline file is in, where the paths it names are relative to.
    pub fn pipeline_dir(&self) -> PathBuf {
        self.pipeline
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default()
    }
}

#[derive(Args, Debug, Clone)]
pub struct StoreArg {
    /// The artifact store (default: artifacts/ beside the pipeline).
    #[arg(long)]
    pub store: Option<PathBuf>,
}

/// Where `run` executes nodes.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Executor {
    /// Threads of this process (`-j N` nodes at once).
    Local,
    /// One `sbatch` job per uncached node, dependencies as `afterok`.
    Slurm,
}

/// `run`'s arguments.
#[derive(Args, Debug, Clone)]
pub struct RunArgs {
    /// Studies to run (the pipeline's `studies`); none: its `default`.
    pub studies: Vec<String>,
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub store: StoreArg,
    /// Only nodes of this step or stage (and what they need).
    #[arg(long)]
    pub only: Option<String>,
    /// Nodes run in parallel (default: cores).
    #[arg(short = 'j', long, value_parser = positive_jobs)]
    pub jobs: Option<usize>,
    /// Stop everything at the first failure.
    #[arg(long)]
    pub fail_fast: bool,
    /// Fail if any result differs from pipeline.lock, and leave the lock as it is.
    #[arg(long)]
    pub locked: bool,
    /// Where nodes run.
    #[arg(long, value_enum, default_value_t = Executor::Local)]
    pub executor: Executor,
    /// Skip the binary's after-run step (e.g. writing the study's report).
    #[arg(long)]
    pub no_report: bool,
    /// Write the run's Gantt chart and per-node wall and CPU times (`timings.html`,
    /// `timings.json`; where: the binary's choice, by default `timings/STUDIES/`).
    #[arg(long)]
    pub timings: bool,
    /// Slurm: submit and print the job ids, do not wait.
    #[arg(long)]
    pub no_wait: bool,
    /// Slurm: print the batch scripts, submit nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Slurm: the worker command jobs run (default: this executable), whitespace-separated.
    #[arg(long, env = "FLOW_SLURM_WORKER", hide = true)]
    pub worker: Option<String>,
    /// Slurm: seconds between squeue polls.
    #[arg(long, default_value_t = 1.0)]
    pub poll: f64,
}

#[derive(Subcommand, Debug, Clone)]
pub enum Command {
    /// Run studies (default: the pipeline's default study), using the cache.
    Run(RunArgs),
    /// Runs one node whose inputs are in the store (what a Slurm job runs).
    ExecNode {
        /// The node's name, as `status` prints it.
        node: String,
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        store: StoreArg,
    },
    /// Per node: cached (in the store), stale (its key changed since the lock), missing (not in
    /// the store; its key is the lock's or new), pending (an input's outputs are in neither the
    /// store nor the lock, so its key is not known yet). Inputs the store lacks are keyed by the
    /// lock's outputs where their key is the lock's: what a change would re-run shows without a
    /// store.
    Status {
        /// Studies to inspect; none: the default study.
        studies: Vec<String>,
        /// Every study of the pipeline.
        #[arg(long, conflicts_with = "studies")]
        all: bool,
        /// Exit 1 unless every node's key is the lock's (none stale, pending or new): the lock
        /// is current for this code and pipeline.
        #[arg(long)]
        locked: bool,
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        store: StoreArg,
    },
    /// The DAG of a study (or of all studies), as text or Graphviz.
    Dag {
        /// The study; none: every study.
        study: Option<String>,
        #[command(flatten)]
        common: Common,
        /// Graphviz instead of text (pipe it to `dot -Tsvg`).
        #[arg(long)]
        dot: bool,
    },
    /// Why a node would re-run, compared with the lock.
    Explain {
        /// A node name (`step[scene=…,variant=…]`) or an unambiguous prefix of one.
        node: String,
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        store: StoreArg,
    },
    /// A node's record and outputs (by name or key prefix), or a blob (by hash).
    Show {
        /// A node name or prefix, a key prefix, or a blob hash.
        what: String,
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        store: StoreArg,
        /// Print blob file paths instead of the record.
        #[arg(long)]
        path: bool,
        /// Where pictures for people go (for stages that draw some).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// `verify STUDY`: recompute the study without the cache and compare with the lock.
    /// `verify --store [DIR]`: re-hash every blob of a store and check every record.
    Verify {
        /// The study to recompute from scratch and compare with the lock.
        study: Option<String>,
        #[command(flatten)]
        common: Common,
        /// Check a store (this one, or DIR) instead of a study. Not read from the store's
        /// environment variable (that would make every `verify STUDY` a store check); a bare
        /// `--store` checks the store that variable names.
        #[arg(long = "store", id = "check_store", num_args = 0..=1)]
        store: Option<Option<PathBuf>>,
        /// Nodes run in parallel (default: cores).
        #[arg(short = 'j', long, value_parser = positive_jobs)]
        jobs: Option<usize>,
    },
    /// Remove records and blobs that no declared study and no lock entry reaches.
    Gc {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        store: StoreArg,
        /// List what would be removed, remove nothing.
        #[arg(long)]
        dry_run: bool,
    },
}

pub struct Ctx {
    pub spec: Spec,
    pub plan: Plan,
    pub lock_path: PathBuf,
}

pub fn load(common: &Common, registry: &Registry) -> Result<Ctx> {
    let spec = Spec::load(&common.pipeline)?;
    let plan = Plan::build(&spec, registry)?;
    let lock_path = common
        .lock
        .clone()
        .unwrap_or_else(|| spec.dir().join("pipeline.lock"));
    Ok(Ctx {
        spec,
        plan,
        lock_path,
    })
}

pub fn store_dir(arg: &Option<PathBuf>, common: &Common) -> PathBuf {
    arg.clone().unwrap_or_else(|| {
        common
            .pipeline
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default()
            .join("artifacts")
    })
}

fn studies_or_default(ctx: &Ctx, studies: &[String]) -> Result<Vec<String>> {
    if !studies.is_empty() {
        return Ok(studies.to_vec());
    }
    match &ctx.plan.default_study {
        Some(d) => Ok(vec![d.clone()]),
        None => bail!(
            "name a study (studies: {})",
            ctx.plan
                .studies
                .keys()
                .cloned()
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// Names of the environment variables that stand in for `--pipeline`, `--lock` and `--store`.
#[derive(Debug, Clone, Copy)]
pub struct EnvVars {
    pub pipeline: &'static str,
    pub lock: &'static str,
    pub store: &'static str,
}

/// The binary these commands serve: its name (Slurm job names), its environment variables and
/// the flag its Ctrl-C handler sets (the runner installs no signal handler of its own).
#[derive(Debug, Clone)]
pub struct Tool {
    pub name: &'static str,
    pub env: EnvVars,
    /// Set when the user asks the run to stop: running stages finish their current step and
    /// nothing partial is published.
    pub cancel: Arc<AtomicBool>,
}

/// `cmd` (the binary's parser, with [`Command`] flattened in) with `--pipeline`, `--lock` and
/// `--store` also read from the tool's environment variables.
pub fn with_env(cmd: clap::Command, env: EnvVars) -> clap::Command {
    cmd.mut_subcommands(move |sc| {
        sc.mut_args(move |a| match a.get_id().as_str() {
            "pipeline" => a.env(env.pipeline),
            "lock" => a.env(env.lock),
            "store" => a.env(env.store),
            _ => a,
        })
    })
}

/// With `--json`: each node's result printed as one JSON line the moment it is known.
fn json_lines(common: &Common) -> Option<crate::exec::ResultSink> {
    common.json.then(|| {
        Arc::new(|r: &crate::exec::NodeResult| {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "{}", serde_json::to_string(r).unwrap_or_default());
            let _ = out.flush();
        }) as crate::exec::ResultSink
    })
}

/// Progress bars when stderr is a terminal and the output is not JSON.
fn terminal_bars(common: &Common) -> Option<Arc<dyn crate::stage::RunProgress>> {
    (!common.json && std::io::stderr().is_terminal())
        .then(|| Arc::new(crate::bars::Bars::stderr()) as Arc<dyn crate::stage::RunProgress>)
}

/// Prints a run's result; returns the exit code. With `json`, the per-node lines were already
/// streamed as nodes finished ([`json_lines`]) unless `streamed` is false.
pub fn print_report(report: &RunReport, json: bool, streamed: bool) -> i32 {
    if json {
        if !streamed {
            for r in &report.results {
                println!("{}", serde_json::to_string(r).unwrap_or_default());
            }
        }
        let failed: Vec<_> = report
            .results
            .iter()
            .filter(|r| r.status == Status::Failed)
            .map(|r| json!({"node": r.name, "log": r.log, "error": r.error}))
            .collect();
        println!(
            "{}",
            json!({"ran": report.count(Status::Ran), "cached": report.count(Status::Cached), "failed": report.count(Status::Failed),
                   "skipped": report.count(Status::Skipped), "cancelled_nodes": report.count(Status::Cancelled), "cancelled": report.cancelled, "damaged": report.damaged, "failures": failed})
        );
    } else {
        for d in &report.damaged {
            eprintln!("damaged cache entry: {d}");
        }
        for r in report.results.iter().filter(|r| r.status == Status::Failed) {
            eprintln!("FAILED {}", r.name);
            if let Some(l) = &r.log {
                eprintln!("  log: {}", l.display());
            }
            for line in r.error.as_deref().unwrap_or("").lines().take(6) {
                eprintln!("  {line}");
            }
        }
        println!("{}", report.summary());
    }
    if report.cancelled {
        130
    } else if report.ok() {
        0
    } else {
        1
    }
}

/// `-j N`: at least one node at a time (`-j 0` would run nothing and wait for ever).
fn positive_jobs(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// What a binary adds around the runner's commands.
pub trait Hooks {
    /// Called after `run`, whether or not every node succeeded, for each study it ran (e.g. to
    /// write the study's report, naming what is missing) — but not after a stopped run.
    fn after_run(&self, _ctx: &Ctx, _store: &Store, _study: &str) -> Result<()> {
        Ok(())
    }
    /// Where `run --timings` writes its chart for a run of `studies`.
    fn timings_dir(&self, ctx: &Ctx, studies: &[String]) -> PathBuf {
        ctx.spec.dir().join("timings").join(studies.join("+"))
    }
}

/// No hooks.
pub struct NoHooks;
impl Hooks for NoHooks {}

pub fn dispatch(cmd: Command, registry: &Registry, tool: &Tool) -> Result<i32> {
    dispatch_with(cmd, registry, &NoHooks, tool)
}

pub fn dispatch_with(
    cmd: Command,
    registry: &Registry,
    hooks: &dyn Hooks,
    tool: &Tool,
) -> Result<i32> {
    match cmd {
        Command::Run(args) => run(args, registry, hooks, tool),
        Command::ExecNode {
            node,
            common,
            store,
        } => {
            let ctx = load(&common, registry)?;
            let store = Store::open(&store_dir(&store.store, &common))?;
            let lock = LockFile::read(&ctx.lock_path)?;
            let report = crate::slurm::exec_node(&ctx.plan, &node, &store, &lock)?;
            Ok(print_report(&report, common.json, false))
        }
        Command::Status {
            studies,
            all,
            locked,
            common,
            store,
        } => status(&studies, all, locked, &common, &store, registry),
        Command::Dag { study, common, dot } => dag(study.as_deref(), &common, dot, registry),
        Command::Explain {
            node,
            common,
            store,
        } => explain_node(&node, &common, &store, registry),
        Command::Show {
            what,
            common,
            store,
            path,
            out,
        } => show(
            &what,
            &common,
            &store_dir(&store.store, &common),
            path,
            out,
            registry,
        ),
        Command::Verify {
            study,
            common,
            store,
            jobs,
        } => match (store, study) {
            (Some(dir), None) => verify_store(
                &store_dir(
                    &dir.or_else(|| std::env::var_os(tool.env.store).map(PathBuf::from)),
                    &common,
                ),
                common.json,
            ),
            (None, Some(study)) => verify_study(&study, &common, registry, jobs, tool),
            (Some(_), Some(_)) => bail!("give a study or --store, not both"),
            (None, None) => bail!("give a study (verify STUDY) or --store"),
        },
        Command::Gc {
            common,
            store,
            dry_run,
        } => gc(
            &common,
            &store_dir(&store.store, &common),
            dry_run,
            registry,
        ),
    }
}

/// `run`: the studies' nodes, locally or through Slurm; then the lock (or, `--locked`, the
/// comparison with it) and the binary's after-run hook.
fn run(args: RunArgs, registry: &Registry, hooks: &dyn Hooks, tool: &Tool) -> Result<i32> {
    let RunArgs {
        studies,
        common,
        store,
        only,
        jobs,
        fail_fast,
        locked,
        executor,
        no_report,
        timings,
        no_wait,
        dry_run,
        worker,
        poll,
    } = args;
    if timings && executor == Executor::Slurm {
        bail!("--timings is for the local executor (a Slurm job's times are in sacct)");
    }
    if executor == Executor::Local && (no_wait || dry_run) {
        bail!("--no-wait and --dry-run are for --executor slurm");
    }
    let ctx = load(&common, registry)?;
    let studies = studies_or_default(&ctx, &studies)?;
    let nodes = selected_nodes(&ctx, &studies, only.as_deref())?;
    let store_arg = store.store.clone();
    // A dry run prints what it would submit: it creates nothing, not even the store.
    let store = if dry_run {
        Store::read_only(&store_dir(&store.store, &common))
    } else {
        Store::open(&store_dir(&store.store, &common))?
    };
    let opts = run_options(&common, tool, jobs, fail_fast);
    let lock = LockFile::read(&ctx.lock_path)?;
    let report = if executor == Executor::Slurm {
        let slurm = SlurmArgs {
            worker: worker.as_deref(),
            no_wait,
            dry_run,
            poll,
        };
        match run_on_slurm(
            &ctx, &nodes, &store, &store_arg, &lock, &common, &opts, &slurm, tool,
        )? {
            Some(report) => report,
            // Submitted only (or printed): nothing to report yet.
            None => return Ok(0),
        }
    } else {
        execute(&ctx.plan, &nodes, &store, &opts)
    };
    // The local executor streamed each result; Slurm's come together at the end.
    let streamed = executor == Executor::Local;
    let mut code = print_report(&report, common.json, streamed);
    if executor == Executor::Local {
        print_timings(&ctx, &report, &studies, hooks, timings, common.json)?;
    }
    if locked {
        if !lock_holds(&ctx, &lock, &report) && code == 0 {
            code = 1;
        }
    } else {
        // Read again: another run of this pipeline may have written the lock since this one
        // started, and its entries are kept.
        let mut lock = LockFile::read(&ctx.lock_path)?;
        lock.update(&ctx.plan, &report);
        lock.write(&ctx.lock_path)?;
    }
    // Reports are written after failures too: what finished is reported, the rest named. Not
    // after a stop: the user asked for nothing more, and the report already there stays whole.
    if !no_report && only.is_none() {
        code = code.max(write_reports(&ctx, &store, &studies, &report, hooks, tool));
    }
    Ok(code)
}

/// How a run shows its progress and results, and how many nodes it runs at once.
fn run_options(common: &Common, tool: &Tool, jobs: Option<usize>, fail_fast: bool) -> RunOptions {
    let mut opts = RunOptions {
        cancel: tool.cancel.clone(),
        progress: terminal_bars(common),
        node_lines: !common.json && !std::io::stderr().is_terminal(),
        on_result: json_lines(common),
        fail_fast,
        ..Default::default()
    };
    if let Some(j) = jobs {
        opts.jobs = j;
    }
    opts
}

/// Whether every result of the run equals the lock (`--locked`); each difference is printed.
fn lock_holds(ctx: &Ctx, lock: &LockFile, report: &RunReport) -> bool {
    let diffs = lock_diffs(&ctx.plan, lock, report);
    for d in &diffs {
        eprintln!("differs from {}: {d}", ctx.lock_path.display());
    }
    diffs.is_empty()
}

/// The studies' nodes, or only those of step or stage `only`.
fn selected_nodes(
    ctx: &Ctx,
    studies: &[String],
    only: Option<&str>,
) -> Result<Vec<petgraph::graph::NodeIndex>> {
    let nodes = ctx.plan.nodes_of(studies)?;
    let Some(stage) = only else {
        return Ok(nodes);
    };
    let nodes = ctx.plan.only_stage(&nodes, stage);
    if nodes.is_empty() {
        bail!(
            "no node of step or stage `{stage}` in {}",
            studies.join(", ")
        );
    }
    Ok(nodes)
}

/// The five slowest nodes of a local run, and with `--timings` its chart beside the report.
fn print_timings(
    ctx: &Ctx,
    report: &RunReport,
    studies: &[String],
    hooks: &dyn Hooks,
    timings: bool,
    json: bool,
) -> Result<()> {
    let t = crate::timings::Timings::of(&ctx.plan, report);
    let summary = t.summary(5);
    if !summary.is_empty() && !json {
        eprintln!("{summary}");
    }
    if timings {
        let dir = hooks.timings_dir(ctx, studies);
        t.write(&dir, &studies.join(", "))?;
        eprintln!("timings: {}", dir.join("timings.html").display());
    }
    Ok(())
}

/// Each study's report after a run (none after a stop); 1 when one could not be written.
fn write_reports(
    ctx: &Ctx,
    store: &Store,
    studies: &[String],
    report: &RunReport,
    hooks: &dyn Hooks,
    tool: &Tool,
) -> i32 {
    let mut code = 0;
    for s in studies {
        if report.cancelled {
            eprintln!(
                "report of `{s}` not written: the run was stopped (`{} report {s}` writes it from what the store holds)",
                tool.name
            );
        } else if let Err(e) = hooks.after_run(ctx, store, s) {
            eprintln!("report of `{s}` not written: {e:#}");
            code = 1;
        }
    }
    code
}

/// `run --executor slurm`'s options.
struct SlurmArgs<'a> {
    worker: Option<&'a str>,
    no_wait: bool,
    dry_run: bool,
    poll: f64,
}

/// Submits the uncached nodes as Slurm jobs and, unless told not to wait, follows them to the
/// end: the run's report, or None when only submitted (`--no-wait`) or printed (`--dry-run`).
#[allow(clippy::too_many_arguments)]
fn run_on_slurm(
    ctx: &Ctx,
    nodes: &[petgraph::graph::NodeIndex],
    store: &Store,
    store_arg: &Option<PathBuf>,
    lock: &LockFile,
    common: &Common,
    opts: &RunOptions,
    a: &SlurmArgs,
    tool: &Tool,
) -> Result<Option<RunReport>> {
    let (worker, no_wait, dry_run, poll) = (a.worker, a.no_wait, a.dry_run, a.poll);
    let store_path = crate::slurm::absolute(&store_dir(store_arg, common))?;
    let so = crate::slurm::SlurmOptions {
        worker: match &worker {
            Some(w) => w.split_whitespace().map(str::to_string).collect(),
            None => vec![std::env::current_exe()?.to_string_lossy().into_owned()],
        },
        workdir: std::env::current_dir()?,
        pipeline: crate::slurm::absolute(&common.pipeline)?,
        store: store_path,
        wait: !no_wait,
        dry_run,
        poll: std::time::Duration::from_secs_f64(poll.max(0.05)),
        progress: opts.progress.clone(),
        job_prefix: tool.name.to_string(),
    };
    let (report, submitted) = crate::slurm::run(&ctx.plan, nodes, store, lock, &so, &opts.cancel)?;
    if dry_run {
        return Ok(None);
    }
    if no_wait {
        for s in &submitted {
            if common.json {
                println!("{}", serde_json::to_string(s)?);
            } else {
                println!("{} {}", s.job, s.node);
            }
        }
        eprintln!(
            "submitted {} jobs ({} cached); the `status` command shows progress",
            submitted.len(),
            report.count(Status::Cached)
        );
        return Ok(None);
    }
    Ok(Some(report))
}

/// `status`: each node's state (cached, stale, missing, pending) and the counts.
fn status(
    studies: &[String],
    all: bool,
    locked: bool,
    common: &Common,
    store: &StoreArg,
    registry: &Registry,
) -> Result<i32> {
    let ctx = load(common, registry)?;
    let studies = if all {
        ctx.plan.studies.keys().cloned().collect()
    } else {
        studies_or_default(&ctx, studies)?
    };
    let nodes = ctx.plan.nodes_of(&studies)?;
    let store = Store::read_only(&store_dir(&store.store, common));
    let lock = LockFile::read(&ctx.lock_path)?;
    let states = resolve_through_lock(&ctx.plan, &nodes, &store, &lock);
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    // Cached under a key the lock does not have: usable here, stale against the lock.
    let mut cached_off_lock = 0;
    for st in states.values() {
        *counts
            .entry(format!("{:?}", st.state).to_lowercase())
            .or_default() += 1;
        let off_lock = st.state == State::Cached && st.matches_lock == Some(false);
        cached_off_lock += usize::from(off_lock);
        if common.json {
            println!("{}", serde_json::to_string(st)?);
        } else {
            let k = st.key.as_deref().map(|k| &k[..10]).unwrap_or("----------");
            let note = if off_lock {
                format!(
                    "  (stale against {}: its key differs; `explain` says why)",
                    ctx.lock_path.display()
                )
            } else {
                String::new()
            };
            println!(
                "{:<8} {k}  {}{note}",
                format!("{:?}", st.state).to_lowercase(),
                st.name
            );
        }
    }
    if common.json {
        let mut v = serde_json::to_value(&counts)?;
        v["cached_off_lock"] = json!(cached_off_lock);
        println!("{v}");
    } else {
        let mut line = counts
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ");
        if cached_off_lock > 0 {
            line.push_str(&format!(
                "; {cached_off_lock} of the cached are stale against the lock (keys differ: a --locked run fails where their outputs differ too)"
            ));
        }
        println!("{line}");
    }
    Ok(if locked {
        lock_check(&states, &ctx.lock_path)
    } else {
        0
    })
}

/// `status --locked`: 1, naming the first nodes, unless every node's key is the lock's.
fn lock_check(
    states: &BTreeMap<petgraph::graph::NodeIndex, crate::inspect::NodeState>,
    lock_path: &Path,
) -> i32 {
    let off_lock: Vec<&str> = states
        .values()
        .filter(|st| st.matches_lock != Some(true))
        .map(|st| st.name.as_str())
        .collect();
    if off_lock.is_empty() {
        return 0;
    }
    const NAMED: usize = 10;
    let more = off_lock.len().saturating_sub(NAMED);
    eprintln!(
        "{} of {} nodes are not keyed as {} has them (stale, pending or new): {}{}; run their studies and commit the lock",
        off_lock.len(),
        states.len(),
        lock_path.display(),
        off_lock[..off_lock.len().min(NAMED)].join(", "),
        if more > 0 { format!(" and {more} more") } else { String::new() }
    );
    1
}

/// `dag`: the nodes and their inputs, as text or Graphviz.
fn dag(study: Option<&str>, common: &Common, dot: bool, registry: &Registry) -> Result<i32> {
    let ctx = load(common, registry)?;
    let nodes = match &study {
        Some(s) => ctx.plan.study_nodes(s)?.to_vec(),
        None => ctx.plan.all_nodes(),
    };
    if dot {
        println!("digraph flow {{\n  rankdir=LR;\n  node [shape=box, fontname=\"monospace\"];");
        for &n in &nodes {
            println!("  n{} [label={:?}];", n.index(), ctx.plan.node(n).name);
        }
        for &n in &nodes {
            for (slot, up) in &ctx.plan.node(n).inputs {
                println!("  n{} -> n{} [label={:?}];", up.index(), n.index(), slot);
            }
        }
        println!("}}");
    } else {
        for &n in &nodes {
            let node = ctx.plan.node(n);
            let ins: Vec<String> = node
                .inputs
                .iter()
                .map(|(s, u)| format!("{s}={}", ctx.plan.node(*u).name))
                .collect();
            println!(
                "{}  <- {}",
                node.name,
                if ins.is_empty() {
                    "(source)".to_string()
                } else {
                    ins.join(", ")
                }
            );
        }
        println!("{} nodes", nodes.len());
    }
    Ok(0)
}

/// `explain`: why a node would re-run, compared with the lock.
fn explain_node(node: &str, common: &Common, store: &StoreArg, registry: &Registry) -> Result<i32> {
    let ctx = load(common, registry)?;
    let ix = find_node(&ctx.plan, node)?;
    let all = ctx.plan.all_nodes();
    let store = Store::read_only(&store_dir(&store.store, common));
    let lock = LockFile::read(&ctx.lock_path)?;
    let states = resolve_through_lock(&ctx.plan, &all, &store, &lock);
    let why = explain(&ctx.plan, ix, &states, &lock);
    if common.json {
        println!(
            "{}",
            json!({"node": ctx.plan.node(ix).name, "state": states[&ix].state, "why": why})
        );
    } else {
        println!("{} ({:?})", ctx.plan.node(ix).name, states[&ix].state);
        for w in why {
            println!("  {w}");
        }
    }
    Ok(0)
}

/// A node by its name or an unambiguous prefix of it.
pub fn find_node(plan: &Plan, name: &str) -> Result<petgraph::graph::NodeIndex> {
    if let Some(ix) = plan.find(name) {
        return Ok(ix);
    }
    let all = plan.all_nodes();
    let hits: Vec<_> = all
        .iter()
        .copied()
        .filter(|n| plan.node(*n).name.starts_with(name))
        .collect();
    match hits.len() {
        1 => Ok(hits[0]),
        0 => bail!("no node named `{name}` (the `dag` command lists them)"),
        _ => bail!(
            "`{name}` matches {} nodes: {}",
            hits.len(),
            hits.iter()
                .take(8)
                .map(|n| plan.node(*n).name.clone())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// Where the results of `report` differ from the lock. Sources are the project's inputs, not
/// results: a file added to a source folder is no difference; a change that matters shows in
/// the outputs of the nodes that read it.
fn lock_diffs(plan: &Plan, lock: &LockFile, report: &RunReport) -> Vec<String> {
    let mut out = Vec::new();
    for r in &report.results {
        let Some(outputs) = &r.outputs else { continue };
        if matches!(plan.node(r.ix).kind, crate::plan::NodeKind::Source { .. }) {
            continue;
        }
        match lock.nodes.get(&r.name) {
            None => out.push(format!("{}: not in the lock", r.name)),
            Some(e) => {
                for (f, h) in outputs {
                    if e.outputs.get(f) != Some(h) {
                        out.push(format!(
                            "{}: `{f}` hashes to {}, lock has {}",
                            r.name,
                            &h[..12],
                            e.outputs.get(f).map(|x| &x[..12]).unwrap_or("nothing")
                        ));
                    }
                }
                for f in e.outputs.keys() {
                    if !outputs.contains_key(f) {
                        out.push(format!(
                            "{}: `{f}` is in the lock but was not produced",
                            r.name
                        ));
                    }
                }
            }
        }
    }
    out
}

fn verify_study(
    study: &str,
    common: &Common,
    registry: &Registry,
    jobs: Option<usize>,
    tool: &Tool,
) -> Result<i32> {
    let ctx = load(common, registry)?;
    let nodes = ctx.plan.study_nodes(study)?.to_vec();
    let lock = LockFile::read(&ctx.lock_path)?;
    let scratch = std::env::temp_dir().join(format!("flow-verify-{}", crate::host::nonce()));
    let store = Store::open(&scratch)?;
    let mut opts = RunOptions {
        cancel: tool.cancel.clone(),
        progress: terminal_bars(common),
        ..Default::default()
    };
    if let Some(j) = jobs {
        opts.jobs = j;
    }
    let report = execute(&ctx.plan, &nodes, &store, &opts);
    let _ = remove_store(&scratch);
    if report.cancelled {
        // A stop is no verdict: nodes that never ran are neither equal nor different.
        if common.json {
            println!("{}", json!({"study": study, "stopped": true}));
        } else {
            println!("verify {study}: stopped before the end; no verdict");
        }
        return Ok(130);
    }
    let mut diffs = lock_diffs(&ctx.plan, &lock, &report);
    for r in report
        .results
        .iter()
        .filter(|r| r.status != Status::Ran && r.status != Status::Cached)
    {
        diffs.push(format!(
            "{}: {:?}: {}",
            r.name,
            r.status,
            r.error
                .as_deref()
                .unwrap_or("")
                .lines()
                .next()
                .unwrap_or("")
        ));
    }
    let checked = report
        .results
        .iter()
        .filter(|r| r.outputs.is_some())
        .count();
    if common.json {
        println!(
            "{}",
            json!({"study": study, "nodes": checked, "differences": diffs, "ok": diffs.is_empty()})
        );
    } else {
        for d in &diffs {
            println!("DIFFERS {d}");
        }
        println!(
            "verify {study}: {checked} nodes recomputed from scratch, {} differences from {}",
            diffs.len(),
            ctx.lock_path.display()
        );
    }
    Ok(if diffs.is_empty() { 0 } else { 1 })
}

fn remove_store(dir: &Path) -> std::io::Result<()> {
    // Blobs are read-only; make them writable so that the tree can go.
    for (_, p) in crate::store::walk_files(dir).unwrap_or_default() {
        let _ = crate::store::make_writable(&p);
    }
    std::fs::remove_dir_all(dir)
}

/// `verify --store`: prints each problem; exit 1 when there are any.
pub fn verify_store(dir: &Path, json_out: bool) -> Result<i32> {
    let crate::maintain::StoreCheck {
        blobs,
        records,
        problems,
    } = crate::maintain::check_store(dir)?;
    if json_out {
        println!(
            "{}",
            json!({"store": dir, "blobs": blobs, "records": records, "problems": problems, "ok": problems.is_empty()})
        );
    } else {
        for p in &problems {
            println!("BAD {p}");
        }
        println!(
            "verify --store {}: {} blobs, {} records, {} problems",
            dir.display(),
            blobs,
            records,
            problems.len()
        );
    }
    Ok(if problems.is_empty() { 0 } else { 1 })
}

fn show(
    what: &str,
    common: &Common,
    dir: &Path,
    path: bool,
    out: Option<PathBuf>,
    registry: &Registry,
) -> Result<i32> {
    let store = Store::read_only(dir);
    // A blob hash?
    if what.len() >= 8
        && what.chars().all(|c| c.is_ascii_hexdigit())
        && show_blob(&store, what, path)?
    {
        return Ok(0);
    }
    let key = match store.find_key(what) {
        Ok(Some(k)) => k,
        _ => cached_key(&store, what, common, registry)?,
    };
    let rec = store
        .read_record(&key)
        .map_err(|d| anyhow::anyhow!("{d}"))?
        .context("record vanished")?;
    if path {
        for (file, e) in &rec.outputs {
            println!("{file}\t{}", store.blob_path(&e.hash).display());
        }
        return Ok(0);
    }
    let mut pictures = Vec::new();
    if let Some(stage) = registry.get(&rec.stage) {
        let files = InputFiles {
            node_name: rec.name.clone(),
            files: rec
                .outputs
                .iter()
                .map(|(f, e)| (f.clone(), store.blob_path(&e.hash)))
                .collect(),
        };
        let dir =
            out.unwrap_or_else(|| std::env::temp_dir().join(format!("flow-show-{}", &key[..12])));
        std::fs::create_dir_all(&dir)?;
        pictures = stage.show(&files, &dir)?;
        if pictures.is_empty() {
            let _ = std::fs::remove_dir(&dir);
        }
    }
    if common.json {
        let mut v = serde_json::to_value(&rec)?;
        v["pictures"] = json!(pictures);
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&rec)?);
        println!("log: {}", store.root.join(&rec.log).display());
        for p in pictures {
            println!("picture: {}", p.display());
        }
    }
    Ok(0)
}

/// `show` of the one blob whose hash starts with `prefix`: its path, or it and the nodes that
/// produced it. False when no blob or several match.
fn show_blob(store: &Store, prefix: &str, path: bool) -> Result<bool> {
    let blobs = store.list_blobs()?;
    let hits: Vec<_> = blobs
        .iter()
        .filter(|(h, _)| h.starts_with(prefix))
        .collect();
    let [(hash, p)] = hits[..] else {
        return Ok(false);
    };
    if path {
        println!("{}", p.display());
        return Ok(true);
    }
    let mut producers = Vec::new();
    for k in store.list_records()? {
        if let Ok(Some(r)) = store.read_record(&k) {
            for (file, e) in &r.outputs {
                if e.hash == *hash {
                    producers.push(json!({"node": r.name, "key": r.key, "file": file}));
                }
            }
        }
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({"blob": hash, "path": p, "produced_by": producers}))?
    );
    Ok(true)
}

/// The key of node `name` of the pipeline, if the store holds it under its current key.
fn cached_key(store: &Store, name: &str, common: &Common, registry: &Registry) -> Result<String> {
    let ctx = load(common, registry)?;
    let ix = find_node(&ctx.plan, name)?;
    let lock = LockFile::read(&ctx.lock_path)?;
    let nodes = ctx.plan.all_nodes();
    let states = resolve(&ctx.plan, &nodes, store, &lock);
    let st = &states[&ix];
    match (&st.key, &st.state) {
        (Some(k), State::Cached) => Ok(k.clone()),
        _ => bail!(
            "`{}` is not in the store ({:?}); run it first",
            st.name,
            st.state
        ),
    }
}

fn gc(common: &Common, dir: &Path, dry_run: bool, registry: &Registry) -> Result<i32> {
    let ctx = load(common, registry)?;
    let store = Store::read_only(dir);
    if !store.exists() {
        bail!("{}: no store there (nothing to collect)", dir.display());
    }
    if crate::nodelock::any_live(&store.root.join("locks")) {
        bail!(
            "another runner is working on {} (live locks in locks/): gc later",
            dir.display()
        );
    }
    let lock = LockFile::read(&ctx.lock_path)?;
    let unreached = crate::maintain::unreached(&ctx.plan, &store, &lock)?;
    let bytes = unreached.bytes();
    if dry_run {
        for (k, name) in &unreached.records {
            if common.json {
                println!("{}", json!({"record": k, "node": name}));
            } else {
                println!("record {k} {}", name.as_deref().unwrap_or("(unreadable)"));
            }
        }
        for (h, p) in &unreached.blobs {
            if common.json {
                println!("{}", json!({"blob": h, "path": p}));
            } else {
                println!("blob   {h} {}", p.display());
            }
        }
    } else {
        crate::maintain::remove(&store, &unreached);
    }
    let (records, blobs) = (unreached.records.len(), unreached.blobs.len());
    let verb = if dry_run { "would remove" } else { "removed" };
    if common.json {
        println!(
            "{}",
            json!({"dry_run": dry_run, "records": records, "blobs": blobs, "bytes": bytes})
        );
    } else {
        println!(
            "gc: {verb} {records} records and {blobs} blobs ({:.1} MiB)",
            bytes as f64 / 1048576.0
        );
    }
    Ok(0)
}
