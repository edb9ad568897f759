// Model B (Euler-Lagrange via the Newton-Euler route, Z up, "x" layout): transcription of
// `model::b::twin` in src/model/b.rs, same names, same order of operations.

// Blocks: b0 position, b1 (psi, theta, phi), b2.xyz velocity, b3 Euler-angle rates.
// CONFIG_0..3 (which blocks are configuration, integrated second by the semi-implicit Euler
// step) are generated from the model's `CONFIG` (src/engine/gpu/kernel.rs, `mc_constants`).

// load_state / store_state: state12.wgsl.

struct ParamsB {
    m: f32,
    g: f32,
    ixx: f32,
    iyy: f32,
    izz: f32,
    a: f32,
    b: f32,
    k_q: f32,
    // 1 / m and 1 / I, computed once per load.
    inv_m: f32,
    inv_i: vec3<f32>,
}
alias Params = ParamsB;

fn load_params(i: u32) -> Params {
    let n = u.stride;
    let m = params[i];
    let ixx = params[2u * n + i];
    let iyy = params[3u * n + i];
    let izz = params[4u * n + i];
    return ParamsB(m, params[n + i], ixx, iyy, izz, params[5u * n + i], params[6u * n + i],
        params[7u * n + i], 1.0 / m, vec3<f32>(1.0 / ixx, 1.0 / iyy, 1.0 / izz));
}

fn body_torque_ft(f: vec4<f32>, t: vec4<f32>, p: Params) -> vec3<f32> {
    let half = 0.5;
    return vec3<f32>(
        p.b * half * (f.x + f.y - f.z - f.w),
        -(p.a * half) * (f.x - f.y + f.z - f.w),
        p.k_q * (t.x - t.y - t.z + t.w),
    );
}

fn derivative(x: State, u_in: vec4<f32>, p: Params, env: McEnv) -> State {
    let psid = x.b3.x;
    let thd = x.b3.y;
    let phid = x.b3.z;
    let ps = sin_cos(x.b1.x);
    let th = sin_cos(x.b1.y);
    let ph = sin_cos(x.b1.z);
    let sps = ps.x;
    let cps = ps.y;
    let sth = th.x;
    let cth = th.y;
    let sph = ph.x;
    let cph = ph.y;
    let inv_cth = 1.0 / cth;
    let tth = sth * inv_cth;

    let rf = env_rotors(env, RotorForces(u_in, u_in));
    let f = rf.f;
    let f_s = f.x + f.y + f.z + f.w;
    let tau = env_torque(env, body_torque_ft(f, rf.t, p));
    let re3 = vec3<f32>(cph * sth * cps + sph * sps, cph * sth * sps - sph * cps, cph * cth);
    let a = f_s * p.inv_m;
    let r_ddot = env_accel(env, vec3<f32>(re3.x * a, re3.y * a, re3.z * a - p.g), p.inv_m);

    let w = vec3<f32>(-sth * psid + phid, cth * sph * psid + cph * thd, cth * cph * psid - sph * thd);
    let w_dot = vec3<f32>(
        (tau.x + (p.iyy - p.izz) * w.y * w.z) * p.inv_i.x,
        (tau.y + (p.izz - p.ixx) * w.z * w.x) * p.inv_i.y,
        (tau.z + (p.ixx - p.iyy) * w.x * w.y) * p.inv_i.z,
    );
    let wdot_qd = vec3<f32>(
        -cth * thd * psid,
        (cth * cph * phid - sth * sph * thd) * psid - sph * phid * thd,
        -(sth * cph * thd + cth * sph * phid) * psid - cph * phid * thd,
    );
    let e = w_dot - wdot_qd;
    let qa_ddot = vec3<f32>(
        (sph * e.y + cph * e.z) * inv_cth,
        cph * e.y - sph * e.z,
        e.x + sph * tth * e.y + cph * tth * e.z,
    );
    return State(x.b2.xyz, x.b3, vec4<f32>(r_ddot, 0.0), qa_ddot);
}

fn post_step(x: State) -> State {
    return x;
}

fn pitch_guard(x: State, limit: f32) -> bool {
    return abs(x.b1.y) >= limit;
}
