// Model A (Newton-Euler, ZYX Euler angles, NED, "+" layout): transcription of
// `model::a::twin` in src/model/a.rs, same names, same order of operations.

const STATE_DIM: u32 = 12u;
const PARAM_DIM: u32 = 14u;
alias State = array<f32, 12>;

// ParamsA, load_params, rotor_forces, body_torque, body_rate_dot, linear_accel: params_a.wgsl.

fn derivative(x: State, w_in: vec4<f32>, p: Params) -> State {
    let v = vec3<f32>(x[3], x[4], x[5]);
    let w = vec3<f32>(x[9], x[10], x[11]);
    let ph = sin_cos(x[6]);
    let th = sin_cos(x[7]);
    let ps = sin_cos(x[8]);
    let sph = ph.x;
    let cph = ph.y;
    let sth = th.x;
    let cth = th.y;
    let sps = ps.x;
    let cps = ps.y;
    let tth = sth / cth;

    let rf = rotor_forces(w_in, p);
    let f_l = rf.f.x + rf.f.y + rf.f.z + rf.f.w;
    let tau = body_torque(rf.f, rf.t, p);
    let re3 = vec3<f32>(cph * sth * cps + sph * sps, cph * sth * sps - sph * cps, cph * cth);
    let v_dot = linear_accel(v, re3, f_l, p);
    let eta_dot = vec3<f32>(
        w.x + sph * tth * w.y + cph * tth * w.z,
        cph * w.y - sph * w.z,
        (sph * w.y + cph * w.z) / cth,
    );
    let w_dot = body_rate_dot(w, tau, p);
    return State(v.x, v.y, v.z, v_dot.x, v_dot.y, v_dot.z, eta_dot.x, eta_dot.y, eta_dot.z,
        w_dot.x, w_dot.y, w_dot.z);
}

fn post_step(x: State) -> State {
    return x;
}

fn pitch_guard(x: State, limit: f32) -> bool {
    return abs(x[7]) >= limit;
}

// Semi-implicit Euler: which components are configuration (integrated second).
fn is_config(c: u32) -> bool {
    return c < 3u || (c >= 6u && c < 9u);
}
