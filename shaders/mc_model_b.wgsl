// Model B in the Monte Carlo kernel: transcription of the `McTwin` of `ModelB` (src/model/b.rs). The
// controller works in model A's frames: Z up / FLU become NED / FRD through S = diag(1, -1, -1),
// R_NED = S R_B S = Rz(-psi) Ry(-theta) Rx(phi). Blocks: b0 position, b1 (psi, theta, phi),
// b2.xyz velocity, b3 Euler-angle rates.

fn rotation(x: State) -> mat3x3<f32> {
    return rotation_from_euler(x.b1.z, -x.b1.y, -x.b1.x);
}

fn cos_tilt(x: State) -> f32 {
    let th = sin_cos(x.b1.y);
    let ph = sin_cos(x.b1.z);
    return ph.y * th.y;
}

fn ctrl_pos(x: State) -> vec3<f32> {
    return vec3<f32>(x.b0.x, -x.b0.y, -x.b0.z);
}

fn ctrl_vel(x: State) -> vec3<f32> {
    return vec3<f32>(x.b2.x, -x.b2.y, -x.b2.z);
}

fn ctrl_rates(x: State) -> vec3<f32> {
    let th = sin_cos(x.b1.y);
    let ph = sin_cos(x.b1.z);
    let sth = th.x;
    let cth = th.y;
    let sph = ph.x;
    let cph = ph.y;
    let psid = x.b3.x;
    let thd = x.b3.y;
    let phid = x.b3.z;
    let w = vec3<f32>(-sth * psid + phid, cth * sph * psid + cph * thd, cth * cph * psid - sph * thd);
    return vec3<f32>(w.x, -w.y, -w.z);
}

fn altitude(x: State) -> f32 {
    return x.b0.z;
}

fn mixer(thrust: f32, tau: vec3<f32>) -> vec4<f32> {
    return mix_x(thrust, tau);
}
