//! Study runs of the CPU engine: every drone of a range flown from the first step to the last,
//! with or without recording.

use super::step::LaneGroup;
use super::{Controls, McTwin, W};
use crate::error::Result;
use crate::integrator::Integrator;
use crate::integrator::twin::Scheme;
use crate::integrator::twin::{Euler, Rk4, SemiImplicitEuler};
use crate::mc::{ActionKind, DroneOutcome, DroneSetup, Plan};
use crate::model::with_model;
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

fn run_with<const N: usize, M: McTwin<N>, S: Scheme>(
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    let ctrl = Controls::new(plan);
    if let Some(sink) = sink {
        return run_recorded::<N, M, S>(plan, range, &ctrl, progress, sink);
    }
    // A lane group runs until its last drone stops. Drones whose first fault comes at about
    // the same time crash at about the same time, so grouping them by it keeps the lanes busy
    // (a 10 s rotor-failure study: 76 % -> ~100 % of the lanes live); under a fault-tolerant
    // law the detection delay decides who survives, so it is the first key
    // ([`Plan::lane_key`]). Lanes never interact, so the grouping changes no result; outcomes
    // go back to index order at the end.
    let faulty = {
        let f = &plan.scenario.faults;
        f.rotor_failure.is_some() || f.loss_of_effectiveness.is_some() || f.stuck_motor.is_some()
    };
    let order: Vec<u64> = if faulty {
        let mut keyed: Vec<((u32, u32), u64)> = range
            .clone()
            .into_par_iter()
            .map(|i| (plan.lane_key(i), i))
            .collect();
        keyed.par_sort_unstable();
        keyed.into_iter().map(|(_, i)| i).collect()
    } else {
        range.collect()
    };
    let done = AtomicU64::new(0);
    let parts: Vec<Vec<DroneOutcome>> = order
        .par_chunks(W)
        .map(|ids| {
            let live = ids.len();
            let setups: Vec<DroneSetup> =
                ids.iter().map(|&i| plan.setup(i)).collect::<Result<_>>()?;
            let mut g = LaneGroup::<N, M>::new(plan, ActionKind::Builtin, setups);
            g.advance::<S>(plan, &ctrl, plan.steps, None, None, None);
            progress(done.fetch_add(live as u64, Ordering::Relaxed) + live as u64);
            Ok(g.outcomes())
        })
        .collect::<Result<_>>()?;
    let mut out: Vec<DroneOutcome> = parts.into_iter().flatten().collect();
    if faulty {
        out.par_sort_unstable_by_key(|o| o.index);
    }
    Ok(out)
}

/// Every lane group advances one block of samples at a time, writing its recorded drones'
/// values into the block.
fn run_recorded<const N: usize, M: McTwin<N>, S: Scheme>(
    plan: &Plan,
    range: core::ops::Range<u64>,
    ctrl: &Controls,
    progress: &(dyn Fn(u64) + Sync),
    sink: &mut crate::mc::record::Sink,
) -> Result<Vec<DroneOutcome>> {
    let r = plan
        .record
        .as_ref()
        .expect("sink only with a recording plan");
    let ids: Vec<u64> = range.clone().collect();
    let mut groups: Vec<LaneGroup<N, M>> = ids
        .par_chunks(W)
        .map(|ids| {
            let setups = ids.iter().map(|&i| plan.setup(i)).collect::<Result<_>>()?;
            Ok(LaneGroup::<N, M>::new(plan, ActionKind::Builtin, setups))
        })
        .collect::<Result<_>>()?;
    let mut recorded = 0;
    for g in groups.iter_mut() {
        g.rec_base = recorded;
        recorded += g.rec_lanes.len();
    }
    let per_block = crate::mc::record::samples_per_block(plan, recorded);
    let raw = N + crate::mc::record::RAW_EXTRA;
    let n = range.end - range.start;
    let mut first = 0u32;
    let mut spare = None;
    while first < r.samples {
        let samples = per_block.min(r.samples - first);
        let until = r.step_of(first + samples);
        let mut data =
            crate::mc::record::block_buffer(spare.take(), recorded * samples as usize * raw);
        {
            let out = crate::mc::record::BlockOut::new(&mut data, recorded, raw, first);
            groups
                .par_iter_mut()
                .for_each(|g| g.advance::<S>(plan, ctrl, until, Some(&out), None, None));
        }
        spare = sink(crate::mc::record::RawBlock {
            first,
            samples,
            data,
        })?;
        progress((n as f64 * until as f64 / plan.steps.max(1) as f64) as u64);
        first += samples;
    }
    Ok(groups.iter().flat_map(|g| g.outcomes()).collect())
}

/// Simulates drones `range` (global indices) in index order; with `sink`, hands the recorded
/// rows over block by block.
pub fn run(
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    dispatch!(
        plan.model,
        plan.integrator,
        run_with(plan, range, progress, sink)
    )
}

/// Host memory [B] per drone of the lane groups a recording run keeps alive all at once: the
/// group's lanes (a share of the group) and the drone's draws.
pub(crate) fn lane_bytes_per_drone(plan: &Plan) -> u64 {
    let group = with_model!(plan.model, |N, M| std::mem::size_of::<LaneGroup<N, M>>());
    (group as u64).div_ceil(W as u64) + std::mem::size_of::<DroneSetup>() as u64 + 8
}
