//! Stage **environment**: the air and the pushes a drone flies in. At each control tick the
//! gust advances (`g = a g + b n`, `n` standard normal from the counter RNG, `g = sigma n` at
//! the first tick; `a`, `b`, `sigma` from [`crate::mc::GustPlan`] and the drone's drawn
//! intensity) and an impulse may start (probability per tick, force and torque magnitudes from
//! the plan's quantile tables, uniformly random directions); at each physics step the
//! environment of the step is assembled: the rotor factors from the actuate stage, the wind
//! plus the gust [m/s] on the airspeed, and the impulse force [N] and torque [N m] while it
//! lasts.
//!
//! Per-drone state: the gust (3 values), the impulse's end step, force and torque. Draws: the
//! gust stream (`gust_key`, counters `3 tick + c`) and the impulse stream (`impulse_key`,
//! counters `16 tick`, `16 tick + 1`, `16 tick + 2`, `8 tick + 2..8`). Twins: [`reference`]
//! (f64), [`twin`] (f32 lanes), `shaders/stage/environment.wgsl`.

use crate::mc::{DroneSetup, Plan};

/// Its entry in the stage registry ([`super::STAGES`]).
pub const STAGE: super::StageInfo = super::StageInfo {
    name: "environment",
    reads: &["kt", "kq", "gust intensity", "gust and impulse keys"],
    writes: &["env (kt, kq, wind, force, torque)"],
    state: &[
        "gust[3]",
        "impulse end step",
        "impulse force[3]",
        "impulse torque[3]",
    ],
    uniforms: &[
        "wind",
        "gust_a",
        "impulse_threshold",
        "impulse_steps",
        "force_q",
        "torque_q",
    ],
    draws: &[
        "gust: normal_keyed(gust_key, 3 tick + c)",
        "impulse: draw_keyed(impulse_key, 16 tick + k)",
    ],
    functions: &["environment_tick", "environment"],
    wgsl: include_str!("../../shaders/stage/environment.wgsl"),
    wgsl_path: "shaders/stage/environment.wgsl",
};

/// The f64 reference.
pub mod reference {
    use super::*;
    use crate::model::a::reference::Env;
    use crate::rng;
    use nalgebra::Vector3;

    /// What the stage carries for one drone from one step to the next.
    #[derive(Clone, Debug)]
    pub struct State {
        /// The gust [m/s], NED.
        pub gust: Vector3<f64>,
        /// First step without the current impulse.
        pub imp_end: u32,
        /// The current impulse's force [N], world frame.
        pub imp_force: Vector3<f64>,
        /// The current impulse's torque [N m], body frame.
        pub imp_torque: Vector3<f64>,
    }

    impl State {
        /// Still air, no impulse: the start of an episode.
        pub fn new() -> Self {
            State {
                gust: Vector3::zeros(),
                imp_end: 0,
                imp_force: Vector3::zeros(),
                imp_torque: Vector3::zeros(),
            }
        }
    }

    impl Default for State {
        fn default() -> Self {
            Self::new()
        }
    }

    /// Control tick `tick` (at step `s`) of drone `d`: the gust advances, an impulse may start.
    pub fn environment_tick(plan: &Plan, d: &DroneSetup, st: &mut State, s: u32, tick: u32) {
        if let Some(gp) = plan.gust {
            let (a, (b, sigma)) = (gp.a, gp.gains(d.gust_intensity));
            for c in 0..3 {
                let n = rng::normal_keyed(d.gust_key, tick.wrapping_mul(3).wrapping_add(c));
                let g = &mut st.gust[c as usize];
                *g = if tick == 0 { sigma * n } else { a * *g + b * n };
            }
        }
        if let Some(ip) = &plan.impulse
            && s >= st.imp_end
            && crate::mc::impulse_starts(ip, d.impulse_key, tick)
        {
            let (f, t) = crate::mc::impulse_draw(ip, d.impulse_key, tick);
            st.imp_end = s.saturating_add(ip.steps);
            st.imp_force = Vector3::from(f);
            st.imp_torque = Vector3::from(t);
        }
    }

    /// The environment of step `s`: rotor factors `kt`, `kq` (the actuate stage's), wind plus
    /// gust, the impulse while it lasts.
    pub fn environment(plan: &Plan, st: &State, kt: [f64; 4], kq: [f64; 4], s: u32) -> Env {
        Env {
            kt: kt.into(),
            kq: kq.into(),
            wind: Vector3::from(plan.wind) + st.gust,
            force: if s < st.imp_end {
                st.imp_force
            } else {
                Vector3::zeros()
            },
            torque: if s < st.imp_end {
                st.imp_torque
            } else {
                Vector3::zeros()
            },
        }
    }
}

/// The f32 twin, over the CPU engine's lanes. The lane group keeps the gust and the current
/// impulse force and torque in registers over its step loop; these functions take them as
/// arguments.
pub mod twin {
    use super::*;
    use crate::engine::cpu::{
        McEnv, W, Wide, WideU, gather, normal_lanes, normal_lanes_each, pcg_hash_lanes,
    };
    use crate::lane::Lane;
    use crate::rng;

    /// A lane group's gust draws: keys and gains, fixed over an episode.
    #[derive(Clone, Copy)]
    #[repr(C)]
    pub(crate) struct GustLanes {
        /// Each lane's gust stream key.
        pub(crate) keys: WideU,
        /// Each lane's gust noise gain `b` [m/s] ([`crate::mc::GustPlan::gains`]).
        pub(crate) b: Wide,
        /// Each lane's initial gust standard deviation `sigma` [m/s].
        pub(crate) sigma: Wide,
    }

    /// A lane group's impulses: what starts and ends them, and their values.
    #[derive(Clone, Copy)]
    #[repr(C)]
    pub(crate) struct ImpulseLanes {
        /// Each lane's impulse stream key.
        pub(crate) keys: WideU,
        /// Each lane's first step without its current impulse.
        pub(crate) end: [u32; W],
        /// Each lane's current impulse force [N].
        pub(crate) f: [[f32; 3]; W],
        /// Each lane's current impulse torque [N m].
        pub(crate) t: [[f32; 3]; W],
    }

    /// Control tick `tick` (at group step `s`) of every lane: the gust `gust` advances, an
    /// impulse may start (twin of [`reference::environment_tick`]). `aligned`: every lane's
    /// clock is the group's (a study), else lane `l` is at its own tick `lt[l]`; `next_end`
    /// is set to `s` when an impulse starts, so that the step picks its force up.
    #[allow(
        clippy::too_many_arguments,
        reason = "the twin of the reference's arguments, split by lanes"
    )]
    #[inline(always)]
    pub(crate) fn environment_tick(
        plan: &Plan,
        imp_q: Option<&(
            [f32; crate::mc::IMPULSE_TABLE + 1],
            [f32; crate::mc::IMPULSE_TABLE + 1],
        )>,
        d: &[&DroneSetup; W],
        live: usize,
        gust: &mut [Wide; 3],
        gl: &GustLanes,
        il: &mut ImpulseLanes,
        next_end: &mut u32,
        s: u32,
        tick: u32,
        aligned: bool,
        lt: &[u32; W],
    ) {
        if let Some(gp) = plan.gust {
            let (a, b, sigma) = (Wide::splat(gp.a as f32), gl.b, gl.sigma);
            for (c, g) in gust.iter_mut().enumerate() {
                let n = if aligned {
                    normal_lanes(gl.keys, tick.wrapping_mul(3).wrapping_add(c as u32))
                } else {
                    normal_lanes_each(
                        gl.keys,
                        lt.map(|t| t.wrapping_mul(3).wrapping_add(c as u32)),
                    )
                };
                *g = if aligned {
                    if tick == 0 { sigma * n } else { a * *g + b * n }
                } else {
                    let first = gather(|l| if lt[l] == 0 { 1.0 } else { 0.0 });
                    Wide::select(first.ge(Wide::splat(0.5)), sigma * n, a * *g + b * n)
                };
            }
        }
        if let (Some(ip), Some((fq, tq))) = (plan.impulse.as_ref(), imp_q) {
            let draws: [u32; W] = if aligned {
                let c = WideU::splat(rng::pcg_hash(tick.wrapping_mul(16)));
                pcg_hash_lanes(il.keys ^ c).to_array()
            } else {
                core::array::from_fn(|l| rng::draw_keyed(d[l].impulse_key, lt[l].wrapping_mul(16)))
            };
            for l in 0..live {
                if s >= il.end[l] && draws[l] < ip.threshold {
                    (il.f[l], il.t[l]) =
                        crate::mc::impulse_draw_f32(fq, tq, d[l].impulse_key, lt[l]);
                    il.end[l] = s.saturating_add(ip.steps);
                    *next_end = s;
                }
            }
        }
    }

    /// The environment of step `s` of every lane (twin of [`reference::environment`]): rotor
    /// factors `kt`, `kq`, wind `wind0` plus gust, the impulse force `f_now` and torque
    /// `t_now`, picked up again from `il` only at the group's next impulse start or end
    /// (`next_end`).
    #[allow(
        clippy::too_many_arguments,
        reason = "the twin of the reference's arguments, split by lanes"
    )]
    #[inline(always)]
    pub(crate) fn environment(
        il: &ImpulseLanes,
        next_end: &mut u32,
        f_now: &mut [Wide; 3],
        t_now: &mut [Wide; 3],
        wind0: [Wide; 3],
        gust: &[Wide; 3],
        kt: [Wide; 4],
        kq: [Wide; 4],
        s: u32,
    ) -> McEnv<Wide> {
        if s >= *next_end {
            let on: [bool; W] = core::array::from_fn(|l| s < il.end[l]);
            *f_now = core::array::from_fn(|k| gather(|l| if on[l] { il.f[l][k] } else { 0.0 }));
            *t_now = core::array::from_fn(|k| gather(|l| if on[l] { il.t[l][k] } else { 0.0 }));
            *next_end = il
                .end
                .iter()
                .copied()
                .filter(|&e| e > s)
                .min()
                .unwrap_or(crate::mc::NEVER);
        }
        let g = gust;
        McEnv {
            kt,
            kq,
            wind: [wind0[0] + g[0], wind0[1] + g[1], wind0[2] + g[2]],
            force: *f_now,
            torque: *t_now,
        }
    }
}
