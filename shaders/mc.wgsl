// Bindings and entry point of the Monte Carlo kernel: transcription of the lane-group loop of
// `engine::cpu` (src/engine/cpu/step.rs), step for step (see the stage list of src/stage/mod.rs).
// Assembled after common.wgsl and before the model, mc_env.wgsl, integrate.wgsl, control.wgsl,
// the plan's law (law_<name>.wgsl, from the registry of src/laws/mod.rs: LawState, law_load,
// law_store, law_tick) and mc_model_*.wgsl, which provides ctrl_pos, ctrl_vel, ctrl_rates,
// rotation (the controller's NED / FRD view), altitude, cos_tilt and mixer.

// Must stay in sync with `McUniforms` in src/engine/gpu/layout.rs (checked by a naga reflection test). The
// controller's constants are the uniform `ctrl` (binding 6), whose struct `CtrlUniforms` is
// generated into the prelude from the field list of `control::twin::ControlParams`
// (`control_params!` in src/control.rs), followed by the law's own block `law` when it has one
// (`LawUniforms`, from its `law_uniforms!` list).
struct McUniforms {
    count: u32,
    stride: u32,
    step_begin: u32,
    step_end: u32,
    // Physics steps per control period.
    per: u32,
    // TASK_* (generated from src/engine/gpu/layout.rs).
    task: u32,
    n_points: u32,
    switch_step: u32,
    // Recording: slot in `rec` of the first sample step at or after step_begin (the dispatch
    // writes the rows of every sample step it covers, in consecutive slots), and recorded drones
    // in the chunk.
    rec_slot: u32,
    // Recording: physics steps between samples (samples fall on its multiples).
    rec_every: u32,
    rec_count: u32,
    // An impulse starts when the draw is below this.
    impulse_threshold: u32,
    dt: f32,
    h: f32,
    motor_alpha: f32,
    radius: f32,
    yaw: f32,
    gust_a: f32,
    // Unused: keeps `wind` on 16 bytes (the gust gains are per drone, PARAM_GUST_*).
    _pad0: u32,
    _pad1: u32,
    ground_altitude: f32,
    cos_max_tilt: f32,
    // Squared position error limit [m^2].
    max_position_error2: f32,
    w_min: f32,
    w_max: f32,
    impulse_steps: u32,
    // Physics steps of an episode (the scenario's duration).
    episode_steps: u32,
    // |theta| guard [rad] of the plain plan (HELD; models A and B).
    pitch_limit: f32,
    wind: vec4<f32>,
    points: array<vec4<f32>, MAX_TABLE>,
    // Impulse magnitudes at the quantiles k / IMPULSE_TABLE, k = 0..=IMPULSE_TABLE.
    force_q: array<vec4<f32>, IMPULSE_ROWS>,
    torque_q: array<vec4<f32>, IMPULSE_ROWS>,
    // Trajectory tasks (TASK_CIRCLE, TASK_FIGURE_EIGHT): radius [m], r w [m/s], r w^2 [m/s^2].
    traj: vec4<f32>,
    // Trajectory tasks: x = phase per physics step [2^-32 turns].
    traj_step: vec4<u32>,
}

// Fixed per pipeline, so that a CPU adapter, which runs untaken branches under a lane mask,
// compiles away what the scenario does not use (`engine::gpu::Kernels::new` sets them).
override HAS_GUST: bool = false;
override HAS_IMPULSE: bool = false;
// The plan has a task (its law's `Law::TASK`): without one the setpoint stays at the initial
// position.
override HAS_TASK: bool = true;
// Recording dispatches write the row of each sample step they cover.
override RECORD: bool = false;
// Which of the commands, speeds and setpoint the rows hold: the RECORD_*_BIT of the groups the
// dataset's fields read (`RecordPlan::reads_extras`); the writer reads no other.
override RECORD_GROUPS: u32 = 7u;
// Recording writes the environment of the step too (wind plus gust, impulse, rotor factors):
// only when the dataset has those field groups (`RecordPlan::reads_extras`).
override RECORD_ENV: bool = false;
// The recorded rows hold only what the kernel writes (src/engine/gpu/kernel.rs `device_row`): values per
// row, and where the commands, speeds, setpoint, status and environment start after the state.
override REC_WIDTH: u32 = 1u;
override REC_CMD: u32 = 0u;
override REC_ACT: u32 = 0u;
override REC_SETPOINT: u32 = 0u;
override REC_STATUS: u32 = 0u;
override REC_ENV: u32 = 0u;
// Where the commands come from: ACTION_* (`mc::ActionKind::code`).
override ACTIONS: u32 = 0u;
// The plain plan (`Backend::step`): the caller's states, parameters and inputs held, still air,
// no controller; only the non-finite and pitch checks (`held_steps`).
override HELD: bool = false;

// Binding numbers: MC_BINDINGS in src/engine/gpu/layout.rs. Column numbers of every buffer (DYN_*,
// PARAM_*, FLAG_*, FAULT_*, RAW_*) are generated from the Rust constants of src/engine/gpu/layout.rs and
// src/mc/record/mod.rs.
@group(0) @binding(0) var<uniform> u: McUniforms;
// Columns: the model state (N), then DYN_* offsets from N.
@group(0) @binding(1) var<storage, read_write> state: array<f32>;
// Columns: the model parameters, c_T factors (4 from PARAM_KT), c_Q factors (4 from PARAM_KQ),
// loss fraction (PARAM_LOSS), gust gains b and sigma of the drone's intensity (PARAM_GUST_*).
@group(0) @binding(2) var<storage, read> params: array<f32>;
// Columns: status, event step, waypoint index, end step of the impulse in effect.
@group(0) @binding(3) var<storage, read_write> flags: array<u32>;
// Columns: failure rotor, failure step, loss rotor, loss step, stuck rotor, stuck step, gust key,
// impulse key, record index (REC_NONE: not recorded).
@group(0) @binding(4) var<storage, read> faults: array<u32>;
// Recorded rows (the raw rows of src/mc/record/mod.rs less what is not written, `device_row`):
// value `f` of recorded drone `j` in slot `k` at `(k * REC_WIDTH + f) * rec_count + j`.
@group(0) @binding(5) var<storage, read_write> rec: array<f32>;
// The nominal vehicle and the gains of the built-in loops (shaders/control.wgsl):
// `control::twin::ControlParams::<f32>` field for field.
@group(0) @binding(6) var<uniform> ctrl: CtrlUniforms;
// The caller's action of each drone for this dispatch's tick (`ActionKind`, ACTION_WIDTH = 4).
@group(0) @binding(7) var<storage, read> actions: array<vec4<f32>>;

// The recorded row of drone `i` in slot `slot` (the layout of `device_row`, REC_*): its state
// `x`, the commands, speeds and setpoint held over the step (those of RECORD_GROUPS), the
// status, and the environment `e` of the step (with RECORD_ENV).
fn record_row(i: u32, slot: u32, x: State, w_cmd: vec4<f32>, w_act: vec4<f32>, p_ref: vec3<f32>, e: McEnv, status: u32) {
    let j = faults[FAULT_REC_INDEX * u.stride + i];
    if (j == REC_NONE || slot == REC_NONE) {
        return;
    }
    let rc = u.rec_count;
    let base = slot * REC_WIDTH;
    // The state's blocks in the model's layout: 3 + 3 + 3 (angles) or 4 (quaternion) + 3.
    for (var k = 0u; k < 3u; k++) {
        rec[(base + k) * rc + j] = x.b0[k];
        rec[(base + 3u + k) * rc + j] = x.b1[k];
        rec[(base + N_STATE - 3u + k) * rc + j] = x.b3[k];
    }
    for (var k = 0u; k < N_STATE - 9u; k++) {
        rec[(base + 6u + k) * rc + j] = x.b2[k];
    }
    for (var r = 0u; r < 4u; r++) {
        if ((RECORD_GROUPS & RECORD_CMD_BIT) != 0u) {
            rec[(base + N_STATE + REC_CMD + r) * rc + j] = w_cmd[r];
        }
        if ((RECORD_GROUPS & RECORD_ACT_BIT) != 0u) {
            rec[(base + N_STATE + REC_ACT + r) * rc + j] = w_act[r];
        }
    }
    if ((RECORD_GROUPS & RECORD_SETPOINT_BIT) != 0u) {
        for (var k = 0u; k < 3u; k++) {
            rec[(base + N_STATE + REC_SETPOINT + k) * rc + j] = p_ref[k];
        }
    }
    rec[(base + N_STATE + REC_STATUS) * rc + j] = f32(status);
    if (RECORD_ENV) {
        let env = base + N_STATE + REC_ENV;
        for (var k = 0u; k < 3u; k++) {
            rec[(env + k) * rc + j] = e.wind[k];
            rec[(env + RAW_FORCE - RAW_WIND + k) * rc + j] = e.force[k];
            rec[(env + RAW_TORQUE - RAW_WIND + k) * rc + j] = e.torque[k];
        }
        for (var r = 0u; r < 4u; r++) {
            rec[(env + RAW_KT - RAW_WIND + r) * rc + j] = e.kt[r];
            rec[(env + RAW_KQ - RAW_WIND + r) * rc + j] = e.kq[r];
        }
    }
}

// Drone `i`'s fault draws, for the actuate stage (shaders/stage/actuate.wgsl).
fn load_faults(i: u32) -> Faults {
    let n = u.stride;
    return Faults(pcol4(PARAM_KT, i), pcol4(PARAM_KQ, i), pcol(PARAM_LOSS, i), faults[FAULT_FAIL_ROTOR * n + i], faults[FAULT_FAIL_STEP * n + i], faults[FAULT_LOSS_ROTOR * n + i], faults[FAULT_LOSS_STEP * n + i], faults[FAULT_STUCK_ROTOR * n + i], faults[FAULT_STUCK_STEP * n + i]);
}

// Drone `i`'s gust and impulse, for the environment stage (shaders/stage/environment.wgsl).
fn load_air(i: u32) -> Air {
    let o = N_STATE;
    return Air(
        vec3<f32>(col(o + DYN_GUST, i), col(o + DYN_GUST + 1u, i), col(o + DYN_GUST + 2u, i)),
        flags[FLAG_IMPULSE_END * u.stride + i],
        vec3<f32>(col(o + DYN_IMP_F, i), col(o + DYN_IMP_F + 1u, i), col(o + DYN_IMP_F + 2u, i)),
        vec3<f32>(col(o + DYN_IMP_T, i), col(o + DYN_IMP_T + 1u, i), col(o + DYN_IMP_T + 2u, i)),
    );
}

fn col(c: u32, i: u32) -> f32 {
    return state[c * u.stride + i];
}

fn load4(c: u32, i: u32) -> vec4<f32> {
    return vec4<f32>(col(c, i), col(c + 1u, i), col(c + 2u, i), col(c + 3u, i));
}

fn store4(c: u32, i: u32, v: vec4<f32>) {
    let n = u.stride;
    state[c * n + i] = v.x;
    state[(c + 1u) * n + i] = v.y;
    state[(c + 2u) * n + i] = v.z;
    state[(c + 3u) * n + i] = v.w;
}

fn pcol(c: u32, i: u32) -> f32 {
    return params[c * u.stride + i];
}

fn pcol4(c: u32, i: u32) -> vec4<f32> {
    return vec4<f32>(pcol(c, i), pcol(c + 1u, i), pcol(c + 2u, i), pcol(c + 3u, i));
}

// Twin of `mc::table_lookup_f32`; `force` picks the table.
fn table_lookup(force: bool, d: u32) -> f32 {
    let x = f32(d >> 8u) * (1.0 / 16777216.0) * f32(IMPULSE_TABLE);
    let k = min(u32(x), IMPULSE_TABLE - 1u);
    let frac = x - f32(k);
    var lo: f32;
    var hi: f32;
    if (force) {
        lo = u.force_q[k / 4u][k % 4u];
        hi = u.force_q[(k + 1u) / 4u][(k + 1u) % 4u];
    } else {
        lo = u.torque_q[k / 4u][k % 4u];
        hi = u.torque_q[(k + 1u) / 4u][(k + 1u) % 4u];
    }
    return lo + (hi - lo) * frac;
}

// Twin of `mc::random_direction_f32`.
fn random_direction(key: u32, c: u32) -> vec3<f32> {
    let nz = vec3<f32>(normal_keyed(key, c), normal_keyed(key, c + 1u), normal_keyed(key, c + 2u));
    let len = sqrt(nz.x * nz.x + nz.y * nz.y + nz.z * nz.z);
    let inv = select(0.0, 1.0 / len, len > 0.0);
    return nz * inv;
}

fn rotor_mask(r: u32) -> vec4<bool> {
    return vec4<u32>(0u, 1u, 2u, 3u) == vec4<u32>(r);
}

// Motor commands clamped to the actuator limits (NaN to the lower one, as in the twin).
fn clamp_command(sw: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(
        select(select(u.w_min, sw.x, sw.x >= u.w_min), u.w_max, sw.x >= u.w_max),
        select(select(u.w_min, sw.y, sw.y >= u.w_min), u.w_max, sw.y >= u.w_max),
        select(select(u.w_min, sw.z, sw.z >= u.w_min), u.w_max, sw.z >= u.w_max),
        select(select(u.w_min, sw.w, sw.w >= u.w_min), u.w_max, sw.w >= u.w_max),
    );
}

// What the plan's law (shaders/law_<name>.wgsl, the one assembled into this kernel from the
// registry of src/laws/mod.rs) gets at a control tick: twin of `laws::TwinTick` and the
// `TwinPlant` of `mc::cpu` (the law calls ctrl_pos, ctrl_vel, rotation, ctrl_rates on `x`, and
// mixer or clamp_command).
struct LawIn {
    x: State,
    p_ref: vec3<f32>,
    // Velocity [m/s] and acceleration [m/s^2] setpoints: a trajectory's, zero otherwise.
    v_ref: vec3<f32>,
    a_ref: vec3<f32>,
    heading: vec2<f32>,
    h: f32,
    // Physics step of the tick since the drone's episode began.
    step: u32,
    // First fault step of the episode (0xffffffff: none).
    fault_step: u32,
    // Step of the episode at which the law knows of the rotor failure (0xffffffff: never).
    detect_step: u32,
    // The failed rotor, 0-based.
    failed_rotor: u32,
}

// The law's commands and its new state.
struct LawOut {
    w: vec4<f32>,
    st: LawState,
}

// First sample step at or after step `s` (0xffffffff: none within u32 steps).
fn first_sample(s: u32) -> u32 {
    let r = s % u.rec_every;
    let t = s + (u.rec_every - r);
    return select(select(t, 0xffffffffu, t < s), s, r == 0u);
}

// The rows of drone `i`, stopped by its event, for the dispatch's sample steps from `first`
// (slot `slot0`) on: the stored state, commands, speeds, setpoint and status, and the
// environment of the last step it flew.
fn frozen_rows(i: u32, first: u32, slot0: u32) {
    let n = u.stride;
    let o = N_STATE;
    var e = McEnv(vec4<f32>(0.0), vec4<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0));
    if (RECORD_ENV) {
        // The environment of the last step simulated, `event step - 1`, rebuilt from
        // the stored gust, impulse and the drone's faults.
        let sl = flags[FLAG_EVENT_STEP * n + i] - 1u;
        let k = fault_factors(load_faults(i), sl);
        e = environment(load_air(i), k.kt, k.kq, sl);
    }
    let w_cmd = load4(o + DYN_W_CMD, i);
    let w_act = load4(o + DYN_W_ACT, i);
    let p_ref = vec3<f32>(col(o + DYN_P_REF, i), col(o + DYN_P_REF + 1u, i), col(o + DYN_P_REF + 2u, i));
    let status = flags[FLAG_STATUS * n + i];
    let x = load_state(i);
    var slot = slot0;
    var t = first;
    loop {
        if (t >= u.step_end) {
            break;
        }
        record_row(i, slot, x, w_cmd, w_act, p_ref, e, status);
        slot = slot + 1u;
        let nt = t + u.rec_every;
        if (nt < t) {
            break;
        }
        t = nt;
    }
}

// The plain plan: drone `i`'s state, parameters and input (`actions`, held) over steps
// `step_begin..step_end` in still air, no controller, no motor lag. Checks after each step:
// non-finite (the drone keeps the state before the step) and the pitch guard (it keeps the
// state at the guard). Twin of `held_group` in src/engine/cpu/plain.rs. Only `state` (the model's
// columns), `params` (the model's), the status and event columns of `flags` and `actions` are
// bound with data.
fn held_steps(i: u32) {
    let n = u.stride;
    if (flags[FLAG_STATUS * n + i] != STATUS_ACTIVE) {
        return;
    }
    var x = load_state(i);
    let w = actions[i];
    let p = load_params(i);
    let e = still_env();
    for (var s = u.step_begin; s < u.step_end; s++) {
        let nx = integrate(x, w, p, e, u.dt);
        if (!all_finite(nx)) {
            flags[FLAG_STATUS * n + i] = STATUS_DIVERGED;
            flags[FLAG_EVENT_STEP * n + i] = s + 1u;
            break;
        }
        x = nx;
        if (pitch_guard(x, u.pitch_limit)) {
            flags[FLAG_STATUS * n + i] = STATUS_PITCH_GUARD;
            flags[FLAG_EVENT_STEP * n + i] = s + 1u;
            break;
        }
    }
    store_state(i, x);
}

// Overwrites each drone's state with its derivative in still air, input from `actions`
// (`Backend::derivatives`, validation only).
@compute @workgroup_size(WORKGROUP_SIZE)
fn mc_derivatives(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = drone_index(gid, nwg);
    if (i >= u.count) {
        return;
    }
    store_state(i, derivative(load_state(i), actions[i], load_params(i), still_env()));
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn mc_step(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = drone_index(gid, nwg);
    if (i >= u.count) {
        return;
    }
    if (HELD) {
        held_steps(i);
        return;
    }
    let n = u.stride;
    if (flags[FLAG_STATUS * n + i] != STATUS_ACTIVE) {
        if (RECORD) {
            frozen_rows(i, first_sample(u.step_begin), u.rec_slot);
        }
        return;
    }
    var wp = flags[FLAG_WAYPOINT * n + i];
    var x = load_state(i);
    let p = load_params(i);
    let o = N_STATE;
    var w_act = load4(o + DYN_W_ACT, i);
    var w_cmd = load4(o + DYN_W_CMD, i);
    // The law's state columns: the law's own (built-in commands), or the built-in loops' of
    // caller actions (the PID's integrators), never both in one pipeline.
    var lst: LawState;
    var cst: ControlState;
    if (ACTIONS == ACTION_BUILTIN) {
        lst = law_load(o, i);
    } else {
        cst = ControlState(
            vec3<f32>(col(o + DYN_LAW, i), col(o + DYN_LAW + 1u, i), col(o + DYN_LAW + 2u, i)),
            vec3<f32>(col(o + DYN_LAW + 3u, i), col(o + DYN_LAW + 4u, i), col(o + DYN_LAW + 5u, i)),
        );
    }
    var air = load_air(i);
    var p_ref = vec3<f32>(col(o + DYN_P_REF, i), col(o + DYN_P_REF + 1u, i), col(o + DYN_P_REF + 2u, i));
    var m = Metrics(col(o + DYN_SUM_SQ, i), col(o + DYN_MAX_E2, i), col(o + DYN_MIN_COS, i));
    let fl = load_faults(i);
    let fail_rotor = fl.fail_rotor;
    let dr = AirDraws(faults[FAULT_GUST_KEY * n + i], faults[FAULT_IMPULSE_KEY * n + i], pcol(PARAM_GUST_B, i), pcol(PARAM_GUST_SIGMA, i));
    // Constant per task, as in the twin.
    let heading = sin_cos(u.yaw);
    // Global step at which the drone's episode began (a multiple of `per`): faults (shifted on
    // the host), noise counters, task and events run on the episode's clock.
    let origin = flags[FLAG_ORIGIN * n + i];
    let ep_end = select(origin + u.episode_steps, 0xffffffffu, origin + u.episode_steps < origin);
    let tick0 = origin / u.per;
    // The episode's first fault step (the host shifts the fault steps by the origin).
    let first_fault = min(min(fl.fail_step, fl.loss_step), fl.stuck_step);
    let fault_step = select(first_fault - origin, first_fault, first_fault == 0xffffffffu);
    let detect_abs = faults[FAULT_DETECT_STEP * n + i];
    let detect_step = select(detect_abs - origin, detect_abs, detect_abs == 0xffffffffu);
    var status = STATUS_ACTIVE;
    var ev_step = 0u;
    // A countdown rather than `s % per` per step: integer division has no SIMD form on CPU
    // adapters and costs as much as the dynamics there (llvmpipe: 2x). One division per dispatch.
    let per = u.per;
    let phase = u.step_begin % per;
    var until_tick = select(per - phase, 0u, phase == 0u);
    var next_tick = u.step_begin / per + select(1u, 0u, phase == 0u);
    // Ticks in the outer loop, physics steps in the inner one: what only the controller uses
    // stays out of the hot loop's registers (llvmpipe: 2x).
    var s = u.step_begin;
    // Recording: the next sample step and its slot. Its row is written in the samples' loop
    // below, never in the tick or physics loops (a store in the physics loop cost llvmpipe 2.6x
    // the unrecorded run even when taken once: BENCHMARKS.md, AMD EPYC); the physics runs stop
    // at sample steps.
    var next_rec = 0xffffffffu;
    var slot = u.rec_slot;
    if (RECORD) {
        next_rec = first_sample(s);
    }
    // Samples' loop (one pass without RECORD): the tick loop stops at each sample step after
    // its tick, the row is written here, once per sample. In the tick loop, a CPU adapter ran
    // the row's block under a lane mask at every tick (1.8x the unrecorded run for one sample).
    loop {
        loop {
            if (s >= u.step_end || status != STATUS_ACTIVE) {
                break;
            }
            if (s >= ep_end) {
                // The episode has flown the scenario's duration (stepping API only).
                status = STATUS_SUCCESS;
                ev_step = u.episode_steps;
                break;
            }
            if (until_tick == 0u) {
                until_tick = u.per;
                let tick = next_tick - tick0;
                next_tick = next_tick + 1u;
                air = environment_tick(air, dr, s, tick);
                let pos = ctrl_pos(x);
                // The task's setpoint: what the outcome checks measure, whoever commands.
                let sp = setpoint(x, s - origin, wp, p_ref);
                p_ref = sp.p_ref;
                wp = sp.wp;
                let v_ref = sp.v_ref;
                let a_ref = sp.a_ref;
                if (ACTIONS == ACTION_BUILTIN) {
                    let lo = law_tick(LawIn(x, p_ref, v_ref, a_ref, heading, u.h, s - origin, fault_step, detect_step, fail_rotor), lst);
                    lst = lo.st;
                    w_cmd = lo.w;
                } else if (ACTIONS == ACTION_MOTORS) {
                    w_cmd = clamp_command(actions[i]);
                } else if (ACTIONS == ACTION_THRUST_RATES) {
                    let a = actions[i];
                    let rr = rate_loop(rate_setpoint(a.yzw), ctrl_rates(x), cst, u.h);
                    cst = rr.st;
                    w_cmd = mixer(a.x, rr.tau);
                } else {
                    let a = actions[i];
                    var v_sp: vec3<f32>;
                    if (ACTIONS == ACTION_POSITION) {
                        v_sp = position_loop(pos, a.xyz);
                    } else {
                        v_sp = velocity_setpoint(a.xyz);
                    }
                    let att = attitude_loop(v_sp, ctrl_vel(x), rotation(x), sin_cos(a.w), cst, u.h);
                    let rr = rate_loop(att.w_sp, ctrl_rates(x), att.st, u.h);
                    cst = rr.st;
                    w_cmd = mixer(att.thrust, rr.tau);
                }
                if (s == origin) {
                    w_act = w_cmd;
                }
            }
            if (RECORD && s == next_rec) {
                // The sample's row, in the samples' loop: after the tick, before the physics.
                break;
            }
            let run_end = min(min(min(s + until_tick, u.step_end), ep_end), next_rec);
            until_tick = until_tick - (run_end - s);
            for (; s < run_end; s++) {
            let k = actuate(fl, s, w_cmd, w_act);
            w_act = k.w_act;
            let env = environment(air, k.kt, k.kq, s);
            let nx = integrate(x, w_act, p, env, u.dt);
            let c = check(nx, p_ref, m);
            if (c.status == STATUS_DIVERGED) {
                status = STATUS_DIVERGED;
                ev_step = s + 1u - origin;
                break;
            }
            x = nx;
            m = c.m;
            status = c.status;
            if (status != STATUS_ACTIVE) {
                ev_step = s + 1u - origin;
                break;
            }
            }
        }
        if (!(RECORD && s == next_rec && s < u.step_end && s < ep_end && status == STATUS_ACTIVE)) {
            break;
        }
        // The row of sample step `s` (the break above leaves only that case): the state as it
        // is, the speeds and environment of the step by the physics loop's own operations.
        let k = actuate(fl, s, w_cmd, w_act);
        let e = environment(air, k.kt, k.kq, s);
        record_row(i, slot, x, w_cmd, k.w_act, p_ref, e, STATUS_ACTIVE);
        slot = slot + 1u;
        let nr = next_rec + u.rec_every;
        next_rec = select(nr, 0xffffffffu, nr < next_rec);
    }
    if (status == STATUS_ACTIVE && s >= ep_end) {
        // The episode has flown the scenario's duration: it stops with a success (the end of a
        // study, or of an episode of the stepping API).
        status = STATUS_SUCCESS;
        ev_step = u.episode_steps;
    }
    store_state(i, x);
    store4(o + DYN_W_ACT, i, w_act);
    store4(o + DYN_W_CMD, i, w_cmd);
    if (ACTIONS == ACTION_BUILTIN) {
        law_store(o, i, lst);
    } else {
        store3(o + DYN_LAW, i, cst.vel_int);
        store3(o + DYN_LAW + 3u, i, cst.rate_int);
    }
    store3(o + DYN_GUST, i, air.gust);
    store3(o + DYN_P_REF, i, p_ref);
    state[(o + DYN_SUM_SQ) * n + i] = m.sum_sq;
    state[(o + DYN_MAX_E2) * n + i] = m.max_e2;
    state[(o + DYN_MIN_COS) * n + i] = m.min_cos;
    store3(o + DYN_IMP_F, i, air.imp_f);
    store3(o + DYN_IMP_T, i, air.imp_t);
    flags[FLAG_WAYPOINT * n + i] = wp;
    flags[FLAG_IMPULSE_END * n + i] = air.imp_end;
    if (status != STATUS_ACTIVE) {
        flags[FLAG_STATUS * n + i] = status;
        flags[FLAG_EVENT_STEP * n + i] = ev_step;
        if (RECORD) {
            // The sample steps after the event, from what was just stored.
            frozen_rows(i, next_rec, slot);
        }
    }
}
