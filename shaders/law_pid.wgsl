// `kind = "pid"`: transcription of `laws::pid::Pid::twin` (src/laws/pid.rs). The state is the
// PID's integrators (`ControlState` of control.wgsl) in the law's columns from DYN_LAW, the
// columns the built-in loops of caller actions use; the constants are the built-in loops'
// (`ctrl`), so the law has no uniform block of its own.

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

fn law_tick(t: LawIn, st: LawState) -> LawOut {
    let po = pid_control(ctrl_pos(t.x), ctrl_vel(t.x), rotation(t.x), ctrl_rates(t.x), t.p_ref, t.heading, st, t.h);
    return LawOut(po.w, po.st);
}
