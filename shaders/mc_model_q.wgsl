// Model Q in the Monte Carlo kernel: transcription of the `McTwin` of `ModelQ` (src/model/q.rs) and
// `control::twin::rotation_from_quaternion`.

fn rotation(x: State) -> mat3x3<f32> {
    let qx = x.b2.x;
    let qy = x.b2.y;
    let qz = x.b2.z;
    let qw = x.b2.w;
    let one = 1.0;
    let two = 2.0;
    return mat3x3<f32>(
        vec3<f32>(one - two * (qy * qy + qz * qz), two * (qx * qy + qw * qz), two * (qx * qz - qw * qy)),
        vec3<f32>(two * (qx * qy - qw * qz), one - two * (qx * qx + qz * qz), two * (qy * qz + qw * qx)),
        vec3<f32>(two * (qx * qz + qw * qy), two * (qy * qz - qw * qx), one - two * (qx * qx + qy * qy)),
    );
}

fn cos_tilt(x: State) -> f32 {
    return 1.0 - 2.0 * (x.b2.x * x.b2.x + x.b2.y * x.b2.y);
}

// ctrl_pos, ctrl_vel, ctrl_rates, altitude, mixer: mc_ned.wgsl.
