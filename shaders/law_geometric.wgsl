// `kind = "geometric"`: transcription of `laws::geometric::wrench_twin` (src/laws/geometric.rs),
// the SE(3) controller of Lee, Leok and McClamroch in model A's frames (NED, FRD: the paper's
// own). Gains from the law's uniform block `ctrl.law` (`GeometricUniforms`, generated); mass,
// gravity and inertia from the built-in loops' constants `ctrl` (the twin rounds them alike).
// No state.

struct LawState {
    unused: f32,
}

fn law_load(o: u32, i: u32) -> LawState {
    return LawState(0.0);
}

fn law_store(o: u32, i: u32, st: LawState) {
}

fn law_tick(t: LawIn, st: LawState) -> LawOut {
    let k_x = ctrl.law.k_x.xyz;
    let k_v = ctrl.law.k_v.xyz;
    let e_x = ctrl_pos(t.x) - t.p_ref;
    let e_v = ctrl_vel(t.x) - t.v_ref;
    let f = vec3<f32>(
        k_x.x * e_x.x + k_v.x * e_v.x - t.a_ref.x,
        k_x.y * e_x.y + k_v.y * e_v.y - t.a_ref.y,
        k_x.z * e_x.z + k_v.z * e_v.z - t.a_ref.z + ctrl.g,
    );
    let b3 = f * (1.0 / sqrt(dot3(f, f)));
    let b1c = vec3<f32>(t.heading.y, t.heading.x, 0.0);
    let b2u = cross3(b3, b1c);
    let b2 = b2u * (1.0 / sqrt(dot3(b2u, b2u)));
    let b1 = cross3(b2, b3);
    let r = rotation(t.x);
    let e_r = vec3<f32>(
        (dot3(b3, r[1]) - dot3(r[2], b2)) * 0.5,
        (dot3(b1, r[2]) - dot3(r[0], b3)) * 0.5,
        (dot3(b2, r[0]) - dot3(r[1], b1)) * 0.5,
    );
    let w = ctrl_rates(t.x);
    let alpha = vec3<f32>(
        -(ctrl.law.k_r * e_r.x) - ctrl.law.k_w * w.x,
        -(ctrl.law.k_r * e_r.y) - ctrl.law.k_w * w.y,
        -(ctrl.law.k_r * e_r.z) - ctrl.law.k_w * w.z,
    );
    let j = ctrl.inertia.xyz;
    let iw = vec3<f32>(j.x * w.x, j.y * w.y, j.z * w.z);
    let gyro = cross3(w, iw);
    let tau = vec3<f32>(j.x * alpha.x + gyro.x, j.y * alpha.y + gyro.y, j.z * alpha.z + gyro.z);
    let thrust = ctrl.m * dot3(f, r[2]);
    return LawOut(mixer(thrust, tau), st);
}
