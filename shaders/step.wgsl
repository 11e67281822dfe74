// The per-rollout fused step kernel: one invocation advances one rollout by `dispatch.steps` steps
// (stages 1-5 of src/model/step/ per step, as src/run/cpu/mod.rs::simulate does), reading and writing
// only its own slice of the buffers; up to LOCAL_UAVS UAVs its state and terms live in private
// arrays for the dispatch (shared/private_state.wgsl). The host dispatches chunks of steps; after
// each it reads the `progress` count (and the trace samples of traced rollouts), and the
// accumulators once, after the last.

// The whole sample of rollout r, by one invocation: its pairs by every pair or, in large
// formations, by the sweep (shared/pair_sweep_rollout.wgsl), then each UAV's own terms in order
// (the sums in the CPU's order either way: the pairs add only minima and counts).
fn observe(r: u32, step: u32, t: f32) {
    let n = uav_count();
    var part = empty_part();
    if (sweeps()) {
        observe_pairs_sorted(&part, r, step);
        for (var i = 0u; i < n; i++) {
            observe_own(&part, r, i, t);
        }
    } else {
        for (var i = 0u; i < n; i++) {
            observe_uav(&part, r, i, t, i + 1u, true);
        }
    }
    let mean = part.speed_sum / f32(n);
    for (var i = 0u; i < n; i++) {
        finish_uav(r, i, mean);
    }
    finish_rollout(r, step, part);
}

fn record_sample(r: u32, k: u32) {
    let w = trace_base(r, k);
    for (var i = 0u; i < uav_count(); i++) {
        record_uav(w, i, state(r * uav_count(), i));
    }
    trace[w + 6u * uav_count()] = rollout_acc(r).fe_last;
}

@compute @workgroup_size(ROLLOUT_WG_SIZE)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    // Beyond 65,535 workgroups (4,194,240 rollouts) per dimension, rows of them.
    let r = gid.x + gid.y * groups.x * ROLLOUT_WG_SIZE;
    if (r >= dispatch.rollouts) {
        return;
    }
    if (racc[r].status == STATUS_NONFINITE) {
        finished_dispatch();
        return;
    }
    load_world_params();
    let n = uav_count();
    let base = r * n;
    // The rollout's link key (rng::rollout_key), once per dispatch.
    let key = threefry2x32_20(vec2<u32>(dispatch.rollout0 + r, 0u), vec2<u32>(dispatch.link_key0, dispatch.link_key1));
    load_local(r);
    // The world of docs/model.md §11-13 (world.wgsl), when the run has one.
    let world = has_world();
    for (var s = 0u; s < dispatch.steps; s++) {
        let k = dispatch.step0 + s; // the step being taken: state k-1 → k
        let t_prev = f32(k - 1u) * params.dt;
        for (var i = 0u; i < n; i++) {
            var me = state(base, i);
            if (world) {
                me = own_estimate(r, k, i, me);
            }
            var t = pair_terms_from(base, r, i, me, key, k);
            t.vt = a3(v3(t.vt) + obstacle_terms(me, t_prev, r * obstacle_count()));
            if (world) {
                // The controller commands from its estimate, drawn once: stage 3 here, its v_cmd
                // kept in the term's vt until stage 4 below (fuse reads only UAV i's own inputs).
                t.vt = a3(fuse(me, t));
            }
            set_term(base, i, t);
        }
        var finite = true;
        var formation_noise = Six(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        var formation = Winds(vec3<f32>(0.0), vec3<f32>(0.0));
        if (world && world_on(W_WIND)) {
            if (world_on(W_GUSTS)) {
                formation_noise = wind_shared(r, k);
            }
            formation = formation_winds(r, 0u, k, formation_noise);
        }
        for (var i = 0u; i < n; i++) {
            var me = state(base, i);
            var a: f32;
            if (world) {
                // v_cmd from above; the vehicle flies the truth, and the history records it.
                let vcmd = v3(term(base, i).vt);
                let winds = uav_winds(formation, r, i, k, formation_noise);
                a = integrate_world(r, i, &me, vcmd, winds);
                push(r, k, i, me);
            } else {
                let vcmd = fuse(me, term(base, i));
                a = integrate(&me, vcmd);
            }
            set_state(base, i, me);
            set_accel(r, i, a);
            for (var c = 0u; c < 3u; c++) {
                finite = finite && is_finite(me.pos[c]) && is_finite(me.vel[c]);
            }
        }
        if (!finite) {
            var acc = rollout_acc(r);
            acc.status = STATUS_NONFINITE;
            set_rollout_acc(r, acc);
            store_local(r);
            finished_dispatch();
            return;
        }
        observe(r, k, f32(k) * params.dt);
        if (r < dispatch.traced && k % dispatch.trace_every == 0u) {
            record_sample(r, k);
        }
    }
    store_local(r);
    finished_dispatch();
}
