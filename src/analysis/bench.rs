//! `fmc bench`: agent-steps per second of the step on each backend, warm-up then repeated timed
//! runs of one batch (no Parquet, no summary), median, min and max. An agent-step is one UAV
//! advanced one step with its neighbour and obstacle terms and the metrics.

use std::fmt::Write as _;
use std::time::Instant;

use serde_json::json;

use crate::data::dataset::Unit;
use crate::error::{Error, Result};
use crate::model::Precision;
use crate::run::cpu::CpuKernel;
use crate::run::executor::{CpuExecutor, Executor, GpuExecutor};
use crate::run::gpu::KernelLayout;

/// Options of `fmc bench`.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Run the CPU path.
    pub cpu: bool,
    /// Run the GPU path (any adapter, software included).
    pub gpu: bool,
    /// UAVs (5 with the ring default: the paper scenario; otherwise a wedge, `[formation.shape]`).
    pub uavs: usize,
    /// Topology of a generated formation (`ring`, `k-nearest`, `tree`, `random-spanning`, `complete`).
    pub topology: String,
    /// Random spheres ahead of the formation.
    pub obstacles: u32,
    /// Rollouts per batch.
    pub rollouts: u32,
    /// Steps per rollout.
    pub steps: u64,
    /// Timed repetitions after one warm-up.
    pub repeats: usize,
    /// CPU precision.
    pub precision: Precision,
    /// CPU steps to measure, one row each.
    pub kernels: Vec<CpuKernel>,
    /// GPU kernel layouts to measure, one row each (None: the one `auto` picks).
    pub gpu_layouts: Vec<Option<KernelLayout>>,
    /// CPU threads.
    pub threads: Option<usize>,
    /// JSON instead of a table.
    pub json: bool,
    /// `--set KEY=VALUE`: run-file keys set on top of the bench's scenario (for example
    /// `links.delay_s=0.1`), in order.
    pub sets: Vec<String>,
    /// Instead of timing the GPU kernels, run each once rewritten to count what it executes and
    /// report operations per agent-step (`src/run/gpu/ops.rs`).
    pub op_counts: bool,
    /// Instead of timing, write the scenario and fmc's f64 reference metrics of its first
    /// rollouts to this file ([`crate::analysis::export`]).
    pub export: Option<std::path::PathBuf>,
}

/// The bench's run file with `sets` applied: each `KEY=VALUE` puts the TOML value (a bare word
/// is taken as a string) at the dotted path, creating tables as needed.
fn with_sets(text: &str, sets: &[String]) -> Result<String> {
    if sets.is_empty() {
        return Ok(text.to_string());
    }
    let mut doc: toml::Table = text.parse().expect("the bench's own file parses");
    for set in sets {
        let bad = |why: &str| Error::Flag {
            flag: "--set",
            message: format!(
                "{set:?}: {why}; write KEY=VALUE with a dotted run-file key, such as links.delay_s=0.1 or wind.turbulence=moderate"
            ),
        };
        let (key, value) = set.split_once('=').ok_or_else(|| bad("no `=`"))?;
        let (key, value) = (key.trim(), value.trim());
        if key.is_empty() || value.is_empty() {
            return Err(bad("an empty key or value"));
        }
        let value = format!("v = {value}")
            .parse::<toml::Table>()
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        let parts: Vec<&str> = key.split('.').collect();
        let mut at = &mut doc;
        for part in &parts[..parts.len() - 1] {
            at = at
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .ok_or_else(|| bad("a part of the key is a value, not a table"))?;
        }
        at.insert(parts[parts.len() - 1].to_string(), value);
    }
    Ok(toml::to_string(&doc).expect("serializes"))
}

/// The run file a bench measures.
pub fn bench_config(o: &BenchOptions) -> String {
    let dt = 0.02;
    let mut t = format!(
        "name = \"bench\"\n[run]\nduration_s = {}\ndt_s = {dt}\nrollouts = {}\n",
        o.steps as f64 * dt,
        o.rollouts
    );
    if o.uavs == 5 && o.topology == "paper" {
        t.push_str("[formation]\npreset = \"paper\"\n");
    } else {
        let _ = write!(
            t,
            "[formation]\nreference_m = [0.0, 0.0, 1000.0]\ninitial_speed_mps = 35.0\nshape = {{ kind = \"wedge\", count = {} }}\ntopology = {{ kind = \"{}\" }}\nallow_disconnected = true\n[iapf]\nk = \"auto\"\n",
            o.uavs, o.topology
        );
    }
    let _ = write!(
        t,
        "[randomize]\ninitial_position_sigma_m = 0.1\n[randomize.random_obstacles]\ncount = {}\nalong_min_m = 300.0\nalong_max_m = 3000.0\ncorridor_radius_m = 50.0\n[obstacle_field]\nb = 1000.0\nc = 100.0\n",
        o.obstacles
    );
    t
}

/// `fmc bench --op-counts`: each GPU kernel layout asked for, run once on the bench's batch
/// rewritten to count what it executes; operations per agent-step, by kind.
fn op_counts(
    o: &BenchOptions,
    study: &crate::model::sweep::Study,
    unit: Unit,
    agent_steps: f64,
) -> Result<String> {
    let plan = &study.points[0].plan;
    let mut ex = GpuExecutor::open(true, None).map_err(|e| Error::Gpu {
        message: format!("fmc bench --op-counts: {e}"),
    })?;
    ex.ctx.count_ops = true;
    let mut columns: Vec<(String, Vec<(String, u64)>)> = Vec::new();
    for layout in &o.gpu_layouts {
        if *layout == Some(KernelLayout::Workgroup) && plan.n > crate::run::gpu::layout::WORKGROUP_MAX_UAVS {
            continue;
        }
        ex.ctx.layout = *layout;
        ex.ctx.reset_op_counts();
        ex.execute(study, &[unit], &mut |out| {
            std::hint::black_box(out);
            Ok(())
        })?;
        let counts = ex.ctx.op_counts().map_err(|e| Error::Gpu {
            message: format!("fmc bench --op-counts: {e}"),
        })?;
        let kernel = ex.ctx.layout_for(plan.n).name();
        let mut spec = if ex.ctx.specialize {
            "specialized"
        } else {
            "generic"
        }
        .to_string();
        if ex.ctx.subgroups && kernel == "workgroup" {
            spec.push_str(", subgroups");
        }
        columns.push((format!("{kernel} ({spec})"), counts));
    }
    // Rows in a reading order: memory, synchronization, arithmetic, built-ins, calls.
    let rank = |name: &str| {
        let order = [
            "load",
            "store",
            "atomic",
            "barrier",
            "subgroup",
            "float op",
            "int/bool op",
        ];
        match order.iter().position(|p| name.starts_with(p)) {
            Some(i) => i,
            None if name == "call" => order.len() + 1,
            None => order.len(),
        }
    };
    // Operations the kernels have but did not execute here (another world's code) are left out.
    let mut names: Vec<String> = columns
        .iter()
        .flat_map(|(_, c)| c.iter().filter(|(_, v)| *v > 0).map(|(n, _)| n.clone()))
        .collect();
    names.sort_by(|a, b| rank(a).cmp(&rank(b)).then(a.cmp(b)));
    names.dedup();
    let per_step = |c: &[(String, u64)], name: &str| {
        c.iter()
            .find(|(n, _)| n == name)
            .map_or(0.0, |&(_, v)| v as f64 / agent_steps)
    };
    let a = &ex.ctx.adapter;
    if o.json {
        let doc = json!({
            "scenario": { "uavs": plan.n, "edges": plan.edges.len(), "obstacles": plan.obstacles_per_rollout(), "rollouts": o.rollouts, "steps": plan.steps, "set": o.sets },
            "adapter": a.name,
            "op_counts_per_agent_step": columns.iter().map(|(k, c)| json!({
                "kernel": k,
                "counts": names.iter().map(|n| (n.clone(), json!(per_step(c, n)))).collect::<serde_json::Map<_, _>>(),
            })).collect::<Vec<_>>(),
        });
        return Ok(serde_json::to_string_pretty(&doc).expect("serializable") + "\n");
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "op counts: {} UAVs, {} edges, {} obstacles, {} rollouts × {} steps on {}; operations of naga's IR executed, per agent-step",
        plan.n,
        plan.edges.len(),
        plan.obstacles_per_rollout(),
        o.rollouts,
        plan.steps,
        a.name
    );
    let _ = write!(out, "{:<22}", "operation");
    for (k, _) in &columns {
        let _ = write!(out, " {k:>24}");
    }
    let _ = writeln!(out);
    for n in &names {
        let _ = write!(out, "{n:<22}");
        for (_, c) in &columns {
            let _ = write!(out, " {:>24.2}", per_step(c, n));
        }
        let _ = writeln!(out);
    }
    Ok(out)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Runs the benchmark and returns its report.
pub fn bench(o: &BenchOptions) -> Result<String> {
    if o.uavs < 2 {
        return Err(Error::Flag {
            flag: "--uavs",
            message: "must be ≥ 2".into(),
        });
    }
    for (flag, v) in [
        ("--rollouts", u64::from(o.rollouts)),
        ("--steps", o.steps),
        ("--repeats", o.repeats as u64),
    ] {
        if v == 0 {
            return Err(Error::Flag {
                flag,
                message: "must be ≥ 1".into(),
            });
        }
    }
    if o.op_counts && !o.gpu {
        return Err(Error::Flag {
            flag: "--op-counts",
            message: "counts the GPU kernels' operations: use it with --backend gpu".into(),
        });
    }
    let text = with_sets(&bench_config(o), &o.sets)?;
    let study = crate::model::sweep::parse(&text, "<fmc bench --set>", Default::default())?;
    let plan = &study.points[0].plan;
    if let Some(path) = &o.export {
        crate::analysis::export::export(plan, o.rollouts, path)?;
        return Ok(format!(
            "wrote {}: {} UAVs, {} steps, {} rollouts with fmc's f64 metrics\n",
            path.display(),
            plan.n,
            plan.steps,
            o.rollouts.min(crate::analysis::export::MAX_EXPORTED_ROLLOUTS)
        ));
    }
    // What was asked for and not measured, and why (in the table and the JSON).
    let mut skipped: Vec<String> = Vec::new();
    let agent_steps = plan.agent_steps();
    let unit = Unit {
        point: 0,
        start: 0,
        end: o.rollouts,
    };
    let mut rows = Vec::new();
    let mut report = |backend: String, mut secs: Vec<f64>, dispatches: Option<f64>, kernel: Option<f64>| {
        let mut rates: Vec<f64> = secs.iter().map(|s| agent_steps / s).collect();
        let med = median(&mut rates);
        let msec = median(&mut secs);
        rows.push(json!({
            "backend": backend,
            "agent_steps_per_run": agent_steps,
            "runs": secs.len(),
            "agent_steps_per_s": { "median": med, "min": rates[0], "max": rates[rates.len() - 1] },
            "ns_per_agent_step": 1e9 / med,
            "dispatches_per_run": dispatches,
            "ms_per_dispatch": dispatches.map(|d| 1e3 * msec / d),
            // GPU only, where the adapter has timestamp queries: the kernels' own time.
            "kernel_agent_steps_per_s_median": kernel,
        }));
    };
    // One timed run: the unit through the executor, its results dropped unseen.
    let time = |ex: &mut dyn Executor| -> Result<f64> {
        let t = Instant::now();
        ex.execute(&study, &[unit], &mut |out| {
            std::hint::black_box(out);
            Ok(())
        })?;
        Ok(t.elapsed().as_secs_f64())
    };
    if o.cpu {
        for &k in &o.kernels {
            let k = k.resolve(plan, o.precision);
            let mut ex = CpuExecutor::new(o.threads, o.precision, k)?;
            time(&mut ex)?;
            let secs: Vec<f64> = (0..o.repeats).map(|_| time(&mut ex)).collect::<Result<_>>()?;
            report(
                match k {
                    CpuKernel::Lanes => format!(
                        "cpu {} lanes {} ({} threads)",
                        o.precision,
                        crate::run::cpu::lanes::Isa::detect().as_str(),
                        ex.threads
                    ),
                    _ => format!("cpu {} {} ({} threads)", o.precision, k.as_str(), ex.threads),
                },
                secs,
                None,
                None,
            );
        }
    }
    if o.op_counts {
        return op_counts(o, &study, unit, agent_steps);
    }
    if o.gpu {
        let mut ex = GpuExecutor::open(true, None).map_err(|e| Error::Gpu {
            message: format!("fmc bench --backend gpu: {e}"),
        })?;
        for layout in &o.gpu_layouts {
            let too_big = plan.n > crate::run::gpu::layout::WORKGROUP_MAX_UAVS;
            if *layout == Some(KernelLayout::Workgroup) && too_big && o.gpu_layouts.len() > 1 {
                skipped.push(format!(
                    "gpu workgroup kernel (it runs at most {} UAVs)",
                    crate::run::gpu::layout::WORKGROUP_MAX_UAVS
                ));
                continue;
            }
            ex.ctx.layout = *layout;
            let count = |ex: &GpuExecutor| ex.ctx.dispatches.load(std::sync::atomic::Ordering::Relaxed);
            let kernel_ns = |ex: &GpuExecutor| ex.ctx.kernel_ns.load(std::sync::atomic::Ordering::Relaxed);
            time(&mut ex)?;
            let mut secs = Vec::new();
            let mut kernel_secs = Vec::new();
            let d0 = count(&ex);
            for _ in 0..o.repeats {
                let k0 = kernel_ns(&ex);
                secs.push(time(&mut ex)?);
                kernel_secs.push((kernel_ns(&ex) - k0) as f64 * 1e-9);
            }
            let per_run = (count(&ex) - d0) as f64 / o.repeats as f64;
            // The kernels' own time from timestamp queries, where the adapter has them.
            let kernel = ex.ctx.timestamps.is_some().then(|| {
                let mut k: Vec<f64> = kernel_secs.iter().map(|s| agent_steps / s.max(1e-12)).collect();
                k.sort_by(f64::total_cmp);
                k[k.len() / 2]
            });
            let a = &ex.ctx.adapter;
            report(
                format!(
                    "gpu {} ({}, {} kernel)",
                    a.name,
                    a.api,
                    ex.ctx.layout_for(plan.n).name()
                ),
                secs,
                Some(per_run),
                kernel,
            );
        }
    }
    let doc = json!({
        "scenario": { "uavs": plan.n, "edges": plan.edges.len(), "obstacles": plan.obstacles_per_rollout(), "rollouts": o.rollouts, "steps": plan.steps, "set": o.sets },
        "results": rows,
        "skipped": skipped,
    });
    if o.json {
        return Ok(serde_json::to_string_pretty(&doc).expect("serializable") + "\n");
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "bench: {} UAVs, {} edges, {} obstacles, {} rollouts × {} steps = {:.3e} agent-steps per run; 1 warm-up + {} timed runs",
        plan.n,
        plan.edges.len(),
        plan.obstacles_per_rollout(),
        o.rollouts,
        plan.steps,
        agent_steps,
        o.repeats
    );
    if !o.sets.is_empty() {
        let _ = writeln!(out, "set: {}", o.sets.join(", "));
    }
    for s in &skipped {
        let _ = writeln!(out, "skipped: {s}");
    }
    let _ = writeln!(
        out,
        "{:<48} {:>12} {:>12} {:>12} {:>10} {:>12} {:>12} {:>12}",
        "backend", "median /s", "min /s", "max /s", "ns/step", "dispatches", "ms/dispatch", "kernel /s"
    );
    for r in doc["results"].as_array().expect("rows") {
        let a = &r["agent_steps_per_s"];
        let _ = writeln!(
            out,
            "{:<48} {:>12.3e} {:>12.3e} {:>12.3e} {:>10.1} {:>12} {:>12} {:>12}",
            r["backend"].as_str().unwrap_or(""),
            a["median"].as_f64().unwrap_or(0.0),
            a["min"].as_f64().unwrap_or(0.0),
            a["max"].as_f64().unwrap_or(0.0),
            r["ns_per_agent_step"].as_f64().unwrap_or(0.0),
            r["dispatches_per_run"]
                .as_f64()
                .map_or("-".into(), |d| format!("{d:.0}")),
            r["ms_per_dispatch"]
                .as_f64()
                .map_or("-".into(), |d| format!("{d:.2}")),
            r["kernel_agent_steps_per_s_median"]
                .as_f64()
                .map_or("-".into(), |k| format!("{k:.3e}")),
        );
    }
    Ok(out)
}
