// Stage 2, twin of src/model/step/obstacle_terms.rs: obstacle IAPF with the auxiliary term (12)-(15).

fn obstacle_center(o: Obstacle, t: f32) -> vec3<f32> {
    return v3(o.center) + v3(o.vel) * t;
}

// Unit vector from the obstacle centre to the UAV (+z if they coincide) and its length.
struct Geometry {
    u: vec3<f32>,
    r: f32,
}

fn obstacle_geometry(me: UavState, center: vec3<f32>) -> Geometry {
    let rel = v3(me.pos) - center;
    let r = length(rel);
    if (r > 0.0) {
        return Geometry(rel * (1.0 / r), r);
    }
    return Geometry(vec3<f32>(0.0, 0.0, 1.0), r);
}

fn closing_speed(me: UavState, o: Obstacle, u: vec3<f32>) -> f32 {
    return -dot(v3(me.vel) - v3(o.vel), u);
}

// Obstacles of the invocation's rollout start at obstacles[obase].
fn obstacle_terms(me: UavState, t: f32, obase: u32) -> vec3<f32> {
    var vt = vec3<f32>(0.0);
    let aux = (dispatch.switches & SW_AUX) != 0u;
    for (var k = 0u; k < obstacle_count(); k++) {
        let o = obstacles[obase + k];
        let geo = obstacle_geometry(me, obstacle_center(o, t));
        let u = geo.u;
        let d_o = geo.r - o.radius;
        vt += u * obstacle_magnitude(d_o, closing_speed(me, o, u), aux);
    }
    return vt;
}
