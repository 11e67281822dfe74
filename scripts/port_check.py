"""What the ports of fmc's step (scripts/jax-bench, scripts/c-bench) share: reading a file of
`fmc bench --export FILE` and checking a port's metrics of its rollouts against fmc's own before
any rate is reported (docs/performance.md, "Ports of the step").

A port flies the exported rollouts in f64 and hands over, per rollout, its raw accumulators (the
names below); `records_from` turns them into fmc's record fields (src/run/record.rs) and
`check` compares every field with the export's reference: counts and statuses exactly, the rest
to TOL_REL relative.
"""

import math

FORMAT = "fmc step export 1"
# Continuous metrics agree to TOL_REL * max(1, |x|); counts and statuses exactly. The ports and
# fmc are the same operations in f64 apart from the order of a few sums, so over a few hundred
# steps of a contracting formation they differ by a few ulps of the largest term.
TOL_REL = 1e-9


def fnum(x):
    """A float of the export: a number, or "inf", "-inf", "nan"; None stays None."""
    if x is None:
        return None
    return float(x)


def records_from(raw, dt, obstacles, settle_from_step):
    """One rollout's record fields from a port's raw accumulators:
    ok, steps_completed, min_separation_m, collisions, safety_violations, obstacle_hits,
    obstacle_violations (each counted after the start), at_start (the four counts at t = 0),
    min_clear, last_close (the last step with a neighbour within r1, -1 for none), fe_sq,
    fe_final, fe_final_n, fe_max, fe_last, and per UAV uav_min, effort, msd."""
    steps = int(raw["steps_completed"])
    last_close = int(raw["last_close"])
    fin_n = int(raw["fe_final_n"])
    return {
        "status": "ok" if raw["ok"] else "nonfinite",
        "steps_completed": steps,
        "min_separation_m": float(raw["min_separation_m"]),
        "collisions": int(raw["collisions"]),
        "safety_violations": int(raw["safety_violations"]),
        "min_obstacle_clearance_m": float(raw["min_clear"]) if obstacles else None,
        "obstacle_hits": int(raw["obstacle_hits"]),
        "obstacle_violations": int(raw["obstacle_violations"]),
        "at_start": dict(zip(["collisions", "safety_violations", "obstacle_hits", "obstacle_violations"], map(int, raw["at_start"]))),
        "recovery_time_s": None if last_close < 0 else (math.inf if last_close == steps else (last_close + 1) * dt),
        "formation_error_final_m": float(raw["fe_final"]) / fin_n if fin_n else float(raw["fe_last"]),
        "formation_error_rms_m": math.sqrt(float(raw["fe_sq"]) / (steps + 1)),
        "formation_error_max_m": float(raw["fe_max"]) if steps >= settle_from_step else math.nan,
        "control_effort": float(sum(float(e) for e in raw["effort"])),
        "uavs": [
            {"min_separation_m": float(a), "control_effort": float(b), "max_speed_deviation_mps": float(c)}
            for a, b, c in zip(raw["uav_min"], raw["effort"], raw["msd"])
        ],
    }


def differences(ref, got, worst, where=""):
    """Every field of `ref` that `got` misses by more than the tolerance, as lines; the largest
    relative difference of the finite fields seen goes to worst[0]."""
    bad = []
    for key, want in ref.items():
        have = got.get(key)
        at = f"{where}{key}"
        if isinstance(want, dict):
            bad += differences(want, have, worst, at + ".")
        elif isinstance(want, list):
            for j, (w, h) in enumerate(zip(want, have)):
                bad += differences(w, h, worst, f"{at}[{j}].")
        elif isinstance(want, (str, float)) and key != "status" or want is None:
            w, h = fnum(want), have
            if w is None or h is None:
                if (w is None) != (h is None):
                    bad.append(f"{at}: fmc {want}, port {have}")
            elif math.isnan(w) or math.isinf(w):
                if not (w == h or (math.isnan(w) and math.isnan(h))):
                    bad.append(f"{at}: fmc {want}, port {have}")
            elif not abs(h - w) <= TOL_REL * max(1.0, abs(w)):
                worst[0] = max(worst[0], abs(h - w) / max(1.0, abs(w))) if h == h else math.inf
                bad.append(f"{at}: fmc {w!r}, port {h!r} (relative {abs(h - w) / max(1.0, abs(w)):.1e})")
            else:
                worst[0] = max(worst[0], abs(h - w) / max(1.0, abs(w)))
        elif want != have:
            bad.append(f"{at}: fmc {want}, port {have}")
    return bad


def check(doc, raws):
    """A port's raw accumulators of the export's rollouts (in their order) against fmc's
    reference metrics: (lines that differ, largest relative difference)."""
    worst = [0.0]
    bad = []
    obstacles = len(doc["rollouts"][0]["obstacles"]) if doc["rollouts"] else 0
    for row, raw in zip(doc["rollouts"], raws):
        ref = dict(row["reference"])
        got = records_from(raw, float(doc["params"]["dt"]), obstacles, doc["windows"]["settle_from_step"])
        if ref["status"] != "ok":
            # fmc's metrics of a non-finite rollout are null; only the status and step compare.
            ref = {"status": ref["status"], "steps_completed": ref["steps_completed"]}
        bad += [f"rollout {row['rollout']}: {line}" for line in differences(ref, got, worst)]
    return bad, worst[0]
