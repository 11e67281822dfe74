//! `fmc status DIR`: what a dataset holds and lacks ([`crate::data::status`]) as a table or
//! JSON, and its verdict as the exit status: 0 complete, 1 incomplete, 2 inconsistent or
//! unreadable.

use std::fmt::Write as _;
use std::path::Path;

use crate::data::status::{DatasetStatus, Verdict, survey};
use crate::error::Result;

/// The status of `dir`, rendered, and the exit code its verdict gives.
pub fn status(dir: &Path, json: bool) -> Result<(String, u8)> {
    let s = survey(dir)?;
    let code = match s.verdict {
        Verdict::Complete => 0,
        Verdict::Incomplete => 1,
        Verdict::Inconsistent => 2,
    };
    let text = if json {
        serde_json::to_string_pretty(&s).expect("serializable") + "\n"
    } else {
        table(&s)
    };
    Ok((text, code))
}

fn table(s: &DatasetStatus) -> String {
    let mut o = String::new();
    let opt = |v: &Option<String>| v.clone().unwrap_or_else(|| "?".into());
    let _ = writeln!(o, "{}", s.dataset);
    let _ = writeln!(
        o,
        "  {:<11}{}, config hash {}…, fmc {}, {} rows, {} rollouts per part file",
        "dataset",
        opt(&s.name),
        &opt(&s.config_hash)[..12.min(opt(&s.config_hash).len())],
        opt(&s.fmc_version),
        opt(&s.precision),
        s.chunk_rollouts.map_or("?".into(), |c| c.to_string())
    );
    let _ = writeln!(
        o,
        "  {:<11}{} point{}{}; {} of {} rollouts written",
        "work",
        s.points,
        if s.points == 1 { "" } else { "s" },
        if s.sweep_keys.is_empty() {
            String::new()
        } else {
            format!(" over {}", s.sweep_keys.join(", "))
        },
        s.rollouts_done,
        s.rollouts_total
    );
    let u = &s.units;
    let _ = writeln!(
        o,
        "  {:<11}{} of {} written, {} in flight, {} missing",
        "units", u.finished, u.total, u.in_flight, u.missing
    );
    for sh in &s.shards {
        let _ = writeln!(
            o,
            "  {:<11}{:<11}{} of {} units{}",
            format!("shard {}/{}", sh.index, sh.count),
            sh.state,
            sh.finished,
            sh.units,
            sh.manifest
                .as_ref()
                .map(|m| format!("  ({m})"))
                .unwrap_or_default()
        );
    }
    let rows: Vec<String> = s.rows.iter().map(|(t, n)| format!("{t} {n}")).collect();
    let _ = writeln!(o, "  {:<11}{}", "rows", rows.join(", "));
    let ran: Vec<String> = s
        .ran
        .iter()
        .map(|r| {
            format!(
                "{} {} {} ({} part files)",
                r.backend, r.precision, r.kernel, r.files
            )
        })
        .collect();
    if !ran.is_empty() {
        let _ = writeln!(o, "  {:<11}{}", "ran", ran.join("; "));
    }
    for p in &s.problems {
        let _ = writeln!(o, "  - {p}");
    }
    let _ = writeln!(
        o,
        "verdict: {}",
        match s.verdict {
            Verdict::Complete => "complete",
            Verdict::Incomplete => "incomplete",
            Verdict::Inconsistent => "inconsistent",
        }
    );
    o
}
