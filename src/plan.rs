//! A validated [`RunConfig`] turned into what a backend runs: the graph in CSR form with k_ij,
//! ground-frame offsets, the initial states of any rollout, the metric windows and the size of
//! the work. Both backends start from the same plan and the same initial states.

use sha2::{Digest, Sha256};

use crate::config::{KSpec, Positions, RunConfig, rotate_offset};
use crate::rng::{Stream, initial_position_normals, initial_speed_heading_normals, stream_key};
use crate::step::metrics::Windows;
use crate::step::potential::k_auto;
use crate::step::{EdgeParams, Graph, Obstacle, Params, Real, Switches, UavState};

/// One directed edge of the plan (0-based UAV indices).
#[derive(Clone, Debug, PartialEq)]
pub struct PlanEdge {
    /// Sender j.
    pub from: usize,
    /// Receiver i.
    pub to: usize,
    /// a_ij.
    pub weight: f64,
    /// k_ij, 1/s.
    pub k: f64,
    /// ‖off_i − off_j‖, m.
    pub desired_length: f64,
}

/// Everything a backend needs to run one configuration.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The resolved configuration.
    pub config: RunConfig,
    /// Its TOML text, as written to the manifest and the Parquet metadata.
    pub config_toml: String,
    /// SHA-256 of `config_toml`, hex.
    pub config_hash: String,
    /// Number of UAVs.
    pub n: usize,
    /// Steps per rollout.
    pub steps: u64,
    /// Edges, in CSR order (by receiver, then as listed).
    pub edges: Vec<PlanEdge>,
    /// Offsets in the ground frame (rotated by the initial heading), m.
    pub offsets: Vec<[f64; 3]>,
    /// Initial positions before jitter, m.
    pub positions: Vec<[f64; 3]>,
    /// Initial velocity of every UAV, m/s.
    pub initial_velocity: [f64; 3],
    /// Metric windows.
    pub windows: Windows,
}

impl Plan {
    /// Builds the plan of a validated configuration.
    pub fn new(config: RunConfig) -> Self {
        let f = &config.formation;
        let psi = f.initial_heading_deg.to_radians();
        let theta = f.initial_pitch_deg.to_radians();
        let offsets: Vec<[f64; 3]> = f
            .offsets_m
            .as_ref()
            .expect("resolved")
            .iter()
            .map(|o| rotate_offset(*o, psi))
            .collect();
        let Some(Positions::List(positions)) = f.positions_m.clone() else {
            panic!("resolved config has positions")
        };
        let n = positions.len();
        let mut edges: Vec<PlanEdge> = f
            .edges
            .as_ref()
            .expect("resolved")
            .iter()
            .map(|e| {
                let (i, j) = (e.to - 1, e.from - 1);
                let rel = std::array::from_fn::<f64, 3, _>(|k| offsets[i][k] - offsets[j][k]);
                let desired = (rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2]).sqrt();
                let k = match config.iapf.k {
                    KSpec::Value(k) => k,
                    KSpec::Auto => k_auto(desired, config.iapf.b, config.iapf.c, config.iapf.d_min_m),
                };
                PlanEdge {
                    from: j,
                    to: i,
                    weight: e.weight,
                    k,
                    desired_length: desired,
                }
            })
            .collect();
        edges.sort_by_key(|e| e.to); // stable: keeps the listed order within a row
        let v0 = f.initial_speed_mps;
        let initial_velocity = [
            v0 * theta.cos() * psi.cos(),
            v0 * theta.cos() * psi.sin(),
            v0 * theta.sin(),
        ];
        let steps = config.steps();
        let dt = config.run.dt_s;
        let windows = Windows {
            final_from_step: ((steps as f64) * 0.9).ceil() as u64,
            settle_from_step: ((config.metrics.settle_s / dt) - 1e-9).ceil().max(0.0) as u64,
        };
        let config_toml = config.to_toml();
        let config_hash = format!("{:x}", Sha256::digest(config_toml.as_bytes()));
        Plan {
            config,
            config_toml,
            config_hash,
            n,
            steps,
            edges,
            offsets,
            positions,
            initial_velocity,
            windows,
        }
    }

    /// Rollouts per point.
    pub fn rollouts(&self) -> u32 {
        self.config.run.rollouts
    }

    /// Agent-steps of the whole run (UAVs × steps × rollouts × points).
    pub fn agent_steps(&self) -> f64 {
        self.n as f64 * self.steps as f64 * f64::from(self.rollouts())
    }

    /// Initial states of one rollout, drawn from (seed, point, rollout) only (MODEL.md section 10):
    /// position jitter (draws 0-1), then speed and heading jitter (draw 2) of each UAV.
    pub fn initial_states(&self, point: u32, rollout: u32) -> Vec<UavState<f64>> {
        let r = &self.config.randomize;
        let key = stream_key(self.config.run.seed, point, Stream::Initial);
        let f = &self.config.formation;
        (0..self.n)
            .map(|i| {
                let mut pos = self.positions[i];
                if r.initial_position_sigma_m > 0.0 {
                    let z = initial_position_normals(key, rollout, i as u32);
                    for k in 0..3 {
                        pos[k] += r.initial_position_sigma_m * z[k];
                    }
                }
                let vel = if r.initial_speed_sigma_mps > 0.0 || r.initial_heading_sigma_deg > 0.0 {
                    let z = initial_speed_heading_normals(key, rollout, i as u32);
                    let v = f.initial_speed_mps + r.initial_speed_sigma_mps * z[0];
                    let psi = (f.initial_heading_deg + r.initial_heading_sigma_deg * z[1]).to_radians();
                    let theta = f.initial_pitch_deg.to_radians();
                    [
                        v * theta.cos() * psi.cos(),
                        v * theta.cos() * psi.sin(),
                        v * theta.sin(),
                    ]
                } else {
                    self.initial_velocity
                };
                UavState { pos, vel }
            })
            .collect()
    }

    /// The step's parameters, graph and obstacles in precision R.
    pub fn model<R: Real>(&self) -> Model<R> {
        let c = &self.config;
        let r = R::of;
        let params = Params {
            dt: r(c.run.dt_s),
            d_min: r(c.iapf.d_min_m),
            r1: r(c.iapf.r1_m),
            r2: r(c.iapf.r2_m),
            d_max: r(c.iapf.d_max_m),
            b_over_c: r(c.iapf.b / c.iapf.c),
            c: r(c.iapf.c),
            od_min: r(c.obstacle_field.d_min_m),
            od_max: r(c.obstacle_field.d_max_m),
            ob_over_c: r(c.obstacle_field.b / c.obstacle_field.c),
            oc: r(c.obstacle_field.c),
            gamma: r(c.consensus.gamma),
            tau: r(c.uav.tau_s),
            v_sat: r(c.uav.v_sat_mps),
            v_min: r(c.uav.v_min_mps),
            v_max: r(c.uav.v_max_mps),
            theta_max: r(c.uav.theta_max_deg.to_radians()),
            a_t_max: r(c.uav.a_t_max_mps2),
            a_n_max: r(c.uav.a_n_max_mps2),
            collision_distance: r(c.metrics.collision_distance_m),
        };
        let switches = Switches {
            iapf: c.iapf.enabled,
            aux: c.obstacle_field.aux,
            nsb: c.nsb.enabled,
            active_set: c.nsb.active_set,
        };
        let mut row_start = vec![0u32; self.n + 1];
        for e in &self.edges {
            row_start[e.to + 1] += 1;
        }
        for i in 0..self.n {
            row_start[i + 1] += row_start[i];
        }
        let graph = Graph {
            n: self.n,
            row_start,
            src: self.edges.iter().map(|e| e.from as u32).collect(),
            edge: self
                .edges
                .iter()
                .map(|e| EdgeParams {
                    weight: r(e.weight),
                    k: r(e.k),
                    rel_offset: std::array::from_fn(|k| r(self.offsets[e.to][k] - self.offsets[e.from][k])),
                })
                .collect(),
        };
        let obstacles = c
            .obstacles
            .iter()
            .map(|o| Obstacle {
                center: o.center_m.map(r),
                radius: r(o.radius_m),
                vel: o.velocity_mps.map(r),
            })
            .collect();
        Model {
            params,
            switches,
            graph,
            obstacles,
        }
    }
}

/// The step's inputs in one precision.
#[derive(Clone, Debug)]
pub struct Model<R> {
    /// Scalar parameters.
    pub params: Params<R>,
    /// Behaviour switches.
    pub switches: Switches,
    /// Communication graph.
    pub graph: Graph<R>,
    /// Obstacles.
    pub obstacles: Vec<Obstacle<R>>,
}
