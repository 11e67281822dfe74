//! Generated formations: shapes (offsets) and communication topologies (edges) for formations
//! of any size, as `[formation.shape]` and `[formation.topology]` (docs/config.md).

use serde::{Deserialize, Serialize};

use crate::model::config::EdgeSpec;
use crate::model::rng::{Stream, stream_key, threefry2x32_20};

/// A formation shape.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum ShapeKind {
    /// A V: UAV 1 leads, then pairs one row back and out per row.
    Wedge,
    /// Line abreast, centred on the formation origin.
    Line,
    /// A square-ish grid, rows back from the origin.
    Grid,
    /// Points spread evenly on a sphere (Fibonacci lattice) around the origin.
    SphereShell,
}

/// `[formation.shape]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ShapeSpec {
    /// Which shape.
    pub kind: ShapeKind,
    /// Number of UAVs.
    pub count: usize,
    /// Distance between neighbouring positions, m.
    #[serde(default = "default_spacing")]
    pub spacing_m: f64,
}

fn default_spacing() -> f64 {
    6.0
}

/// A communication topology.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum TopologyKind {
    /// Each UAV exchanges with the previous and next (a bidirectional ring): spanning tree.
    Ring,
    /// Each UAV receives from its k nearest (by desired offset): no spanning-tree promise.
    KNearest,
    /// A binary tree rooted at UAV 1, parent → child: a directed spanning tree.
    Tree,
    /// A random recursive tree, both directions of every edge: a spanning tree.
    RandomSpanning,
    /// Everyone receives from everyone.
    Complete,
}

/// `[formation.topology]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TopologySpec {
    /// Which topology.
    pub kind: TopologyKind,
    /// Neighbours per UAV for `k-nearest`.
    #[serde(default = "default_k")]
    pub k: usize,
    /// Weight a_ij of every edge.
    #[serde(default = "default_weight")]
    pub weight: f64,
    /// Seed of `random-spanning`.
    #[serde(default = "default_seed")]
    pub seed: u64,
}

fn default_k() -> usize {
    3
}
fn default_weight() -> f64 {
    1.0
}
fn default_seed() -> u64 {
    1
}

/// The offsets (forward, left, up) of a shape, m.
pub fn offsets(s: &ShapeSpec) -> Vec<[f64; 3]> {
    let (n, d) = (s.count, s.spacing_m);
    match s.kind {
        ShapeKind::Wedge => (0..n)
            .map(|k| {
                let row = k.div_ceil(2) as f64;
                let side = if k % 2 == 1 { 1.0 } else { -1.0 };
                [-d * row, if k == 0 { 0.0 } else { side * d * row }, 0.0]
            })
            .collect(),
        ShapeKind::Line => (0..n)
            .map(|k| [0.0, d * (k as f64 - (n as f64 - 1.0) / 2.0), 0.0])
            .collect(),
        ShapeKind::Grid => {
            let side = (n as f64).sqrt().ceil().max(1.0) as usize;
            (0..n)
                .map(|k| {
                    [
                        -d * (k / side) as f64,
                        d * ((k % side) as f64 - (side as f64 - 1.0) / 2.0),
                        0.0,
                    ]
                })
                .collect()
        }
        ShapeKind::SphereShell => {
            if n == 1 {
                return vec![[0.0; 3]];
            }
            // Area per point ≈ spacing²: R = spacing · √(n / 4π), at least spacing.
            let r = (d * (n as f64 / (4.0 * std::f64::consts::PI)).sqrt()).max(d);
            let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
            (0..n)
                .map(|k| {
                    let z = 1.0 - 2.0 * (k as f64 + 0.5) / n as f64;
                    let rho = (1.0 - z * z).sqrt();
                    let phi = golden * k as f64;
                    [r * rho * phi.cos(), r * rho * phi.sin(), r * z]
                })
                .collect()
        }
    }
}

/// The edges of a topology over `offsets` (UAVs numbered from 1 in the specs).
pub fn edges(t: &TopologySpec, offsets: &[[f64; 3]]) -> Vec<EdgeSpec> {
    let n = offsets.len();
    let w = t.weight;
    let e = |from: usize, to: usize| EdgeSpec {
        from: from + 1,
        to: to + 1,
        weight: w,
    };
    let mut out = Vec::new();
    match t.kind {
        TopologyKind::Ring => {
            for k in 0..n {
                let j = (k + 1) % n;
                if j == k || (n == 2 && k == 1) {
                    continue;
                }
                out.push(e(j, k));
                out.push(e(k, j));
            }
        }
        TopologyKind::Complete => {
            for i in 0..n {
                for j in 0..n {
                    if i != j {
                        out.push(e(j, i));
                    }
                }
            }
        }
        TopologyKind::Tree => {
            for k in 1..n {
                out.push(e((k - 1) / 2, k));
            }
        }
        TopologyKind::RandomSpanning => {
            let key = stream_key(t.seed, 0, Stream::Topology);
            for k in 1..n {
                let parent = ((u64::from(threefry2x32_20([k as u32, 0], key)[0]) * k as u64) >> 32) as usize;
                out.push(e(parent, k));
                out.push(e(k, parent));
            }
        }
        TopologyKind::KNearest => {
            for i in 0..n {
                let mut by: Vec<(f64, usize)> = (0..n)
                    .filter(|&j| j != i)
                    .map(|j| {
                        let d: f64 = (0..3).map(|c| (offsets[i][c] - offsets[j][c]).powi(2)).sum();
                        (d, j)
                    })
                    .collect();
                by.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                for &(_, j) in by.iter().take(t.k) {
                    out.push(e(j, i));
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::topology::has_spanning_tree;

    fn pairs(e: &[EdgeSpec]) -> Vec<(usize, usize)> {
        e.iter().map(|e| (e.from - 1, e.to - 1)).collect()
    }

    #[test]
    fn shapes_have_the_count_and_keep_their_spacing() {
        for kind in [
            ShapeKind::Wedge,
            ShapeKind::Line,
            ShapeKind::Grid,
            ShapeKind::SphereShell,
        ] {
            for n in [1, 2, 5, 50, 1000] {
                let o = offsets(&ShapeSpec {
                    kind,
                    count: n,
                    spacing_m: 6.0,
                });
                assert_eq!(o.len(), n);
                let mut min = f64::INFINITY;
                for i in 0..n {
                    for j in i + 1..n {
                        min = min.min((0..3).map(|c| (o[i][c] - o[j][c]).powi(2)).sum::<f64>().sqrt());
                    }
                }
                // No two UAVs share a place: at least half the spacing apart (the sphere's
                // lattice is not exactly uniform).
                assert!(min >= 3.0, "{kind:?} n {n}: min distance {min}");
            }
        }
    }

    #[test]
    fn topologies_keep_their_spanning_tree_promises() {
        for n in [2, 3, 5, 50, 1000] {
            let o = offsets(&ShapeSpec {
                kind: ShapeKind::Grid,
                count: n,
                spacing_m: 6.0,
            });
            for kind in [
                TopologyKind::Ring,
                TopologyKind::Tree,
                TopologyKind::RandomSpanning,
                TopologyKind::Complete,
            ] {
                if kind == TopologyKind::Complete && n == 1000 {
                    continue; // 999 000 edges: fine, but slow to check in a unit test
                }
                let t = TopologySpec {
                    kind,
                    k: 3,
                    weight: 1.0,
                    seed: 7,
                };
                let e = edges(&t, &o);
                assert!(has_spanning_tree(n, &pairs(&e)), "{kind:?} n {n}");
                assert!(e.iter().all(|e| e.from != e.to && e.from <= n && e.to <= n));
            }
            // k-nearest: exactly min(k, n − 1) incoming edges per UAV, from its nearest.
            let e = edges(
                &TopologySpec {
                    kind: TopologyKind::KNearest,
                    k: 3,
                    weight: 1.0,
                    seed: 1,
                },
                &o,
            );
            for i in 1..=n {
                assert_eq!(e.iter().filter(|x| x.to == i).count(), 3.min(n - 1));
            }
        }
        // The tree is rooted at UAV 1; the random tree differs with the seed.
        let o = offsets(&ShapeSpec {
            kind: ShapeKind::Line,
            count: 30,
            spacing_m: 6.0,
        });
        let t = |seed| {
            edges(
                &TopologySpec {
                    kind: TopologyKind::RandomSpanning,
                    k: 3,
                    weight: 1.0,
                    seed,
                },
                &o,
            )
        };
        assert_ne!(t(1), t(2));
        assert_eq!(t(1), t(1));
    }
}
