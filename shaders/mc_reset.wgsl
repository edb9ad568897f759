// Starts drones of a resident Monte Carlo chunk again (`Sim::reset`): scatters each reset
// drone's columns, packed by `mc::gpu` as u32 bits in `rows` (drone index, then its state,
// params, flags and faults columns), into the chunk's SoA buffers. The other drones' columns
// are not touched, so no host copy of them is needed.

struct ResetUniforms {
    count: u32,
    stride: u32,
    state_cols: u32,
    param_cols: u32,
    flag_cols: u32,
    fault_cols: u32,
    // Workgroups along x, for indices beyond one dimension's limit.
    groups_x: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> r: ResetUniforms;
@group(0) @binding(1) var<storage, read_write> state: array<f32>;
@group(0) @binding(2) var<storage, read_write> params: array<f32>;
@group(0) @binding(3) var<storage, read_write> flags: array<u32>;
@group(0) @binding(4) var<storage, read_write> faults: array<u32>;
@group(0) @binding(5) var<storage, read> rows: array<u32>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn mc_reset(@builtin(global_invocation_id) gid: vec3<u32>) {
    let k = gid.x + gid.y * r.groups_x * WORKGROUP_SIZE;
    if (k >= r.count) {
        return;
    }
    let width = 1u + r.state_cols + r.param_cols + r.flag_cols + r.fault_cols;
    var o = k * width;
    let i = rows[o];
    o = o + 1u;
    for (var c = 0u; c < r.state_cols; c++) {
        state[c * r.stride + i] = bitcast<f32>(rows[o + c]);
    }
    o = o + r.state_cols;
    for (var c = 0u; c < r.param_cols; c++) {
        params[c * r.stride + i] = bitcast<f32>(rows[o + c]);
    }
    o = o + r.param_cols;
    for (var c = 0u; c < r.flag_cols; c++) {
        flags[c * r.stride + i] = rows[o + c];
    }
    o = o + r.flag_cols;
    for (var c = 0u; c < r.fault_cols; c++) {
        faults[c * r.stride + i] = rows[o + c];
    }
}
