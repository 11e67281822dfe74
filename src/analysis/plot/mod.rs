//! `fmc plot`: the pictures of the paper from a dataset. Every chart is drawn with plotters into
//! SVG; PNG is that SVG rasterized by resvg with the bundled DejaVu Sans (no system fonts). How
//! they look (fonts, colour maps, units, scales) is [`style`]; the sweep charts are `sweep`; the
//! pictures of one traced flight, the effort bars and exceedance curves are `flight`.

mod flight;
pub mod style;
mod sweep;

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::data::reader::DatasetReader;
use crate::error::{Error, Result};

pub use style::Scale;

/// The bundled font (Bitstream Vera license, `src/analysis/plot/DejaVuSans.LICENSE`).
const FONT: &[u8] = include_bytes!("DejaVuSans.ttf");
/// Picture size of most kinds, pixels.
pub const SIZE: (u32, u32) = (1000, 700);

/// What to draw.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// One traced rollout seen from above: in the formation frame relative to its reference point
    /// (the geometry), in the ground frame, and its altitude over time (Figs. 12-13).
    Trajectories,
    /// Neighbour distances over time with d_min, r1, r2, and their planar and altitudinal parts
    /// (Fig. 10).
    Separations,
    /// Formation error over time, with each UAV's reference-point deviation.
    FormationError,
    /// Speed, pitch and heading over time per UAV (Figs. 9, 11).
    Speed,
    /// Mean control effort per UAV over all rollouts (bars with 95% intervals).
    Effort,
    /// A metric over two swept keys, one cell per combination.
    Heatmap,
    /// A metric over one swept key with 95% error bars.
    Line,
    /// P(column ≤ x) (or ≥ x, `above`) against x on a log axis, with a pointwise 95% band, at
    /// one point; weighted rows of `fmc estimate` by their weights.
    Exceedance,
}

/// The time window of the time-series kinds (`--window`).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Window {
    /// The kind's own: the first 5 s for separations, formation error and speed (where the
    /// paper's Figs. 9-10 show the avoidance), the whole flight for trajectories.
    #[default]
    Default,
    /// The whole traced flight.
    All,
    /// From .0 to .1 seconds.
    Range(f64, f64),
}

impl Window {
    /// Parses `A:B` (seconds) or `all`.
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        if s == "all" {
            return Ok(Window::All);
        }
        let bad = || format!("{s:?}: give the window as START:END in seconds, such as 0:5, or all");
        let (a, b) = s.split_once(':').ok_or_else(bad)?;
        let (a, b): (f64, f64) = (
            a.trim().parse().map_err(|_| bad())?,
            b.trim().parse().map_err(|_| bad())?,
        );
        if !(a.is_finite() && b.is_finite() && a >= 0.0 && b > a) {
            return Err(format!("{s:?}: the window needs 0 ≤ START < END"));
        }
        Ok(Window::Range(a, b))
    }

    /// The window `kind` draws, None for the whole flight.
    pub fn of(self, kind: Kind) -> Option<(f64, f64)> {
        match self {
            Window::Range(a, b) => Some((a, b)),
            Window::All => None,
            Window::Default => match kind {
                Kind::Separations | Kind::FormationError | Kind::Speed => Some((0.0, 5.0)),
                _ => None,
            },
        }
    }
}

/// Which keys, metric, window and scale the kinds draw.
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
    /// The time window of the time-series kinds.
    pub window: Window,
    /// The value scale of the sweep kinds.
    pub scale: Scale,
}

impl Kind {
    /// The kinds of one traced flight and the effort bars, with their names on the command line.
    pub const ALL: [(Kind, &'static str); 5] = [
        (Kind::Trajectories, "trajectories"),
        (Kind::Separations, "separations"),
        (Kind::FormationError, "formation-error"),
        (Kind::Speed, "speed"),
        (Kind::Effort, "effort"),
    ];

    /// The picture's size, pixels.
    pub fn size(self) -> (u32, u32) {
        match self {
            Kind::Trajectories => (1000, 860),
            Kind::Speed | Kind::Separations => (1000, 900),
            _ => SIZE,
        }
    }
}

fn plot_err(e: impl std::fmt::Display) -> Error {
    Error::Write {
        path: PathBuf::from("<plot>"),
        message: e.to_string(),
    }
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

fn draw(
    kind: Kind,
    reader: &DatasetReader,
    point: u32,
    rollout: u32,
    axes: &Axes,
    root: &Area,
) -> Result<()> {
    root.fill(&WHITE).map_err(plot_err)?;
    match kind {
        Kind::Heatmap | Kind::Line => sweep::chart(kind, reader, axes, root),
        _ => flight::chart(kind, reader, point, rollout, axes, root),
    }
}

/// Draws `kind` for (point, rollout) of the dataset `dir` into `out` (.svg or .png).
pub fn plot(dir: &Path, kind: Kind, point: u32, rollout: u32, axes: &Axes, out: &Path) -> Result<()> {
    plot_width(dir, kind, point, rollout, axes, out, None)
}

/// [`plot`] with a PNG `width` in pixels (`--width`; the SVG keeps its own size).
pub fn plot_width(
    dir: &Path,
    kind: Kind,
    point: u32,
    rollout: u32,
    axes: &Axes,
    out: &Path,
    width: Option<u32>,
) -> Result<()> {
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
        svg_to_png_width(&svg, width)?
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
        let size = match kind {
            Kind::Heatmap | Kind::Line => sweep::size(kind, reader, axes),
            _ => kind.size(),
        };
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        draw(kind, reader, point, rollout, axes, &root)?;
        root.present().map_err(plot_err)?;
    }
    Ok(svg)
}

/// SVG rasterized to PNG with the bundled font: at the SVG's own size, or scaled to `width`
/// pixels (the height in proportion).
pub fn svg_to_png(svg: &str) -> Result<Vec<u8>> {
    svg_to_png_width(svg, None)
}

/// [`svg_to_png`] at `width` pixels when given.
pub fn svg_to_png_width(svg: &str, width: Option<u32>) -> Result<Vec<u8>> {
    let mut opt = resvg::usvg::Options::default();
    opt.fontdb_mut().load_font_data(FONT.to_vec());
    opt.fontdb_mut().set_sans_serif_family("DejaVu Sans");
    opt.font_family = "DejaVu Sans".into();
    let tree = resvg::usvg::Tree::from_str(svg, &opt).map_err(plot_err)?;
    let size = tree.size().to_int_size();
    let scale = width.map_or(1.0, |w| w as f32 / size.width() as f32);
    let (w, h) = (
        (size.width() as f32 * scale).round() as u32,
        (size.height() as f32 * scale).round() as u32,
    );
    let mut pix = resvg::tiny_skia::Pixmap::new(w.max(1), h.max(1))
        .ok_or_else(|| plot_err("cannot allocate the picture"))?;
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::from_scale(scale, scale),
        &mut pix.as_mut(),
    );
    pix.encode_png().map_err(plot_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_parse_and_default_by_kind() {
        assert_eq!(Window::parse("0:5"), Ok(Window::Range(0.0, 5.0)));
        assert_eq!(Window::parse("all"), Ok(Window::All));
        for bad in ["5", "5:1", "a:b", "-1:2", "0:inf"] {
            assert!(Window::parse(bad).is_err(), "{bad} accepted");
        }
        assert_eq!(Window::Default.of(Kind::Separations), Some((0.0, 5.0)));
        assert_eq!(Window::Default.of(Kind::Trajectories), None);
        assert_eq!(Window::All.of(Kind::Speed), None);
    }
}
