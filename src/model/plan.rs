//! A validated [`RunConfig`] turned into what a backend runs: the graph in CSR form with k_ij,
//! ground-frame offsets, the initial states of any rollout, the metric windows and the size of
//! the work. Both backends start from the same plan and the same initial states.

use sha2::{Digest, Sha256};

use crate::model::config::{KSpec, Positions, RunConfig, rotate_offset};
use crate::model::rng::{
    RedrawOf, Stream, initial_position_normals, initial_speed_heading_normals, normal_pair, redraw_key,
    rollout_key, stream_key, threefry2x32_20, uniform,
};
use crate::model::step::link::{Link, loss_threshold};
use crate::model::step::metrics::Windows;
use crate::model::step::potential::k_auto;
use crate::model::step::wind::steady_wind;
use crate::model::step::world::{World, WorldEnv};
use crate::model::step::{EdgeParams, Graph, Obstacle, Params, Real, Switches, UavState};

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
    /// A shift of the mean of the standard normals behind each UAV's initial jitter, for
    /// importance sampling (docs/estimate.md): [`JITTER_DIMS`] per UAV (position x, y, z,
    /// speed, heading), shifts of jitter that is off ignored. None: the run file's law.
    pub tilt: Option<Vec<f64>>,
}

/// Standard normals behind one UAV's initial jitter: position x, y, z, speed, heading.
pub const JITTER_DIMS: usize = 5;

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
            tilt: None,
        }
    }

    /// Which of the [`JITTER_DIMS`] normals of each UAV move its start (their σ is not 0).
    pub fn jitter_active(&self) -> [bool; JITTER_DIMS] {
        let r = &self.config.randomize;
        let pos = r.initial_position_sigma_m > 0.0;
        [
            pos,
            pos,
            pos,
            r.initial_speed_sigma_mps > 0.0,
            r.initial_heading_sigma_deg > 0.0,
        ]
    }

    /// Rollouts per point.
    pub fn rollouts(&self) -> u32 {
        self.config.run.rollouts
    }

    /// Agent-steps of the whole run (UAVs × steps × rollouts × points).
    pub fn agent_steps(&self) -> f64 {
        self.n as f64 * self.steps as f64 * f64::from(self.rollouts())
    }

    /// A rollout's start (docs/model.md §10): its UAVs' jitter drawn, and drawn again until
    /// every pair is at least `randomize.min_initial_separation_m` apart; then its obstacles
    /// drawn, and drawn again until every UAV is at least
    /// `randomize.min_initial_obstacle_clearance_m` from every surface. Draw k ≥ 1 uses keys of
    /// its own (stream `Redraw`), so draw 0 is the rollout's draw without the conditions, and
    /// everything depends on (seed, point, rollout) alone. After [`MAX_REDRAWS`] draws the
    /// start is infeasible (an error when it is run).
    pub fn start(&self, point: u32, rollout: u32) -> Start {
        let c = &self.config;
        let seed = c.run.seed;
        let min_sep = c.min_initial_separation_m();
        let mut initial_redraws = 0;
        let states = loop {
            let key = self.initial_key(point, initial_redraws);
            let s = self.jittered(key, rollout);
            if separated(&s.0, min_sep) {
                break Some(s);
            }
            if initial_redraws == MAX_REDRAWS {
                break None;
            }
            initial_redraws += 1;
        };
        let Some((states, log_weight)) = states else {
            return Start {
                states: self.jittered(self.initial_key(point, 0), rollout).0,
                obstacles: self.drawn_obstacles(stream_key(seed, point, Stream::Obstacles), rollout),
                initial_redraws,
                obstacle_redraws: 0,
                feasible: false,
                log_weight: 0.0,
            };
        };
        let clearance = c.randomize.min_initial_obstacle_clearance_m;
        let mut obstacle_redraws = 0;
        loop {
            let key = match obstacle_redraws {
                0 => stream_key(seed, point, Stream::Obstacles),
                k => redraw_key(seed, point, RedrawOf::Obstacles, k),
            };
            let obstacles = self.drawn_obstacles(key, rollout);
            let clear = clear_of(&states, &obstacles, clearance);
            if clear || obstacle_redraws == MAX_REDRAWS {
                return Start {
                    states,
                    obstacles,
                    initial_redraws,
                    obstacle_redraws,
                    feasible: clear,
                    log_weight,
                };
            }
            obstacle_redraws += 1;
        }
    }

    /// Whether the first draw of a rollout's jitter (under the tilt, if any) meets
    /// `randomize.min_initial_separation_m`: what the share of starts that need no redraw
    /// is estimated from (importance sampling's truncation ratio).
    pub fn first_draw_separated(&self, point: u32, rollout: u32) -> bool {
        let (s, _) = self.jittered(self.initial_key(point, 0), rollout);
        separated(&s, self.config.min_initial_separation_m())
    }

    /// Initial states of one rollout ([`Plan::start`]).
    pub fn initial_states(&self, point: u32, rollout: u32) -> Vec<UavState<f64>> {
        self.start(point, rollout).states
    }

    /// The key of draw `k` of the UAVs' jitter (0: the rollout's own, then stream `Redraw`).
    fn initial_key(&self, point: u32, k: u32) -> [u32; 2] {
        let seed = self.config.run.seed;
        match k {
            0 => stream_key(seed, point, Stream::Initial),
            k => redraw_key(seed, point, RedrawOf::Initial, k),
        }
    }

    /// The standard normals behind the jitter of `key`, [`JITTER_DIMS`] per UAV: position
    /// (draws 0-1), then speed and heading (draw 2); zero where the jitter is off.
    fn jitter_normals(&self, key: [u32; 2], rollout: u32) -> Vec<f64> {
        let on = self.jitter_active();
        let mut z = vec![0.0; self.n * JITTER_DIMS];
        for i in 0..self.n {
            let zi = &mut z[i * JITTER_DIMS..(i + 1) * JITTER_DIMS];
            if on[0] {
                zi[..3].copy_from_slice(&initial_position_normals(key, rollout, i as u32));
            }
            if on[3] || on[4] {
                let w = initial_speed_heading_normals(key, rollout, i as u32);
                zi[3] = if on[3] { w[0] } else { 0.0 };
                zi[4] = if on[4] { w[1] } else { 0.0 };
            }
        }
        z
    }

    /// The normals a rollout's start was made of, shifted by the tilt (what importance
    /// sampling's cross-entropy step learns from): those of its accepted draw.
    pub fn start_normals(&self, point: u32, rollout: u32, initial_redraws: u32) -> Vec<f64> {
        let mut z = self.jitter_normals(self.initial_key(point, initial_redraws), rollout);
        if let Some(mu) = &self.tilt {
            let on = self.jitter_active();
            for (d, (x, m)) in z.iter_mut().zip(mu).enumerate() {
                if on[d % JITTER_DIMS] {
                    *x += m;
                }
            }
        }
        z
    }

    /// Initial states from the jitter of `key`, and the log likelihood ratio of the run file's
    /// law to the tilted one at this draw (0 without a tilt): with x = z + μ the normals used,
    /// ln p(x)/q(x) = −μ·z − |μ|²/2 over the dimensions whose jitter is on.
    fn jittered(&self, key: [u32; 2], rollout: u32) -> (Vec<UavState<f64>>, f64) {
        let r = &self.config.randomize;
        let f = &self.config.formation;
        let mut z = self.jitter_normals(key, rollout);
        let mut log_weight = 0.0;
        if let Some(mu) = &self.tilt {
            let on = self.jitter_active();
            for (d, (x, &m)) in z.iter_mut().zip(mu).enumerate() {
                if on[d % JITTER_DIMS] {
                    log_weight -= m * *x + 0.5 * m * m;
                    *x += m;
                }
            }
        }
        let states = (0..self.n)
            .map(|i| {
                let zi = &z[i * JITTER_DIMS..(i + 1) * JITTER_DIMS];
                let mut pos = self.positions[i];
                if r.initial_position_sigma_m > 0.0 {
                    for k in 0..3 {
                        pos[k] += r.initial_position_sigma_m * zi[k];
                    }
                }
                let vel = if r.initial_speed_sigma_mps > 0.0 || r.initial_heading_sigma_deg > 0.0 {
                    let v = f.initial_speed_mps + r.initial_speed_sigma_mps * zi[3];
                    let psi = (f.initial_heading_deg + r.initial_heading_sigma_deg * zi[4]).to_radians();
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
            .collect();
        (states, log_weight)
    }

    /// What varies per rollout besides its initial states: its obstacles ([`Plan::start`]) and
    /// its link model (stream `Link`).
    pub fn rollout_env<R: Real>(&self, point: u32, rollout: u32) -> RolloutEnv<R> {
        self.env_of(point, rollout, &self.start(point, rollout).obstacles)
    }

    /// A rollout's obstacles drawn from `key` (listed ones jittered, random ones drawn,
    /// velocities jittered; counter `[rollout, obstacle << 4 | draw]`).
    fn drawn_obstacles(&self, key: [u32; 2], rollout: u32) -> Vec<Obstacle<f64>> {
        let c = &self.config;
        let r = &c.randomize;
        let draw = |k: usize, d: u32| threefry2x32_20([rollout, ((k as u32) << 4) | d], key);
        let mut obstacles: Vec<Obstacle<f64>> = c
            .obstacles
            .iter()
            .enumerate()
            .map(|(k, o)| {
                let mut center = o.center_m;
                if r.obstacle_center_sigma_m > 0.0 {
                    let (a, b) = (normal_pair(draw(k, 0)), normal_pair(draw(k, 1)));
                    for (x, z) in center.iter_mut().zip([a[0], a[1], b[0]]) {
                        *x += r.obstacle_center_sigma_m * z;
                    }
                }
                Obstacle {
                    center,
                    radius: o.radius_m,
                    vel: o.velocity_mps,
                }
            })
            .collect();
        let ro = &r.random_obstacles;
        if ro.count > 0 {
            // The nominal path: from the initial formation centre along the initial velocity.
            let n = self.n as f64;
            let start: [f64; 3] =
                std::array::from_fn(|k| self.positions.iter().map(|p| p[k]).sum::<f64>() / n);
            let v = self.initial_velocity;
            let speed = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let dir = if speed > 0.0 {
                v.map(|x| x / speed)
            } else {
                [1.0, 0.0, 0.0]
            };
            let cross = |a: [f64; 3], b: [f64; 3]| {
                [
                    a[1] * b[2] - a[2] * b[1],
                    a[2] * b[0] - a[0] * b[2],
                    a[0] * b[1] - a[1] * b[0],
                ]
            };
            let mut e1 = cross(dir, [0.0, 0.0, 1.0]);
            let l = (e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]).sqrt();
            e1 = if l > 1e-9 {
                e1.map(|x| x / l)
            } else {
                [0.0, 1.0, 0.0]
            };
            let e2 = cross(dir, e1);
            for j in 0..ro.count as usize {
                let k = c.obstacles.len() + j;
                let (a, b) = (draw(k, 0), draw(k, 1));
                let along = ro.along_min_m + (ro.along_max_m - ro.along_min_m) * uniform(a[0]);
                let radius = ro.radius_min_m + (ro.radius_max_m - ro.radius_min_m) * uniform(a[1]);
                let rho = ro.corridor_radius_m * uniform(b[0]).sqrt();
                let phi = std::f64::consts::TAU * uniform(b[1]);
                let (sn, cs) = phi.sin_cos();
                obstacles.push(Obstacle {
                    center: std::array::from_fn(|i| {
                        start[i] + along * dir[i] + rho * (cs * e1[i] + sn * e2[i])
                    }),
                    radius,
                    vel: [0.0; 3],
                });
            }
        }
        if r.obstacle_velocity_sigma_mps > 0.0 {
            for (k, o) in obstacles.iter_mut().enumerate() {
                let (a, b) = (normal_pair(draw(k, 2)), normal_pair(draw(k, 3)));
                for (x, z) in o.vel.iter_mut().zip([a[0], a[1], b[0]]) {
                    *x += r.obstacle_velocity_sigma_mps * z;
                }
            }
        }
        obstacles
    }

    /// The rollout environment in precision R of a rollout with these obstacles.
    pub fn env_of<R: Real>(&self, point: u32, rollout: u32, obstacles: &[Obstacle<f64>]) -> RolloutEnv<R> {
        let c = &self.config;
        let r = &c.randomize;
        let active = r.neighbour_position_sigma_m > 0.0
            || r.neighbour_velocity_sigma_mps > 0.0
            || r.link_loss_probability > 0.0;
        RolloutEnv {
            obstacles: obstacles
                .iter()
                .map(|o| Obstacle {
                    center: o.center.map(R::of),
                    radius: R::of(o.radius),
                    vel: o.vel.map(R::of),
                })
                .collect(),
            link: Link {
                key: if active {
                    rollout_key(c.run.seed, point, rollout, Stream::Link)
                } else {
                    [0, 0]
                },
                loss_threshold: loss_threshold(r.link_loss_probability),
                pos_sigma: R::of(r.neighbour_position_sigma_m),
                vel_sigma: R::of(r.neighbour_velocity_sigma_mps),
                active,
            },
            // Not World::of: that discretizes the gust filters, once per run is enough.
            world: (!self.world_keys().is_empty()).then(|| {
                let wind_key = rollout_key(c.run.seed, point, rollout, Stream::Wind);
                let (delay, delay_max) = World::<R>::delay_steps(c);
                WorldEnv::with_wind(
                    delay,
                    delay_max,
                    rollout_key(c.run.seed, point, rollout, Stream::Delay),
                    rollout_key(c.run.seed, point, rollout, Stream::Navigation),
                    self.edges.len(),
                    wind_key,
                    steady_wind(&c.wind, wind_key),
                )
            }),
        }
    }

    /// Obstacles per rollout (listed plus random ones).
    pub fn obstacles_per_rollout(&self) -> usize {
        self.config.obstacles.len() + self.config.randomize.random_obstacles.count as usize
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
            link_pos_sigma: r(c.randomize.neighbour_position_sigma_m),
            link_vel_sigma: r(c.randomize.neighbour_velocity_sigma_mps),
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
            world: World::of(c),
        }
    }

    /// Every key of the run file's world in use (empty: the paper's model, no world).
    pub fn world_keys(&self) -> Vec<&'static str> {
        let c = &self.config;
        let (l, r) = (&c.links, &c.randomize);
        let mut keys = Vec::new();
        if l.delay_s > 0.0 {
            keys.push("links.delay_s");
        }
        if l.delay_max_s.is_some_and(|m| m > l.delay_s) {
            keys.push("links.delay_max_s");
        }
        if l.delay_jitter_steps > 0 {
            keys.push("links.delay_jitter_steps");
        }
        if l.lost_message == crate::model::config::LostMessage::Hold {
            keys.push("links.lost_message");
        }
        if r.own_position_sigma_m > 0.0 {
            keys.push("randomize.own_position_sigma_m");
        }
        if r.own_velocity_sigma_mps > 0.0 {
            keys.push("randomize.own_velocity_sigma_mps");
        }
        if c.uav.model == crate::model::config::VehicleModel::BankToTurn {
            keys.push("uav.model");
        }
        let w = &c.wind;
        if w.velocity_mps.iter().any(|x| *x != 0.0) {
            keys.push("wind.velocity_mps");
        }
        if w.speed_sigma_mps > 0.0 {
            keys.push("wind.speed_sigma_mps");
        }
        if w.gust_sigma().is_some() {
            keys.push(if w.sigma_mps.is_some() {
                "wind.sigma_mps"
            } else {
                "wind.turbulence"
            });
        }
        keys
    }
}

/// Draws of a rollout's start before it is infeasible ([`Plan::start`]).
pub const MAX_REDRAWS: u32 = 1000;

/// A rollout's start ([`Plan::start`]), in f64.
#[derive(Clone, Debug, PartialEq)]
pub struct Start {
    /// The UAVs' initial states.
    pub states: Vec<UavState<f64>>,
    /// The obstacles at t = 0.
    pub obstacles: Vec<Obstacle<f64>>,
    /// How often the UAVs' jitter was drawn again.
    pub initial_redraws: u32,
    /// How often the obstacles were drawn again.
    pub obstacle_redraws: u32,
    /// False when no draw met the conditions within [`MAX_REDRAWS`].
    pub feasible: bool,
    /// ln of the likelihood ratio of the run file's law to the tilted one ([`Plan::tilt`]) at
    /// the accepted draw; 0 without a tilt.
    pub log_weight: f64,
}

/// Every pair of `s` at least `d` apart (true for `d` ≤ 0).
fn separated(s: &[UavState<f64>], d: f64) -> bool {
    if d <= 0.0 {
        return true;
    }
    let d2 = d * d;
    (0..s.len()).all(|i| {
        (i + 1..s.len()).all(|j| {
            let q: f64 = (0..3).map(|k| (s[i].pos[k] - s[j].pos[k]).powi(2)).sum();
            q >= d2
        })
    })
}

/// Every UAV of `s` at least `d` from every surface of `obstacles` (at t = 0).
fn clear_of(s: &[UavState<f64>], obstacles: &[Obstacle<f64>], d: f64) -> bool {
    s.iter().all(|u| {
        obstacles.iter().all(|o| {
            let r: f64 = (0..3)
                .map(|k| (u.pos[k] - o.center[k]).powi(2))
                .sum::<f64>()
                .sqrt();
            r - o.radius >= d
        })
    })
}

/// One rollout's obstacles and link model ([`Plan::rollout_env`]).
#[derive(Clone, Debug)]
pub struct RolloutEnv<R> {
    /// Obstacles at t = 0 with their velocities.
    pub obstacles: Vec<Obstacle<R>>,
    /// Link loss and measurement noise.
    pub link: Link<R>,
    /// Its delay draws and keys, when the run has a [`World`] (docs/model.md §11).
    pub world: Option<WorldEnv>,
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
    /// The listed obstacles as written (nominal; a rollout's own are in [`RolloutEnv`]).
    pub obstacles: Vec<Obstacle<R>>,
    /// Delays, held messages, own-state error: None when the run file asks for none of them.
    pub world: Option<World<R>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(extra: &str) -> Plan {
        Plan::new(
            crate::model::config::parse(
                &format!("name = \"t\"\n[formation]\npreset = \"paper-obstacles\"\n[randomize]\n{extra}"),
                "t.toml",
            )
            .unwrap_or_else(|e| panic!("{e}")),
        )
    }

    #[test]
    fn rollout_obstacles_are_jittered_drawn_in_the_corridor_and_reproducible() {
        let p = plan(
            "obstacle_center_sigma_m = 5.0\nobstacle_velocity_sigma_mps = 2.0\n[randomize.random_obstacles]\ncount = 3\nradius_min_m = 5.0\nradius_max_m = 8.0\nalong_min_m = 100.0\nalong_max_m = 900.0\ncorridor_radius_m = 40.0\n",
        );
        assert_eq!(p.obstacles_per_rollout(), 5);
        let nominal = &p.config.obstacles;
        let n = 2000;
        let (mut sq, mut vsq) = (0.0, 0.0);
        let start: [f64; 3] =
            std::array::from_fn(|k| p.positions.iter().map(|x| x[k]).sum::<f64>() / p.n as f64);
        let v = p.initial_velocity;
        let dir = v.map(|x| x / (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt());
        for r in 0..n {
            let env = p.rollout_env::<f64>(0, r);
            assert_eq!(env.obstacles.len(), 5);
            for (k, o) in env.obstacles.iter().enumerate() {
                if k < 2 {
                    assert_eq!(o.radius, nominal[k].radius_m);
                    for c in 0..3 {
                        sq += (o.center[c] - nominal[k].center_m[c]).powi(2);
                        vsq += (o.vel[c] - nominal[k].velocity_mps[c]).powi(2);
                    }
                } else {
                    assert!((5.0..=8.0).contains(&o.radius));
                    let rel: [f64; 3] = std::array::from_fn(|c| o.center[c] - start[c]);
                    let along = rel[0] * dir[0] + rel[1] * dir[1] + rel[2] * dir[2];
                    let lateral: f64 = (0..3)
                        .map(|c| (rel[c] - along * dir[c]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    assert!((100.0..=900.0).contains(&along), "along {along}");
                    assert!(lateral <= 40.0 + 1e-9, "lateral {lateral}");
                }
            }
        }
        // Sample σ of the centre jitter and of the velocities: 5 m and 2 m/s within 5%.
        let m = f64::from(n) * 2.0 * 3.0;
        assert!(((sq / m).sqrt() - 5.0).abs() < 0.25, "{}", (sq / m).sqrt());
        assert!(((vsq / m).sqrt() - 2.0).abs() < 0.1, "{}", (vsq / m).sqrt());
        assert_eq!(
            p.rollout_env::<f64>(0, 7).obstacles,
            p.rollout_env::<f64>(0, 7).obstacles
        );
        assert_ne!(
            p.rollout_env::<f64>(0, 7).obstacles,
            p.rollout_env::<f64>(1, 7).obstacles
        );
        // Without randomization every rollout sees the listed obstacles as written.
        let q = plan("");
        let env = q.rollout_env::<f64>(0, 3);
        assert!(!env.link.active);
        assert_eq!(env.obstacles, q.model::<f64>().obstacles);
    }
}
