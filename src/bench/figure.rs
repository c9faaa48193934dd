//! A benchmark's figures and how they print: a table, or one JSON line each.

pub struct Figure {
    pub case: String,
    pub metric: &'static str,
    pub value: f64,
    pub unit: &'static str,
}

impl Figure {
    pub fn new(
        case: impl Into<String>,
        metric: &'static str,
        value: f64,
        unit: &'static str,
    ) -> Figure {
        Figure {
            case: case.into(),
            metric,
            value,
            unit,
        }
    }
}

pub fn print(bench: &str, figures: &[Figure], json: bool) {
    if json {
        for f in figures {
            println!(
                "{}",
                serde_json::json!({"bench": bench, "case": f.case, "metric": f.metric, "value": f.value, "unit": f.unit})
            );
        }
    } else {
        println!(
            "{:<10} {:<22} {:<18} {:>14} unit",
            "bench", "case", "metric", "value"
        );
        for f in figures {
            println!(
                "{:<10} {:<22} {:<18} {:>14.3} {}",
                bench, f.case, f.metric, f.value, f.unit
            );
        }
    }
}
