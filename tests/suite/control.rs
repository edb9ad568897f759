//! Closed loop: the cascaded PID (twin on the CPU backend, reference on the f64 backend) holds
//! the nominal vehicles and flies to a setpoint.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use quadbatch::control::{ControlVehicle, reference, twin};
use quadbatch::scenario::Gains;
use quadbatch::{
    Backend, Batch, CpuBackend, Integrator, ModelKind, ParamsA, ReferenceBackend, StepConfig,
};

const DT: f64 = 1e-3;
/// Physics steps per control period: 500 Hz control at 1 kHz physics.
const PER: u32 = 2;

fn vehicle(name: &str) -> ControlVehicle {
    let params = ParamsA::preset(name).expect("preset");
    let w_max = quadbatch::params::preset_max_speed(name).expect("max speed");
    ControlVehicle {
        params,
        w_min: 0.0,
        w_max,
    }
}

/// Runs model Q drones from `x0` (model A layout) towards `target` for `seconds`; returns the
/// largest and the final position error [m] of each drone, on the CPU backend with the twin
/// controller (`f64 = false`) or on the reference backend with the reference controller.
fn fly(name: &str, x0: [f64; 12], target: [f64; 3], seconds: f64, f64_path: bool) -> (f64, f64) {
    let veh = vehicle(name);
    let gains = Gains::default();
    let cfg = StepConfig::new(Integrator::Rk4, DT);
    let xq = quadbatch::model::q::from_model_a(&x0);
    let u0 = [veh.params.hover_speed(); 4];
    let mut b64 =
        Batch::<f64>::uniform(ModelKind::Q, 1, &veh.params.to_array(), &xq, &u0).expect("batch");
    let mut b32 = b64.convert::<f32>().expect("f32");
    let c32 = twin::ControlParams::<f32>::new(&veh, &gains);
    let mut s32 = twin::ControlState::<f32>::default();
    let mut s64 = reference::ControlState::default();
    let h = DT * PER as f64;
    let periods = (seconds / h).round() as usize;
    let (mut worst, mut last) = (0.0f64, 0.0f64);
    for k in 0..periods {
        let x = if f64_path { b64.state(0) } else { b32.state(0) };
        let u: Vec<f64> = if f64_path {
            let q = UnitQuaternion::from_quaternion(Quaternion::new(x[9], x[6], x[7], x[8]));
            let r: Matrix3<f64> = *q.to_rotation_matrix().matrix();
            let out = reference::pid_control(
                &Vector3::new(x[0], x[1], x[2]),
                &Vector3::new(x[3], x[4], x[5]),
                &r,
                &Vector3::new(x[10], x[11], x[12]),
                &Vector3::from(target),
                0.0,
                &veh,
                &gains,
                &mut s64,
                h,
            );
            out.iter().copied().collect()
        } else {
            let f = |i: usize| x[i] as f32;
            let r = twin::rotation_from_quaternion([f(6), f(7), f(8), f(9)]);
            let out = twin::pid_control(
                [f(0), f(1), f(2)],
                [f(3), f(4), f(5)],
                r,
                [f(10), f(11), f(12)],
                target.map(|t| t as f32),
                0.0,
                &c32,
                &mut s32,
                h as f32,
            );
            out.iter().map(|&w| w as f64).collect()
        };
        if f64_path {
            b64.set_input(0, &u).expect("input");
            ReferenceBackend::new()
                .step(&mut b64, &cfg, PER)
                .expect("step");
        } else {
            b32.set_input(0, &u).expect("input");
            CpuBackend::new().step(&mut b32, &cfg, PER).expect("step");
        }
        let x = if f64_path { b64.state(0) } else { b32.state(0) };
        let e =
            ((x[0] - target[0]).powi(2) + (x[1] - target[1]).powi(2) + (x[2] - target[2]).powi(2))
                .sqrt();
        assert!(e.is_finite(), "{name}: non-finite state at period {k}");
        worst = worst.max(e);
        last = e;
    }
    (worst, last)
}

#[test]
fn pid_holds_nominal_vehicles_within_a_centimetre_for_ten_seconds() {
    // The acceptance figure: 1 cm over 10 s around the setpoint. The start is slightly
    // off (1 mm, 0.01 rad of roll and pitch, 0.1 rad of yaw) so that every loop acts: a sign
    // error anywhere in the cascade would diverge well past 1 cm within 10 s. The initial tilt
    // accelerates the vehicle sideways at ~g * 0.01 until the attitude loop levels it; the
    // position excursion that follows scales linearly with the tilt.
    for name in ["f450", "crazyflie2"] {
        let mut x0 = [0.0; 12];
        x0[0] = 1e-3;
        x0[1] = -1e-3;
        x0[2] = -10.0 + 1e-3;
        x0[6] = 0.01;
        x0[7] = -0.01;
        x0[8] = 0.1;
        let mut worst_by_path = Vec::new();
        for f64_path in [false, true] {
            let (worst, _) = fly(name, x0, [0.0, 0.0, -10.0], 10.0, f64_path);
            println!("{name} (f64 {f64_path}): worst hover error {worst:e} m");
            assert!(worst <= 0.01, "{name}: hover error {worst} m > 1 cm");
            worst_by_path.push(worst);
        }
        // The f32 twin and the f64 reference fly the same loop: their excursions agree within
        // the spec's f32 trajectory budget (5e-7 per step, SPEC 7.2) over the 10 000 steps.
        let budget = quadbatch::validate::F32_PER_STEP_MIXED * 10_000.0;
        let d = (worst_by_path[0] - worst_by_path[1]).abs();
        assert!(
            d <= budget,
            "{name}: twin and reference differ by {d} m > {budget} m"
        );
    }
}

#[test]
fn pid_recovers_from_tilt_and_offset_and_reaches_the_setpoint() {
    // From 2.2 m off with 0.3 rad of roll and some velocity. The slowest closed-loop mode comes
    // from the velocity integrator (time constant ~ velocity_p / velocity_i = 6 s); after 20 s,
    // more than three of them, the error must be below 1 cm (measured ~2 mm).
    for name in ["f450", "crazyflie2"] {
        let mut x0 = [0.0; 12];
        x0[0] = -2.0;
        x0[2] = -9.0;
        x0[3] = 0.5;
        x0[6] = 0.3;
        for f64_path in [false, true] {
            let (_, last) = fly(name, x0, [0.0, 1.0, -10.0], 20.0, f64_path);
            println!("{name} (f64 {f64_path}): final error {last:e} m");
            assert!(
                last <= 0.01,
                "{name}: did not converge, {last} m off after 10 s"
            );
        }
    }
}
