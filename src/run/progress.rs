//! Progress on stderr: an indicatif bar on a terminal, a plain line every few seconds otherwise,
//! nothing with `--quiet`.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// Seconds between plain progress lines when stderr is not a terminal.
const PLAIN_EVERY: Duration = Duration::from_secs(5);

/// Progress over a known number of rollouts.
#[derive(Debug)]
pub struct Progress {
    bar: Option<ProgressBar>,
    plain: bool,
    total: u64,
    done: u64,
    points_done: u64,
    points: u64,
    started: Instant,
    last_line: Instant,
}

impl Progress {
    /// Starts reporting; `skipped` rollouts (finished earlier, `--resume`) count as done.
    pub fn new(total: u64, points: u64, skipped: u64, quiet: bool) -> Self {
        let terminal = std::io::stderr().is_terminal();
        let bar = (!quiet && terminal).then(|| {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template(
                    "{bar:40.cyan/blue} {pos}/{len} rollouts · {per_sec} · ETA {eta} · {msg}",
                )
                .expect("valid template"),
            );
            b.set_position(skipped);
            b
        });
        Self {
            bar,
            plain: !quiet && !terminal,
            total,
            done: skipped,
            points_done: 0,
            points,
            started: Instant::now(),
            last_line: Instant::now(),
        }
    }

    /// `n` more rollouts finished; `point_finished` when they completed a point.
    pub fn advance(&mut self, n: u64, point_finished: bool) {
        self.done += n;
        self.points_done += u64::from(point_finished);
        if let Some(b) = &self.bar {
            b.set_message(format!("points {}/{}", self.points_done, self.points));
            b.inc(n);
        } else if self.plain && (self.last_line.elapsed() >= PLAIN_EVERY || self.done == self.total) {
            self.last_line = Instant::now();
            let secs = self.started.elapsed().as_secs_f64();
            let rate = self.done as f64 / secs.max(1e-9);
            let eta = (self.total - self.done) as f64 / rate.max(1e-9);
            eprintln!(
                "progress: {}/{} rollouts ({:.0}%), points {}/{}, {:.0} rollouts/s, ETA {:.0} s",
                self.done,
                self.total,
                100.0 * self.done as f64 / self.total.max(1) as f64,
                self.points_done,
                self.points,
                rate,
                eta
            );
        }
    }

    /// Ends the bar.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
