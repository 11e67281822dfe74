//! Sweep charts: a metric over one swept key (`line`: points with 95% error bars) or two
//! (`heatmap`: viridis cells labelled with value and interval, a colour bar, the cells whose
//! interval overlaps the best cell's outlined). Swept keys not on an axis facet the chart: one
//! small panel per combination of their values, all on one scale.

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::style::{self, Scale};
use super::{Area, Axes, Kind, plot_err};
use crate::analysis::stats::{GroupStats, Key, Nonfinite, Stats};
use crate::data::reader::DatasetReader;
use crate::error::{Error, Result};

/// More panels than this are unreadable at one picture's size.
pub const MAX_PANELS: usize = 16;

/// One point of the sweep: its coordinates and the metric with its 95% interval.
#[derive(Clone, Debug)]
struct Cell {
    x: Key,
    y: Option<Key>,
    v: f64,
    lo: f64,
    hi: f64,
}

/// The cells of one combination of the facet keys' values.
#[derive(Debug)]
struct Panel {
    title: String,
    cells: Vec<Cell>,
}

fn flag(f: &'static str, m: impl Into<String>) -> Error {
    Error::Flag {
        flag: f,
        message: m.into(),
    }
}

/// A key's value as a tick label.
fn show(k: &Key) -> String {
    match k {
        Key::Num(x) => style::tick(*x),
        other => other.cell(),
    }
}

/// The values of a key in the order first met (groups come sorted by key).
fn distinct<'a>(keys: impl Iterator<Item = &'a Key>) -> Vec<Key> {
    let mut out: Vec<Key> = Vec::new();
    for k in keys {
        if !out.contains(k) {
            out.push(k.clone());
        }
    }
    out
}

/// The value scale of one chart: maps a value to the drawn coordinate (log10 for `log`) and back.
#[derive(Clone, Copy, Debug)]
struct ValueScale {
    log: bool,
    lo: f64,
    hi: f64,
}

impl ValueScale {
    /// The scale over these cells' values and intervals.
    fn of(scale: Scale, prob: bool, cells: &[&Cell], with_intervals: bool) -> Self {
        let scale = scale.resolve(prob);
        let vals: Vec<f64> = cells
            .iter()
            .flat_map(|c| {
                if with_intervals {
                    vec![c.v, c.lo, c.hi]
                } else {
                    vec![c.v]
                }
            })
            .filter(|v| v.is_finite())
            .collect();
        let max = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let min = vals.iter().copied().fold(f64::INFINITY, f64::min);
        if vals.is_empty() {
            return Self {
                log: false,
                lo: 0.0,
                hi: 1.0,
            };
        }
        match scale {
            Scale::Log => {
                let pos = vals
                    .iter()
                    .copied()
                    .filter(|v| *v > 0.0)
                    .fold(f64::INFINITY, f64::min);
                let (lo, hi) = if pos.is_finite() {
                    (
                        (pos.log10() - 0.1).floor(),
                        (max.log10() + 0.05).max(pos.log10() + 1.0),
                    )
                } else {
                    (-3.0, 0.0)
                };
                Self { log: true, lo, hi }
            }
            Scale::Zero => {
                let hi = if prob {
                    (max * 1.08).clamp(1e-3, 1.0)
                } else {
                    max * 1.08
                };
                Self {
                    log: false,
                    lo: 0.0f64.min(min),
                    hi: if hi > 0.0 { hi } else { 1.0 },
                }
            }
            _ => {
                let pad = ((max - min) * 0.08).max(if max == min { max.abs() * 0.1 + 1e-3 } else { 0.0 });
                let (mut lo, mut hi) = (min - pad, max + pad);
                if prob {
                    lo = lo.max(0.0);
                    hi = hi.min(1.0);
                }
                Self { log: false, lo, hi }
            }
        }
    }

    /// The drawn coordinate of `v` (the floor for 0 or less on a log scale).
    fn at(&self, v: f64) -> f64 {
        if self.log {
            if v > 0.0 { v.log10().max(self.lo) } else { self.lo }
        } else {
            v
        }
    }

    /// Where `v` sits in the scale, 0..1 (for colours).
    fn unit(&self, v: f64) -> f64 {
        if self.hi > self.lo {
            (self.at(v) - self.lo) / (self.hi - self.lo)
        } else {
            0.5
        }
    }

    /// A tick label at drawn coordinate `c`.
    fn tick(&self, c: f64) -> String {
        if self.log {
            let v = 10f64.powf(c);
            if (c - c.round()).abs() < 1e-9 {
                format!("1e{}", c.round())
            } else {
                style::short(v)
            }
        } else {
            style::tick(c)
        }
    }

    fn name(&self) -> &'static str {
        if self.log { " (log scale)" } else { "" }
    }
}

/// Which swept keys go where: x, y (heat map) and the facets.
struct Layout {
    by: Vec<String>,
    facets: Vec<String>,
}

fn layout(kind: Kind, reader: &DatasetReader, axes: &Axes) -> Result<Layout> {
    // Without --x (and --y), the swept keys decide: the first for a line, the first two for a
    // heat map.
    let keys: Vec<String> = reader.manifest().map_or(Vec::new(), |m| m.sweep_keys.clone());
    let listed = if keys.is_empty() {
        "this dataset has no swept key".to_string()
    } else {
        format!("its swept keys: {}", keys.join(", "))
    };
    let x = match &axes.x {
        Some(x) => x.clone(),
        None if !keys.is_empty() && (kind == Kind::Line || keys.len() >= 2) => keys[0].clone(),
        None => {
            return Err(flag(
                "--x",
                format!(
                    "name the swept key along x with --x KEY ({listed}){}",
                    if kind == Kind::Heatmap {
                        "; a heat map needs two swept keys"
                    } else {
                        ""
                    }
                ),
            ));
        }
    };
    let mut by = vec![x.clone()];
    if kind == Kind::Heatmap {
        let y = match &axes.y {
            Some(y) => y.clone(),
            None => match keys.iter().find(|k| **k != x) {
                Some(y) => y.clone(),
                None => {
                    return Err(flag(
                        "--y",
                        format!("a heat map needs --y KEY as well ({listed})"),
                    ));
                }
            },
        };
        if y == x {
            return Err(flag(
                "--y",
                format!("--y names {x}, the key along x already ({listed})"),
            ));
        }
        by.push(y);
    }
    // The other swept keys facet the chart, one panel per combination of their values.
    let facets: Vec<String> = keys.iter().filter(|k| !by.contains(k)).cloned().collect();
    Ok(Layout { by, facets })
}

/// Rows and columns of a grid of `n` panels.
fn grid(n: usize) -> (usize, usize) {
    let cols = (n.max(1) as f64).sqrt().ceil() as usize;
    (n.max(1).div_ceil(cols), cols)
}

/// The picture's size: 1000 × 700, grown so that each small panel keeps about 460 × 380 px.
pub(super) fn size(kind: Kind, reader: &DatasetReader, axes: &Axes) -> (u32, u32) {
    let Ok(l) = layout(kind, reader, axes) else {
        return super::SIZE;
    };
    let mut combos: Vec<Vec<String>> = Vec::new();
    for p in reader.manifest().map_or(&[][..], |m| m.points.as_slice()) {
        let c: Vec<String> = l
            .facets
            .iter()
            .map(|k| {
                p.values
                    .iter()
                    .find(|(n, _)| n == k)
                    .map_or(String::new(), |(_, v)| v.to_string())
            })
            .collect();
        if !combos.contains(&c) {
            combos.push(c);
        }
    }
    let n = combos.len().clamp(1, MAX_PANELS);
    let (rows, cols) = grid(n);
    let bar = if kind == Kind::Heatmap { 150 } else { 0 };
    (
        (cols as u32 * 460 + bar + 60).max(super::SIZE.0),
        (rows as u32 * 380 + 150).max(super::SIZE.1),
    )
}

/// Swept keys by their last dotted part where that is unambiguous among `keys` (iapf.b → b).
fn short_key<'a>(k: &'a str, keys: &[String]) -> &'a str {
    let last = k.rsplit('.').next().unwrap_or(k);
    if keys.iter().filter(|o| o.rsplit('.').next() == Some(last)).count() == 1 {
        last
    } else {
        k
    }
}

/// The heat map or line chart of a sweep dataset.
pub(super) fn chart(kind: Kind, reader: &DatasetReader, axes: &Axes, root: &Area) -> Result<()> {
    let Layout { by, facets } = layout(kind, reader, axes)?;
    let x = by[0].clone();
    let keys: Vec<String> = reader.manifest().map_or(Vec::new(), |m| m.sweep_keys.clone());
    let mut all = by.clone();
    all.extend(facets.iter().cloned());
    let stats = Stats::of(reader, &all, Nonfinite::Fail)?;
    let (label, unit, prob) = style::metric(&axes.metric);
    let unknown = || {
        flag(
            "--metric",
            format!(
                "{:?} is not a metric of this dataset: use p_collision, p_safety_violation, p_obstacle_hit or <metric>.<p1|p5|p50|p95> such as min_separation_m.p5",
                axes.metric
            ),
        )
    };
    let mut panels: Vec<Panel> = Vec::new();
    let mut rollouts: Vec<u64> = Vec::new();
    for g in &stats.groups {
        let (v, lo, hi) = g.metric(&axes.metric).ok_or_else(unknown)?;
        let title = facets
            .iter()
            .map(|k| {
                format!(
                    "{} = {}",
                    short_key(k, &keys),
                    g.group.get(k).map_or("–".into(), show)
                )
            })
            .collect::<Vec<_>>()
            .join(", ");
        let cell = Cell {
            x: key(g, &x),
            y: by.get(1).map(|y| key(g, y)),
            v,
            lo,
            hi,
        };
        rollouts.push(g.rollouts);
        match panels.iter_mut().find(|p| p.title == title) {
            Some(p) => p.cells.push(cell),
            None => panels.push(Panel {
                title,
                cells: vec![cell],
            }),
        }
    }
    if panels.len() > MAX_PANELS {
        return Err(flag(
            "--x",
            format!(
                "the swept keys not on an axis ({}) make {} panels, more than {MAX_PANELS} readable in one picture; \
                 put the keys with most values on the axes (--x, --y), or read the table of `fmc stats --by KEY ...`",
                facets.join(", "),
                panels.len()
            ),
        ));
    }
    let cells: Vec<&Cell> = panels.iter().flat_map(|p| p.cells.iter()).collect();
    let heat = kind == Kind::Heatmap;
    let scale = ValueScale::of(axes.scale, prob, &cells, !heat);
    // Caption: what is drawn, the interval, the rollouts behind each point.
    let (rmin, rmax) = (
        rollouts.iter().copied().min().unwrap_or(0),
        rollouts.iter().copied().max().unwrap_or(0),
    );
    let per = if rmin == rmax {
        format!("{rmin}")
    } else {
        format!("{rmin}–{rmax}")
    };
    let interval = if prob {
        "95% Wilson interval"
    } else {
        "95% interval of the quantile"
    };
    let caption = style::titled(&label, unit);
    let sub = format!(
        "{per} rollouts per point; {}{}",
        if heat {
            format!("each cell: value [{interval}]; outlined: interval overlaps the best cell's")
        } else {
            format!("bars: {interval}")
        },
        scale.name()
    );
    let facet_line = if facets.is_empty() {
        String::new()
    } else {
        format!("one panel per {}", facets.join(", "))
    };
    let w = root.dim_in_pixel().0 as i32;
    let (head, body) = root.split_vertically(if facets.is_empty() { 88 } else { 116 });
    let centre_top = Pos::new(HPos::Center, VPos::Top);
    head.draw(&Text::new(
        caption,
        (w / 2, 8),
        style::font(style::CAPTION).pos(centre_top),
    ))
    .map_err(plot_err)?;
    for (k, line) in [sub, facet_line].into_iter().enumerate() {
        head.draw(&Text::new(
            line,
            (w / 2, 50 + 30 * k as i32),
            style::font(style::SUB).pos(centre_top),
        ))
        .map_err(plot_err)?;
    }
    let (body, bar) = if heat {
        let w = body.dim_in_pixel().0;
        let (a, b) = body.split_horizontally(w - 150);
        (a, Some(b))
    } else {
        (body, None)
    };
    let n = panels.len();
    let small = n > 1;
    let xl = style::titled(&x, style::key_unit(&x));
    let yl = if heat {
        style::titled(&by[1], style::key_unit(&by[1]))
    } else {
        style::titled(&label, unit)
    };
    // Small multiples share their axis titles: once along the bottom and once up the left.
    let body = if small {
        let (bw, bh) = body.dim_in_pixel();
        let (left, rest) = body.split_horizontally(44);
        let (grid_area, bottom) = rest.split_vertically(bh - 44);
        left.draw(&Text::new(
            yl.clone(),
            (14, bh as i32 / 2),
            style::font(style::AXIS_TITLE)
                .transform(plotters::style::FontTransform::Rotate270)
                .pos(Pos::new(HPos::Center, VPos::Center)),
        ))
        .map_err(plot_err)?;
        bottom
            .draw(&Text::new(
                xl.clone(),
                ((bw as i32 - 44) / 2, 8),
                style::font(style::AXIS_TITLE).pos(centre_top),
            ))
            .map_err(plot_err)?;
        grid_area
    } else {
        body
    };
    let (rows, cols) = grid(n);
    let areas = body.split_evenly((rows, cols));
    let best = best_cell(&cells, &axes.metric);
    let (pxl, pyl) = if small {
        (String::new(), String::new())
    } else {
        (xl, yl)
    };
    // The longest value label (with "(best)") and interval label of the chart, in characters.
    let longest =
        |f: &dyn Fn(&Cell) -> String| cells.iter().map(|c| f(c).chars().count()).max().unwrap_or(1) as f64;
    let lens = (
        longest(&|c: &Cell| {
            let b = best.is_some_and(|b| std::ptr::eq(b, c));
            format!("{}{}", style::short(c.v), if b { " (best)" } else { "" })
        }),
        longest(&|c: &Cell| format!("[{}, {}]", style::short(c.lo), style::short(c.hi))),
    );
    for (p, area) in panels.iter().zip(areas.iter()) {
        if heat {
            heat_panel(area, p, &pxl, &pyl, &scale, best, n, lens)?;
        } else {
            line_panel(area, p, &pxl, &pyl, &scale, n)?;
        }
    }
    if let Some(bar) = bar {
        colour_bar(&bar, &scale)?;
    }
    Ok(())
}

fn key(g: &GroupStats, k: &str) -> Key {
    g.group.get(k).cloned().unwrap_or(Key::Str("–".into()))
}

/// The best cell: the lowest value of a rate, time or error, the highest of a separation.
fn best_cell<'a>(cells: &[&'a Cell], metric: &str) -> Option<&'a Cell> {
    let lower = style::lower_is_better(metric);
    cells.iter().copied().filter(|c| c.v.is_finite()).min_by(|a, b| {
        if lower {
            a.v.total_cmp(&b.v)
        } else {
            b.v.total_cmp(&a.v)
        }
    })
}

/// Whether `c`'s interval overlaps `best`'s (an unknown interval overlaps nothing).
fn overlaps(c: &Cell, best: &Cell) -> bool {
    c.lo <= best.hi && best.lo <= c.hi
}

/// Tick labels at the centres of categories 0..n.
fn category(labels: &[Key]) -> impl Fn(&f64) -> String + '_ {
    move |v: &f64| {
        let k = v.floor() as usize;
        if (v - k as f64 - 0.5).abs() < 1e-6 && k < labels.len() {
            show(&labels[k])
        } else {
            String::new()
        }
    }
}

fn heat_panel(
    area: &Area,
    p: &Panel,
    xl: &str,
    yl: &str,
    scale: &ValueScale,
    best: Option<&Cell>,
    panels: usize,
    lens: (f64, f64),
) -> Result<()> {
    let xv = distinct(p.cells.iter().map(|c| &c.x));
    let yv = distinct(p.cells.iter().filter_map(|c| c.y.as_ref()));
    let small = panels > 1;
    let mut b = ChartBuilder::on(area);
    b.margin(8)
        .x_label_area_size(if small { 40 } else { 72 })
        .y_label_area_size(if small { 64 } else { 110 });
    if !p.title.is_empty() {
        b.caption(
            &p.title,
            style::font(if small { style::SMALL } else { style::PANEL }),
        );
    }
    let mut c = b
        .build_cartesian_2d(0f64..xv.len() as f64, 0f64..yv.len() as f64)
        .map_err(plot_err)?;
    let (fx, fy) = (category(&xv), category(&yv));
    c.configure_mesh()
        .disable_mesh()
        .x_desc(xl)
        .y_desc(yl)
        .x_labels(xv.len() * 2 + 1)
        .y_labels(yv.len() * 2 + 1)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .label_style(style::font(if small { style::SMALL } else { style::TICKS }))
        .axis_desc_style(style::font(if small { style::SMALL } else { style::AXIS_TITLE }))
        .draw()
        .map_err(plot_err)?;
    // Label sizes from the cell's size in pixels.
    let (pw, ph) = c.plotting_area().dim_in_pixel();
    let (cw, ch) = (pw as f64 / xv.len() as f64, ph as f64 / yv.len() as f64);
    // One size for the values and one for the intervals, the same in every panel: the longest
    // label fits 90% of a cell (a DejaVu glyph is about 0.6 em; plotters writes size / 1.24 px).
    let (value_len, interval_len) = lens;
    let big = (1.8 * cw / value_len).min(ch / 3.2).clamp(0.0, 30.0) as u32;
    let sub = (1.8 * cw / interval_len)
        .min(ch / 4.5)
        .min(f64::from(big) * 0.8)
        .clamp(0.0, 22.0) as u32;
    for cell in &p.cells {
        let i = xv.iter().position(|v| *v == cell.x).expect("listed") as f64;
        let j = yv
            .iter()
            .position(|v| Some(v) == cell.y.as_ref())
            .expect("listed") as f64;
        let t = scale.unit(cell.v);
        c.draw_series([Rectangle::new(
            [(i, j), (i + 1.0, j + 1.0)],
            style::viridis(t).filled(),
        )])
        .map_err(plot_err)?;
        let ink = style::ink_on(t);
        let is_best = best.is_some_and(|b| std::ptr::eq(b, cell));
        if best.is_some_and(|b| overlaps(cell, b)) {
            let inset = 0.04;
            c.draw_series([Rectangle::new(
                [
                    (i + inset, j + inset * cw / ch),
                    (i + 1.0 - inset, j + 1.0 - inset * cw / ch),
                ],
                ink.stroke_width(if is_best { 5 } else { 3 }),
            )])
            .map_err(plot_err)?;
        }
        let centre = Pos::new(HPos::Center, VPos::Center);
        if big >= 12 {
            let value = format!("{}{}", style::short(cell.v), if is_best { " (best)" } else { "" });
            let dy = if sub >= 12 { 0.62 } else { 0.5 };
            c.draw_series([Text::new(
                value,
                (i + 0.5, j + dy),
                style::font(big).color(&ink).pos(centre),
            )])
            .map_err(plot_err)?;
        }
        if sub >= 12 && cell.lo.is_finite() && cell.hi.is_finite() {
            c.draw_series([Text::new(
                format!("[{}, {}]", style::short(cell.lo), style::short(cell.hi)),
                (i + 0.5, j + 0.32),
                style::font(sub).color(&ink).pos(centre),
            )])
            .map_err(plot_err)?;
        }
    }
    Ok(())
}

fn line_panel(area: &Area, p: &Panel, xl: &str, yl: &str, scale: &ValueScale, panels: usize) -> Result<()> {
    let small = panels > 1;
    // A numeric key on a numeric axis (logarithmic when its positive values span more than a
    // factor of 50, as gains often do); anything else as evenly spaced categories.
    let numeric: Option<Vec<f64>> = p.cells.iter().map(|c| c.x.as_f64()).collect();
    let log_x = numeric.as_ref().is_some_and(|v| {
        let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(*x), b.max(*x))
        });
        lo > 0.0 && hi / lo > 50.0
    });
    let cats = distinct(p.cells.iter().map(|c| &c.x));
    let xs: Vec<f64> = match &numeric {
        Some(v) if log_x => v.iter().map(|x| x.log10()).collect(),
        Some(v) => v.clone(),
        None => p
            .cells
            .iter()
            .map(|c| cats.iter().position(|k| *k == c.x).expect("listed") as f64 + 0.5)
            .collect(),
    };
    let xr = if numeric.is_some() {
        let (lo, hi) = xs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(*x), b.max(*x))
        });
        let pad = ((hi - lo) * 0.06).max(if hi == lo { hi.abs() * 0.1 + 0.5 } else { 0.0 });
        (lo - pad)..(hi + pad)
    } else {
        0.0..cats.len() as f64
    };
    let mut b = ChartBuilder::on(area);
    b.margin(10)
        .x_label_area_size(if small { 40 } else { 72 })
        .y_label_area_size(if small { 70 } else { 120 });
    if !p.title.is_empty() {
        b.caption(
            &p.title,
            style::font(if small { style::SMALL } else { style::PANEL }),
        );
    }
    let mut c = b.build_cartesian_2d(xr, scale.lo..scale.hi).map_err(plot_err)?;
    let fy = |v: &f64| scale.tick(*v);
    let fc = category(&cats);
    let fx = |v: &f64| match &numeric {
        Some(_) if log_x => style::tick(10f64.powf(*v)),
        Some(_) => style::tick(*v),
        None => fc(v),
    };
    let xl = if log_x && !xl.is_empty() {
        format!("{xl} (log scale)")
    } else {
        xl.to_string()
    };
    let mut mesh = c.configure_mesh();
    mesh.x_desc(xl)
        .y_desc(yl)
        .y_label_formatter(&fy)
        .x_label_formatter(&fx)
        .y_labels(if small { 5 } else { 10 })
        .light_line_style(WHITE)
        .label_style(style::font(if small { style::SMALL } else { style::TICKS }))
        .axis_desc_style(style::font(if small { style::SMALL } else { style::AXIS_TITLE }));
    match &numeric {
        None => {
            mesh.x_labels(cats.len() * 2 + 1);
        }
        Some(_) if small => {
            mesh.x_labels(5);
        }
        Some(_) => {}
    }
    mesh.draw().map_err(plot_err)?;
    let blue = style::series(0);
    let mut pts: Vec<(f64, &Cell)> = xs.iter().copied().zip(p.cells.iter()).collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    c.draw_series(LineSeries::new(
        pts.iter().map(|(x, q)| (*x, scale.at(q.v))),
        blue.stroke_width(style::LINE),
    ))
    .map_err(plot_err)?;
    for (x, q) in &pts {
        if q.lo.is_finite() && q.hi.is_finite() {
            c.draw_series([ErrorBar::new_vertical(
                *x,
                scale.at(q.lo),
                scale.at(q.v),
                scale.at(q.hi),
                blue.stroke_width(2),
                12,
            )])
            .map_err(plot_err)?;
        }
        c.draw_series([Circle::new((*x, scale.at(q.v)), 5, blue.filled())])
            .map_err(plot_err)?;
    }
    Ok(())
}

/// The colour bar beside a heat map: the scale's colours with its ticks and the metric's name.
fn colour_bar(area: &Area, scale: &ValueScale) -> Result<()> {
    let mut c = ChartBuilder::on(area)
        .margin_top(26)
        .margin_bottom(70)
        .margin_right(8)
        .y_label_area_size(104)
        .build_cartesian_2d(0f64..1.0, scale.lo..scale.hi)
        .map_err(plot_err)?;
    let fy = |v: &f64| scale.tick(*v);
    c.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_label_formatter(&fy)
        .y_labels(6)
        .label_style(style::font(style::SMALL))
        .draw()
        .map_err(plot_err)?;
    let steps = 120;
    let h = (scale.hi - scale.lo) / f64::from(steps);
    c.draw_series((0..steps).map(|k| {
        let y0 = scale.lo + h * f64::from(k);
        let t = (f64::from(k) + 0.5) / f64::from(steps);
        Rectangle::new([(0.0, y0), (1.0, y0 + h * 1.02)], style::viridis(t).filled())
    }))
    .map_err(plot_err)?;
    let (w, hh) = area.dim_in_pixel();
    area.draw(&Text::new(
        if scale.log { "log scale" } else { "" },
        (w as i32 / 2, hh as i32 - 40),
        style::font(style::SMALL).pos(Pos::new(HPos::Center, VPos::Center)),
    ))
    .map_err(plot_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(v: f64, lo: f64, hi: f64) -> Cell {
        Cell {
            x: Key::Num(v),
            y: None,
            v,
            lo,
            hi,
        }
    }

    #[test]
    fn probabilities_start_at_zero_unless_asked_and_log_puts_zeros_at_the_floor() {
        let cs = [cell(0.17, 0.15, 0.2), cell(0.25, 0.22, 0.28)];
        let refs: Vec<&Cell> = cs.iter().collect();
        let z = ValueScale::of(Scale::Default, true, &refs, true);
        assert_eq!(z.lo, 0.0);
        assert!(z.hi >= 0.28 && z.hi <= 0.31, "{z:?}");
        let a = ValueScale::of(Scale::Auto, true, &refs, true);
        assert!(a.lo > 0.1 && a.lo < 0.15, "{a:?}");
        // A quantile's default is its range.
        assert!(ValueScale::of(Scale::Default, false, &refs, true).lo > 0.1);
        let l = ValueScale::of(
            Scale::Log,
            true,
            &[&cell(0.0, 0.0, 0.01), &cell(0.2, 0.1, 0.3)],
            true,
        );
        assert!(l.log && l.lo <= -2.0 && l.hi >= -0.6, "{l:?}");
        assert_eq!(l.at(0.0), l.lo);
        assert_eq!(l.tick(-2.0), "1e-2");
    }

    #[test]
    fn the_best_cell_is_the_safest_and_overlap_is_of_intervals() {
        let cs = [
            cell(0.1, 0.05, 0.16),
            cell(0.2, 0.15, 0.25),
            cell(0.3, 0.26, 0.34),
        ];
        let refs: Vec<&Cell> = cs.iter().collect();
        let b = best_cell(&refs, "p_collision").unwrap();
        assert_eq!(b.v, 0.1);
        assert!(overlaps(&cs[1], b));
        assert!(!overlaps(&cs[2], b));
        // A larger separation is safer.
        assert_eq!(best_cell(&refs, "min_separation_m.p5").unwrap().v, 0.3);
        // An unknown interval (NaN) overlaps nothing.
        assert!(!overlaps(&cell(0.1, f64::NAN, f64::NAN), b));
    }
}
