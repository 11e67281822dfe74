//! The pictures of one traced flight (trajectories, separations, formation error, speed, pitch
//! and heading), the effort bars of a point and its exceedance curves.

use std::collections::BTreeMap;
use std::ops::Range;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::style;
use super::{Area, Axes, Kind, plot_err};
use crate::data::reader::{DatasetReader, f64s, u32s};
use crate::data::records::Trace;
use crate::error::{Error, Result};

fn err(reader: &DatasetReader, m: impl Into<String>) -> Error {
    Error::Dataset {
        path: reader.dir.clone(),
        message: m.into(),
    }
}

/// One UAV's points of a picture, in time order.
type UavLine = (u32, Vec<(f64, f64)>);

/// Columns of [`Tracks::col`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Col {
    T,
    X,
    Y,
    Z,
    Speed,
    Pitch,
    Heading,
    FormationError,
    ReferenceDeviation,
}

/// One traced rollout by UAV, cut to the window: the rows of each UAV in time order.
#[derive(Debug)]
struct Tracks {
    trace: Trace,
    /// uav → its rows of `trace` in the window, by time.
    by_uav: BTreeMap<u32, Vec<usize>>,
    /// The point's configuration (`fmc.config`), resolved.
    config: crate::model::config::RunConfig,
    /// The window drawn, s.
    window: (f64, f64),
    /// Time between trace samples, s.
    every_s: f64,
}

impl Tracks {
    fn read(reader: &DatasetReader, kind: Kind, point: u32, rollout: u32, axes: &Axes) -> Result<Self> {
        let (trace, config) = reader.trace(point, rollout)?;
        let config =
            crate::model::config::parse(&config, "fmc.config").map_err(|e| err(reader, e.to_string()))?;
        let end = trace.t.iter().copied().fold(0.0, f64::max);
        let (a, b) = axes.window.of(kind).unwrap_or((0.0, end));
        if a > end {
            return Err(Error::Flag {
                flag: "--window",
                message: format!(
                    "starts at {a} s, after the traced flight ends ({end} s); give a window inside 0:{end}, or --window all"
                ),
            });
        }
        let mut by_uav: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
        for (i, u) in trace.uav.iter().enumerate() {
            if trace.t[i] >= a - 1e-9 && trace.t[i] <= b + 1e-9 {
                by_uav.entry(*u).or_default().push(i);
            }
        }
        for rows in by_uav.values_mut() {
            rows.sort_by(|x, y| trace.t[*x].total_cmp(&trace.t[*y]));
        }
        let every_s = config.run.dt_s * config.output.trace_every_steps as f64;
        Ok(Self {
            trace,
            by_uav,
            config,
            window: (a, b.min(end)),
            every_s,
        })
    }

    fn col(&self, k: Col) -> &[f64] {
        let t = &self.trace;
        match k {
            Col::T => &t.t,
            Col::X => &t.pos[0],
            Col::Y => &t.pos[1],
            Col::Z => &t.pos[2],
            Col::Speed => &t.speed,
            Col::Pitch => &t.pitch_deg,
            Col::Heading => &t.heading_deg,
            Col::FormationError => &t.formation_error_m,
            Col::ReferenceDeviation => &t.reference_deviation_m,
        }
    }

    /// Per UAV, its (column `xk`, column `yk`) points in time order.
    fn lines(&self, xk: Col, yk: Col) -> Vec<UavLine> {
        let (xs, ys) = (self.col(xk), self.col(yk));
        self.by_uav
            .iter()
            .map(|(u, rows)| (*u, rows.iter().map(|&i| (xs[i], ys[i])).collect()))
            .collect()
    }

    /// (t, 3-D distance, planar distance, altitude difference) between UAVs `a` and `b` (their
    /// samples pair up by time order).
    fn distance(&self, a: u32, b: u32) -> Option<Vec<[f64; 4]>> {
        let (ra, rb) = (self.by_uav.get(&a)?, self.by_uav.get(&b)?);
        let p = &self.trace.pos;
        Some(
            ra.iter()
                .zip(rb)
                .map(|(&i, &j)| {
                    let d = [p[0][i] - p[0][j], p[1][i] - p[1][j], p[2][i] - p[2][j]];
                    let planar = d[0].hypot(d[1]);
                    [self.trace.t[i], planar.hypot(d[2]), planar, d[2].abs()]
                })
                .collect(),
        )
    }

    /// Each UAV's position in the formation frame (forward, left) relative to the formation's
    /// reference point: R(−ψ₀)·(p_i − ρ̄) with ρ̄ = mean_j (p_j − R(ψ₀)·off_j) (docs/model.md §5),
    /// in time order; and the desired offsets (forward, left).
    fn formation_frame(&self) -> (Vec<UavLine>, Vec<(f64, f64)>) {
        let f = &self.config.formation;
        let offsets = f.offsets_m.clone().unwrap_or_default();
        let psi = f.initial_heading_deg.to_radians();
        let ground: Vec<[f64; 3]> = offsets
            .iter()
            .map(|o| crate::model::config::rotate_offset(*o, psi))
            .collect();
        let uavs: Vec<(u32, &Vec<usize>)> = self.by_uav.iter().map(|(u, r)| (*u, r)).collect();
        let n = uavs.iter().map(|(_, r)| r.len()).min().unwrap_or(0);
        let p = &self.trace.pos;
        let off = |u: u32| ground.get(u as usize - 1).copied().unwrap_or([0.0; 3]);
        let mut out: Vec<(u32, Vec<(f64, f64)>)> =
            uavs.iter().map(|(u, _)| (*u, Vec::with_capacity(n))).collect();
        let (s, c) = (-psi).sin_cos();
        for k in 0..n {
            let (mut rx, mut ry) = (0.0, 0.0);
            for (u, rows) in &uavs {
                let i = rows[k];
                rx += p[0][i] - off(*u)[0];
                ry += p[1][i] - off(*u)[1];
            }
            let m = uavs.len() as f64;
            let (rx, ry) = (rx / m, ry / m);
            for (slot, (_, rows)) in out.iter_mut().zip(&uavs) {
                let i = rows[k];
                let (dx, dy) = (p[0][i] - rx, p[1][i] - ry);
                slot.1.push((dx * c - dy * s, dx * s + dy * c));
            }
        }
        (out, offsets.iter().map(|o| (o[0], o[1])).collect())
    }

    /// "point P rollout R, t = a–b s (sampled every h s)".
    fn what(&self, point: u32, rollout: u32) -> String {
        format!(
            "point {point}, rollout {rollout}, t = {}–{} s, sampled every {} s",
            style::tick(self.window.0),
            style::tick(self.window.1),
            style::tick(self.every_s)
        )
    }
}

/// The range of finite values, padded by 5%.
fn range(v: impl Iterator<Item = f64>) -> Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in v.filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(1e-6 + hi.abs() * 1e-6);
    (lo - pad)..(hi + pad)
}

/// Ranges of x and y grown so that a metre is as long on both axes of a `w`×`h` px plot.
fn equal_aspect(x: Range<f64>, y: Range<f64>, w: f64, h: f64) -> (Range<f64>, Range<f64>) {
    let (dx, dy) = (x.end - x.start, y.end - y.start);
    let per = (dx / w).max(dy / h);
    let (cx, cy) = ((x.start + x.end) / 2.0, (y.start + y.end) / 2.0);
    let (hx, hy) = (per * w / 2.0, per * h / 2.0);
    ((cx - hx)..(cx + hx), (cy - hy)..(cy + hy))
}

/// A title centred at the top of `area`.
fn heading(area: &Area, title: &str, sub: &str) -> Result<()> {
    let w = area.dim_in_pixel().0 as i32;
    area.draw(&Text::new(
        title.to_string(),
        (w / 2, 8),
        style::font(style::CAPTION).pos(Pos::new(HPos::Center, VPos::Top)),
    ))
    .map_err(plot_err)?;
    area.draw(&Text::new(
        sub.to_string(),
        (w / 2, 50),
        style::font(style::SUB).pos(Pos::new(HPos::Center, VPos::Top)),
    ))
    .map_err(plot_err)?;
    Ok(())
}

type Chart<'a, 'b> = ChartContext<
    'a,
    SVGBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// A panel with its axes drawn.
fn panel<'a, 'b>(
    area: &'a Area<'b>,
    title: &str,
    x: Range<f64>,
    y: Range<f64>,
    xl: &str,
    yl: &str,
) -> Result<Chart<'a, 'b>> {
    let mut b = ChartBuilder::on(area);
    b.margin(14).x_label_area_size(70).y_label_area_size(110);
    if !title.is_empty() {
        b.caption(title, style::font(style::PANEL));
    }
    let mut c = b.build_cartesian_2d(x, y).map_err(plot_err)?;
    let (w, h) = area.dim_in_pixel();
    c.configure_mesh()
        .x_labels((w as usize / 120).clamp(3, 10))
        .y_labels((h as usize / 60).clamp(3, 10))
        .x_desc(xl)
        .y_desc(yl)
        .light_line_style(WHITE)
        .label_style(style::font(style::TICKS))
        .axis_desc_style(style::font(style::AXIS_TITLE))
        .x_label_formatter(&|v| style::tick(*v))
        .y_label_formatter(&|v| style::tick(*v))
        .draw()
        .map_err(plot_err)?;
    Ok(c)
}

/// Named lines in the series colours, with a legend when `legend`.
fn lines<'a, 'b: 'a>(c: &mut Chart<'a, 'b>, named: &[(String, Vec<(f64, f64)>)], legend: bool) -> Result<()> {
    for (k, (name, line)) in named.iter().enumerate() {
        let col = style::series(k);
        let s = c
            .draw_series(LineSeries::new(
                line.iter().copied(),
                col.stroke_width(style::LINE),
            ))
            .map_err(plot_err)?;
        if legend {
            s.label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 30, y)], col.stroke_width(3)));
        }
    }
    if legend {
        c.configure_series_labels()
            .label_font(style::font(style::LEGEND))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(150, 150, 150))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(plot_err)?;
    }
    Ok(())
}

fn uav_names(l: Vec<UavLine>) -> Vec<(String, Vec<(f64, f64)>)> {
    l.into_iter().map(|(u, v)| (format!("U{u}"), v)).collect()
}

/// A time series of one column per UAV.
fn series(area: &Area, tr: &Tracks, col: Col, title: &str, yl: &str, legend: bool) -> Result<()> {
    let named = uav_names(tr.lines(Col::T, col));
    let ys = range(named.iter().flat_map(|l| l.1.iter().map(|p| p.1)));
    let mut c = panel(area, title, tr.window.0..tr.window.1, ys, "t, s", yl)?;
    lines(&mut c, &named, legend)
}

pub(super) fn chart(
    kind: Kind,
    reader: &DatasetReader,
    point: u32,
    rollout: u32,
    axes: &Axes,
    root: &Area,
) -> Result<()> {
    match kind {
        Kind::Effort => return effort(reader, point, root),
        Kind::Exceedance => {
            let column = axes.column.as_deref().unwrap_or("min_separation_m");
            let c = crate::analysis::exceedance::curve(reader, point, column, axes.above)?;
            return exceedance(&c, root);
        }
        _ => {}
    }
    let tr = Tracks::read(reader, kind, point, rollout, axes)?;
    if tr.by_uav.values().all(|r| r.is_empty()) {
        return Err(Error::Flag {
            flag: "--window",
            message: format!("holds no trace sample of point {point} rollout {rollout}; widen it"),
        });
    }
    let (top, body) = root.split_vertically(88);
    match kind {
        Kind::Trajectories => {
            heading(&top, "Trajectories", &tr.what(point, rollout))?;
            let (upper, lower) = body.split_vertically(body.dim_in_pixel().1 * 62 / 100);
            let (left, right) = upper.split_horizontally(upper.dim_in_pixel().0 / 2);
            // The formation frame: the geometry, equal metres on both axes.
            let (rel, desired) = tr.formation_frame();
            let rel = uav_names(rel);
            let (w, h) = left.dim_in_pixel();
            let (xs, ys) = equal_aspect(
                range(
                    rel.iter()
                        .flat_map(|l| l.1.iter().map(|p| p.0))
                        .chain(desired.iter().map(|d| d.0)),
                ),
                range(
                    rel.iter()
                        .flat_map(|l| l.1.iter().map(|p| p.1))
                        .chain(desired.iter().map(|d| d.1)),
                ),
                f64::from(w) - 110.0,
                f64::from(h) - 100.0,
            );
            let mut c = panel(
                &left,
                "formation frame (○ start, ● end, × desired)",
                xs,
                ys,
                "forward, m",
                "left, m",
            )?;
            lines(&mut c, &rel, false)?;
            for (k, (_, l)) in rel.iter().enumerate() {
                let col = style::series(k);
                if let (Some(a), Some(b)) = (l.first(), l.last()) {
                    c.draw_series([Circle::new(*a, 6, col.stroke_width(2))])
                        .map_err(plot_err)?;
                    c.draw_series([Circle::new(*b, 6, col.filled())])
                        .map_err(plot_err)?;
                }
            }
            c.draw_series(desired.iter().map(|d| Cross::new(*d, 8, BLACK.stroke_width(2))))
                .map_err(plot_err)?;
            // The ground frame.
            let ground = uav_names(tr.lines(Col::X, Col::Y));
            let (w, h) = right.dim_in_pixel();
            let (xs, ys) = equal_aspect(
                range(ground.iter().flat_map(|l| l.1.iter().map(|p| p.0))),
                range(ground.iter().flat_map(|l| l.1.iter().map(|p| p.1))),
                f64::from(w) - 110.0,
                f64::from(h) - 100.0,
            );
            let mut c = panel(&right, "ground frame, top view", xs, ys, "x, m", "y, m")?;
            lines(&mut c, &ground, true)?;
            series(&lower, &tr, Col::Z, "altitude", "z, m", false)
        }
        Kind::FormationError => {
            heading(&top, "Formation error", &tr.what(point, rollout))?;
            let mut named = uav_names(tr.lines(Col::T, Col::ReferenceDeviation))
                .into_iter()
                .map(|(n, l)| (format!("{n}: ‖ρ_iF − ρ̄‖"), l))
                .collect::<Vec<_>>();
            let total = tr
                .lines(Col::T, Col::FormationError)
                .into_iter()
                .next()
                .map(|l| l.1)
                .unwrap_or_default();
            let ys = range(
                total
                    .iter()
                    .chain(named.iter().flat_map(|l| l.1.iter()))
                    .map(|p| p.1)
                    .chain([0.0]),
            );
            let mut c = panel(&body, "", tr.window.0..tr.window.1, ys, "t, s", "m")?;
            c.draw_series(LineSeries::new(total.iter().copied(), BLACK.stroke_width(4)))
                .map_err(plot_err)?
                .label("formation error e(t)")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 30, y)], BLACK.stroke_width(4)));
            named.truncate(12);
            lines(&mut c, &named, true)
        }
        Kind::Speed => {
            heading(&top, "Speed, pitch and heading per UAV", &tr.what(point, rollout))?;
            let panels = body.split_evenly((3, 1));
            series(&panels[0], &tr, Col::Speed, "", "speed, m/s", true)?;
            series(&panels[1], &tr, Col::Pitch, "", "pitch, deg", false)?;
            series(&panels[2], &tr, Col::Heading, "", "heading, deg", false)
        }
        Kind::Separations => {
            heading(&top, "Neighbour separations", &tr.what(point, rollout))?;
            let edges = tr.config.formation.edges.clone().unwrap_or_default();
            let mut pairs: Vec<(u32, u32)> = edges
                .iter()
                .map(|e| (e.from.min(e.to) as u32, e.from.max(e.to) as u32))
                .collect();
            pairs.sort();
            pairs.dedup();
            let d: Vec<(String, Vec<[f64; 4]>)> = pairs
                .iter()
                .filter_map(|&(i, j)| Some((format!("U{i}–U{j}"), tr.distance(i, j)?)))
                .collect();
            let pick = |k: usize| -> Vec<(String, Vec<(f64, f64)>)> {
                d.iter()
                    .map(|(n, v)| (n.clone(), v.iter().map(|p| (p[0], p[k])).collect()))
                    .collect()
            };
            let (upper, lower) = body.split_vertically(body.dim_in_pixel().1 * 55 / 100);
            let a = &tr.config.iapf;
            let xs = tr.window.0..tr.window.1;
            let all = pick(1);
            let ys = range(
                all.iter()
                    .flat_map(|l| l.1.iter().map(|p| p.1))
                    .chain([0.0, a.r2_m * 1.05]),
            );
            let mut c = panel(&upper, "", xs.clone(), ys, "t, s", "distance, m")?;
            for (v, name) in [(a.d_min_m, "d_min"), (a.r1_m, "r1"), (a.r2_m, "r2")] {
                c.draw_series(DashedLineSeries::new(
                    [(xs.start, v), (xs.end, v)],
                    8,
                    6,
                    RGBColor(110, 110, 110).stroke_width(2),
                ))
                .map_err(plot_err)?;
                c.draw_series([Text::new(
                    format!("{name} = {} m", style::tick(v)),
                    (xs.start + (xs.end - xs.start) * 0.55, v),
                    style::font(style::LEGEND).pos(Pos::new(HPos::Left, VPos::Bottom)),
                )])
                .map_err(plot_err)?;
            }
            lines(&mut c, &all, true)?;
            let (l, r) = lower.split_horizontally(lower.dim_in_pixel().0 / 2);
            let planar = pick(2);
            let ys = range(planar.iter().flat_map(|l| l.1.iter().map(|p| p.1)).chain([0.0]));
            let mut c = panel(&l, "", xs.clone(), ys, "t, s", "planar, m")?;
            lines(&mut c, &planar, false)?;
            let alt = pick(3);
            let ys = range(alt.iter().flat_map(|l| l.1.iter().map(|p| p.1)).chain([0.0]));
            let mut c = panel(&r, "", xs, ys, "t, s", "altitudinal, m")?;
            lines(&mut c, &alt, false)
        }
        _ => unreachable!("sweep and point kinds return above"),
    }
}

/// Mean control effort per UAV over the point's rollouts, with the 95% interval of each mean.
fn effort(reader: &DatasetReader, point: u32, root: &Area) -> Result<()> {
    // uav → (Σ e, Σ e², n) over the finite rollouts.
    let mut sum: BTreeMap<u32, (f64, f64, u64)> = BTreeMap::new();
    for p in reader.parts("uavs")? {
        reader.read(&p, |batch| {
            let (pt, u, e) = (
                u32s(batch, "point", &p)?,
                u32s(batch, "uav", &p)?,
                f64s(batch, "control_effort", &p)?,
            );
            for i in 0..batch.num_rows() {
                if pt.value(i) == point && arrow_array::Array::is_valid(e, i) && e.value(i).is_finite() {
                    let s = sum.entry(u.value(i)).or_default();
                    s.0 += e.value(i);
                    s.1 += e.value(i) * e.value(i);
                    s.2 += 1;
                }
            }
            Ok(())
        })?;
    }
    if sum.is_empty() {
        return Err(err(reader, format!("has no finite UAV rows of point {point}")));
    }
    // (uav, mean, half-width of its 95% normal interval).
    let bars: Vec<(u32, f64, f64)> = sum
        .iter()
        .map(|(u, (s, s2, n))| {
            let n = *n as f64;
            let m = s / n;
            let var = if n > 1.0 {
                ((s2 - n * m * m) / (n - 1.0)).max(0.0)
            } else {
                0.0
            };
            (*u, m, crate::statistics::Z95 * (var / n).sqrt())
        })
        .collect();
    let top = bars.iter().map(|b| b.1 + b.2).fold(0.0, f64::max) * 1.12 + 1e-9;
    let n = sum.values().map(|v| v.2).max().unwrap_or(0);
    let (head, body) = root.split_vertically(88);
    heading(
        &head,
        "Mean control effort per UAV",
        &format!("point {point}, {n} finite rollouts; bars: 95% interval of the mean"),
    )?;
    let k = bars.len() as f64;
    let mut c = ChartBuilder::on(&body)
        .margin(12)
        .x_label_area_size(70)
        .y_label_area_size(110)
        .build_cartesian_2d(0.0..k, 0.0..top)
        .map_err(plot_err)?;
    let names: Vec<String> = bars.iter().map(|b| format!("U{}", b.0)).collect();
    c.configure_mesh()
        .disable_x_mesh()
        .x_desc("UAV")
        .y_desc("∫‖a‖ dt, m/s")
        .x_labels(bars.len() * 2 + 1)
        .light_line_style(WHITE)
        .x_label_formatter(&|v| {
            let i = v.floor() as usize;
            if (v - i as f64 - 0.5).abs() < 1e-6 && i < names.len() {
                names[i].clone()
            } else {
                String::new()
            }
        })
        .y_label_formatter(&|v| style::tick(*v))
        .label_style(style::font(style::TICKS))
        .axis_desc_style(style::font(style::AXIS_TITLE))
        .draw()
        .map_err(plot_err)?;
    for (i, (_, m, h)) in bars.iter().enumerate() {
        let x = i as f64;
        c.draw_series([Rectangle::new(
            [(x + 0.2, 0.0), (x + 0.8, *m)],
            style::series(0).mix(0.75).filled(),
        )])
        .map_err(plot_err)?;
        c.draw_series([ErrorBar::new_vertical(
            x + 0.5,
            (m - h).max(0.0),
            *m,
            m + h,
            BLACK.stroke_width(2),
            16,
        )])
        .map_err(plot_err)?;
    }
    Ok(())
}

/// An exceedance curve on a log probability axis: the estimate as a line, its band shaded.
fn exceedance(c: &crate::analysis::exceedance::Curve, root: &Area) -> Result<()> {
    let xs = range(c.points.iter().map(|p| p.x));
    // The axis runs from a decade under the smallest positive value to 1.
    let smallest = c
        .points
        .iter()
        .flat_map(|p| [p.p, p.lo])
        .filter(|v| *v > 0.0)
        .fold(1.0f64, f64::min);
    let floor = 10f64.powf((smallest.log10() - 0.3).floor());
    let clamp = |v: f64| if v.is_nan() { 1.0 } else { v.clamp(floor, 1.0) };
    let sub = format!(
        "point {}: {} rows{}{}; band: {}",
        c.point,
        c.rows,
        c.weighted
            .as_ref()
            .map_or(String::new(), |m| format!(" weighted ({m})")),
        if c.nonfinite > 0 {
            format!(", {} non-finite counted at every x", c.nonfinite)
        } else {
            String::new()
        },
        c.band()
    );
    let (head, body) = root.split_vertically(88);
    heading(&head, &c.label(), &sub)?;
    let (what, unit) = style::column(&c.column);
    let xl = if what.is_empty() {
        c.column.clone()
    } else {
        style::titled(what, unit)
    };
    let mut chart = ChartBuilder::on(&body)
        .margin(12)
        .x_label_area_size(70)
        .y_label_area_size(120)
        .build_cartesian_2d(xs, (floor..1.0f64).log_scale())
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc(xl)
        .y_desc(format!("{} (log scale)", c.label()))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .x_label_formatter(&|v| style::tick(*v))
        .light_line_style(WHITE)
        .label_style(style::font(style::TICKS))
        .axis_desc_style(style::font(style::AXIS_TITLE))
        .draw()
        .map_err(plot_err)?;
    let blue = style::series(0);
    let band: Vec<(f64, f64)> = c
        .points
        .iter()
        .map(|p| (p.x, clamp(p.hi)))
        .chain(c.points.iter().rev().map(|p| (p.x, clamp(p.lo))))
        .collect();
    chart
        .draw_series([Polygon::new(band, blue.mix(0.22).filled())])
        .map_err(plot_err)?
        .label(c.band())
        .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 30, y + 6)], blue.mix(0.22).filled()));
    chart
        .draw_series(LineSeries::new(
            c.points.iter().filter(|p| p.p > 0.0).map(|p| (p.x, clamp(p.p))),
            blue.stroke_width(3),
        ))
        .map_err(plot_err)?
        .label("estimate")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 30, y)], blue.stroke_width(3)));
    chart
        .configure_series_labels()
        .label_font(style::font(style::LEGEND))
        .position(if c.above {
            SeriesLabelPosition::UpperRight
        } else {
            SeriesLabelPosition::UpperLeft
        })
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(150, 150, 150))
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equal_aspect_gives_both_axes_the_same_metres_per_pixel() {
        let (x, y) = equal_aspect(0.0..10.0, 0.0..1.0, 500.0, 250.0);
        let (px, py) = ((x.end - x.start) / 500.0, (y.end - y.start) / 250.0);
        assert!((px - py).abs() < 1e-12);
        assert!(x.start <= 0.0 && x.end >= 10.0 && y.start <= 0.0 && y.end >= 1.0);
    }
}
