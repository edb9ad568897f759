//! The task a law tracks ([`TaskPlan`]) and the time-parametrised paths ([`Trajectory`]).

use crate::error::{Error, Result};
use crate::scenario::TaskKind;

/// The task of a law that tracks one ([`crate::laws::Law::TASK`]): the setpoints the engines
/// choose at each control tick, and what the outcome checks measure against.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskPlan {
    /// Task kind.
    pub kind: TaskKind,
    /// Setpoints [m] (NED): hover 1, step 2 (from, to), waypoints n.
    pub points: Vec<[f64; 3]>,
    /// Step task: first physics step with the second setpoint.
    pub switch_step: u32,
    /// Waypoints: acceptance radius [m].
    pub radius: f64,
    /// Yaw setpoint [rad].
    pub yaw: f64,
    /// Circle and figure-eight: the path as a function of the drone's clock (`points` holds
    /// its centre).
    pub trajectory: Option<Trajectory>,
}

/// Radians per unit of a trajectory's phase: a `u32` phase counts turns in units of 2^-32, so
/// that `step * phase_step` wraps exactly once per lap on every engine (integer arithmetic, no
/// growth of the f32 angle's rounding with time).
pub const PHASE_TO_RAD: f64 = core::f64::consts::TAU / 4_294_967_296.0;

/// A time-parametrised task compiled (circle or figure-eight about `centre`): at physics step
/// `s` of the drone's episode the phase angle is `th = i32(s * phase_step) PHASE_TO_RAD` in
/// [-pi, pi), and
/// * circle: `p = c + r (cos th, sin th, 0)`, `v = r w (-sin th, cos th, 0)`,
///   `a = -r w^2 (cos th, sin th, 0)`;
/// * figure-eight (Gerono): `p = c + r (sin th, sin th cos th, 0)`,
///   `v = r w (cos th, cos^2 th - sin^2 th, 0)`, `a = -r w^2 (sin th, 4 sin th cos th, 0)`;
///
/// with `w = phase_step PHASE_TO_RAD / dt` the angular rate of the phase as rounded to a whole
/// number of 2^-32 turns per step (relative period error below `2^-33 period / dt`, 1e-7 for
/// a 4 s lap at 1 kHz): `v` and `a` are the exact derivatives of the path that is flown.
/// The reference ([`Trajectory::reference`]) and the f32 twins (`engine::cpu`, `mc.wgsl`) differ
/// only by the f32 roundings of the angle and the products, bounded for all time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trajectory {
    /// Circle or figure-eight.
    pub kind: TaskKind,
    /// Centre [m] (NED).
    pub centre: [f64; 3],
    /// Radius (circle) or half-length (figure-eight) `r` [m].
    pub radius: f64,
    /// `r w` [m/s].
    pub speed: f64,
    /// `r w^2` [m/s^2].
    pub accel: f64,
    /// Phase per physics step, in 2^-32 turns.
    pub phase_step: u32,
}

impl Trajectory {
    /// Compiles a circle or figure-eight of radius `radius` [m] about `centre` with a lap of
    /// `period` [s], physics step `dt` [s]; the period must span at least 4 steps.
    pub fn new(
        kind: TaskKind,
        centre: [f64; 3],
        radius: f64,
        period: f64,
        dt: f64,
    ) -> Result<Self> {
        let inc = (dt / period * 4_294_967_296.0).round();
        if !(inc >= 1.0 && inc <= (1u64 << 30) as f64) {
            return Err(Error::invalid(
                "controller.task.period",
                period,
                format!(
                    "must span 4 to 2^32 physics steps of {dt} s (a lap of {:.3e} s to {:.3e} s)",
                    4.0 * dt,
                    4_294_967_296.0 * dt
                ),
            ));
        }
        let phase_step = inc as u32;
        let w = phase_step as f64 * PHASE_TO_RAD / dt;
        Ok(Trajectory {
            kind,
            centre,
            radius,
            speed: radius * w,
            accel: radius * w * w,
            phase_step,
        })
    }

    /// The phase at step `step` of the episode, in 2^-32 turns as a signed angle.
    #[inline(always)]
    pub fn phase(&self, step: u32) -> i32 {
        step.wrapping_mul(self.phase_step) as i32
    }

    /// f64 reference: position [m], velocity [m/s] and acceleration [m/s^2] setpoints (NED) at
    /// step `step` of the episode.
    pub fn reference(&self, step: u32) -> ([f64; 3], [f64; 3], [f64; 3]) {
        let th = self.phase(step) as f64 * PHASE_TO_RAD;
        let (s, c) = th.sin_cos();
        let (r, rw, rw2) = (self.radius, self.speed, self.accel);
        let p0 = self.centre;
        match self.kind {
            TaskKind::FigureEight => {
                let sc = s * c;
                (
                    [p0[0] + r * s, p0[1] + r * sc, p0[2]],
                    [rw * c, rw * (c * c - s * s), 0.0],
                    [-(rw2 * s), -(rw2 * (4.0 * sc)), 0.0],
                )
            }
            _ => (
                [p0[0] + r * c, p0[1] + r * s, p0[2]],
                [-(rw * s), rw * c, 0.0],
                [-(rw2 * c), -(rw2 * s), 0.0],
            ),
        }
    }

    /// f32 twin of [`Trajectory::reference`] over lanes, from the phase of each lane (same
    /// operations; the constants rounded to f32).
    #[inline(always)]
    pub fn twin<R: crate::lane::Lane>(&self, phase: R) -> ([R; 3], [R; 3], [R; 3]) {
        let k = |v: f64| R::splat(v as f32);
        let th = phase * k(PHASE_TO_RAD);
        let (s, c) = crate::lane::sin_cos(th);
        let (r, rw, rw2) = (k(self.radius), k(self.speed), k(self.accel));
        let p0 = self.centre.map(k);
        let z = R::splat(0.0);
        match self.kind {
            TaskKind::FigureEight => {
                let sc = s * c;
                (
                    [p0[0] + r * s, p0[1] + r * sc, p0[2]],
                    [rw * c, rw * (c * c - s * s), z],
                    [-(rw2 * s), -(rw2 * (R::splat(4.0) * sc)), z],
                )
            }
            _ => (
                [p0[0] + r * c, p0[1] + r * s, p0[2]],
                [-(rw * s), rw * c, z],
                [-(rw2 * c), -(rw2 * s), z],
            ),
        }
    }
}
