// `kind = "fault_tolerant"`: transcription of `laws::fault_tolerant::FaultTolerant::twin`
// (src/laws/fault_tolerant.rs). The PID (`pid_control`, control.wgsl) until the drone's
// detection step, then the relaxed hover on the three remaining rotors. The state is the PID's
// `ControlState` in the law's columns; after detection `vel_int.x` holds the altitude integral.
// The plan's tables are the law's uniform block `ctrl.law` (`FaultTolerantUniforms`,
// generated): 8 rows per failed rotor (LQR gain rows 0-1; n_bar_x / n_bar_z, n_bar_y / n_bar_z
// and axis x, y; torque x,
// y and 1 / -n_z; the allocation rows 4-7), `outer` the outer loop's constants.

alias LawState = ControlState;

fn law_load(o: u32, i: u32) -> LawState {
    return ControlState(
        vec3<f32>(col(o + DYN_LAW, i), col(o + DYN_LAW + 1u, i), col(o + DYN_LAW + 2u, i)),
        vec3<f32>(col(o + DYN_LAW + 3u, i), col(o + DYN_LAW + 4u, i), col(o + DYN_LAW + 5u, i)),
    );
}

fn law_store(o: u32, i: u32, st: LawState) {
    store3(o + DYN_LAW, i, st.vel_int);
    store3(o + DYN_LAW + 3u, i, st.rate_int);
}

// `clamp2_twin`: (x, y) scaled down to norm `lim` when longer.
fn clamp2(x: f32, y: f32, lim: f32) -> vec2<f32> {
    let n2 = x * x + y * y;
    let big = n2 >= lim * lim;
    let s = select(1.0, lim / sqrt(select(1.0, n2, big)), big);
    return vec2<f32>(x * s, y * s);
}

// One rotor's speed from its allocation row `a`, clamped to [0, f_max] in thrust.
fn rotor_speed(a: vec4<f32>, thrust: f32, tx: f32, ty: f32, f_max: f32, inv_ct: f32) -> f32 {
    let f = min_l(max_l(a.x * thrust + a.y * tx + a.z * ty, 0.0), f_max);
    return sqrt(f * inv_ct);
}

// `FaultTolerantTwin::relaxed`.
fn relaxed(t: LawIn, st: LawState) -> LawOut {
    let o0 = ctrl.law.outer[0];
    let o1 = ctrl.law.outer[1];
    let o2 = ctrl.law.outer[2];
    let b = t.failed_rotor * 8u;
    let k0 = ctrl.law.rotors[b];
    let k1 = ctrl.law.rotors[b + 1u];
    let eq = ctrl.law.rotors[b + 2u];
    let tq = ctrl.law.rotors[b + 3u];
    let p = ctrl_pos(t.x);
    let v = ctrl_vel(t.x);
    let r = rotation(t.x);
    let w = ctrl_rates(t.x);
    let first = t.step - t.detect_step < ctrl.law.per.x;
    let iz0 = select(st.vel_int.x, 0.0, first);
    let ex = p.x - t.p_ref.x;
    let ey = p.y - t.p_ref.y;
    let ez = p.z - t.p_ref.z;
    let iz = min_l(max_l(iz0 + ez * t.h, -o0.w), o0.w);
    let ax = -o0.x * ex - o0.y * v.x;
    let ay = -o0.x * ey - o0.y * v.y;
    let az = min_l(-o0.x * ez - o0.y * v.z - o0.z * iz, o1.y);
    let axy = clamp2(ax, ay, o1.x);
    let fz = az - o2.x;
    let fn_ = sqrt(axy.x * axy.x + axy.y * axy.y + fz * fz);
    let inv = 1.0 / fn_;
    let ux = axy.x * inv;
    let uy = axy.y * inv;
    let uz = fz * inv;
    // The commanded up direction in the body: R^T u (columns of R are the body axes).
    let nbx = r[0].x * ux + r[0].y * uy + r[0].z * uz;
    let nby = r[1].x * ux + r[1].y * uy + r[1].z * uz;
    let dn = clamp2(nbx - eq.z, nby - eq.w, o1.z);
    // Rates against a rotation about n_bar at the current yaw rate.
    let dwx = w.x - w.z * eq.x;
    let dwy = w.y - w.z * eq.y;
    let tx = tq.x - (k0.x * dwx + k0.y * dwy + k0.z * dn.x + k0.w * dn.y);
    let ty = tq.y - (k1.x * dwx + k1.y * dwy + k1.z * dn.x + k1.w * dn.y);
    let thrust = o1.w * fn_ * tq.z;
    let wv = vec4<f32>(
        rotor_speed(ctrl.law.rotors[b + 4u], thrust, tx, ty, o2.z, o2.y),
        rotor_speed(ctrl.law.rotors[b + 5u], thrust, tx, ty, o2.z, o2.y),
        rotor_speed(ctrl.law.rotors[b + 6u], thrust, tx, ty, o2.z, o2.y),
        rotor_speed(ctrl.law.rotors[b + 7u], thrust, tx, ty, o2.z, o2.y),
    );
    var st2 = st;
    st2.vel_int.x = iz;
    return LawOut(clamp_command(wv), st2);
}

fn law_tick(t: LawIn, st: LawState) -> LawOut {
    if (t.detect_step == 0xffffffffu || t.step < t.detect_step) {
        let po = pid_control(ctrl_pos(t.x), ctrl_vel(t.x), rotation(t.x), ctrl_rates(t.x), t.p_ref, t.heading, st, t.h);
        return LawOut(po.w, po.st);
    }
    return relaxed(t, st);
}
