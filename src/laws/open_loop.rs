//! `kind = "open_loop"`: piecewise-constant actuator commands from `schedule`, clamped to the
//! actuator limits; no task (the outcome checks measure the distance to the initial position)
//! and no state.

use super::{Law, LawContext, RefPlant, Tick, TwinPlant, TwinTick};
use crate::error::{Error, Result};
use crate::lane::Lane;
use crate::mc::MAX_TABLE;
use crate::scenario::{Scenario, bad, exact, nonneg, nonneg_f64};
use nalgebra::Vector4;
use serde::Deserialize;

/// One segment of an open-loop motor schedule: `u` from time `t` [s] on.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleEntry {
    /// Start [s].
    pub t: f64,
    /// Motor speeds [rad/s] (A, Q) or thrusts [N] (B).
    #[serde(deserialize_with = "exact::array")]
    pub u: [f64; 4],
}

/// The open loop's keys of `[controller]`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenLoopConfig {
    /// Segments sorted by `t`, the first at t = 0.
    pub schedule: Vec<ScheduleEntry>,
}

/// The schedule compiled: (first physics step, commands) per segment, sorted by step.
#[derive(Clone, Debug, PartialEq)]
pub struct OpenLoopPlan {
    /// Segments, the first at step 0.
    pub segments: Vec<(u32, [f64; 4])>,
}

/// `vec4<u32>` rows of the segment step table.
pub const SEGMENT_STEP_ROWS: usize = MAX_TABLE / 4;

const _: () = assert!(
    MAX_TABLE.is_multiple_of(4),
    "segment steps fill whole vec4 rows"
);

crate::law_uniforms! {
    /// The kernel's copy of the schedule (`ctrl.law` in shaders/law_open_loop.wgsl).
    OpenLoopUniforms {
        /// Commands of each segment (f32 roundings of the plan's).
        segments: [[f32; 4]; MAX_TABLE],
        /// First step of each segment, four per row.
        segment_steps: [[u32; 4]; SEGMENT_STEP_ROWS],
        /// Segments in use.
        n_segments: u32,
        /// Padding.
        _pad0: u32,
        /// Padding.
        _pad1: u32,
        /// Padding.
        _pad2: u32,
    }
}

/// The twin's schedule: the plan's, rounded to f32 when a tick reads it.
pub struct OpenLoopTwin {
    segments: Vec<(u32, [f64; 4])>,
}

/// Open-loop command at step `s`: the last segment that has started.
pub fn schedule_at(segments: &[(u32, [f64; 4])], s: u32) -> [f64; 4] {
    segments
        .iter()
        .rev()
        .find(|(start, _)| *start <= s)
        .map_or([0.0; 4], |(_, u)| *u)
}

/// The open-loop law.
pub struct OpenLoop;

impl Law for OpenLoop {
    const NAME: &'static str = "open_loop";
    const TASK: bool = false;
    const STATE: usize = 0;
    const WGSL: &'static str = include_str!("../../shaders/law_open_loop.wgsl");
    type Config = OpenLoopConfig;
    type Plan = OpenLoopPlan;
    type Twin<R: Lane> = OpenLoopTwin;
    type Uniforms = OpenLoopUniforms;

    fn validate(c: &OpenLoopConfig, _s: &Scenario) -> Result<()> {
        let schedule = &c.schedule;
        if schedule.first().map(|e| e.t) != Some(0.0) {
            return Err(bad(
                "controller.schedule[0].t",
                "missing",
                "the first entry must start at t = 0",
            ));
        }
        for (k, e) in schedule.iter().enumerate() {
            nonneg_f64(&format!("controller.schedule[{k}].t"), e.t)?;
            if k > 0 && e.t <= schedule[k - 1].t {
                return Err(bad(
                    &format!("controller.schedule[{k}].t"),
                    e.t,
                    "times must increase",
                ));
            }
            for (j, u) in e.u.iter().enumerate() {
                nonneg(&format!("controller.schedule[{k}].u[{j}]"), *u)?;
            }
        }
        Ok(())
    }

    fn compile(c: &OpenLoopConfig, ctx: &LawContext) -> Result<OpenLoopPlan> {
        let sched = &c.schedule;
        if sched.len() > MAX_TABLE {
            return Err(Error::invalid(
                "controller.schedule",
                sched.len(),
                format!("at most {MAX_TABLE} segments"),
            ));
        }
        Ok(OpenLoopPlan {
            segments: sched
                .iter()
                .map(|e| (crate::mc::step_at(e.t, ctx.dt), e.u))
                .collect(),
        })
    }

    /// The fields of `[controller]` before the registry (kind, task, gains, schedule), so
    /// that the scenario hashes of existing studies stay.
    fn debug_keys(c: &OpenLoopConfig, d: &mut std::fmt::DebugStruct<'_, '_>) {
        d.field("gains", &crate::scenario::Gains::default())
            .field("schedule", &Some(&c.schedule));
    }

    fn uniforms(p: &OpenLoopPlan) -> OpenLoopUniforms {
        let mut u: OpenLoopUniforms = bytemuck::Zeroable::zeroed();
        u.n_segments = p.segments.len() as u32;
        for (k, (s, w)) in p.segments.iter().enumerate() {
            u.segments[k] = w.map(|v| v as f32);
            u.segment_steps[k / 4][k % 4] = *s;
        }
        u
    }

    fn twin_params<R: Lane>(p: &OpenLoopPlan) -> OpenLoopTwin {
        OpenLoopTwin {
            segments: p.segments.clone(),
        }
    }

    fn reference<P: RefPlant>(
        p: &OpenLoopPlan,
        t: &Tick,
        _st: &mut [f64],
        plant: &P,
    ) -> Vector4<f64> {
        plant.clamp(Vector4::from(schedule_at(&p.segments, t.step)))
    }

    #[inline(always)]
    fn twin<R: Lane, P: TwinPlant<R>>(
        c: &OpenLoopTwin,
        t: &TwinTick<'_, R>,
        _st: &mut [R],
        plant: &P,
    ) -> [R; 4] {
        let u = match t.step {
            Some(s) => schedule_at(&c.segments, s).map(|u| R::splat(u as f32)),
            None => {
                let w: Vec<[f64; 4]> = t
                    .steps
                    .iter()
                    .map(|&s| schedule_at(&c.segments, s))
                    .collect();
                core::array::from_fn(|r| {
                    let lane: Vec<f32> = w.iter().map(|w| w[r] as f32).collect();
                    R::load(&lane)
                })
            }
        };
        plant.clamp(u)
    }
}
