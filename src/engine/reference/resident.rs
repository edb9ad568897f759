//! The reference engine of the stepping API ([`crate::sim`]): the drones held resident between
//! calls, each advanced one control period per call.

use super::McModel;
use super::step::RefDrone;
use crate::error::Result;
use crate::mc::{ACTION_WIDTH, ActionKind, DroneOutcome, DroneSetup, Plan};
use crate::model::with_model;
use rayon::prelude::*;

/// The reference engine held between calls of the stepping API: every drone on its own clock,
/// advanced one control period per call in parallel.
struct Resident<const N: usize, M> {
    plan: Plan,
    acts: ActionKind,
    drones: Vec<RefDrone<N>>,
    model: core::marker::PhantomData<M>,
}

impl<const N: usize, M: McModel<N> + Send + Sync> crate::mc::SimCore for Resident<N, M> {
    fn step(&mut self, actions: &[f32], out: &mut crate::mc::SimBuffers) -> Result<()> {
        let (plan, acts) = (&self.plan, self.acts);
        self.drones
            .par_iter_mut()
            .zip(out.state.par_chunks_mut(N))
            .zip(out.status.par_iter_mut())
            .zip(out.steps.par_iter_mut())
            .enumerate()
            .for_each(|(i, (((d, x), st), sp))| {
                let a: Option<[f64; ACTION_WIDTH]> = (acts != ActionKind::Builtin)
                    .then(|| core::array::from_fn(|k| actions[i * ACTION_WIDTH + k] as f64));
                let until = d.s.saturating_add(plan.per);
                d.advance::<M>(plan, until, acts, a.as_ref(), None);
                d.write_state(x, st, sp);
            });
        Ok(())
    }

    fn reset(
        &mut self,
        drones: &[(usize, DroneSetup)],
        out: &mut crate::mc::SimBuffers,
    ) -> Result<()> {
        for (i, setup) in drones {
            let d = RefDrone::<N>::new::<M>(&self.plan, setup.clone());
            d.write_state(
                &mut out.state[i * N..(i + 1) * N],
                &mut out.status[*i],
                &mut out.steps[*i],
            );
            self.drones[*i] = d;
        }
        Ok(())
    }

    fn outcomes(&mut self) -> Result<Vec<DroneOutcome>> {
        Ok(self.drones.iter().map(|d| d.outcome()).collect())
    }
}

fn resident_with<const N: usize, M: McModel<N> + Send + Sync + 'static>(
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>> {
    let mut plan = plan.clone();
    plan.record = None;
    let drones: Vec<RefDrone<N>> = setups
        .into_iter()
        .map(|d| RefDrone::<N>::new::<M>(&plan, d))
        .collect();
    for (i, d) in drones.iter().enumerate() {
        d.write_state(
            &mut out.state[i * N..(i + 1) * N],
            &mut out.status[i],
            &mut out.steps[i],
        );
    }
    Ok(Box::new(Resident::<N, M> {
        plan,
        acts,
        drones,
        model: core::marker::PhantomData,
    }))
}

/// Host memory [B] of one resident drone of the stepping API.
pub(crate) fn resident_bytes_per_drone(plan: &Plan) -> u64 {
    with_model!(plan.model, |N, M| std::mem::size_of::<RefDrone<N>>() as u64)
}

/// The reference engine for the stepping API: the drones `setups` (in order) held resident,
/// commands from `acts`; their initial states written into `out`.
pub(crate) fn resident(
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>> {
    with_model!(plan.model, |N, M| resident_with::<N, M>(
        plan, acts, setups, out
    ))
}
