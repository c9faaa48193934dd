//! `npf`: the thin binary. It registers the stages, installs the Ctrl-C handler and hands the
//! runner's commands to `flow` (with its name and environment variables);
//! the few commands of its own (`report`, `readme`, `params`, `plan`, `field`, `bench`, `ur10`, `capture`, `view`) are in
//! their own modules.

mod bench;
mod capture;
mod params;
mod query;
mod report;
mod ur10;
mod view;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

/// The environment variables standing in for `--pipeline`, `--lock` and `--store`.
const ENV: flow::cli::EnvVars = flow::cli::EnvVars {
    pipeline: "NPF_PIPELINE",
    lock: "NPF_LOCK",
    store: "NPF_STORE",
};

#[derive(Parser)]
#[command(
    name = "npf",
    version,
    about = "SE(3) neural potential fields for UR10 grasp reaching, as a content-addressed pipeline"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    #[command(flatten)]
    Flow(flow::cli::Command),
    /// Tables (Markdown, CSV, JSON lines) and figures of a study, from the store.
    Report(report::ReportArgs),
    /// Rebuild (or, with --check, verify) the tables a Markdown file quotes from the reports.
    Readme(report::readme::ReadmeArgs),
    /// Rebuild (or, with --check, verify) docs/parameters.md, the table of every stage parameter.
    Params(params::ParamsArgs),
    /// Plan from any start on a computed node (a field, or RRT* on a plan_rrt node's geometry).
    Plan(query::PlanArgs),
    /// A field's φ and gradients (and ρ̂) at the points or poses of an .npy, written as .npy.
    Field(query::FieldArgs),
    /// Benchmarks: one JSON object per line with --json, a table otherwise.
    Bench(bench::BenchArgs),
    /// UR10 kinematics (JSON out).
    #[command(subcommand)]
    Ur10(ur10::Ur10Cmd),
    /// Capture folders (phones, ns-process-data): what one holds and its problems.
    #[command(subcommand)]
    Capture(capture::CaptureCmd),
    /// A 3D recording (Rerun `.rrd`) of a study or a node: objects, cameras, hull, D and φ,
    /// paths, the arm over time.
    View(view::ViewArgs),
}

/// Training allocates and frees the same megabyte-sized buffers every step; glibc hands blocks
/// that large back to the kernel (mmap, heap trim) and the next step faults every page in again
/// and zeroes it: 5–7 % of a W = 512 step in `perf`, 10–15 % of its time side by side
/// (`npf bench train-step`). Keeping up to 512 MB of freed memory in the heap avoids that; the
/// results are unchanged (allocation only).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt at start-up, before any thread allocates.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

fn main() {
    // A closed pipe (`npf dag | head -1`) ends the process quietly, as for other Unix tools,
    // instead of a panic in println!.
    // SAFETY: resetting a signal's disposition to the default at start-up, before any thread.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    keep_freed_memory();
    let matches = flow::cli::with_env(Cli::command(), ENV).get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    let registry = stages::registry();
    let result = match cli.command {
        Cmd::Flow(c) => {
            let tool = flow::cli::Tool {
                name: "npf",
                env: ENV,
                cancel: ctrl_c_flag(),
            };
            flow::cli::dispatch_with(c, &registry, &report::ReportHook, &tool)
        }
        Cmd::Report(a) => report::run(a, &registry),
        Cmd::Readme(a) => report::readme::run(a),
        Cmd::Params(a) => params::run(a, &registry),
        Cmd::Plan(a) => query::plan(a, &registry),
        Cmd::Field(a) => query::field(a, &registry),
        Cmd::Bench(b) => bench::run(b),
        Cmd::Ur10(c) => ur10::run(c),
        Cmd::Capture(c) => capture::run(c),
        Cmd::View(a) => view::run(a, &registry),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}

/// Ctrl-C, SIGTERM (what Slurm and supervisors send) or SIGHUP: the first asks the run to stop
/// cleanly (the runner watches the flag), the second exits at once.
fn ctrl_c_flag() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    let presses = AtomicUsize::new(0);
    let _ = ctrlc::set_handler(move || {
        if presses.fetch_add(1, Ordering::SeqCst) == 0 {
            eprintln!("\nstopping: running stages finish their current step; nothing partial is published (a second Ctrl-C or signal quits now)");
            f.store(true, Ordering::SeqCst);
        } else {
            std::process::exit(130);
        }
    });
    flag
}
