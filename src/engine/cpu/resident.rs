//! The resident CPU engine of the stepping API: every lane group held between calls.

use super::step::{LaneGroup, prefetch};
use super::{Controls, McTwin, W};
use crate::error::Result;
use crate::integrator::Integrator;
use crate::integrator::twin::Scheme;
use crate::integrator::twin::{Euler, Rk4, SemiImplicitEuler};
use crate::mc::{ACTION_WIDTH, ActionKind, DroneOutcome, DroneSetup, Plan};
use rayon::prelude::*;

/// The CPU engine held between calls of the stepping API: every lane group resident, advanced
/// one control period per call in parallel, drones in index order.
struct Resident<const N: usize, M: McTwin<N>, S: Scheme> {
    plan: Plan,
    ctrl: Controls,
    groups: Vec<LaneGroup<N, M>>,
    scheme: core::marker::PhantomData<S>,
}

impl<const N: usize, M: McTwin<N>, S: Scheme> Resident<N, M, S> {
    /// Writes lane group `g`'s drones into the lent buffers.
    fn write_group(&self, g: usize, out: &mut crate::mc::SimBuffers) {
        let grp = &self.groups[g];
        let (b, n) = (g * W, grp.live());
        grp.write_state(
            &mut out.state[b * N..(b + n) * N],
            &mut out.status[b..b + n],
            &mut out.steps[b..b + n],
        );
    }
}

impl<const N: usize, M: McTwin<N> + Send + Sync, S: Scheme + Send> crate::mc::SimCore
    for Resident<N, M, S>
where
    LaneGroup<N, M>: Send,
{
    fn step(&mut self, actions: &[f32], out: &mut crate::mc::SimBuffers) -> Result<()> {
        let plan = &self.plan;
        let ctrl = &self.ctrl;
        let kind_reads = self
            .groups
            .first()
            .is_some_and(|g| g.acts != ActionKind::Builtin);
        let until = self
            .groups
            .first()
            .map_or(0, |g| g.step_now())
            .saturating_add(plan.per);
        let (rows, _) = actions.as_chunks::<ACTION_WIDTH>();
        // Runs of groups per task: within one, the next group's memory is fetched while the
        // current one flies (every group's state comes from DRAM once per call at large N).
        const RUN: usize = 64;
        self.groups
            .par_chunks_mut(RUN)
            .zip(out.state.par_chunks_mut(RUN * W * N))
            .zip(out.status.par_chunks_mut(RUN * W))
            .zip(out.steps.par_chunks_mut(RUN * W))
            .enumerate()
            .for_each(|(r, (((grps, x), st), sp))| {
                for k in 0..grps.len() {
                    let g = r * RUN + k;
                    if grps.get(k + 1).is_some() {
                        // The next group's action rows (its hot bytes are prefetched by
                        // `advance`, spread over the steps): read once per call, they come
                        // from memory, a miss per group and call otherwise.
                        if let Some(next) =
                            rows.get((g + 1) * W..(g + 2) * W).filter(|_| kind_reads)
                        {
                            let next: &[[f32; ACTION_WIDTH]; W] = next.try_into().expect("W rows");
                            prefetch(next, size_of_val(next));
                        }
                    }
                    let (grp, rest) = grps[k..].split_first_mut().expect("k < len");
                    let live = grp.live();
                    // A whole group reads its rows where the caller wrote them; a last group
                    // of fewer drones repeats its last row into the idle lanes.
                    let tail: [[f32; ACTION_WIDTH]; W];
                    let act: Option<&[[f32; ACTION_WIDTH]; W]> = if !kind_reads {
                        None
                    } else if let Some(rows) = rows.get(g * W..(g + 1) * W).filter(|_| live == W) {
                        Some(rows.try_into().expect("W rows"))
                    } else {
                        tail = core::array::from_fn(|l| rows[g * W + l.min(live - 1)]);
                        Some(&tail)
                    };
                    grp.advance::<S>(plan, ctrl, until, None, act, rest.first());
                    grp.finish_episodes(plan);
                    let (a, b) = (k * W, (k * W + live).min(st.len()));
                    grp.write_state(&mut x[a * N..b * N], &mut st[a..b], &mut sp[a..b]);
                }
            });
        Ok(())
    }

    fn reset(
        &mut self,
        drones: &[(usize, DroneSetup)],
        out: &mut crate::mc::SimBuffers,
    ) -> Result<()> {
        for (i, d) in drones {
            let g = &mut self.groups[i / W];
            g.reset_lane(&self.plan, i % W, d.clone());
        }
        let mut touched: Vec<usize> = drones.iter().map(|(i, _)| i / W).collect();
        touched.dedup();
        for g in touched {
            self.write_group(g, out);
        }
        Ok(())
    }

    fn outcomes(&mut self) -> Result<Vec<DroneOutcome>> {
        Ok(self.groups.iter().flat_map(|g| g.outcomes()).collect())
    }
}

fn resident_with<const N: usize, M: McTwin<N> + Send + Sync + 'static, S: Scheme + Send + 'static>(
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>>
where
    LaneGroup<N, M>: Send,
{
    let mut plan = plan.clone();
    plan.record = None;
    let ctrl = Controls::new(&plan);
    let groups: Vec<LaneGroup<N, M>> = setups
        .chunks(W)
        .map(|c| LaneGroup::<N, M>::new(&plan, acts, c.to_vec()))
        .collect();
    let r = Resident::<N, M, S> {
        plan,
        ctrl,
        groups,
        scheme: core::marker::PhantomData,
    };
    for g in 0..r.groups.len() {
        r.write_group(g, out);
    }
    Ok(Box::new(r))
}

/// The CPU engine for the stepping API: the drones `setups` (in order) held resident, with
/// commands from `acts`; their initial states written into `out`.
pub(crate) fn resident(
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>> {
    dispatch!(
        plan.model,
        plan.integrator,
        resident_with(plan, acts, setups, out)
    )
}
