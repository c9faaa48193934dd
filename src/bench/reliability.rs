//! The reliability benches (`npf bench crash-soak | corruption | concurrency | tamper`): the `ci` study
//! run by child `npf` processes on a scratch store, with SIGKILLs, injected damage and several
//! runners at once. Every run after a fault is `--locked`, so "the artifacts equal the lock's"
//! is checked by the runner itself; the benches count what happened and print figures (see
//! RELIABILITY.md for what they show). They never touch the project's store or lock.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use super::Figure;

struct Scratch(PathBuf);
impl Scratch {
    fn new(tag: &str) -> Result<Scratch> {
        let d = std::env::temp_dir().join(format!("npf-{tag}-{}", std::process::id()));
        remove(&d);
        std::fs::create_dir_all(&d)?;
        Ok(Scratch(d))
    }
}
impl Drop for Scratch {
    fn drop(&mut self) {
        remove(&self.0);
    }
}
fn remove(d: &Path) {
    for (_, p) in flow::store::walk_files(d).unwrap_or_default() {
        let _ = flow::store::make_writable(&p);
    }
    let _ = std::fs::remove_dir_all(d);
}

/// `npf run ci --locked --json --no-report --store S` as a child process.
fn spawn_run(store: &Path, extra: &[&str]) -> Result<Child> {
    Command::new(std::env::current_exe()?)
        .args(["run", "ci", "--locked", "--json", "--no-report", "--store"])
        .arg(store)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("spawning npf run")
}

/// A finished run: exit code, per-node lines and the summary line.
struct RunOut {
    ok: bool,
    nodes: Vec<serde_json::Value>,
    summary: serde_json::Value,
    stderr: String,
}
fn finish(child: Child) -> Result<RunOut> {
    let out = child.wait_with_output()?;
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let (summary, nodes): (Vec<_>, Vec<_>) =
        lines.into_iter().partition(|v| v.get("ran").is_some());
    Ok(RunOut {
        ok: out.status.success(),
        nodes,
        summary: summary.into_iter().next().unwrap_or_default(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    })
}
fn run_ci(store: &Path) -> Result<RunOut> {
    finish(spawn_run(store, &[])?)
}

/// A scratch folder holding a complete `ci` store: the folder, the store's path, the store.
fn computed_ci_store(tag: &str) -> Result<(Scratch, PathBuf, flow::Store)> {
    let dir = Scratch::new(tag)?;
    let store_dir = dir.0.join("store");
    let first = run_ci(&store_dir)?;
    if !first.ok {
        bail!("{tag}: the first ci run failed:\n{}", first.stderr);
    }
    let store = flow::Store::open(&store_dir)?;
    Ok((dir, store_dir, store))
}

/// Kills `npf run ci` with SIGKILL at seeded random moments, `kills` times. After each kill:
/// `verify --store` must pass, the next run must complete and equal the lock. Before each run a
/// seeded half of the records is deleted, so that there is work to interrupt.
pub fn crash_soak(kills: usize, seed: u64) -> Result<Vec<Figure>> {
    let dir = Scratch::new("crash-soak")?;
    let store = dir.0.join("store");
    let t0 = Instant::now();
    let first = run_ci(&store)?;
    if !first.ok {
        bail!("crash-soak: the first ci run failed:\n{}", first.stderr);
    }
    let full_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut rng = rng::SplitMix64::from_state(seed);
    let (mut done_kills, mut recoveries, mut corrupt_used, mut verify_failures) = (0, 0, 0, 0);
    let (mut redo_ms, mut attempts) = (0.0, 0);
    while done_kills < kills {
        attempts += 1;
        if attempts > kills * 4 + 10 {
            bail!("crash-soak: runs keep finishing before their kill; the study is too quick");
        }
        delete_half_the_records(&store, &mut rng)?;
        let mut child = spawn_run(&store, &[])?;
        let wait = Duration::from_millis(rng.below((full_ms * 0.6) as u64 + 1));
        std::thread::sleep(wait);
        let killed = child.try_wait()?.is_none();
        if killed {
            child.kill()?; // SIGKILL
        }
        let _ = child.wait();
        if !killed {
            continue;
        }
        done_kills += 1;
        let in_flight = in_flight_keys(&store);
        let check = flow::maintain::check_store(&store)?;
        if !check.problems.is_empty() {
            verify_failures += 1;
            eprintln!("crash-soak: after kill {done_kills}: {:?}", check.problems);
        }
        let rec = run_ci(&store)?;
        if rec.ok {
            recoveries += 1;
        } else {
            eprintln!(
                "crash-soak: recovery after kill {done_kills} failed:\n{}",
                rec.stderr
            );
        }
        if rec.stderr.contains("differs from") {
            corrupt_used += 1;
        }
        for n in &rec.nodes {
            let ran = n.get("status").and_then(|s| s.as_str()) == Some("ran");
            let key = n.get("key").and_then(|k| k.as_str()).unwrap_or("");
            if ran && in_flight.contains(key) {
                redo_ms += n.get("elapsed_ms").and_then(|e| e.as_f64()).unwrap_or(0.0);
            }
        }
    }
    let final_check = flow::maintain::check_store(&store)?;
    Ok(vec![
        Figure::new("ci", "kills", done_kills as f64, "count"),
        Figure::new("ci", "recoveries", recoveries as f64, "count"),
        Figure::new("ci", "corrupt_used", corrupt_used as f64, "count"),
        Figure::new("ci", "verify_failures", verify_failures as f64, "count"),
        Figure::new(
            "ci",
            "redo_ms_per_kill",
            redo_ms / done_kills.max(1) as f64,
            "ms",
        ),
        Figure::new("ci", "full_run_ms", full_ms, "ms"),
        Figure::new(
            "ci",
            "final_problems",
            final_check.problems.len() as f64,
            "count",
        ),
    ])
}

/// A seeded half of the store's node records, deleted (so that the next run has work to do).
fn delete_half_the_records(store: &Path, rng: &mut rng::SplitMix64) -> Result<()> {
    let mut records: Vec<PathBuf> = std::fs::read_dir(store.join("nodes"))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    records.sort();
    for r in records {
        if rng.below(2) == 0 {
            let _ = flow::store::make_writable(&r);
            std::fs::remove_file(&r)?;
        }
    }
    Ok(())
}

/// The keys of the nodes in flight when a run was killed: their staging folders are named by
/// key.
fn in_flight_keys(store: &Path) -> HashSet<String> {
    std::fs::read_dir(store.join("tmp"))
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter_map(|e| e.file_name().to_str()?.split('.').next().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

#[derive(Clone, Copy, Debug)]
enum Fault {
    FlipByte,
    Truncate,
    DeleteBlob,
    GarbleRecord,
    TruncateRecord,
}
const FAULTS: [Fault; 5] = [
    Fault::FlipByte,
    Fault::Truncate,
    Fault::DeleteBlob,
    Fault::GarbleRecord,
    Fault::TruncateRecord,
];

/// Injects `faults` single faults (one at a time) into a complete `ci` store: bytes flipped in,
/// truncation and deletion of blobs; garbled and truncated records. Each must be found by
/// `verify --store` and by the next run (which reports it, recomputes and equals the lock).
pub fn corruption(faults: usize, seed: u64) -> Result<Vec<Figure>> {
    let (_dir, store_dir, store) = computed_ci_store("corruption")?;
    let mut rng = rng::SplitMix64::from_state(seed);
    let (mut found_verify, mut found_run, mut recovered, mut corrupt_used) = (0, 0, 0, 0);
    let mut false_alarms = 0;
    let mut per_kind = [[0usize; 2]; 5];
    for i in 0..faults {
        let kind = FAULTS[i % FAULTS.len()];
        let mut keys = store.list_records()?;
        keys.sort();
        let key = keys[rng.below(keys.len() as u64) as usize].clone();
        let rec = store
            .read_record(&key)
            .ok()
            .flatten()
            .context("a record of the complete store is unreadable")?;
        let outs: Vec<_> = rec.outputs.iter().filter(|(_, e)| e.size > 1).collect();
        let record_path = store.record_path(&key);
        let (target, what) = match kind {
            Fault::GarbleRecord | Fault::TruncateRecord => (record_path.clone(), key.clone()),
            _ => {
                if outs.is_empty() {
                    continue;
                }
                let (_, e) = outs[rng.below(outs.len() as u64) as usize];
                let p = store.blob_path(&e.hash);
                (p.clone(), p.display().to_string())
            }
        };
        inject(kind, &target, &mut rng)?;
        let check = flow::maintain::check_store(&store_dir)?;
        let by_verify = check.problems.iter().any(|p| p.contains(&what));
        let run = run_ci(&store_dir)?;
        let damaged: Vec<String> = run
            .summary
            .get("damaged")
            .and_then(|d| d.as_array())
            .map(|d| {
                d.iter()
                    .filter_map(|x| x.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        let by_run = damaged
            .iter()
            .any(|d| d.contains(&what) || d.contains(&key));
        false_alarms += damaged
            .iter()
            .filter(|d| !(d.contains(&what) || d.contains(&key)))
            .count();
        found_verify += usize::from(by_verify);
        found_run += usize::from(by_run);
        per_kind[i % FAULTS.len()][0] += 1;
        per_kind[i % FAULTS.len()][1] += usize::from(by_verify && by_run);
        recovered += usize::from(run.ok);
        corrupt_used += usize::from(run.stderr.contains("differs from"));
        if !(by_verify && by_run && run.ok) {
            eprintln!("corruption: {kind:?} of {what}: verify {by_verify}, run {by_run} ({damaged:?}), run ok {}", run.ok);
        }
    }
    let counts = [
        found_verify,
        found_run,
        recovered,
        corrupt_used,
        false_alarms,
    ];
    Ok(corruption_figures(faults, counts, per_kind))
}

/// `corruption`'s figures from its counts (found by verify, found on use, recovered, corrupt
/// results used, false alarms) and, per fault kind, (injected, found by both).
fn corruption_figures(faults: usize, counts: [usize; 5], per_kind: [[usize; 2]; 5]) -> Vec<Figure> {
    let [found_verify, found_run, recovered, corrupt_used, false_alarms] = counts;
    let mut figs = vec![
        Figure::new("ci", "injected", faults as f64, "count"),
        Figure::new("ci", "detected_by_verify", found_verify as f64, "count"),
        Figure::new("ci", "detected_on_use", found_run as f64, "count"),
        Figure::new(
            "ci",
            "detected_pct",
            100.0 * found_verify.min(found_run) as f64 / faults.max(1) as f64,
            "%",
        ),
        Figure::new("ci", "recovered", recovered as f64, "count"),
        Figure::new("ci", "corrupt_used", corrupt_used as f64, "count"),
        Figure::new("ci", "false_alarms", false_alarms as f64, "count"),
    ];
    for (k, [n, ok]) in FAULTS.iter().zip(per_kind) {
        figs.push(Figure::new(
            format!("{k:?}"),
            "detected_of_injected",
            if n == 0 {
                f64::NAN
            } else {
                ok as f64 / n as f64
            },
            "fraction",
        ));
    }
    figs
}

/// Damages `target` (a blob or a record) as `kind` says.
fn inject(kind: Fault, target: &Path, rng: &mut rng::SplitMix64) -> Result<()> {
    flow::store::make_writable(target)?;
    match kind {
        Fault::FlipByte => {
            let mut b = std::fs::read(target)?;
            let at = rng.below(b.len() as u64) as usize;
            b[at] ^= 1 << rng.below(8);
            std::fs::write(target, b)?;
        }
        Fault::Truncate | Fault::TruncateRecord => {
            let len = std::fs::metadata(target)?.len();
            std::fs::OpenOptions::new()
                .write(true)
                .open(target)?
                .set_len(len / 2)?;
        }
        Fault::DeleteBlob => std::fs::remove_file(target)?,
        Fault::GarbleRecord => {
            let mut b = std::fs::read(target)?;
            let at = rng.below(b.len() as u64) as usize;
            b[at] = b'#';
            std::fs::write(target, b)?;
        }
    }
    Ok(())
}

/// 2 and 4 `npf run` processes at once on one fresh store (ci, and ci limited to a stage, so
/// they overlap): every node is computed once and every process succeeds. Then a store whose
/// every node holds a stale lock of a dead process: the run takes them over and completes.
pub fn concurrency() -> Result<Vec<Figure>> {
    let mut figs = Vec::new();
    let dir = Scratch::new("concurrency")?;
    let reference = run_ci(&dir.0.join("reference"))?;
    if !reference.ok {
        bail!(
            "concurrency: the reference ci run failed:\n{}",
            reference.stderr
        );
    }
    let computed = |r: &RunOut| r.summary.get("ran").and_then(|v| v.as_u64()).unwrap_or(0);
    let stage_nodes = computed(&reference);
    for procs in [2usize, 4] {
        let store = dir.0.join(format!("store-{procs}"));
        let t0 = Instant::now();
        let children: Vec<Child> = (0..procs)
            .map(|i| {
                if i % 2 == 1 {
                    spawn_run(&store, &["--only", "train"])
                } else {
                    spawn_run(&store, &[])
                }
            })
            .collect::<Result<_>>()?;
        let outs: Vec<RunOut> = children.into_iter().map(finish).collect::<Result<_>>()?;
        let wall = t0.elapsed().as_secs_f64();
        let total: u64 = outs.iter().map(computed).sum();
        let all_ok = outs.iter().all(|o| o.ok);
        for o in outs.iter().filter(|o| !o.ok) {
            eprintln!("concurrency: a process failed:\n{}", o.stderr);
        }
        let case = format!("{procs}_processes");
        figs.push(Figure::new(&case, "nodes", stage_nodes as f64, "count"));
        figs.push(Figure::new(&case, "computed", total as f64, "count"));
        figs.push(Figure::new(
            &case,
            "duplicates",
            total as f64 - stage_nodes as f64,
            "count",
        ));
        figs.push(Figure::new(
            &case,
            "all_succeeded",
            f64::from(u8::from(all_ok)),
            "bool",
        ));
        figs.push(Figure::new(&case, "wall_s", wall, "s"));
    }
    figs.extend(stale_locks(&dir.0.join("stale"), &reference)?);
    Ok(figs)
}

/// A store whose every node of the study is locked by a process that is gone: the run takes
/// the locks over and completes.
fn stale_locks(store: &Path, reference: &RunOut) -> Result<Vec<Figure>> {
    let mut figs = Vec::new();
    let st = flow::Store::open(store)?;
    let dead = Command::new("true").spawn()?;
    let pid = dead.id();
    let mut dead = dead;
    dead.wait()?;
    for n in &reference.nodes {
        if let Some(k) = n.get("key").and_then(|k| k.as_str()) {
            std::fs::write(
                st.lock_path(k),
                format!("{} {pid} stale-test\n", flow::host::hostname()),
            )?;
        }
    }
    let t0 = Instant::now();
    let out = finish(spawn_run(store, &[])?)?;
    figs.push(Figure::new(
        "stale_locks",
        "locks",
        reference.nodes.len() as f64,
        "count",
    ));
    figs.push(Figure::new(
        "stale_locks",
        "run_succeeded",
        f64::from(u8::from(out.ok)),
        "bool",
    ));
    figs.push(Figure::new(
        "stale_locks",
        "wall_s",
        t0.elapsed().as_secs_f64(),
        "s",
    ));
    Ok(figs)
}

/// What one reading command did after an edit: refused it (exit ≠ 0), printed what it printed
/// before (the edited bytes are not among its inputs), or published something else.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Read {
    Refused,
    Unchanged,
    Published,
}

/// The reading commands of the tamper bench, each as `npf ARGS --store S` (ARGS as given).
fn reads(out: &Path) -> Vec<(&'static str, Vec<String>)> {
    let report = out.join("report").display().to_string();
    let start = ["0.70", "0.30", "0.20", "0", "1", "0", "0"];
    let mut plan = vec![
        "plan",
        "plan_npf_nav[scene=ci,variant=clean]",
        "--json",
        "--start",
    ];
    plan.extend(start);
    vec![
        ("report", vec!["report", "ci", "--json", "--out", &report]),
        ("view --list", vec!["view", "ci", "--list"]),
        ("plan", plan),
    ]
    .into_iter()
    .map(|(n, a)| (n, a.into_iter().map(String::from).collect()))
    .collect()
}

/// Runs one reading command: its exit code and stdout (`npf plan` exits 1 for a plan that did
/// not reach: a result; 2 is an error, i.e. a refusal).
fn read_with(store: &Path, args: &[String]) -> Result<(Option<i32>, Vec<u8>)> {
    let out = Command::new(std::env::current_exe()?)
        .args(args)
        .arg("--store")
        .arg(store)
        .stdin(Stdio::null())
        .output()
        .context("spawning npf")?;
    Ok((out.status.code(), out.stdout))
}

/// One seeded byte of a seeded node's output changed: (the file, the node, the byte).
fn edit_a_blob(store: &flow::Store, rng: &mut rng::SplitMix64) -> Result<(String, String, usize)> {
    let keys = store.list_records()?;
    let key = &keys[rng.below(keys.len() as u64) as usize];
    let rec = store
        .read_record(key)
        .ok()
        .flatten()
        .context("a record of the complete store is unreadable")?;
    let outs: Vec<_> = rec.outputs.iter().filter(|(_, e)| e.size > 0).collect();
    let (file, e) = outs[rng.below(outs.len() as u64) as usize];
    let blob = store.blob_path(&e.hash);
    flow::store::make_writable(&blob)?;
    let mut b = std::fs::read(&blob)?;
    let at = rng.below(b.len() as u64) as usize;
    b[at] ^= 1 + rng.below(255) as u8;
    std::fs::write(&blob, &b)?;
    Ok((file.clone(), rec.name.clone(), at))
}

/// `edits` seeded single-byte edits to artifacts (blobs) of a computed `ci` store. After each,
/// `npf report`, `npf view --list` and `npf plan` must refuse it or print exactly what they
/// printed before the edit; `npf run ci --locked` must find it, recompute and equal the lock.
/// The figure that matters: `published`, edits some command printed a different result for.
pub fn tamper(edits: usize, seed: u64) -> Result<Vec<Figure>> {
    let (dir, store_dir, store) = computed_ci_store("tamper")?;
    let commands = reads(&dir.0);
    // What each command prints on the intact store; taken again after every recovery, since a
    // recomputed node's record carries new timings (the report prints planning times).
    let baseline_of = || -> Result<Vec<(Option<i32>, Vec<u8>)>> {
        let mut b = Vec::new();
        for (name, args) in &commands {
            let (code, out) = read_with(&store_dir, args)?;
            if !matches!(code, Some(0 | 1)) {
                bail!("tamper: `npf {name}` fails on the intact store");
            }
            b.push((code, out));
        }
        Ok(b)
    };
    let mut baseline = baseline_of()?;
    let mut rng = rng::SplitMix64::from_state(seed);
    let mut counts = vec![[0usize; 3]; commands.len()];
    let (mut published, mut recovered, mut found_by_run) = (0, 0, 0);
    for _ in 0..edits {
        let (file, node, at) = edit_a_blob(&store, &mut rng)?;
        let mut wrong = false;
        for (i, (name, args)) in commands.iter().enumerate() {
            let now = read_with(&store_dir, args)?;
            let r = if now == baseline[i] {
                Read::Unchanged
            } else if now.0 == Some(2) {
                Read::Refused
            } else {
                Read::Published
            };
            counts[i][r as usize] += 1;
            if r == Read::Published {
                wrong = true;
                eprintln!(
                    "tamper: `npf {name}` published an edit of `{file}` of {node} (byte {at})"
                );
            }
        }
        published += usize::from(wrong);
        let run = run_ci(&store_dir)?;
        let damaged = run
            .summary
            .get("damaged")
            .and_then(|d| d.as_array())
            .map_or(0, Vec::len);
        found_by_run += usize::from(damaged > 0);
        recovered += usize::from(run.ok && !run.stderr.contains("differs from"));
        if !run.ok {
            eprintln!(
                "tamper: the run after an edit of `{file}` of {node} failed:\n{}",
                run.stderr
            );
        }
        baseline = baseline_of()?;
    }
    let mut figs = vec![
        Figure::new("ci", "edits", edits as f64, "count"),
        Figure::new("ci", "published", published as f64, "count"),
        Figure::new("ci", "found_by_run", found_by_run as f64, "count"),
        Figure::new("ci", "recovered", recovered as f64, "count"),
    ];
    for ((name, _), [refused, unchanged, publ]) in commands.iter().zip(counts) {
        figs.push(Figure::new(*name, "refused", refused as f64, "count"));
        figs.push(Figure::new(*name, "unchanged", unchanged as f64, "count"));
        figs.push(Figure::new(*name, "published", publ as f64, "count"));
    }
    Ok(figs)
}
