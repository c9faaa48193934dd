//! Range checks of config fields for their `validate`: each refusal names the field (its path
//! where the config sits, e.g. `planner.lr`) and its rule.

use anyhow::{bail, Result};

/// Passes when `ok`; else the refusal "NAME must be RULE, got VALUE".
pub fn require(ok: bool, name: &str, rule: &str, v: impl std::fmt::Display) -> Result<()> {
    if !ok {
        bail!("{name} must be {rule}, got {v}");
    }
    Ok(())
}

/// Finite and above 0.
pub fn positive(name: &str, v: f64) -> Result<()> {
    require(v.is_finite() && v > 0.0, name, "finite and positive", v)
}

/// Finite and not below 0.
pub fn non_negative(name: &str, v: f64) -> Result<()> {
    require(
        v.is_finite() && v >= 0.0,
        name,
        "finite and non-negative",
        v,
    )
}

/// In [lo, hi].
pub fn within(name: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    require((lo..=hi).contains(&v), name, &format!("in [{lo}, {hi}]"), v)
}

/// A count of at least `min`.
pub fn at_least(name: &str, v: usize, min: usize) -> Result<()> {
    require(v >= min, name, &format!("at least {min}"), v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_check_passes_its_range_and_refuses_outside_it_naming_the_param() {
        assert!(positive("a", 1e-9).is_ok());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = positive("p.a", bad).unwrap_err().to_string();
            assert!(e.starts_with("p.a must be finite and positive"), "{e}");
        }
        assert!(non_negative("a", 0.0).is_ok());
        assert!(non_negative("a", -1e-12).is_err() && non_negative("a", f64::NAN).is_err());
        assert!(within("a", 1.0, 0.0, 1.0).is_ok() && within("a", 1.01, 0.0, 1.0).is_err());
        assert!(within("a", f64::NAN, 0.0, 1.0).is_err());
        assert!(at_least("a", 1, 1).is_ok() && at_least("a", 0, 1).is_err());
        let e = require(false, "p.b", "at least 2", 1)
            .unwrap_err()
            .to_string();
        assert_eq!(e, "p.b must be at least 2, got 1");
    }
}
