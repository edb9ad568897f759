// Shared by every quadbatch kernel. Assembled after a prelude generated in src/backend/gpu/shaders.rs
// (WORKGROUP_SIZE, the sin_cos constants and the STATUS_* codes of `quadbatch::Status` come from Rust, never typed
// twice; so do the Monte Carlo kernel's constants, src/engine/gpu/kernel.rs) and before the
// kernel's bindings (step.wgsl or mc.wgsl), which declare `u` (with a `stride` field), `state` and
// `params` as used here and by the model files.

// A state vector in four blocks held in registers (function-scope arrays with loop indexing
// end up in memory on some drivers: 30x slower on llvmpipe). Columns of the SoA buffers map to
// blocks in order: b0 = columns 0-2, b1 = 3-5, b2 = 6-8 (and 9 for model Q's quaternion; w
// stays 0 for models A and B), b3 = the last three. Each model file provides load_state and
// store_state.
struct State {
    b0: vec3<f32>,
    b1: vec3<f32>,
    b2: vec4<f32>,
    b3: vec3<f32>,
}

// Rotor thrusts [N] and reaction torques [N m], as the environment hooks see them.
struct RotorForces {
    f: vec4<f32>,
    t: vec4<f32>,
}

// Twin of `lane::sin_cos`: WGSL's sin/cos are only guaranteed to 2^-11 absolute, so every kernel
// uses this Cody-Waite reduction and the same minimax polynomials as the CPU backend.
fn sin_cos(x: f32) -> vec2<f32> {
    let j = round(x * FRAC_2_PI);
    let r = ((x - j * PIO2_1) - j * PIO2_2) - j * PIO2_3;
    let z = r * r;
    let s = r + r * z * (SIN_C1 + z * (SIN_C2 + z * SIN_C3));
    let c = 1.0 - 0.5 * z + z * z * (COS_C1 + z * (COS_C2 + z * COS_C3));
    // Quadrant j mod 4 from the low bits of j as an integer, signs by flipping the sign bit:
    // (sin, cos) = (s, c), (c, -s), (-s, -c), (-c, s). Exact, like the twin's `Lane::quadrant`;
    // integer ops instead of floor/compare chains (lavapipe model A RK4: +6 %).
    // i32() clamps out-of-range values (WGSL spec), as the twin does explicitly.
    let q = u32(i32(j));
    let odd = (q & 1u) != 0u;
    let sin_abs = select(s, c, odd);
    let cos_abs = select(c, s, odd);
    let sin_sign = (q & 2u) << 30u;
    let cos_sign = ((q + 1u) & 2u) << 30u;
    return vec2<f32>(
        bitcast<f32>(bitcast<u32>(sin_abs) ^ sin_sign),
        bitcast<f32>(bitcast<u32>(cos_abs) ^ cos_sign),
    );
}

fn load3(col: u32, i: u32) -> vec3<f32> {
    let n = u.stride;
    return vec3<f32>(state[col * n + i], state[(col + 1u) * n + i], state[(col + 2u) * n + i]);
}

fn store3(col: u32, i: u32, v: vec3<f32>) {
    let n = u.stride;
    state[col * n + i] = v.x;
    state[(col + 1u) * n + i] = v.y;
    state[(col + 2u) * n + i] = v.z;
}
