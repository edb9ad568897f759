// Environment hooks of the Monte Carlo kernel: transcription of `mc::cpu::McEnv`
// (src/mc/cpu.rs). The kernel sets `env` before each integrator step.

struct McEnv {
    kt: vec4<f32>,
    kq: vec4<f32>,
    wind: vec3<f32>,
    force: vec3<f32>,
    torque: vec3<f32>,
}

var<private> env: McEnv;

fn env_rotors(rf: RotorForces) -> RotorForces {
    return RotorForces(rf.f * env.kt, rf.t * env.kq);
}

fn env_torque(tau: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(tau.x + env.torque.x, tau.y + env.torque.y, tau.z + env.torque.z);
}

fn env_airspeed(v: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(v.x - env.wind.x, v.y - env.wind.y, v.z - env.wind.z);
}

fn env_accel(a: vec3<f32>, inv_m: f32) -> vec3<f32> {
    return vec3<f32>(a.x + env.force.x * inv_m, a.y + env.force.y * inv_m, a.z + env.force.z * inv_m);
}
