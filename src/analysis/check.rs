//! `fmc check`: a run file validated and explained before anything runs: the sweep, the
//! formation, each edge's gain and where its desired length falls in the IAPF domain, the
//! obstacles, and the topology analysis (spanning tree, Laplacian eigenvalues, γ_c).

use std::fmt::Write as _;
use std::path::Path;

use crate::error::Result;
use crate::model::config::{DelayCompensation, KSpec};
use crate::model::delay_margin;
use crate::model::plan::Plan;
use crate::model::sweep::Study;
use crate::model::topology;

/// `fmc check`: the resolved plan and the topology analysis, as text.
pub fn check(file: &Path) -> Result<String> {
    let study = crate::model::sweep::load(file, crate::model::sweep::Overrides::default())?;
    let plan = &study.points[0].plan;
    let mut o = String::new();
    let _ = writeln!(o, "{}: valid", file.display());
    sweep_section(&mut o, &study);
    plan_section(&mut o, plan);
    world_line(&mut o, plan);
    edges_section(&mut o, plan);
    obstacles_section(&mut o, plan);
    topology_section(&mut o, plan);
    margins_by_point(&mut o, &study);
    notes_section(&mut o, plan);
    Ok(o)
}

/// The points of a sweep (the first 20).
fn sweep_section(o: &mut String, study: &Study) {
    if !study.keys.is_empty() {
        let _ = writeln!(
            o,
            "{:<12}{} points over {}: {} rollouts, {:.3e} agent-steps in all",
            "sweep",
            study.points.len(),
            study.keys.join(", "),
            study.rollouts(),
            study.agent_steps()
        );
        for p in study.points.iter().take(20) {
            let v: Vec<String> = p
                .values
                .iter()
                .map(|(k, v)| format!("{k} = {}", crate::model::sweep::show(v)))
                .collect();
            let _ = writeln!(o, "  point {:>4}: {}", p.index, v.join(", "));
        }
        if study.points.len() > 20 {
            let _ = writeln!(o, "  … {} more points", study.points.len() - 20);
        }
        let _ = writeln!(o, "(the plan below is point 0's)");
    }
}

/// Name, formation, the size of the work and the readings.
fn plan_section(o: &mut String, plan: &Plan) {
    let c = &plan.config;
    let _ = writeln!(o, "{:<12}{}", "name", c.name);
    let _ = writeln!(
        o,
        "{:<12}{} UAVs, {} edges, {} obstacles",
        "formation",
        plan.n,
        plan.edges.len(),
        c.obstacles.len()
    );
    let _ = writeln!(
        o,
        "{:<12}1 point × {} rollouts × {} steps ({} s at dt {} s) × {} UAVs = {:.3e} agent-steps",
        "work",
        plan.rollouts(),
        plan.steps,
        c.run.duration_s,
        c.run.dt_s,
        plan.n,
        plan.agent_steps()
    );
    let _ = writeln!(
        o,
        "{:<12}IAPF {}, NSB {} (active set {}), aux term {}, k {}, γ {}, seed {}, position jitter σ {} m",
        "readings",
        if c.iapf.enabled { "on" } else { "off" },
        if c.nsb.enabled { "on" } else { "off" },
        c.nsb.active_set.as_str(),
        if c.obstacle_field.aux { "on" } else { "off" },
        match c.iapf.k {
            KSpec::Auto => "auto (eq 11 per edge)".to_string(),
            KSpec::Value(k) => k.to_string(),
        },
        c.consensus.gamma,
        c.run.seed,
        c.randomize.initial_position_sigma_m
    );
}

/// The world of docs/model.md §11-13 the run file switches on, and which kernels run it.
fn world_line(o: &mut String, plan: &Plan) {
    let c = &plan.config;
    if plan.world_keys().is_empty() {
        return;
    }
    let mut parts = Vec::new();
    let (l, r, w) = (&c.links, &c.randomize, &c.wind);
    let most = c.max_delay_steps() as f64 * c.run.dt_s;
    if most > 0.0 {
        let comp = if l.delay_compensation == DelayCompensation::Extrapolate {
            "dead-reckoned"
        } else {
            "raw"
        };
        if most > l.delay_s {
            parts.push(format!(
                "delay {} to {} s ({comp})",
                short(l.delay_s),
                short(most)
            ));
        } else {
            parts.push(format!("delay {} s ({comp})", short(l.delay_s)));
        }
    }
    if l.lost_message == crate::model::config::LostMessage::Hold {
        parts.push("lost messages held".into());
    }
    if r.own_position_sigma_m > 0.0 || r.own_velocity_sigma_mps > 0.0 {
        parts.push(format!(
            "own-state error σ {} m, {} m/s",
            short(r.own_position_sigma_m),
            short(r.own_velocity_sigma_mps)
        ));
    }
    if w.velocity_mps.iter().any(|x| *x != 0.0) || w.speed_sigma_mps > 0.0 {
        let v = w.velocity_mps;
        parts.push(format!(
            "wind ({}, {}, {}) m/s (speed σ {} m/s, direction σ {}°)",
            short(v[0]),
            short(v[1]),
            short(v[2]),
            short(w.speed_sigma_mps),
            short(w.direction_sigma_deg)
        ));
    }
    if let Some(sig) = w.gust_sigma() {
        let len = w.gust_length();
        parts.push(format!(
            "Dryden gusts σ ({}, {}, {}) m/s, L ({}, {}, {}) m, shared ρ = {}",
            short(sig[0]),
            short(sig[1]),
            short(sig[2]),
            short(len[0]),
            short(len[1]),
            short(len[2]),
            short(w.gust_correlation)
        ));
    }
    if c.uav.model == crate::model::config::VehicleModel::BankToTurn {
        parts.push(format!(
            "bank-to-turn vehicle (bank ≤ {:.1}°, roll rate ≤ {}°/s)",
            c.bank_max_deg(),
            short(c.uav.bank_to_turn.roll_rate_max_dps)
        ));
    }
    let _ = writeln!(
        o,
        "{:<12}{}; runs on the CPU (lane kernel or plain step), not on the GPU yet",
        "world",
        parts.join(", ")
    );
}

/// Each edge's weight, gain and where its desired length falls in the IAPF domain.
fn edges_section(o: &mut String, plan: &Plan) {
    let c = &plan.config;
    let _ = writeln!(
        o,
        "\nedges (i receives from j)\n  {:>4} {:>4} {:>8} {:>10} {:>12}  field at the desired length",
        "i", "j", "a_ij", "k_ij 1/s", "desired m"
    );
    let a = &c.iapf;
    for e in &plan.edges {
        let d = e.desired_length;
        let zone = if d <= a.d_min_m {
            "inside d_min!"
        } else if d <= a.r1_m {
            "repulsive part of D"
        } else if d <= a.r2_m {
            "deadband (r1, r2]: no IAPF"
        } else if d <= a.d_max_m {
            "attractive part of D: IAPF acts at rest"
        } else {
            "beyond d_max: no IAPF"
        };
        let _ = writeln!(
            o,
            "  {:>4} {:>4} {:>8} {:>10.5} {:>12.3}  {zone}",
            e.to + 1,
            e.from + 1,
            e.weight,
            e.k,
            d
        );
    }
}

/// The listed obstacles.
fn obstacles_section(o: &mut String, plan: &Plan) {
    let c = &plan.config;
    if !c.obstacles.is_empty() {
        let _ = writeln!(o, "\nobstacles (centre at t = 0, radius, velocity)");
        for (k, ob) in c.obstacles.iter().enumerate() {
            let _ = writeln!(
                o,
                "  {:>3}  ({:.1}, {:.1}, {:.1}) m  r {} m  v ({}, {}, {}) m/s",
                k + 1,
                ob.center_m[0],
                ob.center_m[1],
                ob.center_m[2],
                ob.radius_m,
                ob.velocity_mps[0],
                ob.velocity_mps[1],
                ob.velocity_mps[2]
            );
        }
    }
}

/// Spanning tree, Laplacian eigenvalues, γ_c and the verdict on γ.
fn topology_section(o: &mut String, plan: &Plan) {
    let c = &plan.config;
    let weighted: Vec<(usize, usize, f64)> = plan.edges.iter().map(|e| (e.from, e.to, e.weight)).collect();
    let an = topology::analyse(plan.n, &weighted, c.consensus.gamma);
    let _ = writeln!(o, "\ntopology");
    if an.roots.is_empty() {
        let _ = writeln!(
            o,
            "  directed spanning tree: NO — consensus cannot bring the formation together"
        );
    } else {
        let roots: Vec<String> = an.roots.iter().map(|r| format!("U{r}")).collect();
        let _ = writeln!(
            o,
            "  directed spanning tree: yes (possible roots: {})",
            roots.join(" ")
        );
    }
    let ev: Vec<String> = an
        .eigenvalues
        .iter()
        .map(|m| {
            // A part that rounds to zero prints as 0.0000, never -0.0000.
            let part = |x: f64| if x.abs() < 5e-5 { 0.0 } else { x };
            if m.im.abs() < 1e-9 {
                format!("{:.4}", part(m.re))
            } else {
                format!("{:.4}{:+.4}i", part(m.re), part(m.im))
            }
        })
        .collect();
    let _ = writeln!(o, "  Laplacian eigenvalues (L = D − A): {}", ev.join(", "));
    let _ = writeln!(o, "  critical gain γ_c = {:.4}", an.gamma_critical);
    let verdict = if c.consensus.gamma > an.gamma_critical && an.decay_rate < 0.0 {
        format!(
            "γ = {} > γ_c: the double-integrator consensus (22) converges (slowest closed-loop root Re = {:.4} 1/s)",
            c.consensus.gamma, an.decay_rate
        )
    } else {
        format!(
            "γ = {} ≤ γ_c: the double-integrator consensus (22) does NOT converge",
            c.consensus.gamma
        )
    };
    let _ = writeln!(o, "  {verdict}");
    let _ = writeln!(
        o,
        "  (the autopilot lag and limits of the UAV model make this necessary, not sufficient)"
    );
    delay_margin_lines(o, plan, &weighted);
}

/// The delay margin of the consensus (docs/model.md §11) and the verdict on the configured delay.
fn delay_margin_lines(o: &mut String, plan: &Plan, weighted: &[(usize, usize, f64)]) {
    let c = &plan.config;
    let l = &c.links;
    let extrapolate = l.delay_compensation == DelayCompensation::Extrapolate;
    let reading = if extrapolate {
        "dead-reckoned positions"
    } else {
        "raw delayed states"
    };
    let worst = c.max_delay_steps() as f64 * c.run.dt_s;
    let configured = if worst > 0.0 {
        if worst > l.delay_s {
            format!("messages {} to {} s late", short(l.delay_s), short(worst))
        } else {
            format!("delay_s = {} s", short(l.delay_s))
        }
    } else {
        "no delay configured".to_string()
    };
    if plan.n > delay_margin::MAX_UAVS {
        let _ = writeln!(
            o,
            "  delay margin: not computed (formation of {} UAVs; fmc computes it up to {}); {configured}",
            plan.n,
            delay_margin::MAX_UAVS
        );
        return;
    }
    let lp = delay_margin::Loop::new(plan.n, weighted, c.consensus.gamma, extrapolate);
    match lp.margin() {
        delay_margin::Margin::At { tau, omega } => {
            let verdict = if worst == 0.0 {
                String::new()
            } else if worst < tau {
                format!(
                    ": {configured} is inside it ({:.0}% of the margin)",
                    100.0 * worst / tau
                )
            } else {
                format!(": {configured} is BEYOND it, the linearized consensus does not converge")
            };
            let _ = writeln!(
                o,
                "  delay margin: {tau:.4} s (uniform delay of every received state, {reading}; the loop crosses at ω = {omega:.3} rad/s){verdict}"
            );
        }
        delay_margin::Margin::UnstableAtZero => {
            let _ = writeln!(
                o,
                "  delay margin: 0 s (the consensus does not converge even without delay); {configured}"
            );
        }
        delay_margin::Margin::Beyond(t) => {
            let _ = writeln!(
                o,
                "  delay margin: > {t:.1} s (stable at every uniform delay up to {t:.1} s, {reading}); {configured}"
            );
        }
    }
    let _ = writeln!(
        o,
        "  (of the linearized consensus without IAPF, limits or autopilot lag: a guide, not a guarantee)"
    );
}

/// Where a sweep varies what the delay margin depends on (the graph, γ, the compensation) or
/// the delay itself: the margin and the verdict of each distinct point (the first 20).
fn margins_by_point(o: &mut String, study: &Study) {
    let varies = study
        .keys
        .iter()
        .any(|k| k.starts_with("consensus.") || k.starts_with("links.") || k.starts_with("formation."));
    if study.points.len() < 2 || !varies {
        return;
    }
    let _ = writeln!(
        o,
        "
delay margin by point (of the linearized consensus, as above)
  {:>5} {:>8} {:>12} {:>11} {:>13}  verdict",
        "point", "γ", "compensation", "margin s", "worst delay s"
    );
    // (edges with their weights' bits, γ's bits, extrapolate) → margin.
    type LoopKey = (Vec<(usize, usize, u64)>, u64, bool);
    let mut seen: Vec<(LoopKey, f64)> = Vec::new();
    for p in study.points.iter().take(20) {
        let (plan, c) = (&p.plan, &p.plan.config);
        let extrapolate = c.links.delay_compensation == DelayCompensation::Extrapolate;
        let worst = c.max_delay_steps() as f64 * c.run.dt_s;
        let edges: Vec<(usize, usize, f64)> = plan.edges.iter().map(|e| (e.from, e.to, e.weight)).collect();
        let key = (
            edges
                .iter()
                .map(|e| (e.0, e.1, e.2.to_bits()))
                .collect::<Vec<_>>(),
            c.consensus.gamma.to_bits(),
            extrapolate,
        );
        let margin = match seen.iter().find(|s| s.0 == key) {
            Some(s) => s.1,
            None if plan.n > delay_margin::MAX_UAVS => f64::NAN,
            None => {
                let m = match delay_margin::Loop::new(plan.n, &edges, c.consensus.gamma, extrapolate).margin()
                {
                    delay_margin::Margin::At { tau, .. } => tau,
                    delay_margin::Margin::UnstableAtZero => 0.0,
                    delay_margin::Margin::Beyond(_) => f64::INFINITY,
                };
                seen.push((key, m));
                m
            }
        };
        let verdict = if margin.is_nan() {
            "not computed (over 40 UAVs)"
        } else if worst < margin {
            "inside"
        } else {
            "BEYOND: does not converge"
        };
        let _ = writeln!(
            o,
            "  {:>5} {:>8} {:>12} {:>11.4} {:>13}  {verdict}",
            p.index,
            short(c.consensus.gamma),
            if extrapolate { "extrapolate" } else { "none" },
            margin,
            short(worst)
        );
    }
    if study.points.len() > 20 {
        let _ = writeln!(o, "  … {} more points", study.points.len() - 20);
    }
}

/// A number as short as it reads exactly.
fn short(x: f64) -> String {
    format!("{}", (x * 1e9).round() / 1e9)
}

/// Notes on what the user may not expect: an empty settle window, initial pairs inside d_min.
fn notes_section(o: &mut String, plan: &Plan) {
    let (c, a) = (&plan.config, &plan.config.iapf);
    if c.metrics.settle_s >= c.run.duration_s {
        let _ = writeln!(
            o,
            "\nnote: metrics.settle_s = {} s is not inside the {} s horizon: formation_error_max_m will be NaN",
            c.metrics.settle_s, c.run.duration_s
        );
    }
    // Initial pairs already inside the safety distance.
    let init = &plan.positions; // before jitter
    let mut close = Vec::new();
    for i in 0..plan.n {
        for j in i + 1..plan.n {
            let d = crate::model::step::norm(crate::model::step::sub(init[i], init[j]));
            if d < a.d_min_m {
                close.push(format!("U{}–U{} {:.3} m", i + 1, j + 1, d));
            }
        }
    }
    if !close.is_empty() {
        let _ = writeln!(
            o,
            "\nnote: initial pairs closer than d_min = {} m: {}",
            a.d_min_m,
            close.join(", ")
        );
    }
}
