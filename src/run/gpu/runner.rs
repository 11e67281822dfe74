//! The wgpu runner: device, pipeline and bind-group layout built once per run and reused for
//! every batch; buffers per batch; steps dispatched in chunks (no dispatch runs long enough to
//! trip a watchdog, and traces are sampled between chunks); only accumulators (and the traced
//! rollouts' states) are read back. Results go into the same records as the CPU backend's.

use std::ops::Range;

use bytemuck::Pod;
use wgpu::util::DeviceExt;

use super::KernelLayout;
use super::layout::{
    Dispatch, LOCAL_UAVS, ROLLOUT_WG_SIZE, RolloutAcc, STATUS_NONFINITE, SW_HISTORY, SW_LINK, SW_SWEEP,
    SW_WORLD, SWEEP_ABOVE_UAVS, SWEEP_MAX_STEPS, WORKGROUP_MAX_UAVS, WorldParams, switch_bits, trace_words,
};
use crate::data::records::Backend;
use crate::data::records::{RolloutResult, Status, Trace};
use crate::model::plan::{Model, Plan};
use crate::model::step::metrics::{EventCounts, RolloutAcc as CpuAcc, UavAcc, observe};
use crate::model::step::to_precision;
use crate::model::step::{Obstacle, Terms, UavState, in_range3};
use crate::run::record::{Outcome, finish, sample};

/// Agent-steps of a batch's first dispatch (about 0.1-1 s on lavapipe, milliseconds on a
/// discrete GPU).
const AGENT_STEPS_PER_DISPATCH: u64 = 4_000_000;
/// On a hardware adapter, dispatches grow (at most 8× at a time) while they finish faster than
/// this, seconds: long enough that the per-dispatch readback is noise, short enough for progress
/// and far from any watchdog (Windows' is 2 s).
const DISPATCH_TARGET_S: f64 = 0.1;
/// Largest trace buffer (bytes); long chunks with many traced rollouts are shortened to fit.
const TRACE_BUFFER_BYTES: u64 = 64 << 20;
/// Set to make the runner fail on purpose (tests of the CPU fallback): `batch:K` fails the
/// K-th GPU call (0-based) of the process, any other value fails opening the device.
pub const FAIL_ENV: &str = "FMC_GPU_FAIL";

/// The GPU call [`FAIL_ENV`] asks to fail, if it asks for one.
fn fail_at_batch() -> Option<u64> {
    std::env::var(FAIL_ENV)
        .ok()?
        .strip_prefix("batch:")?
        .trim()
        .parse()
        .ok()
}

/// Why the GPU path could not run (the caller falls back to the CPU).
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter, or none that fits the request.
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
    /// Device creation, validation, out-of-memory or a lost device.
    #[error("GPU failure: {0}")]
    Device(String),
}

/// Description of the adapter that ran, for the output line and metadata.
#[derive(Clone, Debug)]
pub struct AdapterDesc {
    /// Adapter name.
    pub name: String,
    /// Driver and its version.
    pub driver: String,
    /// Backend API (Vulkan, Metal, Dx12).
    pub api: String,
    /// Whether it is a software rasterizer (lavapipe, WARP).
    pub software: bool,
}

/// A device with the step pipeline, built once.
#[derive(Debug)]
pub struct GpuContext {
    device: wgpu::Device,
    queue: wgpu::Queue,
    bind_layout: wgpu::BindGroupLayout,
    /// The kernels compiled so far, by (layout, workgroup size, specialization), on first use.
    pipelines: std::sync::Mutex<Vec<(PipelineKey, wgpu::ComputePipeline)>>,
    /// The counters of `fmc bench --op-counts` ([`GpuContext::count_ops`]).
    ops: OpCounting,
    /// Run kernels rewritten to count what they execute ([`super::ops`]; off by default, and
    /// slow: every counted operation is also an atomic add).
    pub count_ops: bool,
    /// Combine the per-UAV kernel's metric parts with subgroup operations (on where the device
    /// has `Features::SUBGROUP` and [`NO_SUBGROUPS_ENV`] is unset; tests turn it either way on
    /// such a device).
    pub subgroups: bool,
    pipeline_layout: wgpu::PipelineLayout,
    /// Compile each point's kernels with its UAV and obstacle counts as constants (on by
    /// default; [`GENERIC_ENV`] or tests turn it off for the kernel that reads them from
    /// `dispatch`).
    pub specialize: bool,
    /// Keep naga's bounds checks on every array access (off by default, where the host has
    /// proven every index in bounds, [`unchecked_module`]; [`CHECKED_ENV`] or tests turn them
    /// on).
    pub bounds_checks: bool,
    /// The kernel layout to run (None: [`auto_layout`] of the formation size).
    pub layout: Option<KernelLayout>,
    /// The adapter in use.
    pub adapter: AdapterDesc,
    /// Agent-steps of a batch's first dispatch (chunk length = this / (rollouts × UAVs)).
    pub agent_steps_per_dispatch: u64,
    /// Grow later dispatches towards [`DISPATCH_TARGET_S`]: on by default on a hardware adapter,
    /// off on a software one (whose loop budget bounds them anyway); tests set it either way.
    pub grow_dispatches: bool,
    /// On a software adapter, keep dispatches short enough for its loop limit (tests turn this
    /// off to see the after-the-fact check catch a cut-short invocation).
    pub software_step_cap: bool,
    /// Largest buffer one binding may hold, bytes (the adapter's limit; tests lower it to see
    /// batches split).
    pub max_binding_bytes: u64,
    /// Workgroups a dispatch may have in one dimension (the device's limit; tests lower it to
    /// exercise the 2-D grid).
    pub workgroups_per_dimension: u32,
    /// Let the per-UAV kernel find large formations' pairs by its sweep (on by default;
    /// [`ALL_PAIRS_ENV`] or tests turn it off, to compare with every pair).
    pub sweep: bool,
    /// The direction the sweep sorts along, as `layout::sweep_direction_code` packs it (None:
    /// [`sweep_direction`] chooses; tests force one).
    pub sweep_dir: Option<u32>,
    /// The device's workgroup memory, bytes (the sweep's sort needs room: `layout::workgroup_bytes`).
    pub workgroup_bytes: u64,
    /// Dispatches whose metrics the sweep found (tests hold that it ran).
    pub swept_dispatches: std::sync::atomic::AtomicU64,
    /// Dispatches submitted so far (for `fmc bench`).
    pub dispatches: std::sync::atomic::AtomicU64,
    /// Bytes copied back from the device (tests hold the bytes read per dispatch constant).
    pub bytes_read: std::sync::atomic::AtomicU64,
    /// The timestamp queries of a dispatch, where the adapter has `TIMESTAMP_QUERY`.
    pub timestamps: Option<Timestamps>,
    /// Nanoseconds the kernels ran, from the timestamps (0 without them).
    pub kernel_ns: std::sync::atomic::AtomicU64,
    /// GPU calls ([`GpuContext::run_batch`]) so far.
    calls: std::sync::atomic::AtomicU64,
    /// The call that fails on purpose ([`FAIL_ENV`]).
    fail_at: Option<u64>,
}

fn dev_err(e: impl std::fmt::Display) -> GpuError {
    GpuError::Device(e.to_string())
}

/// Opens an adapter: `WGPU_ADAPTER_NAME` picks by name; otherwise the first hardware adapter,
/// or (when `allow_software`) a software one such as lavapipe.
pub fn open_device(allow_software: bool) -> Result<(wgpu::Device, wgpu::Queue, AdapterDesc), GpuError> {
    if std::env::var_os(FAIL_ENV).is_some() && fail_at_batch().is_none() {
        return Err(GpuError::Device(format!("{FAIL_ENV} is set: failing on purpose")));
    }
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    let wanted = std::env::var("WGPU_ADAPTER_NAME").ok().map(|s| s.to_lowercase());
    let mut candidates: Vec<wgpu::Adapter> = adapters
        .into_iter()
        .filter(|a| {
            let info = a.get_info();
            let software = info.device_type == wgpu::DeviceType::Cpu;
            match &wanted {
                Some(w) => info.name.to_lowercase().contains(w),
                None => allow_software || !software,
            }
        })
        .collect();
    candidates.sort_by_key(|a| match a.get_info().device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    });
    let Some(adapter) = candidates.into_iter().next() else {
        return Err(GpuError::NoAdapter(match wanted {
            Some(w) => format!("none named like {w:?} (WGPU_ADAPTER_NAME)"),
            None if allow_software => "no Vulkan, Metal or DX12 adapter found".into(),
            None => "no hardware Vulkan, Metal or DX12 adapter found".into(),
        }));
    };
    let info = adapter.get_info();
    let desc = AdapterDesc {
        name: info.name.clone(),
        driver: format!("{} {}", info.driver, info.driver_info).trim().to_string(),
        api: format!("{:?}", info.backend),
        software: info.device_type == wgpu::DeviceType::Cpu,
    };
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("fmc"),
        // Timestamps time the kernel alone where the adapter has them (fmc bench, dispatch size).
        // Subgroup operations combine the per-UAV kernel's metric parts where it has them.
        required_features: adapter.features() & (wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::SUBGROUP),
        required_limits: adapter.limits(),
        ..Default::default()
    }))
    .map_err(dev_err)?;
    Ok((device, queue, desc))
}

impl GpuContext {
    /// Opens a device and compiles the step kernel.
    pub fn new(allow_software: bool) -> Result<Self, GpuError> {
        let (device, queue, adapter) = open_device(allow_software)?;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let bind_layout = step_bind_layout(&device);
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("step"),
            bind_group_layouts: &[Some(&bind_layout)],
            immediate_size: 0,
        });
        // The generic per-rollout kernel, compiled now so that a broken shader fails here.
        let generic = PipelineKey {
            layout: KernelLayout::Rollout,
            wg: 0,
            sweep_slots: 1,
            spec: None,
            graph: None,
            bounds_checks: true,
            count_ops: false,
            subgroups: false,
        };
        let (first, _) = step_pipeline(&device, &pipeline_layout, &generic).map_err(dev_err)?;
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(dev_err(e));
        }
        let limits = device.limits();
        let timestamps = Timestamps::new(&device);
        let max_binding_bytes = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
        let hardware = !adapter.software;
        let ops = OpCounting::new(&device, &bind_layout);
        let subgroups = device.features().contains(wgpu::Features::SUBGROUP)
            && std::env::var_os(NO_SUBGROUPS_ENV).is_none();
        Ok(Self {
            max_binding_bytes,
            device,
            queue,
            bind_layout,
            pipelines: std::sync::Mutex::new(vec![(generic, first)]),
            ops,
            count_ops: false,
            subgroups,
            pipeline_layout,
            specialize: std::env::var_os(GENERIC_ENV).is_none(),
            bounds_checks: std::env::var_os(CHECKED_ENV).is_some(),
            layout: None,
            adapter,
            agent_steps_per_dispatch: AGENT_STEPS_PER_DISPATCH,
            grow_dispatches: hardware,
            software_step_cap: true,
            workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            sweep: std::env::var_os(ALL_PAIRS_ENV).is_none(),
            sweep_dir: None,
            workgroup_bytes: u64::from(limits.max_compute_workgroup_storage_size),
            swept_dispatches: std::sync::atomic::AtomicU64::new(0),
            timestamps,
            kernel_ns: std::sync::atomic::AtomicU64::new(0),
            dispatches: std::sync::atomic::AtomicU64::new(0),
            bytes_read: std::sync::atomic::AtomicU64::new(0),
            calls: std::sync::atomic::AtomicU64::new(0),
            fail_at: fail_at_batch(),
        })
    }

    /// The compiled kernel of `layout` for `n` UAVs: the per-UAV one at its fitted workgroup size
    /// ([`super::layout::wg_size_for`]), compiled on first use.
    fn pipeline(
        &self,
        layout: KernelLayout,
        n: usize,
        m: usize,
        world: u32,
        graph: &[u32],
    ) -> Result<wgpu::ComputePipeline, GpuError> {
        let wg = match layout {
            KernelLayout::Rollout => 0,
            KernelLayout::Workgroup => super::layout::wg_size_for(n),
        };
        // The edge list as constants where they fold into private-array indices: the per-rollout
        // kernel with the state in private arrays (the per-UAV kernel indexes by invocation).
        let graph = (self.specialize
            && layout == KernelLayout::Rollout
            && n <= LOCAL_UAVS as usize
            && graph.len() <= super::layout::MAX_GRAPH_CONSTANTS)
            .then(|| graph.to_vec());
        let key = PipelineKey {
            layout,
            wg,
            sweep_slots: self.sweep_slots(wg),
            spec: self.specialize.then_some((n as u32, m as u32, world)),
            graph,
            bounds_checks: self.bounds_checks,
            count_ops: self.count_ops,
            subgroups: self.subgroups && layout == KernelLayout::Workgroup,
        };
        let mut cache = self.pipelines.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, p)) = cache.iter().find(|(k, _)| *k == key) {
            return Ok(p.clone());
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let pipeline_layout = if key.count_ops {
            &self.ops.pipeline_layout
        } else {
            &self.pipeline_layout
        };
        let compiled = step_pipeline(&self.device, pipeline_layout, &key);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(dev_err(e));
        }
        let (p, counters) = compiled.map_err(dev_err)?;
        if let Some(c) = counters {
            let mut names = self.ops.names.lock().unwrap_or_else(|e| e.into_inner());
            // One set of names for the counters' buffer: every instrumented kernel of a context
            // adds to it; a kernel with other slots resets it (one kernel's counts at a time).
            if *names != c.names {
                *names = c.names;
                self.queue
                    .write_buffer(&self.ops.buffer, 0, &[0u8; 4 * super::ops::MAX_COUNTERS]);
            }
        }
        cache.push((key, p.clone()));
        Ok(p)
    }

    /// The per-UAV kernel's sort slots at workgroup size `wg`: [`super::layout::sweep_slots`]
    /// where the device's workgroup memory holds them with the rest, else 1 (no sweep).
    fn sweep_slots(&self, wg: u32) -> u32 {
        let slots = super::layout::sweep_slots(wg.max(32));
        if super::layout::workgroup_bytes(wg.max(32), slots) <= self.workgroup_bytes {
            slots
        } else {
            1
        }
    }

    /// Whether a batch of `plan` in `layout` finds its pairs by the sweep: above
    /// [`SWEEP_ABOVE_UAVS`] UAVs with fewer than [`SWEEP_MAX_STEPS`] steps (its flags' step
    /// stamps), in the per-UAV kernel where the workgroup memory has room for the sort; otherwise
    /// every pair.
    pub fn sweeps(&self, plan: &Plan, layout: KernelLayout) -> bool {
        self.sweep
            && plan.n > SWEEP_ABOVE_UAVS
            && plan.steps < SWEEP_MAX_STEPS
            && (layout == KernelLayout::Rollout
                || self.sweep_slots(super::layout::wg_size_for(plan.n)) as usize >= plan.n)
    }

    /// Zeroes the operation counters ([`GpuContext::count_ops`]).
    pub fn reset_op_counts(&self) {
        self.queue
            .write_buffer(&self.ops.buffer, 0, &[0u8; 4 * super::ops::MAX_COUNTERS]);
    }

    /// The operations the instrumented kernels executed since the last reset, by name
    /// ([`super::ops`]).
    pub fn op_counts(&self) -> Result<Vec<(String, u64)>, GpuError> {
        let names = self.ops.names.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let words: Vec<u32> = self.read(&self.ops.buffer, 0, super::ops::MAX_COUNTERS)?;
        if words.iter().any(|&w| w >= 1 << 31) {
            return Err(GpuError::Device(
                "an operation counter is near its 32-bit limit: count fewer rollouts or steps".into(),
            ));
        }
        Ok(names
            .into_iter()
            .zip(words)
            .map(|(n, w)| (n, u64::from(w)))
            .collect())
    }

    /// How many of the kernels compiled so far have their formation's graph as constants.
    pub fn kernels_with_graph_constants(&self) -> usize {
        let cache = self.pipelines.lock().unwrap_or_else(|e| e.into_inner());
        cache.iter().filter(|(k, _)| k.graph.is_some()).count()
    }

    /// The kernel layout that runs a formation of `n` UAVs.
    pub fn layout_for(&self, n: usize) -> KernelLayout {
        self.layout
            .unwrap_or_else(|| auto_layout(n, self.adapter.software))
    }

    fn storage<T: Pod>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        // Bindings cannot be empty: pad with one zeroed element.
        let pad = [T::zeroed()];
        let contents: &[u8] = if data.is_empty() {
            bytemuck::cast_slice(&pad)
        } else {
            bytemuck::cast_slice(data)
        };
        self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        })
    }

    fn read<T: Pod>(&self, src: &wgpu::Buffer, offset: u64, count: usize) -> Result<Vec<T>, GpuError> {
        let size = (count * std::mem::size_of::<T>()) as u64;
        if size == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(src, offset, &staging, 0, size);
        self.queue.submit([enc.finish()]);
        self.bytes_read
            .fetch_add(size, std::sync::atomic::Ordering::Relaxed);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(dev_err)?;
        rx.recv().map_err(dev_err)?.map_err(dev_err)?;
        let out = bytemuck::cast_slice::<u8, T>(&slice.get_mapped_range().map_err(dev_err)?).to_vec();
        staging.unmap();
        Ok(out)
    }

    /// Runs rollouts `range` of point `point` on the GPU, in f32, in as many batches as the
    /// adapter's buffer limits need ([`GpuContext::rollouts_per_batch`]).
    pub fn run_batch(
        &self,
        plan: &Plan,
        point: u32,
        range: Range<u32>,
    ) -> Result<Vec<RolloutResult>, GpuError> {
        let call = self.calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        if self.fail_at == Some(call) {
            return Err(GpuError::Device(format!(
                "{FAIL_ENV}=batch:{call}: GPU call {call} fails on purpose"
            )));
        }
        self.check_layout(plan)?;
        let mut out = Vec::with_capacity(range.len());
        for batch in batches(range, self.rollouts_per_batch(plan)?) {
            out.extend(self.run_inner(plan, point, batch, None)?.0);
        }
        Ok(out)
    }

    /// The workgroup kernel holds at most [`WORKGROUP_MAX_UAVS`] UAVs (its per-invocation
    /// arrays); `auto` never picks it above, a forced choice is an error.
    fn check_layout(&self, plan: &Plan) -> Result<(), GpuError> {
        if self.layout_for(plan.n) == KernelLayout::Workgroup && plan.n > WORKGROUP_MAX_UAVS {
            return Err(GpuError::Device(format!(
                "the workgroup kernel runs at most {WORKGROUP_MAX_UAVS} UAVs and this formation has {}; \
                 use --gpu-kernel auto or rollout",
                plan.n
            )));
        }
        Ok(())
    }

    /// Most rollouts of `plan` one batch may hold: every buffer of a batch (the largest per
    /// rollout is the event-flag scratch, n(n−1)/2 + n·m + 3n words) must fit the adapter's
    /// largest storage binding ([`GpuContext::max_binding_bytes`]).
    pub fn rollouts_per_batch(&self, plan: &Plan) -> Result<u32, GpuError> {
        let n = plan.n as u64;
        let m = plan.obstacles_per_rollout() as u64;
        let scratch = 4 * scratch_stride(plan.n, plan.obstacles_per_rollout()) as u64;
        let world = WorldParams::of(&plan.model::<f32>());
        let per_rollout = [
            scratch,
            4 * u64::from(world.mem_stride),
            4 * u64::from(world.env_stride),
            (std::mem::size_of::<Terms<f32>>() as u64) * n,
            (std::mem::size_of::<UavState<f32>>() as u64) * n,
            (std::mem::size_of::<Obstacle<f32>>() as u64) * m,
            std::mem::size_of::<RolloutAcc>() as u64,
        ]
        .into_iter()
        .max()
        .unwrap_or(1)
        .max(1);
        let per = self.max_binding_bytes / per_rollout;
        if per == 0 {
            return Err(GpuError::Device(format!(
                "one rollout of {n} UAVs needs {per_rollout} bytes in one buffer; the adapter binds at most {}",
                self.max_binding_bytes
            )));
        }
        Ok(per.min(u64::from(u32::MAX)) as u32)
    }

    /// Steps the given initial states (rollout after rollout, n each) over the plan's horizon and
    /// returns the final states: the per-step comparison with the CPU twin uses this.
    pub fn run_from_states(
        &self,
        plan: &Plan,
        init: &[UavState<f32>],
    ) -> Result<Vec<UavState<f32>>, GpuError> {
        self.check_layout(plan)?;
        let n = plan.n.max(1);
        let count = (init.len() / n) as u32;
        let mut out = Vec::with_capacity(init.len());
        for batch in batches(0..count, self.rollouts_per_batch(plan)?) {
            let part = &init[batch.start as usize * n..batch.end as usize * n];
            out.extend(self.run_inner(plan, 0, batch, Some(part))?.1);
        }
        Ok(out)
    }

    /// One batch on the device: its rollouts prepared on the host, uploaded, stepped to the
    /// horizon in dispatches, and read back into records (and, for `init`, the final states).
    fn run_inner(
        &self,
        plan: &Plan,
        point: u32,
        range: Range<u32>,
        init: Option<&[UavState<f32>]>,
    ) -> Result<(Vec<RolloutResult>, Vec<UavState<f32>>), GpuError> {
        let model = plan.model::<f32>();
        let layout = self.layout_for(plan.n);
        let mut host = HostBatch::prepare(plan, &model, point, range, init);
        // The sweep's direction (docs/gpu.md): chosen from the batch's first rollout at its
        // start, unless a test forces one; what its scans visit there bounds the per-rollout
        // kernel's dispatches on a software adapter.
        let first = plan.n.min(host.states.len());
        let (states0, mins0) = (&host.states[..first], &host.uacc[..first]);
        let reach = model.params.collision_distance.max(model.params.d_min);
        let sweep = self.sweeps(plan, layout).then(|| {
            let code = self
                .sweep_dir
                .unwrap_or_else(|| sweep_direction(states0, mins0, reach));
            (code, sweep_norm(code))
        });
        let visits = sweep.map(|(code, _)| within_reach_along(states0, mins0, reach, code));
        let chunking = self.chunking(plan, host.rollouts.len(), host.traced, layout, visits);
        let template = dispatch_template(plan, &model, point, &host, &chunking, sweep);
        if let (Some((code, _)), KernelLayout::Rollout) = (sweep, layout) {
            host.presort(plan, code);
        }
        let dev = self.upload(&model, &host, layout, &chunking)?;
        self.step_to_horizon(plan, point, &mut host, &dev, layout, chunking, template)?;
        let (out, finals) = self.results(plan, point, host, &dev, layout, init.is_some())?;
        let finals = match layout {
            KernelLayout::Rollout if !finals.is_empty() => transpose(&finals, plan.n, finals.len() / plan.n),
            _ => finals,
        };
        Ok((out, finals))
    }

    /// How the batch's steps are cut into dispatches: the first from the work per dispatch,
    /// never beyond the software loop budget, the trace buffer or the horizon; growing on a
    /// hardware adapter ([`GpuContext::step_to_horizon`]).
    fn chunking(
        &self,
        plan: &Plan,
        count: usize,
        traced: usize,
        layout: KernelLayout,
        visits: Option<u64>,
    ) -> Chunking {
        let n = plan.n;
        let every = u64::from(plan.config.output.trace_every_steps).max(1);
        let words = trace_words(n);
        let mut cap = plan.steps.max(1);
        if self.adapter.software && self.software_step_cap {
            cap = cap.min(software_step_cap(
                plan,
                plan.obstacles_per_rollout(),
                layout,
                visits,
            ));
        }
        if traced > 0 {
            let max_samples =
                (TRACE_BUFFER_BYTES.min(self.max_binding_bytes) / 4 / (traced * words) as u64).max(1);
            cap = cap.min(max_samples * every).max(1);
        }
        let first = (self.agent_steps_per_dispatch.max(1) / (count as u64 * n as u64).max(1))
            .max(1)
            .min(cap);
        // The trace buffer holds the samples of the longest chunk this batch may take.
        let slots = if traced > 0 {
            (if self.grow_dispatches { cap } else { first }).div_ceil(every) as usize + 1
        } else {
            1
        };
        Chunking {
            every,
            words,
            cap,
            first,
            slots,
        }
    }

    /// The batch's buffers and bind group; a validation or out-of-memory error is returned.
    fn upload(
        &self,
        model: &Model<f32>,
        host: &HostBatch,
        layout: KernelLayout,
        chunking: &Chunking,
    ) -> Result<DeviceBatch, GpuError> {
        let count = host.rollouts.len();
        let n = model.graph.n;
        let scope_v = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let scope_m = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let params = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: bytemuck::bytes_of(&model.params),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let dispatch = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("dispatch"),
            size: std::mem::size_of::<Dispatch>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut graph: Vec<u32> = model.graph.row_start.clone();
        graph.extend_from_slice(&model.graph.src);
        // Only the per-rollout kernel keeps terms in a buffer (above its private arrays).
        let terms_len = if layout == KernelLayout::Rollout {
            count * n
        } else {
            1
        };
        let b_graph = self.storage("graph", &graph);
        let b_edges = self.storage("edges", &model.graph.edge);
        let b_obst = self.storage("obstacles", &host.obstacles);
        // The per-rollout kernel keeps states UAV-major (shared/private_state.wgsl: coalesced
        // across its invocations); the per-UAV kernel rollout-major (its invocations are UAVs).
        let states = match layout {
            KernelLayout::Rollout => self.storage("states", &transpose(&host.states, count, n)),
            KernelLayout::Workgroup => self.storage("states", &host.states),
        };
        let b_terms = self.storage("terms", &vec![Terms::<f32>::default(); terms_len]);
        let racc = self.storage("racc", &host.racc);
        let uacc = match layout {
            KernelLayout::Rollout => self.storage("uacc", &transpose(&host.uacc, count, n)),
            KernelLayout::Workgroup => self.storage("uacc", &host.uacc),
        };
        // Word-major for the per-rollout kernel (`word` in shared/private_state.wgsl).
        let stride = host.scratch.len() / count.max(1);
        let b_scratch = match layout {
            KernelLayout::Rollout => self.storage("scratch", &transpose(&host.scratch, count, stride)),
            KernelLayout::Workgroup => self.storage("scratch", &host.scratch),
        };
        let trace = self.storage(
            "trace",
            &vec![0.0f32; chunking.slots * host.traced.max(1) * chunking.words],
        );
        let progress = self.storage("progress", &[0u32; 2]);
        let wparams = self.storage("world params", &[host.world]);
        let world_env = self.storage("world env", &host.world_env);
        // Word-major for the per-rollout kernel (`world_word` in shared/private_state.wgsl).
        let mem_stride = host.world.mem_stride as usize;
        let world_mem = match layout {
            KernelLayout::Rollout if mem_stride > 0 => {
                self.storage("world mem", &transpose(&host.world_mem, count, mem_stride))
            }
            _ => self.storage("world mem", &host.world_mem),
        };
        let entries: Vec<wgpu::BindGroupEntry> = [
            &params, &dispatch, &b_graph, &b_edges, &b_obst, &states, &b_terms, &racc, &uacc, &b_scratch,
            &trace, &progress, &wparams, &world_env, &world_mem,
        ]
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: b.as_entire_binding(),
        })
        .collect();
        let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("step"),
            layout: &self.bind_layout,
            entries: &entries,
        });
        if let Some(e) = pollster::block_on(scope_m.pop()) {
            return Err(dev_err(e));
        }
        if let Some(e) = pollster::block_on(scope_v.pop()) {
            return Err(dev_err(e));
        }
        Ok(DeviceBatch {
            graph,
            dispatch,
            states,
            racc,
            uacc,
            trace,
            progress,
            bind,
        })
    }

    /// Dispatches chunks of steps until the horizon. After every dispatch each rollout either
    /// took all its steps or went non-finite (llvmpipe silently ends an invocation after ~65535
    /// loop iterations; any driver that cuts a rollout short must fail loudly, never shorten
    /// it), and the trace samples it wrote are taken.
    fn step_to_horizon(
        &self,
        plan: &Plan,
        point: u32,
        host: &mut HostBatch,
        dev: &DeviceBatch,
        layout: KernelLayout,
        chunking: Chunking,
        mut d: Dispatch,
    ) -> Result<(), GpuError> {
        let count = host.rollouts.len() as u32;
        // Every invocation reports its own end (`finished_dispatch`): one a rollout in the
        // per-rollout kernel, a workgroup's worth in the per-UAV kernel.
        let reports = count
            * match layout {
                KernelLayout::Rollout => 1,
                KernelLayout::Workgroup => super::layout::wg_size_for(plan.n),
            };
        let pipeline = self.pipeline(
            layout,
            plan.n,
            plan.obstacles_per_rollout(),
            host.world.spec(),
            &dev.graph,
        )?;
        let pipeline = &pipeline;
        let groups = grid_of(
            match layout {
                KernelLayout::Rollout => count.div_ceil(ROLLOUT_WG_SIZE),
                // A workgroup per rollout.
                KernelLayout::Workgroup => count,
            },
            self.workgroups_per_dimension,
        );
        let every = chunking.every;
        let mut chunk = chunking.first;
        let mut k = 1u64;
        while k <= plan.steps {
            let steps = chunk.min(plan.steps - k + 1);
            d.step0 = k as u32;
            d.steps = steps as u32;
            d.trace_slot0 = k.div_ceil(every) as u32;
            self.queue.write_buffer(&dev.dispatch, 0, bytemuck::bytes_of(&d));
            self.queue
                .write_buffer(&dev.progress, 0, bytemuck::bytes_of(&[0u32, LOOP_CHECK_LAPS]));
            let began = std::time::Instant::now();
            let mut enc = self.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("step"),
                    timestamp_writes: self
                        .timestamps
                        .as_ref()
                        .map(|t| wgpu::ComputePassTimestampWrites {
                            query_set: &t.set,
                            beginning_of_pass_write_index: Some(0),
                            end_of_pass_write_index: Some(1),
                        }),
                });
                pass.set_pipeline(pipeline);
                pass.set_bind_group(0, &dev.bind, &[]);
                if self.count_ops {
                    pass.set_bind_group(1, &self.ops.bind, &[]);
                }
                pass.dispatch_workgroups(groups.0, groups.1, 1);
            }
            if let Some(t) = &self.timestamps {
                enc.resolve_query_set(&t.set, 0..2, &t.resolve, 0);
            }
            self.queue.submit([enc.finish()]);
            self.dispatches.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if d.switches & SW_SWEEP != 0 {
                self.swept_dispatches
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            let last = k + steps - 1;
            // 8 bytes decide whether to go on: the accumulators stay on the device until the end.
            let done: Vec<u32> = self.read(&dev.progress, 0, 2)?;
            let wall = began.elapsed().as_secs_f64();
            // The kernel's own time where the adapter has timestamps (16 more bytes), else the
            // wall time of the dispatch and its 8-byte read.
            let kernel = match &self.timestamps {
                Some(t) => {
                    let ticks: Vec<u64> = self.read(&t.resolve, 0, 2)?;
                    let ns = ticks[1].saturating_sub(ticks[0]) as f64
                        * f64::from(self.queue.get_timestamp_period());
                    self.kernel_ns
                        .fetch_add(ns as u64, std::sync::atomic::Ordering::Relaxed);
                    Some(ns * 1e-9)
                }
                None => None,
            };
            if self.grow_dispatches && steps == chunk {
                // Time is about linear in steps: aim the next dispatch at the target.
                let secs = kernel.filter(|s| *s > 0.0).unwrap_or(wall).max(1e-6);
                let want = (steps as f64 * DISPATCH_TARGET_S / secs) as u64;
                chunk = want.clamp(chunk, chunk.saturating_mul(8)).min(chunking.cap);
            }
            if done[0] != reports {
                // Which rollout: the accumulators say (read only on this failure).
                let accs: Vec<RolloutAcc> = self.read(&dev.racc, 0, count as usize)?;
                check_completed(&host.rollouts, &accs, last)?;
                return Err(GpuError::Device(format!(
                    "{} of {reports} invocations ({count} rollouts) did not reach the end of a dispatch \
                     that ends at step {last}; the batch's results are discarded",
                    reports - done[0].min(reports)
                )));
            }
            self.take_samples(plan, point, host, dev, &chunking, k, last)?;
            k += steps;
        }
        Ok(())
    }

    /// The trace samples of steps `k..=last`: sample q (step q·every) is in slot q − trace_slot0.
    fn take_samples(
        &self,
        plan: &Plan,
        point: u32,
        host: &mut HostBatch,
        dev: &DeviceBatch,
        chunking: &Chunking,
        k: u64,
        last: u64,
    ) -> Result<(), GpuError> {
        let (n, every, words, traced) = (plan.n, chunking.every, chunking.words, host.traced);
        let (q0, q1) = (k.div_ceil(every), last / every);
        if traced == 0 || q1 < q0 {
            return Ok(());
        }
        // The traced rollouts' status (a non-finite one stopped before some sample).
        let accs: Vec<RolloutAcc> = self.read(&dev.racc, 0, traced)?;
        let got = (q1 - q0 + 1) as usize;
        let buf: Vec<f32> = self.read(&dev.trace, 0, got * traced * words)?;
        for (slot, q) in (q0..=q1).enumerate() {
            let step = q * every;
            for (t, tr) in host.traces.iter_mut().take(traced).enumerate() {
                // A rollout that went non-finite stopped before this sample.
                if accs[t].status == STATUS_NONFINITE && u64::from(accs[t].completed) < step {
                    continue;
                }
                let w = &buf[(slot * traced + t) * words..][..words];
                let s: Vec<UavState<f32>> = (0..n)
                    .map(|i| UavState {
                        pos: [w[6 * i], w[6 * i + 1], w[6 * i + 2]],
                        vel: [w[6 * i + 3], w[6 * i + 4], w[6 * i + 5]],
                    })
                    .collect();
                let tr = tr.as_mut().expect("traced");
                let time = step as f64 * plan.config.run.dt_s;
                sample(tr, plan, point, host.rollouts[t], time, &s, f64::from(w[6 * n]));
            }
        }
        Ok(())
    }

    /// The accumulators read back into records (and the final states when asked for).
    fn results(
        &self,
        plan: &Plan,
        point: u32,
        host: HostBatch,
        dev: &DeviceBatch,
        layout: KernelLayout,
        final_states: bool,
    ) -> Result<(Vec<RolloutResult>, Vec<UavState<f32>>), GpuError> {
        let (n, m, count) = (plan.n, plan.obstacles_per_rollout(), host.rollouts.len());
        let racc: Vec<RolloutAcc> = self.read(&dev.racc, 0, count)?;
        // Every rollout took every step or went non-finite (each dispatch's count said so).
        check_completed(&host.rollouts, &racc, plan.steps)?;
        let uacc: Vec<UavAcc<f32>> = self.read(&dev.uacc, 0, count * n)?;
        // Rollout-major again (the per-rollout kernel keeps them UAV-major).
        let uacc = match layout {
            KernelLayout::Rollout => transpose(&uacc, n, count),
            KernelLayout::Workgroup => uacc,
        };
        let finals: Vec<UavState<f32>> = if final_states {
            self.read(&dev.states, 0, count * n)?
        } else {
            Vec::new()
        };
        // Each rollout's record is finished on its own, on every core, in rollout order.
        use rayon::prelude::*;
        let at_start = &host.at_start;
        let starts = &host.starts;
        let out: Vec<RolloutResult> = host
            .rollouts
            .par_iter()
            .zip(host.traces.into_par_iter())
            .enumerate()
            .map(|(idx, (&r, tr))| {
                let g = &racc[idx];
                let mut acc = CpuAcc::<f32>::new(n, m);
                g.to_cpu(&mut acc);
                acc.uav.copy_from_slice(&uacc[idx * n..(idx + 1) * n]);
                acc.at_start = at_start[idx];
                let status = if g.status == STATUS_NONFINITE {
                    Status::Nonfinite
                } else {
                    Status::Ok
                };
                let (initial_redraws, obstacle_redraws, feasible, log_weight) = starts[idx];
                let outcome = Outcome {
                    status: if feasible { status } else { Status::Infeasible },
                    completed: u64::from(g.completed),
                    redraws: (initial_redraws, obstacle_redraws),
                    log_weight,
                };
                finish(plan, point, r, Backend::Gpu, outcome, &acc, tr)
            })
            .collect();
        Ok((out, finals))
    }
}

/// The two timestamps (start and end of the step's compute pass) and the buffer they resolve to.
#[derive(Debug)]
pub struct Timestamps {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
}

impl Timestamps {
    fn new(device: &wgpu::Device) -> Option<Self> {
        if !device.features().contains(wgpu::Features::TIMESTAMP_QUERY) {
            return None;
        }
        Some(Self {
            set: device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("step timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: 2,
            }),
            resolve: device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("step timestamps"),
                size: 16,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            }),
        })
    }
}

/// A batch's rollouts prepared on the host: initial states, the t = 0 sample (computed with the
/// CPU twin in f32), obstacles, event-flag scratch, and the traces begun.
struct HostBatch {
    rollouts: Vec<u32>,
    states: Vec<UavState<f32>>,
    racc: Vec<RolloutAcc>,
    uacc: Vec<UavAcc<f32>>,
    scratch: Vec<u32>,
    obstacles: Vec<Obstacle<f32>>,
    traces: Vec<Option<Trace>>,
    /// Rollouts 0..traced of the batch are traced.
    traced: usize,
    /// Each rollout's event counts at t = 0 (the GPU keeps only the running counts).
    at_start: Vec<EventCounts>,
    /// Each rollout's start ([`Plan::start`]): redraws, feasibility and log likelihood ratio.
    starts: Vec<(u32, u32, bool, f64)>,
    /// The world's constants and layout (all zero without a world).
    world: WorldParams,
    /// Each rollout's world draws and initial world memory, rollout-major.
    world_env: Vec<u32>,
    world_mem: Vec<u32>,
}

impl HostBatch {
    fn prepare(
        plan: &Plan,
        model: &Model<f32>,
        point: u32,
        range: Range<u32>,
        init: Option<&[UavState<f32>]>,
    ) -> Self {
        let n = plan.n;
        let m = plan.obstacles_per_rollout();
        let rollouts: Vec<u32> = range.collect();
        let count = rollouts.len();
        let stride = scratch_stride(n, m);
        let mut b = HostBatch {
            states: Vec::with_capacity(count * n),
            racc: Vec::with_capacity(count),
            uacc: Vec::with_capacity(count * n),
            scratch: Vec::with_capacity(count * stride),
            obstacles: Vec::with_capacity(count * m),
            traces: Vec::with_capacity(count),
            traced: 0,
            at_start: Vec::with_capacity(count),
            starts: Vec::with_capacity(count),
            world: WorldParams::of(model),
            world_env: Vec::new(),
            world_mem: Vec::new(),
            rollouts,
        };
        let world = b.world;
        // Each rollout's start is drawn and observed on its own, on every core; the batch is
        // then assembled in rollout order (the same bytes whatever the thread count).
        struct One {
            states: Vec<UavState<f32>>,
            obstacles: Vec<Obstacle<f32>>,
            trace: Option<Trace>,
            racc: RolloutAcc,
            at_start: EventCounts,
            start: (u32, u32, bool, f64),
            uacc: Vec<UavAcc<f32>>,
            scratch: Vec<u32>,
            world: (Vec<u32>, Vec<u32>),
        }
        let one = |idx: usize, r: u32| -> One {
            let zero = vec![0.0f32; n];
            let start = plan.start(point, r);
            let s = match init {
                Some(all) => all[idx * n..(idx + 1) * n].to_vec(),
                None => to_precision::<f32>(&start.states),
            };
            let env = plan.env_of::<f32>(point, r, &start.obstacles);
            let mut acc = CpuAcc::<f32>::new(n, m);
            observe(
                &mut acc,
                &model.params,
                &model.graph,
                &env.obstacles,
                &plan.windows,
                0,
                0.0,
                &s,
                &zero,
            );
            let mut tr = (r < plan.config.output.trace_rollouts).then(Trace::default);
            if let Some(t) = tr.as_mut() {
                sample(t, plan, point, r, 0.0, &s, f64::from(acc.fe_last));
            }
            let mut gpu_acc = RolloutAcc::from_cpu(&acc);
            // A start outside the finite range (or one never run) does not step: the kernels skip a
            // rollout already non-finite.
            if !start.feasible || !s.iter().all(|u| in_range3(u.pos) && in_range3(u.vel)) {
                gpu_acc.status = STATUS_NONFINITE;
            }
            let mut scratch: Vec<u32> = acc
                .pair_flags_dense()
                .iter()
                .chain(&acc.obstacle_flags)
                .map(|&f| u32::from(f))
                .collect();
            // Each UAV's ‖a‖, then the per-rollout kernel's sweep order (as numbered until
            // `presort`) and its keys.
            scratch.extend(std::iter::repeat_n(0u32, n));
            scratch.extend(0..n as u32);
            scratch.extend(std::iter::repeat_n(0u32, n));
            let world = match env.world.as_ref() {
                Some(we) if world.active() => world.rollout_words(model, we, &s),
                _ => (Vec::new(), Vec::new()),
            };
            One {
                world,
                states: s,
                obstacles: env.obstacles,
                trace: tr,
                racc: gpu_acc,
                at_start: acc.at_start,
                start: (
                    start.initial_redraws,
                    start.obstacle_redraws,
                    start.feasible,
                    start.log_weight,
                ),
                uacc: acc.uav,
                scratch,
            }
        };
        use rayon::prelude::*;
        let ones: Vec<One> = b
            .rollouts
            .par_iter()
            .enumerate()
            .map(|(idx, &r)| one(idx, r))
            .collect();
        for o in ones {
            b.traces.push(o.trace);
            b.obstacles.extend_from_slice(&o.obstacles);
            b.racc.push(o.racc);
            b.at_start.push(o.at_start);
            b.starts.push(o.start);
            b.uacc.extend_from_slice(&o.uacc);
            b.scratch.extend_from_slice(&o.scratch);
            b.states.extend_from_slice(&o.states);
            b.world_env.extend_from_slice(&o.world.0);
            b.world_mem.extend_from_slice(&o.world.1);
        }
        b.traced = b.traces.iter().take_while(|t| t.is_some()).count();
        b
    }
}

/// How a batch's steps are cut into dispatches ([`GpuContext::chunking`]).
#[derive(Clone, Copy, Debug)]
struct Chunking {
    /// A trace sample every this many steps.
    every: u64,
    /// f32 words of one trace sample of one rollout.
    words: usize,
    /// Most steps of one dispatch.
    cap: u64,
    /// Steps of the first dispatch.
    first: u64,
    /// Trace samples the trace buffer holds.
    slots: usize,
}

/// A batch's buffers on the device, those the host writes or reads after the upload.
struct DeviceBatch {
    dispatch: wgpu::Buffer,
    states: wgpu::Buffer,
    racc: wgpu::Buffer,
    uacc: wgpu::Buffer,
    trace: wgpu::Buffer,
    /// The per-dispatch count the host reads (`progress` in bindings.wgsl).
    progress: wgpu::Buffer,
    bind: wgpu::BindGroup,
    /// The `graph` binding's words (row starts, then senders), for a kernel that compiles them in.
    graph: Vec<u32>,
}

/// Words of one rollout's scratch (shared/bindings.wgsl): an event-flag word per pair and per
/// (UAV, obstacle), each UAV's ‖a‖, the per-rollout kernel's sweep order and its keys.
fn scratch_stride(n: usize, m: usize) -> usize {
    n * n.saturating_sub(1) / 2 + n * m + 3 * n
}

impl HostBatch {
    /// Puts each rollout's sweep order (shared/pair_sweep_rollout.wgsl) in order along the
    /// direction `dir` (`layout::sweep_direction_code`) at its start, by the kernel's keys and
    /// tie-break, so that its first sample's insertion sort has little to do. (The key words
    /// stay zero: the kernel takes every key afresh before it reads one.)
    fn presort(&mut self, plan: &Plan, dir: u32) {
        let n = plan.n;
        let stride = scratch_stride(n, plan.obstacles_per_rollout());
        let order = stride - 2 * n;
        let u = sweep_signs(dir);
        for (states, scratch) in self.states.chunks(n).zip(self.scratch.chunks_mut(stride)) {
            let key = |i: usize| {
                let p = states[i].pos;
                p[0] * u[0] + p[1] * u[1] + p[2] * u[2]
            };
            let mut ids: Vec<u32> = (0..n as u32).collect();
            ids.sort_by(|&a, &b| key(a as usize).total_cmp(&key(b as usize)).then(a.cmp(&b)));
            scratch[order..order + n].copy_from_slice(&ids);
        }
    }
}

/// The batch's [`Dispatch`] before its first chunk. The link model is the same for every
/// rollout but its key, which the kernel derives from the point's key and the rollout index as
/// `rng::rollout_key` does.
fn dispatch_template(
    plan: &Plan,
    model: &Model<f32>,
    point: u32,
    host: &HostBatch,
    c: &Chunking,
    sweep: Option<(u32, f32)>,
) -> Dispatch {
    let link = plan.rollout_env::<f32>(point, 0).link;
    let dir = sweep.unwrap_or((0, 0.0));
    let link_key =
        crate::model::rng::stream_key(plan.config.run.seed, point, crate::model::rng::Stream::Link);
    Dispatch {
        n: plan.n as u32,
        m: plan.obstacles_per_rollout() as u32,
        rollouts: host.rollouts.len() as u32,
        step0: 1,
        steps: 0,
        switches: switch_bits(&model.switches)
            | if link.active { SW_LINK } else { 0 }
            | if host.world.active() { SW_WORLD } else { 0 }
            | if host.world.hist_len > 1 { SW_HISTORY } else { 0 }
            | if sweep.is_some() { SW_SWEEP } else { 0 },
        final_from_step: plan.windows.final_from_step.min(u64::from(u32::MAX)) as u32,
        settle_from_step: plan.windows.settle_from_step.min(u64::from(u32::MAX)) as u32,
        traced: host.traced as u32,
        trace_every: c.every as u32,
        trace_slot0: 0,
        rollout0: host.rollouts.first().copied().unwrap_or(0),
        link_key0: link_key[0],
        link_key1: link_key[1],
        loss_threshold: link.loss_threshold,
        collision_sq: crate::run::cpu::lanes::metrics::sq_below(model.params.collision_distance),
        d_min_sq: crate::run::cpu::lanes::metrics::sq_below(model.params.d_min),
        r1_sq: crate::run::cpu::lanes::metrics::sq_at_most(model.params.r1),
        sweep_dir: dir.0,
        sweep_norm: dir.1,
    }
}

/// The direction the sweep sorts along, of `layout::SWEEP_DIRECTIONS`, packed, and its length:
/// the one along which the fewest pairs of `states` lie within a reach of each other, a UAV's
/// reach being its minimum separation so far (`mins`) or the largest event threshold
/// (`threshold`), what the kernel's scan takes. The batch's first rollout at its start stands for
/// all: the direction decides what the sweep costs, never what it finds.
fn sweep_direction(states: &[UavState<f32>], mins: &[UavAcc<f32>], threshold: f32) -> u32 {
    use super::layout::{SWEEP_DIRECTIONS, sweep_direction_code};
    SWEEP_DIRECTIONS
        .into_iter()
        .map(sweep_direction_code)
        .min_by_key(|&code| within_reach_along(states, mins, threshold, code))
        .unwrap_or(1)
}

/// The components (0 or ±1) of the direction packed as `code` (`layout::sweep_direction_code`).
fn sweep_signs(code: u32) -> [f32; 3] {
    [0, 1, 2].map(|c| match (code >> (2 * c)) & 3 {
        1 => 1.0,
        2 => -1.0,
        _ => 0.0,
    })
}

/// |u| of the direction packed as `code`.
fn sweep_norm(code: u32) -> f32 {
    sweep_signs(code).iter().map(|c| c * c).sum::<f32>().sqrt()
}

/// How many UAVs of `states` lie within each one's reach along the direction packed as `code`
/// (itself included), summed: about what the sweep's scans visit (`sweep_direction`'s reach).
fn within_reach_along(states: &[UavState<f32>], mins: &[UavAcc<f32>], threshold: f32, code: u32) -> u64 {
    let sign = sweep_signs(code).map(f64::from);
    let norm = f64::from(sweep_norm(code));
    let key = |u: &UavState<f32>| (0..3).map(|c| sign[c] * f64::from(u.pos[c])).sum::<f64>();
    let mut keys: Vec<f64> = states.iter().map(key).filter(|k| k.is_finite()).collect();
    keys.sort_by(f64::total_cmp);
    states
        .iter()
        .zip(mins)
        .map(|(u, a)| {
            let (k, reach) = (key(u), norm * f64::from(a.min_separation.max(threshold)));
            if !k.is_finite() || !reach.is_finite() {
                return keys.len() as u64;
            }
            let lo = keys.partition_point(|&x| x < k - reach);
            let hi = keys.partition_point(|&x| x <= k + reach);
            (hi - lo) as u64
        })
        .sum()
}

/// Every rollout of a dispatch that ends at step `last` took all its steps or went non-finite.
fn check_completed(rollouts: &[u32], accs: &[RolloutAcc], last: u64) -> Result<(), GpuError> {
    match accs
        .iter()
        .enumerate()
        .find(|(_, a)| a.status != STATUS_NONFINITE && u64::from(a.completed) != last)
    {
        Some((idx, a)) => Err(GpuError::Device(format!(
            "the adapter stopped rollout {} at step {} of a dispatch that ends at step {last}; \
             its results are discarded (a driver limit on loop iterations per invocation?)",
            rollouts[idx], a.completed
        ))),
        None => Ok(()),
    }
}

/// `rows` × `cols` elements, row-major, transposed: element (a, b) moves from a · cols + b to
/// b · rows + a (rollout-major ↔ UAV-major for rollouts × UAVs).
fn transpose<T: Copy>(v: &[T], rows: usize, cols: usize) -> Vec<T> {
    debug_assert_eq!(v.len(), rows * cols);
    let mut out = Vec::with_capacity(v.len());
    for b in 0..cols {
        for a in 0..rows {
            out.push(v[a * cols + b]);
        }
    }
    out
}

/// `workgroups` laid out as (x, y) within `per_dim` a dimension: rows of full width beyond it
/// (the kernels number rollouts x-major; the last row's surplus invocations return at once).
fn grid_of(workgroups: u32, per_dim: u32) -> (u32, u32) {
    let x = workgroups.clamp(1, per_dim.max(1));
    (x, workgroups.div_ceil(x).max(1))
}

/// `range` cut into consecutive batches of at most `per` (≥ 1) rollouts.
fn batches(range: Range<u32>, per: u32) -> impl Iterator<Item = Range<u32>> {
    let per = per.max(1);
    (range.start..range.end)
        .step_by(per as usize)
        .map(move |s| s..s.saturating_add(per).min(range.end))
}

/// Laps of the loop each invocation runs last to show that its loops were not cut short
/// (`finished_dispatch` in shared/bindings.wgsl).
const LOOP_CHECK_LAPS: u32 = 2;

/// Loop iterations one invocation may run on a software adapter: half of llvmpipe's limit
/// (gallivm ends an invocation's loops after 65535 iterations in all, silently).
const SOFTWARE_LOOP_BUDGET: u64 = 32_768;

/// Most steps per dispatch on a software adapter, from a generous count of one invocation's
/// loop iterations per step (measured on llvmpipe for the per-rollout kernel: about 190 for
/// the paper scenario, 210 with two obstacles; the estimate gives 230 and 310). In the
/// per-UAV kernel an invocation loops over its own UAVs' edges, obstacles and all-pairs row,
/// and the reduction tree. Every dispatch is also checked after the fact.
fn software_step_cap(plan: &Plan, m: usize, layout: KernelLayout, visits: Option<u64>) -> u64 {
    let n = plan.n as u64;
    let edges = plan.edges.len() as u64;
    // The world's stage 0 and vehicle loop over nothing more (their state words are written
    // out), but count them generously: an edge and a UAV more each.
    let world = if plan.world_keys().is_empty() {
        0
    } else {
        8 * (n + edges)
    };
    let per_step = world
        + match layout {
            KernelLayout::Rollout => {
                // Every pair, or the sweep: its keys, the insertion sort's pass (a few moves)
                // and its scans, which visit about `visits` UAVs at the start (a formation that
                // closes up visits more: the factor 8 leaves room for it).
                let pairs = match visits {
                    Some(v) => 3 * n + v,
                    None => n * n.saturating_sub(1) / 2,
                };
                8 * (n + edges + pairs + n * m as u64) + 30
            }
            KernelLayout::Workgroup => {
                let own = n.div_ceil(u64::from(super::layout::wg_size_for(plan.n)));
                let mut incoming = vec![0u64; plan.n];
                for e in &plan.edges {
                    incoming[e.to] += 1;
                }
                let max_in = incoming.into_iter().max().unwrap_or(0);
                // The sweep's sort: its fill, one loop a stage over the invocation's
                // compare-exchanges, and each own UAV's binary search.
                let sort = if visits.is_some() {
                    let slots = n.next_power_of_two();
                    let levels = u64::from(slots.trailing_zeros());
                    let wg = u64::from(super::layout::wg_size_for(plan.n));
                    let stages = levels * (levels + 1) / 2;
                    levels + slots.div_ceil(wg) + stages * ((slots / 2).div_ceil(wg) + 1) + own * (levels + 2)
                } else {
                    0
                };
                8 * (own * (n + 2 * max_in + m as u64 + 1) + sort + 8) + 30
            }
        };
    (SOFTWARE_LOOP_BUDGET / per_step).max(1)
}

/// The most UAVs `auto` gives the per-rollout kernel on a software adapter: one invocation then
/// compares at most 32,640 pairs a step, so even with every pair within reach (or every pair
/// compared) a step stays inside llvmpipe's 65,535 loop iterations an invocation.
pub const SOFTWARE_ROLLOUT_MAX_UAVS: usize = 256;

/// The layout `auto` picks for `n` UAVs. On a hardware GPU: the per-rollout kernel up to its
/// private arrays' [`LOCAL_UAVS`], the per-UAV kernel up to [`WORKGROUP_MAX_UAVS`] (a batch of 1024
/// rollouts is then 65,536 invocations rather than 1024), the per-rollout kernel (on the storage
/// buffers) above. On a software adapter (lavapipe), the per-rollout kernel up to
/// [`SOFTWARE_ROLLOUT_MAX_UAVS`]: its lanes are already full with one rollout each, and it
/// measured 2.4-4.8× faster there for 20-100 UAVs (docs/gpu.md); above, where one invocation's
/// step could pass llvmpipe's loop limit, the per-UAV kernel, which spreads a step over 256.
pub fn auto_layout(n: usize, software: bool) -> KernelLayout {
    let rollout = if software {
        n <= SOFTWARE_ROLLOUT_MAX_UAVS
    } else {
        n <= LOCAL_UAVS as usize
    };
    if rollout || n > WORKGROUP_MAX_UAVS {
        KernelLayout::Rollout
    } else {
        KernelLayout::Workgroup
    }
}

/// The bind group layout of both step kernels (shaders/shared/bindings.wgsl).
fn step_bind_layout(device: &wgpu::Device) -> wgpu::BindGroupLayout {
    let entry = |binding: u32, ty: wgpu::BufferBindingType| wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    };
    let read_only = wgpu::BufferBindingType::Storage { read_only: true };
    let read_write = wgpu::BufferBindingType::Storage { read_only: false };
    let mut entries = vec![
        entry(0, wgpu::BufferBindingType::Uniform),
        entry(1, wgpu::BufferBindingType::Uniform),
    ];
    entries.extend((2..5).map(|b| entry(b, read_only)));
    entries.extend((5..12).map(|b| entry(b, read_write)));
    // The world: its constants and draws read-only, its memory read-write.
    entries.extend([entry(12, read_only), entry(13, read_only), entry(14, read_write)]);
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("step"),
        entries: &entries,
    })
}

/// Set to compile the generic kernels only (UAV and obstacle counts read from `dispatch`), for
/// comparison with the specialized ones.
pub const GENERIC_ENV: &str = "FMC_GPU_GENERIC";

/// Set to combine the per-UAV kernel's metric parts by the tree even where the adapter has
/// subgroup operations (`FMC_GPU_NO_SUBGROUPS=1`).
pub const NO_SUBGROUPS_ENV: &str = "FMC_GPU_NO_SUBGROUPS";

/// Set to find the per-UAV kernel's all-pairs metrics from every pair even in large formations
/// (`FMC_GPU_ALL_PAIRS=1`), for comparison with its sweep: the same results, more work.
pub const ALL_PAIRS_ENV: &str = "FMC_GPU_ALL_PAIRS";

/// Set to compile the step kernels with naga's bounds checks (`FMC_GPU_CHECKED=1`), for
/// debugging a kernel change: the kernels run without them by default.
pub const CHECKED_ENV: &str = "FMC_GPU_CHECKED";

/// A compiled kernel.
#[derive(Debug, PartialEq, Eq)]
struct PipelineKey {
    layout: KernelLayout,
    /// The per-UAV kernel's workgroup size (0 for the per-rollout one).
    wg: u32,
    /// Its sort slots (`GpuContext::sweep_slots`).
    sweep_slots: u32,
    /// The (UAVs, obstacles, `WorldParams::spec`) it is specialized to (None: the generic kernel).
    spec: Option<(u32, u32, u32)>,
    /// The graph it has as constants (None: it reads the `graph` binding).
    graph: Option<Vec<u32>>,
    /// Whether naga's bounds checks are on.
    bounds_checks: bool,
    /// Whether it counts what it executes ([`super::ops`]).
    count_ops: bool,
    /// Whether the per-UAV kernel reduces with subgroup operations.
    subgroups: bool,
}

/// The operation counters' buffer, its bind group (group 1) and the pipeline layout of the
/// kernels that write it.
#[derive(Debug)]
struct OpCounting {
    buffer: wgpu::Buffer,
    bind: wgpu::BindGroup,
    pipeline_layout: wgpu::PipelineLayout,
    /// The name of each counter of the kernels run so far.
    names: std::sync::Mutex<Vec<String>>,
}

impl OpCounting {
    fn new(device: &wgpu::Device, step: &wgpu::BindGroupLayout) -> Self {
        let buffer = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("op counters"),
            size: 4 * super::ops::MAX_COUNTERS as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("op counters"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: false },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("op counters"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: buffer.as_entire_binding(),
            }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("step, counted"),
            bind_group_layouts: &[Some(step), Some(&layout)],
            immediate_size: 0,
        });
        OpCounting {
            buffer,
            bind,
            pipeline_layout,
            names: std::sync::Mutex::new(Vec::new()),
        }
    }
}

/// The step kernel of `key` on the step bindings: the specialization goes in as the override
/// constants `SPEC_N`, `SPEC_M` (shared/bindings.wgsl).
fn step_pipeline(
    device: &wgpu::Device,
    pipeline_layout: &wgpu::PipelineLayout,
    key: &PipelineKey,
) -> Result<(wgpu::ComputePipeline, Option<super::ops::Counters>), super::ops::OpsError> {
    let PipelineKey {
        layout,
        wg,
        sweep_slots,
        spec,
        ref graph,
        bounds_checks,
        count_ops,
        subgroups,
    } = *key;
    let label = layout.files()[1].0;
    let source = super::step_source_with(layout, wg.max(32), graph.as_deref(), subgroups, sweep_slots);
    let (source, counters) = if count_ops {
        let (module, counters) = super::ops::instrument(&source)?;
        (
            wgpu::ShaderSource::Naga(std::borrow::Cow::Owned(module)),
            Some(counters),
        )
    } else {
        (wgpu::ShaderSource::Wgsl(source.into()), None)
    };
    let desc = wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source,
    };
    let module = if bounds_checks {
        device.create_shader_module(desc)
    } else {
        unchecked_module(device, desc)
    };
    let constants: Vec<(&str, f64)> = match spec {
        Some((n, m, world)) => vec![
            ("SPEC_N", f64::from(n)),
            ("SPEC_M", f64::from(m)),
            ("SPEC_WORLD", f64::from(world)),
        ],
        None => Vec::new(),
    };
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout: Some(pipeline_layout),
        module: &module,
        entry_point: Some("main"),
        compilation_options: wgpu::PipelineCompilationOptions {
            constants: &constants,
            ..Default::default()
        },
        cache: None,
    });
    Ok((pipeline, counters))
}

/// The step shader without naga's bounds checks (loops stay bounded).
///
/// Every index the step kernels compute is within its array when the host built the batch:
/// per-rollout slices are `r · n + i` with r < `dispatch.rollouts` (the invocations beyond return
/// first) and i < n, the buffers sized for `rollouts · n` ([`GpuContext::upload`]); edges and
/// their sources come from the validated CSR graph (`row_start` has n + 1 entries, every source
/// < n); obstacles `r · m + k`, k < m; scratch `r · stride + w` with w < stride; trace slots are
/// sized by the chunking for every sample of a dispatch; private arrays are indexed below their
/// size by the kernels' own guards (`uses_local`, `uses_shared`, at most `UAVS_PER_INVOCATION`
/// UAVs an invocation, enforced by `check_layout`); the rollout kernel's accumulators and
/// bit-packed flags below `LOCAL_FLAG_WORDS` by `uses_local_flags`, its compiled-in graph read
/// only at the words it was built from; the per-UAV kernel's `parts` at invocation or subgroup
/// indices below its workgroup size; its sweep's sort slots below the next power of two of n,
/// which `SWEEP_SLOTS` (a power of two) is at least wherever the host sets `SW_SWEEP`
/// ([`GpuContext::sweeps`]), and its scans and searches below n; the per-rollout kernel's sweep
/// reads UAV numbers from its scratch, which hold a permutation of 0..n (written by the host,
/// [`HostBatch::presort`] or in order, and only ever permuted by the insertion pass), at places
/// below n. The world's memory is
/// `r · stride + w` (or `w · rollouts + r`) with w below the stride the host sized it for
/// (`WorldParams`: history slots `(q mod H) · n + j` and the start block at `H · n`, held
/// messages at `held_base + e · HELD_WORDS` below it, its draws at `WORLD_ENV_HEAD + e` below
/// `env_stride`). The default
/// ([`CHECKED_ENV`] turns the checks back on); a test runs both on every path, the world's
/// included, and compares bits (on lavapipe about 10% faster; on a card to be measured).
#[allow(unsafe_code)]
fn unchecked_module(device: &wgpu::Device, desc: wgpu::ShaderModuleDescriptor) -> wgpu::ShaderModule {
    let checks = wgpu::ShaderRuntimeChecks {
        bounds_checks: false,
        ..wgpu::ShaderRuntimeChecks::checked()
    };
    // SAFETY: the indices above are in bounds for every batch the runner builds; loop bounding
    // and the other runtime checks stay on.
    unsafe { device.create_shader_module_trusted(desc, checks) }
}

/// A compute pipeline of the `main` entry point of WGSL `source`, layout inferred.
fn compute_pipeline(device: &wgpu::Device, label: &str, source: String) -> wgpu::ComputePipeline {
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(source.into()),
    });
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    })
}

/// Runs a test kernel (`main`, 64 invocations a workgroup, one per element) over storage
/// inputs bound at 0, 1, … and an output of `out_size` bytes bound after them; returns the output.
fn run_test_kernel(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    label: &str,
    source: String,
    inputs: &[&[u8]],
    elements: usize,
    out_size: u64,
) -> Result<Vec<u8>, GpuError> {
    let pipeline = compute_pipeline(device, label, source);
    let buffers: Vec<wgpu::Buffer> = inputs
        .iter()
        .map(|bytes| {
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("in"),
                contents: bytes,
                usage: wgpu::BufferUsages::STORAGE,
            })
        })
        .collect();
    let output = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("out"),
        size: out_size,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    });
    let staging = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("staging"),
        size: out_size,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let entries: Vec<wgpu::BindGroupEntry> = buffers
        .iter()
        .chain([&output])
        .enumerate()
        .map(|(k, b)| wgpu::BindGroupEntry {
            binding: k as u32,
            resource: b.as_entire_binding(),
        })
        .collect();
    let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &pipeline.get_bind_group_layout(0),
        entries: &entries,
    });
    let mut enc = device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind, &[]);
        pass.dispatch_workgroups((elements as u32).div_ceil(64), 1, 1);
    }
    enc.copy_buffer_to_buffer(&output, 0, &staging, 0, out_size);
    queue.submit([enc.finish()]);
    let slice = staging.slice(..);
    slice.map_async(wgpu::MapMode::Read, |_| {});
    device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(dev_err)?;
    let out = slice.get_mapped_range().map_err(dev_err)?.to_vec();
    Ok(out)
}

/// Runs Threefry2x32-20 on the device for (ctr, key) quadruples (tests).
pub fn threefry_on_device(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    inputs: &[[u32; 4]],
) -> Result<Vec<[u32; 2]>, GpuError> {
    let out = run_test_kernel(
        device,
        queue,
        "threefry_kat.wgsl",
        super::threefry_source(),
        &[bytemuck::cast_slice(inputs)],
        inputs.len(),
        (inputs.len() * 8) as u64,
    )?;
    Ok(bytemuck::cast_slice::<u8, [u32; 2]>(&out).to_vec())
}

/// On the device, for each `xs[i]` and `words[i]` (the same length): (e^x, e^x − 1) of the
/// polynomial exponential (`shared/fast_math.wgsl`) and the two normals of `normal_pair` (tests).
pub fn numerics_on_device(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    xs: &[f32],
    words: &[[u32; 2]],
) -> Result<Vec<[f32; 4]>, GpuError> {
    assert_eq!(xs.len(), words.len(), "one word pair per input");
    let out = run_test_kernel(
        device,
        queue,
        "numerics_kat.wgsl",
        super::numerics_source(),
        &[bytemuck::cast_slice(xs), bytemuck::cast_slice(words)],
        xs.len(),
        (xs.len() * 16) as u64,
    )?;
    Ok(bytemuck::cast_slice::<u8, [f32; 4]>(&out).to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transposing_twice_gives_the_rows_back() {
        let v: Vec<u32> = (0..12).collect();
        let t = transpose(&v, 3, 4);
        assert_eq!(t, vec![0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11]);
        assert_eq!(transpose(&t, 4, 3), v);
    }

    #[test]
    fn the_sweep_sorts_a_wedge_at_45_degrees_along_a_diagonal() {
        use crate::run::gpu::layout::sweep_direction_code;
        // The paper's wedge flying at 45°: one arm along −x, one along −y (6√2 m apart). Along
        // either axis a whole arm would be within reach of each other; along x − y every UAV
        // has one or two within its reach (8.49 m · √2) on each side.
        let n = 101usize;
        let states: Vec<UavState<f32>> = (0..n)
            .map(|k| {
                let row = k.div_ceil(2) as f32 * 8.485_281;
                let pos = match k % 2 {
                    _ if k == 0 => [0.0, 0.0, 1000.0],
                    1 => [-row, 0.0, 1000.0],
                    _ => [0.0, -row, 1000.0],
                };
                UavState { pos, vel: [0.0; 3] }
            })
            .collect();
        let mins = vec![
            UavAcc {
                min_separation: 8.485_281,
                ..Default::default()
            };
            n
        ];
        let code = sweep_direction(&states, &mins, 2.0);
        assert_eq!(code, sweep_direction_code([1, -1, 0]));
        assert_eq!(sweep_norm(code), 2f32.sqrt());
        // A line abreast along y: along y.
        let line: Vec<UavState<f32>> = (0..n)
            .map(|k| UavState {
                pos: [0.0, 6.0 * k as f32, 1000.0],
                vel: [0.0; 3],
            })
            .collect();
        assert_eq!(
            sweep_direction(&line, &mins, 2.0),
            sweep_direction_code([0, 1, 0])
        );
        assert_eq!(sweep_norm(sweep_direction_code([1, 1, -1])), 3f32.sqrt());
        assert_eq!(sweep_direction_code([1, 0, -1]), 1 | 2 << 4);
    }

    #[test]
    fn grids_stay_within_the_dimension_limit_and_cover_every_workgroup() {
        assert_eq!(grid_of(1, 65_535), (1, 1));
        assert_eq!(grid_of(0, 65_535), (1, 1));
        assert_eq!(grid_of(65_535, 65_535), (65_535, 1));
        assert_eq!(grid_of(65_536, 65_535), (65_535, 2));
        // 10^8 rollouts of the per-rollout kernel: 1,562,500 workgroups.
        let (x, y) = grid_of(100_000_000u32.div_ceil(ROLLOUT_WG_SIZE), 65_535);
        assert!(x <= 65_535 && y <= 65_535 && u64::from(x) * u64::from(y) >= 1_562_500);
    }
}
