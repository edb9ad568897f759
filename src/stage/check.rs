//! Stage **check**: the outcome limits on the state a step produced, in order: non-finite
//! (`diverged`), altitude below `plan.ground_altitude` [m] (`ground`), tilt beyond the limit
//! (`tilt`, as a cosine against `plan.cos_max_tilt`), distance to the setpoint beyond
//! `plan.max_position_error` [m] (`position_error`); and the metrics the outcome reports: the
//! sum of squared position errors [m^2], their maximum, the smallest tilt cosine. A drone with
//! an event keeps the state before the non-finite step and stops.
//!
//! Reads the new state and the task's setpoint; writes the state (when finite), the metrics and
//! the status. Per-drone state: the three metrics (`DYN_SUM_SQ`, `DYN_MAX_E2`, `DYN_MIN_COS`).
//! No draws. Twins: [`reference`] (f64), [`twin`] (f32 lanes), `shaders/stage/check.wgsl`.

use crate::mc::Plan;
use crate::status::Status;

/// Its entry in the stage registry ([`super::STAGES`]).
pub const STAGE: super::StageInfo = super::StageInfo {
    name: "check",
    reads: &["new state", "p_ref"],
    writes: &["state", "status", "metrics"],
    state: &["sum_sq", "max_e2", "min_cos"],
    uniforms: &["ground_altitude", "cos_max_tilt", "max_position_error2"],
    draws: &[],
    functions: &["check"],
    wgsl: include_str!("../../shaders/stage/check.wgsl"),
    wgsl_path: "shaders/stage/check.wgsl",
};

/// The f64 reference.
pub mod reference {
    use super::*;
    use crate::engine::reference::McModel;
    use nalgebra::{SVector, Vector3};

    /// What the outcome reports of a drone's flight so far.
    #[derive(Clone, Copy, Debug)]
    pub struct Metrics {
        /// Sum over the steps of the squared distance to the setpoint [m^2].
        pub sum_sq: f64,
        /// Largest squared distance to the setpoint [m^2].
        pub max_e2: f64,
        /// Smallest cosine of the tilt.
        pub min_cos: f64,
    }

    /// Checks the state `nx` a step produced: `x` becomes `nx` when it is finite, the metrics
    /// take its error and tilt; the event it meets, if any.
    pub(crate) fn check<const N: usize, M: McModel<N>>(
        plan: &Plan,
        x: &mut SVector<f64, N>,
        nx: SVector<f64, N>,
        p_ref: &Vector3<f64>,
        m: &mut Metrics,
    ) -> Option<Status> {
        if !nx.iter().all(|v| v.is_finite()) {
            return Some(Status::Diverged);
        }
        *x = nx;
        let e2 = (M::position(x) - p_ref).norm_squared();
        let cos_tilt = M::cos_tilt(x);
        m.sum_sq += e2;
        m.max_e2 = m.max_e2.max(e2);
        m.min_cos = m.min_cos.min(cos_tilt);
        if M::altitude(x) < plan.ground_altitude {
            Some(Status::Ground)
        } else if cos_tilt < plan.cos_max_tilt {
            Some(Status::Tilt)
        } else if e2 > plan.max_position_error * plan.max_position_error {
            Some(Status::PositionError)
        } else {
            None
        }
    }
}

/// The f32 twin, over the CPU engine's lanes.
pub mod twin {
    use super::*;
    use crate::engine::cpu::{McTwin, Wide};
    use crate::lane::Lane;

    type Mask = <Wide as Lane>::Mask;

    /// The limits in lanes, built once per run of the step loop.
    #[derive(Clone, Copy)]
    pub(crate) struct Limits {
        ground: Wide,
        cos_max_tilt: Wide,
        max_err2: Wide,
    }

    impl Limits {
        /// The plan's limits, rounded to f32.
        pub(crate) fn new(plan: &Plan) -> Self {
            let splat = |v: f64| Wide::splat(v as f32);
            Limits {
                ground: splat(plan.ground_altitude),
                cos_max_tilt: splat(plan.cos_max_tilt),
                max_err2: splat(plan.max_position_error * plan.max_position_error),
            }
        }
    }

    /// Which lanes met which limit at a step.
    #[derive(Clone, Copy)]
    pub(crate) struct Events {
        /// Lanes whose new state is finite.
        pub(crate) fin: Mask,
        /// Lanes below the ground altitude.
        pub(crate) ground: Mask,
        /// Lanes beyond the tilt limit.
        pub(crate) tilt: Mask,
        /// Active lanes that met any limit (or became non-finite): they stop here.
        pub(crate) ev: Mask,
    }

    impl Events {
        /// The status of lane `l`, one of those in `ev`: the first limit it met in the order
        /// of [`reference::check`].
        pub(crate) fn status(&self, l: usize) -> Status {
            if !Wide::mask_lane(self.fin, l) {
                Status::Diverged
            } else if Wide::mask_lane(self.ground, l) {
                Status::Ground
            } else if Wide::mask_lane(self.tilt, l) {
                Status::Tilt
            } else {
                Status::PositionError
            }
        }
    }

    /// Checks the states `nx` a step produced on every `active` lane (twin of
    /// [`reference::check`]): `x` takes the finite ones, the metrics their error and tilt.
    #[allow(
        clippy::too_many_arguments,
        reason = "the metrics live in registers over the step loop"
    )]
    #[inline(always)]
    pub(crate) fn check<const N: usize, M: McTwin<N>>(
        lim: &Limits,
        active: Mask,
        x: &mut [Wide; N],
        nx: &[Wide; N],
        p_ref: &[Wide; 3],
        sum_sq: &mut Wide,
        max_e2: &mut Wide,
        min_cos: &mut Wide,
    ) -> Events {
        let zero = Wide::splat(0.0);
        let fin = nx
            .iter()
            .fold(nx[0].finite(), |m, v| Wide::and(m, v.finite()));
        let pos = M::position(nx);
        let pr = p_ref;
        let d3 = [pos[0] - pr[0], pos[1] - pr[1], pos[2] - pr[2]];
        let e2 = d3[0] * d3[0] + d3[1] * d3[1] + d3[2] * d3[2];
        let cos_tilt = M::cos_tilt(nx);
        let ok = Wide::and(active, fin);
        for (x, n) in x.iter_mut().zip(nx) {
            *x = Wide::select(ok, *n, *x);
        }
        *sum_sq += Wide::select(ok, e2, zero);
        *max_e2 = Wide::select(Wide::and(ok, e2.ge(*max_e2)), e2, *max_e2);
        *min_cos = Wide::select(Wide::and(ok, min_cos.ge(cos_tilt)), cos_tilt, *min_cos);
        let ground = Wide::not(M::altitude(nx).ge(lim.ground));
        let tilt = Wide::not(cos_tilt.ge(lim.cos_max_tilt));
        let perr = Wide::not(lim.max_err2.ge(e2));
        let ev = Wide::and(
            active,
            Wide::or(Wide::not(fin), Wide::or(ground, Wide::or(tilt, perr))),
        );
        Events {
            fin,
            ground,
            tilt,
            ev,
        }
    }
}
