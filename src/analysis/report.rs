//! `fmc report DIR`: one self-contained HTML file (inline SVG, no external assets) with the run's
//! configuration, the `fmc stats` table and the plots of `fmc plot`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::analysis::plot::{self, Kind};
use crate::analysis::stats::{Metric, Nonfinite, Rate, Stats};
use crate::data::reader::DatasetReader;
use crate::error::{Error, Result};

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Writes the report of `dir` to `out` (default `DIR/report.html`) and returns its path.
pub fn report(dir: &Path, out: Option<&Path>) -> Result<PathBuf> {
    let reader = DatasetReader::open(dir)?;
    let stats = Stats::of(&reader, &[], Nonfinite::Fail)?;
    let manifest = reader.manifest();
    let name = manifest.map_or("dataset", |m| m.name.as_str());
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>fmc report: {}</title>\n<style>\
         body{{font-family:sans-serif;margin:2em;max-width:1100px}} table{{border-collapse:collapse;font-size:13px}}\
         td,th{{border:1px solid #bbb;padding:3px 6px;text-align:right}} th{{background:#eee}} pre{{background:#f6f6f6;padding:1em;overflow:auto;font-size:12px}}\
         figure{{margin:1em 0}} figcaption{{font-size:13px;color:#444}}</style></head><body>\n<h1>fmc report: {}</h1>\n",
        esc(name),
        esc(name)
    );
    let _ = writeln!(
        h,
        "<p>Dataset <code>{}</code>, config hash <code>{}</code>, {} part files; {}; fmc {}.</p>",
        esc(&dir.display().to_string()),
        esc(&stats.config_hash),
        stats.files,
        esc(manifest.map_or("unknown", |m| m.backend_detail.as_str())),
        env!("CARGO_PKG_VERSION")
    );
    // The statistics table.
    let _ = writeln!(
        h,
        "<h2>Statistics</h2><p>Rates: {}. Intervals: {}. Quantiles: {}, over the finite rollouts.{}</p>\n<table><tr><th>point</th><th>rollouts</th><th>non-finite</th><th>P(collision)</th><th>P(safety violation)</th><th>P(obstacle hit)</th><th>at the start: collision / violation / hit</th>",
        esc(&stats.rates_count),
        esc(&stats.interval),
        esc(stats.quantile_definition),
        stats
            .weighting
            .as_ref()
            .map_or(String::new(), |w| format!(" Weights: {}.", esc(w)))
    );
    for m in Metric::ALL {
        let _ = write!(h, "<th>{} p5 / p50 / p95</th>", esc(m.column()));
    }
    let _ = writeln!(h, "<th>effort per UAV</th></tr>");
    let rate = |r: Option<Rate>| match r {
        None => "–".to_string(),
        Some(r) => format!(
            "{} [{}, {}]",
            Rate::figure(r.p, "–"),
            Rate::figure(r.lo, "–"),
            Rate::figure(r.hi, "–")
        ),
    };
    let q = |x: Option<f64>| match x {
        None => "–".to_string(),
        Some(x) if x.is_finite() => format!("{x:.3}"),
        Some(x) => x.to_string(),
    };
    for g in &stats.groups {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{} / {} / {}</td>",
            g.group.get("point").map_or(String::new(), |k| k.cell()),
            g.rollouts,
            g.nonfinite.count,
            rate(Some(g.p_collision)),
            rate(Some(g.p_safety_violation)),
            rate(g.p_obstacle_hit),
            g.p_collision_at_start.count,
            g.p_safety_violation_at_start.count,
            g.p_obstacle_hit_at_start
                .map_or("–".into(), |r| r.count.to_string())
        );
        for m in Metric::ALL {
            let v = g.quantiles.of(m);
            let cells: Vec<String> = ["p5", "p50", "p95"]
                .iter()
                .map(|l| q(v.and_then(|v| v.get(l))))
                .collect();
            let _ = write!(h, "<td>{}</td>", cells.join(" / "));
        }
        let _ = writeln!(h, "<td>{}</td></tr>", q(g.control_effort_per_uav_mean));
    }
    let _ = writeln!(h, "</table>");
    // Sweep points.
    if let Some(points) = manifest.map(|m| &m.points).filter(|p| p.len() > 1) {
        let _ = writeln!(
            h,
            "<h2>Sweep points</h2><table><tr><th>point</th><th>values</th></tr>"
        );
        for p in points {
            let values: Vec<String> = p
                .values
                .iter()
                .map(|(k, v)| format!("{k} = {}", crate::model::sweep::show(v)))
                .collect();
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td style=\"text-align:left\">{}</td></tr>",
                p.point,
                esc(&values.join(", "))
            );
        }
        let _ = writeln!(h, "</table>");
    }
    // Exceedance curves of point 0: the minimum separation, and the clearance with obstacles.
    let _ = writeln!(
        h,
        "<h2>Exceedance (point 0)</h2><p>The probability that a rollout's metric is at or below x, on a log scale, with a pointwise 95% band; non-finite rollouts count at every x.</p>"
    );
    let with_obstacles = stats
        .groups
        .iter()
        .any(|g| g.quantiles.min_obstacle_clearance_m.is_some());
    for column in ["min_separation_m", "min_obstacle_clearance_m"] {
        if column == "min_obstacle_clearance_m" && !with_obstacles {
            continue;
        }
        let axes = plot::Axes {
            column: Some(column.into()),
            ..plot::Axes::default()
        };
        match plot::render_svg(Kind::Exceedance, &reader, 0, 0, &axes) {
            Ok(svg) => {
                let _ = writeln!(
                    h,
                    "<figure class=\"plot\" id=\"plot-exceedance-{column}\">{svg}<figcaption>exceedance of {column}</figcaption></figure>"
                );
            }
            // No finite value to draw (every rollout non-finite): say so in its place.
            Err(Error::Dataset { message, .. }) => {
                let _ = writeln!(
                    h,
                    "<p>No exceedance curve of {column}: the dataset {}.</p>",
                    esc(&message)
                );
            }
            Err(e) => return Err(e),
        }
    }
    // Plots of point 0 (traces only when the run traced a rollout).
    let _ = writeln!(h, "<h2>Plots (point 0, rollout 0)</h2>");
    let has_traces = reader.has("traces");
    for (kind, label) in Kind::ALL {
        if kind != Kind::Effort && !has_traces {
            continue;
        }
        let svg = plot::render_svg(kind, &reader, 0, 0, &plot::Axes::default())?;
        let _ = writeln!(
            h,
            "<figure class=\"plot\" id=\"plot-{label}\">{svg}<figcaption>{label}</figcaption></figure>"
        );
    }
    if !has_traces {
        let _ = writeln!(
            h,
            "<p>No traces in this dataset: set <code>[output] trace_rollouts</code> ≥ 1 for trajectory plots.</p>"
        );
    }
    // The configuration.
    let toml = manifest
        .and_then(|m| m.config_toml.as_deref())
        .unwrap_or("(a sweep: see each point's fmc.config metadata)");
    let _ = writeln!(h, "<h2>Configuration</h2><pre>{}</pre>", esc(toml));
    // A check the browser test reads: every chart laid out with a non-empty box.
    let _ = writeln!(
        h,
        "<script>window.addEventListener('load',function(){{var s=document.querySelectorAll('figure.plot svg');var ok=s.length>0;\
         s.forEach(function(e){{var b=e.getBoundingClientRect();if(!(b.width>0&&b.height>0))ok=false;}});\
         document.body.setAttribute('data-rendered',ok?'ok':'failed');}});</script>\n</body></html>"
    );
    let out = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| dir.join("report.html"));
    crate::data::dataset::write_atomic(&out, |f| {
        use std::io::Write as _;
        f.write_all(h.as_bytes()).map_err(|e| Error::Write {
            path: out.clone(),
            message: e.to_string(),
        })
    })?;
    Ok(out)
}
