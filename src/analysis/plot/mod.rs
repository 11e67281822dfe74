//! `fmc plot`: the pictures of the paper from a dataset. Every chart is drawn with plotters into
//! SVG; PNG is that SVG rasterized by resvg with the bundled DejaVu Sans (no system fonts).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::analysis::stats::{GroupStats, Key, Nonfinite, Stats};
use crate::data::reader::{DatasetReader, f64s, u32s};
use crate::data::records::Trace;
use crate::error::{Error, Result};

/// The bundled font (Bitstream Vera license, `src/analysis/plot/DejaVuSans.LICENSE`).
const FONT: &[u8] = include_bytes!("DejaVuSans.ttf");
/// Picture size, pixels.
pub const SIZE: (u32, u32) = (1000, 700);

/// What to draw.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Top view (x, y) and altitude over time of one traced rollout (Figs. 12-13).
    Trajectories,
    /// Neighbour distances over time with d_min, r1, r2 (Fig. 10).
    Separations,
    /// Formation error over time.
    FormationError,
    /// Speed, pitch and heading over time (Figs. 9, 11).
    Speed,
    /// Mean control effort per UAV over all rollouts (bar chart).
    Effort,
    /// A metric over two swept keys (`--x`, `--y`), one cell per combination.
    Heatmap,
    /// A metric over one swept key (`--x`) with its 95% band.
    Line,
    /// P(column ≤ x) (or ≥ x, `above`) against x on a log axis, with a pointwise 95% band, at
    /// one point; weighted rows of `fmc estimate` by their weights.
    Exceedance,
}

/// Which keys and metric the sweep kinds draw.
#[derive(Clone, Debug, Default)]
pub struct Axes {
    /// Swept key (column of `rollouts/`) along x.
    pub x: Option<String>,
    /// Swept key along y (heat map).
    pub y: Option<String>,
    /// `p_collision`, `p_safety_violation`, `p_obstacle_hit`, or `<metric>.<p1|p5|p50|p95>`
    /// such as `min_separation_m.p5`.
    pub metric: String,
    /// The column of an exceedance curve (`min_separation_m` by default).
    pub column: Option<String>,
    /// An exceedance curve of P(column ≥ x) instead of P(column ≤ x).
    pub above: bool,
}

impl Kind {
    /// Every kind with its name on the command line.
    pub const ALL: [(Kind, &'static str); 5] = [
        (Kind::Trajectories, "trajectories"),
        (Kind::Separations, "separations"),
        (Kind::FormationError, "formation-error"),
        (Kind::Speed, "speed"),
        (Kind::Effort, "effort"),
    ];
}

fn err(path: &Path, m: impl Into<String>) -> Error {
    Error::Dataset {
        path: path.to_path_buf(),
        message: m.into(),
    }
}

fn plot_err(e: impl std::fmt::Display) -> Error {
    Error::Write {
        path: PathBuf::from("<plot>"),
        message: e.to_string(),
    }
}

/// One traced rollout by UAV: the rows of each UAV in time order, over the trace's columns.
#[derive(Debug)]
struct Tracks {
    trace: Trace,
    /// uav → its rows of `trace`, by time.
    by_uav: BTreeMap<u32, Vec<usize>>,
    /// The point's configuration (`fmc.config`).
    config: String,
}

/// Columns of [`Tracks::col`].
const T: usize = 0;
const X: usize = 1;
const Y: usize = 2;
const Z: usize = 3;
const SPEED: usize = 4;
const PITCH: usize = 5;
const HEADING: usize = 6;
const FORMATION_ERROR: usize = 7;

impl Tracks {
    fn read(reader: &DatasetReader, point: u32, rollout: u32) -> Result<Self> {
        let (trace, config) = reader.trace(point, rollout)?;
        let mut by_uav: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
        for (i, u) in trace.uav.iter().enumerate() {
            by_uav.entry(*u).or_default().push(i);
        }
        for rows in by_uav.values_mut() {
            rows.sort_by(|a, b| trace.t[*a].total_cmp(&trace.t[*b]));
        }
        Ok(Self {
            trace,
            by_uav,
            config,
        })
    }

    /// Column `k`: [`T`], [`X`], [`Y`], [`Z`], [`SPEED`], [`PITCH`], [`HEADING`],
    /// [`FORMATION_ERROR`].
    fn col(&self, k: usize) -> &[f64] {
        let t = &self.trace;
        match k {
            T => &t.t,
            X | Y | Z => &t.pos[k - X],
            SPEED => &t.speed,
            PITCH => &t.pitch_deg,
            HEADING => &t.heading_deg,
            _ => &t.formation_error_m,
        }
    }

    /// Every value of column `k`.
    fn values(&self, k: usize) -> impl Iterator<Item = f64> + '_ {
        self.col(k).iter().copied()
    }

    /// Per UAV, its (column `xk`, column `yk`) points in time order.
    fn lines(&self, xk: usize, yk: usize) -> impl Iterator<Item = (u32, Vec<(f64, f64)>)> + '_ {
        let (xs, ys) = (self.col(xk), self.col(yk));
        self.by_uav
            .iter()
            .map(move |(u, rows)| (*u, rows.iter().map(|&i| (xs[i], ys[i])).collect()))
    }

    /// Distance between UAVs `a` and `b` over time (their samples pair up by time order).
    fn distance(&self, a: u32, b: u32) -> Option<Vec<(f64, f64)>> {
        let (ra, rb) = (self.by_uav.get(&a)?, self.by_uav.get(&b)?);
        let p = &self.trace.pos;
        Some(
            ra.iter()
                .zip(rb)
                .map(|(&i, &j)| {
                    let d = (0..3).map(|k| (p[k][i] - p[k][j]).powi(2)).sum::<f64>().sqrt();
                    (self.trace.t[i], d)
                })
                .collect(),
        )
    }
}

fn range(v: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in v.filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(1e-6);
    (lo - pad)..(hi + pad)
}

fn color(k: usize) -> RGBColor {
    let (r, g, b) = Palette99::pick(k).to_rgba().rgb();
    RGBColor(r, g, b)
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

/// One line per UAV of columns (xcol, ycol) of the trace, with a legend.
fn uav_lines<'a, 'b: 'a>(
    c: &mut ChartContext<
        'a,
        SVGBackend<'b>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    tr: &Tracks,
    xcol: usize,
    ycol: usize,
) -> Result<()> {
    for (k, (u, line)) in tr.lines(xcol, ycol).enumerate() {
        let col = color(k);
        c.draw_series(LineSeries::new(line, &col))
            .map_err(plot_err)?
            .label(format!("U{u}"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], col));
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

/// Time series of one column for every UAV on one panel.
fn series(area: &Area, tr: &Tracks, col: usize, title: &str, y: &str) -> Result<()> {
    let xs = range(tr.values(T));
    let ys = range(tr.values(col));
    let mut c = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(xs, ys)
        .map_err(plot_err)?;
    c.configure_mesh()
        .x_desc("t, s")
        .y_desc(y)
        .draw()
        .map_err(plot_err)?;
    uav_lines(&mut c, tr, T, col)
}

fn sweep_chart(kind: Kind, reader: &DatasetReader, axes: &Axes, root: &Area) -> Result<()> {
    let flag = |f: &'static str, m: &str| Error::Flag {
        flag: f,
        message: m.to_string(),
    };
    // Without --x (and --y), the swept keys decide: one for a line, two for a heat map.
    let keys: Vec<String> = reader.manifest().map_or(Vec::new(), |m| m.sweep_keys.clone());
    let listed = if keys.is_empty() {
        "this dataset has no swept key".to_string()
    } else {
        format!("its swept keys: {}", keys.join(", "))
    };
    let wanted = if kind == Kind::Heatmap { 2 } else { 1 };
    let x = match &axes.x {
        Some(x) => x.clone(),
        None if keys.len() == wanted => keys[0].clone(),
        None => {
            return Err(flag(
                "--x",
                &format!("name the swept key along x with --x KEY ({listed})"),
            ));
        }
    };
    let mut by = vec![x.clone()];
    if kind == Kind::Heatmap {
        let others: Vec<&String> = keys.iter().filter(|k| **k != x).collect();
        let y = match &axes.y {
            Some(y) => y.clone(),
            None if others.len() == 1 => others[0].clone(),
            None => {
                return Err(flag(
                    "--y",
                    &format!("a heat map needs --y KEY as well ({listed})"),
                ));
            }
        };
        by.push(y);
    }
    // Swept keys not drawn: the values pool over them, and the title says so.
    let pooled: Vec<&String> = keys.iter().filter(|k| !by.contains(k)).collect();
    let pooled = if pooled.is_empty() {
        String::new()
    } else {
        format!(
            "; pooled over {}",
            pooled.iter().map(|k| k.as_str()).collect::<Vec<_>>().join(", ")
        )
    };
    let groups = Stats::of(reader, &by, Nonfinite::Fail)?.groups;
    let val = |g: &GroupStats| {
        g.metric(&axes.metric).ok_or_else(|| {
            flag("--metric", &format!("{:?} is not a metric of this dataset: use p_collision, p_safety_violation, p_obstacle_hit or <metric>.<p1|p5|p50|p95> such as min_separation_m.p5", axes.metric))
        })
    };
    if kind == Kind::Line {
        let mut pts = Vec::new();
        for g in &groups {
            let xv = g.group.get(&x).and_then(Key::as_f64).ok_or_else(|| {
                flag(
                    "--x",
                    "a line chart needs a numeric key; use a heat map for strings",
                )
            })?;
            pts.push((xv, val(g)?));
        }
        let xs = range(pts.iter().map(|p| p.0));
        let ys = range(pts.iter().flat_map(|p| [p.1.1, p.1.2]));
        let mut c = ChartBuilder::on(root)
            .caption(
                format!(
                    "{} (band: {}{pooled})",
                    axes.metric,
                    if axes.metric.starts_with("p_") {
                        "95% Wilson"
                    } else {
                        "p5..p95"
                    }
                ),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(xs, ys)
            .map_err(plot_err)?;
        c.configure_mesh()
            .x_desc(x.as_str())
            .y_desc(axes.metric.as_str())
            .draw()
            .map_err(plot_err)?;
        let band: Vec<(f64, f64)> = pts
            .iter()
            .map(|p| (p.0, p.1.2))
            .chain(pts.iter().rev().map(|p| (p.0, p.1.1)))
            .collect();
        c.draw_series([Polygon::new(band, BLUE.mix(0.2).filled())])
            .map_err(plot_err)?;
        c.draw_series(LineSeries::new(
            pts.iter().map(|p| (p.0, p.1.0)),
            BLUE.stroke_width(2),
        ))
        .map_err(plot_err)?;
        c.draw_series(pts.iter().map(|p| Circle::new((p.0, p.1.0), 4, BLUE.filled())))
            .map_err(plot_err)?;
        return Ok(());
    }
    let y = by[1].clone();
    let key = |g: &GroupStats, k: &str| g.group.get(k).cloned().expect("grouped by it");
    let mut xv: Vec<Key> = Vec::new();
    let mut yv: Vec<Key> = Vec::new();
    for g in &groups {
        for (list, k) in [(&mut xv, &x), (&mut yv, &y)] {
            let v = key(g, k);
            if !list.contains(&v) {
                list.push(v);
            }
        }
    }
    let cells: Vec<(usize, usize, f64)> = groups
        .iter()
        .map(|g| {
            let i = xv.iter().position(|v| *v == key(g, &x)).expect("listed");
            let j = yv.iter().position(|v| *v == key(g, &y)).expect("listed");
            val(g).map(|v| (i, j, v.0))
        })
        .collect::<Result<_>>()?;
    let (lo, hi) = cells
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), c| {
            (a.min(c.2), b.max(c.2))
        });
    let mut c = ChartBuilder::on(root)
        .caption(
            format!("{}: blue {lo:.3} … red {hi:.3}{pooled}", axes.metric),
            ("sans-serif", 18),
        )
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(80)
        .build_cartesian_2d(0f64..xv.len() as f64, 0f64..yv.len() as f64)
        .map_err(plot_err)?;
    let (xl, yl) = (xv.clone(), yv.clone());
    c.configure_mesh()
        .disable_mesh()
        .x_desc(x.as_str())
        .y_desc(y.as_str())
        .x_labels(xv.len() * 2 + 1)
        .y_labels(yv.len() * 2 + 1)
        .x_label_formatter(&|v| {
            let k = v.floor() as usize;
            if (v - k as f64 - 0.5).abs() < 1e-9 && k < xl.len() {
                xl[k].cell()
            } else {
                String::new()
            }
        })
        .y_label_formatter(&|v| {
            let k = v.floor() as usize;
            if (v - k as f64 - 0.5).abs() < 1e-9 && k < yl.len() {
                yl[k].cell()
            } else {
                String::new()
            }
        })
        .draw()
        .map_err(plot_err)?;
    for (i, j, v) in &cells {
        let t = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
        let col = RGBColor((40.0 + 215.0 * t) as u8, 60, (255.0 - 215.0 * t) as u8);
        let (x0, y0) = (*i as f64, *j as f64);
        c.draw_series([Rectangle::new([(x0, y0), (x0 + 1.0, y0 + 1.0)], col.filled())])
            .map_err(plot_err)?;
        c.draw_series([Text::new(
            format!("{v:.3}"),
            (x0 + 0.4, y0 + 0.5),
            ("sans-serif", 14).into_font().color(&WHITE),
        )])
        .map_err(plot_err)?;
    }
    Ok(())
}

/// An exceedance curve on a log probability axis: the estimate as a line, its band shaded.
fn exceedance_chart(c: &crate::analysis::exceedance::Curve, root: &Area) -> Result<()> {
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
    let caption = format!(
        "{} at point {}: {} rows{}{}; band: {}",
        c.label(),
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
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(xs, (floor..1.0f64).log_scale())
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc(c.column.as_str())
        .y_desc(format!("{} (log scale)", c.label()))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()
        .map_err(plot_err)?;
    let band: Vec<(f64, f64)> = c
        .points
        .iter()
        .map(|p| (p.x, clamp(p.hi)))
        .chain(c.points.iter().rev().map(|p| (p.x, clamp(p.lo))))
        .collect();
    chart
        .draw_series([Polygon::new(band, BLUE.mix(0.2).filled())])
        .map_err(plot_err)?
        .label(c.band())
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], BLUE.mix(0.2).filled()));
    chart
        .draw_series(LineSeries::new(
            c.points.iter().filter(|p| p.p > 0.0).map(|p| (p.x, clamp(p.p))),
            BLUE.stroke_width(2),
        ))
        .map_err(plot_err)?
        .label("estimate")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 15, y)], BLUE.stroke_width(2)));
    chart
        .configure_series_labels()
        .position(if c.above {
            SeriesLabelPosition::UpperRight
        } else {
            SeriesLabelPosition::UpperLeft
        })
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

fn draw(
    kind: Kind,
    reader: &DatasetReader,
    point: u32,
    rollout: u32,
    axes: &Axes,
    root: &Area,
) -> Result<()> {
    root.fill(&WHITE).map_err(plot_err)?;
    let dir = reader.dir.as_path();
    match kind {
        Kind::Heatmap | Kind::Line => sweep_chart(kind, reader, axes, root),
        Kind::Exceedance => {
            let column = axes.column.as_deref().unwrap_or("min_separation_m");
            let c = crate::analysis::exceedance::curve(reader, point, column, axes.above)?;
            exceedance_chart(&c, root)
        }
        Kind::Trajectories => {
            let tr = Tracks::read(reader, point, rollout)?;
            let (top, alt) = root.split_horizontally(SIZE.0 / 2);
            let xs = range(tr.values(X));
            let ys = range(tr.values(Y));
            let mut c = ChartBuilder::on(&top)
                .caption(
                    format!("top view, point {point} rollout {rollout}"),
                    ("sans-serif", 20),
                )
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(60)
                .build_cartesian_2d(xs, ys)
                .map_err(plot_err)?;
            c.configure_mesh()
                .x_desc("x, m")
                .y_desc("y, m")
                .draw()
                .map_err(plot_err)?;
            uav_lines(&mut c, &tr, X, Y)?;
            series(&alt, &tr, Z, "altitude", "z, m")
        }
        Kind::FormationError => {
            let tr = Tracks::read(reader, point, rollout)?;
            series(
                root,
                &tr,
                FORMATION_ERROR,
                &format!("formation error, point {point} rollout {rollout}"),
                "e, m",
            )
        }
        Kind::Speed => {
            let tr = Tracks::read(reader, point, rollout)?;
            let panels = root.split_evenly((3, 1));
            series(&panels[0], &tr, SPEED, "speed", "m/s")?;
            series(&panels[1], &tr, PITCH, "pitch", "deg")?;
            series(&panels[2], &tr, HEADING, "heading", "deg")
        }
        Kind::Separations => {
            let tr = Tracks::read(reader, point, rollout)?;
            let cfg =
                crate::model::config::parse(&tr.config, "fmc.config").map_err(|e| err(dir, e.to_string()))?;
            let edges = cfg.formation.edges.clone().unwrap_or_default();
            let mut pairs: Vec<(u32, u32)> = edges
                .iter()
                .map(|e| (e.from.min(e.to) as u32, e.from.max(e.to) as u32))
                .collect();
            pairs.sort();
            pairs.dedup();
            let lines: Vec<(String, Vec<(f64, f64)>)> = pairs
                .iter()
                .filter_map(|&(i, j)| Some((format!("U{i}–U{j}"), tr.distance(i, j)?)))
                .collect();
            let a = &cfg.iapf;
            let xs = range(lines.iter().flat_map(|l| l.1.iter().map(|p| p.0)));
            let ys = range(
                lines
                    .iter()
                    .flat_map(|l| l.1.iter().map(|p| p.1))
                    .chain([0.0, a.r2_m + 1.0]),
            );
            let mut c = ChartBuilder::on(root)
                .caption(
                    format!("neighbour distances, point {point} rollout {rollout}"),
                    ("sans-serif", 20),
                )
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(60)
                .build_cartesian_2d(xs.clone(), ys)
                .map_err(plot_err)?;
            c.configure_mesh()
                .x_desc("t, s")
                .y_desc("distance, m")
                .draw()
                .map_err(plot_err)?;
            for (k, (name, l)) in lines.iter().enumerate() {
                let col = color(k);
                c.draw_series(LineSeries::new(l.iter().copied(), &col))
                    .map_err(plot_err)?
                    .label(name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], col));
            }
            for (v, name) in [(a.d_min_m, "d_min"), (a.r1_m, "r1"), (a.r2_m, "r2")] {
                c.draw_series(LineSeries::new(
                    [(xs.start, v), (xs.end, v)],
                    BLACK.stroke_width(1),
                ))
                .map_err(plot_err)?;
                c.draw_series([Text::new(name.to_string(), (xs.start, v), ("sans-serif", 14))])
                    .map_err(plot_err)?;
            }
            c.configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(plot_err)?;
            Ok(())
        }
        Kind::Effort => {
            let mut sum: BTreeMap<u32, (f64, u64)> = BTreeMap::new();
            for p in reader.parts("uavs")? {
                reader.read(&p, |batch| {
                    let (pt, u, e) = (
                        u32s(batch, "point", &p)?,
                        u32s(batch, "uav", &p)?,
                        f64s(batch, "control_effort", &p)?,
                    );
                    for i in 0..batch.num_rows() {
                        if pt.value(i) == point {
                            let s = sum.entry(u.value(i)).or_default();
                            s.0 += e.value(i);
                            s.1 += 1;
                        }
                    }
                    Ok(())
                })?;
            }
            if sum.is_empty() {
                return Err(err(dir, format!("has no UAV rows of point {point}")));
            }
            let means: Vec<(u32, f64)> = sum.iter().map(|(u, (s, n))| (*u, s / *n as f64)).collect();
            let top = means.iter().map(|m| m.1).fold(0.0, f64::max) * 1.1 + 1e-9;
            let n = means.len() as u32;
            let mut c = ChartBuilder::on(root)
                .caption(
                    format!(
                        "mean control effort per UAV, point {point} ({} rollouts)",
                        sum.values().next().map_or(0, |v| v.1)
                    ),
                    ("sans-serif", 20),
                )
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(60)
                .build_cartesian_2d((1u32..n + 1).into_segmented(), 0.0..top)
                .map_err(plot_err)?;
            c.configure_mesh()
                .x_desc("UAV")
                .y_desc("∫‖a‖ dt, m/s")
                .draw()
                .map_err(plot_err)?;
            c.draw_series(means.iter().map(|(u, m)| {
                let x = SegmentValue::Exact(*u);
                let x1 = SegmentValue::Exact(*u + 1);
                Rectangle::new([(x, 0.0), (x1, *m)], BLUE.mix(0.6).filled())
            }))
            .map_err(plot_err)?;
            Ok(())
        }
    }
}

/// Draws `kind` for (point, rollout) of the dataset `dir` into `out` (.svg or .png).
pub fn plot(dir: &Path, kind: Kind, point: u32, rollout: u32, axes: &Axes, out: &Path) -> Result<()> {
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if !matches!(ext.as_deref(), Some("svg" | "png")) {
        return Err(Error::Flag {
            flag: "--out",
            message: format!("{}: name a .svg or .png file", out.display()),
        });
    }
    let svg = render_svg(kind, &DatasetReader::open(dir)?, point, rollout, axes)?;
    let bytes = if ext.as_deref() == Some("png") {
        svg_to_png(&svg)?
    } else {
        svg.into_bytes()
    };
    crate::data::dataset::write_atomic(out, |f| {
        use std::io::Write as _;
        f.write_all(&bytes).map_err(|e| Error::Write {
            path: out.to_path_buf(),
            message: e.to_string(),
        })
    })
}

/// The chart of an opened dataset as SVG text.
pub fn render_svg(
    kind: Kind,
    reader: &DatasetReader,
    point: u32,
    rollout: u32,
    axes: &Axes,
) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        draw(kind, reader, point, rollout, axes, &root)?;
        root.present().map_err(plot_err)?;
    }
    Ok(svg)
}

/// SVG rasterized to PNG with the bundled font.
pub fn svg_to_png(svg: &str) -> Result<Vec<u8>> {
    let mut opt = resvg::usvg::Options::default();
    opt.fontdb_mut().load_font_data(FONT.to_vec());
    opt.fontdb_mut().set_sans_serif_family("DejaVu Sans");
    opt.font_family = "DejaVu Sans".into();
    let tree = resvg::usvg::Tree::from_str(svg, &opt).map_err(plot_err)?;
    let mut pix = resvg::tiny_skia::Pixmap::new(SIZE.0, SIZE.1)
        .ok_or_else(|| plot_err("cannot allocate the picture"))?;
    resvg::render(&tree, resvg::tiny_skia::Transform::default(), &mut pix.as_mut());
    pix.encode_png().map_err(plot_err)
}
