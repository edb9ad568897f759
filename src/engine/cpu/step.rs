//! The step loop of the CPU engine: a lane group in flight ([`LaneGroup`]), advanced step by
//! step by studies and the stepping API, and the prefetch hints it and the resident engine use.

use super::{Controls, McEnv, McTwin, Plant, W, Wide, WideU, gather, lanes, zero_f};
use crate::control::twin::{
    attitude_loop, position_loop, rate_loop, rate_setpoint, velocity_setpoint,
};
use crate::integrator::twin::Scheme;
use crate::lane::{Lane, sin_cos};
use crate::laws::pid::{load_twin, store_twin};
use crate::laws::{LAW_STATE, TwinTick};
use crate::mc::record::{RAW_CMD, RAW_EXTRA};
use crate::mc::{ACTION_WIDTH, ActionKind, DroneOutcome, DroneSetup, NEVER, Plan, Status};
use crate::stage::{actuate, check, environment, tick};

/// First fault step of each lane's episode ([`crate::laws::TwinTick::fault_steps`]).
fn first_faults(d: &[&DroneSetup; W]) -> [u32; W] {
    d.map(|d| d.failure.step.min(d.loss.step).min(d.stuck.step))
}

/// The gust gains `(b, sigma)` of drone `d` in f32 ([`crate::mc::GustPlan::gains`], rounded once
/// from f64 as the kernel's columns are); zero without gusts.
fn gust_gains(plan: &Plan, d: &DroneSetup) -> (f32, f32) {
    plan.gust.map_or((0.0, 0.0), |gp| {
        let (b, sigma) = gp.gains(d.gust_intensity);
        (b as f32, sigma as f32)
    })
}

/// One lane group in flight: everything the step loop carries from one step to the next, so
/// that a run can stop at any step and go on (recording runs advance every group one block of
/// samples at a time). `repr(C)` with the fields every call reads first: the stepping API
/// brings each group from memory once per call and prefetches only that part
/// ([`Self::hot_bytes`]); the gust and impulse columns follow (read only by plans that have
/// them), then what waypoints, recording and events read.
#[repr(C)]
pub(crate) struct LaneGroup<const N: usize, M: McTwin<N>> {
    x: [Wide; N],
    p: M::Params<Wide>,
    w_cmd: [Wide; 4],
    w_act: [Wide; 4],
    /// The actuate stage's rotor and lag factors ([`actuate::twin::Factors`]).
    rotors: actuate::twin::Factors,
    p_ref: [Wide; 3],
    active: <Wide as Lane>::Mask,
    sum_sq: Wide,
    max_e2: Wide,
    min_cos: Wide,
    /// The law's state ([`crate::laws::Law::STATE`]), or the built-in loops' of caller actions.
    law_st: [Wide; LAW_STATE],
    heading: (Wide, Wide),
    until_tick: u32,
    next_tick: u32,
    /// Next physics step.
    s: u32,
    next: u32,
    imp_next_end: u32,
    /// Where the commands come from at each tick.
    pub(super) acts: ActionKind,
    /// Every `t0` is 0: the per-lane clocks are the group's.
    aligned: bool,
    /// Global step at which each lane's episode began (all 0 in a study; `Sim::reset` moves
    /// them), so that faults, noise counters, tasks and events run on each drone's own clock.
    t0: [u32; W],
    /// Each lane's first fault step of its episode.
    first_fault: [u32; W],
    /// Each lane's detection step of its episode ([`DroneSetup::detection_step`]).
    detect: [u32; W],
    /// Each lane's failed rotor.
    failed: [u32; W],
    status: [Status; W],
    event: [u32; W],
    live: usize,
    /// The lanes' draws; fault steps on the group's clock (shifted by `t0`).
    setups: Vec<DroneSetup>,
    // Read and written only by plans with gusts (zero otherwise).
    gust: [Wide; 3],
    /// The environment stage's gust keys and gains, from each lane's drawn intensity.
    gusts: environment::twin::GustLanes,
    // Read and written only by plans with impulses (zero otherwise).
    f_now: [Wide; 3],
    t_now: [Wide; 3],
    /// The environment stage's impulses.
    impulses: environment::twin::ImpulseLanes,
    // Read by waypoint tasks, recording and events only.
    wp: [usize; W],
    /// Lanes recorded, in index order.
    pub(super) rec_lanes: Vec<usize>,
    /// Recorded drones before this group's first (its rows' offset in a block).
    pub(super) rec_base: usize,
    /// Which of commands, speeds, setpoint, wind, impulse and rotor factors the writer reads
    /// (`RecordPlan::reads_extras`).
    rec_extras: [bool; 6],
    /// Raw values after the state of each lane when its event happened (commands, speeds,
    /// setpoint, the environment of its last step).
    frozen: [[f32; RAW_EXTRA]; W],
}

impl<const N: usize, M: McTwin<N>> LaneGroup<N, M> {
    /// Idle lanes repeat the last drone and are inactive from the start.
    pub(crate) fn new(plan: &Plan, acts: ActionKind, setups: Vec<DroneSetup>) -> Self {
        let live = setups.len();
        let d: [&DroneSetup; W] = core::array::from_fn(|l| &setups[l.min(live - 1)]);
        let x0: Vec<Vec<f64>> = d.iter().map(|d| d.initial_state(plan.model)).collect();
        let x: [Wide; N] = core::array::from_fn(|c| gather(|l| x0[l][c] as f32));
        let pa: Vec<Vec<f64>> = d.iter().map(|d| M::columns(&d.params)).collect();
        let pcols: Vec<Wide> = (0..pa[0].len())
            .map(|c| gather(|l| pa[l][c] as f32))
            .collect();
        let splat = |v: f64| Wide::splat(v as f32);
        let heading = sin_cos(splat(plan.task.as_ref().map_or(0.0, |t| t.yaw)));
        let rec_lanes = (0..live)
            .filter(|&l| plan.is_recorded(setups[l].index))
            .collect();
        LaneGroup {
            acts,
            t0: [0; W],
            aligned: true,
            live,
            rec_lanes,
            rec_base: 0,
            rec_extras: plan
                .record
                .as_ref()
                .map_or([false; 6], |r| r.reads_extras()),
            x,
            p: M::params(&pcols),
            law_st: [zero_f(); LAW_STATE],
            first_fault: first_faults(&d),
            detect: d.map(|d| d.detection_step),
            failed: d.map(|d| d.failure.rotor),
            gust: [zero_f(); 3],
            heading,
            gusts: environment::twin::GustLanes {
                keys: WideU::new(core::array::from_fn(|l| d[l].gust_key)),
                b: gather(|l| gust_gains(plan, d[l]).0),
                sigma: gather(|l| gust_gains(plan, d[l]).1),
            },
            impulses: environment::twin::ImpulseLanes {
                keys: WideU::new(core::array::from_fn(|l| d[l].impulse_key)),
                end: [0u32; W],
                f: [[0f32; 3]; W],
                t: [[0f32; 3]; W],
            },
            f_now: [zero_f(); 3],
            t_now: [zero_f(); 3],
            imp_next_end: NEVER,
            w_cmd: [zero_f(); 4],
            w_act: [zero_f(); 4],
            wp: [0usize; W],
            p_ref: M::position(&x),
            rotors: actuate::twin::faults_at(plan, &d, 0),
            next: actuate::twin::next_fault(&d, 0),
            status: [Status::Active; W],
            event: [plan.steps; W],
            active: gather(|l| if l < live { 1.0 } else { 0.0 }).ge(Wide::splat(0.5)),
            sum_sq: zero_f(),
            max_e2: zero_f(),
            min_cos: M::cos_tilt(&x),
            until_tick: 0,
            next_tick: 0,
            s: 0,
            frozen: [[0f32; RAW_EXTRA]; W],
            setups,
        }
    }

    /// Raw value `RAW_CMD + c` after the state (`c` < `RAW_EXTRA`; the status slot is 0) of
    /// every lane in environment `env`: commands, speeds, setpoint, wind plus gust, impulse
    /// force and torque, rotor factors.
    #[inline(always)]
    fn extra(&self, env: &McEnv<Wide>, c: usize) -> Wide {
        use crate::mc::record::{
            RAW_ACT, RAW_FORCE, RAW_KQ, RAW_KT, RAW_SETPOINT, RAW_STATUS, RAW_TORQUE, RAW_WIND,
        };
        match c {
            RAW_CMD..RAW_ACT => self.w_cmd[c - RAW_CMD],
            RAW_ACT..RAW_SETPOINT => self.w_act[c - RAW_ACT],
            RAW_SETPOINT..RAW_STATUS => self.p_ref[c - RAW_SETPOINT],
            RAW_STATUS => zero_f(),
            RAW_WIND..RAW_FORCE => env.wind[c - RAW_WIND],
            RAW_FORCE..RAW_TORQUE => env.force[c - RAW_FORCE],
            RAW_TORQUE..RAW_KT => env.torque[c - RAW_TORQUE],
            RAW_KT..RAW_KQ => env.kt[c - RAW_KT],
            RAW_KQ..RAW_EXTRA => env.kq[c - RAW_KQ],
            _ => zero_f(),
        }
    }

    /// The raw values after the state of every lane, as recorded ([`Self::extra`]).
    fn extras_now(&self, env: &McEnv<Wide>) -> [[f32; RAW_EXTRA]; W] {
        let v: [[f32; W]; RAW_EXTRA] = core::array::from_fn(|c| lanes(self.extra(env, c)));
        core::array::from_fn(|l| core::array::from_fn(|c| v[c][l]))
    }

    /// Writes sample `k` of the recorded lanes into `out`, flying lanes in environment `env`
    /// (frozen lanes repeat their last row): twin of the reference's `record_row`, for every
    /// lane.
    fn record_row(&self, out: &crate::mc::record::BlockOut, k: u32, env: &McEnv<Wide>) {
        let m = self.rec_lanes.len();
        if m == 0 {
            return;
        }
        let xs = self.x.map(lanes);
        let j0 = self.rec_base;
        // Usually every lane is recorded and flying: each value is one run of lanes.
        let all = m == W && (0..W).all(|l| Wide::mask_lane(self.active, l));
        if all {
            // SAFETY: recorded drones `j0..j0 + W` belong to this lane group alone.
            unsafe {
                for (c, x) in xs.iter().enumerate() {
                    out.put_run(k, c, j0, x);
                }
                for c in (0..RAW_EXTRA).filter(|&c| c != crate::mc::record::RAW_STATUS) {
                    if self.rec_extras[crate::mc::record::extra_group(c)] {
                        out.put_run(k, N + c, j0, &lanes(self.extra(env, c)));
                    }
                }
                out.put_run(k, N + crate::mc::record::RAW_STATUS, j0, &[0.0; W]);
            }
            return;
        }
        let now = self.extras_now(env);
        for (jj, &l) in self.rec_lanes.iter().enumerate() {
            let j = j0 + jj;
            let flying = Wide::mask_lane(self.active, l);
            let extra = if flying { &now[l] } else { &self.frozen[l] };
            // SAFETY: recorded drone `j` belongs to this lane group alone.
            unsafe {
                for (c, x) in xs.iter().enumerate() {
                    out.put(k, c, j, x[l]);
                }
                for (c, &v) in extra.iter().enumerate() {
                    if c != crate::mc::record::RAW_STATUS
                        && self.rec_extras[crate::mc::record::extra_group(c)]
                    {
                        out.put(k, N + c, j, v);
                    }
                }
                out.put(
                    k,
                    N + crate::mc::record::RAW_STATUS,
                    j,
                    self.status[l].code() as f32,
                );
            }
        }
    }

    /// Advances every lane to step `until`; with `rec` records the samples on the way. `act`
    /// holds each lane's action for the ticks on the way (caller-driven groups advance one
    /// control period per call); `ctrl` the constants of the law and the built-in loops;
    /// `next` the group that flies after this one (the stepping API), whose hot bytes are
    /// prefetched a share per step (a hint: no result depends on it).
    pub(crate) fn advance<S: Scheme>(
        &mut self,
        plan: &Plan,
        ctrl: &Controls,
        until: u32,
        rec: Option<&crate::mc::record::BlockOut>,
        act: Option<&[[f32; ACTION_WIDTH]; W]>,
        next: Option<&Self>,
    ) {
        let every = plan.record.as_ref().map_or(NEVER, |r| r.every);
        // The next group's hot bytes, a share per step (4 lines of model Q's 37 at 10 steps
        // per call): a burst of all of them at the group's start left the call's memory
        // traffic adding to the physics instead of overlapping it (BENCHMARKS.md, "The
        // caller-driven loop's actions check": 0.74x - 0.82x -> 0.80x - 0.87x the study).
        let s_start = self.s;
        let steps_left = until.saturating_sub(self.s).max(1) as usize;
        let next_bytes = next.map_or(0, |n| n.hot_bytes(plan));
        let share = next_bytes.div_ceil(steps_left).next_multiple_of(64);
        let splat = |v: f64| Wide::splat(v as f32);
        let dt = splat(plan.dt);
        let h = splat(plan.h);
        let wind0 = plan.wind.map(splat);
        let (w_min, w_max) = (splat(plan.w_min), splat(plan.w_max));
        let limits = check::twin::Limits::new(plan);
        let zero = Wide::splat(0.0);
        let mut until_rec = match &rec {
            Some(_) => (every - self.s % every) % every,
            None => NEVER,
        };
        // Held outside `self` while the loop mutates the rest of it.
        let setups = std::mem::take(&mut self.setups);
        let live = self.live;
        let d: [&DroneSetup; W] = core::array::from_fn(|l| &setups[l.min(live - 1)]);
        // The state and the error accumulators live in locals over the loop, written back to
        // `self` where it is read (`record_row`, the end). Updated in place in `self`, LLVM
        // turned their `select(ok, new, old)` into masked stores (`vmaskmovps` with AVX2, 15
        // per step), microcoded on AMD cores: a fifth of the PID study's samples on Zen 2, which
        // ran it at 2.8x the bare dynamics (BENCHMARKS.md, AMD EPYC). Same operations, same bits.
        let mut x = self.x;
        let (mut sum_sq, mut max_e2, mut min_cos) = (self.sum_sq, self.max_e2, self.min_cos);
        // Zero and never touched in `self` without gusts or impulses (`hot_bytes`).
        let (gusts, impulses) = (plan.gust.is_some(), plan.impulse.is_some());
        let mut gust = if gusts { self.gust } else { [zero; 3] };
        let (mut f_now, mut t_now) = if impulses {
            (self.f_now, self.t_now)
        } else {
            ([zero; 3], [zero; 3])
        };
        while self.s < until {
            let s = self.s;
            if !Wide::any(self.active) {
                // Every lane is frozen: the remaining samples repeat the frozen rows.
                self.x = x;
                if let Some(out) = rec {
                    let mut k = s.div_ceil(every);
                    // In u64: one past the last sample may lie beyond u32 steps.
                    while (k as u64) * (every as u64) < until as u64 {
                        // No lane flies: the environment is not read.
                        self.record_row(out, k, &McEnv::still());
                        k += 1;
                    }
                }
                self.s = until;
                // The countdown and the tick counter as if the steps had run (ticks fall on
                // multiples of `per` of the group's clock).
                self.until_tick = (plan.per - until % plan.per) % plan.per;
                self.next_tick = until.div_ceil(plan.per);
                break;
            }
            // A countdown rather than `s % per`: an integer division per step costs ~10 % here.
            if self.until_tick == 0 {
                // The law's and the loops' constants are read through a reference the optimiser
                // cannot see through: otherwise it hoists the loads of them out of the step loop
                // into stack slots, hundreds of instructions at each call (~1.1 physics steps of
                // a group; a call of the stepping API flies 10), where a study pays them once.
                // The tick reads them from the same L1 lines either way.
                let ctrl = core::hint::black_box(ctrl);
                self.until_tick = plan.per;
                let tick = self.next_tick;
                self.next_tick += 1;
                // Each lane's own tick and step since its episode began: the group's in a
                // study, where they are not computed.
                let (lt, ls): ([u32; W], [u32; W]) = if self.aligned {
                    ([tick; W], [s; W])
                } else {
                    (
                        core::array::from_fn(|l| tick - self.t0[l] / plan.per),
                        core::array::from_fn(|l| s - self.t0[l]),
                    )
                };
                environment::twin::environment_tick(
                    plan,
                    ctrl.imp_q.as_ref(),
                    &d,
                    self.live,
                    &mut gust,
                    &self.gusts,
                    &mut self.impulses,
                    &mut self.imp_next_end,
                    s,
                    tick,
                    self.aligned,
                    &lt,
                );
                // The task's setpoint: what the outcome checks measure, whoever commands.
                let (v_ref, a_ref) = tick::twin::setpoint::<N, M>(
                    plan,
                    s,
                    self.aligned,
                    &ls,
                    &x,
                    &mut self.wp,
                    &mut self.p_ref,
                );
                let clamp_cmd =
                    |u: Wide| Wide::select(u.ge(w_max), w_max, Wide::select(u.ge(w_min), u, w_min));
                self.w_cmd = match self.acts {
                    ActionKind::Builtin => {
                        let tick = TwinTick {
                            p_ref: self.p_ref,
                            v_ref,
                            a_ref,
                            heading: self.heading,
                            h,
                            step: self.aligned.then_some(s),
                            steps: &ls,
                            fault_steps: &self.first_fault,
                            detect_steps: &self.detect,
                            failed_rotors: &self.failed,
                        };
                        let plant = Plant::<N, M> {
                            x: &x,
                            c: &ctrl.loops,
                            w_min,
                            w_max,
                            model: core::marker::PhantomData,
                        };
                        ctrl.law.command(&tick, &mut self.law_st, &plant)
                    }
                    kind => {
                        let a = act.expect("actions for a caller-driven group");
                        let col = |k: usize| gather(|l| a[l][k]);
                        let c = || &ctrl.loops;
                        let cv = M::view(&x);
                        let mut cs = load_twin(&self.law_st);
                        let cmd = match kind {
                            ActionKind::Motors => core::array::from_fn(|r| clamp_cmd(col(r))),
                            ActionKind::ThrustRates => {
                                let w_sp = rate_setpoint([col(1), col(2), col(3)], c());
                                let tau = rate_loop(w_sp, cv.w, c(), &mut cs, h);
                                M::mix(col(0), tau, c())
                            }
                            ActionKind::Velocity | ActionKind::Position => {
                                let target = [col(0), col(1), col(2)];
                                let v_sp = if kind == ActionKind::Position {
                                    position_loop(cv.p, target, c())
                                } else {
                                    velocity_setpoint(target, c())
                                };
                                let (thrust, w_sp) = attitude_loop(
                                    v_sp,
                                    cv.v,
                                    cv.r,
                                    sin_cos(col(3)),
                                    c(),
                                    &mut cs,
                                    h,
                                );
                                let tau = rate_loop(w_sp, cv.w, c(), &mut cs, h);
                                M::mix(thrust, tau, c())
                            }
                            ActionKind::Builtin => unreachable!("matched above"),
                        };
                        store_twin(&cs, &mut self.law_st);
                        cmd
                    }
                };
                if self.aligned {
                    if s == 0 {
                        self.w_act = self.w_cmd;
                    }
                } else {
                    // A lane's first tick starts its motors at the command.
                    let first = gather(|l| if ls[l] == 0 { 1.0 } else { 0.0 }).ge(Wide::splat(0.5));
                    for r in 0..4 {
                        self.w_act[r] = Wide::select(first, self.w_cmd[r], self.w_act[r]);
                    }
                }
            }
            self.until_tick -= 1;
            if let Some(n) = next {
                let from = (s - s_start) as usize * share;
                prefetch_range(n, from, (from + share).min(next_bytes));
            }
            actuate::twin::actuate(
                plan,
                &d,
                s,
                &mut self.rotors,
                &mut self.next,
                &self.w_cmd,
                &mut self.w_act,
            );
            let env = environment::twin::environment(
                &self.impulses,
                &mut self.imp_next_end,
                &mut f_now,
                &mut t_now,
                wind0,
                &gust,
                self.rotors.kt,
                self.rotors.kq,
                s,
            );
            if until_rec == 0 {
                until_rec = every;
                if let Some(out) = rec {
                    self.x = x;
                    self.record_row(out, s / every, &env);
                }
            }
            until_rec -= 1;
            let nx = S::step::<Wide, N, M, McEnv<Wide>>(&x, &self.w_act, &self.p, &env, dt);
            let active = self.active;
            let events = check::twin::check::<N, M>(
                &limits,
                active,
                &mut x,
                &nx,
                &self.p_ref,
                &mut sum_sq,
                &mut max_e2,
                &mut min_cos,
            );
            let ev = events.ev;
            self.s = s + 1;
            if Wide::any(ev) {
                let now = self.extras_now(&env);
                for (l, now) in now.iter().enumerate() {
                    if !Wide::mask_lane(ev, l) {
                        continue;
                    }
                    self.status[l] = events.status(l);
                    self.event[l] = s + 1 - self.t0[l];
                    self.frozen[l] = *now;
                }
                self.active = Wide::and(active, Wide::not(ev));
            }
        }
        self.x = x;
        (self.sum_sq, self.max_e2, self.min_cos) = (sum_sq, max_e2, min_cos);
        if gusts {
            self.gust = gust;
        }
        if impulses {
            (self.f_now, self.t_now) = (f_now, t_now);
        }
        self.setups = setups;
    }

    /// Starts lane `l` again at the group's current step with draws `d` (a new episode of
    /// its drone): state, controller, motors, noise, impulses, statistics and status as at the
    /// start of a study; the other lanes are untouched.
    pub(crate) fn reset_lane(&mut self, plan: &Plan, l: usize, mut d: DroneSetup) {
        let s = self.s;
        self.first_fault[l] = d.failure.step.min(d.loss.step).min(d.stuck.step);
        self.detect[l] = d.detection_step;
        self.failed[l] = d.failure.rotor;
        // Fault steps move onto the group's clock.
        for f in [&mut d.failure, &mut d.loss, &mut d.stuck] {
            if f.step != NEVER {
                f.step = f.step.saturating_add(s).min(NEVER - 1);
            }
        }
        let x0 = d.initial_state(plan.model);
        let set = |v: &mut Wide, x: f32| {
            let mut a = lanes(*v);
            a[l] = x;
            *v = Wide::load(&a);
        };
        for (c, v) in self.x.iter_mut().enumerate() {
            set(v, x0[c] as f32);
        }
        let xl: [f32; N] = core::array::from_fn(|c| x0[c] as f32);
        let mut keys = self.gusts.keys.to_array();
        keys[l] = d.gust_key;
        self.gusts.keys = WideU::new(keys);
        let (b, sigma) = gust_gains(plan, &d);
        set(&mut self.gusts.b, b);
        set(&mut self.gusts.sigma, sigma);
        let mut keys = self.impulses.keys.to_array();
        keys[l] = d.impulse_key;
        self.impulses.keys = WideU::new(keys);
        self.setups[l] = d;
        let live = self.live;
        let dd: [&DroneSetup; W] = core::array::from_fn(|k| &self.setups[k.min(live - 1)]);
        let pa: Vec<Vec<f64>> = dd.iter().map(|d| M::columns(&d.params)).collect();
        let pcols: Vec<Wide> = (0..pa[0].len())
            .map(|c| gather(|k| pa[k][c] as f32))
            .collect();
        self.p = M::params(&pcols);
        self.rotors = actuate::twin::faults_at(plan, &dd, s);
        self.next = actuate::twin::next_fault(&dd, s);
        for v in self.law_st.iter_mut() {
            set(v, 0.0);
        }
        for k in 0..3 {
            set(&mut self.gust[k], 0.0);
        }
        let pos = M::position(&xl);
        for (p, v) in self.p_ref.iter_mut().zip(pos) {
            set(p, v);
        }
        for r in 0..4 {
            set(&mut self.w_cmd[r], 0.0);
            set(&mut self.w_act[r], 0.0);
        }
        self.impulses.end[l] = 0;
        self.impulses.f[l] = [0.0; 3];
        self.impulses.t[l] = [0.0; 3];
        // The impulse columns are rebuilt at the next step.
        self.imp_next_end = s;
        self.wp[l] = 0;
        self.status[l] = Status::Active;
        self.event[l] = plan.steps;
        set(&mut self.sum_sq, 0.0);
        set(&mut self.max_e2, 0.0);
        set(&mut self.min_cos, M::cos_tilt(&xl));
        self.frozen[l] = [0.0; RAW_EXTRA];
        let mut on = [false; W];
        for (k, o) in on.iter_mut().enumerate() {
            *o = if k == l {
                true
            } else {
                Wide::mask_lane(self.active, k)
            };
        }
        self.active = gather(|k| if on[k] { 1.0 } else { 0.0 }).ge(Wide::splat(0.5));
        self.t0[l] = s;
        self.aligned = self.t0.iter().all(|&t| t == 0);
    }

    /// Ends the episodes that have flown the scenario's whole duration: their drones stop with
    /// a success, as at the end of a study.
    pub(crate) fn finish_episodes(&mut self, plan: &Plan) {
        let s = self.s;
        let mut on = [false; W];
        for (l, o) in on.iter_mut().enumerate() {
            *o = Wide::mask_lane(self.active, l) && s - self.t0[l] < plan.steps;
            if Wide::mask_lane(self.active, l) && !*o {
                self.status[l] = Status::Success;
            }
        }
        self.active = gather(|k| if on[k] { 1.0 } else { 0.0 }).ge(Wide::splat(0.5));
    }

    /// Bytes at the start of the group that every call of `plan` reads ([`LaneGroup`]'s
    /// layout): up to the gust columns, the impulse columns or the waypoint indices. A field
    /// read on every call but not prefetched costs a miss per group and call (the clocks,
    /// status and event steps that `finish_episodes` and `write_state` read).
    fn hot_bytes(&self, plan: &Plan) -> usize {
        let end = if plan.impulse.is_some() {
            &raw const self.wp as usize
        } else if plan.gust.is_some() {
            &raw const self.f_now as usize
        } else {
            &raw const self.gust as usize
        };
        end - (self as *const Self as usize)
    }

    /// Lanes in use (the rest repeat the last drone, inactive).
    pub(crate) fn live(&self) -> usize {
        self.live
    }

    /// The group's current step (its clock).
    pub(crate) fn step_now(&self) -> u32 {
        self.s
    }

    /// Writes each live lane's state into `x` (drone-major rows of `N`), its status code into
    /// `status` and its steps flown in the episode (at the event for a stopped drone) into
    /// `steps`.
    pub(crate) fn write_state(&self, x: &mut [f32], status: &mut [u32], steps: &mut [u32]) {
        // W columns at a time through one register transpose: row `l` of a block is lane `l`'s
        // values of those columns (a scalar scatter of every value cost ~6 % of a call).
        for c0 in (0..N).step_by(W) {
            let n = (N - c0).min(W);
            let block: [Wide; W] =
                core::array::from_fn(|k| if k < n { self.x[c0 + k] } else { zero_f() });
            let rows = Wide::transpose(block);
            for (l, row) in rows.iter().enumerate().take(self.live) {
                x[l * N + c0..l * N + c0 + n].copy_from_slice(&row.as_array()[..n]);
            }
        }
        for l in 0..self.live {
            let flying = Wide::mask_lane(self.active, l);
            status[l] = self.status[l].code();
            steps[l] = if flying {
                self.s - self.t0[l]
            } else {
                self.event[l]
            };
        }
    }

    pub(crate) fn outcomes(&self) -> Vec<DroneOutcome> {
        let xs = self.x.map(lanes);
        let (sum_sq, max_e2, min_cos) =
            (lanes(self.sum_sq), lanes(self.max_e2), lanes(self.min_cos));
        (0..self.live)
            .map(|l| DroneOutcome {
                index: self.setups[l].index,
                // Still flying at the end of the study: it flew the whole duration.
                status: match self.status[l] {
                    Status::Active => Status::Success,
                    s => s,
                },
                event_step: self.event[l],
                sum_sq_error: sum_sq[l] as f64,
                max_error: (max_e2[l] as f64).sqrt(),
                min_cos_tilt: min_cos[l] as f64,
                state: (0..N).map(|c| xs[c][l] as f64).collect(),
            })
            .collect()
    }
}

/// Asks the CPU to bring the first `bytes` bytes of `v` into the cache (a hint; nothing on
/// other targets).
#[inline(always)]
pub(super) fn prefetch<T>(v: &T, bytes: usize) {
    prefetch_range(v, 0, bytes)
}

/// [`prefetch`] of bytes `from..to` of `v`.
#[inline(always)]
fn prefetch_range<T>(v: &T, from: usize, to: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        let p = v as *const T as *const i8;
        for off in (from..to.min(size_of::<T>())).step_by(64) {
            // SAFETY: a prefetch never faults; the addresses lie within `v`.
            unsafe {
                core::arch::x86_64::_mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T0 }>(
                    p.wrapping_add(off),
                )
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (v, from, to);
}
