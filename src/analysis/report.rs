//! `fmc report DIR`: one self-contained HTML page (inline SVG and CSS, no network) that people
//! read: a summary in words with intervals, the figures (for a sweep, a map or line chart per
//! metric of interest; the traced flight of point 0), one sortable statistics table whose first
//! columns are the swept values, and the configuration (base file and what each point sets).
//! The layout is responsive: full width on a desktop, one column on a phone.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::analysis::plot::{self, Kind, style};
use crate::analysis::stats::{GroupStats, Metric, Nonfinite, Rate, Stats};
use crate::data::reader::DatasetReader;
use crate::error::{Error, Result};

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The metrics a sweep's report draws, with what "better" means in `style::lower_is_better`.
pub const SWEEP_METRICS: [&str; 6] = [
    "p_collision",
    "p_safety_violation",
    "p_obstacle_hit",
    "min_separation_m.p5",
    "recovery_time_s.p95",
    "formation_error_final_m.p95",
];

const STYLE: &str = "\
*{box-sizing:border-box}\
body{font-family:'DejaVu Sans',Verdana,sans-serif;margin:0 auto;padding:1em 2vw;max-width:2000px;line-height:1.45;color:#1a1a1a;overflow-wrap:anywhere}\
h1{font-size:1.6em;margin:.3em 0}h2{font-size:1.3em;margin-top:1.6em;border-bottom:1px solid #ccc}\
.facts{color:#444;font-size:.95em}\
.summary{background:#f3f6fa;border-left:4px solid #0072b2;padding:.6em 1em .6em 2em;margin:1em 0}\
.summary li{margin:.3em 0}\
.figs{display:grid;grid-template-columns:repeat(auto-fill,minmax(min(100%,600px),1fr));gap:1.2em}\
figure{margin:0}figure svg{display:block;width:100%;height:auto}\
figcaption{font-size:.9em;color:#444;margin-top:.3em}\
.wide{overflow-x:auto;max-width:100%}\
table{border-collapse:collapse;font-size:.88em}\
td,th{border:1px solid #bbb;padding:3px 7px;text-align:right;white-space:nowrap}\
th{background:#eee;cursor:pointer;position:sticky;top:0}th.key{background:#dde8f3}\
th[data-dir=asc]::after{content:' \\25B2'}th[data-dir=desc]::after{content:' \\25BC'}\
pre{background:#f6f6f6;padding:1em;overflow:auto;font-size:.85em;max-width:100%}\
.note{color:#6a4a00;background:#fff6df;padding:.4em .8em}\
@media (max-width:600px){body{padding:.6em}h1{font-size:1.3em}}";

/// Sorting of the statistics table (click a heading), and the check the browser test reads:
/// every figure laid out with a non-empty box and drawn (not blank), and the page no wider than
/// the window.
const SCRIPT: &str = "\
document.querySelectorAll('table.sortable').forEach(function(t){t.querySelectorAll('th').forEach(function(th,i){\
th.addEventListener('click',function(){var b=t.tBodies[0],r=Array.prototype.slice.call(b.rows),d=th.getAttribute('data-dir')==='asc'?-1:1;\
r.sort(function(x,y){var a=x.cells[i].getAttribute('data-v'),c=y.cells[i].getAttribute('data-v'),na=parseFloat(a),nc=parseFloat(c);\
if(!isNaN(na)&&!isNaN(nc))return d*(na-nc);return d*String(a).localeCompare(String(c));});\
t.querySelectorAll('th').forEach(function(o){o.removeAttribute('data-dir');});th.setAttribute('data-dir',d===1?'asc':'desc');\
r.forEach(function(x){b.appendChild(x);});});});});\
window.addEventListener('load',function(){var s=document.querySelectorAll('figure.plot svg');var ok=s.length>0;\
s.forEach(function(e){var b=e.getBoundingClientRect();if(!(b.width>0&&b.height>0)||e.querySelectorAll('line,polyline,rect,path,circle,polygon').length<20)ok=false;});\
document.body.setAttribute('data-rendered',ok?'ok':'failed');\
var over=document.documentElement.scrollWidth-document.documentElement.clientWidth;\
document.body.setAttribute('data-overflow',over>0?over+'px':'none');});";

/// A figure: the SVG made to scale with the page (its own size as the largest).
fn figure(h: &mut String, id: &str, svg: &str, caption: &str) {
    let svg = match svg.find(" viewBox=") {
        Some(at) if svg.starts_with("<svg ") => {
            let width = svg[..at]
                .split("width=\"")
                .nth(1)
                .and_then(|w| w.split('"').next())
                .unwrap_or("1000")
                .to_string();
            format!(
                "<svg role=\"img\" aria-label=\"{}\" style=\"max-width:{width}px\"{}",
                esc(caption),
                &svg[at..]
            )
        }
        _ => svg.to_string(),
    };
    let _ = writeln!(
        h,
        "<figure class=\"plot\" id=\"{id}\">{svg}<figcaption>{}</figcaption></figure>",
        esc(caption)
    );
}

/// A rate in words: "k of n rollouts (p; 95% interval lo–hi)".
fn rate_words(r: &Rate, of: u64) -> String {
    format!(
        "{} of {of} rollouts (P = {}; 95% interval {} to {})",
        r.count,
        Rate::figure(r.p, "–"),
        Rate::figure(r.lo, "–"),
        Rate::figure(r.hi, "–")
    )
}

/// A quantile with its interval in words: "4.5 s (95% interval 4.4 to 4.7 s)".
fn quantile_words(g: &GroupStats, metric: &str, unit: &str) -> Option<String> {
    let (v, lo, hi) = g.metric(metric)?;
    let show = |x: f64| {
        if x == f64::INFINITY {
            "never".to_string()
        } else {
            style::short(x)
        }
    };
    Some(if lo.is_finite() || lo == f64::INFINITY {
        format!(
            "{} {unit} (95% interval {} to {} {unit})",
            show(v),
            show(lo),
            show(hi)
        )
    } else {
        format!("{} {unit}", show(v))
    })
}

/// The summary of a dataset of one point, in words.
fn summary_one(h: &mut String, g: &GroupStats, cfg: Option<&crate::model::config::RunConfig>) {
    let m = |s: &str| {
        cfg.map_or(String::new(), |c| {
            let v = match s {
                "collision" => c.metrics.collision_distance_m,
                "d_min" => c.iapf.d_min_m,
                _ => c.iapf.r1_m,
            };
            format!(" = {} m", style::tick(v))
        })
    };
    let finite = g.rollouts - g.nonfinite.count;
    let _ = writeln!(h, "<ul class=\"summary\">");
    let _ = writeln!(
        h,
        "<li><b>Collisions</b> (a pair closer than the collision distance{}) after the start: {}. At the start itself, {} rollouts began with such a pair.</li>",
        m("collision"),
        rate_words(&g.p_collision, g.rollouts),
        g.p_collision_at_start.count
    );
    let _ = writeln!(
        h,
        "<li><b>Safety violations</b> (a pair closer than d_min{}) after the start: {}. {} rollouts start with one, before the controller acts.</li>",
        m("d_min"),
        rate_words(&g.p_safety_violation, g.rollouts),
        g.p_safety_violation_at_start.count
    );
    if let Some(r) = &g.p_obstacle_hit {
        let _ = writeln!(
            h,
            "<li><b>Obstacle hits</b> after the start: {}.</li>",
            rate_words(r, g.rollouts)
        );
    }
    let within = finite - g.recovery_never_within_r1;
    let rec = match (
        quantile_words(g, "recovery_time_s.p50", "s"),
        quantile_words(g, "recovery_time_s.p95", "s"),
    ) {
        (Some(a), Some(b)) => {
            format!("over the {within} rollouts that came within r1, median {a}, 95th percentile {b}")
        }
        _ => "no rollout came within r1".to_string(),
    };
    let _ = writeln!(
        h,
        "<li><b>Recovery</b> (every neighbour distance back above r1{} for good): {rec}.{}{}</li>",
        m("r1"),
        if g.recovery_never_within_r1 > 0 {
            format!(
                " {} rollouts never came within r1 and have no recovery time.",
                g.recovery_never_within_r1
            )
        } else {
            String::new()
        },
        if g.recovery_not_recovered > 0 {
            format!(
                " {} were still within r1 at the end (never recovered).",
                g.recovery_not_recovered
            )
        } else {
            String::new()
        }
    );
    if let (Some(a), Some(b)) = (
        quantile_words(g, "formation_error_final_m.p50", "m"),
        quantile_words(g, "formation_error_final_m.p95", "m"),
    ) {
        let _ = writeln!(
            h,
            "<li><b>Formation error</b> over the last 10% of the flight: median {a}, 95th percentile {b}.</li>"
        );
    }
    if let Some(q) = quantile_words(g, "min_separation_m.p5", "m") {
        let _ = writeln!(
            h,
            "<li><b>Minimum separation</b>, 5th percentile over rollouts: {q}.</li>"
        );
    }
    let _ = writeln!(
        h,
        "<li><b>Non-finite</b> rollouts: {} of {}{}.</li></ul>",
        g.nonfinite.count,
        g.rollouts,
        if g.nonfinite.count > 0 {
            " (the rates count them as rollouts with every event; the quantiles leave them out)"
        } else {
            ""
        }
    );
}

/// A point's swept values as "key = value, …".
fn values_of(stats: &Stats, g: &GroupStats) -> String {
    let point = g.group.get("point").and_then(|k| k.as_f64()).map(|p| p as u32);
    point
        .and_then(|p| stats.swept.get(&p))
        .map(|v| {
            v.iter()
                .map(|(k, x)| format!("{k} = {x}"))
                .collect::<Vec<_>>()
                .join(", ")
        })
        .unwrap_or_else(|| format!("point {}", point.unwrap_or(0)))
}

/// The summary of a sweep, in words: per metric its range over the points, the best point, and
/// how many points' intervals overlap the best one's.
fn summary_sweep(h: &mut String, stats: &Stats, metrics: &[&str]) {
    let _ = writeln!(
        h,
        "<ul class=\"summary\"><li>{} points, {} rollouts in all. Each figure below is one metric over the swept keys; a point's interval is 95% (Wilson for rates, order statistics for quantiles).</li>",
        stats.groups.len(),
        stats.groups.iter().map(|g| g.rollouts).sum::<u64>()
    );
    for metric in metrics {
        let vals: Vec<(&GroupStats, (f64, f64, f64))> = stats
            .groups
            .iter()
            .filter_map(|g| g.metric(metric).map(|v| (g, v)))
            .filter(|(_, v)| v.0.is_finite())
            .collect();
        if vals.is_empty() {
            continue;
        }
        let lower = style::lower_is_better(metric);
        let better = |a: f64, b: f64| if lower { a < b } else { a > b };
        let mut best = vals[0];
        let mut worst = vals[0];
        for v in &vals {
            if better(v.1.0, best.1.0) {
                best = *v;
            }
            if better(worst.1.0, v.1.0) {
                worst = *v;
            }
        }
        let overlap = vals
            .iter()
            .filter(|v| v.1.1 <= best.1.2 && best.1.1 <= v.1.2)
            .count();
        let (label, unit, _) = style::metric(metric);
        let u = if unit.is_empty() {
            String::new()
        } else {
            format!(" {unit}")
        };
        let show = |v: (f64, f64, f64)| {
            format!(
                "{}{u} [{}, {}]",
                style::short(v.0),
                style::short(v.1),
                style::short(v.2)
            )
        };
        let _ = writeln!(
            h,
            "<li><b>{}</b>: best {} at {}; worst {} at {}. {} of {} points have intervals overlapping the best one's{}.</li>",
            esc(&label),
            show(best.1),
            esc(&values_of(stats, best.0)),
            show(worst.1),
            esc(&values_of(stats, worst.0)),
            overlap,
            vals.len(),
            if overlap == vals.len() {
                ": the sweep does not separate its points on this metric at this many rollouts"
            } else {
                ""
            }
        );
    }
    let never: u64 = stats.groups.iter().map(|g| g.recovery_never_within_r1).sum();
    let nonfinite: u64 = stats.groups.iter().map(|g| g.nonfinite.count).sum();
    let _ = writeln!(
        h,
        "<li>Rates count events after the start (t &gt; 0). {nonfinite} rollouts went non-finite (counted as rollouts with every event). {never} rollouts never came within r1 (no recovery time; the recovery quantiles leave them out).</li></ul>"
    );
}

/// A table cell with its sort value.
fn td(h: &mut String, text: &str, sort: f64) {
    let v = if sort.is_nan() {
        String::new()
    } else if sort == f64::INFINITY {
        "1e308".into()
    } else if sort == f64::NEG_INFINITY {
        "-1e308".into()
    } else {
        sort.to_string()
    };
    let _ = write!(h, "<td data-v=\"{v}\">{}</td>", esc(text));
}

/// The statistics table: swept values first (typed, with units), sortable.
fn table(h: &mut String, stats: &Stats, keys: &[String], reader: &DatasetReader) {
    let obstacles = stats.groups.iter().any(|g| g.p_obstacle_hit.is_some());
    let _ = writeln!(
        h,
        "<p>Rates: {}. Intervals: {}. Quantiles: {}, over the finite rollouts (recovery: over those that came within r1; <i>never</i> = still within r1 at the end).{} Click a heading to sort.</p>",
        esc(&stats.rates_count),
        esc(&stats.interval),
        esc(stats.quantile_definition),
        stats
            .weighting
            .as_ref()
            .map_or(String::new(), |w| format!(" Weights: {}.", esc(w)))
    );
    let _ = write!(
        h,
        "<div class=\"wide\"><table class=\"sortable\" id=\"stats\"><thead><tr><th>point</th>"
    );
    for k in keys {
        let unit = style::key_unit(k);
        let _ = write!(
            h,
            "<th class=\"key\" title=\"{}\">{}{}</th>",
            esc(k),
            esc(k),
            if unit.is_empty() {
                String::new()
            } else {
                format!(", {unit}")
            }
        );
    }
    let mut heads = vec!["rollouts", "non-finite", "P(collision)", "P(safety violation)"];
    if obstacles {
        heads.push("P(obstacle hit)");
    }
    heads.extend([
        "at start: coll. / viol. / hit",
        "min separation p5, m",
        "min separation p50, m",
        "recovery p50, s",
        "recovery p95, s",
        "never within r1",
        "final formation error p50, m",
        "final formation error p95, m",
    ]);
    if obstacles {
        heads.push("obstacle clearance p5, m");
    }
    heads.push("effort per UAV, m/s");
    for c in &heads {
        let _ = write!(h, "<th>{}</th>", esc(c));
    }
    let _ = writeln!(h, "</tr></thead><tbody>");
    let values = reader.manifest().map(|m| &m.points);
    for g in &stats.groups {
        let point = g.group.get("point").and_then(|k| k.as_f64()).unwrap_or(0.0);
        let _ = write!(h, "<tr>");
        td(h, &format!("{point}"), point);
        let entry = values.and_then(|ps| ps.iter().find(|p| f64::from(p.point) == point));
        for k in keys {
            let v = entry
                .and_then(|e| e.values.iter().find(|(n, _)| n == k))
                .map(|(_, v)| v);
            match v {
                Some(toml::Value::Float(x)) => td(h, &style::tick(*x), *x),
                Some(toml::Value::Integer(i)) => td(h, &i.to_string(), *i as f64),
                Some(other) => {
                    let s = crate::model::sweep::show(other);
                    let _ = write!(h, "<td data-v=\"{}\">{}</td>", esc(&s), esc(&s));
                }
                None => td(h, "–", f64::NAN),
            }
        }
        td(h, &g.rollouts.to_string(), g.rollouts as f64);
        td(h, &g.nonfinite.count.to_string(), g.nonfinite.count as f64);
        let rate = |h: &mut String, r: Option<&Rate>| match r {
            None => td(h, "–", f64::NAN),
            Some(r) => td(
                h,
                &format!(
                    "{} [{}, {}]",
                    Rate::figure(r.p, "–"),
                    Rate::figure(r.lo, "–"),
                    Rate::figure(r.hi, "–")
                ),
                r.p,
            ),
        };
        rate(h, Some(&g.p_collision));
        rate(h, Some(&g.p_safety_violation));
        if obstacles {
            rate(h, g.p_obstacle_hit.as_ref());
        }
        let start = g.p_collision_at_start.count + g.p_safety_violation_at_start.count;
        td(
            h,
            &format!(
                "{} / {} / {}",
                g.p_collision_at_start.count,
                g.p_safety_violation_at_start.count,
                g.p_obstacle_hit_at_start
                    .map_or("–".into(), |r| r.count.to_string())
            ),
            start as f64,
        );
        let q = |h: &mut String, m: Metric, level: &str| {
            let v = g.quantiles.of(m).and_then(|l| l.get(level));
            match v {
                None if m == Metric::RecoveryTime && g.recovery_never_within_r1 > 0 => {
                    td(h, "not in r1", f64::NAN)
                }
                None => td(h, "–", f64::NAN),
                Some(x) if x == f64::INFINITY && m == Metric::RecoveryTime => td(h, "never", x),
                Some(x) => td(h, &style::short(x), x),
            }
        };
        q(h, Metric::MinSeparation, "p5");
        q(h, Metric::MinSeparation, "p50");
        q(h, Metric::RecoveryTime, "p50");
        q(h, Metric::RecoveryTime, "p95");
        td(
            h,
            &g.recovery_never_within_r1.to_string(),
            g.recovery_never_within_r1 as f64,
        );
        q(h, Metric::FormationErrorFinal, "p50");
        q(h, Metric::FormationErrorFinal, "p95");
        if obstacles {
            q(h, Metric::MinObstacleClearance, "p5");
        }
        match g.control_effort_per_uav_mean {
            Some(e) => td(h, &style::short(e), e),
            None => td(h, "–", f64::NAN),
        }
        let _ = writeln!(h, "</tr>");
    }
    let _ = writeln!(h, "</tbody></table></div>");
}

/// Writes the report of `dir` to `out` (default `DIR/report.html`) and returns its path.
pub fn report(dir: &Path, out: Option<&Path>) -> Result<PathBuf> {
    let reader = DatasetReader::open(dir)?;
    let stats = Stats::of(&reader, &["point".to_string()], Nonfinite::Fail)?;
    let manifest = reader.manifest();
    let name = manifest.map_or("dataset", |m| m.name.as_str());
    let keys: Vec<String> = manifest.map_or(Vec::new(), |m| m.sweep_keys.clone());
    let sweep = !keys.is_empty() && stats.groups.len() > 1;
    let base = match manifest.and_then(|m| m.config_toml.clone()) {
        Some(t) => Some(t),
        None => reader.point_config(0)?,
    };
    let cfg = base
        .as_deref()
        .and_then(|t| crate::model::config::parse(t, "fmc.config").ok());
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>fmc report: {}</title>\n<style>{STYLE}</style></head><body>\n<h1>fmc report: {}</h1>\n",
        esc(name),
        esc(name)
    );
    let rollouts: u64 = stats.groups.iter().map(|g| g.rollouts).sum();
    let _ = writeln!(
        h,
        "<p class=\"facts\">{} rollouts{}{}; dataset <code>{}</code>; config hash <code>{}</code>; {} part files; {}; fmc {}.</p>",
        rollouts,
        if sweep {
            format!(" over {} sweep points", stats.groups.len())
        } else {
            String::new()
        },
        cfg.as_ref().map_or(String::new(), |c| format!(
            " of {} s at dt = {} s",
            style::tick(c.run.duration_s),
            style::tick(c.run.dt_s)
        )),
        esc(&dir.display().to_string()),
        esc(&stats.config_hash),
        stats.files,
        esc(manifest.map_or("unknown backend", |m| m.backend_detail.as_str())),
        env!("CARGO_PKG_VERSION")
    );
    if let Some(w) = &stats.weighting {
        let _ = writeln!(
            h,
            "<p class=\"note\">These rows were written by <code>fmc estimate</code> and carry likelihood-ratio weights: {}. Rates and quantiles below are weighted; see <code>estimate.json</code> for the estimate itself.</p>",
            esc(w)
        );
    }
    // The summary.
    let _ = writeln!(h, "<h2>Summary</h2>");
    let with_obstacles = stats.groups.iter().any(|g| g.p_obstacle_hit.is_some());
    let metrics: Vec<&str> = SWEEP_METRICS
        .into_iter()
        .filter(|m| *m != "p_obstacle_hit" || with_obstacles)
        .collect();
    if sweep {
        summary_sweep(&mut h, &stats, &metrics);
    } else if let Some(g) = stats.groups.first() {
        summary_one(&mut h, g, cfg.as_ref());
    }
    // The sweep's figures: a map (two or more keys) or a line (one) per metric.
    if sweep {
        let kind = if keys.len() >= 2 {
            Kind::Heatmap
        } else {
            Kind::Line
        };
        let _ = writeln!(h, "<h2>Over the sweep</h2><div class=\"figs\">");
        for metric in &metrics {
            let axes = plot::Axes {
                metric: (*metric).to_string(),
                ..plot::Axes::default()
            };
            match plot::render_svg(kind, &reader, 0, 0, &axes) {
                Ok(svg) => figure(
                    &mut h,
                    &format!("plot-sweep-{metric}"),
                    &svg,
                    &format!("{} over {}", style::metric(metric).0, keys.join(", ")),
                ),
                Err(Error::Flag { message, .. }) => {
                    let _ = writeln!(
                        h,
                        "<p class=\"note\">No chart of {}: {}.</p>",
                        esc(metric),
                        esc(&message)
                    );
                }
                Err(e) => return Err(e),
            }
        }
        let _ = writeln!(h, "</div>");
    }
    // The flight of point 0: its traced rollout, the effort bars, the exceedance curves.
    let _ = writeln!(
        h,
        "<h2>{}</h2><div class=\"figs\">",
        if sweep { "Point 0 in detail" } else { "Figures" }
    );
    let has_traces = reader.has("traces");
    for (kind, label) in Kind::ALL {
        if kind != Kind::Effort && !has_traces {
            continue;
        }
        let svg = plot::render_svg(kind, &reader, 0, 0, &plot::Axes::default())?;
        let caption = match kind {
            Kind::Trajectories => "Trajectories of traced rollout 0: formation frame, ground frame, altitude",
            Kind::Separations => "Neighbour separations over the first 5 s (fmc plot --window to change)",
            Kind::FormationError => "Formation error over the first 5 s",
            Kind::Speed => "Speed, pitch and heading over the first 5 s (the paper's Fig. 9)",
            _ => "Mean control effort per UAV with 95% intervals",
        };
        figure(&mut h, &format!("plot-{label}"), &svg, caption);
    }
    for column in ["min_separation_m", "min_obstacle_clearance_m"] {
        if column == "min_obstacle_clearance_m" && !with_obstacles {
            continue;
        }
        let axes = plot::Axes {
            column: Some(column.into()),
            ..plot::Axes::default()
        };
        match plot::render_svg(Kind::Exceedance, &reader, 0, 0, &axes) {
            Ok(svg) => figure(
                &mut h,
                &format!("plot-exceedance-{column}"),
                &svg,
                &format!(
                    "P({column} ≤ x) at point 0 on a log scale, with a pointwise 95% band; non-finite rollouts count at every x"
                ),
            ),
            // No finite value to draw (every rollout non-finite): say so in its place.
            Err(Error::Dataset { message, .. }) => {
                let _ = writeln!(
                    h,
                    "<p class=\"note\">No exceedance curve of {column}: the dataset {}.</p>",
                    esc(&message)
                );
            }
            Err(e) => return Err(e),
        }
    }
    let _ = writeln!(h, "</div>");
    if !has_traces {
        let _ = writeln!(
            h,
            "<p class=\"note\">No traces in this dataset: set <code>[output] trace_rollouts</code> ≥ 1 for the trajectory, separation, formation-error and speed figures.</p>"
        );
    }
    // The statistics.
    let _ = writeln!(h, "<h2>Statistics</h2>");
    table(&mut h, &stats, &keys, &reader);
    // The configuration.
    let _ = writeln!(h, "<h2>Configuration</h2>");
    if sweep {
        let _ = writeln!(
            h,
            "<p>The run file <code>{}</code> sweeps {}. Below: the values each point sets, then point 0's resolved configuration; every other point differs from it only in its swept values.</p>",
            esc(manifest.map_or("", |m| m.source_file.as_str())),
            esc(&keys.join(", "))
        );
        let _ = write!(
            h,
            "<div class=\"wide\"><table class=\"sortable\" id=\"points\"><thead><tr><th>point</th>"
        );
        for k in &keys {
            let _ = write!(h, "<th class=\"key\">{}</th>", esc(k));
        }
        let _ = writeln!(h, "</tr></thead><tbody>");
        for p in manifest.map_or(&[][..], |m| m.points.as_slice()) {
            let _ = write!(h, "<tr>");
            td(&mut h, &p.point.to_string(), f64::from(p.point));
            for k in &keys {
                let v = p.values.iter().find(|(n, _)| n == k).map(|(_, v)| v);
                let s = v.map_or("–".into(), crate::model::sweep::show);
                let sort = v.and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)));
                match sort {
                    Some(x) => td(&mut h, &s, x),
                    None => {
                        let _ = write!(h, "<td data-v=\"{}\">{}</td>", esc(&s), esc(&s));
                    }
                }
            }
            let _ = writeln!(h, "</tr>");
        }
        let _ = writeln!(h, "</tbody></table></div>");
    }
    let _ = writeln!(
        h,
        "<pre>{}</pre>",
        esc(base
            .as_deref()
            .unwrap_or("(no configuration found in the dataset)"))
    );
    let _ = writeln!(h, "<script>{SCRIPT}</script>\n</body></html>");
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
