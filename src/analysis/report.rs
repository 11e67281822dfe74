//! `fmc report DIR`: one self-contained HTML file (inline SVG, no external assets) with the run's
//! configuration, the `fmc stats` table and the plots of `fmc plot`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::analysis::plot::{self, Kind};
use crate::analysis::stats::{self, Format, LEVELS, METRICS};
use crate::error::{Error, Result};

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Writes the report of `dir` to `out` (default `DIR/report.html`) and returns its path.
pub fn report(dir: &Path, out: Option<&Path>) -> Result<PathBuf> {
    let stats: serde_json::Value =
        serde_json::from_str(&stats::stats(dir, &[], Format::Json)?).expect("fmc stats JSON");
    let manifest: serde_json::Value = std::fs::read_dir(dir)
        .map_err(|e| Error::Dataset {
            path: dir.to_path_buf(),
            message: e.to_string(),
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("manifest") && n.ends_with(".json"))
        })
        .find_map(|p| {
            std::fs::read(p)
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok())
        })
        .unwrap_or_default();
    let name = manifest["name"].as_str().unwrap_or("dataset");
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
        esc(stats["config_hash"].as_str().unwrap_or("")),
        stats["files"],
        esc(manifest["backend_detail"].as_str().unwrap_or("unknown")),
        env!("CARGO_PKG_VERSION")
    );
    // The statistics table.
    let _ = writeln!(
        h,
        "<h2>Statistics</h2><p>Rates are rollouts with at least one event, with 95% Wilson intervals; quantiles are type 7.</p>\n<table><tr><th>point</th><th>rollouts</th><th>P(collision)</th><th>P(safety violation)</th><th>P(obstacle hit)</th>"
    );
    for m in METRICS {
        let _ = write!(h, "<th>{} p5 / p50 / p95</th>", esc(m));
    }
    let _ = writeln!(h, "<th>effort per UAV</th></tr>");
    let rate = |v: &serde_json::Value| {
        if v.is_null() {
            "–".to_string()
        } else {
            format!(
                "{:.3} [{:.3}, {:.3}]",
                v["p"].as_f64().unwrap_or(f64::NAN),
                v["lo"].as_f64().unwrap_or(0.0),
                v["hi"].as_f64().unwrap_or(1.0)
            )
        }
    };
    let q = |v: &serde_json::Value| match v {
        serde_json::Value::Number(n) => format!("{:.3}", n.as_f64().unwrap_or(f64::NAN)),
        serde_json::Value::String(s) => s.clone(),
        _ => "–".into(),
    };
    for g in stats["groups"].as_array().into_iter().flatten() {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td>",
            g["group"]["point"],
            g["rollouts"],
            rate(&g["p_collision"]),
            rate(&g["p_safety_violation"]),
            rate(&g["p_obstacle_hit"])
        );
        for m in METRICS {
            let v = &g["quantiles"][m];
            let cells: Vec<String> = LEVELS
                .iter()
                .filter(|(_, l)| *l != "p1")
                .map(|(_, l)| q(&v[*l]))
                .collect();
            let _ = write!(h, "<td>{}</td>", cells.join(" / "));
        }
        let _ = writeln!(h, "<td>{}</td></tr>", q(&g["control_effort_per_uav_mean"]));
    }
    let _ = writeln!(h, "</table>");
    // Sweep points.
    if let Some(points) = manifest["points"].as_array().filter(|p| p.len() > 1) {
        let _ = writeln!(
            h,
            "<h2>Sweep points</h2><table><tr><th>point</th><th>values</th></tr>"
        );
        for p in points {
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td style=\"text-align:left\">{}</td></tr>",
                p["point"],
                esc(&p["values"].to_string())
            );
        }
        let _ = writeln!(h, "</table>");
    }
    // Plots of point 0 (traces only when the run traced a rollout).
    let _ = writeln!(h, "<h2>Plots (point 0, rollout 0)</h2>");
    let has_traces = analytics_has(dir, "traces");
    for (kind, label) in Kind::ALL {
        if kind != Kind::Effort && !has_traces {
            continue;
        }
        let svg = plot::render_svg(kind, dir, 0, 0, &plot::Axes::default())?;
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
    let toml = manifest["config_toml"]
        .as_str()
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

fn analytics_has(dir: &Path, table: &str) -> bool {
    std::fs::read_dir(dir.join(table))
        .map(|r| {
            r.flatten()
                .any(|e| e.path().extension().is_some_and(|x| x == "parquet"))
        })
        .unwrap_or(false)
}
