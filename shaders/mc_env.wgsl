// The environment of one step and its hooks in the derivatives: transcription of
// `engine::cpu::McEnv` (src/engine/cpu/mod.rs), handed to `derivative` and `integrate` as an argument. The
// plain plan (held inputs) integrates in `still_env()`.

struct McEnv {
    kt: vec4<f32>,
    kq: vec4<f32>,
    wind: vec3<f32>,
    force: vec3<f32>,
    torque: vec3<f32>,
}

// Nominal rotors in still air, no external force (`McEnv::still`).
fn still_env() -> McEnv {
    return McEnv(vec4<f32>(1.0), vec4<f32>(1.0), vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0));
}

fn env_rotors(e: McEnv, rf: RotorForces) -> RotorForces {
    return RotorForces(rf.f * e.kt, rf.t * e.kq);
}

fn env_torque(e: McEnv, tau: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(tau.x + e.torque.x, tau.y + e.torque.y, tau.z + e.torque.z);
}

fn env_airspeed(e: McEnv, v: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(v.x - e.wind.x, v.y - e.wind.y, v.z - e.wind.z);
}

fn env_accel(e: McEnv, a: vec3<f32>, inv_m: f32) -> vec3<f32> {
    return vec3<f32>(a.x + e.force.x * inv_m, a.y + e.force.y * inv_m, a.z + e.force.z * inv_m);
}
