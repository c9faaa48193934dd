//! `npf`: the thin binary. It registers the stages and hands the runner's commands to `flow`;
//! the few commands of its own (`report`, `ur10`, `bench`) are in their own modules.

mod bench;
mod bench_plan;
mod reliability;
mod report;
mod ur10;

use clap::{Parser, Subcommand};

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
    /// Benchmarks: one JSON object per line with --json, a table otherwise.
    Bench(bench::BenchArgs),
    /// UR10 kinematics (JSON out).
    #[command(subcommand)]
    Ur10(ur10::Ur10Cmd),
}

fn main() {
    // A closed pipe (`npf dag | head -1`) ends the process quietly, as for other Unix tools,
    // instead of a panic in println!.
    // SAFETY: resetting a signal's disposition to the default at start-up, before any thread.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    let registry = stages::registry();
    let result = match cli.command {
        Cmd::Flow(c) => flow::cli::dispatch_with(c, &registry, &report::ReportHook),
        Cmd::Report(a) => report::run(a, &registry),
        Cmd::Bench(b) => bench::run(b),
        Cmd::Ur10(c) => ur10::run(c),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}
