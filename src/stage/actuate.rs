//! Stage **actuate**: the rotor faults in effect at the step (failure, loss of effectiveness,
//! stuck motor) and the motors' first-order lag toward their commands.
//!
//! Reads the drone's fault draws ([`DroneSetup`]: `failure`, `loss`, `stuck`, its rotor spread
//! `kt`, `kq`), the step `s`, the commands `w_cmd` and `plan.motor_alpha`; writes the motor
//! speeds `w_act` [rad/s] and hands the rotors' thrust and torque factors to the environment
//! stage. No state of its own beyond the speeds, no uniform block beyond `motor_alpha`, no
//! draws (the fault draws are made at setup). Twins: [`reference`] (f64), [`twin`] (f32
//! lanes), `shaders/stage/actuate.wgsl`.

use crate::mc::{DroneSetup, Plan};

/// Its entry in the stage registry ([`super::STAGES`]).
pub const STAGE: super::StageInfo = super::StageInfo {
    name: "actuate",
    reads: &["w_cmd", "faults", "rotor spread"],
    writes: &["w_act", "kt", "kq"],
    state: &[],
    uniforms: &["motor_alpha"],
    draws: &[],
    functions: &["fault_factors", "actuate"],
    wgsl: include_str!("../../shaders/stage/actuate.wgsl"),
    wgsl_path: "shaders/stage/actuate.wgsl",
};

/// The f64 reference.
pub mod reference {
    use super::*;
    use nalgebra::Vector4;

    /// Thrust and torque factor of each rotor at step `s`, and which motors are stuck.
    pub fn fault_factors(d: &DroneSetup, s: u32) -> ([f64; 4], [f64; 4], [bool; 4]) {
        let mut kt = d.kt;
        let mut kq = d.kq;
        let mut stuck = [false; 4];
        for (f, frac) in [(&d.failure, 0.0), (&d.loss, d.loss.fraction)] {
            if s >= f.step {
                kt[f.rotor as usize] *= frac;
                kq[f.rotor as usize] *= frac;
            }
        }
        if s >= d.stuck.step {
            stuck[d.stuck.rotor as usize] = true;
        }
        (kt, kq, stuck)
    }

    /// Step `s` of the motors: each one not stuck moves `motor_alpha` of the way from its speed
    /// `w_act` to its command `w_cmd`. Returns the rotors' thrust and torque factors at `s`.
    pub fn actuate(
        plan: &Plan,
        d: &DroneSetup,
        s: u32,
        w_cmd: &Vector4<f64>,
        w_act: &mut Vector4<f64>,
    ) -> ([f64; 4], [f64; 4]) {
        let (kt, kq, stuck) = fault_factors(d, s);
        for (r, stuck) in stuck.iter().enumerate() {
            if !stuck {
                w_act[r] += plan.motor_alpha * (w_cmd[r] - w_act[r]);
            }
        }
        (kt, kq)
    }
}

/// The f32 twin, over the CPU engine's lanes.
pub mod twin {
    use super::*;
    use crate::engine::cpu::{W, Wide};
    use crate::lane::Lane;
    use crate::mc::NEVER;

    /// f32 twin of [`reference::fault_factors`] for one drone: the factors rounded to f32
    /// first, then multiplied in f32, as the kernel does.
    pub fn fault_factors(d: &DroneSetup, s: u32) -> ([f32; 4], [f32; 4], [bool; 4]) {
        let mut kt = d.kt.map(|v| v as f32);
        let mut kq = d.kq.map(|v| v as f32);
        let mut stuck = [false; 4];
        for (f, frac) in [(&d.failure, 0.0), (&d.loss, d.loss.fraction as f32)] {
            if s >= f.step {
                kt[f.rotor as usize] *= frac;
                kq[f.rotor as usize] *= frac;
            }
        }
        if s >= d.stuck.step {
            stuck[d.stuck.rotor as usize] = true;
        }
        (kt, kq, stuck)
    }

    /// A lane group's rotor factors and motor lag factors, constant between fault steps.
    #[derive(Clone, Copy)]
    #[repr(C)]
    pub(crate) struct Factors {
        /// Lag factor of each motor: `motor_alpha`, 0 for a stuck one.
        pub(crate) lag: [Wide; 4],
        /// Thrust factor of each rotor.
        pub(crate) kt: [Wide; 4],
        /// Torque factor of each rotor.
        pub(crate) kq: [Wide; 4],
    }

    /// Thrust/torque factors and motor lag factors of each lane at step `s`.
    pub(crate) fn faults_at(plan: &Plan, d: &[&DroneSetup; W], s: u32) -> Factors {
        let mut kt = [[0f32; W]; 4];
        let mut kq = [[0f32; W]; 4];
        let mut lag = [[0f32; W]; 4];
        for (l, d) in d.iter().enumerate() {
            let (t, q, stuck) = fault_factors(d, s);
            for r in 0..4 {
                kt[r][l] = t[r];
                kq[r][l] = q[r];
                lag[r][l] = if stuck[r] {
                    0.0
                } else {
                    plan.motor_alpha as f32
                };
            }
        }
        Factors {
            kt: kt.map(|a| Wide::load(&a)),
            kq: kq.map(|a| Wide::load(&a)),
            lag: lag.map(|a| Wide::load(&a)),
        }
    }

    /// First fault step after `s` over the lanes.
    pub(crate) fn next_fault(d: &[&DroneSetup; W], s: u32) -> u32 {
        d.iter()
            .flat_map(|d| [d.failure.step, d.loss.step, d.stuck.step])
            .filter(|&t| t > s)
            .min()
            .unwrap_or(NEVER)
    }

    /// Step `s` of every lane's motors (twin of [`reference::actuate`]): the factors are
    /// computed again only at a fault step (`next`, the group's next one); each motor moves
    /// its lag factor of the way to its command.
    #[inline(always)]
    pub(crate) fn actuate(
        plan: &Plan,
        d: &[&DroneSetup; W],
        s: u32,
        f: &mut Factors,
        next: &mut u32,
        w_cmd: &[Wide; 4],
        w_act: &mut [Wide; 4],
    ) {
        if s >= *next {
            *f = faults_at(plan, d, s);
            *next = next_fault(d, s);
        }
        for r in 0..4 {
            w_act[r] = w_act[r] + f.lag[r] * (w_cmd[r] - w_act[r]);
        }
    }
}
