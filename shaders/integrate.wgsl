// Integrators and entry points: transcription of `integrator::twin` (src/integrator.rs) and of
// the CPU backend's lane loop (src/backend/cpu.rs). Assembled after a model file, which provides
// State, STATE_DIM, Params, load_params, derivative, post_step, pitch_guard and is_config.

// 0 = euler, 1 = semi_implicit_euler, 2 = rk4 (`Integrator::code`), fixed per pipeline.
override INTEGRATOR: u32 = 2u;

fn axpy(x: State, h: f32, k: State) -> State {
    var o: State;
    for (var c = 0u; c < STATE_DIM; c++) {
        o[c] = x[c] + h * k[c];
    }
    return o;
}

fn euler_step(x: State, w: vec4<f32>, p: Params, dt: f32) -> State {
    let k1 = derivative(x, w, p);
    return post_step(axpy(x, dt, k1));
}

fn semi_implicit_euler_step(x: State, w: vec4<f32>, p: Params, dt: f32) -> State {
    let k1 = derivative(x, w, p);
    var xv = x;
    for (var c = 0u; c < STATE_DIM; c++) {
        if (!is_config(c)) {
            xv[c] = x[c] + dt * k1[c];
        }
    }
    let k2 = derivative(xv, w, p);
    var o = xv;
    for (var c = 0u; c < STATE_DIM; c++) {
        if (is_config(c)) {
            o[c] = x[c] + dt * k2[c];
        }
    }
    return post_step(o);
}

fn rk4_step(x: State, w: vec4<f32>, p: Params, dt: f32) -> State {
    let h2 = dt * 0.5;
    let h6 = dt / 6.0;
    let two = 2.0;
    let k1 = derivative(x, w, p);
    let k2 = derivative(axpy(x, h2, k1), w, p);
    let k3 = derivative(axpy(x, h2, k2), w, p);
    let k4 = derivative(axpy(x, dt, k3), w, p);
    var o: State;
    for (var c = 0u; c < STATE_DIM; c++) {
        o[c] = x[c] + h6 * (k1[c] + two * k2[c] + two * k3[c] + k4[c]);
    }
    return post_step(o);
}

fn integrate(x: State, w: vec4<f32>, p: Params, dt: f32) -> State {
    if (INTEGRATOR == 0u) {
        return euler_step(x, w, p, dt);
    } else if (INTEGRATOR == 1u) {
        return semi_implicit_euler_step(x, w, p, dt);
    }
    return rk4_step(x, w, p, dt);
}

fn load_state(i: u32) -> State {
    var x: State;
    for (var c = 0u; c < STATE_DIM; c++) {
        x[c] = state[c * u.stride + i];
    }
    return x;
}

fn store_state(i: u32, x: State) {
    for (var c = 0u; c < STATE_DIM; c++) {
        state[c * u.stride + i] = x[c];
    }
}

fn all_finite(x: State) -> bool {
    var ok = true;
    for (var c = 0u; c < STATE_DIM; c++) {
        ok = ok && is_finite(x[c]);
    }
    return ok;
}

// 2D dispatch: one dimension stops at 65535 workgroups.
fn drone_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * (nwg.x * WORKGROUP_SIZE);
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn step(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = drone_index(gid, nwg);
    if (i >= u.count) {
        return;
    }
    if (status[i] != STATUS_ACTIVE) {
        return;
    }
    var x = load_state(i);
    let w = load_input(i);
    let p = load_params(i);
    for (var s = 0u; s < u.steps; s++) {
        let nx = integrate(x, w, p, u.dt);
        if (!all_finite(nx)) {
            status[i] = STATUS_NON_FINITE;
            event_step[i] = u.base_step + s + 1u;
            break;
        }
        x = nx;
        if (pitch_guard(x, u.pitch_limit)) {
            status[i] = STATUS_PITCH_GUARD;
            event_step[i] = u.base_step + s + 1u;
            break;
        }
    }
    store_state(i, x);
}

// Overwrites each drone's state with its derivative xdot (validation only).
@compute @workgroup_size(WORKGROUP_SIZE)
fn derivatives(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = drone_index(gid, nwg);
    if (i >= u.count) {
        return;
    }
    store_state(i, derivative(load_state(i), load_input(i), load_params(i)));
}
