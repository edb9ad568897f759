//! Stage **tick**, each control period: the task's setpoint (what the outcome checks measure,
//! whoever commands), then the commands of the plan's law ([`crate::laws`]) or of the caller's
//! action. A hover holds its point; a step task switches to its second point at
//! `switch_step`; waypoints advance when the drone is within the acceptance radius [m] of the
//! current one (at the tick, on the state before the law acts); a circle or figure-eight gives
//! the position [m], velocity [m/s] and acceleration [m/s^2] of [`crate::mc::Trajectory`] at the
//! drone's step. Without a trajectory the velocity and acceleration setpoints are zero.
//!
//! Reads the state and the drone's step; writes the setpoint (and the waypoint index, its
//! per-drone state). Uniforms: the task's kind, points, switch step, radius and trajectory
//! constants. No draws. Twins: [`reference`] (f64), [`twin`] (f32 lanes),
//! `shaders/stage/tick.wgsl`; the laws' own files hold what each law computes from it.

use crate::mc::Plan;
use crate::scenario::TaskKind;

/// Its entry in the stage registry ([`super::STAGES`]).
pub const STAGE: super::StageInfo = super::StageInfo {
    name: "tick",
    reads: &["state", "episode step"],
    writes: &[
        "p_ref",
        "v_ref",
        "a_ref",
        "w_cmd (the law's or the caller's)",
    ],
    state: &["waypoint index", "p_ref[3]", "the law's state"],
    uniforms: &[
        "task",
        "points",
        "n_points",
        "switch_step",
        "radius",
        "traj",
        "traj_step",
    ],
    draws: &[],
    functions: &["setpoint"],
    wgsl: include_str!("../../shaders/stage/tick.wgsl"),
    wgsl_path: "shaders/stage/tick.wgsl",
};

/// The f64 reference.
pub mod reference {
    use super::*;
    use crate::engine::reference::McModel;
    use nalgebra::{SVector, Vector3};

    /// The task's setpoint at step `s` of the drone's episode, state `x`: writes the position
    /// setpoint `p_ref` (unchanged without a task) and the waypoint index `wp`; returns the
    /// velocity and acceleration setpoints.
    pub(crate) fn setpoint<const N: usize, M: McModel<N>>(
        plan: &Plan,
        s: u32,
        x: &SVector<f64, N>,
        wp: &mut usize,
        p_ref: &mut Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let (mut v_ref, mut a_ref) = (Vector3::zeros(), Vector3::zeros());
        if let Some(tr) = plan.task.as_ref().and_then(|t| t.trajectory.as_ref()) {
            let (p, v, a) = tr.reference(s);
            *p_ref = Vector3::from(p);
            v_ref = Vector3::from(v);
            a_ref = Vector3::from(a);
        } else if let Some(t) = &plan.task {
            if t.kind == TaskKind::Waypoints
                && *wp + 1 < t.points.len()
                && (M::position(x) - Vector3::from(t.points[*wp])).norm() < t.radius
            {
                *wp += 1;
            }
            let k = if t.kind == TaskKind::Step && s >= t.switch_step {
                1
            } else {
                *wp
            };
            *p_ref = Vector3::from(t.points[k]);
        }
        (v_ref, a_ref)
    }
}

/// The f32 twin, over the CPU engine's lanes.
pub mod twin {
    use super::*;
    use crate::engine::cpu::{McTwin, W, Wide, gather, lanes};

    /// The task's setpoint of every lane at group step `s` (twin of [`reference::setpoint`]):
    /// `aligned`, every lane at step `s` of its episode (a study), else lane `l` at its own
    /// step `ls[l]`.
    #[allow(
        clippy::too_many_arguments,
        reason = "the twin of the reference's arguments, split by lanes"
    )]
    #[inline(always)]
    pub(crate) fn setpoint<const N: usize, M: McTwin<N>>(
        plan: &Plan,
        s: u32,
        aligned: bool,
        ls: &[u32; W],
        x: &[Wide; N],
        wp: &mut [usize; W],
        p_ref: &mut [Wide; 3],
    ) -> ([Wide; 3], [Wide; 3]) {
        let zero = Wide::splat(0.0);
        let splat = |v: f64| Wide::splat(v as f32);
        let (mut v_ref, mut a_ref) = ([zero; 3], [zero; 3]);
        if let Some(tr) = plan.task.as_ref().and_then(|t| t.trajectory.as_ref()) {
            let phase = if aligned {
                Wide::splat(tr.phase(s) as f32)
            } else {
                gather(|l| tr.phase(ls[l]) as f32)
            };
            (*p_ref, v_ref, a_ref) = tr.twin(phase);
        } else if let Some(t) = &plan.task {
            let points = &t.points;
            *p_ref = if t.kind == TaskKind::Waypoints {
                let px = M::position(x).map(lanes);
                for (l, k) in wp.iter_mut().enumerate() {
                    let q = points[*k];
                    let dd: [f32; 3] = core::array::from_fn(|j| px[j][l] - q[j] as f32);
                    let dist = (dd[0] * dd[0] + dd[1] * dd[1] + dd[2] * dd[2]).sqrt();
                    if *k + 1 < points.len() && dist < t.radius as f32 {
                        *k += 1;
                    }
                }
                core::array::from_fn(|j| gather(|l| points[wp[l]][j] as f32))
            } else if aligned {
                let k = usize::from(t.kind == TaskKind::Step && s >= t.switch_step);
                points[k].map(splat)
            } else {
                let k: [usize; W] = core::array::from_fn(|l| {
                    usize::from(t.kind == TaskKind::Step && ls[l] >= t.switch_step)
                });
                core::array::from_fn(|j| gather(|l| points[k[l]][j] as f32))
            };
        }
        (v_ref, a_ref)
    }
}
