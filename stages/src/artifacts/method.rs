//! The planning methods a study compares: each plan, execution, audit and table row names one.

use serde::{Deserialize, Serialize};

/// A planning method, in the tables' order: the paper's four, then ours beyond it. Written in
/// files and params as its snake-case name (`npf_nav`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// RRT* on the reconstruction's surface samples (the gripper alone).
    RrtRecon,
    /// RRT* on ground truth's surface samples (the gripper alone).
    RrtGt,
    /// The field trained on the images, descended (no navigation function).
    NpfImg,
    /// The field with the navigation function distilled into it, descended.
    NpfNav,
    /// That descent carried out in the UR10's joints, every link kept off the hull.
    NpfArm,
    /// Joint-space RRT-Connect, the whole arm checked against the reconstruction.
    RrtArmRecon,
    /// Joint-space RRT-Connect, the whole arm checked against ground truth.
    RrtArmGt,
}

/// Which stage plans a method.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Planner {
    /// `plan_npf`: the gripper descends a field.
    Field,
    /// `plan_arm`: the arm descends a field in joint space.
    FieldArm,
    /// `plan_rrt`: RRT* for the gripper.
    Rrt,
    /// `plan_rrt_arm`: RRT-Connect in joint space.
    RrtArm,
}

impl Method {
    pub const ALL: [Method; 7] = [
        Method::RrtRecon,
        Method::RrtGt,
        Method::NpfImg,
        Method::NpfNav,
        Method::NpfArm,
        Method::RrtArmRecon,
        Method::RrtArmGt,
    ];

    /// The name in files, params and logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::RrtRecon => "rrt_recon",
            Method::RrtGt => "rrt_gt",
            Method::NpfImg => "npf_img",
            Method::NpfNav => "npf_nav",
            Method::NpfArm => "npf_arm",
            Method::RrtArmRecon => "rrt_arm_recon",
            Method::RrtArmGt => "rrt_arm_gt",
        }
    }

    /// The name in the reports' tables.
    pub fn title(self) -> &'static str {
        match self {
            Method::RrtRecon => "Recon. + RRT*",
            Method::RrtGt => "GT geometry + RRT*",
            Method::NpfImg => "NPF SE(3), image only",
            Method::NpfNav => "NPF SE(3) + nav. function",
            Method::NpfArm => "NPF + nav. function, whole arm (beyond the paper)",
            Method::RrtArmRecon => "Recon. + joint RRT-Connect, whole arm (beyond)",
            Method::RrtArmGt => "GT geometry + joint RRT-Connect, whole arm (beyond)",
        }
    }

    pub fn planner(self) -> Planner {
        match self {
            Method::NpfImg | Method::NpfNav => Planner::Field,
            Method::NpfArm => Planner::FieldArm,
            Method::RrtRecon | Method::RrtGt => Planner::Rrt,
            Method::RrtArmRecon | Method::RrtArmGt => Planner::RrtArm,
        }
    }

    /// Planned by descending a field (the rows with training curves and field figures).
    pub fn is_field(self) -> bool {
        matches!(self.planner(), Planner::Field | Planner::FieldArm)
    }

    /// The stage `stage` (planning with `planner`) accepts only its own methods: the error names
    /// the stage's choices.
    pub fn check_planner(self, planner: Planner, stage: &str) -> anyhow::Result<()> {
        if self.planner() == planner {
            return Ok(());
        }
        let valid: Vec<&str> = Method::ALL
            .iter()
            .filter(|m| m.planner() == planner)
            .map(|m| m.as_str())
            .collect();
        anyhow::bail!(
            "{stage}: method `{self}` is not one this stage plans (valid: {})",
            valid.join(", ")
        )
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_method_is_written_as_its_name_and_read_back() {
        for m in Method::ALL {
            let json = serde_json::to_value(m).unwrap();
            assert_eq!(json, serde_json::Value::String(m.as_str().into()));
            assert_eq!(serde_json::from_value::<Method>(json).unwrap(), m);
        }
        assert!(serde_json::from_str::<Method>("\"npf\"").is_err());
    }

    #[test]
    fn the_tables_order_is_the_enums_order() {
        let mut sorted = Method::ALL;
        sorted.sort();
        assert_eq!(sorted, Method::ALL);
    }

    #[test]
    fn a_stage_refuses_a_method_it_does_not_plan_naming_its_own() {
        assert!(Method::RrtGt
            .check_planner(Planner::Rrt, "plan_rrt")
            .is_ok());
        let e = Method::NpfNav
            .check_planner(Planner::Rrt, "plan_rrt")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("npf_nav") && e.contains("rrt_recon, rrt_gt"),
            "{e}"
        );
    }
}
