// Stage `actuate`: the rotor faults in effect at step `s` and the motors' lag toward their
// commands. Twin of `stage::actuate::twin` (src/stage/actuate.rs), same names and order of
// operations.

// A drone's fault draws (its `faults` and `params` columns): the rotor spread, the failed rotor
// and its step, the rotor losing effectiveness, its fraction and step, the stuck motor and its
// step (0xffffffff: never).
struct Faults {
    kt0: vec4<f32>,
    kq0: vec4<f32>,
    loss_fraction: f32,
    fail_rotor: u32,
    fail_step: u32,
    loss_rotor: u32,
    loss_step: u32,
    stuck_rotor: u32,
    stuck_step: u32,
}

// Thrust and torque factors of each rotor at step `s` from the drone's spread and faults: twin
// of `stage::actuate::twin::fault_factors`. Per-rotor factors by masks rather than kt[rotor] (a
// dynamically indexed vector lands in memory on some drivers).
struct RotorFactors {
    kt: vec4<f32>,
    kq: vec4<f32>,
}

fn fault_factors(f: Faults, s: u32) -> RotorFactors {
    let fail_on = (rotor_mask(f.fail_rotor) & vec4<bool>(s >= f.fail_step));
    let loss_on = (rotor_mask(f.loss_rotor) & vec4<bool>(s >= f.loss_step));
    let kt1 = select(f.kt0, f.kt0 * 0.0, fail_on);
    let kq1 = select(f.kq0, f.kq0 * 0.0, fail_on);
    return RotorFactors(select(kt1, kt1 * f.loss_fraction, loss_on), select(kq1, kq1 * f.loss_fraction, loss_on));
}

// What step `s` of the motors gives: the new speeds and the rotor factors in effect.
struct Actuated {
    w_act: vec4<f32>,
    kt: vec4<f32>,
    kq: vec4<f32>,
}

// Step `s` of the motors (`stage::actuate::twin::actuate`): each motor that is not stuck moves
// `motor_alpha` of the way from `w_act` to its command `w_cmd`.
fn actuate(f: Faults, s: u32, w_cmd: vec4<f32>, w_act: vec4<f32>) -> Actuated {
    let k = fault_factors(f, s);
    let stuck_on = (rotor_mask(f.stuck_rotor) & vec4<bool>(s >= f.stuck_step));
    let lag = select(vec4<f32>(u.motor_alpha), vec4<f32>(0.0), stuck_on);
    return Actuated(w_act + lag * (w_cmd - w_act), k.kt, k.kq);
}
