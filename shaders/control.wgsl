// Cascaded PID for the "+" layout: transcription of `control::twin` (src/control.rs), same names,
// same order of operations. Constants come from the uniform `ctrl` (binding 6 of mc.wgsl), whose
// struct `CtrlUniforms` is generated from the field list of `control::twin::ControlParams`.

// Columns [b1, b2, b3] of Rz(psi) Ry(theta) Rx(phi): `engine::cpu::rotation_from_euler`.
fn rotation_from_euler(phi: f32, theta: f32, psi: f32) -> mat3x3<f32> {
    let ph = sin_cos(phi);
    let th = sin_cos(theta);
    let ps = sin_cos(psi);
    let sph = ph.x;
    let cph = ph.y;
    let sth = th.x;
    let cth = th.y;
    let sps = ps.x;
    let cps = ps.y;
    return mat3x3<f32>(
        vec3<f32>(cth * cps, cth * sps, -sth),
        vec3<f32>(sph * sth * cps - cph * sps, sph * sth * sps + cph * cps, sph * cth),
        vec3<f32>(cph * sth * cps + sph * sps, cph * sth * sps - sph * cps, cph * cth),
    );
}

struct ControlState {
    vel_int: vec3<f32>,
    rate_int: vec3<f32>,
}

struct PidOut {
    w: vec4<f32>,
    st: ControlState,
}

fn min_l(a: f32, b: f32) -> f32 {
    return select(a, b, a >= b);
}

fn max_l(a: f32, b: f32) -> f32 {
    return select(b, a, a >= b);
}

fn clamp_l(x: f32, lo: f32, hi: f32) -> f32 {
    return min_l(max_l(x, lo), hi);
}

fn dot3(a: vec3<f32>, b: vec3<f32>) -> f32 {
    return a.x * b.x + a.y * b.y + a.z * b.z;
}

fn cross3(a: vec3<f32>, b: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}

fn clamp_norm(v: vec3<f32>, max_n: f32) -> vec3<f32> {
    let n2 = dot3(v, v);
    let over = !(max_n * max_n >= n2);
    let s = select(1.0, max_n / sqrt(select(1.0, n2, over)), over);
    return v * s;
}

fn clamp_each(v: vec3<f32>, lim: f32) -> vec3<f32> {
    return vec3<f32>(clamp_l(v.x, -lim, lim), clamp_l(v.y, -lim, lim), clamp_l(v.z, -lim, lim));
}

fn integrate_clamped(int_: vec3<f32>, e: vec3<f32>, h: f32, lim: f32) -> vec3<f32> {
    return clamp_each(vec3<f32>(int_.x + e.x * h, int_.y + e.y * h, int_.z + e.z * h), lim);
}

// Position loop: the velocity setpoint towards `p_ref`.
fn position_loop(p: vec3<f32>, p_ref: vec3<f32>) -> vec3<f32> {
    return clamp_norm((p_ref - p) * ctrl.position_p, ctrl.max_velocity);
}

// A velocity command limited as the position loop limits its own.
fn velocity_setpoint(v_cmd: vec3<f32>) -> vec3<f32> {
    return clamp_norm(v_cmd, ctrl.max_velocity);
}

// A body-rate command limited as the attitude loop limits its own.
fn rate_setpoint(w_cmd: vec3<f32>) -> vec3<f32> {
    return clamp_norm(w_cmd, ctrl.max_rate);
}

struct AttitudeOut {
    thrust: f32,
    w_sp: vec3<f32>,
    st: ControlState,
}

// Velocity and attitude loops: collective thrust and the body-rate setpoint; `r` holds the
// columns [b1, b2, b3] of the body -> inertial rotation.
fn attitude_loop(v_sp: vec3<f32>, v: vec3<f32>, r: mat3x3<f32>, heading: vec2<f32>, st_in: ControlState, h: f32) -> AttitudeOut {
    var st = st_in;
    let e_v = v_sp - v;
    st.vel_int = integrate_clamped(st.vel_int, e_v, h, ctrl.integral_limit);
    let a_sp = vec3<f32>(
        e_v.x * ctrl.velocity_p + st.vel_int.x * ctrl.velocity_i,
        e_v.y * ctrl.velocity_p + st.vel_int.y * ctrl.velocity_i,
        e_v.z * ctrl.velocity_p + st.vel_int.z * ctrl.velocity_i,
    );
    var f = vec3<f32>(-a_sp.x, -a_sp.y, ctrl.g - a_sp.z);
    f.z = max_l(f.z, 0.1 * ctrl.g);
    let horiz2 = f.x * f.x + f.y * f.y;
    let horiz_max = f.z * ctrl.tan_max_tilt;
    let over = !(horiz_max * horiz_max >= horiz2);
    let s = select(1.0, horiz_max / sqrt(select(1.0, horiz2, over)), over);
    f.x = f.x * s;
    f.y = f.y * s;
    let b3 = f * (1.0 / sqrt(dot3(f, f)));
    let xc = vec3<f32>(heading.y, heading.x, 0.0);
    let b2u = cross3(b3, xc);
    let b2 = b2u * (1.0 / sqrt(dot3(b2u, b2u)));
    let b1 = cross3(b2, b3);
    let e_r = vec3<f32>(
        (dot3(b3, r[1]) - dot3(r[2], b2)) * 0.5,
        (dot3(b1, r[2]) - dot3(r[0], b3)) * 0.5,
        (dot3(b2, r[0]) - dot3(r[1], b1)) * 0.5,
    );
    let w_sp = clamp_norm(e_r * -ctrl.attitude_p, ctrl.max_rate);
    let thrust = ctrl.m * dot3(f, r[2]);
    return AttitudeOut(thrust, w_sp, st);
}

struct RateOut {
    tau: vec3<f32>,
    st: ControlState,
}

// Rate loop: the body torque that tracks `w_sp` from the body rates `w`.
fn rate_loop(w_sp: vec3<f32>, w: vec3<f32>, st_in: ControlState, h: f32) -> RateOut {
    var st = st_in;
    let e_w = w_sp - w;
    st.rate_int = integrate_clamped(st.rate_int, e_w, h, ctrl.integral_limit);
    let alpha = vec3<f32>(
        e_w.x * ctrl.rate_p + st.rate_int.x * ctrl.rate_i,
        e_w.y * ctrl.rate_p + st.rate_int.y * ctrl.rate_i,
        e_w.z * ctrl.rate_p + st.rate_int.z * ctrl.rate_i,
    );
    let inertia = ctrl.inertia.xyz;
    let iw = vec3<f32>(inertia.x * w.x, inertia.y * w.y, inertia.z * w.z);
    let gyro = cross3(w, iw);
    let tau = vec3<f32>(inertia.x * alpha.x + gyro.x, inertia.y * alpha.y + gyro.y, inertia.z * alpha.z + gyro.z);
    return RateOut(tau, st);
}

// The whole cascade: position_loop, attitude_loop, rate_loop, mixer.
fn pid_control(p: vec3<f32>, v: vec3<f32>, r: mat3x3<f32>, w: vec3<f32>, p_ref: vec3<f32>, heading: vec2<f32>, st_in: ControlState, h: f32) -> PidOut {
    let v_sp = position_loop(p, p_ref);
    let att = attitude_loop(v_sp, v, r, heading, st_in, h);
    let rr = rate_loop(att.w_sp, w, att.st, h);
    return PidOut(mixer(att.thrust, rr.tau), rr.st);
}

// "+" mixer (`mix` in the twin; WGSL has a builtin of that name).
fn mix_motors(thrust: f32, tau: vec3<f32>) -> vec4<f32> {
    let half = 0.5;
    let s13 = (thrust + tau.z * ctrl.inv_kq) * half;
    let s24 = (thrust - tau.z * ctrl.inv_kq) * half;
    let f = vec4<f32>(
        (s13 + tau.y * ctrl.inv_l) * half,
        (s24 + tau.x * ctrl.inv_l) * half,
        (s13 - tau.y * ctrl.inv_l) * half,
        (s24 - tau.x * ctrl.inv_l) * half,
    );
    return vec4<f32>(
        sqrt(clamp_l(f.x * ctrl.inv_c_t, ctrl.w2_min, ctrl.w2_max)),
        sqrt(clamp_l(f.y * ctrl.inv_c_t, ctrl.w2_min, ctrl.w2_max)),
        sqrt(clamp_l(f.z * ctrl.inv_c_t, ctrl.w2_min, ctrl.w2_max)),
        sqrt(clamp_l(f.w * ctrl.inv_c_t, ctrl.w2_min, ctrl.w2_max)),
    );
}

// "x" mixer of model B: transcription of `control::twin::mix_x`.
fn mix_x(thrust: f32, tau: vec3<f32>) -> vec4<f32> {
    let quarter = 0.25;
    let bx = tau.x * ctrl.two_over_b;
    let by = tau.y * ctrl.two_over_a;
    let cz = -tau.z * ctrl.inv_k_q_b;
    let f = vec4<f32>(
        (thrust + bx + by + cz) * quarter,
        (thrust + bx - by - cz) * quarter,
        (thrust - bx + by - cz) * quarter,
        (thrust - bx - by + cz) * quarter,
    );
    return vec4<f32>(
        clamp_l(f.x, ctrl.f_min, ctrl.f_max),
        clamp_l(f.y, ctrl.f_min, ctrl.f_max),
        clamp_l(f.z, ctrl.f_min, ctrl.f_max),
        clamp_l(f.w, ctrl.f_min, ctrl.f_max),
    );
}
