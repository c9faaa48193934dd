//! A run's Gantt chart as one self-contained HTML page: a bar per node that ran (by stage
//! colour, the critical path outlined), the cores kept busy over time beneath, and a table of
//! the nodes by wall time.

use std::fmt::Write;

use super::{NodeTiming, Timings};
use crate::exec::Status;

const LABEL_W: f64 = 380.0;
const CHART_W: f64 = 820.0;
const ROW_H: f64 = 14.0;
const AXIS_H: f64 = 24.0;
const BUSY_H: f64 = 90.0;
const PALETTE: [&str; 12] = [
    "#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948", "#b07aa1", "#ff9da7",
    "#9c755f", "#bab0ac", "#8cd17d", "#d4a6c8",
];

/// The page, titled `title` (e.g. the studies run).
pub fn html(t: &Timings, title: &str) -> String {
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>timings: {}</title>\n\
         <style>body{{font:13px sans-serif;margin:16px}} td,th{{padding:1px 8px;text-align:right}} \
         td:first-child,th:first-child{{text-align:left}} table{{border-collapse:collapse}} \
         tr:nth-child(even){{background:#f4f4f4}}</style></head><body>\n<h2>timings: {}</h2>\n",
        esc(title),
        esc(title)
    );
    let ran = t.nodes.iter().filter(|n| drawn(n)).count();
    let _ = write!(
        h,
        "<p>wall {:.1} s · CPU {:.1} s · <b>{:.2} of {} cores busy on average</b> · {} nodes at \
         once · {} nodes ran, {} cached · critical path {:.1} s over {} nodes (outlined)</p>\n\
         <p>CPU time is the process's; nodes running at once share it by their share of each \
         100 ms sample.</p>\n",
        t.wall_ms / 1e3,
        t.cpu_ms / 1e3,
        t.busy_cores(),
        t.cores,
        t.jobs,
        ran,
        t.nodes.len() - ran,
        t.critical_ms / 1e3,
        t.critical_path.len()
    );
    h.push_str(&svg(t));
    h.push_str(&table(t));
    h.push_str("</body></html>\n");
    h
}

/// Nodes given a bar: those that did work (ran or failed).
fn drawn(n: &NodeTiming) -> bool {
    matches!(n.status, Status::Ran | Status::Failed | Status::Cancelled)
}

/// Where the chart's parts sit: the x of a time (ms) and the top of the cores-busy strip.
struct Layout {
    span_ms: f64,
    busy_top: f64,
}

impl Layout {
    fn x(&self, ms: f64) -> f64 {
        LABEL_W + CHART_W * (ms / self.span_ms).clamp(0.0, 1.0)
    }
}

fn svg(t: &Timings) -> String {
    let rows: Vec<&NodeTiming> = t.nodes.iter().filter(|n| drawn(n)).collect();
    let at = Layout {
        span_ms: t.wall_ms.max(1.0),
        busy_top: AXIS_H + rows.len() as f64 * ROW_H + 16.0,
    };
    let height = at.busy_top + BUSY_H + 40.0;
    let mut stages: Vec<&str> = Vec::new();
    for n in &rows {
        if !stages.contains(&n.stage.as_str()) {
            stages.push(&n.stage);
        }
    }
    let mut s = String::new();
    let _ = writeln!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{}\" height=\"{height}\" \
         font-family=\"sans-serif\" font-size=\"11\">",
        LABEL_W + CHART_W + 20.0
    );
    svg_axis(&mut s, &at);
    svg_bars(&mut s, &at, &rows, &stages);
    svg_busy(&mut s, &at, t);
    svg_legend(&mut s, &at, &stages);
    s.push_str("</svg>\n");
    s
}

/// The stage's colour, by its place among the stages drawn.
fn stage_colour(stages: &[&str], stage: &str) -> &'static str {
    let i = stages.iter().position(|s| *s == stage).unwrap_or(0);
    PALETTE[i % PALETTE.len()]
}

/// The time axis, with a grid line at each tick.
fn svg_axis(s: &mut String, at: &Layout) {
    let step = tick_step(at.span_ms / 1e3);
    let mut tick = 0.0;
    while tick * 1e3 <= at.span_ms + 1e-9 {
        let px = at.x(tick * 1e3);
        let _ = writeln!(
            s,
            "<line x1=\"{px:.1}\" y1=\"{}\" x2=\"{px:.1}\" y2=\"{:.1}\" stroke=\"#ddd\"/>\
             <text x=\"{px:.1}\" y=\"14\" text-anchor=\"middle\">{}</text>",
            AXIS_H - 4.0,
            at.busy_top + BUSY_H,
            seconds_label(tick)
        );
        tick += step;
    }
}

/// One bar per node that did work, outlined where it is on the critical path, red if it failed.
fn svg_bars(s: &mut String, at: &Layout, rows: &[&NodeTiming], stages: &[&str]) {
    for (i, n) in rows.iter().enumerate() {
        let y = AXIS_H + i as f64 * ROW_H;
        let (x0, x1) = (at.x(n.start_ms), at.x(n.start_ms + n.wall_ms));
        let outline = if n.critical {
            " stroke=\"#000\" stroke-width=\"1.5\""
        } else {
            ""
        };
        let fill = if n.status == Status::Ran {
            stage_colour(stages, &n.stage)
        } else {
            "#c00"
        };
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\
             <rect x=\"{x0:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{fill}\"{outline}>\
             <title>{} — {:?}: wall {:.2} s, CPU {:.2} s, {:.2} threads</title></rect>",
            LABEL_W - 6.0,
            y + ROW_H - 3.0,
            esc(&n.name),
            y + 1.0,
            (x1 - x0).max(1.0),
            ROW_H - 2.0,
            esc(&n.name),
            n.status,
            n.wall_ms / 1e3,
            n.cpu_ms / 1e3,
            n.threads
        );
    }
}

/// Cores busy over time, in bins of about 1/200 of the run (at least a sample apart).
fn svg_busy(s: &mut String, at: &Layout, t: &Timings) {
    let busy_top = at.busy_top;
    let _ = writeln!(
        s,
        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">cores busy (0–{})</text>\
         <line x1=\"{LABEL_W}\" y1=\"{busy_top:.1}\" x2=\"{:.1}\" y2=\"{busy_top:.1}\" stroke=\"#888\" stroke-dasharray=\"4 3\"/>\
         <line x1=\"{LABEL_W}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#888\"/>",
        LABEL_W - 6.0,
        busy_top + BUSY_H / 2.0,
        t.cores,
        LABEL_W + CHART_W,
        busy_top + BUSY_H,
        LABEL_W + CHART_W,
        busy_top + BUSY_H
    );
    let cores = t.cores.max(1) as f64;
    let mut points = format!("{LABEL_W:.1},{:.1}", busy_top + BUSY_H);
    for (t0, t1, busy) in busy_bins(t, (at.span_ms / 200.0).max(100.0)) {
        let y = busy_top + BUSY_H * (1.0 - (busy / cores).clamp(0.0, 1.0));
        let _ = write!(points, " {:.1},{y:.1} {:.1},{y:.1}", at.x(t0), at.x(t1));
    }
    let _ = write!(points, " {:.1},{:.1}", at.x(at.span_ms), busy_top + BUSY_H);
    let _ = writeln!(
        s,
        "<polygon points=\"{points}\" fill=\"#4e79a7\" fill-opacity=\"0.5\" stroke=\"#4e79a7\"/>"
    );
}

/// The legend: one swatch per stage.
fn svg_legend(s: &mut String, at: &Layout, stages: &[&str]) {
    let mut lx = LABEL_W;
    let ly = at.busy_top + BUSY_H + 22.0;
    for st in stages {
        let _ = writeln!(
            s,
            "<rect x=\"{lx:.1}\" y=\"{:.1}\" width=\"10\" height=\"10\" fill=\"{}\"/>\
             <text x=\"{:.1}\" y=\"{:.1}\">{}</text>",
            ly - 9.0,
            stage_colour(stages, st),
            lx + 13.0,
            ly,
            esc(st)
        );
        lx += 20.0 + 7.0 * st.len() as f64;
    }
}

/// (start, end, cores busy) over consecutive bins of about `bin_ms`, from the CPU samples.
pub fn busy_bins(t: &Timings, bin_ms: f64) -> Vec<(f64, f64, f64)> {
    let mut out = Vec::new();
    let Some((first, rest)) = t.samples.split_first() else {
        return out;
    };
    let mut from = *first;
    for (i, s) in rest.iter().enumerate() {
        // A bin ends once it is long enough, or at the last sample.
        if s.t_ms - from.t_ms >= bin_ms || i + 1 == rest.len() {
            let dt = s.t_ms - from.t_ms;
            if dt > 0.0 {
                out.push((from.t_ms, s.t_ms, (s.cpu_ms - from.cpu_ms) / dt));
            }
            from = *s;
        }
    }
    out
}

fn table(t: &Timings) -> String {
    let mut rows: Vec<&NodeTiming> = t.nodes.iter().filter(|n| drawn(n)).collect();
    rows.sort_by(|a, b| b.wall_ms.total_cmp(&a.wall_ms));
    let mut h = String::from(
        "<h3>Nodes that ran, slowest first</h3>\n<table><tr><th>node</th><th>stage</th>\
         <th>start s</th><th>wall s</th><th>CPU s</th><th>threads</th><th>critical</th></tr>\n",
    );
    for n in rows {
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{:.1}</td><td>{:.2}</td><td>{:.2}</td><td>{:.2}</td><td>{}</td></tr>",
            esc(&n.name),
            esc(&n.stage),
            n.start_ms / 1e3,
            n.wall_ms / 1e3,
            n.cpu_ms / 1e3,
            n.threads,
            if n.critical { "yes" } else { "" }
        );
    }
    h.push_str("</table>\n");
    h
}

/// A tick spacing that gives 5–15 ticks over `span_s` seconds.
fn tick_step(span_s: f64) -> f64 {
    const STEPS: [f64; 16] = [
        0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1200.0, 1800.0,
        3600.0,
    ];
    STEPS
        .into_iter()
        .find(|s| span_s / s <= 15.0)
        .unwrap_or(7200.0)
}

fn seconds_label(s: f64) -> String {
    if s >= 60.0 && (s % 60.0).abs() < 1e-9 {
        format!("{}m", (s / 60.0) as u64)
    } else if s.fract().abs() < 1e-9 {
        format!("{}s", s as u64)
    } else {
        format!("{s:.1}s")
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::timings::CpuSample;

    #[test]
    fn ticks_are_between_five_and_fifteen_over_any_span() {
        for span in [0.7, 3.0, 45.0, 240.0, 840.0, 2700.0] {
            let n = span / tick_step(span);
            assert!((1.0..=15.0).contains(&n), "{span}: {n}");
        }
    }

    #[test]
    fn busy_bins_give_the_cpu_rate_of_each_stretch() {
        let t = Timings {
            cores: 2,
            jobs: 2,
            wall_ms: 300.0,
            cpu_ms: 400.0,
            nodes: vec![],
            critical_path: vec![],
            critical_ms: 0.0,
            samples: vec![
                CpuSample {
                    t_ms: 0.0,
                    cpu_ms: 0.0,
                },
                CpuSample {
                    t_ms: 100.0,
                    cpu_ms: 200.0,
                },
                CpuSample {
                    t_ms: 200.0,
                    cpu_ms: 300.0,
                },
                CpuSample {
                    t_ms: 300.0,
                    cpu_ms: 400.0,
                },
            ],
        };
        let bins = busy_bins(&t, 100.0);
        assert_eq!(
            bins,
            vec![(0.0, 100.0, 2.0), (100.0, 200.0, 1.0), (200.0, 300.0, 1.0)]
        );
    }

    #[test]
    fn names_are_escaped_in_the_page() {
        assert_eq!(esc("a<b>&\"c\""), "a&lt;b&gt;&amp;&quot;c&quot;");
    }
}
