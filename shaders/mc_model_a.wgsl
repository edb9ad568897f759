// Model A in the Monte Carlo kernel: transcription of the `McTwin` of `ModelA` (src/model/a.rs).

fn rotation(x: State) -> mat3x3<f32> {
    return rotation_from_euler(x.b2.x, x.b2.y, x.b2.z);
}

fn cos_tilt(x: State) -> f32 {
    let ph = sin_cos(x.b2.x);
    let th = sin_cos(x.b2.y);
    return ph.y * th.y;
}

// ctrl_pos, ctrl_vel, ctrl_rates, altitude, mixer: mc_ned.wgsl.
