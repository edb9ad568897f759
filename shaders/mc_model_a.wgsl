// Model A in the Monte Carlo kernel: transcription of `mc::cpu::McA` (src/mc/cpu.rs).

// Columns [b1, b2, b3] of Rz(psi) Ry(theta) Rx(phi).
fn rotation(x: State) -> mat3x3<f32> {
    let ph = sin_cos(x.b2.x);
    let th = sin_cos(x.b2.y);
    let ps = sin_cos(x.b2.z);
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

fn cos_tilt(x: State) -> f32 {
    let ph = sin_cos(x.b2.x);
    let th = sin_cos(x.b2.y);
    return ph.y * th.y;
}

fn ctrl_pos(x: State) -> vec3<f32> {
    return x.b0;
}

fn ctrl_vel(x: State) -> vec3<f32> {
    return x.b1;
}

fn ctrl_rates(x: State) -> vec3<f32> {
    return x.b3;
}

fn altitude(x: State) -> f32 {
    return -x.b0.z;
}

fn mixer(thrust: f32, tau: vec3<f32>) -> vec4<f32> {
    return mix_motors(thrust, tau);
}
