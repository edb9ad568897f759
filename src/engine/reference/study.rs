//! Study runs on the reference engine ([`crate::mc`]): drones simulated to the end in
//! parallel, the recorded ones' rows handed over as one block.

use super::step::drone;
use crate::error::{Error, Result};
use crate::mc::record::BlockOut;
use crate::mc::{DroneOutcome, DroneSetup, Plan};
use crate::model::with_model;
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// Simulates one drone from its draws.
pub fn simulate_drone(plan: &Plan, d: &DroneSetup) -> DroneOutcome {
    simulate_recorded(plan, d, None)
}

/// Simulates one drone, recording it as drone `j` of `block` when given.
fn simulate_recorded(plan: &Plan, d: &DroneSetup, rec: Option<(&BlockOut, usize)>) -> DroneOutcome {
    with_model!(plan.model, |N, M| drone::<N, M>(plan, d, rec))
}

/// Most bytes of raw values the reference engine holds: it simulates each drone to the end, so
/// the whole recording sits in memory before it is handed over as one block.
const MAX_RECORDING_BYTES: usize = 1 << 30;

/// Simulates drones `range` (global indices), in parallel, in index order; with `sink`, the
/// recorded drones' rows go to it as one block of every sample.
pub fn run(
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    let recorded = if sink.is_some() {
        plan.recorded_in(range.clone())
    } else {
        Vec::new()
    };
    let (raw, samples) = (
        crate::mc::record::raw_width(plan.model),
        plan.record.as_ref().map_or(0, |r| r.samples),
    );
    let bytes = recorded.len().saturating_mul(samples as usize * raw * 4);
    if bytes > MAX_RECORDING_BYTES {
        return Err(Error::BatchTooLarge {
            requested: recorded.len() as u64,
            reason: format!(
                "the reference engine holds the whole recording in memory ({} MiB > {} MiB); record with the cpu or gpu engine, fewer drones or a larger record.every",
                bytes >> 20,
                MAX_RECORDING_BYTES >> 20
            ),
        });
    }
    let mut data = vec![0f32; bytes / 4];
    let done = AtomicU64::new(0);
    let out = {
        let block = BlockOut::new(&mut data, recorded.len(), raw, 0);
        range
            .into_par_iter()
            .map(|i| {
                let rec = recorded.binary_search(&i).ok().map(|j| (&block, j));
                let o = simulate_recorded(plan, &plan.setup(i)?, rec);
                let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_multiple_of(256) {
                    progress(n);
                }
                Ok(o)
            })
            .collect::<Result<Vec<_>>>()?
    };
    if let Some(sink) = sink {
        sink(crate::mc::record::RawBlock {
            first: 0,
            samples,
            data,
        })?;
    }
    Ok(out)
}
