//! `fmc stats`: statistics over a dataset folder, read back from its Parquet files with arrow-rs.
//!
//! Streams every `rollouts/*.parquet` file batch by batch; per group (default: sweep point) it
//! keeps counts and the values the quantiles need (8 bytes per rollout and metric). Quantiles are
//! type 7 (DuckDB's `quantile_cont`, numpy's default); rates carry 95% Wilson intervals.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{Array, BooleanArray, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::{Value, json};

use crate::error::{Error, Result};
use crate::statistics::{quantile_sorted, sorted, wilson};

/// Output format of `fmc stats`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// An aligned table for a terminal.
    Table,
    /// One CSV row per group.
    Csv,
    /// A JSON document.
    Json,
}

/// Quantile levels reported for each continuous metric.
pub const LEVELS: [(f64, &str); 4] = [(0.01, "p1"), (0.05, "p5"), (0.5, "p50"), (0.95, "p95")];
/// The continuous metrics, by column.
pub const METRICS: [&str; 4] = [
    "min_separation_m",
    "min_obstacle_clearance_m",
    "recovery_time_s",
    "formation_error_final_m",
];

/// A group key value, ordered (numbers numerically).
#[derive(Clone, Debug, PartialEq)]
enum Key {
    Int(u64),
    Num(f64),
    Bool(bool),
    Str(String),
}

impl Eq for Key {}
impl PartialOrd for Key {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Key {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        use Key::*;
        let num = |k: &Key| match k {
            Int(i) => Some(*i as f64),
            Num(x) => Some(*x),
            _ => None,
        };
        if let (Some(a), Some(b)) = (num(self), num(o)) {
            return a.total_cmp(&b);
        }
        match (self, o) {
            (Bool(a), Bool(b)) => a.cmp(b),
            (Str(a), Str(b)) => a.cmp(b),
            (Int(_) | Num(_), _) => std::cmp::Ordering::Less,
            (_, Int(_) | Num(_)) => std::cmp::Ordering::Greater,
            (Bool(_), _) => std::cmp::Ordering::Less,
            (_, Bool(_)) => std::cmp::Ordering::Greater,
        }
    }
}

impl Key {
    fn json(&self) -> Value {
        match self {
            Key::Int(i) => json!(i),
            Key::Num(x) => json!(x),
            Key::Bool(b) => json!(b),
            Key::Str(s) => json!(s),
        }
    }
}

#[derive(Debug, Default)]
struct Group {
    n: u64,
    collided: u64,
    violated: u64,
    hit: u64,
    with_obstacles: u64,
    values: [Vec<f64>; 4],
    effort_per_uav_sum: f64,
    effort_rows: u64,
}

fn data_err(path: &Path, message: impl Into<String>) -> Error {
    Error::Dataset {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn key_at(col: &dyn Array, i: usize, path: &Path, name: &str) -> Result<Key> {
    let any = col.as_any();
    Ok(match col.data_type() {
        DataType::UInt32 => Key::Int(u64::from(
            any.downcast_ref::<UInt32Array>().expect("u32").value(i),
        )),
        DataType::UInt64 => Key::Int(any.downcast_ref::<UInt64Array>().expect("u64").value(i)),
        DataType::Float64 => Key::Num(any.downcast_ref::<Float64Array>().expect("f64").value(i)),
        DataType::Boolean => Key::Bool(any.downcast_ref::<BooleanArray>().expect("bool").value(i)),
        DataType::Utf8 => Key::Str(
            any.downcast_ref::<StringArray>()
                .expect("utf8")
                .value(i)
                .to_string(),
        ),
        t => {
            return Err(data_err(
                path,
                format!("cannot group by column {name:?} of type {t}"),
            ));
        }
    })
}

fn column<'a, T: 'static>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| {
            data_err(
                path,
                format!("has no column {name:?} of the expected type: not an fmc rollouts file"),
            )
        })
}

/// The `rollouts/` part files of a dataset folder, sorted, after checking the folder.
pub fn part_files(dir: &Path) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        return Err(data_err(
            dir,
            "no such folder; give the folder `fmc run --out` wrote",
        ));
    }
    let rollouts = dir.join("rollouts");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&rollouts)
        .map_err(|_| data_err(dir, "has no rollouts/ folder: not an fmc dataset"))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(data_err(
            &rollouts,
            "holds no .parquet files: nothing to summarize (has the run finished a chunk?)",
        ));
    }
    Ok(files)
}

/// Computes the statistics of `dir` grouped by the columns `by` (default `point`).
pub fn stats(dir: &Path, by: &[String], format: Format) -> Result<String> {
    let by: Vec<String> = if by.is_empty() {
        vec!["point".into()]
    } else {
        by.to_vec()
    };
    let files = part_files(dir)?;
    let mut groups: BTreeMap<Vec<Key>, Group> = BTreeMap::new();
    let mut hash: Option<(String, PathBuf)> = None;
    for path in &files {
        let corrupt = |e: &dyn std::fmt::Display| {
            data_err(
                path,
                format!("is not a readable Parquet file ({e}); remove it or rerun that chunk with --resume"),
            )
        };
        let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).map_err(|e| corrupt(&e))?)
            .map_err(|e| corrupt(&e))?;
        let meta: Vec<(String, String)> = builder
            .metadata()
            .file_metadata()
            .key_value_metadata()
            .map(|kv| {
                kv.iter()
                    .map(|e| (e.key.clone(), e.value.clone().unwrap_or_default()))
                    .collect()
            })
            .unwrap_or_default();
        let h = meta
            .iter()
            .find(|(k, _)| k == "fmc.config_hash")
            .map(|(_, v)| v.clone())
            .ok_or_else(|| data_err(path, "has no fmc.config_hash metadata: not written by fmc"))?;
        match &hash {
            None => hash = Some((h, path.clone())),
            Some((first, fp)) if *first != h => {
                return Err(data_err(
                    dir,
                    format!(
                        "mixes files of two configurations: {} (config hash {}…) and {} ({}…); fmc stats reads one dataset at a time",
                        fp.display(),
                        &first[..12.min(first.len())],
                        path.display(),
                        &h[..12.min(h.len())]
                    ),
                ));
            }
            Some(_) => {}
        }
        let rollout_rows = builder.metadata().file_metadata().num_rows();
        // UAVs per rollout of this part file, from its twin in uavs/ (for effort per UAV).
        let uavs = dir.join("uavs").join(path.file_name().expect("a file"));
        let n_uavs = crate::data::parquet::parquet_rows(&uavs).map(|u| u as f64 / rollout_rows.max(1) as f64);
        for b in builder.build().map_err(|e| corrupt(&e))? {
            let b = b.map_err(|e| corrupt(&e))?;
            let keys: Vec<&dyn Array> = by
                .iter()
                .map(|k| {
                    b.column_by_name(k).map(|c| c.as_ref()).ok_or_else(|| {
                        let names: Vec<String> =
                            b.schema().fields().iter().map(|f| f.name().clone()).collect();
                        Error::Flag {
                            flag: "--by",
                            message: format!(
                                "no column {k:?} in {}; columns: {}",
                                path.display(),
                                names.join(", ")
                            ),
                        }
                    })
                })
                .collect::<Result<_>>()?;
            let coll = column::<UInt32Array>(&b, "collisions", path)?;
            let viol = column::<UInt32Array>(&b, "safety_violations", path)?;
            let hits = column::<UInt32Array>(&b, "obstacle_hits", path)?;
            let effort = column::<Float64Array>(&b, "control_effort", path)?;
            let metrics: Vec<&Float64Array> = METRICS
                .iter()
                .map(|m| column::<Float64Array>(&b, m, path))
                .collect::<Result<_>>()?;
            for i in 0..b.num_rows() {
                let key: Vec<Key> = keys
                    .iter()
                    .zip(&by)
                    .map(|(c, name)| key_at(*c, i, path, name))
                    .collect::<Result<_>>()?;
                let g = groups.entry(key).or_default();
                g.n += 1;
                g.collided += u64::from(coll.value(i) > 0);
                g.violated += u64::from(viol.value(i) > 0);
                for (k, m) in metrics.iter().enumerate() {
                    if m.is_valid(i) {
                        g.values[k].push(m.value(i));
                    }
                }
                if metrics[1].is_valid(i) {
                    g.with_obstacles += 1;
                    g.hit += u64::from(hits.value(i) > 0);
                }
                if let Some(n) = n_uavs {
                    g.effort_per_uav_sum += effort.value(i) / n;
                    g.effort_rows += 1;
                }
            }
        }
    }
    let (hash, _) = hash.expect("at least one file");
    let rate = |k: u64, n: u64| {
        let (lo, hi) = wilson(k, n);
        json!({"count": k, "p": if n > 0 { k as f64 / n as f64 } else { f64::NAN }, "lo": lo, "hi": hi})
    };
    let finite = |x: f64| {
        if x.is_finite() {
            json!(x)
        } else {
            json!(x.to_string())
        }
    };
    let mut out_groups = Vec::new();
    for (key, g) in &groups {
        let mut q = serde_json::Map::new();
        for (k, m) in METRICS.iter().enumerate() {
            let s = sorted(&g.values[k]);
            if s.is_empty() {
                q.insert((*m).into(), Value::Null);
                continue;
            }
            let levels: serde_json::Map<String, Value> = LEVELS
                .iter()
                .map(|(l, name)| ((*name).to_string(), finite(quantile_sorted(&s, *l))))
                .collect();
            q.insert((*m).into(), Value::Object(levels));
        }
        let group: serde_json::Map<String, Value> =
            by.iter().cloned().zip(key.iter().map(Key::json)).collect();
        out_groups.push(json!({
            "group": group,
            "rollouts": g.n,
            "p_collision": rate(g.collided, g.n),
            "p_safety_violation": rate(g.violated, g.n),
            "p_obstacle_hit": if g.with_obstacles > 0 { rate(g.hit, g.with_obstacles) } else { Value::Null },
            "quantiles": q,
            "control_effort_per_uav_mean": if g.effort_rows > 0 { json!(g.effort_per_uav_sum / g.effort_rows as f64) } else { Value::Null },
        }));
    }
    let doc = json!({
        "dataset": dir.display().to_string(),
        "config_hash": hash,
        "files": files.len(),
        "by": by,
        "quantile_definition": "type 7 (linear interpolation; DuckDB quantile_cont, numpy default)",
        "interval": "95% Wilson score",
        "groups": out_groups,
    });
    Ok(match format {
        Format::Json => serde_json::to_string_pretty(&doc).expect("serializable") + "\n",
        Format::Csv => csv(&doc, &by),
        Format::Table => table(&doc, &by),
    })
}

/// A group value as a table or CSV cell (strings unquoted).
pub fn cell(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        v => v.to_string(),
    }
}

fn num(v: &Value) -> String {
    match v {
        Value::Number(n) => n.as_f64().map_or("-".into(), |x| format!("{x:.4}")),
        Value::String(s) => s.clone(),
        _ => "-".into(),
    }
}

fn csv(doc: &Value, by: &[String]) -> String {
    let mut head: Vec<String> = by.to_vec();
    head.push("rollouts".into());
    for r in ["p_collision", "p_safety_violation", "p_obstacle_hit"] {
        for f in ["p", "lo", "hi"] {
            head.push(format!("{r}_{f}"));
        }
    }
    for m in METRICS {
        for (_, l) in LEVELS {
            head.push(format!("{m}_{l}"));
        }
    }
    head.push("control_effort_per_uav_mean".into());
    let quote = |s: String| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s
        }
    };
    let mut o = head
        .iter()
        .map(|h| quote(h.clone()))
        .collect::<Vec<_>>()
        .join(",")
        + "\n";
    for g in doc["groups"].as_array().expect("groups") {
        let mut row: Vec<String> = by.iter().map(|k| cell(&g["group"][k])).collect();
        row.push(g["rollouts"].to_string());
        for r in ["p_collision", "p_safety_violation", "p_obstacle_hit"] {
            for f in ["p", "lo", "hi"] {
                row.push(match &g[r][f] {
                    Value::Null => String::new(),
                    v => v.to_string(),
                });
            }
        }
        for m in METRICS {
            for (_, l) in LEVELS {
                row.push(match &g["quantiles"][m][l] {
                    Value::Null => String::new(),
                    Value::String(s) => s.clone(),
                    v => v.to_string(),
                });
            }
        }
        row.push(match &g["control_effort_per_uav_mean"] {
            Value::Null => String::new(),
            v => v.to_string(),
        });
        o += &(row.into_iter().map(quote).collect::<Vec<_>>().join(",") + "\n");
    }
    o
}

fn table(doc: &Value, by: &[String]) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "{}: {} files, config {}…; rates with 95% Wilson intervals, quantiles type 7",
        doc["dataset"].as_str().unwrap_or(""),
        doc["files"],
        &doc["config_hash"].as_str().unwrap_or("")[..12]
    );
    let rate = |v: &Value| {
        if v.is_null() {
            "-".to_string()
        } else {
            format!(
                "{:.3} [{:.3},{:.3}]",
                v["p"].as_f64().unwrap_or(f64::NAN),
                v["lo"].as_f64().unwrap_or(0.0),
                v["hi"].as_f64().unwrap_or(1.0)
            )
        }
    };
    let mut rows: Vec<Vec<String>> = Vec::new();
    let mut head: Vec<String> = by.to_vec();
    head.extend(
        [
            "rollouts",
            "P(collision)",
            "P(safety viol.)",
            "P(obstacle hit)",
            "min sep p1/p5/p50 m",
            "clearance p5/p50 m",
            "recovery p50/p95 s",
            "final e p50/p95 m",
            "effort/UAV",
        ]
        .map(String::from),
    );
    rows.push(head);
    for g in doc["groups"].as_array().expect("groups") {
        let q = &g["quantiles"];
        let mut row: Vec<String> = by.iter().map(|k| cell(&g["group"][k])).collect();
        row.push(g["rollouts"].to_string());
        row.push(rate(&g["p_collision"]));
        row.push(rate(&g["p_safety_violation"]));
        row.push(rate(&g["p_obstacle_hit"]));
        let m = &q["min_separation_m"];
        row.push(format!("{}/{}/{}", num(&m["p1"]), num(&m["p5"]), num(&m["p50"])));
        let c = &q["min_obstacle_clearance_m"];
        row.push(if c.is_null() {
            "-".into()
        } else {
            format!("{}/{}", num(&c["p5"]), num(&c["p50"]))
        });
        let r = &q["recovery_time_s"];
        row.push(format!("{}/{}", num(&r["p50"]), num(&r["p95"])));
        let f = &q["formation_error_final_m"];
        row.push(format!("{}/{}", num(&f["p50"]), num(&f["p95"])));
        row.push(num(&g["control_effort_per_uav_mean"]));
        rows.push(row);
    }
    let widths: Vec<usize> = (0..rows[0].len())
        .map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0))
        .collect();
    for r in &rows {
        let cells: Vec<String> = r.iter().zip(&widths).map(|(s, w)| format!("{s:>w$}")).collect();
        let _ = writeln!(o, "{}", cells.join("  "));
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_order_numbers_numerically() {
        let mut k = vec![
            Key::Int(10),
            Key::Num(2.5),
            Key::Str("a".into()),
            Key::Bool(true),
            Key::Int(2),
        ];
        k.sort();
        assert_eq!(
            k,
            vec![
                Key::Int(2),
                Key::Num(2.5),
                Key::Int(10),
                Key::Bool(true),
                Key::Str("a".into())
            ]
        );
    }
}
