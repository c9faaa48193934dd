//! Range checks of stage params for `TypedStage::validate`: geom's, and the masks' dilation;
//! each refusal names the param (its path in the step's params) and its rule.

use anyhow::{bail, Result};
pub use geom::checks::{at_least, non_negative, positive, within};

/// A dilation (positive) or erosion (negative) of masks, in pixels: at most `MAX_MORPH_PX`
/// either way.
pub fn morph_px(name: &str, v: i32) -> Result<()> {
    if v.unsigned_abs() > MAX_MORPH_PX {
        bail!("{name} must be within ±{MAX_MORPH_PX} px, got {v}");
    }
    Ok(())
}

/// The largest dilation or erosion of masks: more would leave no image (the bundled views are
/// 96–160 px across).
pub const MAX_MORPH_PX: u32 = 64;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dilation_check_holds_64_px_either_way() {
        assert!(morph_px("a", -64).is_ok() && morph_px("a", 64).is_ok());
        assert!(morph_px("a", 65).is_err() && morph_px("a", i32::MIN).is_err());
    }

    /// (stage, overrides, what the refusal must say): one field out of range each.
    const OUT_OF_RANGE: &[(&str, &str, &str)] = &[
        (
            "execute",
            r#"{"executor": {"max_step": 0}}"#,
            "executor.max_step must be finite and positive",
        ),
        (
            "execute",
            r#"{"executor": {"acc_limit": -1}}"#,
            "executor.acc_limit must be finite and positive",
        ),
        (
            "fields2d",
            r#"{"constants": {"epsilon": 0}}"#,
            "constants.epsilon must be finite and positive",
        ),
        (
            "fields2d",
            r#"{"constants": {"beta_o": -0.1}}"#,
            "constants.beta_o must be finite and non-negative",
        ),
        ("hull", r#"{"voxel": 0.5}"#, "voxel must be in [0.002, 0.2]"),
        (
            "hull",
            r#"{"z_max": 0.005}"#,
            "z_max must be finite and above voxel",
        ),
        (
            "hull",
            r#"{"goal_dilate_px": 100}"#,
            "goal_dilate_px must be within ±64 px",
        ),
        (
            "hull",
            r#"{"goal_shell": -0.01}"#,
            "goal_shell must be finite and non-negative",
        ),
        (
            "masks",
            r#"{"drop_goal_pct": 101}"#,
            "drop_goal_pct must be in [0, 100]",
        ),
        (
            "masks",
            r#"{"morph_px": -65}"#,
            "morph_px must be within ±64 px",
        ),
        ("starts", r#"{"uniform": 0}"#, "uniform must be at least 1"),
        ("render", r#"{"views": 0}"#, "views must be at least 1"),
        ("render", r#"{"height": 0}"#, "height must be at least 1"),
        ("preview", r#"{"scale": 17}"#, "scale must be at most 16"),
        ("preview", r#"{"views": 0}"#, "views must be at least 1"),
        (
            "gt_geometry",
            r#"{"density": 0}"#,
            "density must be finite and positive",
        ),
        (
            "gt_geometry",
            r#"{"density": 2e7}"#,
            "density must be at most 1e7",
        ),
        (
            "plan_rrt",
            r#"{"rrt": {"goal_bias": 1.5}}"#,
            "rrt.goal_bias must be in [0, 1]",
        ),
        (
            "plan_rrt",
            r#"{"rrt": {"iterations": 0}}"#,
            "rrt.iterations must be at least 1",
        ),
        (
            "plan_rrt",
            r#"{"rrt": {"bounds_min": [0.2, 0.8, 0.02]}}"#,
            "rrt.bounds_min[1] (0.8) must be below rrt.bounds_max[1] (0.7)",
        ),
        (
            "plan_rrt",
            r#"{"method": "npf_nav"}"#,
            "method `npf_nav` is not one this stage plans",
        ),
    ];

    #[test]
    fn a_stage_param_out_of_range_is_refused_when_the_plan_is_built_naming_the_stage_and_field() {
        let registry = crate::registry();
        for (stage, overrides, says) in OUT_OF_RANGE {
            let s = registry.get(stage).expect("a registered stage");
            assert!(
                s.normalize_params(&serde_json::json!({})).is_ok(),
                "{stage}: its defaults"
            );
            let v: serde_json::Value = serde_json::from_str(overrides).unwrap();
            let e = format!("{:#}", s.normalize_params(&v).unwrap_err());
            assert!(
                e.contains(&format!("params of stage `{stage}`")) && e.contains(says),
                "{stage} {overrides}: {e}"
            );
        }
    }
}
