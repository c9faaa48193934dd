//! Where a run's time went: per node its start, wall and CPU time and the threads it kept busy,
//! the critical path, how busy the cores were, and a Gantt chart of it all (as
//! `cargo build --timings`).
//!
//! CPU time is the process's (user + system, `getrusage`), sampled while the run goes on. Nodes
//! that run at once share the process and its thread pool, so each sample interval's CPU time is
//! split among the nodes running in it by their share of the interval — exact for one node at a
//! time, an apportionment when several overlap (said so in the chart).

pub mod gantt;

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use petgraph::graph::NodeIndex;
use serde::Serialize;

use crate::exec::{RunReport, Status};
use crate::plan::Plan;

/// The process's CPU time so far, in ms (user + system, all threads).
pub fn process_cpu_ms() -> f64 {
    // SAFETY: getrusage only writes the struct it is handed.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return 0.0;
    }
    let ms = |t: libc::timeval| t.tv_sec as f64 * 1e3 + t.tv_usec as f64 / 1e3;
    ms(u.ru_utime) + ms(u.ru_stime)
}

/// The process's CPU time at a moment of the run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CpuSample {
    /// Since the run started.
    pub t_ms: f64,
    /// The process's CPU time since the run started.
    pub cpu_ms: f64,
}

/// Samples the process's CPU time every `every` on a thread of its own until finished.
pub struct CpuSampler {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<Vec<CpuSample>>,
}

impl CpuSampler {
    pub fn start(t0: Instant, every: Duration) -> CpuSampler {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let cpu0 = process_cpu_ms();
        let handle = std::thread::spawn(move || {
            let sample = || CpuSample {
                t_ms: t0.elapsed().as_secs_f64() * 1e3,
                cpu_ms: process_cpu_ms() - cpu0,
            };
            let mut out = vec![CpuSample {
                t_ms: t0.elapsed().as_secs_f64() * 1e3,
                cpu_ms: 0.0,
            }];
            while !flag.load(Ordering::Relaxed) {
                std::thread::park_timeout(every);
                out.push(sample());
            }
            out
        });
        CpuSampler { stop, handle }
    }

    /// Stops sampling (taking one last sample) and returns the samples in time order.
    pub fn finish(self) -> Vec<CpuSample> {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.thread().unpark();
        self.handle.join().unwrap_or_default()
    }
}

/// One node's times.
#[derive(Debug, Clone, Serialize)]
pub struct NodeTiming {
    pub name: String,
    pub stage: String,
    pub status: Status,
    pub start_ms: f64,
    pub wall_ms: f64,
    /// Its share of the process's CPU time while it ran (see the module's note).
    pub cpu_ms: f64,
    /// cpu / wall: how many threads it kept busy on average.
    pub threads: f64,
    pub critical: bool,
}

/// A run's times, as `--timings` writes them.
#[derive(Debug, Clone, Serialize)]
pub struct Timings {
    pub cores: usize,
    pub jobs: usize,
    pub wall_ms: f64,
    pub cpu_ms: f64,
    /// Nodes in the order they started.
    pub nodes: Vec<NodeTiming>,
    /// The longest chain of dependent nodes by wall time, first to last.
    pub critical_path: Vec<String>,
    pub critical_ms: f64,
    pub samples: Vec<CpuSample>,
}

impl Timings {
    pub fn of(plan: &Plan, report: &RunReport) -> Timings {
        let samples = report.cpu_samples.clone();
        let spans: Vec<(f64, f64)> = report
            .results
            .iter()
            .map(|r| (r.started_ms, r.started_ms + r.elapsed_ms))
            .collect();
        let cpu = apportion(&samples, &spans);
        let (path, critical_ms) = critical_path(plan, report);
        let on_path: std::collections::HashSet<NodeIndex> = path.iter().copied().collect();
        let mut nodes: Vec<NodeTiming> = report
            .results
            .iter()
            .zip(cpu)
            .map(|(r, cpu_ms)| NodeTiming {
                name: r.name.clone(),
                stage: plan.node(r.ix).stage.clone(),
                status: r.status.clone(),
                start_ms: r.started_ms,
                wall_ms: r.elapsed_ms,
                cpu_ms,
                threads: if r.elapsed_ms > 0.0 {
                    cpu_ms / r.elapsed_ms
                } else {
                    0.0
                },
                critical: on_path.contains(&r.ix),
            })
            .collect();
        nodes.sort_by(|a, b| a.start_ms.total_cmp(&b.start_ms));
        Timings {
            cores: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            jobs: report.jobs,
            wall_ms: report.wall_ms,
            cpu_ms: samples.last().map(|s| s.cpu_ms).unwrap_or(0.0),
            critical_path: path.iter().map(|n| plan.node(*n).name.clone()).collect(),
            critical_ms,
            nodes,
            samples,
        }
    }

    /// Writes `timings.html` (the Gantt chart) and `timings.json` (these figures) into `dir`.
    pub fn write(&self, dir: &Path, title: &str) -> anyhow::Result<()> {
        use anyhow::Context;
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let html = dir.join("timings.html");
        std::fs::write(&html, gantt::html(self, title))
            .with_context(|| format!("writing {}", html.display()))?;
        let json = dir.join("timings.json");
        std::fs::write(&json, serde_json::to_string(self)?)
            .with_context(|| format!("writing {}", json.display()))
    }

    /// Cores busy on average over the run.
    pub fn busy_cores(&self) -> f64 {
        if self.wall_ms > 0.0 {
            self.cpu_ms / self.wall_ms
        } else {
            0.0
        }
    }

    /// The `n` nodes that took longest, longest first (nodes that ran only).
    pub fn slowest(&self, n: usize) -> Vec<&NodeTiming> {
        let mut ran: Vec<&NodeTiming> = self
            .nodes
            .iter()
            .filter(|t| t.status == Status::Ran)
            .collect();
        ran.sort_by(|a, b| b.wall_ms.total_cmp(&a.wall_ms));
        ran.truncate(n);
        ran
    }

    /// What the end of a run prints: the slowest nodes and how busy the cores were.
    pub fn summary(&self, n: usize) -> String {
        let slow = self.slowest(n);
        if slow.is_empty() {
            return String::new();
        }
        let mut s = format!("slowest {} of the nodes that ran:\n", slow.len());
        for t in slow {
            s.push_str(&format!(
                "  {:>8.1} s  cpu {:>7.1} s  ({:.2} threads)  {}\n",
                t.wall_ms / 1e3,
                t.cpu_ms / 1e3,
                t.threads,
                t.name
            ));
        }
        s.push_str(&format!(
            "wall {:.1} s, cpu {:.1} s: {:.2} of {} cores busy on average; critical path {:.1} s over {} nodes",
            self.wall_ms / 1e3,
            self.cpu_ms / 1e3,
            self.busy_cores(),
            self.cores,
            self.critical_ms / 1e3,
            self.critical_path.len()
        ));
        s
    }
}

/// Each span's share of the CPU time between consecutive samples, by its overlap with the
/// interval relative to all spans' overlaps there. CPU time in intervals no span overlaps (the
/// runner's own) is left unattributed.
pub fn apportion(samples: &[CpuSample], spans: &[(f64, f64)]) -> Vec<f64> {
    let mut out = vec![0.0; spans.len()];
    for w in samples.windows(2) {
        let (a, b) = (w[0].t_ms, w[1].t_ms);
        let cpu = w[1].cpu_ms - w[0].cpu_ms;
        if b <= a || cpu <= 0.0 {
            continue;
        }
        let overlap: Vec<f64> = spans
            .iter()
            .map(|&(s, e)| (e.min(b) - s.max(a)).max(0.0))
            .collect();
        let total: f64 = overlap.iter().sum();
        if total <= 0.0 {
            continue;
        }
        for (o, v) in out.iter_mut().zip(&overlap) {
            *o += cpu * v / total;
        }
    }
    out
}

/// The chain of nodes (each an input of the next) with the largest total wall time, and that
/// total. `report.results` is in topological order.
pub fn critical_path(plan: &Plan, report: &RunReport) -> (Vec<NodeIndex>, f64) {
    let mut best: std::collections::HashMap<NodeIndex, (f64, Option<NodeIndex>)> =
        Default::default();
    for r in &report.results {
        let from = plan
            .node(r.ix)
            .inputs
            .iter()
            .filter_map(|(_, i)| best.get(i).map(|b| (b.0, *i)))
            .max_by(|x, y| x.0.total_cmp(&y.0));
        let (up_ms, up) = from.map_or((0.0, None), |(ms, i)| (ms, Some(i)));
        best.insert(r.ix, (up_ms + r.elapsed_ms, up));
    }
    let Some((&end, &(total, _))) = best.iter().max_by(|x, y| {
        x.1 .0
            .total_cmp(&y.1 .0)
            .then_with(|| y.0.index().cmp(&x.0.index()))
    }) else {
        return (Vec::new(), 0.0);
    };
    let mut path = vec![end];
    while let Some(up) = best[path.last().expect("non-empty")].1 {
        path.push(up);
    }
    path.reverse();
    (path, total)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t_ms: f64, cpu_ms: f64) -> CpuSample {
        CpuSample { t_ms, cpu_ms }
    }

    #[test]
    fn one_node_at_a_time_gets_all_the_cpu_time_of_its_span() {
        let s = [sample(0.0, 0.0), sample(100.0, 200.0), sample(200.0, 300.0)];
        let cpu = apportion(&s, &[(0.0, 100.0), (100.0, 200.0)]);
        assert_eq!(cpu, vec![200.0, 100.0]);
    }

    #[test]
    fn overlapping_nodes_share_an_interval_by_their_overlap() {
        let s = [sample(0.0, 0.0), sample(100.0, 150.0)];
        // The first runs the whole interval, the second half of it: 2 : 1.
        let cpu = apportion(&s, &[(0.0, 100.0), (50.0, 100.0)]);
        assert!((cpu[0] - 100.0).abs() < 1e-9 && (cpu[1] - 50.0).abs() < 1e-9);
        // Nothing is lost or made up: the shares sum to the process's time.
        assert!((cpu.iter().sum::<f64>() - 150.0).abs() < 1e-9);
    }

    #[test]
    fn cpu_time_outside_every_node_is_left_unattributed() {
        let s = [sample(0.0, 0.0), sample(10.0, 20.0), sample(20.0, 40.0)];
        assert_eq!(apportion(&s, &[(10.0, 20.0)]), vec![20.0]);
    }

    #[test]
    fn the_sampler_sees_cpu_time_a_busy_thread_spends() {
        let t0 = Instant::now();
        let s = CpuSampler::start(t0, Duration::from_millis(5));
        // Spin for 60 ms of wall time and until the process has spent 30 ms of CPU since the
        // sampler started: on a busy machine the second takes longer, and a bound on wall
        // time alone would fail there.
        let c0 = process_cpu_ms();
        let mut x = 0u64;
        while t0.elapsed() < Duration::from_millis(60) || process_cpu_ms() - c0 < 30.0 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let samples = s.finish();
        let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
        let last = samples.last().expect("samples");
        assert!(samples.len() >= 3, "{samples:?}");
        assert!(samples.windows(2).all(|w| w[0].t_ms <= w[1].t_ms));
        // The last sample, taken after the spin, holds those 30 ms; at most all cores' time.
        assert!(
            last.cpu_ms >= 30.0 && last.cpu_ms < wall_ms * 64.0 + 50.0,
            "{last:?} after {wall_ms} ms"
        );
    }
}
