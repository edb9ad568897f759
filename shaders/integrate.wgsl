// Integrators: transcription of `integrator::twin` (src/integrator.rs), input `w` and environment
// `e` (mc_env.wgsl) held over the step. CONFIG_0..3 are generated (`mc_constants`); assembled
// after a model file, which provides Params, load_params, load_state, store_state, derivative,
// post_step and pitch_guard.

// 0 = euler, 1 = semi_implicit_euler, 2 = rk4 (`Integrator::code`), fixed per pipeline.
override INTEGRATOR: u32 = 2u;

fn axpy(x: State, h: f32, k: State) -> State {
    return State(x.b0 + h * k.b0, x.b1 + h * k.b1, x.b2 + h * k.b2, x.b3 + h * k.b3);
}

fn euler_step(x: State, w: vec4<f32>, p: Params, e: McEnv, dt: f32) -> State {
    let k1 = derivative(x, w, p, e);
    return post_step(axpy(x, dt, k1));
}

fn semi_implicit_euler_step(x: State, w: vec4<f32>, p: Params, e: McEnv, dt: f32) -> State {
    let k1 = derivative(x, w, p, e);
    let xv = State(
        select(x.b0 + dt * k1.b0, x.b0, CONFIG_0),
        select(x.b1 + dt * k1.b1, x.b1, CONFIG_1),
        select(x.b2 + dt * k1.b2, x.b2, CONFIG_2),
        select(x.b3 + dt * k1.b3, x.b3, CONFIG_3),
    );
    let k2 = derivative(xv, w, p, e);
    return post_step(State(
        select(xv.b0, x.b0 + dt * k2.b0, CONFIG_0),
        select(xv.b1, x.b1 + dt * k2.b1, CONFIG_1),
        select(xv.b2, x.b2 + dt * k2.b2, CONFIG_2),
        select(xv.b3, x.b3 + dt * k2.b3, CONFIG_3),
    ));
}

fn rk4_step(x: State, w: vec4<f32>, p: Params, e: McEnv, dt: f32) -> State {
    let h2 = dt * 0.5;
    let h6 = dt / 6.0;
    let two = 2.0;
    let k1 = derivative(x, w, p, e);
    let k2 = derivative(axpy(x, h2, k1), w, p, e);
    let k3 = derivative(axpy(x, h2, k2), w, p, e);
    let k4 = derivative(axpy(x, dt, k3), w, p, e);
    return post_step(State(
        x.b0 + h6 * (k1.b0 + two * k2.b0 + two * k3.b0 + k4.b0),
        x.b1 + h6 * (k1.b1 + two * k2.b1 + two * k3.b1 + k4.b1),
        x.b2 + h6 * (k1.b2 + two * k2.b2 + two * k3.b2 + k4.b2),
        x.b3 + h6 * (k1.b3 + two * k2.b3 + two * k3.b3 + k4.b3),
    ));
}

fn integrate(x: State, w: vec4<f32>, p: Params, e: McEnv, dt: f32) -> State {
    if (INTEGRATOR == 0u) {
        return euler_step(x, w, p, e, dt);
    } else if (INTEGRATOR == 1u) {
        return semi_implicit_euler_step(x, w, p, e, dt);
    }
    return rk4_step(x, w, p, e, dt);
}

// WGSL has no isnan/isinf, and compilers may assume finite floats: test the bits. Finite iff
// every |bits| is below the all-ones exponent: one unsigned max per component and a
// single compare, instead of a compare and a conjunction per component (lavapipe model A RK4:
// +3 %). Exact: the same answer as the twin's per-component `finite`.
fn all_finite(x: State) -> bool {
    let m = max(max(max3(x.b0), max3(x.b1)), max(max3(x.b2.xyz), max3(x.b3)));
    return max(m, bitcast<u32>(x.b2.w) & 0x7fffffffu) < 0x7f800000u;
}

fn max3(v: vec3<f32>) -> u32 {
    let b = bitcast<vec3<u32>>(v) & vec3<u32>(0x7fffffffu);
    return max(max(b.x, b.y), b.z);
}

// 2D dispatch: one dimension stops at 65535 workgroups.
fn drone_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * (nwg.x * WORKGROUP_SIZE);
}
