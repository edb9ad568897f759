// Model A (Newton-Euler, ZYX Euler angles, NED, "+" layout): transcription of
// `model::a::twin` in src/model/a.rs, same names, same order of operations.

// Blocks: b0 position, b1 velocity, b2.xyz (phi, theta, psi), b3 body rates.
// CONFIG_0..3 (which blocks are configuration, integrated second by the semi-implicit Euler
// step) are generated from the model's `CONFIG` (src/engine/gpu/kernel.rs, `mc_constants`).

// load_state / store_state: state12.wgsl.

// ParamsA, load_params, rotor_forces, body_torque, body_rate_dot, linear_accel: params_a.wgsl.

fn derivative(x: State, w_in: vec4<f32>, p: Params, env: McEnv) -> State {
    let v = x.b1;
    let w = x.b3;
    let ph = sin_cos(x.b2.x);
    let th = sin_cos(x.b2.y);
    let ps = sin_cos(x.b2.z);
    let sph = ph.x;
    let cph = ph.y;
    let sth = th.x;
    let cth = th.y;
    let sps = ps.x;
    let cps = ps.y;
    let inv_cth = 1.0 / cth;
    let tth = sth * inv_cth;

    let rf = env_rotors(env, rotor_forces(w_in, p));
    let f_l = rf.f.x + rf.f.y + rf.f.z + rf.f.w;
    let tau = env_torque(env, body_torque(rf.f, rf.t, p));
    let re3 = vec3<f32>(cph * sth * cps + sph * sps, cph * sth * sps - sph * cps, cph * cth);
    let v_dot = env_accel(env, linear_accel(env_airspeed(env, v), re3, f_l, p), p.inv_m);
    let eta_dot = vec3<f32>(
        w.x + sph * tth * w.y + cph * tth * w.z,
        cph * w.y - sph * w.z,
        (sph * w.y + cph * w.z) * inv_cth,
    );
    let w_dot = body_rate_dot(w, tau, p);
    return State(v, v_dot, vec4<f32>(eta_dot, 0.0), w_dot);
}

fn post_step(x: State) -> State {
    return x;
}

fn pitch_guard(x: State, limit: f32) -> bool {
    return abs(x.b2.y) >= limit;
}
