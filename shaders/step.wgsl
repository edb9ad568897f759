// Bindings and entry points of the plain step kernel (`GpuBackend::step`, `derivatives`).

// Must stay in sync with `GpuStepUniforms` in src/backend/gpu/layout.rs (checked by a naga
// reflection test).
struct GpuStepUniforms {
    // Drones in this chunk.
    count: u32,
    // Stride between columns of the SoA buffers (= count for a packed chunk).
    stride: u32,
    // Steps per dispatch.
    steps: u32,
    // Step count of the batch before this dispatch (for event_step).
    base_step: u32,
    // Step [s].
    dt: f32,
    // |theta| guard [rad] (models A, B).
    pitch_limit: f32,
    _pad0: u32,
    _pad1: u32,
}

// Binding numbers: the table in src/backend/gpu/mod.rs (BINDINGS), checked by a naga test.
@group(0) @binding(0) var<uniform> u: GpuStepUniforms;
@group(0) @binding(1) var<storage, read_write> state: array<f32>;
@group(0) @binding(2) var<storage, read> input: array<f32>;
@group(0) @binding(3) var<storage, read> params: array<f32>;
@group(0) @binding(4) var<storage, read_write> status: array<u32>;
@group(0) @binding(5) var<storage, read_write> event_step: array<u32>;

fn load_input(i: u32) -> vec4<f32> {
    let n = u.stride;
    return vec4<f32>(input[i], input[n + i], input[2u * n + i], input[3u * n + i]);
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
            status[i] = STATUS_DIVERGED;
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
