//! `executed.json`: per trial the joint trajectory, time stamps and TCP path, or the refusal.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Trial {
    pub start_id: usize,
    pub blocked: bool,
    pub stall: bool,
    /// The plan's record, passed on to the audit ([`crate::artifacts::StartPlan::rescued`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub rescued: bool,
    /// Where the plan's first descent stalled: (distance m, angle °) to the goal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_stall: Option<(f64, f64)>,
    #[serde(flatten)]
    pub executed: geom::execute::Executed,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExecutedJson {
    pub method: super::Method,
    /// The plans' reach criterion, passed on to the audit (absent: the grasp pose).
    #[serde(default, skip_serializing_if = "geom::audit::Reach::is_pose")]
    pub reach: geom::audit::Reach,
    pub trials: Vec<Trial>,
}
