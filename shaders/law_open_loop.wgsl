// `kind = "open_loop"`: transcription of `laws::open_loop::OpenLoop::twin`
// (src/laws/open_loop.rs). The schedule is the law's uniform block `ctrl.law`
// (`OpenLoopUniforms`, generated); no state.

struct LawState {
    unused: f32,
}

fn law_load(o: u32, i: u32) -> LawState {
    return LawState(0.0);
}

fn law_store(o: u32, i: u32, st: LawState) {
}

// Open-loop command at step `s`: the last segment that has started (`schedule_at`).
fn schedule_at(s: u32) -> vec4<f32> {
    var w = vec4<f32>(0.0);
    for (var k = 0u; k < ctrl.law.n_segments; k++) {
        if (ctrl.law.segment_steps[k / 4u][k % 4u] <= s) {
            w = ctrl.law.segments[k];
        }
    }
    return w;
}

fn law_tick(t: LawIn, st: LawState) -> LawOut {
    return LawOut(clamp_command(schedule_at(t.step)), st);
}
