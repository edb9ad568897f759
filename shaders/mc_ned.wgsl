// The controller's view of models A and Q, whose states are already NED / FRD with body rates:
// transcription of the `view`, `position`, `altitude` and `mix` of the `McTwin` of `ModelA` / `ModelQ` (src/model/a.rs, q.rs).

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
