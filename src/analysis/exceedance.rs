//! Exceedance curves: P(column ≤ x) (or P(column ≥ x)) against x for one sweep point, with a
//! pointwise 95% band, from a plain run's rows (Wilson) or the weighted rows of `fmc estimate`
//! (docs/estimate.md: Σ weight · 1{value ≤ x} / normalizer, normal over the estimate's
//! replicates). `fmc plot --kind exceedance` draws it; `fmc report` shows it for the minimum
//! separation and the obstacle clearance.

use std::collections::HashMap;

use arrow_array::{Array, BooleanArray, Float64Array, UInt32Array};

use crate::data::estimate::EstimateFile;
use crate::data::reader::{DatasetReader, column, f64s, strs, u32s};
use crate::error::{Error, Result};
use crate::statistics::{Z95, wilson};

/// The columns an exceedance curve can be drawn for.
pub const COLUMNS: [&str; 7] = [
    "min_separation_m",
    "min_obstacle_clearance_m",
    "recovery_time_s",
    "formation_error_final_m",
    "formation_error_rms_m",
    "formation_error_max_m",
    "control_effort",
];

/// Points of the curve at most (the tail's ranks spaced geometrically, the bulk's evenly).
const MAX_POINTS: usize = 400;

/// One point of the curve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CurvePoint {
    /// The threshold.
    pub x: f64,
    /// P(column ≤ x) (or ≥ x), non-finite rollouts counted at every x.
    pub p: f64,
    /// Lower end of the pointwise 95% band.
    pub lo: f64,
    /// Upper end (NaN where the weights give none).
    pub hi: f64,
}

/// An exceedance curve of one point.
#[derive(Clone, Debug, PartialEq)]
pub struct Curve {
    /// The column.
    pub column: String,
    /// P(column ≥ x) rather than P(column ≤ x).
    pub above: bool,
    /// Sweep point.
    pub point: u32,
    /// Rows read (counted ones).
    pub rows: u64,
    /// Of them non-finite: their value is null; they count at every x (conservative).
    pub nonfinite: u64,
    /// `None` for rows of weight 1, else the estimate's method (`is`, `ams`).
    pub weighted: Option<String>,
    /// The points, x ascending.
    pub points: Vec<CurvePoint>,
}

impl Curve {
    /// What the band is.
    pub fn band(&self) -> &'static str {
        if self.weighted.is_some() {
            "pointwise 95% normal over the estimate's replicates"
        } else {
            "pointwise 95% Wilson"
        }
    }

    /// The y label: P(column ≤ x) or P(column ≥ x).
    pub fn label(&self) -> String {
        format!("P({} {} x)", self.column, if self.above { "≥" } else { "≤" })
    }
}

/// The exceedance curve of `column` at `point`, at ranks that keep the tail's detail.
pub fn curve(reader: &DatasetReader, point: u32, column_name: &str, above: bool) -> Result<Curve> {
    curve_at(reader, point, column_name, above, None)
}

/// The exceedance curve at the thresholds `at` (ascending; None: at ranks of the rows, the
/// curve `fmc plot` draws). At a threshold x it is exactly Σ weight · 1{value ≤ x} (or ≥ x) /
/// normalizer over the counted rows, non-finite ones included.
pub fn curve_at(
    reader: &DatasetReader,
    point: u32,
    column_name: &str,
    above: bool,
    at: Option<&[f64]>,
) -> Result<Curve> {
    if !COLUMNS.contains(&column_name) {
        return Err(Error::Flag {
            flag: "--column",
            message: format!(
                "{column_name:?} is not a continuous column of rollouts/; use one of {}",
                COLUMNS.join(", ")
            ),
        });
    }
    let estimate = EstimateFile::read(&reader.dir)?;
    let est = estimate
        .as_ref()
        .and_then(|e| e.points.iter().find(|p| p.point == point))
        .filter(|p| p.method != "mc");
    // (danger-ordered value, weight, replicate) of each finite row.
    let mut rows: Vec<(f64, f64, u32)> = Vec::new();
    let (mut n, mut nonfinite) = (0u64, 0u64);
    let mut nonfinite_rows: Vec<(f64, u32)> = Vec::new();
    let sign = if above { -1.0 } else { 1.0 };
    for path in reader.parts("rollouts")? {
        reader.read(&path, |b| {
            let pt = u32s(b, "point", &path)?;
            let status = strs(b, "status", &path)?;
            let v = column::<Float64Array>(b, column_name, &path)?;
            let counted = b
                .column_by_name("counted")
                .and_then(|c| c.as_any().downcast_ref::<BooleanArray>());
            let weights = match est {
                Some(_) => Some((f64s(b, "log_weight", &path)?, u32s(b, "replicate", &path)?)),
                None => None,
            };
            for i in 0..b.num_rows() {
                if pt.value(i) != point || counted.is_some_and(|c| !c.value(i)) {
                    continue;
                }
                let (w, r) = weights.map_or((1.0, i as u32), |(lw, rep): (&Float64Array, &UInt32Array)| {
                    (lw.value(i).exp(), rep.value(i))
                });
                n += 1;
                if status.value(i) == "nonfinite" {
                    nonfinite += 1;
                    nonfinite_rows.push((w, r));
                } else if v.is_valid(i) && !v.value(i).is_nan() {
                    rows.push((sign * v.value(i), w, r));
                }
            }
            Ok(())
        })?;
    }
    if rows.is_empty() {
        return Err(Error::Dataset {
            path: reader.dir.clone(),
            message: format!(
                "has no finite values of {column_name} at point {point} ({n} rows{}): nothing to draw",
                if column_name == "min_obstacle_clearance_m" {
                    "; the clearance is null without obstacles"
                } else {
                    ""
                }
            ),
        });
    }
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    // (x, rows at or beyond it in the dangerous direction), x in danger order.
    let cuts: Vec<(f64, usize)> = match at {
        None => ranks(rows.len())
            .into_iter()
            .map(|t| {
                // Ties: every row of the value.
                let mut t = t;
                while t + 1 < rows.len() && rows[t + 1].0 == rows[t].0 {
                    t += 1;
                }
                (sign * rows[t].0, t + 1)
            })
            .collect(),
        Some(xs) => {
            let mut c: Vec<(f64, usize)> = xs
                .iter()
                .map(|&x| (x, rows.partition_point(|r| r.0 <= sign * x)))
                .collect();
            c.sort_by_key(|&(_, k)| k);
            c
        }
    };
    let mut points = Vec::with_capacity(cuts.len());
    match est {
        None => {
            // Weight 1: k of n.
            for &(x, c) in &cuts {
                let k = c as u64 + nonfinite;
                let (lo, hi) = wilson(k, n);
                points.push(CurvePoint {
                    x,
                    p: k as f64 / n as f64,
                    lo,
                    hi,
                });
            }
        }
        Some(e) => {
            // Per replicate r its sum a_r of weight below x; p = Σa / normalizer and the
            // variance of A_r = a_r / G, G = normalizer / R, over the R replicates.
            let mut index: HashMap<u32, usize> = HashMap::new();
            for r in rows.iter().map(|x| x.2).chain(nonfinite_rows.iter().map(|x| x.1)) {
                let k = index.len();
                index.entry(r).or_insert(k);
            }
            let big_r = index.len() as f64;
            let g = e.normalizer / big_r;
            let mut a = vec![0.0f64; index.len()];
            let (mut sum, mut sum_sq) = (0.0f64, 0.0f64);
            let mut add = |w: f64, r: u32, sum: &mut f64, sum_sq: &mut f64| {
                let j = index[&r];
                *sum_sq += (a[j] + w) * (a[j] + w) - a[j] * a[j];
                *sum += w;
                a[j] += w;
            };
            for &(w, r) in &nonfinite_rows {
                add(w, r, &mut sum, &mut sum_sq);
            }
            let mut next = 0usize;
            for &(x, c) in &cuts {
                while next < c {
                    add(rows[next].1, rows[next].2, &mut sum, &mut sum_sq);
                    next += 1;
                }
                let p = sum / e.normalizer;
                let var = if big_r > 1.0 {
                    ((sum_sq / (g * g) - big_r * p * p) / (big_r - 1.0)).max(0.0) / big_r
                } else {
                    f64::INFINITY
                };
                let half = Z95 * var.sqrt();
                points.push(CurvePoint {
                    x,
                    p,
                    lo: (p - half).max(0.0),
                    hi: (p + half).min(1.0),
                });
            }
        }
    }
    if at.is_none() {
        points.dedup_by(|b, a| a.x == b.x);
    }
    if above {
        points.reverse();
    }
    Ok(Curve {
        column: column_name.into(),
        above,
        point,
        rows: n,
        nonfinite,
        weighted: est.map(|e| e.method.clone()),
        points,
    })
}

/// The ranks (0-based, of `n` sorted rows, dangerous end first) the curve is evaluated at: all
/// of them up to [`MAX_POINTS`], else half spaced geometrically from the tail and half evenly.
fn ranks(n: usize) -> Vec<usize> {
    if n <= MAX_POINTS {
        return (0..n).collect();
    }
    let half = MAX_POINTS / 2;
    let mut r: Vec<usize> = (0..half)
        .map(|i| ((n as f64).powf(i as f64 / (half - 1) as f64) - 1.0).round() as usize)
        .chain((0..half).map(|i| i * (n - 1) / (half - 1)))
        .map(|x| x.min(n - 1))
        .collect();
    r.sort_unstable();
    r.dedup();
    r
}

#[cfg(test)]
mod tests {
    use super::ranks;

    #[test]
    fn ranks_cover_both_ends_in_order() {
        assert_eq!(ranks(5), vec![0, 1, 2, 3, 4]);
        let r = ranks(1_000_000);
        assert_eq!(r[0], 0);
        assert_eq!(*r.last().unwrap(), 999_999);
        assert!(r.windows(2).all(|w| w[0] < w[1]));
        assert!(r.len() <= 400);
        // The tail is dense: ranks 0..10 are all there.
        assert!((0..10).all(|k| r.contains(&k)));
    }
}
