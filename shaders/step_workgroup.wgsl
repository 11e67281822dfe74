// The per-UAV fused step kernel, for formations of more than LOCAL_UAVS UAVs: one workgroup
// advances one rollout by `dispatch.steps` steps, invocation l taking UAVs l, l + WG_SIZE, …
// (shared/workgroup_state.wgsl). Each step runs the stages of src/model/step/ as
// src/run/cpu/mod.rs::simulate does: every invocation computes the terms of its UAVs from the
// previous state and their next state (kept in `next` until every invocation has read the
// previous state), a barrier, the writes, the non-finite check, then the metrics: each
// invocation folds its UAVs into a MetricPart (their pairs found by the sweep of
// shared/pair_sweep.wgsl in large formations) and the parts are combined (`reduce_parts`: a
// fixed tree, shared/reduce_tree.wgsl, or subgroup operations, shared/reduce_subgroup.wgsl).
// Results match step.wgsl's up to the rounding of the sums (formation error, mean speed).

// The metric parts of the invocations, for `reduce_parts` (the tree combines them in place, log2
// WG_SIZE levels; two levels of 8 with one barrier each ran 5-10% slower on llvmpipe).
var<workgroup> parts: array<MetricPart, WG_SIZE>;
// A word broadcast to the workgroup through workgroupUniformLoad (the rollout's status, then
// whether a step went non-finite).
var<workgroup> wg_word: u32;
var<workgroup> wg_bad: atomic<u32>;

// Writes the workgroup copy of invocation `lid`'s UAVs back to `states`.
fn store_shared(base: u32, lid: u32) {
    if (uses_shared()) {
        for (var i = lid; i < uav_count(); i += WG_SIZE) {
            states[base + i] = shared_states[i];
        }
    }
}

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) groups: vec3<u32>,
    lanes: Lanes,
) {
    let lid = lanes.lid;
    // Rollouts beyond 65535 per dispatch take the second dimension.
    let r = wid.x + wid.y * groups.x;
    if (r >= dispatch.rollouts) {
        return;
    }
    if (lid == 0u) {
        wg_word = racc[r].status;
        atomicStore(&wg_bad, 0u);
        atomicStore(&sweep_extent, 0u);
    }
    if (workgroupUniformLoad(&wg_word) == STATUS_NONFINITE) {
        // Each invocation reports its own end: llvmpipe cuts each SIMD batch's loops on its own.
        finished_dispatch();
        return;
    }
    load_world_params();
    let n = uav_count();
    let base = r * n;
    // The rollout's link key (rng::rollout_key), once per dispatch.
    let key = threefry2x32_20(vec2<u32>(dispatch.rollout0 + r, 0u), vec2<u32>(dispatch.link_key0, dispatch.link_key1));
    if (uses_shared()) {
        for (var i = lid; i < n; i += WG_SIZE) {
            shared_states[i] = states[base + i];
        }
    }
    workgroupBarrier();
    var next: array<UavState, UAVS_PER_INVOCATION>;
    // The world of docs/model.md §11-13 (world.wgsl), when the run has one. Each invocation owns
    // its UAVs' held messages, gusts and bank angles; the history is read by every invocation.
    let world = has_world();
    // The history is in storage: its writes need the storage barrier before the next step reads.
    let history = (dispatch.switches & SW_HISTORY) != 0u;
    for (var s = 0u; s < dispatch.steps; s++) {
        let k = dispatch.step0 + s; // the step being taken: state k-1 → k
        let t_prev = f32(k - 1u) * params.dt;
        var finite = true;
        var q = 0u;
        var formation_noise = Six(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        var formation = Winds(vec3<f32>(0.0), vec3<f32>(0.0));
        if (world && world_on(W_WIND)) {
            if (world_on(W_GUSTS)) {
                formation_noise = wind_shared(r, k);
            }
            // A uniform wind is stepped once an invocation, by the gust words of its first UAV.
            if (lid < n) {
                formation = formation_winds(r, lid, k, formation_noise);
            }
        }
        for (var i = lid; i < n; i += WG_SIZE) {
            var me = state(base, i);
            var est = me;
            if (world) {
                est = own_estimate(r, k, i, me);
            }
            var t = pair_terms_from(base, r, i, est, key, k);
            t.vt = a3(v3(t.vt) + obstacle_terms(est, t_prev, r * obstacle_count()));
            let vcmd = fuse(est, t);
            var a: f32;
            if (world) {
                a = integrate_world(r, i, &me, vcmd, uav_winds(formation, r, i, k, formation_noise));
            } else {
                a = integrate(&me, vcmd);
            }
            set_accel(r, i, a);
            next[q] = me;
            q++;
            for (var c = 0u; c < 3u; c++) {
                finite = finite && is_finite(me.pos[c]) && is_finite(me.vel[c]);
            }
        }
        if (!finite) {
            atomicStore(&wg_bad, 1u);
        }
        // Every invocation has read the previous state: replace it. Workgroup memory holds it up
        // to SHARED_UAVS; only the storage path needs the (device-scope) storage barrier.
        // uses_shared() reads the uniform uav_count(), so the barrier is in uniform control flow.
        workgroupBarrier();
        if (!uses_shared()) {
            storageBarrier();
        }
        q = 0u;
        for (var i = lid; i < n; i += WG_SIZE) {
            set_state(base, i, next[q]);
            if (world) {
                push(r, k, i, next[q]);
            }
            q++;
        }
        if (lid == 0u) {
            wg_word = atomicLoad(&wg_bad);
        }
        // The new states are read by every invocation below: workgroupUniformLoad is a
        // workgroup barrier (the shared path); the storage path needs the storage barrier too,
        // and so does the history (read by other invocations in the next step).
        if (!uses_shared() || history) {
            storageBarrier();
        }
        if (workgroupUniformLoad(&wg_word) != 0u) {
            if (lid == 0u) {
                racc[r].status = STATUS_NONFINITE;
            }
            finished_dispatch();
            store_shared(base, lid);
            return;
        }
        // Metrics of the new state.
        let t = f32(k) * params.dt;
        var part = empty_part();
        // Large formations find their pairs by the sweep (shared/pair_sweep.wgsl), the others
        // by every pair; sweeps() reads the uniform `dispatch`, so the sort's barriers are in
        // uniform control flow.
        if (sweeps()) {
            sort_uavs(base, lid);
            q = 0u;
            for (var i = lid; i < n; i += WG_SIZE) {
                observe_pairs_swept(&part, r, i, q, k);
                observe_own(&part, r, i, t);
                q++;
            }
        } else {
            for (var i = lid; i < n; i += WG_SIZE) {
                observe_uav(&part, r, i, t, 0u, false);
            }
        }
        let total = reduce_parts(lanes, part);
        sweep_done(lid);
        let mean = total.speed_sum / f32(n);
        for (var i = lid; i < n; i += WG_SIZE) {
            finish_uav(r, i, mean);
        }
        if (lid == 0u) {
            finish_rollout(r, k, total);
        }
        if (r < dispatch.traced && k % dispatch.trace_every == 0u) {
            let w = trace_base(r, k);
            for (var i = lid; i < n; i += WG_SIZE) {
                record_uav(w, i, state(base, i));
            }
            if (lid == 0u) {
                trace[w + 6u * n] = racc[r].fe_last;
            }
        }
    }
    store_shared(base, lid);
    finished_dispatch();
}
