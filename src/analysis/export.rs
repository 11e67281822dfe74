//! `fmc bench --export FILE`: the bench's scenario resolved to exactly what the step reads (the
//! parameters, switches and graph of docs/model.md §2-9, each exported rollout's start and
//! obstacles), with what fmc's plain CPU step in f64 measures on those rollouts. A port of the
//! step in another language (`scripts/jax-bench`, `scripts/c-bench`) flies the file and checks
//! its metrics against these before it reports a rate, so a comparison of speeds is a
//! comparison of the same work.
//! The format is in docs/performance.md ("Ports of the step").

use std::io::Write as _;
use std::path::Path;

use serde_json::{Value, json};

use crate::data::dataset::write_atomic;
use crate::error::{Error, Result};
use crate::model::plan::Plan;
use crate::run::cpu::simulate;

/// The value of the file's `format` field.
pub const FORMAT: &str = "fmc step export 1";

/// Rollouts exported with their starts and reference metrics (the port replicates them for its
/// timed batch).
pub const MAX_EXPORTED_ROLLOUTS: u32 = 8;

/// A float as JSON: a number when finite, else the string "inf", "-inf" or "nan" (JSON has no
/// such numbers, and null means "no value" here).
fn num(x: f64) -> Value {
    if x.is_finite() {
        json!(x)
    } else if x.is_nan() {
        json!("nan")
    } else if x > 0.0 {
        json!("inf")
    } else {
        json!("-inf")
    }
}

/// Writes the export of `plan` (point 0, rollouts `0..min(rollouts, MAX_EXPORTED_ROLLOUTS)`) to
/// `path`, atomically.
pub fn export(plan: &Plan, rollouts: u32, path: &Path) -> Result<()> {
    let world = plan.world_keys();
    let r = &plan.config.randomize;
    let mut off: Vec<&str> = world;
    if r.link_loss_probability > 0.0 {
        off.push("randomize.link_loss_probability");
    }
    if r.neighbour_position_sigma_m > 0.0 {
        off.push("randomize.neighbour_position_sigma_m");
    }
    if r.neighbour_velocity_sigma_mps > 0.0 {
        off.push("randomize.neighbour_velocity_sigma_mps");
    }
    if !off.is_empty() {
        return Err(Error::Flag {
            flag: "--export",
            message: format!(
                "exports the paper's step only (still air, instant lossless exact messages, the kinematic vehicle); these --set keys are beyond it: {}. Leave them out of the export",
                off.join(", ")
            ),
        });
    }
    let model = plan.model::<f64>();
    let p = &model.params;
    let sw = &model.switches;
    let g = &model.graph;
    let v3 = |a: [f64; 3]| json!(a);
    let exported = rollouts.min(MAX_EXPORTED_ROLLOUTS);
    let mut rows = Vec::new();
    for rollout in 0..exported {
        let start = plan.start(0, rollout);
        let env = plan.rollout_env::<f64>(0, rollout);
        let result = simulate(plan, &model, 0, rollout);
        let rec = &result.rollout;
        let uavs: Vec<Value> = result
            .uavs
            .iter()
            .map(|u| {
                json!({
                    "min_separation_m": num(u.min_separation_m),
                    "control_effort": num(u.control_effort),
                    "max_speed_deviation_mps": num(u.max_speed_deviation_mps),
                })
            })
            .collect();
        rows.push(json!({
            "rollout": rollout,
            "pos": start.states.iter().map(|s| v3(s.pos)).collect::<Vec<_>>(),
            "vel": start.states.iter().map(|s| v3(s.vel)).collect::<Vec<_>>(),
            "obstacles": env.obstacles.iter().map(|o| json!({"center": o.center, "radius": o.radius, "vel": o.vel})).collect::<Vec<_>>(),
            "reference": {
                "status": rec.status.as_str(),
                "steps_completed": rec.steps_completed,
                "min_separation_m": num(rec.min_separation_m),
                "collisions": rec.collisions,
                "safety_violations": rec.safety_violations,
                "min_obstacle_clearance_m": rec.min_obstacle_clearance_m.map(num),
                "obstacle_hits": rec.obstacle_hits,
                "obstacle_violations": rec.obstacle_violations,
                "at_start": {
                    "collisions": rec.at_start.collisions,
                    "safety_violations": rec.at_start.safety_violations,
                    "obstacle_hits": rec.at_start.obstacle_hits,
                    "obstacle_violations": rec.at_start.obstacle_violations,
                },
                "recovery_time_s": rec.recovery_time_s.map(num),
                "formation_error_final_m": num(rec.formation_error_final_m),
                "formation_error_rms_m": num(rec.formation_error_rms_m),
                "formation_error_max_m": num(rec.formation_error_max_m),
                "control_effort": num(rec.control_effort),
                "uavs": uavs,
            },
        }));
    }
    let doc = json!({
        "format": FORMAT,
        "fmc": env!("CARGO_PKG_VERSION"),
        "reference": "fmc's plain CPU step in f64 (src/run/cpu), point 0",
        "uavs": plan.n,
        "steps": plan.steps,
        "rollouts_in_bench": rollouts,
        "params": {
            "dt": p.dt, "d_min": p.d_min, "r1": p.r1, "r2": p.r2, "d_max": p.d_max,
            "b_over_c": p.b_over_c, "c": p.c, "od_min": p.od_min, "od_max": p.od_max,
            "ob_over_c": p.ob_over_c, "oc": p.oc, "gamma": p.gamma, "tau": p.tau,
            "v_sat": p.v_sat, "v_min": p.v_min, "v_max": p.v_max, "theta_max": p.theta_max,
            "a_t_max": p.a_t_max, "a_n_max": p.a_n_max,
            "collision_distance": p.collision_distance,
        },
        "switches": { "iapf": sw.iapf, "aux": sw.aux, "nsb": sw.nsb, "active_set": sw.active_set.as_str() },
        "windows": {
            "final_from_step": plan.windows.final_from_step,
            "settle_from_step": plan.windows.settle_from_step,
        },
        "graph": {
            "row_start": g.row_start,
            "src": g.src,
            "weight": g.edge.iter().map(|e| e.weight).collect::<Vec<_>>(),
            "k": g.edge.iter().map(|e| e.k).collect::<Vec<_>>(),
            "rel_offset": g.edge.iter().map(|e| v3(e.rel_offset)).collect::<Vec<_>>(),
        },
        "rollouts": rows,
    });
    write_atomic(path, |f| {
        serde_json::to_writer(&mut *f, &doc)
            .map_err(std::io::Error::from)
            .and_then(|()| f.write_all(b"\n"))
            .map_err(|e| Error::Write {
                path: path.to_path_buf(),
                message: e.to_string(),
            })
    })
}
