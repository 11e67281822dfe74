//! `[sweep]`: one run file expanded into sweep points (docs/sweeps.md).
//!
//! A key of `[sweep]` is a dotted path into the run file (`"consensus.gamma"`); its value is a
//! list (a grid axis: every combination of the lists is a point) or a range `{ min, max }`,
//! sampled `samples` times by `sample = "random"` or `"lhs"` (Latin hypercube). Points are
//! numbered samples-outer, grid-inner (the last listed axis fastest). Each point's configuration
//! is the run file with its values set, parsed and validated exactly like a run file; an error is
//! reported at the sweep line that produced it. Sampling draws from Threefry stream `Sweep`
//! (counter `[sample, dim << 1 | perm]`), so a sweep expands the same on every machine.

use sha2::{Digest, Sha256};
use std::path::Path;

use crate::error::{Error, Result};
use crate::model::config::{self, ConfigError, RunConfig};
use crate::model::plan::Plan;
use crate::model::rng::{Stream, stream_key, sweep_word, threefry2x32_20, uniform};

/// The most points a sweep may expand to (each is a full configuration, a part of the manifest
/// and of every summary).
pub const MAX_POINTS: u64 = 100_000;

/// Keys of `[sweep]` that are not dotted paths.
pub const RESERVED: [&str; 2] = ["sample", "samples"];

/// One sweep point: its index, its swept values and its plan.
#[derive(Clone, Debug)]
pub struct Point {
    /// Index (0-based), the `point` column.
    pub index: u32,
    /// (dotted path, value) of every swept key, in the order of [`Study::keys`].
    pub values: Vec<(String, toml::Value)>,
    /// The point's plan.
    pub plan: Plan,
}

/// A run file with its sweep expanded.
#[derive(Clone, Debug)]
pub struct Study {
    /// The swept dotted paths, as written.
    pub keys: Vec<String>,
    /// The points (one, with no values, without `[sweep]`).
    pub points: Vec<Point>,
    /// SHA-256 over every point's configuration: what `--resume` and shards check.
    pub hash: String,
}

impl Study {
    /// A study of one plan (a run file without `[sweep]`): its hash is the plan's.
    pub fn single(plan: Plan) -> Self {
        Self {
            keys: Vec::new(),
            hash: plan.config_hash.clone(),
            points: vec![Point {
                index: 0,
                values: Vec::new(),
                plan,
            }],
        }
    }

    /// A study of swept `keys` and its `points`; the hash covers every point's configuration
    /// and the keys.
    fn new(keys: Vec<String>, points: Vec<Point>) -> Self {
        let mut hasher = Sha256::new();
        for p in &points {
            hasher.update(p.plan.config_hash.as_bytes());
        }
        for k in &keys {
            hasher.update(k.as_bytes());
        }
        Self {
            keys,
            points,
            hash: format!("{:x}", hasher.finalize()),
        }
    }

    /// Total rollouts over all points.
    pub fn rollouts(&self) -> u64 {
        self.points.iter().map(|p| u64::from(p.plan.rollouts())).sum()
    }

    /// Total agent-steps over all points.
    pub fn agent_steps(&self) -> f64 {
        self.points.iter().map(|p| p.plan.agent_steps()).sum()
    }
}

/// Overrides from the command line, applied to every point before validation.
#[derive(Clone, Copy, Debug, Default)]
pub struct Overrides {
    /// `--rollouts`.
    pub rollouts: Option<u32>,
    /// `--seed`.
    pub seed: Option<u64>,
}

/// Loads and expands a run file.
pub fn load(path: &Path, o: Overrides) -> Result<Study> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::ReadConfig {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(parse(&text, &path.display().to_string(), o)?)
}

fn line_of(text: &str, needle: &str) -> Option<(usize, usize)> {
    // The sweep key as written (quoted), after the [sweep] header.
    let start = text.find("[sweep]").unwrap_or(0);
    let at = text[start..].find(needle).map(|i| i + start)?;
    let line = text[..at].matches('\n').count() + 1;
    let col = at - text[..at].rfind('\n').map_or(0, |i| i + 1) + 1;
    Some((line, col))
}

/// Dotted paths of every leaf of a TOML table (arrays are leaves).
fn leaves(t: &toml::Table, prefix: &str, out: &mut Vec<String>) {
    for (k, v) in t {
        let p = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(sub) => leaves(sub, &p, out),
            _ => out.push(p),
        }
    }
}

fn set_path(t: &mut toml::Table, path: &str, v: toml::Value) {
    let mut parts: Vec<&str> = path.split('.').collect();
    let last = parts.pop().expect("non-empty path");
    let mut cur = t;
    for p in parts {
        cur = cur
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .expect("checked to be a table path");
    }
    cur.insert(last.to_string(), v);
}

enum Axis {
    List(Vec<toml::Value>),
    Range { min: f64, max: f64, integer: bool },
}

/// How ranges are sampled.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Sampling {
    Random,
    Lhs,
}

/// A `[sweep]` table read and checked: its axes (in the order written) and, with ranges, how
/// many samples of them and how.
struct SweepSpec {
    axes: Vec<(String, Axis)>,
    sampling: Option<Sampling>,
    samples: u32,
}

/// The run file's text, for locating errors at their `[sweep]` line.
struct Source<'a> {
    text: &'a str,
    file: &'a str,
}

impl Source<'_> {
    fn err(&self, key: &str, message: String) -> ConfigError {
        ConfigError::new(
            self.file,
            line_of(self.text, &format!("\"{key}\"")).or_else(|| line_of(self.text, key)),
            Some(format!("sweep.\"{key}\"")),
            message,
        )
    }
}

/// Parses and expands run-file text: the base configuration, the `[sweep]` table read into
/// axes, the ranges sampled, every point's configuration parsed and validated like a run file.
pub fn parse(text: &str, file: &str, o: Overrides) -> std::result::Result<Study, ConfigError> {
    let mut base = config::parse(text, file)?;
    apply(&mut base, o);
    let Some(sweep) = base.sweep.take() else {
        return Ok(Study::single(Plan::new(base)));
    };
    let src = Source { text, file };
    // The file without its sweep: what every point starts from.
    let mut raw: toml::Table = toml::from_str(text).expect("parsed above");
    raw.remove("sweep");
    let spec = SweepSpec::read(&sweep, &sweepable_paths(&base, &raw), &src)?;
    let sampled = spec.sample(base.run.seed);
    let points = spec.expand(&raw, &sampled, &src, o)?;
    Ok(Study::new(
        spec.axes.into_iter().map(|(k, _)| k).collect(),
        points,
    ))
}

/// Every dotted path a sweep may name: each leaf of a fully written configuration, and of the
/// file as written (generated sections, `formation.shape` and `.topology`, are consumed by
/// resolution and so absent from the resolved configuration).
fn sweepable_paths(base: &RunConfig, raw: &toml::Table) -> Paths {
    let mut schema: toml::Table = toml::Table::try_from(base).expect("a config serializes");
    // Keys left out of the resolved TOML at their defaults (so that old run files keep their
    // hash) are sweepable all the same.
    for (section, table) in base.defaulted_keys() {
        let into = schema
            .entry(section)
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if let Some(into) = into.as_table_mut() {
            for (k, v) in table {
                into.entry(k).or_insert(v);
            }
        }
    }
    let mut names = Vec::new();
    leaves(&schema, "", &mut names);
    leaves(raw, "", &mut names);
    names.sort();
    names.dedup();
    Paths {
        names,
        schema,
        raw: raw.clone(),
    }
}

/// The dotted paths of a configuration, and the tables they were found in (for a key's type).
struct Paths {
    names: Vec<String>,
    schema: toml::Table,
    raw: toml::Table,
}

impl Paths {
    /// The current value at `key`.
    fn value(&self, key: &str) -> Option<&toml::Value> {
        lookup(&self.schema, key).or_else(|| lookup(&self.raw, key))
    }
}

impl SweepSpec {
    /// Reads the `[sweep]` table: `sample`/`samples` and one axis per dotted path.
    fn read(sweep: &toml::Table, paths: &Paths, src: &Source) -> std::result::Result<Self, ConfigError> {
        let mut sampling = None;
        let mut samples = None;
        let mut axes = Vec::new();
        for (key, v) in sweep {
            match key.as_str() {
                "sample" => match v.as_str() {
                    Some("random") => sampling = Some(Sampling::Random),
                    Some("lhs") => sampling = Some(Sampling::Lhs),
                    _ => return Err(src.err(key, "must be \"random\" or \"lhs\"".into())),
                },
                "samples" => match v {
                    toml::Value::Integer(n) if (1..=MAX_POINTS as i64).contains(n) => {
                        samples = Some(*n as u32)
                    }
                    toml::Value::Integer(n) if *n >= 1 => {
                        return Err(src.err(
                            key,
                            format!("{n} samples is more than the limit of {MAX_POINTS} sweep points"),
                        ));
                    }
                    toml::Value::Float(x) if x.fract() == 0.0 && *x >= 1.0 => {
                        return Err(src.err(
                            key,
                            format!(
                                "{x:e} is written as a float; write a whole number without a decimal point or exponent (at most {MAX_POINTS})"
                            ),
                        ));
                    }
                    _ => {
                        return Err(src.err(
                            key,
                            format!("must be a whole number ≥ 1 and at most {MAX_POINTS}, got {v}"),
                        ));
                    }
                },
                _ => axes.push((key.clone(), axis(key, v, paths, src)?)),
            }
        }
        let has_range = axes.iter().any(|(_, a)| matches!(a, Axis::Range { .. }));
        let samples = match (sampling, samples, has_range) {
            (Some(_), Some(n), true) => n,
            (None, None, false) => 1,
            (_, _, true) => {
                let k = &axes
                    .iter()
                    .find(|(_, a)| matches!(a, Axis::Range { .. }))
                    .expect("has range")
                    .0;
                return Err(src.err(
                    k,
                    "a range needs sample = \"random\" or \"lhs\" and samples = N in [sweep]".into(),
                ));
            }
            _ => {
                let k = if sampling.is_some() { "sample" } else { "samples" };
                return Err(src.err(
                    k,
                    "sample/samples need at least one range { min, max } to sample".into(),
                ));
            }
        };
        if axes.is_empty() {
            return Err(src.err("sweep", "[sweep] names no key to sweep".into()));
        }
        let spec = Self {
            axes,
            sampling,
            samples,
        };
        spec.check_size(src)?;
        Ok(spec)
    }

    /// The point count within [`MAX_POINTS`], checked before anything is sampled or expanded.
    fn check_size(&self, src: &Source) -> std::result::Result<(), ConfigError> {
        let total = self.points();
        if total > MAX_POINTS {
            return Err(src.err(
                &self.axes[0].0,
                format!(
                    "{total} sweep points ({}) is more than the limit of {MAX_POINTS}; sweep fewer values, or split the study into several run files",
                    self.axes
                        .iter()
                        .map(|(k, a)| format!(
                            "{k}: {}",
                            match a {
                                Axis::List(l) => format!("{} values", l.len()),
                                Axis::Range { .. } => format!("{} samples", self.samples),
                            }
                        ))
                        .collect::<Vec<_>>()
                        .join(" × ")
                ),
            ));
        }
        Ok(())
    }

    /// How many points the sweep expands to (samples × the product of the list lengths),
    /// counted before anything is expanded.
    fn points(&self) -> u64 {
        self.axes
            .iter()
            .filter_map(|(_, a)| match a {
                Axis::List(l) => Some(l.len() as u64),
                Axis::Range { .. } => None,
            })
            .fold(u64::from(self.samples), u64::saturating_mul)
    }

    /// The ranges' values, `[sample][range dimension]`, from Threefry stream `Sweep`.
    fn sample(&self, seed: u64) -> Vec<Vec<f64>> {
        let key = stream_key(seed, 0, Stream::Sweep);
        let ranges: Vec<(f64, f64)> = self
            .axes
            .iter()
            .filter_map(|(_, a)| match a {
                Axis::Range { min, max, .. } => Some((*min, *max)),
                Axis::List(_) => None,
            })
            .collect();
        let n = self.samples;
        let mut sampled = vec![vec![0.0f64; ranges.len()]; n as usize];
        for (d, &(min, max)) in ranges.iter().enumerate() {
            let u = |s: u32, perm: bool| uniform(threefry2x32_20([s, sweep_word(d as u32, perm)], key)[0]);
            if self.sampling == Some(Sampling::Lhs) {
                let mut order: Vec<u32> = (0..n).collect();
                order.sort_by_key(|&s| (threefry2x32_20([s, sweep_word(d as u32, true)], key)[1], s));
                for (stratum, &s) in order.iter().enumerate() {
                    sampled[s as usize][d] =
                        min + (max - min) * (stratum as f64 + u(s, false)) / f64::from(n);
                }
            } else {
                for s in 0..n {
                    sampled[s as usize][d] = min + (max - min) * u(s, false);
                }
            }
        }
        sampled
    }

    /// Every point: samples outer, grid inner (the last listed axis fastest), each the file with
    /// its values set, parsed and validated like a run file; an error is reported at the sweep
    /// line that produced it.
    fn expand(
        &self,
        raw: &toml::Table,
        sampled: &[Vec<f64>],
        src: &Source,
        o: Overrides,
    ) -> std::result::Result<Vec<Point>, ConfigError> {
        let lists: Vec<(usize, &Vec<toml::Value>)> = self
            .axes
            .iter()
            .enumerate()
            .filter_map(|(i, (_, a))| match a {
                Axis::List(l) => Some((i, l)),
                Axis::Range { .. } => None,
            })
            .collect();
        let ranges: Vec<(usize, bool)> = self
            .axes
            .iter()
            .enumerate()
            .filter_map(|(i, (_, a))| match a {
                Axis::Range { integer, .. } => Some((i, *integer)),
                Axis::List(_) => None,
            })
            .collect();
        let grid: usize = lists.iter().map(|(_, l)| l.len()).product();
        let mut points = Vec::with_capacity(self.points() as usize);
        for sample in sampled {
            for g in 0..grid {
                let mut values: Vec<Option<toml::Value>> = vec![None; self.axes.len()];
                let mut rem = g;
                for (i, l) in lists.iter().rev() {
                    values[*i] = Some(l[rem % l.len()].clone());
                    rem /= l.len();
                }
                for (d, &(i, integer)) in ranges.iter().enumerate() {
                    values[i] = Some(if integer {
                        toml::Value::Integer(sample[d].round() as i64)
                    } else {
                        toml::Value::Float(sample[d])
                    });
                }
                let values: Vec<(String, toml::Value)> = self
                    .axes
                    .iter()
                    .zip(values)
                    .map(|((k, _), v)| (k.clone(), v.expect("every axis set")))
                    .collect();
                let index = points.len() as u32;
                let plan = point_plan(raw, &values, index, src, o, &self.axes[0].0)?;
                points.push(Point { index, values, plan });
            }
        }
        Ok(points)
    }
}

/// The axis a `[sweep]` entry gives: a list of values, or a `{ min, max }` range of a numeric key.
fn axis(key: &str, v: &toml::Value, paths: &Paths, src: &Source) -> std::result::Result<Axis, ConfigError> {
    if !paths.names.iter().any(|p| p == key) {
        let hint = config::nearest(key, paths.names.iter().map(String::as_str))
            .map(|n| format!("; did you mean \"{n}\"?"))
            .unwrap_or_default();
        let what = if paths.names.iter().any(|p| p.starts_with(&format!("{key}."))) {
            "names a section, not a value; sweep one of its keys".to_string()
        } else {
            format!("unknown dotted path{hint}")
        };
        return Err(src.err(key, what));
    }
    if key == "name" || key.starts_with("formation.edges") || key.starts_with("obstacles") {
        return Err(src.err(
            key,
            "cannot be swept (lists of tables and the name are not sweep keys)".into(),
        ));
    }
    match v {
        toml::Value::Array(list) if list.is_empty() => {
            Err(src.err(key, "empty list: give at least one value".into()))
        }
        toml::Value::Array(list) => Ok(Axis::List(list.clone())),
        toml::Value::Table(t) => {
            let num = |name: &str| -> std::result::Result<f64, ConfigError> {
                match t.get(name) {
                    Some(toml::Value::Float(x)) => Ok(*x),
                    Some(toml::Value::Integer(x)) => Ok(*x as f64),
                    Some(_) => Err(src.err(key, format!("range {name} must be a number"))),
                    None => Err(src.err(key, format!("range needs {name} (write {{ min = …, max = … }})"))),
                }
            };
            if let Some(extra) = t.keys().find(|k| *k != "min" && *k != "max") {
                return Err(src.err(
                    key,
                    format!("unknown range key {extra:?}: a range is {{ min = …, max = … }}"),
                ));
            }
            let (min, max) = (num("min")?, num("max")?);
            for (name, x) in [("min", min), ("max", max)] {
                if !x.is_finite() {
                    return Err(src.err(key, format!("range {name} must be a finite number, got {x}")));
                }
            }
            if min > max {
                return Err(src.err(key, format!("range min {min} > max {max}: swap them")));
            }
            let current = paths.value(key);
            match current {
                Some(toml::Value::Float(_)) | Some(toml::Value::Integer(_)) => {}
                _ => return Err(src.err(key, "a range needs a numeric key".into())),
            }
            Ok(Axis::Range {
                min,
                max,
                integer: matches!(current, Some(toml::Value::Integer(_))),
            })
        }
        _ => Err(src.err(
            key,
            "must be a list of values [a, b, …] or a range { min = …, max = … }".into(),
        )),
    }
}

/// The plan of point `index`: the file with `values` set, parsed and validated; an error names
/// the point and its values and is reported at the line of the key that caused it.
fn point_plan(
    raw: &toml::Table,
    values: &[(String, toml::Value)],
    index: u32,
    src: &Source,
    o: Overrides,
    first_key: &str,
) -> std::result::Result<Plan, ConfigError> {
    let mut t = raw.clone();
    for (k, v) in values {
        set_path(&mut t, k, v.clone());
    }
    let point_text = toml::to_string(&t).expect("a table serializes");
    let mut cfg = config::parse(&point_text, src.file).map_err(|e| {
        let described: Vec<String> = values.iter().map(|(k, v)| format!("{k} = {v}")).collect();
        let blame = e
            .key
            .as_deref()
            .and_then(|k| values.iter().find(|(sk, _)| k.starts_with(sk.as_str())))
            .map_or(first_key, |(k, _)| k.as_str());
        src.err(
            blame,
            format!(
                "point {index} ({}): {}{}",
                described.join(", "),
                e.key.map(|k| format!("{k}: ")).unwrap_or_default(),
                e.message
            ),
        )
    })?;
    apply(&mut cfg, o);
    Ok(Plan::new(cfg))
}

fn apply(cfg: &mut RunConfig, o: Overrides) {
    if let Some(r) = o.rollouts {
        cfg.run.rollouts = r;
    }
    if let Some(s) = o.seed {
        cfg.run.seed = s;
    }
}

fn lookup<'a>(t: &'a toml::Table, path: &str) -> Option<&'a toml::Value> {
    let mut parts = path.split('.');
    let mut cur = t.get(parts.next()?)?;
    for p in parts {
        cur = cur.as_table()?.get(p)?;
    }
    Some(cur)
}

/// A sweep value as text for tables and the manifest (strings unquoted).
pub fn show(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "name = \"t\"\n[run]\nduration_s = 1.0\n[formation]\npreset = \"paper\"\n";

    fn study(sweep: &str) -> Study {
        parse(&format!("{BASE}[sweep]\n{sweep}"), "t.toml", Overrides::default())
            .unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn lhs_puts_one_sample_in_every_stratum_of_every_range() {
        let s = study(
            "sample = \"lhs\"\nsamples = 10\n\"obstacle_field.c\" = { min = 10.0, max = 20.0 }\n\"consensus.gamma\" = { min = 1.0, max = 3.0 }\n",
        );
        assert_eq!(s.points.len(), 10);
        for (k, (lo, hi)) in [(0, (10.0, 20.0)), (1, (1.0, 3.0))] {
            let mut strata: Vec<usize> = s
                .points
                .iter()
                .map(|p| {
                    let x = p.values[k].1.as_float().unwrap();
                    assert!((lo..hi).contains(&x));
                    ((x - lo) / (hi - lo) * 10.0) as usize
                })
                .collect();
            strata.sort();
            assert_eq!(strata, (0..10).collect::<Vec<_>>(), "range {k}");
        }
        // The values reach the point's configuration.
        assert_eq!(
            s.points[3].plan.config.obstacle_field.c,
            s.points[3].values[0].1.as_float().unwrap()
        );
    }

    #[test]
    fn keys_absent_for_a_derived_default_are_sweepable() {
        // randomize.min_initial_separation_m (absent: the collision distance) and
        // links.delay_max_s (absent: delay_s), neither written in BASE.
        let s = study(
            "\"randomize.min_initial_separation_m\" = [0.0, 0.5]\n\"links.delay_max_s\" = [0.04, 0.1]\n",
        );
        assert_eq!(s.points.len(), 4);
        let got: Vec<(Option<f64>, Option<f64>)> = s
            .points
            .iter()
            .map(|p| {
                let c = &p.plan.config;
                (c.randomize.min_initial_separation_m, c.links.delay_max_s)
            })
            .collect();
        for want in [(0.0, 0.04), (0.0, 0.1), (0.5, 0.04), (0.5, 0.1)] {
            assert!(got.contains(&(Some(want.0), Some(want.1))), "{got:?}");
        }
    }

    #[test]
    fn grids_multiply_samples_and_expansion_is_reproducible() {
        let text = "sample = \"random\"\nsamples = 3\n\"consensus.gamma\" = { min = 1.0, max = 3.0 }\n\"obstacle_field.aux\" = [true, false]\n";
        let (a, b) = (study(text), study(text));
        assert_eq!(a.points.len(), 6);
        assert_eq!(a.hash, b.hash);
        let va: Vec<_> = a.points.iter().map(|p| p.values.clone()).collect();
        let vb: Vec<_> = b.points.iter().map(|p| p.values.clone()).collect();
        assert_eq!(va, vb);
        // Samples outer, grid inner: points 0 and 1 share the sampled gamma.
        assert_eq!(va[0][0], va[1][0]);
        assert_ne!(va[0][0], va[2][0]);
        assert!(!a.points[1].plan.config.obstacle_field.aux);
        // Another seed draws other samples.
        let c = parse(
            &format!("{BASE}[sweep]\n{text}"),
            "t.toml",
            Overrides {
                rollouts: None,
                seed: Some(7),
            },
        )
        .unwrap();
        assert_ne!(c.points[0].values, a.points[0].values);
    }
}
