//! The one-screen summary printed after a run, and the small statistics it needs.

use std::fmt::Write;

use crate::data::records::{RolloutRecord, Status};
use crate::statistics::quantile;

/// A number for the summary: fixed decimals, "inf" for infinity, "-" for NaN.
pub fn num(x: f64, decimals: usize) -> String {
    if x.is_nan() {
        "-".into()
    } else if x.is_infinite() {
        if x > 0.0 { "inf".into() } else { "-inf".into() }
    } else {
        format!("{x:.decimals$}")
    }
}

fn spread(label: &str, unit: &str, v: &[f64], d: usize) -> String {
    format!(
        "{label:<22}min {} · p5 {} · p50 {} · p95 {} · max {} {unit}\n",
        num(quantile(v, 0.0), d),
        num(quantile(v, 0.05), d),
        num(quantile(v, 0.5), d),
        num(quantile(v, 0.95), d),
        num(quantile(v, 1.0), d)
    )
}

/// The summary of one point's rollouts; `uav_effort` is each UAV's mean control effort.
pub fn summarize(rows: &[RolloutRecord], uav_effort: &[f64], has_obstacles: bool) -> String {
    let n_uavs = uav_effort.len().max(1);
    let mut out = String::new();
    let n = rows.len();
    let ok = rows.iter().filter(|r| r.status == Status::Ok).count();
    let _ = writeln!(out, "{:<22}{n} ({ok} ok, {} nonfinite)", "rollouts", n - ok);
    let count = |f: &dyn Fn(&RolloutRecord) -> u32| {
        (
            rows.iter().filter(|r| f(r) > 0).count(),
            rows.iter().map(|r| u64::from(f(r))).sum::<u64>(),
        )
    };
    let (c_roll, c_ev) = count(&|r| r.collisions);
    let _ = writeln!(
        out,
        "{:<22}{c_roll} of {n} rollouts ({c_ev} events below the collision distance)",
        "collisions"
    );
    let (s_roll, s_ev) = count(&|r| r.safety_violations);
    let _ = writeln!(
        out,
        "{:<22}{s_roll} of {n} rollouts ({s_ev} events below d_min)",
        "safety violations"
    );
    let col = |f: &dyn Fn(&RolloutRecord) -> f64| rows.iter().map(f).collect::<Vec<f64>>();
    out.push_str(&spread("min separation", "m", &col(&|r| r.min_separation_m), 3));
    if has_obstacles {
        let (h_roll, h_ev) = count(&|r| r.obstacle_hits);
        let _ = writeln!(
            out,
            "{:<22}{h_roll} of {n} rollouts ({h_ev} events)",
            "obstacle hits"
        );
        out.push_str(&spread(
            "obstacle clearance",
            "m",
            &col(&|r| r.min_obstacle_clearance_m.unwrap_or(f64::NAN)),
            2,
        ));
    }
    let rec = col(&|r| r.recovery_time_s);
    let never = rec.iter().filter(|x| x.is_infinite()).count();
    out.push_str(&spread("recovery time", "s", &rec, 2));
    if never > 0 {
        let _ = writeln!(
            out,
            "{:<22}{never} rollouts end with a neighbour still within r1",
            ""
        );
    }
    out.push_str(&spread(
        "formation error final",
        "m",
        &col(&|r| r.formation_error_final_m),
        3,
    ));
    out.push_str(&spread(
        "formation error max",
        "m",
        &col(&|r| r.formation_error_max_m),
        3,
    ));
    let effort: Vec<f64> = col(&|r| r.control_effort / n_uavs as f64);
    let mean = effort.iter().sum::<f64>() / effort.len().max(1) as f64;
    let _ = writeln!(out, "{:<22}{} m/s per UAV (mean)", "control effort", num(mean, 1));
    if uav_effort.len() <= 12 {
        let each: Vec<String> = uav_effort
            .iter()
            .enumerate()
            .map(|(i, e)| format!("U{} {}", i + 1, num(*e, 1)))
            .collect();
        let _ = writeln!(out, "{:<22}{}", "  by UAV (mean)", each.join(" · "));
    }
    out
}
