//! The event of `fmc estimate --event EXPR` (docs/estimate.md): comparisons of a rollout's
//! metrics with numbers, joined by `and` / `or` and parentheses. A non-finite rollout has every
//! event (its metrics are null: the conservative reading). Each event also has a *score*, a
//! continuous margin with event ⊂ {score ≥ 0}, that importance sampling learns its proposal
//! from and splitting raises level by level; events whose atoms all have a score that only
//! grows during a flight are *running* events, the ones splitting can estimate.

use crate::data::records::{RolloutRecord, Status};
use crate::model::plan::Plan;
use crate::model::step::Real;
use crate::model::step::metrics::RolloutAcc;

/// A metric of `rollouts/` an event may name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Column {
    /// `min_separation_m`.
    MinSeparation,
    /// `min_obstacle_clearance_m`.
    MinObstacleClearance,
    /// `collisions` (after the start).
    Collisions,
    /// `safety_violations` (after the start).
    SafetyViolations,
    /// `obstacle_hits` (after the start).
    ObstacleHits,
    /// `obstacle_violations` (after the start).
    ObstacleViolations,
    /// `recovery_time_s`.
    RecoveryTime,
    /// `formation_error_final_m`.
    FormationErrorFinal,
    /// `formation_error_rms_m`.
    FormationErrorRms,
    /// `formation_error_max_m`.
    FormationErrorMax,
    /// `control_effort`.
    ControlEffort,
}

impl Column {
    /// Every column, as named in the dataset.
    pub const ALL: [(Column, &'static str); 11] = [
        (Column::MinSeparation, "min_separation_m"),
        (Column::MinObstacleClearance, "min_obstacle_clearance_m"),
        (Column::Collisions, "collisions"),
        (Column::SafetyViolations, "safety_violations"),
        (Column::ObstacleHits, "obstacle_hits"),
        (Column::ObstacleViolations, "obstacle_violations"),
        (Column::RecoveryTime, "recovery_time_s"),
        (Column::FormationErrorFinal, "formation_error_final_m"),
        (Column::FormationErrorRms, "formation_error_rms_m"),
        (Column::FormationErrorMax, "formation_error_max_m"),
        (Column::ControlEffort, "control_effort"),
    ];

    /// The column's name.
    pub fn name(self) -> &'static str {
        Column::ALL
            .iter()
            .find(|(c, _)| *c == self)
            .map(|(_, n)| *n)
            .expect("listed")
    }

    fn count(self) -> bool {
        matches!(
            self,
            Column::Collisions | Column::SafetyViolations | Column::ObstacleHits | Column::ObstacleViolations
        )
    }

    /// The value in a finite rollout's row (NaN where the row has none).
    fn of(self, r: &RolloutRecord) -> f64 {
        match self {
            Column::MinSeparation => r.min_separation_m,
            Column::MinObstacleClearance => r.min_obstacle_clearance_m.unwrap_or(f64::NAN),
            Column::Collisions => f64::from(r.collisions),
            Column::SafetyViolations => f64::from(r.safety_violations),
            Column::ObstacleHits => f64::from(r.obstacle_hits),
            Column::ObstacleViolations => f64::from(r.obstacle_violations),
            // Never within r1: null in the dataset, false in every comparison, as in SQL.
            Column::RecoveryTime => r.recovery_time_s.unwrap_or(f64::NAN),
            Column::FormationErrorFinal => r.formation_error_final_m,
            Column::FormationErrorRms => r.formation_error_rms_m,
            Column::FormationErrorMax => r.formation_error_max_m,
            Column::ControlEffort => r.control_effort,
        }
    }
}

/// A comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    /// `<`
    Lt,
    /// `<=`
    Le,
    /// `>`
    Gt,
    /// `>=`
    Ge,
    /// `==`
    Eq,
    /// `!=`
    Ne,
}

impl Op {
    fn text(self) -> &'static str {
        match self {
            Op::Lt => "<",
            Op::Le => "<=",
            Op::Gt => ">",
            Op::Ge => ">=",
            Op::Eq => "==",
            Op::Ne => "!=",
        }
    }
    fn holds(self, v: f64, c: f64) -> bool {
        match self {
            Op::Lt => v < c,
            Op::Le => v <= c,
            Op::Gt => v > c,
            Op::Ge => v >= c,
            Op::Eq => v == c,
            Op::Ne => v != c && !v.is_nan(),
        }
    }
}

/// `column op value`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Atom {
    /// The metric.
    pub column: Column,
    /// The comparison.
    pub op: Op,
    /// The number compared with.
    pub value: f64,
}

/// What a score of an atom measures.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Margin {
    /// `c − min separation`, with c the threshold of the atom or of its count's event.
    Separation(f64),
    /// `c − min obstacle clearance`.
    Clearance(f64),
    /// `value − c` of a column that only grows (control effort).
    Growing(Column, f64),
    /// `c − value` or `value − c` of a column whose value is known at the end only.
    AtEnd(Column, f64, bool),
}

impl Atom {
    fn holds(&self, r: &RolloutRecord) -> bool {
        self.op.holds(self.column.of(r), self.value)
    }

    /// The margin of this atom, if it has one (plan: the thresholds of the count columns).
    fn margin(&self, plan: &Plan) -> Option<Margin> {
        let (c, op, v) = (self.column, self.op, self.value);
        let p = &plan.config;
        if c.count() {
            // A count above c ≥ 0 needs at least one event, and an event is a distance
            // below the column's threshold.
            let any =
                matches!((op, v), (Op::Gt, v) if v >= 0.0) || matches!((op, v), (Op::Ge, v) if v >= 1.0);
            if !any {
                return None;
            }
            return Some(match c {
                Column::Collisions => Margin::Separation(p.metrics.collision_distance_m),
                Column::SafetyViolations => Margin::Separation(p.iapf.d_min_m),
                Column::ObstacleHits => Margin::Clearance(0.0),
                _ => Margin::Clearance(p.obstacle_field.d_min_m),
            });
        }
        let below = matches!(op, Op::Lt | Op::Le);
        let above = matches!(op, Op::Gt | Op::Ge);
        Some(match c {
            Column::MinSeparation if below => Margin::Separation(v),
            Column::MinObstacleClearance if below => Margin::Clearance(v),
            Column::ControlEffort if above => Margin::Growing(c, v),
            _ if below || above => Margin::AtEnd(c, v, below),
            _ => return None,
        })
    }
}

impl Margin {
    fn running(self) -> bool {
        !matches!(self, Margin::AtEnd(..))
    }
    fn of_row(self, r: &RolloutRecord) -> f64 {
        let v = |c: Column| c.of(r);
        match self {
            Margin::Separation(c) => c - r.min_separation_m,
            Margin::Clearance(c) => c - r.min_obstacle_clearance_m.unwrap_or(f64::INFINITY),
            Margin::Growing(col, c) => v(col) - c,
            Margin::AtEnd(col, c, true) => c - v(col),
            Margin::AtEnd(col, c, false) => v(col) - c,
        }
    }
    fn of_acc<R: Real>(self, acc: &RolloutAcc<R>) -> f64 {
        match self {
            Margin::Separation(c) => c - acc.min_separation.f64(),
            Margin::Clearance(c) => c - acc.min_clearance.f64(),
            Margin::Growing(_, c) => acc.uav.iter().map(|u| u.effort.f64()).sum::<f64>() - c,
            Margin::AtEnd(..) => unreachable!("only running margins are read during a flight"),
        }
    }
}

/// An event on a rollout's metrics.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// One comparison.
    Atom(Atom),
    /// All of them.
    And(Vec<Event>),
    /// Any of them.
    Or(Vec<Event>),
}

impl Event {
    /// Parses `text`; the error says where and what was expected.
    pub fn parse(text: &str) -> Result<Event, String> {
        let tokens = tokenize(text)?;
        let mut p = Parser { t: &tokens, i: 0 };
        let e = p.or()?;
        if let Some((at, tok)) = p.t.get(p.i) {
            return Err(format!("at character {}: unexpected {tok}", at + 1));
        }
        Ok(e)
    }

    /// Every atom, in order.
    pub fn atoms(&self) -> Vec<Atom> {
        match self {
            Event::Atom(a) => vec![*a],
            Event::And(v) | Event::Or(v) => v.iter().flat_map(Event::atoms).collect(),
        }
    }

    /// Whether the rollout of `r` has the event (a non-finite one has every event).
    pub fn holds(&self, r: &RolloutRecord) -> bool {
        if r.status != Status::Ok {
            return true;
        }
        match self {
            Event::Atom(a) => a.holds(r),
            Event::And(v) => v.iter().all(|e| e.holds(r)),
            Event::Or(v) => v.iter().any(|e| e.holds(r)),
        }
    }

    /// Why the event has no score (an atom with `==` or `!=`, a count compared downwards), or
    /// None when it has one.
    pub fn no_score(&self, plan: &Plan) -> Option<String> {
        self.atoms().iter().find(|a| a.margin(plan).is_none()).map(|a| {
            format!(
                "{} {} {} has no continuous margin to guide the sampling",
                a.column.name(),
                a.op.text(),
                a.value
            )
        })
    }

    /// Why splitting cannot estimate it (an atom whose value is known only at the end of a
    /// flight), or None when it is a running event.
    pub fn not_running(&self, plan: &Plan) -> Option<String> {
        if let Some(why) = self.no_score(plan) {
            return Some(why);
        }
        self.atoms()
            .iter()
            .find(|a| !a.margin(plan).expect("scored").running())
            .map(|a| {
                format!(
                    "{} {} {} is known only at the end of a flight (splitting needs a margin that only grows: \
                     min_separation_m or min_obstacle_clearance_m below a number, an event count above one, \
                     control_effort above one)",
                    a.column.name(),
                    a.op.text(),
                    a.value
                )
            })
    }

    /// The score of a finished rollout (+∞ for a non-finite one); the event holds only where it
    /// is ≥ 0. Needs [`Event::no_score`] to be None.
    pub fn score(&self, r: &RolloutRecord, plan: &Plan) -> f64 {
        if r.status != Status::Ok {
            return f64::INFINITY;
        }
        self.fold(&|a: &Atom| a.margin(plan).expect("scored").of_row(r))
    }

    /// The running score of a flight after its last step, which only grows (+∞ once non-finite).
    /// Needs [`Event::not_running`] to be None.
    pub fn running_score<R: Real>(&self, acc: &RolloutAcc<R>, finite: bool, plan: &Plan) -> f64 {
        if !finite {
            return f64::INFINITY;
        }
        self.fold(&|a: &Atom| a.margin(plan).expect("scored").of_acc(acc))
    }

    fn fold(&self, atom: &dyn Fn(&Atom) -> f64) -> f64 {
        let nan_low = |x: f64| if x.is_nan() { f64::NEG_INFINITY } else { x };
        match self {
            Event::Atom(a) => nan_low(atom(a)),
            Event::And(v) => v.iter().map(|e| e.fold(atom)).fold(f64::INFINITY, f64::min),
            Event::Or(v) => v.iter().map(|e| e.fold(atom)).fold(f64::NEG_INFINITY, f64::max),
        }
    }

    /// The event as a SQL condition on `rollouts/` (DuckDB): non-finite rows have it, NaN
    /// compares false.
    pub fn to_sql(&self) -> String {
        format!("(status = 'nonfinite' OR {})", self.sql())
    }

    fn sql(&self) -> String {
        match self {
            Event::Atom(a) => {
                let op = match a.op {
                    Op::Eq => "=",
                    o => o.text(),
                };
                format!(
                    "coalesce({c} {op} {v} AND NOT isnan({c}::DOUBLE), false)",
                    c = a.column.name(),
                    v = number_sql(a.value)
                )
            }
            Event::And(v) => format!("({})", v.iter().map(Event::sql).collect::<Vec<_>>().join(" AND ")),
            Event::Or(v) => format!("({})", v.iter().map(Event::sql).collect::<Vec<_>>().join(" OR ")),
        }
    }
}

impl std::fmt::Display for Event {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Event::Atom(a) => write!(f, "{} {} {}", a.column.name(), a.op.text(), a.value),
            Event::And(v) | Event::Or(v) => {
                let join = if matches!(self, Event::And(_)) {
                    " and "
                } else {
                    " or "
                };
                let parts: Vec<String> = v
                    .iter()
                    .map(|e| match e {
                        Event::Atom(_) => e.to_string(),
                        _ => format!("({e})"),
                    })
                    .collect();
                f.write_str(&parts.join(join))
            }
        }
    }
}

fn number_sql(v: f64) -> String {
    if v.is_finite() {
        format!("{v:?}")
    } else if v > 0.0 {
        "'inf'::DOUBLE".into()
    } else {
        "'-inf'::DOUBLE".into()
    }
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Name(String),
    Num(f64),
    Op(Op),
    And,
    Or,
    Open,
    Close,
}

impl std::fmt::Display for Tok {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Tok::Name(n) => write!(f, "{n:?}"),
            Tok::Num(x) => write!(f, "the number {x}"),
            Tok::Op(o) => write!(f, "'{}'", o.text()),
            Tok::And => f.write_str("'and'"),
            Tok::Or => f.write_str("'or'"),
            Tok::Open => f.write_str("'('"),
            Tok::Close => f.write_str("')'"),
        }
    }
}

fn tokenize(text: &str) -> Result<Vec<(usize, Tok)>, String> {
    let b: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        let at = i;
        if c.is_whitespace() {
            i += 1;
            continue;
        }
        let two: String = b[i..(i + 2).min(b.len())].iter().collect();
        let tok = if let Some(op) = [("<=", Op::Le), (">=", Op::Ge), ("==", Op::Eq), ("!=", Op::Ne)]
            .iter()
            .find(|(s, _)| two == *s)
            .map(|(_, o)| *o)
        {
            i += 2;
            Tok::Op(op)
        } else if c == '<' || c == '>' {
            i += 1;
            Tok::Op(if c == '<' { Op::Lt } else { Op::Gt })
        } else if c == '=' {
            return Err(format!("at character {}: '=' compares as '=='", at + 1));
        } else if c == '(' || c == ')' {
            i += 1;
            if c == '(' { Tok::Open } else { Tok::Close }
        } else if c.is_ascii_digit() || c == '.' || c == '-' || c == '+' {
            let mut j = i + 1;
            while j < b.len()
                && (b[j].is_ascii_alphanumeric()
                    || b[j] == '.'
                    || ((b[j] == '-' || b[j] == '+') && matches!(b[j - 1], 'e' | 'E')))
            {
                j += 1;
            }
            let s: String = b[i..j].iter().collect();
            let x: f64 = s
                .parse()
                .map_err(|_| format!("at character {}: {s:?} is not a number", at + 1))?;
            if x.is_nan() {
                return Err(format!("at character {}: NaN compares with nothing", at + 1));
            }
            if x.is_infinite() {
                return Err(format!(
                    "at character {}: {s} is beyond the range of a number; write inf for infinity",
                    at + 1
                ));
            }
            i = j;
            Tok::Num(x)
        } else if c.is_ascii_alphabetic() || c == '_' {
            let mut j = i + 1;
            while j < b.len() && (b[j].is_ascii_alphanumeric() || b[j] == '_') {
                j += 1;
            }
            let s: String = b[i..j].iter().collect();
            i = j;
            match s.to_ascii_lowercase().as_str() {
                "and" => Tok::And,
                "or" => Tok::Or,
                "inf" | "infinity" => Tok::Num(f64::INFINITY),
                _ => Tok::Name(s),
            }
        } else if c == '&' || c == '|' {
            return Err(format!(
                "at character {}: join comparisons with 'and' and 'or'",
                at + 1
            ));
        } else {
            return Err(format!("at character {}: unexpected {c:?}", at + 1));
        };
        out.push((at, tok));
    }
    if out.is_empty() {
        return Err("is empty; write a comparison such as \"collisions > 0\"".into());
    }
    Ok(out)
}

struct Parser<'a> {
    t: &'a [(usize, Tok)],
    i: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Option<&Tok> {
        self.t.get(self.i).map(|(_, t)| t)
    }
    fn at(&self) -> String {
        match self.t.get(self.i) {
            Some((a, t)) => format!("at character {}, {t}", a + 1),
            None => "at the end".into(),
        }
    }
    fn or(&mut self) -> Result<Event, String> {
        let mut v = vec![self.and()?];
        while self.peek() == Some(&Tok::Or) {
            self.i += 1;
            v.push(self.and()?);
        }
        Ok(if v.len() == 1 { v.remove(0) } else { Event::Or(v) })
    }
    fn and(&mut self) -> Result<Event, String> {
        let mut v = vec![self.unary()?];
        while self.peek() == Some(&Tok::And) {
            self.i += 1;
            v.push(self.unary()?);
        }
        Ok(if v.len() == 1 { v.remove(0) } else { Event::And(v) })
    }
    fn unary(&mut self) -> Result<Event, String> {
        if self.peek() == Some(&Tok::Open) {
            self.i += 1;
            let e = self.or()?;
            if self.peek() != Some(&Tok::Close) {
                return Err(format!("{}: expected ')'", self.at()));
            }
            self.i += 1;
            return Ok(e);
        }
        let Some(Tok::Name(name)) = self.peek().cloned() else {
            return Err(format!("{}: expected a column name or '('", self.at()));
        };
        let column = Column::ALL
            .iter()
            .find(|(_, n)| *n == name)
            .map(|(c, _)| *c)
            .ok_or_else(|| {
                let names: Vec<&str> = Column::ALL.iter().map(|(_, n)| *n).collect();
                format!(
                    "{}: no such column; an event compares one of {}",
                    self.at(),
                    names.join(", ")
                )
            })?;
        self.i += 1;
        let Some(Tok::Op(op)) = self.peek().cloned() else {
            return Err(format!(
                "{}: expected a comparison (<, <=, >, >=, ==, !=) after {name}",
                self.at()
            ));
        };
        self.i += 1;
        let Some(Tok::Num(value)) = self.peek().cloned() else {
            return Err(format!("{}: expected a number after '{}'", self.at(), op.text()));
        };
        self.i += 1;
        Ok(Event::Atom(Atom { column, op, value }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_parse_with_precedence_and_errors_say_where() {
        let e =
            Event::parse("collisions > 0 or min_separation_m < 1.5 and formation_error_final_m > 1").unwrap();
        // `and` binds tighter than `or`.
        let Event::Or(v) = &e else { panic!("{e:?}") };
        assert_eq!(v.len(), 2);
        assert!(matches!(&v[1], Event::And(w) if w.len() == 2));
        assert_eq!(
            e.to_string(),
            "collisions > 0 or (min_separation_m < 1.5 and formation_error_final_m > 1)"
        );
        let p = Event::parse("(collisions > 0 or obstacle_hits >= 1) and control_effort > 1e3").unwrap();
        assert!(matches!(p, Event::And(_)));
        assert_eq!(p.atoms()[2].value, 1000.0);
        for (bad, says) in [
            ("", "empty"),
            ("collision > 0", "no such column"),
            ("collisions 0", "expected a comparison"),
            ("collisions > ", "at the end: expected a number"),
            ("collisions > 0 and", "expected a column name"),
            ("(collisions > 0", "expected ')'"),
            ("collisions = 0", "'=='"),
            ("collisions > 0 && obstacle_hits > 0", "'and' and 'or'"),
            ("collisions > 0 obstacle_hits > 0", "at character 16"),
            ("min_separation_m < 1.5.2", "not a number"),
            ("min_separation_m < 1e999", "write inf"),
        ] {
            let err = Event::parse(bad).unwrap_err();
            assert!(err.contains(says), "{bad:?}: {err}");
        }
    }

    #[test]
    fn sql_of_an_event_counts_nonfinite_rows_and_nan_as_false() {
        let e = Event::parse("min_separation_m < 1.5 or recovery_time_s >= inf").unwrap();
        assert_eq!(
            e.to_sql(),
            "(status = 'nonfinite' OR (coalesce(min_separation_m < 1.5 AND NOT isnan(min_separation_m::DOUBLE), false) OR \
             coalesce(recovery_time_s >= 'inf'::DOUBLE AND NOT isnan(recovery_time_s::DOUBLE), false)))"
        );
    }
}
