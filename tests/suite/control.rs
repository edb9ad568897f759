//! Closed loop: the cascaded PID (twin on the CPU backend, reference on the f64 backend) holds
//! the nominal vehicles and flies to a setpoint.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use quadbatch::control::{ControlVehicle, reference, twin};
use quadbatch::lane::sin_cos;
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
fn fly(
    name: &str,
    x0: [f64; 12],
    target: [f64; 3],
    yaw: f64,
    seconds: f64,
    f64_path: bool,
) -> (f64, f64) {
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
                yaw,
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
                sin_cos(yaw as f32),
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
        // The last error also covers yaw [rad], so a wrong yaw loop cannot hide.
        let (_, _, psi) = quadbatch::model::q::euler_from_quaternion([x[6], x[7], x[8], x[9]]);
        let yaw_err = (psi - yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        last = e.max(yaw_err.abs());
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
        for f64_path in [false, true] {
            let (worst, _) = fly(name, x0, [0.0, 0.0, -10.0], 0.0, 10.0, f64_path);
            println!("{name} (f64 {f64_path}): worst hover error {worst:e} m");
            assert!(worst <= 0.01, "{name}: hover error {worst} m > 1 cm");
        }
    }
}

#[test]
fn pid_recovers_from_tilt_and_offset_and_reaches_the_setpoint() {
    // From 2.2 m off with 0.3 rad of roll, some velocity and 0.1 rad of yaw, towards a setpoint
    // with yaw 0.5 rad. The velocity integrator adds a slow pole near velocity_i / velocity_p
    // = 1/6 per s, but its PI zero sits next to it and nearly cancels it, so the error decays
    // with the faster modes: after 20 s it must be below 1 cm and 0.01 rad of yaw (measured:
    // ~2 mm). A sign error in any loop, yaw included, would leave it far off.
    for name in ["f450", "crazyflie2"] {
        let mut x0 = [0.0; 12];
        x0[0] = -2.0;
        x0[2] = -9.0;
        x0[3] = 0.5;
        x0[6] = 0.3;
        x0[8] = 0.1;
        for f64_path in [false, true] {
            let (_, last) = fly(name, x0, [0.0, 1.0, -10.0], 0.5, 20.0, f64_path);
            println!("{name} (f64 {f64_path}): final error {last:e} (m or rad)");
            assert!(
                last <= 0.01,
                "{name}: did not converge, {last} off after 20 s"
            );
        }
    }
}

#[test]
fn twin_controller_matches_reference_on_random_inputs() {
    // Same f32-rounded inputs into both: the only difference is f32 arithmetic. A formula or
    // sign error moves a motor command by a sizeable fraction of w_max; f32 rounding (6e-8)
    // amplified through the cascade's gains and the mixer's differences stays far below the
    // bound 1e-3 w_max. The inputs span hover, large errors (saturated velocity, tilt and rate
    // setpoints) and the motor limits.
    let veh = vehicle("f450");
    let gains = Gains::default();
    let c32 = twin::ControlParams::<f32>::new(&veh, &gains);
    let r = |k: u32, i: u64, lo: f64, hi: f64| {
        (quadbatch::rng::uniform_in(9, i, 7, k, lo, hi) as f32) as f64
    };
    let mut worst = 0.0f64;
    for i in 0..20_000u64 {
        let p = [r(0, i, -5.0, 5.0), r(1, i, -5.0, 5.0), r(2, i, -15.0, -5.0)];
        let v = [r(3, i, -3.0, 3.0), r(4, i, -3.0, 3.0), r(5, i, -3.0, 3.0)];
        let q = quadbatch::model::q::quaternion_from_euler(
            r(6, i, -0.8, 0.8),
            r(7, i, -0.8, 0.8),
            r(8, i, -3.0, 3.0),
        )
        .map(|c| (c as f32) as f64);
        let w = [r(9, i, -3.0, 3.0), r(10, i, -3.0, 3.0), r(11, i, -3.0, 3.0)];
        let target = [0.0, 0.0, -10.0];
        let yaw = r(12, i, -3.0, 3.0);
        let (vi, ri) = (
            [r(13, i, -2.0, 2.0), 0.0, 0.0],
            [0.0, r(14, i, -2.0, 2.0), 0.0],
        );
        let h = 2e-3;
        let uq = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
        let rm: Matrix3<f64> = *uq.to_rotation_matrix().matrix();
        let mut s64 = reference::ControlState {
            vel_int: Vector3::from(vi),
            rate_int: Vector3::from(ri),
        };
        let u64v = reference::pid_control(
            &Vector3::from(p),
            &Vector3::from(v),
            &rm,
            &Vector3::from(w),
            &Vector3::from(target),
            yaw,
            &veh,
            &gains,
            &mut s64,
            h,
        );
        let f = |a: [f64; 3]| a.map(|x| x as f32);
        let mut s32 = twin::ControlState::<f32> {
            vel_int: f(vi),
            rate_int: f(ri),
        };
        let rq = twin::rotation_from_quaternion(q.map(|c| c as f32));
        let u32v = twin::pid_control(
            f(p),
            f(v),
            rq,
            f(w),
            f(target),
            sin_cos(yaw as f32),
            &c32,
            &mut s32,
            h as f32,
        );
        for k in 0..4 {
            let d = (u32v[k] as f64 - u64v[k]).abs();
            assert!(!d.is_nan(), "drone {i} motor {k}: NaN");
            worst = worst.max(d / veh.w_max);
        }
    }
    println!("twin vs reference controller: worst |dw| / w_max = {worst:e}");
    assert!(
        worst <= 1e-3,
        "twin and reference controllers differ: {worst:e} w_max"
    );
}
