//! The paper's reported numbers, for the tables' brackets. The executed, planning-only and
//! loss-ablation values are the paper's own macros, extracted by `scripts/paper_numbers.py`
//! into `reports/paper_numbers.csv`; the navfn-ablation counts are literals of its table.

use std::collections::HashMap;
use std::sync::OnceLock;

use stages::artifacts::Method;

fn macros() -> &'static HashMap<String, String> {
    static M: OnceLock<HashMap<String, String>> = OnceLock::new();
    M.get_or_init(|| {
        include_str!("../../reports/paper_numbers.csv")
            .lines()
            .skip(1)
            .filter_map(|l| {
                let (k, v) = l.split_once(',')?;
                Some((k.to_string(), v.trim_matches('"').to_string()))
            })
            .collect()
    })
}

fn get(name: &str) -> Option<String> {
    macros().get(name).cloned().filter(|v| v != "--")
}

fn scene_prefix(scene: &str) -> Option<&'static str> {
    match scene {
        "book" => Some("PoseBook"),
        "orange8" => Some("PoseVFour"),
        _ => None,
    }
}

/// Executed table: `metric` in SR, N, ExecN, CFGT, Plan, Exec, Traj, Link, OE.
pub fn executed(scene: &str, method: Method, metric: &str) -> Option<String> {
    let s = scene_prefix(scene)?;
    if metric == "N" {
        return get(&format!("{s}NpfN"));
    }
    let m = match method {
        Method::NpfNav => "Npf",
        Method::NpfImg => "NpfImg",
        Method::RrtRecon => "Rrt",
        Method::RrtGt => "Gt",
        _ => return None,
    };
    if metric == "OE" && !method.is_field() {
        return Some("0.0‡".into());
    }
    get(&format!("{s}{m}{metric}"))
}

/// Planning-only table: `metric` in N, SR, CFmesh, CFGT, Stall, Traj, ClearGT, PlanMs.
pub fn planning(scene: &str, method: Method, metric: &str) -> Option<String> {
    let s = scene_prefix(scene)?;
    let m = match method {
        Method::NpfNav => "NpfOff",
        Method::NpfImg => "NpfImgOff",
        Method::RrtRecon => "RrtSw",
        _ => return None,
    };
    get(&format!("{s}{m}{metric}"))
}

/// Loss-ablation table (book): `metric` in SR, CFGT, BlkCFGT, GQ, Stall.
pub fn loss_ablation(variant: &str, metric: &str) -> Option<String> {
    let name = match variant {
        "full" => "AblFull",
        "no_c" => "AblNoC",
        "no_g" => "AblNoG",
        "no_pot" => "AblNoPot",
        "no_mag" => "AblNoMag",
        "no_align" => "AblNoAlign",
        "no_mv" => "AblNoMv",
        "no_aniso" => "AblNoAniso",
        "erode10" => "SegErode",
        "dilate10" => "SegDilate",
        "drop_goal20" => "SegDrop",
        _ => return None,
    };
    get(&format!("{name}{metric}"))
}

/// Navfn-ablation table (orange8, 10 starts): [reach, collide, graze, clear].
pub fn navfn_ablation(variant: &str) -> Option<[u32; 4]> {
    Some(match variant {
        "inflation=3.5cm" => [10, 0, 5, 5],
        "inflation=7cm" | "rounds=3" | "geometry=hull" => [8, 0, 4, 6],
        "inflation=10cm" => [10, 1, 1, 8],
        "rounds=1" => [10, 2, 4, 4],
        "rounds=8" | "progress=with" => [10, 0, 1, 9],
        "geometry=recon" => [0, 6, 2, 2],
        "progress=without" => [7, 0, 2, 8],
        _ => return None,
    })
}
