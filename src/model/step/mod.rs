//! One synchronous step of every UAV of one rollout, as named stages over flat `#[repr(C)]`
//! layouts. This is the CPU twin of `shaders/`: each stage file here has a WGSL file of the same
//! name and shape there (docs/model.md §2-7 and §9; `docs/model.md` explains each line).
//!
//! Stages, in order, all reading the state of the previous step:
//! 1. [`pair_terms`]: inter-UAV IAPF (9), NSB Jacobian rows (28), consensus (22);
//! 2. [`obstacle_terms`]: obstacle IAPF with the auxiliary term (12)-(15);
//! 3. [`fuse`]: saturation of V^t (17), NSB projection (24), commanded velocity;
//! 4. [`integrate`]: orders (32), autopilot lag, limits, semi-implicit Euler (section 7);
//! 5. [`metrics`]: separations, clearances, formation error, effort (section 9).

pub mod bank;
pub mod fuse;
pub mod integrate;
pub mod link;
pub mod metrics;
pub mod obstacle_terms;
pub mod pair_terms;
pub mod potential;
pub mod wind;
pub mod world;

use crate::model::config::ActiveSet;
use std::fmt::{Debug, Display};

/// The float type a step runs in: f32 (what GPUs run) or f64 (the reference).
pub trait Real:
    num_traits::Float + num_traits::FloatConst + Default + Debug + Display + Send + Sync + bytemuck::Pod + 'static
{
    /// "f32" or "f64".
    const NAME: &'static str;
    /// The same as a [`Precision`].
    const PRECISION: Precision;
    /// Converts from f64 (rounding to nearest for f32).
    fn of(x: f64) -> Self;
    /// Widens to f64.
    fn f64(self) -> f64;
    /// The next representable value towards +∞.
    fn next_up(self) -> Self;
    /// The next representable value towards −∞.
    fn next_down(self) -> Self;
}

impl Real for f32 {
    const NAME: &'static str = "f32";
    const PRECISION: Precision = Precision::F32;
    fn of(x: f64) -> Self {
        x as f32
    }
    fn f64(self) -> f64 {
        f64::from(self)
    }
    fn next_up(self) -> Self {
        f32::next_up(self)
    }
    fn next_down(self) -> Self {
        f32::next_down(self)
    }
}

impl Real for f64 {
    const NAME: &'static str = "f64";
    const PRECISION: Precision = Precision::F64;
    fn of(x: f64) -> Self {
        x
    }
    fn f64(self) -> f64 {
        self
    }
    fn next_up(self) -> Self {
        f64::next_up(self)
    }
    fn next_down(self) -> Self {
        f64::next_down(self)
    }
}

/// Float precision of a run.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Default, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Single precision, what GPUs run.
    F32,
    /// Double precision, the reference.
    #[default]
    F64,
}

impl Precision {
    /// "f32" or "f64".
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F64 => "f64",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Position and velocity of one UAV, m and m/s, ground frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UavState<R> {
    /// Position p_i.
    pub pos: [R; 3],
    /// Velocity v_i.
    pub vel: [R; 3],
}

/// Converts states of any precision to precision R.
pub fn to_precision<R: Real>(s: &[UavState<impl Real>]) -> Vec<UavState<R>> {
    s.iter()
        .map(|u| UavState {
            pos: u.pos.map(|x| R::of(x.f64())),
            vel: u.vel.map(|x| R::of(x.f64())),
        })
        .collect()
}

/// Per-edge constants of edge j → i (stored in the receiver's CSR row).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EdgeParams<R> {
    /// a_ij.
    pub weight: R,
    /// k_ij of eq (9), 1/s.
    pub k: R,
    /// off_i − off_j in the ground frame, m: the desired p_i − p_j.
    pub rel_offset: [R; 3],
}

/// A sphere with constant velocity: centre(t) = center + vel · t.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Obstacle<R> {
    /// Centre at t = 0, m.
    pub center: [R; 3],
    /// Radius, m.
    pub radius: R,
    /// Velocity w_o, m/s.
    pub vel: [R; 3],
}

/// What stages 1-2 hand to stage 3 for one UAV.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Terms<R> {
    /// Σ V_ij + Σ V_io before saturation, m/s.
    pub vt: [R; 3],
    /// NSB task Jacobian P_i over the active set.
    pub p: [R; 3],
    /// Consensus acceleration a^f_i, m/s².
    pub af: [R; 3],
}

// SAFETY: each layout is `#[repr(C)]` and made only of `R` fields (f32 or f64, both `Pod`), so it
// has no padding, every bit pattern is valid, and it is `Copy + 'static`. bytemuck's derive
// cannot see through the generic parameter, hence the manual impls for the two precisions.
macro_rules! pod_layouts {
    ($($t:ident),*) => {$(
        #[allow(unsafe_code)]
        unsafe impl bytemuck::Zeroable for $t<f32> {}
        #[allow(unsafe_code)]
        unsafe impl bytemuck::Pod for $t<f32> {}
        #[allow(unsafe_code)]
        unsafe impl bytemuck::Zeroable for $t<f64> {}
        #[allow(unsafe_code)]
        unsafe impl bytemuck::Pod for $t<f64> {}
    )*};
}
pod_layouts!(UavState, EdgeParams, Obstacle, Terms);
pod_layouts!(UavAcc);
use metrics::UavAcc;

/// Scalar parameters of the step, in the run's precision (docs/model.md §2-7).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Params<R> {
    /// Step, s.
    pub dt: R,
    /// Inter-UAV d_min, r1, r2, d_max, m.
    pub d_min: R,
    /// Deadband lower edge, m.
    pub r1: R,
    /// Deadband upper edge, m.
    pub r2: R,
    /// Range of the inter-UAV field, m.
    pub d_max: R,
    /// b / c of eq (9), m/s.
    pub b_over_c: R,
    /// c, m.
    pub c: R,
    /// Obstacle d_min,o and d_max,o (surface distances), m.
    pub od_min: R,
    /// Obstacle field range, m.
    pub od_max: R,
    /// b_o / c_o, m/s.
    pub ob_over_c: R,
    /// c_o, m.
    pub oc: R,
    /// Consensus velocity gain γ.
    pub gamma: R,
    /// Autopilot time constant τ, s.
    pub tau: R,
    /// Saturation speed, m/s.
    pub v_sat: R,
    /// Speed band, m/s.
    pub v_min: R,
    /// Speed band, m/s.
    pub v_max: R,
    /// Flight-path angle limit, rad.
    pub theta_max: R,
    /// Tangential and normal acceleration limits, m/s².
    pub a_t_max: R,
    /// Normal acceleration limit, m/s².
    pub a_n_max: R,
    /// Collision distance, m.
    pub collision_distance: R,
    /// σ of received neighbour positions (measurement noise), m.
    pub link_pos_sigma: R,
    /// σ of received neighbour velocities, m/s.
    pub link_vel_sigma: R,
}

#[allow(unsafe_code)]
// SAFETY: as for the layouts above: `#[repr(C)]`, only `R` fields.
unsafe impl bytemuck::Zeroable for Params<f32> {}
#[allow(unsafe_code)]
unsafe impl bytemuck::Pod for Params<f32> {}

/// The behaviour switches of docs/model.md (the readings a sweep compares).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Switches {
    /// Inter-UAV IAPF (9) on.
    pub iapf: bool,
    /// Auxiliary obstacle term (13) on.
    pub aux: bool,
    /// NSB projection on (off: plain sum).
    pub nsb: bool,
    /// NSB active set.
    pub active_set: ActiveSet,
}

// ---------------------------------------------------------------------------------------------
// 3-vector helpers, kept as free functions so the WGSL twin reads the same.

/// a + b.
#[inline(always)]
pub fn add<R: Real>(a: [R; 3], b: [R; 3]) -> [R; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
/// a − b.
#[inline(always)]
pub fn sub<R: Real>(a: [R; 3], b: [R; 3]) -> [R; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
/// s · a.
#[inline(always)]
pub fn scale<R: Real>(a: [R; 3], s: R) -> [R; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
/// a · b.
#[inline(always)]
pub fn dot<R: Real>(a: [R; 3], b: [R; 3]) -> R {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
/// ‖a‖.
#[inline(always)]
pub fn norm<R: Real>(a: [R; 3]) -> R {
    dot(a, a).sqrt()
}
/// True when every component is finite.
#[inline(always)]
pub fn is_finite3<R: Real>(a: [R; 3]) -> bool {
    a[0].is_finite() && a[1].is_finite() && a[2].is_finite()
}

/// The model's finite range (docs/model.md §9): a rollout whose positions or velocities leave
/// ±`f32::MAX` (or become NaN) is non-finite, in f64 as in f32, so both precisions stop the same
/// rollouts.
pub const FINITE_LIMIT: f64 = f32::MAX as f64;

/// True when every component is within the model's finite range ([`FINITE_LIMIT`]; false for
/// NaN).
#[inline(always)]
pub fn in_range3<R: Real>(a: [R; 3]) -> bool {
    let lim = R::of(FINITE_LIMIT);
    a[0].abs() <= lim && a[1].abs() <= lim && a[2].abs() <= lim
}

/// True when every UAV of `s` is within the finite range.
pub fn states_in_range<R: Real>(s: &[UavState<R>]) -> bool {
    s.iter().all(|u| in_range3(u.pos) && in_range3(u.vel))
}

/// The communication graph in CSR form by receiver: row i lists the edges j → i.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Graph<R> {
    /// Number of UAVs.
    pub n: usize,
    /// Row i is `row_start[i]..row_start[i + 1]`.
    pub row_start: Vec<u32>,
    /// Sender j of each edge.
    pub src: Vec<u32>,
    /// Constants of each edge.
    pub edge: Vec<EdgeParams<R>>,
}

impl<R> Graph<R> {
    /// Edge indices of the edges received by UAV i.
    #[inline(always)]
    pub fn row(&self, i: usize) -> std::ops::Range<usize> {
        self.row_start[i] as usize..self.row_start[i + 1] as usize
    }
}
