//! Run files: TOML → [`RunConfig`], with every default filled in and every value checked.
//!
//! Keys, units and defaults are documented in `docs/config.md`; keep the two in step.
//! Errors name the file, the line and column, and the key, and say what to do.

use serde::de::{self, Deserializer, SeqAccess, Visitor};
use serde::{Deserialize, Serialize, Serializer};
use std::fmt;
use std::path::Path;

use crate::error::{Error, Result};

/// Most steps a run may have (keeps the per-step random counters and time sums exact).
pub const MAX_STEPS: u64 = 100_000_000;
/// Most UAVs a formation may have.
pub const MAX_UAVS: usize = 4096;
/// Longest run name, bytes (it names the default output folder).
pub const MAX_NAME_BYTES: usize = 100;

/// A whole run file, every section present after parsing (defaults are the paper's values).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Name of the run; the default output folder is `results/<name>-<timestamp>/`.
    pub name: String,
    /// Free text, kept in the manifest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Horizon, step, rollouts, seed.
    #[serde(default)]
    pub run: RunSection,
    /// UAVs, offsets, communication graph, initial state.
    #[serde(default)]
    pub formation: FormationSection,
    /// Inter-UAV potential, eqs (1)-(11).
    #[serde(default)]
    pub iapf: IapfSection,
    /// Obstacle potential, eqs (12)-(15).
    #[serde(default)]
    pub obstacle_field: ObstacleFieldSection,
    /// Spherical obstacles.
    #[serde(default)]
    pub obstacles: Vec<ObstacleSpec>,
    /// Second-order consensus, eq (22).
    #[serde(default)]
    pub consensus: ConsensusSection,
    /// Null-space-behavioral fusion, eqs (24)-(31).
    #[serde(default)]
    pub nsb: NsbSection,
    /// Vehicle model (docs/model.md §7).
    #[serde(default)]
    pub uav: UavSection,
    /// Metric thresholds (docs/model.md §9).
    #[serde(default)]
    pub metrics: MetricsSection,
    /// Randomized initial conditions (docs/model.md §10).
    #[serde(default)]
    pub randomize: RandomizeSection,
    /// Communication delay and what a receiver does with late and lost messages
    /// (docs/model.md §11).
    #[serde(default, skip_serializing_if = "LinksSection::is_default")]
    pub links: LinksSection,
    /// Steady wind and Dryden turbulence (docs/model.md §12).
    #[serde(default, skip_serializing_if = "WindSection::is_default")]
    pub wind: WindSection,
    /// Optional trajectory traces.
    #[serde(default)]
    pub output: OutputSection,
    /// The `[sweep]` table, expanded into points by [`crate::model::sweep`]; never part of a point's
    /// own configuration (not serialized, so not in its hash).
    #[serde(default, skip_serializing)]
    pub sweep: Option<toml::Table>,
}

/// `[run]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Simulated time per rollout, s.
    pub duration_s: f64,
    /// Integration step, s.
    pub dt_s: f64,
    /// Rollouts per point.
    pub rollouts: u32,
    /// Run seed (with the point and rollout index it fixes every random draw).
    pub seed: u64,
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            duration_s: 800.0,
            dt_s: 0.02,
            rollouts: 1,
            seed: 1,
        }
    }
}

/// Named formations (docs/model.md §8).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// Section V of the paper, no obstacles.
    Paper,
    /// Section V with two spheres on the straight-line path (see [`paper_obstacles`]).
    PaperObstacles,
}

/// Initial positions: an explicit list or "from-offsets".
#[derive(Clone, Debug, PartialEq)]
pub enum Positions {
    /// `reference_m` + each offset rotated by the initial heading.
    FromOffsets,
    /// One position per UAV, m.
    List(Vec<[f64; 3]>),
}

/// One directed communication edge: `to` receives the state of `from` with weight a_to,from.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EdgeSpec {
    /// Sender UAV, numbered from 1.
    pub from: usize,
    /// Receiver UAV, numbered from 1.
    pub to: usize,
    /// Weight a_ij ≥ 0 (i = to, j = from).
    pub weight: f64,
}

/// `[formation]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FormationSection {
    /// A named formation; excludes `offsets_m`, `positions_m` and `edges`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<Preset>,
    /// Desired offsets (forward, left, up), m, one per UAV.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offsets_m: Option<Vec<[f64; 3]>>,
    /// Initial positions, m, or "from-offsets".
    #[serde(skip_serializing_if = "Option::is_none")]
    pub positions_m: Option<Positions>,
    /// Communication edges.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub edges: Option<Vec<EdgeSpec>>,
    /// Ground position of the formation origin (offset (0,0,0)) for "from-offsets", m.
    pub reference_m: [f64; 3],
    /// Initial speed of every UAV, m/s.
    pub initial_speed_mps: f64,
    /// Initial heading ψ (from +x towards +y), degrees; also rotates the offsets.
    pub initial_heading_deg: f64,
    /// Initial flight-path angle θ, degrees.
    pub initial_pitch_deg: f64,
    /// Accept a graph without a directed spanning tree.
    pub allow_disconnected: bool,
    /// A generated shape (sets `offsets_m`); excludes `preset` and `offsets_m`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shape: Option<crate::model::formation::ShapeSpec>,
    /// A generated topology (sets `edges`); excludes `preset` and `edges`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub topology: Option<crate::model::formation::TopologySpec>,
}

impl Default for FormationSection {
    fn default() -> Self {
        Self {
            preset: None,
            offsets_m: None,
            positions_m: None,
            edges: None,
            reference_m: [0.0; 3],
            initial_speed_mps: 39.0,
            initial_heading_deg: 45.0,
            initial_pitch_deg: 0.0,
            allow_disconnected: false,
            shape: None,
            topology: None,
        }
    }
}

/// k_ij: a number for every edge, or `auto` (eq 11 per edge from its desired length).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum KSpec {
    /// The same k for every edge, 1/s.
    Value(f64),
    /// Solve eq (11) per edge.
    Auto,
}

/// `[iapf]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IapfSection {
    /// Inter-UAV potential on (false: no V_ij at all, a consensus-only baseline).
    pub enabled: bool,
    /// ‖ρ‖_min, m.
    pub d_min_m: f64,
    /// Lower edge of the deadband, m.
    pub r1_m: f64,
    /// Upper edge of the deadband, m.
    pub r2_m: f64,
    /// ‖ρ‖_max, m.
    pub d_max_m: f64,
    /// Attractive gain k_ij, 1/s, or "auto".
    pub k: KSpec,
    /// Repulsive amplitude b, m²/s.
    pub b: f64,
    /// Repulsive range c, m.
    pub c: f64,
}

impl Default for IapfSection {
    fn default() -> Self {
        Self {
            enabled: true,
            d_min_m: 2.0,
            r1_m: 3.5,
            r2_m: 4.5,
            d_max_m: 10.0,
            k: KSpec::Value(0.0061),
            b: 1.0,
            c: 1.0,
        }
    }
}

/// `[obstacle_field]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ObstacleFieldSection {
    /// ‖ρ_io‖_min, surface distance, m.
    pub d_min_m: f64,
    /// ‖ρ_io‖_max, surface distance, m.
    pub d_max_m: f64,
    /// Amplitude b_o, m²/s.
    pub b: f64,
    /// Range c_o, m.
    pub c: f64,
    /// Auxiliary relative-velocity term, eq (13).
    pub aux: bool,
}

impl Default for ObstacleFieldSection {
    fn default() -> Self {
        Self {
            d_min_m: 2.0,
            d_max_m: 1000.0,
            b: 0.1,
            c: 0.1,
            aux: true,
        }
    }
}

/// `[[obstacles]]`: a sphere with constant velocity.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObstacleSpec {
    /// Centre at t = 0, m.
    pub center_m: [f64; 3],
    /// Radius, m (0 is the paper's point obstacle).
    #[serde(default)]
    pub radius_m: f64,
    /// Constant velocity, m/s.
    #[serde(default)]
    pub velocity_mps: [f64; 3],
}

/// `[consensus]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ConsensusSection {
    /// Velocity gain γ of eq (22).
    pub gamma: f64,
}

impl Default for ConsensusSection {
    fn default() -> Self {
        Self { gamma: 2.0 }
    }
}

/// Which neighbours make up the NSB task Jacobian P_i (docs/model.md §6).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ActiveSet {
    /// Neighbours with d ≤ r1 (the ones being pushed away).
    #[default]
    Repulsive,
    /// Neighbours with d in D or d ≤ d_min.
    Domain,
    /// Every neighbour: the literal eq (27).
    All,
}

impl ActiveSet {
    /// The name used in files and columns.
    pub fn as_str(self) -> &'static str {
        match self {
            ActiveSet::Repulsive => "repulsive",
            ActiveSet::Domain => "domain",
            ActiveSet::All => "all",
        }
    }
}

/// `[nsb]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NsbSection {
    /// Project the formation task onto the null space of the collision task; false = plain sum.
    pub enabled: bool,
    /// The neighbours in P_i.
    pub active_set: ActiveSet,
}

impl Default for NsbSection {
    fn default() -> Self {
        Self {
            enabled: true,
            active_set: ActiveSet::Repulsive,
        }
    }
}

/// `[uav]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct UavSection {
    /// Lowest airspeed, m/s.
    pub v_min_mps: f64,
    /// Highest airspeed, m/s.
    pub v_max_mps: f64,
    /// Autopilot time constant τ, s.
    pub tau_s: f64,
    /// Tangential acceleration limit, m/s².
    pub a_t_max_mps2: f64,
    /// Normal acceleration limit, m/s².
    pub a_n_max_mps2: f64,
    /// Flight-path angle limit, degrees.
    pub theta_max_deg: f64,
    /// Saturation of V^t and of the push inside d_min, m/s.
    pub v_sat_mps: f64,
    /// The vehicle: `"kinematic"` (the point mass of docs/model.md §7) or `"bank-to-turn"`
    /// (§13). Left out of the resolved TOML at its default.
    #[serde(skip_serializing_if = "VehicleModel::is_kinematic")]
    pub model: VehicleModel,
    /// The bank-to-turn vehicle's roll and heading loops (§13).
    #[serde(skip_serializing_if = "BankToTurnSection::is_default")]
    pub bank_to_turn: BankToTurnSection,
}

/// `uav.model`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum VehicleModel {
    /// A point mass that turns by accelerating sideways (docs/model.md §7).
    #[default]
    Kinematic,
    /// Coordinated turns through the bank angle, first-order airspeed, flight-path and roll
    /// loops (docs/model.md §13).
    BankToTurn,
}

impl VehicleModel {
    fn is_kinematic(&self) -> bool {
        *self == VehicleModel::Kinematic
    }

    /// The name used in files.
    pub fn as_str(self) -> &'static str {
        match self {
            VehicleModel::Kinematic => "kinematic",
            VehicleModel::BankToTurn => "bank-to-turn",
        }
    }
}

/// `[uav.bank_to_turn]` (docs/model.md §13, where each default comes from).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BankToTurnSection {
    /// Largest bank angle, degrees; absent: atan(a_n_max / g), the kinematic model's lateral
    /// acceleration limit as a level coordinated turn.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bank_max_deg: Option<f64>,
    /// Largest roll rate, degrees per second.
    pub roll_rate_max_dps: f64,
    /// Time constant of the roll loop φ → φ_c, s.
    pub roll_time_constant_s: f64,
    /// Time constant of the heading loop (the turn rate asked for is Δψ / this), s.
    pub heading_time_constant_s: f64,
}

impl Default for BankToTurnSection {
    fn default() -> Self {
        Self {
            bank_max_deg: None,
            roll_rate_max_dps: 60.0,
            roll_time_constant_s: 0.25,
            heading_time_constant_s: 1.0,
        }
    }
}

impl BankToTurnSection {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// Standard gravity, m/s².
pub const G: f64 = 9.80665;

impl Default for UavSection {
    fn default() -> Self {
        Self {
            v_min_mps: 32.0,
            v_max_mps: 46.0,
            tau_s: 0.5,
            a_t_max_mps2: 5.0,
            a_n_max_mps2: 10.0,
            theta_max_deg: 30.0,
            v_sat_mps: 30.0,
            model: VehicleModel::Kinematic,
            bank_to_turn: BankToTurnSection::default(),
        }
    }
}

/// `[metrics]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsSection {
    /// Distance below which two UAVs count as collided, m.
    pub collision_distance_m: f64,
    /// Formation error max is taken over t ≥ settle_s, s.
    pub settle_s: f64,
}

impl Default for MetricsSection {
    fn default() -> Self {
        Self {
            collision_distance_m: 1.0,
            settle_s: 20.0,
        }
    }
}

/// `[randomize]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RandomizeSection {
    /// Standard deviation of the Gaussian jitter of each initial position coordinate, m.
    pub initial_position_sigma_m: f64,
    /// Standard deviation of the Gaussian jitter of each UAV's initial speed, m/s.
    pub initial_speed_sigma_mps: f64,
    /// Standard deviation of the Gaussian jitter of each UAV's initial heading, degrees.
    pub initial_heading_sigma_deg: f64,
    /// Measurement noise: σ of each coordinate of every neighbour position a UAV receives, per
    /// step and edge, m.
    pub neighbour_position_sigma_m: f64,
    /// Measurement noise: σ of each component of every neighbour velocity received, m/s.
    pub neighbour_velocity_sigma_mps: f64,
    /// Probability that an edge's message is lost in a step (the term is dropped that step).
    pub link_loss_probability: f64,
    /// Own-state estimation error: σ of each coordinate of the position a UAV's controller
    /// believes it has, drawn per step and UAV (the truth flies on), m.
    #[serde(skip_serializing_if = "is_zero")]
    pub own_position_sigma_m: f64,
    /// The same for each component of its own velocity, m/s.
    #[serde(skip_serializing_if = "is_zero")]
    pub own_velocity_sigma_mps: f64,
    /// σ of the Gaussian jitter of each listed obstacle's centre, per rollout, m.
    pub obstacle_center_sigma_m: f64,
    /// σ of a Gaussian velocity added to every obstacle (listed and random), per rollout, m/s.
    pub obstacle_velocity_sigma_mps: f64,
    /// Random spheres in a corridor around the nominal path, drawn per rollout.
    pub random_obstacles: RandomObstacles,
    /// The jitter of a rollout is drawn again until every pair of UAVs starts at least this far
    /// apart, m (the jitter is then a Gaussian truncated to such starts; docs/model.md §10).
    /// Absent: `metrics.collision_distance_m`, so no rollout starts in contact; 0: no condition.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_initial_separation_m: Option<f64>,
    /// A rollout's obstacles are drawn again until every UAV starts at least this far from
    /// every obstacle's surface, m; 0 (the default): no UAV starts inside one.
    pub min_initial_obstacle_clearance_m: f64,
}

/// Keys added after 0.3 are left out of the resolved TOML at their default, so that the
/// configuration hash of a run file that does not use them stays what it was.
fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// Most steps a message may be late (base delay plus jitter): 1000 steps, 20 s at the paper's
/// dt. Each rollout keeps this many past states of every UAV (docs/model.md §11).
pub const MAX_DELAY_STEPS: u64 = 1000;

/// What a received position is before the consensus and the IAPF use it (docs/model.md §11).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DelayCompensation {
    /// Dead reckoning: the position sent τ ago plus τ times the velocity sent with it.
    #[default]
    Extrapolate,
    /// The position as sent, τ old.
    None,
}

/// What a receiver does in a step whose message over an edge is lost (docs/model.md §11).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum LostMessage {
    /// The edge contributes nothing that step (the packet-drop model).
    #[default]
    Drop,
    /// The newest message received earlier over the edge stands in, aged (and, with
    /// `delay_compensation = "extrapolate"`, extrapolated over its age); none yet: dropped.
    Hold,
}

/// `[links]`: communication delay and what a receiver does with late and lost messages.
/// Every key's default keeps the instant, memoryless links of the paper.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct LinksSection {
    /// Delay of every received message, s: a whole number of steps (0: instant).
    pub delay_s: f64,
    /// With it, each (rollout, edge) draws its own fixed delay, uniform over the whole steps
    /// from `delay_s` to `delay_max_s`, s. Absent: every edge `delay_s`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub delay_max_s: Option<f64>,
    /// Each message is late by a further 0..=J steps, uniform, drawn per (step, edge).
    pub delay_jitter_steps: u32,
    /// What a received position is: dead-reckoned to the present (default) or as sent.
    pub delay_compensation: DelayCompensation,
    /// A lost message: the edge's terms dropped that step (default), or the last one held.
    pub lost_message: LostMessage,
}

impl LinksSection {
    /// True when every key has its default (instant links, lost messages dropped).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// Named turbulence intensities (docs/model.md §12).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Turbulence {
    /// σ = 1.5 m/s on every axis, L = 533 m.
    Light,
    /// σ = 3.0 m/s, L = 533 m.
    Moderate,
    /// σ = 6.0 m/s, L = 533 m (our extrapolation, docs/model.md §12).
    Severe,
}

impl Turbulence {
    /// σ_u, σ_v, σ_w, m/s.
    pub fn sigma_mps(self) -> [f64; 3] {
        let s = match self {
            Turbulence::Light => 1.5,
            Turbulence::Moderate => 3.0,
            Turbulence::Severe => 6.0,
        };
        [s; 3]
    }
}

/// A number or a list of three numbers (the same number on every axis).
fn one_or_three<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Option<[f64; 3]>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrThree {
        One(f64),
        Three([f64; 3]),
    }
    match OneOrThree::deserialize(d) {
        Ok(OneOrThree::One(x)) => Ok(Some([x; 3])),
        Ok(OneOrThree::Three(v)) => Ok(Some(v)),
        Err(_) => Err(de::Error::custom(
            "expected a number (σ on every axis) or a list of three numbers [σ_u, σ_v, σ_w]",
        )),
    }
}

/// The Dryden length scales at medium altitude (Beard & McLain 2012, table 4.1, from
/// MIL-F-8785C): L_u = L_v = L_w = 533 m.
pub const DRYDEN_LENGTH_M: [f64; 3] = [533.0; 3];

/// `[wind]`: a steady wind, randomized per rollout, and Dryden turbulence. Every key's default
/// keeps the still air of the paper.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct WindSection {
    /// The steady wind, ground frame (x, y, z), m/s.
    pub velocity_mps: [f64; 3],
    /// Per rollout, the steady wind's horizontal speed is |s + σ·z| (a folded normal), m/s.
    pub speed_sigma_mps: f64,
    /// Per rollout, its horizontal direction turns by σ·z, degrees.
    pub direction_sigma_deg: f64,
    /// Dryden turbulence by name; absent: none (unless `sigma_mps` is given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub turbulence: Option<Turbulence>,
    /// σ_u, σ_v, σ_w of the gusts directly (along the course, across it, vertical), m/s, or
    /// one number for all three; overrides those of `turbulence`.
    #[serde(
        skip_serializing_if = "Option::is_none",
        deserialize_with = "one_or_three",
        default
    )]
    pub sigma_mps: Option<[f64; 3]>,
    /// L_u, L_v, L_w, m; absent: 533 m each.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub length_m: Option<[f64; 3]>,
    /// Correlation of the gusts that different UAVs of a rollout feel: 1 one shared field, 0
    /// independent per UAV.
    pub gust_correlation: f64,
}

impl Default for WindSection {
    fn default() -> Self {
        Self {
            velocity_mps: [0.0; 3],
            speed_sigma_mps: 0.0,
            direction_sigma_deg: 0.0,
            turbulence: None,
            sigma_mps: None,
            length_m: None,
            gust_correlation: 1.0,
        }
    }
}

impl WindSection {
    /// True when every key has its default (still air).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// σ_u, σ_v, σ_w of the gusts (None: no turbulence).
    pub fn gust_sigma(&self) -> Option<[f64; 3]> {
        self.sigma_mps
            .or_else(|| self.turbulence.map(Turbulence::sigma_mps))
            .filter(|s| s.iter().any(|x| *x > 0.0))
    }

    /// L_u, L_v, L_w.
    pub fn gust_length(&self) -> [f64; 3] {
        self.length_m.unwrap_or(DRYDEN_LENGTH_M)
    }
}

/// `[randomize.random_obstacles]`: `count` spheres per rollout, centres uniform in a cylinder
/// around the nominal path (from the initial formation centre along the initial velocity).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RandomObstacles {
    /// Spheres per rollout (0: none).
    pub count: u32,
    /// Radius range, m.
    pub radius_min_m: f64,
    /// Radius range, m.
    pub radius_max_m: f64,
    /// Distance along the path of the centres, m.
    pub along_min_m: f64,
    /// Distance along the path of the centres, m.
    pub along_max_m: f64,
    /// Radius of the cylinder around the path the centres lie in, m.
    pub corridor_radius_m: f64,
}

impl Default for RandomObstacles {
    fn default() -> Self {
        Self {
            count: 0,
            radius_min_m: 5.0,
            radius_max_m: 20.0,
            along_min_m: 300.0,
            along_max_m: 3000.0,
            corridor_radius_m: 50.0,
        }
    }
}

/// `[output]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OutputSection {
    /// Trace the first M rollouts of each point (0 = no traces).
    pub trace_rollouts: u32,
    /// Sample traces every K steps.
    pub trace_every_steps: u32,
}

impl Default for OutputSection {
    fn default() -> Self {
        Self {
            trace_rollouts: 0,
            trace_every_steps: 50,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// serde for the two "number or word" keys

impl Serialize for KSpec {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            KSpec::Value(v) => s.serialize_f64(*v),
            KSpec::Auto => s.serialize_str("auto"),
        }
    }
}

impl<'de> Deserialize<'de> for KSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = KSpec;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a number (1/s) or \"auto\"")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> std::result::Result<KSpec, E> {
                Ok(KSpec::Value(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> std::result::Result<KSpec, E> {
                Ok(KSpec::Value(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> std::result::Result<KSpec, E> {
                Ok(KSpec::Value(v as f64))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> std::result::Result<KSpec, E> {
                if v == "auto" {
                    Ok(KSpec::Auto)
                } else {
                    Err(E::invalid_value(de::Unexpected::Str(v), &self))
                }
            }
        }
        d.deserialize_any(V)
    }
}

impl Serialize for Positions {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Positions::FromOffsets => s.serialize_str("from-offsets"),
            Positions::List(v) => v.serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for Positions {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Positions;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a list of [x, y, z] positions in m, or \"from-offsets\"")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> std::result::Result<Positions, E> {
                if v == "from-offsets" {
                    Ok(Positions::FromOffsets)
                } else {
                    Err(E::invalid_value(de::Unexpected::Str(v), &self))
                }
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<Positions, A::Error> {
                let mut v = Vec::new();
                while let Some(p) = seq.next_element::<[f64; 3]>()? {
                    v.push(p);
                }
                Ok(Positions::List(v))
            }
        }
        d.deserialize_any(V)
    }
}

// ---------------------------------------------------------------------------------------------
// Errors with file, line and key

pub use crate::error::ConfigError;

/// A validation failure before it is located in the file.
#[derive(Debug, Clone)]
pub struct Invalid {
    /// Dotted key path.
    pub key: String,
    /// What is wrong and what to do.
    pub message: String,
}

fn invalid(key: impl Into<String>, message: impl Into<String>) -> Invalid {
    Invalid {
        key: key.into(),
        message: message.into(),
    }
}

/// 1-based (line, column) of a byte offset.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |s| s.chars().count()) + 1;
    (line, col)
}

/// Levenshtein distance, for "did you mean".
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            cur[j + 1] = (prev[j] + usize::from(ca != *cb))
                .min(prev[j + 1] + 1)
                .min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

/// The candidate nearest to `word`, if it is near enough to be a likely typo.
pub fn nearest<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    candidates
        .into_iter()
        .map(|c| (edit_distance(word, c), c))
        .filter(|(d, c)| *d <= (c.len().max(word.len()) / 2).max(2))
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c)
}

/// Turns serde's "unknown field `x`, expected one of `a`, `b`" into a suggestion.
fn improve_message(msg: &str) -> String {
    let msg = msg.trim();
    if let Some(rest) = msg.strip_prefix("unknown field `") {
        let (name, tail) = rest.split_once('`').unwrap_or((rest, ""));
        let expected: Vec<&str> = tail.split('`').skip(1).step_by(2).collect();
        let mut out = format!("unknown key `{name}`");
        match nearest(name, expected.iter().copied()) {
            Some(s) => out.push_str(&format!("; did you mean `{s}`?")),
            None if !expected.is_empty() => {
                out.push_str(&format!("; the keys here are: {}", expected.join(", ")))
            }
            None => {}
        }
        out.push_str(" (see docs/config.md)");
        return out;
    }
    if let Some(rest) = msg.strip_prefix("unknown variant `") {
        let (name, tail) = rest.split_once('`').unwrap_or((rest, ""));
        let expected: Vec<&str> = tail.split('`').skip(1).step_by(2).collect();
        let mut out = format!("unknown value \"{name}\"; use one of: {}", expected.join(", "));
        if let Some(s) = nearest(name, expected.iter().copied()) {
            out.push_str(&format!(" (did you mean \"{s}\"?)"));
        }
        return out;
    }
    msg.to_string()
}

/// Dotted path of the key whose key or value span holds `offset` most tightly. Every entry is
/// searched, because a `[table]` header's span need not cover the keys below it.
fn path_at(table: &toml::de::DeTable, offset: usize) -> Option<String> {
    fn consider(best: &mut Option<(usize, String)>, span: std::ops::Range<usize>, offset: usize, p: &str) {
        if span.contains(&offset) && best.as_ref().is_none_or(|(w, _)| span.len() <= *w) {
            *best = Some((span.len(), p.to_string()));
        }
    }
    fn walk(v: &toml::de::DeValue, offset: usize, path: &str, best: &mut Option<(usize, String)>) {
        match v {
            toml::de::DeValue::Table(t) => {
                for (k, val) in t.iter() {
                    let p = if path.is_empty() {
                        k.get_ref().to_string()
                    } else {
                        format!("{path}.{}", k.get_ref())
                    };
                    consider(best, k.span(), offset, &p);
                    if !matches!(
                        val.get_ref(),
                        toml::de::DeValue::Table(_) | toml::de::DeValue::Array(_)
                    ) {
                        consider(best, val.span(), offset, &p);
                    }
                    walk(val.get_ref(), offset, &p, best);
                }
            }
            toml::de::DeValue::Array(a) => {
                for (i, val) in a.iter().enumerate() {
                    let p = format!("{path}[{i}]");
                    consider(best, val.span(), offset, &p);
                    walk(val.get_ref(), offset, &p, best);
                }
            }
            _ => {}
        }
    }
    let mut best = None;
    walk(&toml::de::DeValue::Table(table.clone()), offset, "", &mut best);
    best.map(|(_, p)| p)
}

/// Byte span of a dotted key path in the document (the key itself, else the value).
fn span_of(table: &toml::de::DeTable, key: &str) -> Option<std::ops::Range<usize>> {
    let mut segs: Vec<(String, Option<usize>)> = Vec::new();
    for part in key.split('.') {
        let (name, idx) = match part.split_once('[') {
            Some((n, rest)) => (n, rest.trim_end_matches(']').parse().ok()),
            None => (part, None),
        };
        segs.push((name.to_string(), idx));
    }
    let mut cur = table;
    let mut best = None;
    for (n, (name, idx)) in segs.iter().enumerate() {
        let (k, v) = cur.get_key_value(name.as_str())?;
        best = Some(k.span());
        let mut val = v;
        if let Some(i) = idx {
            val = val.get_ref().as_array()?.get(*i)?;
            best = Some(val.span());
        }
        if n + 1 < segs.len() {
            cur = val.get_ref().as_table()?;
        }
    }
    best
}

// ---------------------------------------------------------------------------------------------
// Loading

/// Reads, parses, resolves and validates a run file.
pub fn load(path: &Path) -> Result<RunConfig> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::ReadConfig {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(parse(&text, &path.display().to_string())?)
}

/// Parses, resolves and validates run-file text; `file` names it in messages.
pub fn parse(text: &str, file: &str) -> std::result::Result<RunConfig, ConfigError> {
    let doc = toml::de::DeTable::parse(text).map_err(|e| {
        let mut message = format!("TOML syntax: {}", e.message().trim());
        // Name the key a duplicate-key error points at (TOML says only "duplicate key").
        if message.ends_with("duplicate key")
            && let Some(span) = e.span()
            && let Some(key) = text.get(span.clone()).map(str::trim).filter(|k| !k.is_empty())
        {
            message = format!("TOML syntax: duplicate key `{key}`: it is given twice in its table; keep one");
        }
        ConfigError::new(file, e.span().map(|s| line_col(text, s.start)), None, message)
    })?;
    let cfg: RunConfig = toml::from_str(text).map_err(|e| {
        let start = e.span().map(|s| s.start);
        ConfigError::new(
            file,
            start.map(|s| line_col(text, s)),
            start.and_then(|s| path_at(doc.get_ref(), s)),
            improve_message(e.message()),
        )
    })?;
    let located = |inv: Invalid| {
        let span = span_of(doc.get_ref(), &inv.key);
        ConfigError::new(
            file,
            span.map(|s| line_col(text, s.start)),
            Some(inv.key),
            inv.message,
        )
    };
    let cfg = cfg.resolve().map_err(located)?;
    // Every section's first problem at once, in the file's order of lines.
    let mut problems: Vec<ConfigError> = cfg.problems().into_iter().map(located).collect();
    problems.sort_by_key(|e| e.location.unwrap_or((usize::MAX, 0)));
    let mut problems = problems.into_iter();
    if let Some(mut first) = problems.next() {
        first.more = problems.collect();
        return Err(first);
    }
    Ok(cfg)
}

// ---------------------------------------------------------------------------------------------
// Presets

/// The paper's offsets (forward, left, up), m: docs/model.md §8.
pub fn paper_offsets() -> Vec<[f64; 3]> {
    let s = 3f64.sqrt();
    vec![
        [0.0, 0.0, 0.0],
        [-2.0 * s, 2.0, -4.0],
        [-2.0 * s, -2.0, -4.0],
        [-4.0 * s, 4.0, -8.0],
        [-4.0 * s, -4.0, -8.0],
    ]
}

/// The paper's initial positions, m.
pub fn paper_positions() -> Vec<[f64; 3]> {
    vec![
        [1037.5, 1033.4, 999.0],
        [1035.6, 1032.9, 997.0],
        [1037.0, 1031.5, 997.0],
        [1034.9, 1032.2, 995.0],
        [1036.3, 1030.8, 995.0],
    ]
}

/// The paper's weights a_ij (i receives from j) as edges.
pub fn paper_edges() -> Vec<EdgeSpec> {
    [
        (1, 2, 1.5),
        (1, 3, 1.5),
        (2, 1, 2.0),
        (3, 1, 2.0),
        (2, 4, 1.0),
        (3, 5, 1.0),
        (4, 2, 1.5),
        (5, 3, 1.5),
        (4, 5, 1.0),
        (5, 4, 1.0),
    ]
    .into_iter()
    .map(|(to, from, weight)| EdgeSpec { from, to, weight })
    .collect()
}

/// Spheres of the `paper-obstacles` preset. The paper gives neither positions nor sizes; these
/// sit on the straight-line path of the formation's centroid (heading 45°, level), 3 km and 8 km
/// ahead (≈ 77 s and 205 s at 39 m/s), radius 30 m and 60 m, static.
pub fn paper_obstacles() -> Vec<ObstacleSpec> {
    let p = paper_positions();
    let n = p.len() as f64;
    let c: [f64; 3] = std::array::from_fn(|k| p.iter().map(|q| q[k]).sum::<f64>() / n);
    let dir = [
        std::f64::consts::FRAC_1_SQRT_2,
        std::f64::consts::FRAC_1_SQRT_2,
        0.0,
    ];
    let at = |s: f64| -> [f64; 3] { std::array::from_fn(|k| ((c[k] + s * dir[k]) * 10.0).round() / 10.0) };
    vec![
        ObstacleSpec {
            center_m: at(3000.0),
            radius_m: 30.0,
            velocity_mps: [0.0; 3],
        },
        ObstacleSpec {
            center_m: at(8000.0),
            radius_m: 60.0,
            velocity_mps: [0.0; 3],
        },
    ]
}

// ---------------------------------------------------------------------------------------------
// Resolution and validation

/// A number for a message: plain when it reads well, else in exponent form (1e-300, 8e302).
fn short(x: f64) -> String {
    if x != 0.0 && x.is_finite() && !(1e-4..1e9).contains(&x.abs()) {
        let s = format!("{x:.3e}");
        let (mantissa, exponent) = s.split_once('e').expect("exponent form");
        let mantissa = mantissa.trim_end_matches('0').trim_end_matches('.');
        format!("{mantissa}e{exponent}")
    } else {
        format!("{x}")
    }
}

fn finite(key: &str, v: f64) -> std::result::Result<(), Invalid> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(invalid(key, format!("must be a finite number, got {v}")))
    }
}

fn positive(key: &str, v: f64) -> std::result::Result<(), Invalid> {
    finite(key, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be > 0, got {v}")))
    }
}

fn non_negative(key: &str, v: f64) -> std::result::Result<(), Invalid> {
    finite(key, v)?;
    if v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be ≥ 0, got {v}")))
    }
}

impl RunConfig {
    /// Expands presets into explicit lists and "from-offsets" into positions, so the resolved
    /// configuration can be written out and read back to the same run.
    pub fn resolve(mut self) -> std::result::Result<Self, Invalid> {
        let f = &mut self.formation;
        if let Some(s) = f.shape.take() {
            if f.preset.is_some() || f.offsets_m.is_some() {
                return Err(invalid(
                    "formation.shape",
                    "cannot be given together with formation.preset or formation.offsets_m; keep one",
                ));
            }
            if s.count == 0 || s.count > MAX_UAVS {
                return Err(invalid(
                    "formation.shape.count",
                    format!(
                        "must be in 1 ..= {MAX_UAVS} (the most UAVs a formation may have), got {}",
                        s.count
                    ),
                ));
            }
            if !(s.spacing_m.is_finite() && s.spacing_m > 0.0) {
                return Err(invalid(
                    "formation.shape.spacing_m",
                    format!("must be > 0, got {}", s.spacing_m),
                ));
            }
            f.offsets_m = Some(crate::model::formation::offsets(&s));
        }
        if let Some(t) = f.topology.take() {
            if f.preset.is_some() || f.edges.is_some() {
                return Err(invalid(
                    "formation.topology",
                    "cannot be given together with formation.preset or formation.edges; keep one",
                ));
            }
            if !(t.weight.is_finite() && t.weight > 0.0) {
                return Err(invalid(
                    "formation.topology.weight",
                    format!("must be > 0, got {}", t.weight),
                ));
            }
            if t.k == 0 {
                return Err(invalid("formation.topology.k", "must be ≥ 1"));
            }
            let offsets = f.offsets_m.as_ref().ok_or_else(|| {
                invalid(
                    "formation.topology",
                    "needs the offsets: give formation.shape or formation.offsets_m",
                )
            })?;
            f.edges = Some(crate::model::formation::edges(&t, offsets));
        }
        if let Some(p) = f.preset.take() {
            for (given, key) in [
                (f.offsets_m.is_some(), "formation.offsets_m"),
                (f.positions_m.is_some(), "formation.positions_m"),
                (f.edges.is_some(), "formation.edges"),
            ] {
                if given {
                    return Err(invalid(
                        key,
                        "cannot be given together with formation.preset; remove one of them",
                    ));
                }
            }
            f.offsets_m = Some(paper_offsets());
            f.positions_m = Some(Positions::List(paper_positions()));
            f.edges = Some(paper_edges());
            if p == Preset::PaperObstacles {
                if !self.obstacles.is_empty() {
                    return Err(invalid(
                        "obstacles",
                        "preset \"paper-obstacles\" places its own spheres; use preset \"paper\" to list your own",
                    ));
                }
                self.obstacles = paper_obstacles();
            }
        }
        let f = &mut self.formation;
        let offsets = f.offsets_m.clone().ok_or_else(|| {
            invalid(
                "formation",
                "give either preset = \"paper\" or offsets_m, positions_m and edges",
            )
        })?;
        if f.edges.is_none() {
            return Err(invalid(
                "formation",
                "edges is missing: list the communication edges { from, to, weight }",
            ));
        }
        if matches!(f.positions_m, None | Some(Positions::FromOffsets)) {
            let psi = f.initial_heading_deg.to_radians();
            let r = f.reference_m;
            let list = offsets.iter().map(|o| add3(r, rotate_offset(*o, psi))).collect();
            f.positions_m = Some(Positions::List(list));
        }
        Ok(self)
    }

    /// Checks every value; the first problem found is returned with its key.
    pub fn validate(&self) -> std::result::Result<(), Invalid> {
        match self.problems().into_iter().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// The first problem of each section (name, run, formation, iapf, obstacles, vehicle,
    /// metrics, output), up to [`ConfigError::MAX`]: the sections are checked independently, so
    /// a file with several mistakes hears of them at once.
    pub fn problems(&self) -> Vec<Invalid> {
        [
            self.validate_name(),
            self.validate_run(),
            self.validate_formation(),
            self.validate_iapf(),
            self.validate_obstacles(),
            self.validate_vehicle(),
            self.validate_metrics(),
            self.validate_links(),
            self.validate_wind(),
            self.validate_bank(),
            self.validate_output(),
        ]
        .into_iter()
        .filter_map(std::result::Result::err)
        .take(ConfigError::MAX)
        .collect()
    }

    /// The name: one folder name (the default output folder is `results/<name>-<time>/`).
    fn validate_name(&self) -> std::result::Result<(), Invalid> {
        let n = &self.name;
        let why = if n.is_empty() {
            "is empty"
        } else if n.len() > MAX_NAME_BYTES {
            "is too long"
        } else if n.contains(['/', '\\']) {
            "contains a path separator"
        } else if n.contains("..") {
            "contains \"..\""
        } else if n.chars().any(char::is_control) {
            "contains a control character (a newline, a tab, NUL…)"
        } else if n.trim() != n {
            "starts or ends with white space"
        } else {
            return Ok(());
        };
        Err(invalid(
            "name",
            format!(
                "{n:?} {why}: the name becomes one folder name (results/<name>-<time>/), so it is 1 to {MAX_NAME_BYTES} bytes \
                 without / or \\, \"..\", control characters or white space at its ends"
            ),
        ))
    }

    /// The horizon: positive times, a whole number of steps within [`MAX_STEPS`], rollouts.
    fn validate_run(&self) -> std::result::Result<(), Invalid> {
        let r = &self.run;
        positive("run.duration_s", r.duration_s)?;
        positive("run.dt_s", r.dt_s)?;
        let steps = r.duration_s / r.dt_s;
        if steps.round() > MAX_STEPS as f64 {
            // Blame the step when the same horizon at the default step would be within the limit.
            let default_dt = RunSection::default().dt_s;
            let (key, fix) = if r.duration_s / default_dt <= MAX_STEPS as f64 {
                (
                    "run.dt_s",
                    format!("make dt_s at least {} s", short(r.duration_s / MAX_STEPS as f64)),
                )
            } else {
                (
                    "run.duration_s",
                    format!("make duration_s at most {} s", short(r.dt_s * MAX_STEPS as f64)),
                )
            };
            return Err(invalid(
                key,
                format!(
                    "duration_s / dt_s = {} s / {} s = {} steps, more than the limit of {}: {fix}",
                    short(r.duration_s),
                    short(r.dt_s),
                    short(steps),
                    short(MAX_STEPS as f64)
                ),
            ));
        }
        if (steps - steps.round()).abs() > 1e-6 * steps.max(1.0) {
            return Err(invalid(
                "run.duration_s",
                format!(
                    "{} s is not a whole number of steps of {} s; make duration_s a multiple of dt_s",
                    r.duration_s, r.dt_s
                ),
            ));
        }
        if r.rollouts == 0 {
            return Err(invalid("run.rollouts", "must be ≥ 1"));
        }
        Ok(())
    }

    /// Positions, offsets (finite, distinct), edges (to existing UAVs, no self-loops or
    /// repeats, weights ≥ 0), the initial state, and a directed spanning tree unless allowed.
    fn validate_formation(&self) -> std::result::Result<(), Invalid> {
        let n = self.validate_positions()?;
        self.validate_edges(n)?;
        self.validate_initial_state()?;
        self.validate_connectivity(n)
    }

    /// Positions and offsets: one each per UAV, within [`MAX_UAVS`], finite, offsets distinct.
    /// Returns the number of UAVs.
    fn validate_positions(&self) -> std::result::Result<usize, Invalid> {
        let f = &self.formation;
        let offsets = f.offsets_m.as_deref().unwrap_or(&[]);
        let Some(Positions::List(positions)) = &f.positions_m else {
            return Err(invalid("formation.positions_m", "internal: not resolved"));
        };
        let n = positions.len();
        if n == 0 {
            return Err(invalid(
                "formation.positions_m",
                "the formation needs at least one UAV",
            ));
        }
        if n > MAX_UAVS {
            return Err(invalid(
                "formation.positions_m",
                format!("{n} UAVs is more than the limit of {MAX_UAVS}"),
            ));
        }
        if offsets.len() != n {
            return Err(invalid(
                "formation.offsets_m",
                format!(
                    "{} offsets for {n} UAVs (positions_m): give one offset per UAV",
                    offsets.len()
                ),
            ));
        }
        // Offsets and the reference first: "from-offsets" positions are made of them, and a
        // non-finite value should be reported where it was written.
        for (i, o) in offsets.iter().enumerate() {
            for v in o {
                finite(&format!("formation.offsets_m[{i}]"), *v)?;
            }
        }
        for v in f.reference_m {
            finite("formation.reference_m", v)?;
        }
        for (i, p) in positions.iter().enumerate() {
            for v in p {
                finite(&format!("formation.positions_m[{i}]"), *v)?;
            }
        }
        for i in 0..n {
            for j in 0..i {
                let d = norm3(sub3(offsets[i], offsets[j]));
                if d < 1e-9 {
                    return Err(invalid(
                        format!("formation.offsets_m[{i}]"),
                        format!(
                            "UAV {} has the same offset as UAV {}; every UAV needs its own place",
                            i + 1,
                            j + 1
                        ),
                    ));
                }
            }
        }
        Ok(n)
    }

    /// Edges between existing UAVs, no self-loops or repeats, weights ≥ 0.
    fn validate_edges(&self, n: usize) -> std::result::Result<(), Invalid> {
        let f = &self.formation;
        let edges = f.edges.as_deref().unwrap_or(&[]);
        let mut seen = std::collections::HashSet::new();
        for (e, edge) in edges.iter().enumerate() {
            for (end, v) in [("from", edge.from), ("to", edge.to)] {
                if v == 0 || v > n {
                    return Err(invalid(
                        format!("formation.edges[{e}].{end}"),
                        format!("UAV {v} does not exist; UAVs are numbered 1..={n}"),
                    ));
                }
            }
            if edge.from == edge.to {
                return Err(invalid(
                    format!("formation.edges[{e}]"),
                    format!("self-loop on UAV {}: a_ii must be 0", edge.to),
                ));
            }
            non_negative(&format!("formation.edges[{e}].weight"), edge.weight)?;
            if !seen.insert((edge.from, edge.to)) {
                return Err(invalid(
                    format!("formation.edges[{e}]"),
                    format!(
                        "edge {} → {} is listed twice; give each edge once",
                        edge.from, edge.to
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The initial speed, heading, pitch and reference point.
    fn validate_initial_state(&self) -> std::result::Result<(), Invalid> {
        let f = &self.formation;
        positive("formation.initial_speed_mps", f.initial_speed_mps)?;
        finite("formation.initial_heading_deg", f.initial_heading_deg)?;
        finite("formation.initial_pitch_deg", f.initial_pitch_deg)?;
        if f.initial_pitch_deg.abs() >= 90.0 {
            return Err(invalid(
                "formation.initial_pitch_deg",
                "must be strictly between -90 and 90 degrees",
            ));
        }
        Ok(())
    }

    /// A directed spanning tree over the edges of positive weight, unless allowed without.
    fn validate_connectivity(&self, n: usize) -> std::result::Result<(), Invalid> {
        let f = &self.formation;
        let edges = f.edges.as_deref().unwrap_or(&[]);
        if !f.allow_disconnected {
            let weighted: Vec<(usize, usize)> = edges
                .iter()
                .filter(|e| e.weight > 0.0)
                .map(|e| (e.from - 1, e.to - 1))
                .collect();
            if let Some((root, missed)) = crate::model::topology::least_reached(n, &weighted) {
                let names: Vec<String> = missed.iter().map(|u| format!("U{}", u + 1)).collect();
                return Err(invalid(
                    "formation.edges",
                    format!(
                        "the communication graph has no directed spanning tree, so consensus cannot hold the formation: \
                         what U{} knows (no UAV's information reaches more) never gets to {}, directly or through others \
                         (edges of weight 0 do not count), and no other UAV reaches every one; add edges into {}, \
                         or set formation.allow_disconnected = true to run it anyway",
                        root + 1,
                        names.join(", "),
                        if missed.len() == 1 { "it" } else { "them" }
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The inter-UAV field: d_min < r1 < r2 < d_max, gains, and k = "auto" solvable on every edge.
    fn validate_iapf(&self) -> std::result::Result<(), Invalid> {
        let f = &self.formation;
        let offsets = f.offsets_m.as_deref().unwrap_or(&[]);
        let edges = f.edges.as_deref().unwrap_or(&[]);
        let a = &self.iapf;
        for (k, v) in [
            ("iapf.d_min_m", a.d_min_m),
            ("iapf.r1_m", a.r1_m),
            ("iapf.r2_m", a.r2_m),
            ("iapf.d_max_m", a.d_max_m),
        ] {
            non_negative(k, v)?;
        }
        if !(a.d_min_m < a.r1_m && a.r1_m < a.r2_m && a.r2_m < a.d_max_m) {
            return Err(invalid(
                "iapf",
                format!(
                    "need d_min_m < r1_m < r2_m < d_max_m, got {} < {} < {} < {}",
                    a.d_min_m, a.r1_m, a.r2_m, a.d_max_m
                ),
            ));
        }
        positive("iapf.b", a.b)?;
        positive("iapf.c", a.c)?;
        match a.k {
            KSpec::Value(k) => non_negative("iapf.k", k)?,
            KSpec::Auto => {
                for (e, edge) in edges.iter().enumerate() {
                    // An edge naming no UAV is the formation section's problem, reported there.
                    let at = |u: usize| u.checked_sub(1).and_then(|i| offsets.get(i)).copied();
                    let (Some(to), Some(from)) = (at(edge.to), at(edge.from)) else {
                        continue;
                    };
                    let d = norm3(sub3(to, from));
                    if d <= a.d_min_m {
                        return Err(invalid(
                            format!("formation.edges[{e}]"),
                            format!(
                                "k = \"auto\": the desired length of edge {} → {} is {d:.3} m, not above d_min_m = {}; eq (11) has no balance there",
                                edge.from, edge.to, a.d_min_m
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The obstacle field and the listed spheres.
    fn validate_obstacles(&self) -> std::result::Result<(), Invalid> {
        let o = &self.obstacle_field;
        non_negative("obstacle_field.d_min_m", o.d_min_m)?;
        positive("obstacle_field.d_max_m", o.d_max_m)?;
        if o.d_min_m >= o.d_max_m {
            return Err(invalid(
                "obstacle_field",
                format!("need d_min_m < d_max_m, got {} ≥ {}", o.d_min_m, o.d_max_m),
            ));
        }
        positive("obstacle_field.b", o.b)?;
        positive("obstacle_field.c", o.c)?;
        for (i, ob) in self.obstacles.iter().enumerate() {
            for v in ob.center_m.iter().chain(&ob.velocity_mps) {
                finite(&format!("obstacles[{i}]"), *v)?;
            }
            non_negative(&format!("obstacles[{i}].radius_m"), ob.radius_m)?;
        }
        Ok(())
    }

    /// γ and the vehicle: speeds, lag (not shorter than the step), limits.
    fn validate_vehicle(&self) -> std::result::Result<(), Invalid> {
        positive("consensus.gamma", self.consensus.gamma)?;

        let u = &self.uav;
        positive("uav.v_min_mps", u.v_min_mps)?;
        positive("uav.v_max_mps", u.v_max_mps)?;
        if u.v_min_mps > u.v_max_mps {
            return Err(invalid(
                "uav.v_min_mps",
                format!("is above uav.v_max_mps ({} > {})", u.v_min_mps, u.v_max_mps),
            ));
        }
        positive("uav.tau_s", u.tau_s)?;
        positive("uav.a_t_max_mps2", u.a_t_max_mps2)?;
        positive("uav.a_n_max_mps2", u.a_n_max_mps2)?;
        positive("uav.theta_max_deg", u.theta_max_deg)?;
        if u.theta_max_deg >= 90.0 {
            return Err(invalid("uav.theta_max_deg", "must be below 90 degrees"));
        }
        positive("uav.v_sat_mps", u.v_sat_mps)?;
        if u.tau_s < self.run.dt_s {
            return Err(invalid(
                "uav.tau_s",
                format!(
                    "autopilot lag {} s is shorter than the step run.dt_s = {} s; the explicit step is unstable there",
                    u.tau_s, self.run.dt_s
                ),
            ));
        }
        Ok(())
    }

    /// The metric thresholds and the randomization: σ ≥ 0, a loss probability, random obstacles.
    fn validate_metrics(&self) -> std::result::Result<(), Invalid> {
        positive("metrics.collision_distance_m", self.metrics.collision_distance_m)?;
        non_negative("metrics.settle_s", self.metrics.settle_s)?;
        let r = &self.randomize;
        non_negative("randomize.initial_position_sigma_m", r.initial_position_sigma_m)?;
        non_negative("randomize.initial_speed_sigma_mps", r.initial_speed_sigma_mps)?;
        non_negative("randomize.initial_heading_sigma_deg", r.initial_heading_sigma_deg)?;
        non_negative(
            "randomize.neighbour_position_sigma_m",
            r.neighbour_position_sigma_m,
        )?;
        non_negative(
            "randomize.neighbour_velocity_sigma_mps",
            r.neighbour_velocity_sigma_mps,
        )?;
        finite("randomize.link_loss_probability", r.link_loss_probability)?;
        if !(0.0..=1.0).contains(&r.link_loss_probability) {
            return Err(invalid(
                "randomize.link_loss_probability",
                format!("must be in [0, 1], got {}", r.link_loss_probability),
            ));
        }
        non_negative("randomize.obstacle_center_sigma_m", r.obstacle_center_sigma_m)?;
        non_negative(
            "randomize.obstacle_velocity_sigma_mps",
            r.obstacle_velocity_sigma_mps,
        )?;
        if let Some(d) = r.min_initial_separation_m {
            non_negative("randomize.min_initial_separation_m", d)?;
        }
        self.validate_start_conditions()?;
        finite(
            "randomize.min_initial_obstacle_clearance_m",
            r.min_initial_obstacle_clearance_m,
        )?;
        let ro = &r.random_obstacles;
        non_negative("randomize.random_obstacles.radius_min_m", ro.radius_min_m)?;
        non_negative("randomize.random_obstacles.along_min_m", ro.along_min_m)?;
        non_negative(
            "randomize.random_obstacles.corridor_radius_m",
            ro.corridor_radius_m,
        )?;
        finite("randomize.random_obstacles.radius_max_m", ro.radius_max_m)?;
        finite("randomize.random_obstacles.along_max_m", ro.along_max_m)?;
        if ro.radius_max_m < ro.radius_min_m {
            return Err(invalid(
                "randomize.random_obstacles.radius_max_m",
                format!(
                    "must be ≥ radius_min_m = {}, got {}",
                    ro.radius_min_m, ro.radius_max_m
                ),
            ));
        }
        if ro.along_max_m < ro.along_min_m {
            return Err(invalid(
                "randomize.random_obstacles.along_max_m",
                format!(
                    "must be ≥ along_min_m = {}, got {}",
                    ro.along_min_m, ro.along_max_m
                ),
            ));
        }
        Ok(())
    }

    /// `[links]`: delays of whole steps within [`MAX_DELAY_STEPS`]; the own-state σ ≥ 0.
    fn validate_links(&self) -> std::result::Result<(), Invalid> {
        let r = &self.randomize;
        non_negative("randomize.own_position_sigma_m", r.own_position_sigma_m)?;
        non_negative("randomize.own_velocity_sigma_mps", r.own_velocity_sigma_mps)?;
        let l = &self.links;
        let dt = self.run.dt_s;
        let whole = |key: &str, v: f64| -> std::result::Result<u64, Invalid> {
            non_negative(key, v)?;
            let steps = v / dt;
            if (steps - steps.round()).abs() > 1e-6 * steps.max(1.0) {
                let lo = steps.floor() * dt;
                let hi = steps.ceil() * dt;
                return Err(invalid(
                    key,
                    format!(
                        "{v} s is not a whole number of steps of run.dt_s = {dt} s (messages arrive at steps); \
                         use {} or {} s",
                        short(lo),
                        short(hi)
                    ),
                ));
            }
            Ok(steps.round() as u64)
        };
        let base = whole("links.delay_s", l.delay_s)?;
        let mut most = base;
        if let Some(max) = l.delay_max_s {
            let m = whole("links.delay_max_s", max)?;
            if m < base {
                return Err(invalid(
                    "links.delay_max_s",
                    format!("must be ≥ links.delay_s = {} s, got {max} s", l.delay_s),
                ));
            }
            most = m;
        }
        let total = most + u64::from(l.delay_jitter_steps);
        if total > MAX_DELAY_STEPS {
            return Err(invalid(
                if l.delay_jitter_steps > 0 {
                    "links.delay_jitter_steps"
                } else if l.delay_max_s.is_some() {
                    "links.delay_max_s"
                } else {
                    "links.delay_s"
                },
                format!(
                    "a message may be {total} steps late, more than the limit of {MAX_DELAY_STEPS} steps \
                     ({} s at dt_s = {dt} s): every rollout keeps that many past states of each UAV; shorten the delay",
                    short(MAX_DELAY_STEPS as f64 * dt)
                ),
            ));
        }
        Ok(())
    }

    /// The keys the resolved TOML leaves out at their defaults ([`is_zero`], an all-default
    /// `[links]`), by section, with their values: sweepable like any other key.
    pub fn defaulted_keys(&self) -> Vec<(String, toml::Table)> {
        // Keys whose absence stands for a value derived from others are listed with that value.
        let mut links = toml::Table::try_from(&self.links).expect("serializes");
        links
            .entry("delay_max_s")
            .or_insert(toml::Value::Float(self.links.delay_s));
        let mut randomize = toml::Table::new();
        randomize.insert(
            "min_initial_separation_m".into(),
            toml::Value::Float(self.min_initial_separation_m()),
        );
        randomize.insert(
            "own_position_sigma_m".into(),
            toml::Value::Float(self.randomize.own_position_sigma_m),
        );
        randomize.insert(
            "own_velocity_sigma_mps".into(),
            toml::Value::Float(self.randomize.own_velocity_sigma_mps),
        );
        let mut uav = toml::Table::new();
        uav.insert(
            "model".into(),
            toml::Value::String(self.uav.model.as_str().into()),
        );
        let mut bank = toml::Table::try_from(&self.uav.bank_to_turn).expect("serializes");
        bank.entry("bank_max_deg")
            .or_insert(toml::Value::Float(self.bank_max_deg()));
        uav.insert("bank_to_turn".into(), toml::Value::Table(bank));
        let mut wind = toml::Table::try_from(&self.wind).expect("serializes");
        let floats = |v: [f64; 3]| toml::Value::Array(v.iter().map(|x| toml::Value::Float(*x)).collect());
        wind.entry("sigma_mps")
            .or_insert_with(|| floats(self.wind.gust_sigma().unwrap_or([0.0; 3])));
        wind.entry("length_m")
            .or_insert_with(|| floats(self.wind.gust_length()));
        vec![
            ("links".into(), links),
            ("randomize".into(), randomize),
            ("wind".into(), wind),
            ("uav".into(), uav),
        ]
    }

    /// The bank-to-turn vehicle's largest bank angle, degrees.
    pub fn bank_max_deg(&self) -> f64 {
        self.uav
            .bank_to_turn
            .bank_max_deg
            .unwrap_or_else(|| (self.uav.a_n_max_mps2 / G).atan().to_degrees())
    }

    /// `[uav.bank_to_turn]`: positive limits, a bank below 90°, loops no faster than the step.
    fn validate_bank(&self) -> std::result::Result<(), Invalid> {
        let b = &self.uav.bank_to_turn;
        if let Some(phi) = b.bank_max_deg {
            positive("uav.bank_to_turn.bank_max_deg", phi)?;
            if phi >= 90.0 {
                return Err(invalid(
                    "uav.bank_to_turn.bank_max_deg",
                    "must be below 90 degrees",
                ));
            }
        }
        positive("uav.bank_to_turn.roll_rate_max_dps", b.roll_rate_max_dps)?;
        for (key, v) in [
            ("uav.bank_to_turn.roll_time_constant_s", b.roll_time_constant_s),
            (
                "uav.bank_to_turn.heading_time_constant_s",
                b.heading_time_constant_s,
            ),
        ] {
            positive(key, v)?;
            if v < self.run.dt_s {
                return Err(invalid(
                    key,
                    format!(
                        "{v} s is shorter than the step run.dt_s = {} s; the explicit step is unstable there",
                        self.run.dt_s
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `[wind]`: finite values, σ ≥ 0, lengths > 0, a correlation in [0, 1].
    fn validate_wind(&self) -> std::result::Result<(), Invalid> {
        let w = &self.wind;
        for (c, v) in w.velocity_mps.iter().enumerate() {
            finite(&format!("wind.velocity_mps[{c}]"), *v)?;
        }
        non_negative("wind.speed_sigma_mps", w.speed_sigma_mps)?;
        non_negative("wind.direction_sigma_deg", w.direction_sigma_deg)?;
        if let Some(s) = w.sigma_mps {
            for (c, v) in s.iter().enumerate() {
                non_negative(&format!("wind.sigma_mps[{c}]"), *v)?;
            }
        }
        if let Some(l) = w.length_m {
            for (c, v) in l.iter().enumerate() {
                positive(&format!("wind.length_m[{c}]"), *v)?;
            }
        }
        finite("wind.gust_correlation", w.gust_correlation)?;
        if !(0.0..=1.0).contains(&w.gust_correlation) {
            return Err(invalid(
                "wind.gust_correlation",
                format!(
                    "must be in [0, 1] (1: one shared field, 0: independent per UAV), got {}",
                    w.gust_correlation
                ),
            ));
        }
        Ok(())
    }

    /// The most steps a message is late (base delay, the per-edge maximum, plus jitter).
    pub fn max_delay_steps(&self) -> u64 {
        let dt = self.run.dt_s;
        let most = self
            .links
            .delay_max_s
            .unwrap_or(self.links.delay_s)
            .max(self.links.delay_s);
        (most / dt).round() as u64 + u64::from(self.links.delay_jitter_steps)
    }

    /// Conditions on a rollout's start that no draw can meet, found before anything runs: the
    /// formation's own positions closer than the minimum separation with no position jitter to
    /// draw again, or a UAV within the minimum clearance of a listed obstacle that nothing moves.
    fn validate_start_conditions(&self) -> std::result::Result<(), Invalid> {
        let r = &self.randomize;
        let Some(Positions::List(p)) = &self.formation.positions_m else {
            return Ok(());
        };
        let d = self.min_initial_separation_m();
        if r.initial_position_sigma_m == 0.0 && d > 0.0 {
            for i in 0..p.len() {
                for j in i + 1..p.len() {
                    let dist = norm3(sub3(p[i], p[j]));
                    if dist < d {
                        return Err(invalid(
                            "randomize.min_initial_separation_m",
                            format!(
                                "UAVs {} and {} start {dist:.3} m apart, closer than {d} m, and there is no position jitter \
                                 to draw again; set randomize.min_initial_separation_m below {dist:.3} (absent it is \
                                 metrics.collision_distance_m; 0 turns it off), or space the formation",
                                i + 1,
                                j + 1
                            ),
                        ));
                    }
                }
            }
        }
        let moved = r.obstacle_center_sigma_m > 0.0;
        let c = r.min_initial_obstacle_clearance_m;
        if !moved && r.initial_position_sigma_m == 0.0 {
            for (k, o) in self.obstacles.iter().enumerate() {
                for (i, q) in p.iter().enumerate() {
                    let clear = norm3(sub3(*q, o.center_m)) - o.radius_m;
                    if clear < c {
                        return Err(invalid(
                            format!("obstacles[{k}]"),
                            format!(
                                "UAV {} starts {clear:.3} m from this obstacle's surface, less than \
                                 randomize.min_initial_obstacle_clearance_m = {c} m, and nothing is drawn again that could \
                                 move either; move the obstacle, or lower the clearance",
                                i + 1
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Traces.
    fn validate_output(&self) -> std::result::Result<(), Invalid> {
        if self.output.trace_every_steps == 0 {
            return Err(invalid("output.trace_every_steps", "must be ≥ 1"));
        }
        Ok(())
    }

    /// The separation every pair of UAVs starts at least at, m (0: no condition).
    pub fn min_initial_separation_m(&self) -> f64 {
        self.randomize
            .min_initial_separation_m
            .unwrap_or(self.metrics.collision_distance_m)
    }

    /// Number of steps of one rollout.
    pub fn steps(&self) -> u64 {
        (self.run.duration_s / self.run.dt_s).round() as u64
    }

    /// The resolved configuration as TOML (every default filled in).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a resolved configuration always serializes")
    }
}

/// Rotates a formation-frame offset (forward, left, up) into the ground frame by heading ψ.
pub fn rotate_offset(o: [f64; 3], psi: f64) -> [f64; 3] {
    let (s, c) = psi.sin_cos();
    [o[0] * c - o[1] * s, o[0] * s + o[1] * c, o[2]]
}

fn add3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn norm3(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER: &str = "name = \"t\"\n[formation]\npreset = \"paper\"\n";

    #[test]
    fn paper_preset_resolves_and_round_trips() {
        let cfg = parse(PAPER, "t.toml").unwrap();
        assert_eq!(cfg.formation.edges.as_ref().unwrap().len(), 10);
        let again = parse(&cfg.to_toml(), "resolved.toml").unwrap();
        assert_eq!(cfg, again);
    }

    #[test]
    fn unknown_key_is_named_with_a_suggestion_and_line() {
        let e = parse(
            "name = \"t\"\n[formation]\npreset = \"paper\"\n[iapf]\ndmin_m = 2.0\n",
            "x.toml",
        )
        .unwrap_err();
        assert_eq!(e.location.map(|l| l.0), Some(5), "{e}");
        assert!(
            e.message.contains("`dmin_m`") && e.message.contains("did you mean `d_min_m`"),
            "{e}"
        );
    }

    #[test]
    fn inconsistent_radii_point_at_the_section() {
        let e = parse(&format!("{PAPER}[iapf]\nr1_m = 5.0\n"), "x.toml").unwrap_err();
        assert_eq!(e.key.as_deref(), Some("iapf"));
        assert!(e.message.contains("d_min_m < r1_m < r2_m < d_max_m"), "{e}");
    }

    #[test]
    fn k_accepts_number_or_auto_only() {
        assert_eq!(
            parse(&format!("{PAPER}[iapf]\nk = \"auto\"\n"), "x")
                .unwrap()
                .iapf
                .k,
            KSpec::Auto
        );
        assert_eq!(
            parse(&format!("{PAPER}[iapf]\nk = 0.01\n"), "x").unwrap().iapf.k,
            KSpec::Value(0.01)
        );
        assert!(parse(&format!("{PAPER}[iapf]\nk = \"big\"\n"), "x").is_err());
    }

    #[test]
    fn nearest_finds_typos_only() {
        assert_eq!(nearest("gama", ["gamma", "beta"]), Some("gamma"));
        assert_eq!(nearest("zzzzzzzz", ["gamma"]), None);
    }

    #[test]
    fn paper_obstacles_lie_ahead_on_the_path() {
        let o = paper_obstacles();
        assert_eq!(o.len(), 2);
        // 45° heading: the centres advance equally in x and y.
        for s in &o {
            assert!((s.center_m[0] - 1036.26 - (s.center_m[1] - 1032.16)).abs() < 0.2);
        }
    }
}
