// Parameters and force/torque helpers shared by model A and model Q: transcription of the
// helpers in `model::a::twin` (src/model/a.rs).

struct ParamsA {
    m: f32,
    g: f32,
    ixx: f32,
    iyy: f32,
    izz: f32,
    l: f32,
    c_t: f32,
    c_q: f32,
    d_v: vec3<f32>,
    d_omega: vec3<f32>,
    // 1 / m and 1 / I, computed once per load.
    inv_m: f32,
    inv_i: vec3<f32>,
}
alias Params = ParamsA;

fn load_params(i: u32) -> Params {
    let n = u.stride;
    var p: Params;
    p.m = params[i];
    p.g = params[n + i];
    p.ixx = params[2u * n + i];
    p.iyy = params[3u * n + i];
    p.izz = params[4u * n + i];
    p.l = params[5u * n + i];
    p.c_t = params[6u * n + i];
    p.c_q = params[7u * n + i];
    p.d_v = vec3<f32>(params[8u * n + i], params[9u * n + i], params[10u * n + i]);
    p.d_omega = vec3<f32>(params[11u * n + i], params[12u * n + i], params[13u * n + i]);
    p.inv_m = 1.0 / p.m;
    p.inv_i = vec3<f32>(1.0 / p.ixx, 1.0 / p.iyy, 1.0 / p.izz);
    return p;
}

fn rotor_forces(w: vec4<f32>, p: Params) -> RotorForces {
    let w2 = vec4<f32>(w.x * w.x, w.y * w.y, w.z * w.z, w.w * w.w);
    return RotorForces(w2 * p.c_t, w2 * p.c_q);
}

fn body_torque(f: vec4<f32>, t: vec4<f32>, p: Params) -> vec3<f32> {
    return vec3<f32>(p.l * (f.y - f.w), p.l * (f.x - f.z), t.x - t.y + t.z - t.w);
}

fn body_rate_dot(w: vec3<f32>, tau: vec3<f32>, p: Params) -> vec3<f32> {
    return vec3<f32>(
        (tau.x + (p.iyy - p.izz) * w.y * w.z - p.d_omega.x * w.x) * p.inv_i.x,
        (tau.y + (p.izz - p.ixx) * w.z * w.x - p.d_omega.y * w.y) * p.inv_i.y,
        (tau.z + (p.ixx - p.iyy) * w.x * w.y - p.d_omega.z * w.z) * p.inv_i.z,
    );
}

fn linear_accel(v: vec3<f32>, re3: vec3<f32>, f_l: f32, p: Params) -> vec3<f32> {
    let a = f_l * p.inv_m;
    return vec3<f32>(
        -(re3.x * a) - p.d_v.x * v.x * p.inv_m,
        -(re3.y * a) - p.d_v.y * v.y * p.inv_m,
        p.g - re3.z * a - p.d_v.z * v.z * p.inv_m,
    );
}

