// Environment hooks of the plain step kernel: nominal rotors in still air. Transcription of
// `model::a::twin::Still` (src/model/a.rs); the Monte Carlo kernel assembles mc_env.wgsl instead.

fn env_rotors(rf: RotorForces) -> RotorForces {
    return rf;
}

fn env_torque(tau: vec3<f32>) -> vec3<f32> {
    return tau;
}

fn env_airspeed(v: vec3<f32>) -> vec3<f32> {
    return v;
}

fn env_accel(a: vec3<f32>, inv_m: f32) -> vec3<f32> {
    return a;
}
