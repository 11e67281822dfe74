//! How every chart looks: font sizes readable at column width, the colour maps (viridis for
//! maps, a colour-blind-safe qualitative set for UAVs), the names and units of what is drawn, and
//! the value scale of rates (`--scale`). One place, so that every kind agrees.

use plotters::prelude::IntoFont;
use plotters::style::{RGBColor, TextStyle};

// Font sizes as plotters takes them (its SVG writes size / 1.24 px). Pictures are 1000 px wide;
// at that width the tick labels are 21 px, the size of 10 pt text in a 6.4-inch figure.
/// The picture's title.
pub const CAPTION: u32 = 36;
/// The line under the title (what, how many, which interval).
pub const SUB: u32 = 23;
/// A panel's own title.
pub const PANEL: u32 = 28;
/// Axis titles.
pub const AXIS_TITLE: u32 = 30;
/// Tick labels.
pub const TICKS: u32 = 26;
/// Legends and labels on the data.
pub const LEGEND: u32 = 23;
/// Tick labels and axis titles of small multiples.
pub const SMALL: u32 = 22;
/// Width of data lines, px.
pub const LINE: u32 = 2;

/// A sans-serif text style of `size` px.
pub fn font(size: u32) -> TextStyle<'static> {
    ("sans-serif", size).into_font().into()
}

/// Viridis (Smith & van der Walt, matplotlib) sampled at 0, 0.1, …, 1: perceptually uniform,
/// readable in grey and by the common colour-vision deficiencies.
const VIRIDIS: [(u8, u8, u8); 11] = [
    (0x44, 0x01, 0x54),
    (0x48, 0x24, 0x75),
    (0x41, 0x44, 0x87),
    (0x35, 0x5f, 0x8d),
    (0x2a, 0x78, 0x8e),
    (0x21, 0x91, 0x8c),
    (0x22, 0xa8, 0x84),
    (0x44, 0xbf, 0x70),
    (0x7a, 0xd1, 0x51),
    (0xbd, 0xdf, 0x26),
    (0xfd, 0xe7, 0x25),
];

/// Viridis at `t` ∈ [0, 1] (clamped), linear between its samples.
pub fn viridis(t: f64) -> RGBColor {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let x = t * (VIRIDIS.len() - 1) as f64;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let mix = |a: u8, b: u8| (f64::from(a) + f * (f64::from(b) - f64::from(a))).round() as u8;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Black or white, whichever reads on viridis at `t`.
pub fn ink_on(t: f64) -> RGBColor {
    if t > 0.62 {
        RGBColor(0, 0, 0)
    } else {
        RGBColor(255, 255, 255)
    }
}

/// Okabe & Ito's colour-blind-safe set without its yellow (unreadable on white): blue,
/// vermillion, bluish green, reddish purple, orange, sky blue, black.
const QUALITATIVE: [(u8, u8, u8); 7] = [
    (0x00, 0x72, 0xb2),
    (0xd5, 0x5e, 0x00),
    (0x00, 0x9e, 0x73),
    (0xcc, 0x79, 0xa7),
    (0xe6, 0x9f, 0x00),
    (0x56, 0xb4, 0xe9),
    (0x00, 0x00, 0x00),
];

/// The `k`-th series colour (UAVs, pairs); after seven the set repeats.
pub fn series(k: usize) -> RGBColor {
    let (r, g, b) = QUALITATIVE[k % QUALITATIVE.len()];
    RGBColor(r, g, b)
}

/// The value scale of a rate or metric axis (`fmc plot --scale`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Scale {
    /// From 0 for probabilities, the data's range otherwise.
    #[default]
    Default,
    /// The data's range (with its intervals).
    Auto,
    /// From 0.
    Zero,
    /// Logarithmic (zeros drawn at the axis' floor and said so).
    Log,
}

impl Scale {
    /// The scale used for a metric: `Default` resolved.
    pub fn resolve(self, probability: bool) -> Scale {
        match self {
            Scale::Default if probability => Scale::Zero,
            Scale::Default => Scale::Auto,
            s => s,
        }
    }
}

/// The documented meaning and unit of a `rollouts/` column (docs/dataset.md).
pub fn column(name: &str) -> (&'static str, &'static str) {
    match name {
        "min_separation_m" => ("minimum separation", "m"),
        "min_obstacle_clearance_m" => ("minimum obstacle clearance", "m"),
        "recovery_time_s" => ("recovery time", "s"),
        "formation_error_final_m" => ("final formation error", "m"),
        "formation_error_rms_m" => ("RMS formation error", "m"),
        "formation_error_max_m" => ("maximum formation error", "m"),
        "control_effort" => ("control effort", "m/s"),
        "collisions" => ("collisions", "events"),
        "safety_violations" => ("safety violations", "events"),
        "obstacle_hits" => ("obstacle hits", "events"),
        _ => ("", ""),
    }
}

/// Whether smaller values of a metric are safer (rates, times, errors) or larger (separations,
/// clearances).
pub fn lower_is_better(metric: &str) -> bool {
    !(metric.starts_with("min_separation_m") || metric.starts_with("min_obstacle_clearance_m"))
}

/// What a `--metric` name reads as on an axis: (label, unit, is a probability).
pub fn metric(name: &str) -> (String, &'static str, bool) {
    let rate = |s: &str| (s.to_string(), "", true);
    match name {
        "p_collision" => rate("P(collision after the start)"),
        "p_safety_violation" => rate("P(safety violation after the start)"),
        "p_obstacle_hit" => rate("P(obstacle hit after the start)"),
        "p_nonfinite" => rate("P(non-finite rollout)"),
        "p_collision_at_start" => rate("P(collision at the start)"),
        "p_safety_violation_at_start" => rate("P(safety violation at the start)"),
        "p_obstacle_hit_at_start" => rate("P(obstacle hit at the start)"),
        _ => match name.split_once('.') {
            Some((col, level)) => {
                let (what, unit) = column(col);
                let what = if what.is_empty() { col } else { what };
                let level = match level {
                    "p1" => "1st percentile",
                    "p5" => "5th percentile",
                    "p50" => "median",
                    "p95" => "95th percentile",
                    l => l,
                };
                (format!("{what}, {level}"), unit, false)
            }
            None => (name.to_string(), "", false),
        },
    }
}

/// The unit of a swept configuration key, from the suffix its name carries (docs/config.md names
/// every quantity with its unit: `_m`, `_s`, `_deg`, `_mps`, …); "" for a gain or a switch.
pub fn key_unit(key: &str) -> &'static str {
    let last = key.rsplit('.').next().unwrap_or(key);
    for (suffix, unit) in [
        ("_mps2", "m/s²"),
        ("_mps", "m/s"),
        ("_rad_s", "rad/s"),
        ("_deg_s", "deg/s"),
        ("_deg", "deg"),
        ("_hz", "Hz"),
        ("_m", "m"),
        ("_s", "s"),
    ] {
        if last.ends_with(suffix) {
            return unit;
        }
    }
    ""
}

/// An axis title: "label, unit" (the unit left out when there is none).
pub fn titled(label: &str, unit: &str) -> String {
    if unit.is_empty() {
        label.to_string()
    } else {
        format!("{label}, {unit}")
    }
}

/// A value as a short label: three significant figures, scientific under 10⁻³.
pub fn short(x: f64) -> String {
    if !x.is_finite() {
        return if x.is_nan() {
            "–".into()
        } else if x > 0.0 {
            "∞".into()
        } else {
            "−∞".into()
        };
    }
    let a = x.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{x:.1e}")
    } else if a < 1.0 {
        format!("{x:.3}")
    } else if a < 10.0 {
        format!("{x:.2}")
    } else if a < 100.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.0}")
    }
}

/// A tick label: [`short`] without trailing zeros (`4`, `2.5`, `0.12`).
pub fn tick(x: f64) -> String {
    let s = short(x);
    if s.contains('.') && !s.contains('e') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn viridis_runs_from_dark_purple_to_yellow_and_gets_lighter() {
        assert_eq!(viridis(0.0), RGBColor(0x44, 0x01, 0x54));
        assert_eq!(viridis(1.0), RGBColor(0xfd, 0xe7, 0x25));
        assert_eq!(viridis(-3.0), viridis(0.0));
        assert_eq!(viridis(f64::NAN), viridis(0.0));
        // Perceptually ordered: luminance rises monotonically along the map.
        let lum = |c: RGBColor| 0.2126 * f64::from(c.0) + 0.7152 * f64::from(c.1) + 0.0722 * f64::from(c.2);
        let mut last = -1.0;
        for k in 0..=100 {
            let l = lum(viridis(f64::from(k) / 100.0));
            assert!(l >= last, "luminance falls at {k}%");
            last = l;
        }
    }

    #[test]
    fn series_colours_have_no_yellow_and_contrast_with_white() {
        for k in 0..7 {
            let c = series(k);
            // WCAG relative luminance: every colour at least 2:1 against white.
            let lin = |v: u8| {
                let s = f64::from(v) / 255.0;
                if s <= 0.03928 {
                    s / 12.92
                } else {
                    ((s + 0.055) / 1.055).powf(2.4)
                }
            };
            let l = 0.2126 * lin(c.0) + 0.7152 * lin(c.1) + 0.0722 * lin(c.2);
            assert!(1.05 / (l + 0.05) >= 2.0, "colour {k} {c:?} too light on white");
        }
    }

    #[test]
    fn units_come_from_the_documented_names() {
        assert_eq!(key_unit("iapf.d_min_m"), "m");
        assert_eq!(key_unit("uav.tau_s"), "s");
        assert_eq!(key_unit("uav.v_sat_mps"), "m/s");
        assert_eq!(key_unit("formation.initial_heading_deg"), "deg");
        assert_eq!(key_unit("iapf.b"), "");
        assert_eq!(key_unit("consensus.gamma"), "");
        assert_eq!(
            metric("min_separation_m.p5").0,
            "minimum separation, 5th percentile"
        );
        assert_eq!(metric("min_separation_m.p5").1, "m");
        assert!(metric("p_collision").2);
        assert_eq!(Scale::Default.resolve(true), Scale::Zero);
        assert_eq!(Scale::Default.resolve(false), Scale::Auto);
        assert_eq!(Scale::Log.resolve(true), Scale::Log);
        assert_eq!(short(0.2123), "0.212");
        assert_eq!(tick(4.0), "4");
        assert_eq!(tick(-2.5), "-2.5");
        assert_eq!(tick(0.120), "0.12");
        assert_eq!(tick(20000.0), "20000");
        assert_eq!(short(12.345), "12.3");
        assert_eq!(short(0.0), "0");
        assert_eq!(short(2.5e-5), "2.5e-5");
    }
}
