//! Runner behaviour against hand-made DAGs of test-only stages.
//!
//! Every stage execution appends its node name to `runs.txt` in the test's directory (outside the
//! store), so a test can count exactly what ran — also across processes. Multi-process tests
//! re-execute this test binary as `npf`-like child processes (see `child_entry`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::Duration;

use anyhow::{bail, Result};
use flow::exec::{execute, RunOptions, RunReport, Status};
use flow::lock::LockFile;
use flow::{file, optional, Output, Plan, Registry, Spec, StageCtx, Store, TypedStage};
use serde::{Deserialize, Serialize};

fn record_run(ctx: &StageCtx, log: &str) {
    use std::io::Write;
    if !log.is_empty() {
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .unwrap();
        // One write per line: O_APPEND keeps a single write whole when processes and threads
        // append at once (writeln! may split a line into several writes).
        f.write_all(format!("{}\n", ctx.node_name).as_bytes())
            .unwrap();
    }
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct GenParams {
    value: i64,
    /// Does not affect the output: for early cut-off.
    note: String,
    sleep_ms: u64,
    fail: bool,
    /// Also write a file the stage does not declare.
    stray: bool,
    /// Return without writing the declared `value.txt`.
    omit_value: bool,
    /// Write half the output, then sleep (to be killed mid-write).
    hang_mid_write: bool,
    /// Work in this many 20 ms ticks, reporting progress (so that Ctrl-C can stop it).
    ticks: u64,
    log: String,
}

struct Gen;
impl TypedStage for Gen {
    type Params = GenParams;
    const NAME: &'static str = "gen";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["seed"];
    const OUTPUTS: &'static [Output] = &[file("value.txt"), optional("partial.txt")];
    fn run(&self, p: &GenParams, ctx: &mut StageCtx) -> Result<()> {
        record_run(ctx, &p.log);
        if p.stray {
            ctx.write("notes/stray.txt", b"not declared")?;
        }
        if p.omit_value {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(p.sleep_ms));
        if p.fail {
            bail!("gen was told to fail\nsecond line of the error");
        }
        let seed = ctx.input("seed")?.read_string("seed.txt")?;
        for i in 0..p.ticks {
            ctx.write("partial.txt", format!("{i}").as_bytes())?;
            std::thread::sleep(Duration::from_millis(20));
            ctx.progress(i + 1, p.ticks, "ticks")?;
        }
        if p.hang_mid_write {
            ctx.write("value.txt", b"partial")?;
            std::thread::sleep(Duration::from_secs(30));
        }
        ctx.write(
            "value.txt",
            format!("{} {}", p.value, seed.trim()).as_bytes(),
        )
    }
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct AddParams {
    k: i64,
    log: String,
    sleep_ms: u64,
}

struct Add;
impl TypedStage for Add {
    type Params = AddParams;
    const NAME: &'static str = "add";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["x"];
    const OUTPUTS: &'static [Output] = &[file("value.txt")];
    fn run(&self, p: &AddParams, ctx: &mut StageCtx) -> Result<()> {
        std::thread::sleep(Duration::from_millis(p.sleep_ms));
        add_run(ctx, &p.log, p.k, 1)
    }
}

/// `add`'s work: (x + k) · scale into `value.txt`, the run logged to `log`.
fn add_run(ctx: &mut StageCtx, log: &str, k: i64, scale: i64) -> Result<()> {
    record_run(ctx, log);
    let s = ctx.input("x")?.read_string("value.txt")?;
    let v: i64 = s.split_whitespace().next().unwrap_or("0").parse()?;
    ctx.write("value.txt", format!("{}", (v + k) * scale).as_bytes())
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct SumParams {
    n: usize,
}

/// Uses rayon inside: a float reduction in a fixed order, whatever the thread count.
struct ParSum;
impl TypedStage for ParSum {
    type Params = SumParams;
    const NAME: &'static str = "parsum";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &[];
    const OUTPUTS: &'static [Output] = &[file("sum.bin")];
    fn run(&self, p: &SumParams, ctx: &mut StageCtx) -> Result<()> {
        use rayon::prelude::*;
        let chunks: Vec<f32> = (0..64)
            .into_par_iter()
            .map(|c| {
                (0..p.n)
                    .map(|i| ((c * p.n + i) as f32 * 0.37).sin())
                    .fold(0.0f32, |a, b| a + b)
            })
            .collect();
        let total = chunks.iter().fold(0.0f32, |a, b| a + b);
        ctx.write("sum.bin", &total.to_le_bytes())
    }
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct PickParams {
    log: String,
}

/// Copies the one file of `folder` that `which.txt` names: it reads (and so is keyed by) that
/// file alone, as a scene reads only its own meshes of a shared folder.
struct Pick;
impl TypedStage for Pick {
    type Params = PickParams;
    const NAME: &'static str = "pick";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["which", "folder"];
    const OUTPUTS: &'static [Output] = &[file("value.txt")];
    fn reads(
        &self,
        slot: &str,
        inputs: &std::collections::BTreeMap<String, flow::InputFiles>,
    ) -> Option<std::collections::BTreeSet<String>> {
        if slot != "folder" {
            return None;
        }
        let name = inputs.get("which")?.read_string("which.txt").ok()?;
        Some([name.trim().to_string()].into())
    }
    fn run(&self, p: &PickParams, ctx: &mut StageCtx) -> Result<()> {
        record_run(ctx, &p.log);
        let name = ctx.input("which")?.read_string("which.txt")?;
        let folder = ctx.input("folder")?;
        if folder.files.len() != 1 {
            bail!(
                "handed {} files of the folder, not the one it reads",
                folder.files.len()
            );
        }
        let v = folder.read(name.trim())?;
        ctx.write("value.txt", &v)
    }
}

fn registry() -> Registry {
    let mut r = Registry::new();
    r.add(Gen).add(Add).add(ParSum).add(Pick);
    r
}

struct Project {
    dir: PathBuf,
}

impl Project {
    fn new(name: &str, pipeline: &str) -> Project {
        let dir = std::env::temp_dir().join(format!("flow-test-{name}-{}", std::process::id()));
        if dir.exists() {
            remove_tree(&dir);
        }
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("seed.txt"), "seed-1\n").unwrap();
        let p = Project { dir };
        p.set_pipeline(pipeline);
        p
    }
    fn log(&self) -> String {
        self.dir.join("runs.txt").display().to_string()
    }
    fn set_pipeline(&self, text: &str) {
        std::fs::write(
            self.dir.join("pipeline.ron"),
            text.replace("LOG", &self.log()),
        )
        .unwrap();
    }
    fn store(&self) -> Store {
        Store::open(&self.dir.join("artifacts")).unwrap()
    }
    fn run_with(&self, study: &str, opts: &RunOptions) -> RunReport {
        let spec = Spec::load(&self.dir.join("pipeline.ron")).unwrap();
        let plan = Plan::build(&spec, &registry()).unwrap();
        let nodes = plan.nodes_of(&[study.to_string()]).unwrap();
        let report = execute(&plan, &nodes, &self.store(), opts);
        let mut lock = LockFile::read(&self.dir.join("pipeline.lock")).unwrap();
        lock.update(&plan, &report);
        lock.write(&self.dir.join("pipeline.lock")).unwrap();
        report
    }
    fn run(&self, study: &str) -> RunReport {
        self.run_with(study, &RunOptions::default())
    }
    /// Node names that executed a stage since the last call.
    fn take_runs(&self) -> Vec<String> {
        let p = self.dir.join("runs.txt");
        let s = std::fs::read_to_string(&p).unwrap_or_default();
        let _ = std::fs::remove_file(&p);
        let mut v: Vec<String> = s.lines().map(String::from).collect();
        v.sort();
        v
    }
    fn child(&self, args: &[&str]) -> Child {
        let mut full = vec![
            "--pipeline".to_string(),
            self.dir.join("pipeline.ron").display().to_string(),
        ];
        full.splice(0..0, [args[0].to_string()]);
        full.extend(args[1..].iter().map(|s| s.to_string()));
        Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "child_entry", "--nocapture", "--test-threads=1"])
            .env("FLOW_TEST_CHILD", serde_json::to_string(&full).unwrap())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    }
}

impl Drop for Project {
    fn drop(&mut self) {
        remove_tree(&self.dir);
    }
}

fn remove_tree(dir: &Path) {
    for (_, p) in flow::store::walk_files(dir).unwrap_or_default() {
        let _ = flow::store::make_writable(&p);
    }
    let _ = std::fs::remove_dir_all(dir);
}

/// Harness for the multi-process tests: when `FLOW_TEST_CHILD` is set, this "test" is a runner
/// process taking the CLI arguments from it; otherwise it does nothing.
#[test]
fn child_entry() {
    use clap::Parser;
    #[derive(Parser)]
    struct Cli {
        #[command(subcommand)]
        cmd: flow::cli::Command,
    }
    let Ok(args) = std::env::var("FLOW_TEST_CHILD") else {
        return;
    };
    let args: Vec<String> = serde_json::from_str(&args).unwrap();
    use clap::{CommandFactory, FromArgMatches};
    let env = flow::cli::EnvVars {
        pipeline: "FLOWTEST_PIPELINE",
        lock: "FLOWTEST_LOCK",
        store: "FLOWTEST_STORE",
    };
    let matches = flow::cli::with_env(Cli::command(), env)
        .get_matches_from(std::iter::once("flow".to_string()).chain(args));
    let cli = Cli::from_arg_matches(&matches).unwrap();
    // The runner installs no signal handler: the binary does (here, the test's stand-in).
    let cancel = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = cancel.clone();
    // With ctrlc's `termination` feature (as the binary has it), SIGTERM too.
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst)).unwrap();
    let tool = flow::cli::Tool {
        name: "flowtest",
        env,
        cancel,
    };
    let code = match flow::cli::dispatch_with(cli.cmd, &registry(), &MarkReported, &tool) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e:#}");
            2
        }
    };
    std::process::exit(code);
}

/// The child's `after_run` hook: leaves `reported-STUDY` beside the pipeline (a binary writes its
/// report there).
struct MarkReported;
impl flow::cli::Hooks for MarkReported {
    fn after_run(&self, ctx: &flow::cli::Ctx, _: &Store, study: &str) -> Result<()> {
        std::fs::write(ctx.spec.dir().join(format!("reported-{study}")), "")?;
        Ok(())
    }
}

const CHAIN: &str = r#"(
  default: "s",
  sources: { "seed": "seed.txt" },
  steps: {
    "a": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 1, "log": "LOG" }),
    "b": (stage: "add", inputs: { "x": "a" }, params: { "k": 10, "log": "LOG" }),
    "c": (stage: "add", inputs: { "x": "b" }, params: { "k": 100, "log": "LOG" }),
    "d": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 7, "log": "LOG" }),
    "e": (stage: "add", inputs: { "x": "d" }, params: { "k": 1, "log": "LOG" }),
  },
  studies: { "s": (targets: ["c", "e"]) },
)"#;

#[test]
fn param_change_reruns_exactly_downstream_and_back_reruns_nothing() {
    let p = Project::new("downstream", CHAIN);
    let r = p.run("s");
    assert!(r.ok(), "{}", r.summary());
    assert_eq!(p.take_runs(), ["a", "b", "c", "d", "e"]);
    assert_eq!(
        r.count(Status::Ran),
        6,
        "five stages and the source they read, ingested"
    );

    let r = p.run("s");
    assert_eq!(r.count(Status::Ran), 0);
    assert!(p.take_runs().is_empty());

    p.set_pipeline(&CHAIN.replace("\"k\": 10", "\"k\": 20"));
    let r = p.run("s");
    assert!(r.ok());
    assert_eq!(p.take_runs(), ["b", "c"]);

    p.set_pipeline(CHAIN);
    let r = p.run("s");
    assert!(r.ok());
    assert!(
        p.take_runs().is_empty(),
        "changing the param back must hit the cache"
    );
    assert_eq!(r.count(Status::Cached), 6);
}

#[test]
fn identical_output_cuts_off_downstream() {
    let p = Project::new("cutoff", CHAIN);
    assert!(p.run("s").ok());
    p.take_runs();
    // `note` changes a's key but not its bytes: a re-runs, b and c stay cached.
    p.set_pipeline(&CHAIN.replace("\"value\": 1,", "\"value\": 1, \"note\": \"changed\","));
    let r = p.run("s");
    assert!(r.ok());
    assert_eq!(p.take_runs(), ["a"]);
}

#[test]
fn touching_a_source_reruns_nothing_but_editing_it_does() {
    let p = Project::new("mtime", CHAIN);
    assert!(p.run("s").ok());
    p.take_runs();
    let f = std::fs::File::options()
        .append(true)
        .open(p.dir.join("seed.txt"))
        .unwrap();
    f.set_modified(std::time::SystemTime::now() + Duration::from_secs(100))
        .unwrap();
    drop(f);
    assert!(p.run("s").ok());
    assert!(p.take_runs().is_empty());
    std::fs::write(p.dir.join("seed.txt"), "seed-2\n").unwrap();
    assert!(p.run("s").ok());
    // a and d read the seed and re-run; b and e re-run on their new inputs; b reads only the
    // number, so its bytes are unchanged and c is cut off.
    assert_eq!(p.take_runs(), ["a", "b", "d", "e"]);
}

#[test]
fn failing_stage_stops_dependents_only() {
    let p = Project::new(
        "failing",
        &CHAIN.replace("\"value\": 1,", "\"value\": 1, \"fail\": true,"),
    );
    let r = p.run("s");
    assert!(!r.ok());
    let st = |n: &str| {
        r.results
            .iter()
            .find(|x| x.name == n)
            .unwrap()
            .status
            .clone()
    };
    assert_eq!(st("a"), Status::Failed);
    assert_eq!(st("b"), Status::Skipped);
    assert_eq!(st("c"), Status::Skipped);
    assert_eq!(st("d"), Status::Ran);
    assert_eq!(st("e"), Status::Ran);
    let a = r.results.iter().find(|x| x.name == "a").unwrap();
    assert!(a.error.as_deref().unwrap().contains("gen was told to fail"));
    let log = std::fs::read_to_string(a.log.as_ref().unwrap()).unwrap();
    assert!(log.contains("gen was told to fail"), "log: {log}");
    assert_eq!(r.summary(), "ran 3, cached 0, failed 1, skipped 2");
    // Nothing of `a` was published.
    assert!(!LockFile::read(&p.dir.join("pipeline.lock"))
        .unwrap()
        .nodes
        .contains_key("a"));
}

#[test]
fn a_stage_that_writes_other_files_than_it_declares_fails_its_node_and_publishes_nothing() {
    for (param, want) in [
        (
            "\"stray\": true",
            "`a` wrote `notes/stray.txt`, which is not a declared output \
             (declared: value.txt, partial.txt (optional))",
        ),
        (
            "\"omit_value\": true",
            "`a` did not write the declared output `value.txt` (it wrote: nothing)",
        ),
    ] {
        let p = Project::new(
            "undeclared",
            &CHAIN.replace("\"value\": 1,", &format!("\"value\": 1, {param},")),
        );
        let r = p.run("s");
        let a = r.results.iter().find(|x| x.name == "a").unwrap();
        assert_eq!(a.status, Status::Failed, "{param}");
        assert_eq!(a.error.as_deref(), Some(want), "{param}");
        assert_eq!(
            r.summary(),
            "ran 3, cached 0, failed 1, skipped 2",
            "{param}"
        );
        let lock = LockFile::read(&p.dir.join("pipeline.lock")).unwrap();
        assert!(!lock.nodes.contains_key("a"), "{param}: a was published");
    }
}

#[test]
fn fail_fast_stops_the_rest() {
    let text = CHAIN
        .replace("\"value\": 1,", "\"value\": 1, \"fail\": true,")
        .replace("\"value\": 7,", "\"value\": 7, \"sleep_ms\": 300,");
    let p = Project::new("failfast", &text);
    let opts = RunOptions {
        fail_fast: true,
        jobs: 1,
        ..Default::default()
    };
    let r = p.run_with("s", &opts);
    assert!(!r.ok());
    assert_eq!(
        r.count(Status::Failed)
            + r.count(Status::Skipped)
            + r.count(Status::Ran)
            + r.count(Status::Cached),
        6
    );
    let stages_ran = r
        .results
        .iter()
        .filter(|x| x.status == Status::Ran && x.name != "seed")
        .count();
    assert!(stages_ran < 2, "{}", r.summary());
}

#[test]
fn corrupted_blob_is_detected_and_recomputed() {
    let p = Project::new("corrupt", CHAIN);
    let r = p.run("s");
    let b = r.results.iter().find(|x| x.name == "b").unwrap();
    let hash = b.outputs.as_ref().unwrap()["value.txt"].clone();
    let blob = p.store().blob_path(&hash);
    flow::store::make_writable(&blob).unwrap();
    std::fs::write(&blob, b"999").unwrap();
    p.take_runs();
    let r = p.run("s");
    assert!(r.ok(), "{}", r.summary());
    assert_eq!(p.take_runs(), ["b"]);
    assert_eq!(r.damaged.len(), 1, "{:?}", r.damaged);
    assert!(
        r.damaged[0].contains("b:") && r.damaged[0].contains("corrupt"),
        "{:?}",
        r.damaged
    );
    assert_eq!(std::fs::read(&blob).unwrap(), b"11");
    // A deleted blob and a garbled record too.
    std::fs::remove_file(&blob).unwrap();
    let c_key = r
        .results
        .iter()
        .find(|x| x.name == "c")
        .unwrap()
        .key
        .clone()
        .unwrap();
    std::fs::write(p.store().record_path(&c_key), "{ not json").unwrap();
    let r = p.run("s");
    assert!(r.ok());
    assert_eq!(p.take_runs(), ["b", "c"]);
    assert_eq!(r.damaged.len(), 2, "{:?}", r.damaged);
    // Regression (corruption bench): a record still valid JSON, edited outside its hashes, is
    // caught by its checksum; one that names a blob outside the store is refused.
    let rec_path = p.store().record_path(&c_key);
    flow::store::make_writable(&rec_path).unwrap();
    let text = std::fs::read_to_string(&rec_path).unwrap();
    let edited = text.replacen("\"stage\": \"add\"", "\"stage\": \"adx\"", 1);
    assert_ne!(text, edited);
    std::fs::write(&rec_path, &edited).unwrap();
    let r = p.run("s");
    assert!(r.ok());
    assert_eq!(p.take_runs(), ["c"]);
    assert!(r.damaged[0].contains("checksum"), "{:?}", r.damaged);
    let mut rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&rec_path).unwrap()).unwrap();
    rec["outputs"]["value.txt"]["hash"] = "../../../../etc/passwd".into();
    rec["checksum"] = "".into(); // as a record of an older store
    let err = flow::store::parse_record(rec.to_string().as_bytes(), &rec_path).unwrap_err();
    assert!(err.to_string().contains("not a blake3 hash"), "{err}");
}

#[test]
fn killed_mid_write_leaves_store_clean_and_next_run_recomputes() {
    let hang = CHAIN.replace("\"value\": 1,", "\"value\": 1, \"hang_mid_write\": true,");
    let p = Project::new("sigkill", &hang);
    let mut child = p.child(&["run", "s", "-j", "1"]);
    // Wait until the stage is inside its write.
    let t0 = std::time::Instant::now();
    while !p.take_runs_peek().contains(&"a".to_string()) {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "child never started a"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(100));
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let store = p.store();
    // No record names a partial output; every blob is intact.
    for k in store.list_records().unwrap() {
        let rec = store.read_record(&k).unwrap().unwrap();
        assert_ne!(rec.name, "a");
    }
    assert_eq!(flow::cli::verify_store(&store.root, true).unwrap(), 0);
    // The stale lock of the dead process is taken over, and a recomputes.
    p.set_pipeline(&hang.replace("\"hang_mid_write\": true,", "\"hang_mid_write\": false,"));
    p.take_runs();
    let r = p.run("s");
    assert!(r.ok(), "{}", r.summary());
    assert!(p.take_runs().contains(&"a".to_string()));
    // The dead process's staging directory is gone.
    let leftovers: Vec<_> = std::fs::read_dir(store.root.join("tmp")).unwrap().collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

impl Project {
    /// Sends the child one SIGINT (Ctrl-C) `settle_ms` after `started` holds for what has run.
    fn interrupt_once(&self, child: &Child, started: impl Fn(&[String]) -> bool, settle_ms: u64) {
        let t0 = std::time::Instant::now();
        while !started(&self.take_runs_peek()) {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "the child never started what it should have"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(settle_ms));
        // SAFETY: sending SIGINT to our own child process.
        unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    }
    /// Like [`Project::child`], with one environment variable set.
    fn child_env(&self, args: &[&str], var: &str, value: &Path) -> Child {
        let mut full = vec![args[0].to_string(), "--pipeline".to_string()];
        full.push(self.dir.join("pipeline.ron").display().to_string());
        full.extend(args[1..].iter().map(|s| s.to_string()));
        Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "child_entry", "--nocapture", "--test-threads=1"])
            .env("FLOW_TEST_CHILD", serde_json::to_string(&full).unwrap())
            .env(var, value)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    }
    fn take_runs_peek(&self) -> Vec<String> {
        std::fs::read_to_string(self.dir.join("runs.txt"))
            .unwrap_or_default()
            .lines()
            .map(String::from)
            .collect()
    }
}

#[test]
fn stale_lock_of_dead_process_is_taken_over() {
    let p = Project::new("stalelock", CHAIN);
    // Find a's key by a first run, then remove its record and plant a lock of a dead pid.
    let r = p.run("s");
    let key = r
        .results
        .iter()
        .find(|x| x.name == "a")
        .unwrap()
        .key
        .clone()
        .unwrap();
    let store = p.store();
    std::fs::remove_file(store.record_path(&key)).unwrap();
    let mut dead = Command::new("true").spawn().unwrap();
    let pid = dead.id();
    dead.wait().unwrap();
    std::fs::write(
        store.lock_path(&key),
        format!("{} {pid} deadbeef\n", flow::host::hostname()),
    )
    .unwrap();
    p.take_runs();
    let t0 = std::time::Instant::now();
    let r = p.run("s");
    assert!(r.ok());
    assert!(t0.elapsed() < Duration::from_secs(10));
    assert_eq!(p.take_runs(), ["a"]);
    // A lock file of garbage (no owner to check) is taken over after a second's grace, not
    // after the 60 s heartbeat timeout.
    std::fs::remove_file(store.record_path(&key)).unwrap();
    std::fs::write(store.lock_path(&key), "\0\0garbage").unwrap();
    let t0 = std::time::Instant::now();
    assert!(p.run("s").ok());
    assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", t0.elapsed());
    assert_eq!(p.take_runs(), ["a"]);
}

/// Harness for the shared-store test: when `FLOW_TEST_RECORD_WRITER` names a store, this
/// "test" writes a record's temp file as `Store::write_record` does, announces it with
/// `STORE/../ready`, waits for `STORE/../go`, then renames it into `nodes/`.
#[test]
fn record_writer_entry() {
    let Ok(root) = std::env::var("FLOW_TEST_RECORD_WRITER") else {
        return;
    };
    let store = Store::open(Path::new(&root)).unwrap();
    let tmp = store.record_temp_path("feedface");
    std::fs::write(&tmp, "{}").unwrap();
    let dir = store.root.parent().unwrap().to_path_buf();
    std::fs::write(dir.join("ready"), tmp.display().to_string()).unwrap();
    let t0 = std::time::Instant::now();
    while !dir.join("go").exists() && t0.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(20));
    }
    if let Err(e) = std::fs::rename(&tmp, store.record_path("feedface")) {
        eprintln!("rename of {} failed: {e}", tmp.display());
        std::process::exit(1);
    }
    std::process::exit(0);
}

fn namespaces_available() -> bool {
    Command::new("unshare")
        .args(["--uts", "--pid", "--fork", "true"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

/// Runs `shell` (with `$EXE` this test binary) as pid 1 of fresh UTS and PID namespaces.
fn in_namespaces(shell: &str) -> Command {
    let mut c = Command::new("unshare");
    c.args(["--uts", "--pid", "--fork", "sh", "-c", shell])
        .env("EXE", std::env::current_exe().unwrap())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    c
}

#[test]
fn a_record_being_written_on_another_host_survives_this_hosts_start_up() {
    if !namespaces_available() {
        eprintln!("skipped: `unshare --uts --pid` is not permitted here (needs root)");
        return;
    }
    let p = Project::new("hosts", CHAIN);
    let store = p.store();
    // Host A: the writer is pid 2 of its namespace (its shell is pid 1). In B's namespace pid 2
    // does not exist, so a cleaner that trusted A's pid would take A for dead.
    let writer = in_namespaces(
        "hostname npf-test-host-a && \"$EXE\" --exact record_writer_entry --nocapture & wait",
    )
    .env("FLOW_TEST_RECORD_WRITER", &store.root)
    .spawn()
    .unwrap();
    let t0 = std::time::Instant::now();
    while !p.dir.join("ready").exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "writer never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let tmp = PathBuf::from(std::fs::read_to_string(p.dir.join("ready")).unwrap());
    assert!(
        tmp.display().to_string().contains(".npf-test-host-a.2."),
        "{}",
        tmp.display()
    );
    // Host B starts a run on the same store (its start-up cleans stale temp files).
    let args = serde_json::to_string(&[
        "run",
        "--pipeline",
        &p.dir.join("pipeline.ron").display().to_string(),
        "s",
    ])
    .unwrap();
    let runner = in_namespaces(
        "hostname npf-test-host-b && exec \"$EXE\" --exact child_entry --nocapture --test-threads=1",
    )
    .env("FLOW_TEST_CHILD", args)
    .output()
    .unwrap();
    assert!(
        runner.status.success(),
        "{}",
        String::from_utf8_lossy(&runner.stderr)
    );
    assert!(
        tmp.exists(),
        "host B's start-up removed host A's record temp file"
    );
    std::fs::write(p.dir.join("go"), "").unwrap();
    let out = writer.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(store.record_path("feedface").exists());
}

#[test]
fn two_concurrent_processes_compute_each_node_once() {
    let slow = CHAIN
        .replace("\"k\": 10,", "\"k\": 10, \"sleep_ms\": 300,")
        .replace("\"k\": 1,", "\"k\": 1, \"sleep_ms\": 300,");
    let p = Project::new("concurrent", &slow);
    let c1 = p.child(&["run", "s"]);
    let c2 = p.child(&["run", "s"]);
    for c in [c1, c2] {
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    assert_eq!(
        p.take_runs(),
        ["a", "b", "c", "d", "e"],
        "every node computed exactly once"
    );
    assert_eq!(flow::cli::verify_store(&p.store().root, true).unwrap(), 0);
}

#[test]
fn same_key_same_bytes_with_one_and_two_threads() {
    let text = r#"( steps: { "p": (stage: "parsum", params: { "n": 20000 }) }, studies: { "s": (targets: ["p"]) } )"#;
    let mut hashes = Vec::new();
    for threads in [1, 2] {
        let p = Project::new(&format!("threads{threads}"), text);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let r = pool.install(|| {
            p.run_with(
                "s",
                &RunOptions {
                    jobs: threads,
                    ..Default::default()
                },
            )
        });
        let res = &r.results[0];
        hashes.push((res.key.clone().unwrap(), res.outputs.clone().unwrap()));
    }
    assert_eq!(hashes[0], hashes[1]);
}

#[test]
fn lock_verify_and_explain() {
    let p = Project::new("verify", CHAIN);
    assert!(p.run("s").ok());
    let lock = LockFile::read(&p.dir.join("pipeline.lock")).unwrap();
    assert_eq!(
        lock.nodes.keys().collect::<Vec<_>>(),
        ["a", "b", "c", "d", "e", "seed"]
    );
    let out = p.child(&["verify", "s"]).wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // Tamper with the lock: verify names the node and file.
    let text = std::fs::read_to_string(p.dir.join("pipeline.lock")).unwrap();
    let hb = &lock.nodes["b"].outputs["value.txt"];
    std::fs::write(
        p.dir.join("pipeline.lock"),
        text.replace(hb.as_str(), &"0".repeat(64)),
    )
    .unwrap();
    let out = p.child(&["verify", "s"]).wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success());
    assert!(stdout.contains("b: `value.txt` hashes to"), "{stdout}");
    // Explain: a changed param is named, with old and new values.
    std::fs::write(p.dir.join("pipeline.lock"), &text).unwrap();
    p.set_pipeline(&CHAIN.replace("\"k\": 10", "\"k\": 20"));
    let out = p.child(&["explain", "b"]).wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("param `k` changed: 10 -> 20"), "{stdout}");
    let out = p.child(&["explain", "a"]).wait_with_output().unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("would not re-run"));
    // Status sees b and c stale, the rest cached.
    let out = p
        .child(&["status", "s", "--json"])
        .wait_with_output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.lines().last().unwrap().contains("\"cached\":4"),
        "{stdout}"
    );
    assert!(
        stdout.contains("\"name\":\"b\",\"stage\":\"add\",\"state\":\"stale\""),
        "{stdout}"
    );
    // An edited source is named as the reason, with the file (it read "stage version changed").
    p.set_pipeline(CHAIN);
    std::fs::write(p.dir.join("seed.txt"), "edited").unwrap();
    let out = p.child(&["explain", "a"]).wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("source `seed`") && stdout.contains("changed: seed.txt"),
        "{stdout}"
    );
    // verify --store finds a corrupt blob.
    let blob = p.store().blob_path(&lock.nodes["c"].outputs["value.txt"]);
    flow::store::make_writable(&blob).unwrap();
    std::fs::write(&blob, "x").unwrap();
    assert_eq!(flow::cli::verify_store(&p.store().root, true).unwrap(), 1);
}

#[test]
fn variants_and_sweeps_share_upstream_nodes() {
    let text = CHAIN.replace(
        r#"studies: { "s": (targets: ["c", "e"]) },"#,
        r#"studies: {
            "s": (targets: ["c", "e"]),
            "sweep": (targets: ["c"], sweeps: [(param: "b.k", values: [10, 20, 30])]),
            "var": (targets: ["c"], variants: [(name: "big", params: { "c.k": 1000 })]),
        },"#,
    );
    let p = Project::new("sweep", &text);
    let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
    let plan = Plan::build(&spec, &registry()).unwrap();
    let names = |s: &str| {
        plan.study_nodes(s)
            .unwrap()
            .iter()
            .map(|n| plan.node(*n).name.clone())
            .collect::<Vec<_>>()
    };
    // b.k=10 is the default: that variant's nodes are the base nodes.
    let sweep = names("sweep");
    assert_eq!(sweep.len(), 1 + 1 + 3 + 3, "{sweep:?}");
    assert!(
        sweep.contains(&"b".to_string()) && sweep.contains(&"b[variant=b.k=20]".to_string()),
        "{sweep:?}"
    );
    assert!(names("var").contains(&"c[variant=big]".to_string()));
    assert!(p.run("s").ok());
    p.take_runs();
    let r = p.run("sweep");
    assert!(r.ok());
    assert_eq!(
        p.take_runs(),
        [
            "b[variant=b.k=20]",
            "b[variant=b.k=30]",
            "c[variant=b.k=20]",
            "c[variant=b.k=30]"
        ]
    );
}

fn parse_err(text: &str) -> String {
    // An absolute path (never set_current_dir: tests run in threads of one process).
    let dir = std::env::temp_dir()
        .join(format!("flow-test-bad-{}", std::process::id()))
        .join("bad");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("seed.txt"), "s").unwrap();
    let path = dir.join("pipeline.ron");
    match Spec::parse(&path, text).and_then(|s| Plan::build(&s, &registry()).map(|_| ())) {
        Ok(()) => panic!("accepted: {text}"),
        // Report positions relative to the folder, as the assertions below expect.
        Err(e) => format!("{e:#}").replace(&dir.display().to_string(), "bad"),
    }
}

#[test]
fn malformed_pipelines_get_clear_errors() {
    let ok = r#"(
  sources: { "seed": "seed.txt" },
  steps: {
    "a": (stage: "gen", inputs: { "seed": "seed" }),
    "b": (stage: "add", inputs: { "x": "a" }),
  },
  studies: { "s": (targets: ["b"]) },
)"#;
    // Syntax error, with line and column.
    let e = parse_err(&ok.replace("\"b\": (stage", "\"b\" (stage"));
    assert!(e.starts_with("bad/pipeline.ron:5:"), "{e}");
    // Unknown field of a step, listing the valid ones.
    let e = parse_err(&ok.replace("(stage: \"add\",", "(stage: \"add\", parms: {},"));
    assert!(
        e.contains("bad/pipeline.ron:5:") && e.contains("parms") && e.contains("params"),
        "{e}"
    );
    // Unknown stage name, listing the stages.
    let e = parse_err(&ok.replace("\"add\"", "\"ad\""));
    assert!(
        e.contains("unknown stage `ad`") && e.contains("add, gen, parsum") && e.contains(":5:"),
        "{e}"
    );
    // Unknown input name.
    let e = parse_err(&ok.replace("\"x\": \"a\"", "\"x\": \"z\""));
    assert!(
        e.contains("unknown step or source `z`")
            && e.contains("valid: a, b, seed")
            && e.contains(":5:"),
        "{e}"
    );
    // Wrong input slots.
    let e = parse_err(&ok.replace("\"x\": \"a\"", "\"y\": \"a\""));
    assert!(e.contains("takes inputs [x], pipeline gives [y]"), "{e}");
    // Duplicate step name.
    let e = parse_err(&ok.replace("\"b\": (stage", "\"a\": (stage"));
    assert!(
        e.contains("duplicate name `a`") && e.contains("bad/pipeline.ron:5:"),
        "{e}"
    );
    // A cycle, named in order.
    let e = parse_err(
        &ok.replace("\"seed\": \"seed\" }", "\"seed\": \"b\" }")
            .replace("(stage: \"gen\"", "(stage: \"add\"")
            .replace("\"seed\": \"b\"", "\"x\": \"b\""),
    );
    assert!(
        e.contains("cycle: a -> b -> a") || e.contains("cycle: b -> a -> b"),
        "{e}"
    );
    // Unknown param, listing the valid ones.
    let e = parse_err(&ok.replace(
        "(stage: \"add\",",
        "(stage: \"add\", params: { \"kk\": 1 },",
    ));
    assert!(
        e.contains("unknown field `kk`") && e.contains("`k`") && e.contains("step `b`"),
        "{e}"
    );
    // An unknown param in a variant points at the key on its own line and names study and
    // variant (it pointed at the step's first mention and named neither).
    let e = parse_err(&ok.replace(
        "studies: { \"s\": (targets: [\"b\"]) },",
        "studies: {\n    \"s\": (targets: [\"b\"], variants: [\n      (name: \"fine\", params: { \"b.k\": 2 }),\n      (name: \"typo\", params: { \"b.kk\": 3 }),\n    ]),\n  },",
    ));
    assert!(
        e.contains("bad/pipeline.ron:10:") && e.contains("study `s`, variant `typo`: `b.kk`"),
        "{e}"
    );
    // Wrong param type.
    let e = parse_err(&ok.replace(
        "(stage: \"add\",",
        "(stage: \"add\", params: { \"k\": \"ten\" },",
    ));
    assert!(e.contains("step `b`") && e.contains("invalid type"), "{e}");
    // Unknown target in a study, and bad override syntax.
    let e = parse_err(&ok.replace("targets: [\"b\"]", "targets: [\"q\"]"));
    assert!(
        e.contains("study `s`: unknown step `q`") && e.contains(":7:"),
        "{e}"
    );
    let e = parse_err(&ok.replace("targets: [\"b\"]", "targets: [\"b\"], params: { \"k\": 1 }"));
    assert!(e.contains("must be written `step.param`"), "{e}");
    // Unknown top-level field.
    let e = parse_err(&ok.replace("studies:", "studys:"));
    assert!(e.contains("studys") && e.contains("studies"), "{e}");
    // Missing source file.
    let e = parse_err(&ok.replace("seed.txt", "nope.txt"));
    assert!(
        e.contains("nope.txt") && e.contains("does not exist") && e.contains("study `s`"),
        "{e}"
    );
}

#[test]
fn a_cycle_made_by_a_variants_rewiring_is_an_error_naming_the_variant() {
    let text = r#"(
  sources: { "seed": "seed.txt" },
  steps: {
    "a": (stage: "gen", inputs: { "seed": "seed" }),
    "b": (stage: "add", inputs: { "x": "a" }),
    "c": (stage: "add", inputs: { "x": "b" }),
  },
  studies: { "s": (targets: ["c"], variants: [(name: "loop", inputs: { "b.x": "c" })]) },
)"#;
    // Before: the expansion recursed without end and overflowed the stack (exit 134).
    let e = parse_err(text);
    assert!(
        e.contains("study `s`, variant `loop`") && e.contains("cycle: c -> b -> c"),
        "{e}"
    );
}

#[test]
fn read_only_commands_create_no_store_and_jobs_zero_is_refused() {
    let p = Project::new("readonly", CHAIN);
    let typo = p.dir.join("artefacts-typo");
    let typo_s = typo.display().to_string();
    for args in [
        vec!["status", "s", "--store", &typo_s],
        vec!["explain", "c", "--store", &typo_s],
        vec!["show", "c", "--store", &typo_s],
        vec!["gc", "--dry-run", "--store", &typo_s],
        vec![
            "run",
            "s",
            "--executor",
            "slurm",
            "--dry-run",
            "--store",
            &typo_s,
        ],
    ] {
        let out = p.child(&args).wait_with_output().unwrap();
        // show and gc refuse (nothing there); the others succeed; none creates the store.
        let refuses = matches!(args[0], "show" | "gc");
        assert_eq!(
            out.status.success(),
            !refuses,
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(!typo.exists(), "{args:?} created {}", typo.display());
    }
    let out = p
        .child(&["run", "s", "-j", "0"])
        .wait_with_output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("at least 1"), "{err}");
}

#[test]
fn ctrl_c_stops_cleanly_and_publishes_nothing_partial() {
    let slow = CHAIN.replace("\"value\": 1,", "\"value\": 1, \"ticks\": 500,");
    let p = Project::new("ctrlc", &slow);
    let child = p.child(&["run", "s", "-j", "2"]);
    p.interrupt_once(&child, |runs| runs.contains(&"a".to_string()), 200);
    let t1 = std::time::Instant::now();
    let out = child.wait_with_output().unwrap();
    assert!(
        t1.elapsed() < Duration::from_secs(5),
        "Ctrl-C took {:?}",
        t1.elapsed()
    );
    assert_eq!(
        out.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        !p.dir.join("reported-s").exists(),
        "a stopped run wrote its study's report"
    );
    // The interrupted node is reported as cancelled, not as a failure.
    let (err, summary) = (
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout),
    );
    assert!(
        !err.contains("FAILED") && summary.contains("failed 0") && summary.contains("cancelled 1"),
        "{err}\n{summary}"
    );
    let store = p.store();
    for k in store.list_records().unwrap() {
        assert_ne!(
            store.read_record(&k).unwrap().unwrap().name,
            "a",
            "a was published though it was cancelled"
        );
    }
    assert_eq!(
        std::fs::read_dir(store.root.join("tmp")).unwrap().count(),
        0,
        "staging left behind"
    );
    assert_eq!(
        std::fs::read_dir(store.root.join("locks")).unwrap().count(),
        0,
        "locks left behind"
    );
}

const FOUR_SLOW: &str = r#"(
  default: "s",
  sources: { "seed": "seed.txt" },
  steps: {
    "p": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 1, "ticks": 50, "log": "LOG" }),
    "q": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 2, "ticks": 50, "log": "LOG" }),
    "r": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 3, "ticks": 50, "log": "LOG" }),
    "t": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 4, "ticks": 50, "log": "LOG" }),
  },
  studies: { "s": (targets: ["p", "q", "r", "t"]) },
)"#;

#[test]
fn after_ctrl_c_no_further_node_starts_and_no_report_is_written() {
    let p = Project::new("ctrlc-queue", FOUR_SLOW);
    // One worker, four ready nodes: three wait their turn when the first is interrupted.
    let child = p.child(&["run", "s", "-j", "1"]);
    p.interrupt_once(&child, |runs| !runs.is_empty(), 100);
    let out = child.wait_with_output().unwrap();
    let summary = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(130), "{summary}");
    assert_eq!(
        p.take_runs().len(),
        1,
        "nodes started after the stop: {summary}"
    );
    assert!(
        summary.contains("skipped 3") && summary.contains("cancelled 1"),
        "{summary}"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !p.dir.join("reported-s").exists()
            && err.contains("report of `s` not written: the run was stopped"),
        "{err}"
    );
    // A run to the end writes it.
    let out = p.child(&["run", "s"]).wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(p.dir.join("reported-s").exists());
    assert_eq!(p.take_runs().len(), 4);
}

#[test]
fn gc_removes_only_what_nothing_reaches() {
    let p = Project::new("gc", CHAIN);
    assert!(p.run("s").ok());
    p.set_pipeline(&CHAIN.replace("\"k\": 10", "\"k\": 20"));
    assert!(p.run("s").ok());
    let before = p.store().list_records().unwrap().len();
    let out = p
        .child(&["gc", "--dry-run", "--json"])
        .wait_with_output()
        .unwrap();
    // The child is this test binary: its harness prints around our output.
    let stdout = String::from_utf8_lossy(&out.stdout);
    let json: Vec<serde_json::Value> = stdout
        .lines()
        .filter_map(|l| l.find('{').and_then(|k| serde_json::from_str(&l[k..]).ok()))
        .collect();
    let v = json
        .iter()
        .find(|v| v.get("dry_run").is_some())
        .unwrap_or_else(|| panic!("no summary line: {stdout}"));
    assert_eq!(v["records"], 2, "{v}"); // the old b and c
                                        // The dry run lists what it would remove, as its help says.
    let listed: Vec<&str> = json.iter().filter_map(|v| v["node"].as_str()).collect();
    assert_eq!(listed.len(), 2, "{stdout}");
    assert!(listed.iter().all(|n| *n == "b" || *n == "c"), "{stdout}");
    assert_eq!(
        p.store().list_records().unwrap().len(),
        before,
        "dry run removed something"
    );
    assert!(p
        .child(&["gc"])
        .wait_with_output()
        .unwrap()
        .status
        .success());
    assert_eq!(p.store().list_records().unwrap().len(), before - 2);
    assert_eq!(flow::cli::verify_store(&p.store().root, true).unwrap(), 0);
    p.take_runs();
    let r = p.run("s");
    assert_eq!(r.count(Status::Ran), 0, "gc removed something still needed");
}

const FAILING: &str = r#"(
  default: "s",
  sources: { "seed": "seed.txt" },
  steps: {
    "a": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 1, "log": "LOG" }),
    "sib": (stage: "add", inputs: { "x": "a" }, params: { "k": 2, "log": "LOG" }),
    "bad": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 3, "fail": FAIL, "log": "LOG" }),
    "c": (stage: "add", inputs: { "x": "bad" }, params: { "k": 10, "log": "LOG" }),
    "d": (stage: "add", inputs: { "x": "c" }, params: { "k": 100, "log": "LOG" }),
  },
  studies: { "s": (targets: ["sib", "d"]) },
)"#;

/// The Slurm executor against a real cluster (`scripts/slurm-local.sh up`): one failing node's
/// dependents are cancelled (not left pending), its siblings finish, and a re-run after the fix
/// submits only what is missing. Without `sbatch` on PATH it is skipped, unless
/// FLOW_REQUIRE_SLURM=1 (as in CI), where that is a failure.
#[test]
fn slurm_failure_cancels_dependents_and_rerun_submits_only_missing() {
    let have = Command::new("sbatch").arg("--version").output().is_ok();
    if !have {
        assert!(
            std::env::var("FLOW_REQUIRE_SLURM").is_err(),
            "FLOW_REQUIRE_SLURM is set but sbatch is not on PATH"
        );
        eprintln!("skipped: no sbatch on PATH");
        return;
    }
    let p = Project::new("slurm", &FAILING.replace("FAIL", "true"));
    // The worker: this test binary as a runner process (child_entry), arguments passed as JSON.
    let worker = p.dir.join("worker.sh");
    std::fs::write(
        &worker,
        format!(
            "#!/bin/sh\nj=\"\"\nfor a in \"$@\"; do j=\"$j,\\\"$a\\\"\"; done\nFLOW_TEST_CHILD=\"[${{j#,}}]\" exec '{}' --exact child_entry --nocapture --test-threads=1\n",
            std::env::current_exe().unwrap().display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&worker, std::fs::Permissions::from_mode(0o755)).unwrap();
    let run = || {
        let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
        let plan = Plan::build(&spec, &registry()).unwrap();
        let nodes = plan.nodes_of(&["s".to_string()]).unwrap();
        let lock = LockFile::read(&p.dir.join("pipeline.lock")).unwrap();
        let o = flow::slurm::SlurmOptions {
            worker: vec![worker.display().to_string()],
            workdir: p.dir.clone(),
            pipeline: p.dir.join("pipeline.ron"),
            store: p.dir.join("artifacts"),
            wait: true,
            dry_run: false,
            poll: Duration::from_millis(200),
            progress: None,
            job_prefix: "flowtest".into(),
        };
        let cancel = std::sync::atomic::AtomicBool::new(false);
        let (report, submitted) =
            flow::slurm::run(&plan, &nodes, &p.store(), &lock, &o, &cancel).unwrap();
        let status = |n: &str| {
            report
                .results
                .iter()
                .find(|r| r.name == n)
                .map(|r| r.status.clone())
                .unwrap()
        };
        let names: Vec<String> = submitted.iter().map(|s| s.node.clone()).collect();
        (
            report.clone(),
            names,
            submitted,
            status("a"),
            status("sib"),
            status("bad"),
            status("c"),
            status("d"),
        )
    };
    let (report, names, submitted, a, sib, bad, c, d) = run();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(
        sorted,
        ["a", "bad", "c", "d", "sib"],
        "every uncached node is submitted"
    );
    assert_eq!((a, sib), (Status::Ran, Status::Ran), "{}", report.summary());
    assert_eq!(bad, Status::Failed);
    assert_eq!((c, d), (Status::Skipped, Status::Skipped));
    let failed = report.results.iter().find(|r| r.name == "bad").unwrap();
    assert!(
        failed.log.as_ref().is_some_and(|l| l.exists()),
        "{failed:?}"
    );
    // Slurm agrees: the failed job FAILED, its dependents were CANCELLED (none left pending).
    let ids: Vec<String> = submitted.iter().map(|s| s.job.clone()).collect();
    let q = Command::new("squeue")
        .args(["-h", "-t", "all", "-o", "%j|%T", "-j", &ids.join(",")])
        .output()
        .unwrap();
    let q = String::from_utf8_lossy(&q.stdout).to_string();
    for (name, state) in [
        ("flowtest:bad", "FAILED"),
        ("flowtest:c", "CANCELLED"),
        ("flowtest:d", "CANCELLED"),
        ("flowtest:sib", "COMPLETED"),
    ] {
        assert!(
            q.lines().any(|l| l == format!("{name}|{state}")),
            "{name} not {state}:\n{q}"
        );
    }
    let runs = p.take_runs();
    assert!(!runs.iter().any(|r| r == "c" || r == "d"), "{runs:?}");
    assert!(runs.iter().any(|r| r == "sib"), "{runs:?}");
    // Fix the failing node: only it and its dependents are submitted.
    p.set_pipeline(&FAILING.replace("FAIL", "false"));
    let (report, mut names, _, _, _, bad, c, d) = run();
    names.sort();
    assert_eq!(names, ["bad", "c", "d"], "{}", report.summary());
    assert_eq!((bad, c, d), (Status::Ran, Status::Ran, Status::Ran));
}

const COMMANDS: &str = r#"(
  default: "s",
  sources: { "seed": "seed.txt" },
  steps: {
    "a": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 4, "log": "LOG" }),
    "times": (
      cmd: ["sh", "tool.sh", "{in.x}", "{out}", "{params.k}", "LOG"],
      inputs: { "x": "a" },
      outputs: ["value.txt"],
      params: { "k": 3 },
    ),
    "c": (stage: "add", inputs: { "x": "times" }, params: { "k": 100, "log": "LOG" }),
  },
  studies: {
    "s": (targets: ["c"]),
    "k5": (targets: ["c"], variants: [(name: "five", params: { "times.k": 5 })]),
  },
)"#;

/// Multiplies `IN/value.txt` by K into `OUT/value.txt`, appending its name to LOG.
const TOOL: &str = r#"set -e
v=$(cut -d' ' -f1 "$1/value.txt")
echo times >> "$4"
echo "$((v * $3))" > "$2/value.txt"
echo "computed $((v * $3))"
echo "home=${HOME:-unset}" >&2
"#;

impl Project {
    fn value_of(&self, r: &RunReport, name: &str) -> String {
        let res = r.results.iter().find(|x| x.name == name).unwrap();
        let hash = &res.outputs.as_ref().unwrap()["value.txt"];
        std::fs::read_to_string(self.store().blob_path(hash)).unwrap()
    }
    fn error_of(&self, r: &RunReport, name: &str) -> String {
        let res = r.results.iter().find(|x| x.name == name).unwrap();
        res.error.clone().unwrap_or_default()
    }
}

#[test]
fn a_command_step_is_keyed_by_its_params_and_code_and_feeds_built_in_stages() {
    let p = Project::new("commands", COMMANDS);
    std::fs::write(p.dir.join("tool.sh"), TOOL).unwrap();
    let r = p.run("s");
    assert!(r.ok(), "{}: {}", r.summary(), p.error_of(&r, "times"));
    assert_eq!(p.take_runs(), ["a", "c", "times"]);
    assert_eq!(p.value_of(&r, "times").trim(), "12");
    assert_eq!(p.value_of(&r, "c"), "112");
    // Its stdout and stderr are in the node log; HOME was not passed (not in `env`).
    let times = r.results.iter().find(|x| x.name == "times").unwrap();
    let store = p.store();
    let log_path = store.root.join(store.log_rel(times.key.as_ref().unwrap()));
    let log = std::fs::read_to_string(log_path).unwrap();
    assert!(log.contains("stdout: computed 12"), "{log}");
    assert!(log.contains("stderr: home=unset"), "{log}");

    assert_eq!(
        p.run("s").count(Status::Ran),
        0,
        "nothing changed, nothing runs"
    );
    // A param from a variant: the command and what reads it run again, upstream does not.
    let r = p.run("k5");
    assert_eq!(p.take_runs(), ["c[variant=five]", "times"]);
    assert_eq!(p.value_of(&r, "c[variant=five]"), "120");
    // An edit of the script that keeps its output: it runs, and early cut-off stops there.
    std::fs::write(p.dir.join("tool.sh"), format!("# multiplies\n{TOOL}")).unwrap();
    assert!(p.run("s").ok());
    assert_eq!(p.take_runs(), ["times"]);
    assert_eq!(flow::cli::verify_store(&p.store().root, true).unwrap(), 0);
}

#[test]
fn a_command_that_fails_or_writes_other_files_than_declared_fails_its_node_only() {
    let p = Project::new("commands-bad", COMMANDS);
    let cases = [
        ("echo boom >&2; exit 3", "exit status: 3"),
        ("true", "did not write the declared output `value.txt`"),
        (
            "echo 1 > \"$2/value.txt\"; echo 2 > \"$2/extra.txt\"",
            "wrote `extra.txt`, which is not a declared output",
        ),
    ];
    for (script, want) in cases {
        std::fs::write(p.dir.join("tool.sh"), script).unwrap();
        let r = p.run("s");
        let err = p.error_of(&r, "times");
        assert!(err.contains(want), "{script}: {err}");
        let c = r.results.iter().find(|x| x.name == "c").unwrap();
        assert_eq!(c.status, Status::Skipped);
    }
    std::fs::write(p.dir.join("tool.sh"), "echo boom >&2; exit 3").unwrap();
    let r = p.run("s");
    assert!(
        p.error_of(&r, "times").ends_with("stderr ends:\nboom"),
        "{}",
        p.error_of(&r, "times")
    );
    assert_eq!(flow::cli::verify_store(&p.store().root, true).unwrap(), 0);
}

#[test]
fn command_steps_with_bad_declarations_are_refused_when_the_plan_is_built() {
    let step = |body: &str| {
        format!(
            r#"( sources: {{ "seed": "seed.txt" }}, steps: {{ "a": (stage: "gen", inputs: {{ "seed": "seed" }}), "t": ({body}) }}, studies: {{ "s": (targets: ["t"]) }} )"#
        )
    };
    let cases = [
        (
            step(r#"cmd: ["sh", "{in.y}"], inputs: { "x": "a" }, outputs: ["o"]"#),
            "command step `t`: `{in.y}` in `{in.y}`: the step has no input `y` (inputs: x)",
        ),
        (
            step(r#"cmd: ["sh", "{params.k}"], inputs: { "x": "a" }, outputs: ["o"]"#),
            "the step declares no param `k`",
        ),
        (
            step(r#"cmd: ["sh", "{input.x}"], inputs: { "x": "a" }, outputs: ["o"]"#),
            "is not a placeholder (valid: {out}, {in.SLOT}, {params.NAME}",
        ),
        (
            step(r#"cmd: ["sh"], inputs: { "x": "a" }"#),
            "must declare its `outputs`",
        ),
        (
            step(r#"cmd: ["sh"], inputs: { "x": "a" }, outputs: ["../o"]"#),
            "output `../o` must be a relative path inside {out}",
        ),
        (
            step(r#"cmd: ["sh"], inputs: { "x": "a" }, outputs: ["o"], code: ["missing.py"]"#),
            "code file `missing.py` is not a file under",
        ),
        (
            step(r#"stage: "add", cmd: ["sh"], inputs: { "x": "a" }, outputs: ["o"]"#),
            "has both `stage: \"add\"` and `cmd`",
        ),
        (
            step(r#"stage: "add", inputs: { "x": "a" }, outputs: ["o"]"#),
            "`outputs` belongs to command steps",
        ),
    ];
    for (text, want) in cases {
        let e = parse_err(&text);
        assert!(e.contains(want), "{text}\n  gave: {e}\n  want: {want}");
        assert!(e.starts_with("bad/pipeline.ron:1:"), "{e}");
    }
    // A variant's override of a param the command does not declare names study and key.
    let text = COMMANDS.replace("\"times.k\": 5", "\"times.kk\": 5");
    let e = parse_err(&text);
    assert!(
        e.contains("study `k5`, variant `five`: `times.kk`: command step `times` declares no param `kk` (params: k)"),
        "{e}"
    );
}

#[test]
fn the_runner_names_no_binary_of_its_own() {
    // Names, environment variables and Slurm job names come from the calling tool (`cli::Tool`).
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    for (rel, path) in flow::store::walk_files(&src).unwrap() {
        let text = std::fs::read_to_string(path).unwrap().to_lowercase();
        assert!(!text.contains("npf"), "crates/flow/src/{rel} names npf");
    }
}

#[test]
fn run_json_streams_each_nodes_line_as_it_finishes() {
    let slow = CHAIN.replace("\"k\": 100,", "\"k\": 100, \"sleep_ms\": 2500,");
    let p = Project::new("stream", &slow);
    let t0 = std::time::Instant::now();
    let mut c = p.child(&["run", "s", "--json", "-j", "1"]);
    // The test harness prints its own words around the runner's JSON ("running 1 test", and
    // "test child_entry ... " before the first line).
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(c.stdout.take().unwrap()))
        .filter_map(|l| {
            let l = l.unwrap();
            l.find('{').map(|i| l[i..].to_string())
        });
    let first: serde_json::Value = serde_json::from_str(&lines.next().unwrap()).unwrap();
    assert!(first["name"].is_string(), "{first}");
    assert!(
        t0.elapsed() < Duration::from_millis(2000),
        "the first node's line came after {:?}: not before `c` (2.5 s) finished",
        t0.elapsed()
    );
    let rest: Vec<String> = lines.collect();
    assert!(c.wait().unwrap().success());
    // One line per node (5 steps and the source), then the summary.
    assert_eq!(rest.len(), 6, "first {first}, then {rest:?}");
    assert_eq!(first["name"], "seed", "in the order they finished");
    let summary: serde_json::Value = serde_json::from_str(rest.last().unwrap()).unwrap();
    assert_eq!(summary["ran"], 6, "five steps and the source, ingested");
}

const PICK: &str = r#"(
  default: "s",
  sources: { "which": "which.txt", "folder": "folder" },
  steps: {
    "pick": (stage: "pick", inputs: { "which": "which", "folder": "folder" }, params: { "log": "LOG" }),
    "next": (stage: "add", inputs: { "x": "pick" }, params: { "k": 1, "log": "LOG" }),
  },
  studies: { "s": (targets: ["next"]) },
)"#;

#[test]
fn a_file_no_stage_reads_in_a_source_folder_changes_no_key_and_a_locked_run_passes() {
    let p = Project::new("pick", PICK);
    std::fs::write(p.dir.join("which.txt"), "used.txt\n").unwrap();
    std::fs::create_dir_all(p.dir.join("folder")).unwrap();
    std::fs::write(p.dir.join("folder/used.txt"), "41").unwrap();
    std::fs::write(p.dir.join("folder/other.txt"), "7").unwrap();
    let r = p.run("s");
    assert!(r.ok(), "{}", r.summary());
    assert_eq!(p.take_runs(), ["next", "pick"]);
    let key_of = |r: &RunReport| {
        r.results
            .iter()
            .find(|x| x.name == "pick")
            .and_then(|x| x.key.clone())
            .unwrap()
    };
    let first = key_of(&r);
    // A new file in the folder: the folder is ingested again, no stage runs, the key holds.
    std::fs::write(p.dir.join("folder/unused.txt"), "x").unwrap();
    let out = p
        .child(&["status", "s", "--json"])
        .wait_with_output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        !stdout.contains("\"pending\""),
        "nothing waits on the folder: {stdout}"
    );
    let out = p
        .child(&["run", "s", "--locked"])
        .wait_with_output()
        .unwrap();
    assert!(
        out.status.success(),
        "--locked refused an unused file: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        p.take_runs().is_empty(),
        "a stage ran for a file it does not read"
    );
    assert_eq!(key_of(&p.run("s")), first);
    // The file it reads, edited: it runs again, and so does what reads it.
    std::fs::write(p.dir.join("folder/used.txt"), "42").unwrap();
    let r = p.run("s");
    assert_eq!(p.take_runs(), ["next", "pick"]);
    assert_ne!(key_of(&r), first);
    let out = p.child(&["explain", "next"]).wait_with_output().unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("unchanged since the lock"));
}

#[test]
fn explain_names_the_edited_source_and_file_however_far_upstream() {
    let p = Project::new("explain-deep", CHAIN);
    assert!(p.run("s").ok());
    std::fs::write(p.dir.join("seed.txt"), "edited\n").unwrap();
    // c is two steps below a, which reads the edited source.
    let out = p.child(&["explain", "c"]).wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("input `x` (b) is not computed yet")
            && stdout.contains("input `x` (a) is not computed yet")
            && stdout.contains("source `seed`")
            && stdout.contains("changed: seed.txt"),
        "{stdout}"
    );
    assert!(!stdout.contains("stage version changed"), "{stdout}");
    // The source itself.
    let out = p.child(&["explain", "seed"]).wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("changed: seed.txt") && !stdout.contains("version"),
        "{stdout}"
    );
}

#[test]
fn status_says_when_a_cached_node_is_stale_against_the_lock() {
    let p = Project::new("status-lock", CHAIN);
    assert!(p.run("s").ok());
    let text = std::fs::read_to_string(p.dir.join("pipeline.lock")).unwrap();
    // k = 20 computed and then the lock put back: b and c are cached under keys the lock lacks.
    p.set_pipeline(&CHAIN.replace("\"k\": 10", "\"k\": 20"));
    assert!(p.run("s").ok());
    std::fs::write(p.dir.join("pipeline.lock"), &text).unwrap();
    let out = p.child(&["status", "s"]).wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let b = stdout
        .lines()
        .find(|l| l.ends_with("stale against") || l.contains("  b  "))
        .unwrap_or("");
    assert!(
        b.starts_with("cached") && b.contains("stale against"),
        "{stdout}"
    );
    assert!(
        stdout.contains("2 of the cached are stale against the lock"),
        "{stdout}"
    );
    let out = p
        .child(&["status", "s", "--json"])
        .wait_with_output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("\"matches_lock\":false"), "{stdout}");
    assert!(stdout.contains("\"cached_off_lock\":2"), "{stdout}");
}

#[test]
fn verify_of_a_study_with_the_store_variable_set_recomputes_the_study() {
    let p = Project::new("verify-env", CHAIN);
    assert!(p.run("s").ok());
    let out = p
        .child_env(&["verify", "s"], "FLOWTEST_STORE", &p.dir.join("artifacts"))
        .wait_with_output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("0 differences"), "{stdout}{stderr}");
    // A bare --store checks the store the variable names.
    let out = p
        .child_env(
            &["verify", "--store"],
            "FLOWTEST_STORE",
            &p.dir.join("artifacts"),
        )
        .wait_with_output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("0 problems"),
        "{stdout}"
    );
}

#[test]
fn an_interrupted_verify_is_a_stop_without_a_verdict() {
    let slow = CHAIN.replace("\"value\": 1,", "\"value\": 1, \"ticks\": 500,");
    let p = Project::new("verify-stop", &slow);
    assert!(p.run("s").ok());
    p.take_runs();
    let child = p.child(&["verify", "s", "-j", "2"]);
    p.interrupt_once(&child, |runs| runs.contains(&"a".to_string()), 200);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(130), "{stdout}");
    assert!(
        stdout.contains("stopped")
            && !stdout.contains("DIFFERS")
            && !stdout.contains("differences"),
        "{stdout}"
    );
}

const SPAWNER: &str = r#"(
  default: "s",
  sources: { "seed": "seed.txt" },
  steps: {
    "a": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 4, "log": "LOG" }),
    "spawn": (
      cmd: ["sh", "spawn.sh", "{in.x}", "{out}"],
      inputs: { "x": "a" },
      outputs: ["value.txt"],
    ),
  },
  studies: { "s": (targets: ["spawn"]) },
)"#;

#[test]
fn sigterm_stops_like_ctrl_c_and_kills_a_command_steps_whole_process_group() {
    let p = Project::new("sigterm", SPAWNER);
    let pidfile = p.dir.join("grandchild.pid");
    // A grandchild in the background, then a long wait: a stop must end both.
    std::fs::write(
        p.dir.join("spawn.sh"),
        format!("sleep 300 &\necho $! > {}\nsleep 300\n", pidfile.display()),
    )
    .unwrap();
    let child = p.child(&["run", "s"]);
    let t0 = std::time::Instant::now();
    while !pidfile.exists() || std::fs::read_to_string(&pidfile).unwrap().trim().is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the command never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let grandchild: i32 = std::fs::read_to_string(&pidfile)
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    // SAFETY: signalling our own child process.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(130),
        "SIGTERM was not a graceful stop: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let alive = |pid: i32| {
        // A zombie is dead too: ask /proc for its state.
        std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .map(|s| !s.contains(") Z "))
            .unwrap_or(false)
    };
    let t1 = std::time::Instant::now();
    while alive(grandchild) && t1.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        !alive(grandchild),
        "the command's background process outlived the stop"
    );
    let store = p.store();
    assert_eq!(
        std::fs::read_dir(store.root.join("tmp")).unwrap().count(),
        0,
        "staging left"
    );
    assert_eq!(
        std::fs::read_dir(store.root.join("locks")).unwrap().count(),
        0,
        "locks left"
    );
}

#[test]
fn results_refuse_a_damaged_blob_naming_the_node_and_the_file() {
    let p = Project::new("results-damage", CHAIN);
    let r = p.run("s");
    assert!(r.ok());
    let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
    let plan = Plan::build(&spec, &registry()).unwrap();
    let lock = LockFile::read(&p.dir.join("pipeline.lock")).unwrap();
    let store = p.store();
    let c = plan.find("c").unwrap();
    let res = flow::results::Results::open(&plan, &store, &lock, "s").unwrap();
    assert!(res.get(c).unwrap().is_some());
    // One byte of c's output changed (111 -> 112): a reader that did not re-hash would publish it.
    let blob = store.blob_path(&lock.nodes["c"].outputs["value.txt"]);
    flow::store::make_writable(&blob).unwrap();
    std::fs::write(&blob, "112 seed-1").unwrap();
    let res = flow::results::Results::open(&plan, &store, &lock, "s").unwrap();
    let err = res
        .get(c)
        .err()
        .map(|e| format!("{e:#}"))
        .unwrap_or_default();
    assert!(err.contains("`c`") && err.contains("value.txt"), "{err}");
    assert!(res.get_verified(c).is_err());
    // b is intact and still reads.
    assert!(res.get(plan.find("b").unwrap()).unwrap().is_some());
}

#[test]
fn a_studys_own_bad_param_is_blamed_on_the_study_and_unusable_variant_names_are_refused() {
    let text = |params: &str, name: &str| {
        format!(
            r#"(
  sources: {{ "seed": "seed.txt" }},
  steps: {{ "a": (stage: "gen", inputs: {{ "seed": "seed" }}) }},
  studies: {{ "s": (targets: ["a"], params: {{ {params} }},
    variants: [(name: {name:?}), (name: "noisy", params: {{ "a.value": 2 }})]) }},
)"#
        )
    };
    let e = parse_err(&text(r#""a.vlaue": 1"#, "clean"));
    assert!(
        e.contains("study `s`, its params: `a.vlaue`") && !e.contains("variant `clean`"),
        "{e}"
    );
    assert!(
        e.contains("bad/pipeline.ron:4:"),
        "points at the study params: {e}"
    );
    // The variant's own override is still the variant's.
    let e = parse_err(&text("", "clean").replace("\"a.value\": 2", "\"a.vlue\": 2"));
    assert!(e.contains("variant `noisy`: `a.vlue`"), "{e}");
    for bad in ["", " ", "a]b", "a[b", "two\nlines", "tab\there"] {
        let e = parse_err(&text("", bad));
        assert!(e.contains("study `s`: variant name"), "{bad:?}: {e}");
    }
    // A missing code file of a pipeline in the working directory names the folder as `.`.
    let spec = Spec::parse(
        Path::new("pipeline.ron"),
        r#"(
  steps: { "t": (cmd: ["sh", "nope.sh"], code: ["nope-npf-test.sh"], outputs: ["x"]) },
  studies: { "s": (targets: ["t"]) },
)"#,
    )
    .unwrap();
    let e = format!("{:#}", Plan::build(&spec, &registry()).err().unwrap());
    assert!(e.contains("is not a file under . ("), "{e}");
}

#[test]
fn two_hosts_with_the_same_pid_run_one_study_on_a_shared_store_at_once() {
    if !namespaces_available() {
        eprintln!("skipped: `unshare --uts --pid` is not permitted here (needs root)");
        return;
    }
    let slow = CHAIN
        .replace("\"k\": 10,", "\"k\": 10, \"sleep_ms\": 200,")
        .replace("\"k\": 1,", "\"k\": 1, \"sleep_ms\": 200,");
    let p = Project::new("two-hosts", &slow);
    let args = serde_json::to_string(&[
        "run",
        "--pipeline",
        &p.dir.join("pipeline.ron").display().to_string(),
        "s",
    ])
    .unwrap();
    // `exec`: each runner is pid 1 of its own namespace, so the two share a pid; only the
    // host tells their temp files, locks and lock-file writes apart.
    let hosts: Vec<Child> = ["a", "b"]
        .iter()
        .map(|h| {
            in_namespaces(&format!(
                "hostname npf-test-shared-{h} && exec \"$EXE\" --exact child_entry --nocapture --test-threads=1"
            ))
            .env("FLOW_TEST_CHILD", &args)
            .spawn()
            .unwrap()
        })
        .collect();
    for c in hosts {
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    assert_eq!(
        p.take_runs(),
        ["a", "b", "c", "d", "e"],
        "each node once over both hosts"
    );
    let store = p.store();
    assert_eq!(flow::cli::verify_store(&store.root, true).unwrap(), 0);
    assert_eq!(
        std::fs::read_dir(store.root.join("tmp")).unwrap().count(),
        0,
        "temp files left"
    );
    let lock = LockFile::read(&p.dir.join("pipeline.lock")).unwrap();
    assert_eq!(lock.nodes.len(), 6, "the lock file is whole");
    let stray: Vec<_> = std::fs::read_dir(&p.dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp."))
        .collect();
    assert!(stray.is_empty(), "lock-file temp files left: {stray:?}");
}

/// a (100 ms) feeds b (300 ms) and c (50 ms); d (30 ms) stands alone.
const TIMED: &str = r#"(
  default: "s",
  sources: { "seed": "seed.txt" },
  steps: {
    "a": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 1, "sleep_ms": 100 }),
    "b": (stage: "add", inputs: { "x": "a" }, params: { "k": 10, "sleep_ms": 300 }),
    "c": (stage: "add", inputs: { "x": "a" }, params: { "k": 20, "sleep_ms": 50 }),
    "d": (stage: "gen", inputs: { "seed": "seed" }, params: { "value": 7, "sleep_ms": 10 }),
  },
  studies: { "s": (targets: ["b", "c", "d"]) },
)"#;

#[test]
fn timings_name_the_critical_path_and_the_slowest_nodes_of_a_hand_made_dag() {
    use flow::timings::Timings;
    let p = Project::new("timings", TIMED);
    let opts = RunOptions {
        jobs: 2,
        ..Default::default()
    };
    let r = p.run_with("s", &opts);
    assert!(r.ok(), "{}", r.summary());
    let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
    let plan = Plan::build(&spec, &registry()).unwrap();
    let t = Timings::of(&plan, &r);
    assert_eq!(t.critical_path, ["seed", "a", "b"]);
    assert!(
        t.critical_ms >= 400.0 && t.critical_ms < t.wall_ms + 1.0,
        "{t:?}"
    );
    // The source's ingest is timed too, but how long it takes is the machine's, not the
    // fixture's: the stages' order is what the sleeps fix.
    let slow: Vec<&str> = t.slowest(5).iter().map(|n| n.name.as_str()).collect();
    let stages: Vec<&str> = slow.iter().copied().filter(|&n| n != "seed").collect();
    assert_eq!(stages, ["b", "a", "c", "d"], "{slow:?}");
    let at = |name: &str| t.nodes.iter().find(|n| n.name == name).unwrap();
    // b and c wait for a and start after it ends; with two workers they run side by side.
    assert!(at("b").start_ms >= at("a").start_ms + at("a").wall_ms - 1.0);
    assert!((at("b").start_ms - at("c").start_ms).abs() < 50.0, "{t:?}");
    assert!(at("b").critical && !at("c").critical && !at("d").critical);
    // Sleeping nodes use next to no CPU time, and none is made up.
    assert!(
        t.nodes.iter().all(|n| n.cpu_ms >= 0.0 && n.threads < 1.0),
        "{t:?}"
    );
    assert!(t.nodes.iter().map(|n| n.cpu_ms).sum::<f64>() <= t.cpu_ms + 1e-6);

    // A second run is all cached: nothing is slow, and the page still draws.
    let r = p.run_with("s", &opts);
    let t = Timings::of(&plan, &r);
    assert!(t.slowest(5).is_empty() && t.summary(5).is_empty());
    t.write(&p.dir.join("timings"), "s").unwrap();
    let page = std::fs::read_to_string(p.dir.join("timings/timings.html")).unwrap();
    assert!(page.contains("<svg") && page.contains("0 nodes ran"));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(p.dir.join("timings/timings.json")).unwrap())
            .unwrap();
    assert_eq!(json["nodes"].as_array().unwrap().len(), 5);
}

/// `add` as it would be with a field added after keys were made: `scale` multiplies the sum,
/// 2 by default, and at 1 (what `add` computed before it) the key leaves it out.
#[derive(Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct ScaledAddParams {
    k: i64,
    log: String,
    sleep_ms: u64,
    scale: i64,
}
impl Default for ScaledAddParams {
    fn default() -> Self {
        ScaledAddParams {
            k: 0,
            log: String::new(),
            sleep_ms: 0,
            scale: 2,
        }
    }
}

struct ScaledAdd;
impl TypedStage for ScaledAdd {
    type Params = ScaledAddParams;
    const NAME: &'static str = "add";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["x"];
    const OUTPUTS: &'static [Output] = &[file("value.txt")];
    fn key_omits(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![("scale", serde_json::json!(1))]
    }
    fn run(&self, p: &ScaledAddParams, ctx: &mut StageCtx) -> Result<()> {
        add_run(ctx, &p.log, p.k, p.scale)
    }
}

#[test]
fn a_field_added_at_its_old_value_keeps_every_key_and_the_stage_gets_it_whole() {
    let p = Project::new("key-omits", CHAIN);
    assert!(p.run("s").ok());
    let old = LockFile::read(&p.dir.join("pipeline.lock")).unwrap();
    let mut scaled = Registry::new();
    scaled.add(Gen).add(ScaledAdd).add(ParSum).add(Pick);
    let plan_of = |text: &str| {
        p.set_pipeline(text);
        let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
        Plan::build(&spec, &scaled).unwrap()
    };
    // At its old value, in a fresh store: every key is the lock's, and the stage ran with
    // scale 1 (its default is 2), so every output is the lock's too.
    let at_old = ["10", "100", "1"].iter().fold(CHAIN.to_string(), |t, k| {
        t.replace(
            &format!("\"k\": {k}, \"log\": \"LOG\" }}"),
            &format!("\"k\": {k}, \"log\": \"LOG\", \"scale\": 1 }}"),
        )
    });
    assert_eq!(at_old.matches("\"scale\": 1").count(), 3);
    let plan = plan_of(&at_old);
    let fresh = Store::open(&p.dir.join("fresh")).unwrap();
    let report = execute(
        &plan,
        &plan.nodes_of(&["s".into()]).unwrap(),
        &fresh,
        &RunOptions::default(),
    );
    assert!(report.ok(), "{}", report.summary());
    for r in &report.results {
        let e = &old.nodes[&r.name];
        assert_eq!(r.key.as_ref(), Some(&e.key), "{}: key", r.name);
        assert_eq!(r.outputs.as_ref(), Some(&e.outputs), "{}: outputs", r.name);
    }
    // At the new default the key is new and so are the bytes.
    let plan = plan_of(CHAIN);
    let report = execute(
        &plan,
        &plan.nodes_of(&["s".into()]).unwrap(),
        &fresh,
        &RunOptions::default(),
    );
    let b = report.results.iter().find(|r| r.name == "b").unwrap();
    assert_ne!(b.key.as_ref(), Some(&old.nodes["b"].key));
    assert_ne!(b.outputs.as_ref(), Some(&old.nodes["b"].outputs));
}

/// `add` as it would be with `sleep_ms`, which changes no output, removed from its params.
#[derive(Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct NarrowAddParams {
    k: i64,
    log: String,
}

struct NarrowAdd;
impl TypedStage for NarrowAdd {
    type Params = NarrowAddParams;
    const NAME: &'static str = "add";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["x"];
    const OUTPUTS: &'static [Output] = &[file("value.txt")];
    fn key_retired(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![("sleep_ms", serde_json::json!(0))]
    }
    fn run(&self, p: &NarrowAddParams, ctx: &mut StageCtx) -> Result<()> {
        add_run(ctx, &p.log, p.k, 1)
    }
}

#[test]
fn a_field_removed_that_the_stage_never_read_keeps_every_key_and_is_refused_if_set() {
    let p = Project::new("key-retired", CHAIN);
    assert!(p.run("s").ok());
    let old = LockFile::read(&p.dir.join("pipeline.lock")).unwrap();
    let mut narrow = Registry::new();
    narrow.add(Gen).add(NarrowAdd).add(ParSum).add(Pick);
    let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
    let plan = Plan::build(&spec, &narrow).unwrap();
    // A fresh store: every key and every output is the lock's.
    let fresh = Store::open(&p.dir.join("fresh")).unwrap();
    let report = execute(
        &plan,
        &plan.nodes_of(&["s".into()]).unwrap(),
        &fresh,
        &RunOptions::default(),
    );
    assert!(report.ok(), "{}", report.summary());
    assert_eq!(report.results.len(), old.nodes.len());
    for r in &report.results {
        let e = &old.nodes[&r.name];
        assert_eq!(r.key.as_ref(), Some(&e.key), "{}: key", r.name);
        assert_eq!(r.outputs.as_ref(), Some(&e.outputs), "{}: outputs", r.name);
    }
    // The field is gone from the params: setting it is an error naming it.
    p.set_pipeline(&CHAIN.replace("\"k\": 10,", "\"k\": 10, \"sleep_ms\": 5,"));
    let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
    let err = match Plan::build(&spec, &narrow) {
        Ok(_) => panic!("a removed field set in the pipeline was accepted"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("sleep_ms"), "{err}");
}

#[test]
fn status_keys_what_the_store_lacks_by_the_lock_and_locked_fails_on_a_change() {
    let p = Project::new("status-through-lock", CHAIN);
    assert!(p.run("s").ok());
    remove_tree(&p.dir.join("artifacts"));
    let status = |args: &[&str]| {
        let out = p.child(args).wait_with_output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).to_string();
        (out.status.code(), stdout)
    };
    // No store: every node is keyed (by the lock's outputs upstream) and matches the lock.
    let (code, out) = status(&["status", "--all", "--locked", "--json"]);
    assert_eq!(code, Some(0), "{out}");
    let nodes: Vec<serde_json::Value> = out
        .lines()
        // The harness's own words may precede the first line.
        .filter_map(|l| l.find('{').map(|i| &l[i..]))
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|v: &serde_json::Value| v.get("name").is_some())
        .collect();
    assert_eq!(nodes.len(), 6, "{out}");
    assert!(nodes.iter().all(|n| n["matches_lock"] == true), "{out}");
    // b's param changed: b is stale, c (below it) cannot be keyed, and --locked fails.
    p.set_pipeline(&CHAIN.replace("\"k\": 10", "\"k\": 20"));
    let out = p
        .child(&["status", "--all", "--locked"])
        .wait_with_output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    // The failure names the nodes off the lock.
    assert!(stderr.contains("2 of 6 nodes are not keyed as"), "{stderr}");
    assert!(
        stderr.contains(": b, c;") || stderr.contains(": c, b;"),
        "{stderr}"
    );
    let out = String::from_utf8_lossy(&out.stdout).to_string();
    let state = |name: &str| {
        let line = out
            .lines()
            .find(|l| l.ends_with(&format!("  {name}")))
            .unwrap_or("");
        line.split_whitespace().next().unwrap_or("").to_string()
    };
    assert_eq!(
        (state("b"), state("c"), state("e")),
        ("stale".into(), "pending".into(), "missing".into()),
        "{out}"
    );
}

/// A stage with a nested param, for how studies, presets and rows merge a `step.param` value.
#[derive(Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct NestParams {
    inner: Inner,
}
#[derive(Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct Inner {
    a: i64,
    b: i64,
    c: i64,
}
struct Nest;
impl TypedStage for Nest {
    type Params = NestParams;
    const NAME: &'static str = "nest";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &[];
    const OUTPUTS: &'static [Output] = &[file("value.txt")];
    fn run(&self, p: &NestParams, ctx: &mut StageCtx) -> Result<()> {
        let i = &p.inner;
        ctx.write("value.txt", format!("{} {} {}", i.a, i.b, i.c).as_bytes())
    }
}

#[test]
fn a_rows_params_merge_field_by_field_over_its_presets_and_its_studys() {
    let text = r#"(
      steps: { "n": (stage: "nest", params: { "inner": { "c": 3 } }) },
      presets: { "old": (params: { "n.inner": { "b": 20, "c": 30 } }) },
      studies: {
        "s": (targets: ["n"], params: { "n.inner": { "a": 1 } }, variants: [
          (name: "plain"),
          (name: "row", params: { "n.inner": { "b": 2 } }),
          (name: "preset", presets: ["old"], params: { "n.inner": { "c": 300 } }),
        ]),
      },
    )"#;
    let p = Project::new("merge", text);
    let spec = Spec::load(&p.dir.join("pipeline.ron")).unwrap();
    let mut reg = Registry::new();
    reg.add(Nest);
    let plan = Plan::build(&spec, &reg).unwrap();
    let inner = |name: &str| {
        let ix = plan.find(name).unwrap_or_else(|| panic!("no node {name}"));
        plan.node(ix).params["inner"].clone()
    };
    // The step's own, the study's, the preset's, the row's: each over the one before, field by field.
    assert_eq!(
        inner("n[variant=plain]"),
        serde_json::json!({"a": 1, "b": 0, "c": 3})
    );
    assert_eq!(
        inner("n[variant=row]"),
        serde_json::json!({"a": 1, "b": 2, "c": 3})
    );
    assert_eq!(
        inner("n[variant=preset]"),
        serde_json::json!({"a": 1, "b": 20, "c": 300})
    );
}
