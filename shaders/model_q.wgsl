// Model Q (model A's physics, unit quaternion attitude [qx, qy, qz, qw]): transcription of
// `model::q::twin` in src/model/q.rs, same names, same order of operations. Shares ParamsA,
// rotor_forces, body_torque, body_rate_dot and linear_accel with model A (params_a.wgsl).

const STATE_DIM: u32 = 13u;
const PARAM_DIM: u32 = 14u;
alias State = array<f32, 13>;

fn derivative(x: State, w_in: vec4<f32>, p: Params) -> State {
    let v = vec3<f32>(x[3], x[4], x[5]);
    let qx = x[6];
    let qy = x[7];
    let qz = x[8];
    let qw = x[9];
    let w = vec3<f32>(x[10], x[11], x[12]);
    let rf = rotor_forces(w_in, p);
    let f_l = rf.f.x + rf.f.y + rf.f.z + rf.f.w;
    let tau = body_torque(rf.f, rf.t, p);
    let two = 2.0;
    let re3 = vec3<f32>(two * (qx * qz + qw * qy), two * (qy * qz - qw * qx), 1.0 - two * (qx * qx + qy * qy));
    let v_dot = linear_accel(v, re3, f_l, p);
    let half = 0.5;
    let q_dot = vec4<f32>(
        (qw * w.x + (qy * w.z - qz * w.y)) * half,
        (qw * w.y + (qz * w.x - qx * w.z)) * half,
        (qw * w.z + (qx * w.y - qy * w.x)) * half,
        -(qx * w.x + qy * w.y + qz * w.z) * half,
    );
    let w_dot = body_rate_dot(w, tau, p);
    return State(v.x, v.y, v.z, v_dot.x, v_dot.y, v_dot.z, q_dot.x, q_dot.y, q_dot.z, q_dot.w,
        w_dot.x, w_dot.y, w_dot.z);
}

fn normalize_attitude(x: State) -> State {
    var y = x;
    let n = sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9]);
    y[6] = x[6] / n;
    y[7] = x[7] / n;
    y[8] = x[8] / n;
    y[9] = x[9] / n;
    return y;
}

fn post_step(x: State) -> State {
    return normalize_attitude(x);
}

fn pitch_guard(x: State, limit: f32) -> bool {
    return false;
}

fn is_config(c: u32) -> bool {
    return c < 3u || (c >= 6u && c < 10u);
}
