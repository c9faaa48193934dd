//! RRT-Connect in the UR10's joint space (Kuffner & LaValle 2000, as OMPL's RRTConnect): two
//! trees, one from the start and one from every goal configuration, each step extending one
//! tree toward a sample by at most `step` (max-norm, rad) and then greedily connecting the
//! other to the new node; an edge is free when every configuration along it, at most `check`
//! apart, is. The path found is shortcut (random pairs joined by a free straight edge) and
//! cut into steps of at most `max_step`. A fixed iteration budget and a seeded stream: the
//! result never depends on the machine's speed.
//!
//! Samples are drawn per joint within the box of the start and goals widened by `widen` (rad)
//! and clipped to the limits: a reach on a table turns no joint a whole revolution.

use serde::{Deserialize, Serialize};

use crate::rng::Rng;
use crate::ur10::{Joints, JOINT_LIMIT};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct JointRrtConfig {
    /// Samples drawn, at most.
    pub iterations: usize,
    /// Largest extension per step (rad, max-norm).
    pub step: f64,
    /// Edge check resolution (rad, max-norm).
    pub check: f64,
    /// Shortcut tries on the path found.
    pub shortcuts: usize,
    /// Widening of the sampling box beyond the start and goals (rad).
    pub widen: f64,
    /// Largest joint change between the path's states (rad).
    pub max_step: f64,
}

impl Default for JointRrtConfig {
    fn default() -> Self {
        JointRrtConfig {
            iterations: 20_000,
            step: 0.15,
            check: 0.02,
            shortcuts: 200,
            widen: std::f64::consts::FRAC_PI_2,
            max_step: 0.03,
        }
    }
}

impl JointRrtConfig {
    /// Ranges serde cannot check.
    pub fn validate(&self) -> anyhow::Result<()> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(pos(self.step)
            && pos(self.check)
            && pos(self.max_step)
            && self.widen.is_finite()
            && self.widen >= 0.0)
        {
            anyhow::bail!(
                "rrt: step, check and max_step must be finite and positive and widen non-negative (got {}, {}, {}, {})",
                self.step,
                self.check,
                self.max_step,
                self.widen
            );
        }
        if self.iterations == 0 {
            anyhow::bail!("rrt: iterations must be at least 1");
        }
        Ok(())
    }
}

/// What a search did, beside its path.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct JointRrtResult {
    /// Start to a goal, `max_step` apart at most; None when the budget ran out or the search
    /// could not begin.
    pub path: Option<Vec<Joints>>,
    pub iterations: usize,
    /// Nodes of both trees.
    pub nodes: usize,
    /// Configurations checked.
    pub checks: usize,
    /// Why no sample was drawn (None: the search ran).
    pub unsearched: Option<Unsearched>,
}

/// Why a search could not begin: one of its trees has no root. Told apart from a budget spent,
/// because no budget would find a path then.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Unsearched {
    /// No goal configuration is free (none of the goal's IK solutions, or it has none).
    NoGoalFree,
    /// The start configuration is not free.
    StartNotFree,
}

fn dist(a: &Joints, b: &Joints) -> f64 {
    (0..6).map(|j| (a[j] - b[j]).abs()).fold(0.0, f64::max)
}

fn lerp(a: &Joints, b: &Joints, t: f64) -> Joints {
    std::array::from_fn(|j| a[j] + (b[j] - a[j]) * t)
}

struct Tree {
    nodes: Vec<Joints>,
    parent: Vec<usize>,
}

impl Tree {
    fn nearest(&self, q: &Joints) -> usize {
        let mut best = (f64::INFINITY, 0);
        for (i, n) in self.nodes.iter().enumerate() {
            let d: f64 = (0..6).map(|j| (n[j] - q[j]).powi(2)).sum();
            if d < best.0 {
                best = (d, i);
            }
        }
        best.1
    }
    fn push(&mut self, q: Joints, parent: usize) -> usize {
        self.nodes.push(q);
        self.parent.push(parent);
        self.nodes.len() - 1
    }
    /// Root to node `i`.
    fn branch(&self, mut i: usize) -> Vec<Joints> {
        let mut out = vec![self.nodes[i]];
        while self.parent[i] != i {
            i = self.parent[i];
            out.push(self.nodes[i]);
        }
        out.reverse();
        out
    }
}

/// A searcher's free-space test with a count of its calls.
struct Space<'a> {
    free: &'a dyn Fn(&Joints) -> bool,
    checks: usize,
    check: f64,
}

impl Space<'_> {
    fn free(&mut self, q: &Joints) -> bool {
        self.checks += 1;
        q.iter().all(|v| v.abs() <= JOINT_LIMIT) && (self.free)(q)
    }
    /// Whether the straight edge a → b is free (a itself assumed free).
    fn edge(&mut self, a: &Joints, b: &Joints) -> bool {
        let n = (dist(a, b) / self.check).ceil().max(1.0) as usize;
        (1..=n).all(|k| self.free(&lerp(a, b, k as f64 / n as f64)))
    }
}

/// Extends `tree` from its node nearest `target` toward it by at most `step`; the new node's
/// index when the edge is free, and whether it is `target` itself.
fn extend(tree: &mut Tree, space: &mut Space, target: &Joints, step: f64) -> Option<(usize, bool)> {
    let near = tree.nearest(target);
    let from = tree.nodes[near];
    let d = dist(&from, target);
    let (to, arrived) = if d <= step {
        (*target, true)
    } else {
        (lerp(&from, target, step / d), false)
    };
    space
        .edge(&from, &to)
        .then(|| (tree.push(to, near), arrived))
}

/// The box samples are drawn from: the start's and goals' joints, widened by `widen` and clipped
/// to the limits.
fn sampling_box(start: &Joints, goals: &[Joints], widen: f64) -> (Joints, Joints) {
    let (mut lo, mut hi) = (*start, *start);
    for g in goals {
        for j in 0..6 {
            lo[j] = lo[j].min(g[j]);
            hi[j] = hi[j].max(g[j]);
        }
    }
    for j in 0..6 {
        lo[j] = (lo[j] - widen).max(-JOINT_LIMIT);
        hi[j] = (hi[j] + widen).min(JOINT_LIMIT);
    }
    (lo, hi)
}

/// Searches from `start` to any of `goals` through the configurations `free` accepts.
pub fn rrt_connect(
    free: &dyn Fn(&Joints) -> bool,
    start: &Joints,
    goals: &[Joints],
    cfg: &JointRrtConfig,
    seed: u64,
) -> JointRrtResult {
    let mut space = Space {
        free,
        checks: 0,
        check: cfg.check,
    };
    let goals: Vec<Joints> = goals.iter().filter(|g| space.free(g)).copied().collect();
    let done = |path: Option<Vec<Joints>>, iterations, nodes, checks| JointRrtResult {
        path,
        iterations,
        nodes,
        checks,
        unsearched: None,
    };
    // The goals first, and the start only when some goal is free (`checks` counts the tests).
    let unsearched = if goals.is_empty() {
        Some(Unsearched::NoGoalFree)
    } else {
        (!space.free(start)).then_some(Unsearched::StartNotFree)
    };
    if unsearched.is_some() {
        return JointRrtResult {
            unsearched,
            ..done(None, 0, 0, space.checks)
        };
    }
    let (lo, hi) = sampling_box(start, &goals, cfg.widen);
    let mut a = Tree {
        nodes: vec![*start],
        parent: vec![0],
    };
    // Every goal a root of the second tree (each its own parent).
    let mut b = Tree {
        nodes: goals.clone(),
        parent: (0..goals.len()).collect(),
    };
    let mut rng = Rng::new(seed);
    let mut a_is_start = true;
    for it in 1..=cfg.iterations {
        let sample: Joints = std::array::from_fn(|j| rng.range(lo[j], hi[j]));
        if let Some((new, _)) = extend(&mut a, &mut space, &sample, cfg.step) {
            let target = a.nodes[new];
            // Connect: the other tree steps toward the new node until it arrives or is blocked.
            loop {
                match extend(&mut b, &mut space, &target, cfg.step) {
                    Some((reached, true)) => {
                        let (mut from_start, mut to_goal) = (a.branch(new), b.branch(reached));
                        if !a_is_start {
                            std::mem::swap(&mut from_start, &mut to_goal);
                        }
                        to_goal.reverse();
                        from_start.extend(to_goal.into_iter().skip(1));
                        let path = shortcut(from_start, &mut space, cfg.shortcuts, &mut rng);
                        let nodes = a.nodes.len() + b.nodes.len();
                        return done(Some(densify(&path, cfg.max_step)), it, nodes, space.checks);
                    }
                    Some((_, false)) => continue,
                    None => break,
                }
            }
        }
        std::mem::swap(&mut a, &mut b);
        a_is_start = !a_is_start;
    }
    done(
        None,
        cfg.iterations,
        a.nodes.len() + b.nodes.len(),
        space.checks,
    )
}

/// Random shortcuts: two states of the path joined by a free straight edge replace what lies
/// between them.
fn shortcut(mut path: Vec<Joints>, space: &mut Space, tries: usize, rng: &mut Rng) -> Vec<Joints> {
    for _ in 0..tries {
        if path.len() < 3 {
            break;
        }
        let i = (rng.next_u64() % path.len() as u64) as usize;
        let j = (rng.next_u64() % path.len() as u64) as usize;
        let (i, j) = (i.min(j), i.max(j));
        if j < i + 2 {
            continue;
        }
        if space.edge(&path[i], &path[j]) {
            path.drain(i + 1..j);
        }
    }
    path
}

/// The path cut so that no joint moves more than `max_step` between states.
pub fn densify(path: &[Joints], max_step: f64) -> Vec<Joints> {
    let mut out = vec![path[0]];
    for w in path.windows(2) {
        let n = (dist(&w[0], &w[1]) / max_step).ceil().max(1.0) as usize;
        for k in 1..=n {
            out.push(lerp(&w[0], &w[1], k as f64 / n as f64));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A slab across joint 0 with one hole: q0 may cross 0 only where |q1| < 0.2.
    fn slab(q: &Joints) -> bool {
        q[0].abs() > 0.1 || q[1].abs() < 0.2
    }

    #[test]
    fn it_finds_the_hole_in_a_slab_and_every_state_and_step_of_its_path_is_free() {
        let start = [-1.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        let goal = [1.0, -1.0, 0.3, 0.0, 0.0, 0.0];
        let cfg = JointRrtConfig::default();
        let r = rrt_connect(&slab, &start, &[goal], &cfg, 3);
        let path = r.path.expect("a path through the hole");
        assert_eq!(path.first(), Some(&start));
        assert_eq!(path.last(), Some(&goal));
        for w in path.windows(2) {
            assert!(dist(&w[0], &w[1]) <= cfg.max_step + 1e-12);
            // Finer than the planner checked: the straight steps stay free too.
            for k in 0..=10 {
                assert!(slab(&lerp(&w[0], &w[1], k as f64 / 10.0)), "{:?}", w);
            }
        }
        assert!(
            path.iter().any(|q| q[0].abs() <= 0.1),
            "it crossed the slab"
        );
    }

    #[test]
    fn a_goal_walled_off_is_no_path_and_the_search_is_the_same_for_the_same_seed() {
        let closed = |q: &Joints| q[0].abs() > 0.1;
        let cfg = JointRrtConfig {
            iterations: 500,
            ..JointRrtConfig::default()
        };
        let start = [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let goal = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let r = rrt_connect(&closed, &start, &[goal], &cfg, 9);
        assert!(r.path.is_none());
        assert_eq!(r.iterations, 500);
        assert_eq!(r.unsearched, None, "it searched and spent its budget");
        assert_eq!(r, rrt_connect(&closed, &start, &[goal], &cfg, 9));
        let open = rrt_connect(&slab, &start, &[goal], &JointRrtConfig::default(), 9);
        assert_eq!(
            open,
            rrt_connect(&slab, &start, &[goal], &JointRrtConfig::default(), 9)
        );
    }

    #[test]
    fn a_search_without_a_free_goal_or_start_says_which_and_draws_no_sample() {
        let start = [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let (free_goal, walled_goal) = (
            [1.0, -1.0, 0.3, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        );
        let cfg = JointRrtConfig::default();
        let no_goal = rrt_connect(&slab, &start, &[walled_goal], &cfg, 1);
        assert_eq!(no_goal.unsearched, Some(Unsearched::NoGoalFree));
        let walled_start = [0.0, 0.5, 0.0, 0.0, 0.0, 0.0];
        assert!(!slab(&walled_start) && slab(&free_goal));
        let no_start = rrt_connect(&slab, &walled_start, &[walled_goal, free_goal], &cfg, 1);
        assert_eq!(no_start.unsearched, Some(Unsearched::StartNotFree));
        for r in [&no_goal, &no_start] {
            assert_eq!((r.path.as_ref(), r.iterations, r.nodes), (None, 0, 0));
        }
        // The goals, then the start: three tests, no sample.
        assert_eq!(no_start.checks, 3);
        assert_eq!(
            rrt_connect(&slab, &start, &[free_goal], &cfg, 1).unsearched,
            None
        );
    }
}
