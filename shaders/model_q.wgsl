// Model Q (model A's physics, unit quaternion attitude [qx, qy, qz, qw]): transcription of
// `model::q::twin` in src/model/q.rs, same names, same order of operations. Shares ParamsA,
// rotor_forces, body_torque, body_rate_dot and linear_accel with model A (params_a.wgsl).

// Blocks: b0 position, b1 velocity, b2 quaternion (qx, qy, qz, qw), b3 body rates.
// CONFIG_0..3 (which blocks are configuration, integrated second by the semi-implicit Euler
// step) are generated from the model's `CONFIG` (src/engine/gpu/kernel.rs, `mc_constants`).

fn load_state(i: u32) -> State {
    let n = u.stride;
    return State(load3(0u, i), load3(3u, i), vec4<f32>(load3(6u, i), state[9u * n + i]), load3(10u, i));
}

fn store_state(i: u32, x: State) {
    let n = u.stride;
    store3(0u, i, x.b0);
    store3(3u, i, x.b1);
    store3(6u, i, x.b2.xyz);
    state[9u * n + i] = x.b2.w;
    store3(10u, i, x.b3);
}

fn derivative(x: State, w_in: vec4<f32>, p: Params, env: McEnv) -> State {
    let v = x.b1;
    let qx = x.b2.x;
    let qy = x.b2.y;
    let qz = x.b2.z;
    let qw = x.b2.w;
    let w = x.b3;
    let rf = env_rotors(env, rotor_forces(w_in, p));
    let f_l = rf.f.x + rf.f.y + rf.f.z + rf.f.w;
    let tau = env_torque(env, body_torque(rf.f, rf.t, p));
    let two = 2.0;
    let re3 = vec3<f32>(two * (qx * qz + qw * qy), two * (qy * qz - qw * qx), 1.0 - two * (qx * qx + qy * qy));
    let v_dot = env_accel(env, linear_accel(env_airspeed(env, v), re3, f_l, p), p.inv_m);
    let half = 0.5;
    let q_dot = vec4<f32>(
        (qw * w.x + (qy * w.z - qz * w.y)) * half,
        (qw * w.y + (qz * w.x - qx * w.z)) * half,
        (qw * w.z + (qx * w.y - qy * w.x)) * half,
        -(qx * w.x + qy * w.y + qz * w.z) * half,
    );
    let w_dot = body_rate_dot(w, tau, p);
    return State(v, v_dot, q_dot, w_dot);
}

fn normalize_attitude(x: State) -> State {
    let q = x.b2;
    let inv_n = 1.0 / sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w);
    return State(x.b0, x.b1, q * inv_n, x.b3);
}

fn post_step(x: State) -> State {
    return normalize_attitude(x);
}

fn pitch_guard(x: State, limit: f32) -> bool {
    return false;
}
