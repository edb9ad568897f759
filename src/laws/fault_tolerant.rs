//! `kind = "fault_tolerant"`: the cascaded PID until a rotor failure is *detected*, then the
//! relaxed-hover controller of Mueller and D'Andrea ("Stability and control of a quadrocopter
//! despite the complete loss of one, two, or three propellers", ICRA 2014) on the three
//! remaining rotors. The derivation of every number here is in `docs/fault_tolerant.md`.
//!
//! The relaxed hover: the body turns at constant rates `W = w_bar n` about a primary axis `n`
//! fixed in the body and vertical in the world; the thrust along `n` carries the weight, the
//! torque of the remaining thrusts balances the gyroscopic torque `W x I W` and the rate drag
//! `D_omega W`. Model A's frames: NED world, FRD body; `n` is the world's *up* direction seen
//! in the body (`(0, 0, -1)` for a level, non-spinning vehicle).

use super::pid::{Pid, PidConfig, PidPlan};
use super::{Law, LawContext, RefPlant, Tick, TwinPlant, TwinTick};
use crate::control::twin::ControlParams;
use crate::error::{Error, Result};
use crate::lane::Lane;
use crate::mc::NEVER;
use crate::model::ModelKind;
use crate::params::ParamsA;
use crate::scenario::{Dist, Gains, Scenario, bad, positive};
use nalgebra::{Matrix4, SMatrix, Vector3, Vector4};
use serde::Deserialize;

/// Spin sign of each rotor in model A's yaw row `tau_z = k (F1 - F2 + F3 - F4)` (SPEC 1.1).
pub const SPIN: [f64; 4] = [1.0, -1.0, 1.0, -1.0];

/// Largest tilt of `n` from body `-z` the solver follows [rad]: beyond it the thrust's
/// vertical share falls below cos(1.2) = 0.36 and no rotor margin is left to use.
const MAX_SOLVER_TILT: f64 = 1.2;

/// Step of the continuation in the opposite rotor's thrust ratio `rho` (dimensionless).
const RHO_STEP: f64 = 0.01;

/// The body torque [N m] of rotor thrusts `f` [N] in model A's "+" layout (SPEC 1.3:
/// `tau = (l (F2 - F4), l (F1 - F3), k (F1 - F2 + F3 - F4))`, `k = c_Q / c_T`).
pub fn thrust_torque(p: &ParamsA, f: &[f64; 4]) -> Vector3<f64> {
    let k = p.c_q / p.c_t;
    Vector3::new(
        p.l * (f[1] - f[3]),
        p.l * (f[0] - f[2]),
        k * (f[0] - f[1] + f[2] - f[3]),
    )
}

/// The net body torque [N m] of SPEC eq. 7 at constant rates `w` [rad/s]:
/// `tau(f) - w x I w - D_omega w`, zero at an equilibrium of the rates.
pub fn rate_residual(p: &ParamsA, f: &[f64; 4], w: &Vector3<f64>) -> Vector3<f64> {
    let iw = Vector3::new(p.ixx * w[0], p.iyy * w[1], p.izz * w[2]);
    let d = Vector3::from(p.d_omega);
    thrust_torque(p, f) - w.cross(&iw) - d.component_mul(w)
}

/// Yaw drag `D_omega[2]` [N m s/rad] of vehicle `p` at hover, from its own rotor parameters
/// (docs/fault_tolerant.md, "Yaw drag"): the rotors' in-plane drag acting at the hubs, which
/// move at `l r` when the body yaws at `r` (the linear rotor drag that gives the presets' `D_v`,
/// `D_v = K sum(w_h)`, so `D_v l^2` over the four hubs), plus the change of each rotor's
/// aerodynamic torque with its speed through the air, `w_i +- r`: `2 c_Q sum(w_h)`.
pub fn yaw_drag(p: &ParamsA) -> f64 {
    let d_xy = 0.5 * (p.d_v[0] + p.d_v[1]);
    d_xy * p.l * p.l + 2.0 * p.c_q * 4.0 * p.hover_speed()
}

/// A relaxed-hover equilibrium of one vehicle with one rotor lost.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Equilibrium {
    /// The failed rotor, 0-based (rotor 1 of the scenario files is 0).
    pub failed: usize,
    /// Thrust of the opposite rotor over that of each neighbour (dimensionless).
    pub rho: f64,
    /// Rotor thrusts [N] (0 for the failed rotor).
    pub thrust: [f64; 4],
    /// Motor speeds [rad/s] giving those thrusts, `sqrt(F / c_T)`.
    pub speed: [f64; 4],
    /// Primary axis `n`, the world's up direction in the FRD body frame (unit).
    pub n: Vector3<f64>,
    /// Spin rate `w_bar` [rad/s] about `n` (signed: `W = w_bar n`).
    pub spin: f64,
    /// Body rates `W = w_bar n` [rad/s].
    pub rates: Vector3<f64>,
    /// Tilt of `n` from body `-z` [rad]: the angle between the thrust and the vertical.
    pub tilt: f64,
}

impl Equilibrium {
    /// The largest rotor thrust [N].
    pub fn max_thrust(&self) -> f64 {
        self.thrust.iter().cloned().fold(0.0, f64::max)
    }

    /// Sum of the thrusts [N].
    pub fn total_thrust(&self) -> f64 {
        self.thrust.iter().sum()
    }
}

/// Opposite rotor and the two neighbours of rotor `j` (0-based).
pub fn rotors_around(j: usize) -> (usize, usize, usize) {
    ((j + 2) % 4, (j + 1) % 4, (j + 3) % 4)
}

/// The thrusts of the unknowns `x = (f, w_bar, n_x, n_y)` at ratio `rho`: both neighbours `f`,
/// the opposite rotor `rho f`, the failed one 0.
fn thrusts(j: usize, rho: f64, f: f64) -> [f64; 4] {
    let (o, a, b) = rotors_around(j);
    let mut t = [0.0; 4];
    t[a] = f;
    t[b] = f;
    t[o] = rho * f;
    t
}

/// `n` from its body x and y components (the z component negative: `n` points up, body z
/// down); `None` off the unit disc.
fn axis(nx: f64, ny: f64) -> Option<Vector3<f64>> {
    let s = nx * nx + ny * ny;
    if s >= 1.0 {
        return None;
    }
    Some(Vector3::new(nx, ny, -(1.0 - s).sqrt()))
}

/// The equations of the relaxed hover, scaled to be dimensionless: torque balance over
/// `l m g` (3) and the weight carried along `n` over `m g` (1).
fn residual(p: &ParamsA, j: usize, rho: f64, x: &Vector4<f64>) -> Option<Vector4<f64>> {
    let n = axis(x[2], x[3])?;
    let f = thrusts(j, rho, x[0]);
    let w = n * x[1];
    let t = rate_residual(p, &f, &w) / (p.l * p.m * p.g);
    let sum: f64 = f.iter().sum();
    Some(Vector4::new(
        t[0],
        t[1],
        t[2],
        (sum * -n[2] - p.m * p.g) / (p.m * p.g),
    ))
}

/// Newton's method with a central-difference Jacobian and backtracking from `x0`; the
/// solution when the scaled residual falls below 1e-13 (a few hundred ulps of its terms).
fn newton(p: &ParamsA, j: usize, rho: f64, x0: Vector4<f64>) -> Option<Vector4<f64>> {
    let mut x = x0;
    let mut r = residual(p, j, rho, &x)?;
    for _ in 0..60 {
        if r.norm() < 1e-13 {
            return Some(x);
        }
        let mut jac = Matrix4::zeros();
        for c in 0..4 {
            // Steps of ~cbrt(eps) of each unknown's scale: central differences are then
            // accurate to ~eps^(2/3), enough for quadratic convergence to the tolerance.
            let scale = [x[0].abs().max(1e-3), x[1].abs().max(1.0), 1.0, 1.0][c];
            let hstep = 6e-6 * scale;
            let mut xp = x;
            let mut xm = x;
            xp[c] += hstep;
            xm[c] -= hstep;
            let (rp, rm) = (residual(p, j, rho, &xp)?, residual(p, j, rho, &xm)?);
            jac.set_column(c, &((rp - rm) / (2.0 * hstep)));
        }
        let dx = jac.lu().solve(&(-r))?;
        let mut t = 1.0;
        loop {
            let xn = x + dx * t;
            if let Some(rn) = residual(p, j, rho, &xn)
                && rn.norm() < r.norm()
            {
                x = xn;
                r = rn;
                break;
            }
            t *= 0.5;
            if t < 1e-6 {
                return None;
            }
        }
    }
    (r.norm() < 1e-13).then_some(x)
}

fn equilibrium_from(p: &ParamsA, j: usize, rho: f64, x: &Vector4<f64>) -> Equilibrium {
    let n = axis(x[2], x[3]).expect("solved on the unit disc");
    let thrust = thrusts(j, rho, x[0]);
    Equilibrium {
        failed: j,
        rho,
        thrust,
        speed: thrust.map(|f| (f / p.c_t).sqrt()),
        n,
        spin: x[1],
        rates: n * x[1],
        tilt: (-n[2]).acos(),
    }
}

/// The relaxed hover of vehicle `p` without rotor `j` (0-based) on the three others: the two
/// neighbours of the failed rotor at equal thrust, the opposite one at `rho` times theirs,
/// with `rho` chosen to minimise the largest rotor thrust (the most control margin left under
/// the motor limit `f_max` [N]). Errors name the field that makes it impossible: no yaw drag
/// (`D_omega[2] = 0`: the spin grows without bound), or no equilibrium within `f_max`.
///
/// The solution is continued from `rho = 0` (the two neighbours alone: `n` along body `-z`,
/// spin set by the yaw drag) in steps of [`RHO_STEP`], Newton's method at each, and the best
/// step refined by golden-section search.
pub fn relaxed_hover(p: &ParamsA, j: usize, f_max: f64) -> Result<Equilibrium> {
    if j > 3 {
        return Err(Error::invalid("rotor", j + 1, "must be 1..4"));
    }
    if p.d_omega[2].is_nan() || p.d_omega[2] <= 0.0 {
        return Err(Error::invalid(
            "vehicle.D_omega[2]",
            p.d_omega[2],
            "must be > 0 for the relaxed hover of the fault_tolerant controller: without yaw drag the spin grows without bound",
        ));
    }
    // rho = 0: both neighbours carry the weight, their yaw torque 2 k f s balances the drag.
    let k = p.c_q / p.c_t;
    let (_, a, _) = rotors_around(j);
    let f0 = p.m * p.g / 2.0;
    // tau_z = 2 k f s_a = D_z w_z, w_z = w_bar n_z = -w_bar.
    let w0 = -2.0 * k * f0 * SPIN[a] / p.d_omega[2];
    let mut x = newton(p, j, 0.0, Vector4::new(f0, w0, 0.0, 0.0))
        .ok_or_else(|| Error::invalid("vehicle", "parameters", "no relaxed hover on two rotors"))?;
    let cost = |e: &Equilibrium| e.max_thrust();
    let mut best = (0.0, x, cost(&equilibrium_from(p, j, 0.0, &x)));
    let mut rho = 0.0;
    while rho + RHO_STEP < 2.0 {
        let next = rho + RHO_STEP;
        match newton(p, j, next, x) {
            Some(xn) => {
                let e = equilibrium_from(p, j, next, &xn);
                if e.tilt > MAX_SOLVER_TILT {
                    break;
                }
                if cost(&e) < best.2 {
                    best = (next, xn, cost(&e));
                }
                x = xn;
                rho = next;
            }
            None => break,
        }
    }
    // Golden section on [rho* - step, rho* + step] (the cost is smooth there).
    let (mut lo, mut hi) = ((best.0 - RHO_STEP).max(0.0), best.0 + RHO_STEP);
    let seed = best.1;
    let eval = |r: f64| -> Option<(Vector4<f64>, f64)> {
        let xs = newton(p, j, r, seed)?;
        Some((xs, cost(&equilibrium_from(p, j, r, &xs))))
    };
    let g = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..40 {
        let (r1, r2) = (hi - g * (hi - lo), lo + g * (hi - lo));
        match (eval(r1), eval(r2)) {
            (Some((_, c1)), Some((_, c2))) => {
                if c1 < c2 {
                    hi = r2;
                } else {
                    lo = r1;
                }
            }
            _ => break,
        }
    }
    let r = 0.5 * (lo + hi);
    if let Some((xs, c)) = eval(r)
        && c <= best.2
    {
        best = (r, xs, c);
    }
    let e = equilibrium_from(p, j, best.0, &best.1);
    if e.max_thrust() > f_max {
        return Err(Error::invalid(
            "actuators.max",
            format!("{:.4} N per rotor", f_max),
            format!(
                "the relaxed hover on three rotors needs {:.4} N on its most loaded rotor (rho = {:.3}, tilt {:.3} rad, spin {:.2} rad/s)",
                e.max_thrust(),
                e.rho,
                e.tilt,
                e.spin
            ),
        ));
    }
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equilibrium_balances_torque_and_weight() {
        let mut p = ParamsA::f450();
        p.d_omega[2] = 0.0132;
        for j in 0..4 {
            let e = relaxed_hover(&p, j, 10.0).unwrap();
            let r = rate_residual(&p, &e.thrust, &e.rates);
            assert!(r.norm() < 1e-12 * p.l * p.m * p.g, "{r:?}");
            let up = e.total_thrust() * -e.n[2];
            assert!((up - p.m * p.g).abs() < 1e-12 * p.m * p.g);
            assert_eq!(e.thrust[j], 0.0);
        }
    }

    #[test]
    fn no_yaw_drag_is_an_error_naming_the_field() {
        let p = ParamsA::f450();
        let e = relaxed_hover(&p, 0, 10.0).unwrap_err().to_string();
        assert!(e.contains("D_omega[2]"), "{e}");
    }
}

/// Design constants of the relaxed-hover controller (`controller.relaxed`), defaults in
/// `docs/fault_tolerant.md`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RelaxedGains {
    /// Natural frequency of the position loop [rad/s].
    pub position_frequency: f64,
    /// Damping ratio of the position loop.
    pub position_damping: f64,
    /// Altitude integral gain [1/s^3] (takes out the mass error).
    pub altitude_integral: f64,
    /// Clamp of the altitude integral [m s].
    pub integral_limit: f64,
    /// Largest tilt of the commanded primary axis from the vertical [rad].
    pub max_tilt: f64,
    /// Primary-axis error of the LQR's state weight (Bryson's rule), and the clamp of that
    /// error in the law (dimensionless, a unit-vector component).
    pub axis_error: f64,
    /// Body-rate error of the LQR's state weight (Bryson's rule) [rad/s].
    pub rate_error: f64,
}

impl Default for RelaxedGains {
    fn default() -> Self {
        RelaxedGains {
            position_frequency: 1.5,
            position_damping: 0.8,
            altitude_integral: 0.8,
            integral_limit: 3.0,
            max_tilt: 0.2,
            axis_error: 0.1,
            rate_error: 2.0,
        }
    }
}

/// The fault-tolerant controller's keys of `[controller]`.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultTolerantConfig {
    /// Gains of the nominal cascaded PID (flown until detection).
    #[serde(default)]
    pub gains: Gains,
    /// Delay from the rotor failure to its detection [s], drawn per drone (default 0).
    #[serde(default)]
    pub detection_delay: Dist,
    /// The relaxed-hover controller's design constants.
    #[serde(default)]
    pub relaxed: RelaxedGains,
}

/// Rows of `vec4<f32>` per failed rotor in [`FaultTolerantUniforms::rotors`]: the LQR gain
/// (2 rows), rates and axis, torque and thrust scale, allocation (4 rows).
pub const ROTOR_ROWS: usize = 8;

/// Values per failed rotor in the twin's table: [`ROTOR_ROWS`] rows of four, the uniform
/// block's layout flattened.
pub const ROTOR_VALUES: usize = ROTOR_ROWS * 4;

/// Index of each constant in a rotor's flattened table.
mod ix {
    /// LQR gain, row `r` column `c` at `K + 4 r + c`.
    pub(super) const K: usize = 0;
    /// `n_bar_x / n_bar_z`: body x rate per yaw rate of a rotation about `n_bar`.
    pub(super) const SPIN_X: usize = 8;
    /// `n_bar_y / n_bar_z`.
    pub(super) const SPIN_Y: usize = 9;
    pub(super) const NBAR_X: usize = 10;
    pub(super) const NBAR_Y: usize = 11;
    pub(super) const TAU_X: usize = 12;
    pub(super) const TAU_Y: usize = 13;
    pub(super) const INV_NZ: usize = 14;
    /// Allocation, rotor `i` column `c` at `ALLOC + 4 i + c`.
    pub(super) const ALLOC: usize = 16;
}

/// What the controller keeps per possible failed rotor, from the nominal vehicle.
#[derive(Clone, Debug, PartialEq)]
pub struct RotorPlan {
    /// The relaxed hover it regulates to.
    pub eq: Equilibrium,
    /// LQR gain from `(dp, dq, dn_x, dn_y)` to `(dtau_x, dtau_y)` [N m per rad/s, N m].
    pub k: [[f64; 4]; 2],
    /// Body torque of the equilibrium thrusts, x and y [N m].
    pub tau: [f64; 2],
    /// Rotor thrusts [N] from `(collective thrust, tau_x, tau_y)`: one row per rotor, the
    /// failed rotor's row zero.
    pub alloc: [[f64; 3]; 4],
    /// The flattened table of the twin and the kernel (see [`ix`]), in f64.
    pub table: [f64; ROTOR_VALUES],
}

/// The fault-tolerant controller compiled.
#[derive(Clone, Debug, PartialEq)]
pub struct FaultTolerantPlan {
    /// The nominal PID.
    pub pid: PidPlan,
    /// Detection delay [s].
    pub delay: Dist,
    /// Physics steps per control period.
    pub per: u32,
    /// Per failed rotor (0-based); boxed, so that the plan's enum stays small.
    pub rotors: Box<[RotorPlan; 4]>,
    /// Outer-loop constants `[kp, kd, ki, integral_limit, a_max, az_max, axis clamp, m, g,
    /// 1 / c_T, f_max, 0]`, the layout of [`FaultTolerantUniforms::outer`].
    pub outer: [f64; 12],
}

crate::law_uniforms! {
    /// The kernel's copy of the plan (`ctrl.law` in shaders/law_fault_tolerant.wgsl).
    FaultTolerantUniforms {
        /// [`ROTOR_ROWS`] rows per failed rotor ([`RotorPlan::table`] in f32).
        rotors: [[f32; 4]; 32],
        /// [`FaultTolerantPlan::outer`] in f32.
        outer: [[f32; 4]; 3],
        /// Physics steps per control period, then padding.
        per: [u32; 4],
    }
}

const _: () = assert!(4 * ROTOR_ROWS == 32, "four rotors of ROTOR_ROWS rows");

/// The twin's constants.
pub struct FaultTolerantTwin<R> {
    pid: ControlParams<R>,
    rotors: [[f32; ROTOR_VALUES]; 4],
    outer: [f32; 12],
    per: u32,
}

/// The fault-tolerant law.
pub struct FaultTolerant;

/// `exp(M)` of a 6x6 matrix: scaling and squaring with an 18-term Taylor series, accurate to
/// rounding for `|M| / 2^s <= 1/2`.
fn expm6(m: &SMatrix<f64, 6, 6>) -> SMatrix<f64, 6, 6> {
    let norm = m.abs().row_sum().max();
    let s = if norm > 0.5 {
        (norm / 0.5).log2().ceil() as i32
    } else {
        0
    };
    let a = m / 2f64.powi(s);
    let mut term = SMatrix::<f64, 6, 6>::identity();
    let mut e = term;
    for k in 1..=18 {
        term = term * a / k as f64;
        e += term;
    }
    for _ in 0..s {
        e = e * e;
    }
    e
}

/// The reduced attitude dynamics about `e` (SPEC eq. 7 and `n' = n x w` for the world-fixed
/// `n` seen in the body), with the yaw rate held at the equilibrium's: the derivative of
/// `z = (p, q, n_x, n_y)` under torque deviations `u` [N m].
fn reduced(p: &ParamsA, e: &Equilibrium, z: &[f64; 4], u: &[f64; 2]) -> [f64; 4] {
    let w = Vector3::new(e.rates[0] + z[0], e.rates[1] + z[1], e.rates[2]);
    let (nx, ny) = (e.n[0] + z[2], e.n[1] + z[3]);
    let n = Vector3::new(nx, ny, -(1.0 - nx * nx - ny * ny).sqrt());
    let t = rate_residual(p, &e.thrust, &w) + Vector3::new(u[0], u[1], 0.0);
    let n_dot = n.cross(&w);
    [t[0] / p.ixx, t[1] / p.iyy, n_dot[0], n_dot[1]]
}

/// LQR gain of the reduced dynamics linearised about `e`, discretised with a zero-order hold
/// over the control period `h` [s]: Bryson weights (rates `rate_error`, axis `axis_error`,
/// torques the authority `l (f_max - max thrust)` left above the equilibrium).
pub fn lqr(p: &ParamsA, e: &Equilibrium, h: f64, g: &RelaxedGains, f_max: f64) -> [[f64; 4]; 2] {
    let mut a = SMatrix::<f64, 4, 4>::zeros();
    let mut b = SMatrix::<f64, 4, 2>::zeros();
    let d = 1e-6;
    for c in 0..4 {
        let (mut zp, mut zm) = ([0.0; 4], [0.0; 4]);
        zp[c] = d;
        zm[c] = -d;
        let (fp, fm) = (reduced(p, e, &zp, &[0.0; 2]), reduced(p, e, &zm, &[0.0; 2]));
        for r in 0..4 {
            a[(r, c)] = (fp[r] - fm[r]) / (2.0 * d);
        }
    }
    b[(0, 0)] = 1.0 / p.ixx;
    b[(1, 1)] = 1.0 / p.iyy;
    let mut m = SMatrix::<f64, 6, 6>::zeros();
    m.fixed_view_mut::<4, 4>(0, 0).copy_from(&(a * h));
    m.fixed_view_mut::<4, 2>(0, 4).copy_from(&(b * h));
    let em = expm6(&m);
    let ad: SMatrix<f64, 4, 4> = em.fixed_view::<4, 4>(0, 0).into();
    let bd: SMatrix<f64, 4, 2> = em.fixed_view::<4, 2>(0, 4).into();
    let tau_s = p.l * (f_max - e.max_thrust()).max(1e-3 * f_max);
    let q = SMatrix::<f64, 4, 4>::from_diagonal(&Vector4::new(
        1.0 / (g.rate_error * g.rate_error),
        1.0 / (g.rate_error * g.rate_error),
        1.0 / (g.axis_error * g.axis_error),
        1.0 / (g.axis_error * g.axis_error),
    ));
    let r = SMatrix::<f64, 2, 2>::identity() / (tau_s * tau_s);
    let mut pm = q;
    let mut k = SMatrix::<f64, 2, 4>::zeros();
    for _ in 0..200_000 {
        let s = r + bd.transpose() * pm * bd;
        let Some(si) = s.try_inverse() else { break };
        k = si * bd.transpose() * pm * ad;
        let pn = q + ad.transpose() * pm * (ad - bd * k);
        let done = (pn - pm).norm() <= 1e-13 * pn.norm();
        pm = pn;
        if done {
            break;
        }
    }
    [
        [k[(0, 0)], k[(0, 1)], k[(0, 2)], k[(0, 3)]],
        [k[(1, 0)], k[(1, 1)], k[(1, 2)], k[(1, 3)]],
    ]
}

/// Rotor thrusts from (collective thrust, tau_x, tau_y) on the rotors other than `j`: the
/// inverse of rows `[1, l (F2 - F4), l (F1 - F3)]` restricted to them (invertible for every
/// `j`: determinant `-2 l^2`).
pub fn allocation(p: &ParamsA, j: usize) -> [[f64; 3]; 4] {
    let col = |i: usize| -> Vector3<f64> {
        let tx = [0.0, p.l, 0.0, -p.l][i];
        let ty = [p.l, 0.0, -p.l, 0.0][i];
        Vector3::new(1.0, tx, ty)
    };
    let rest: Vec<usize> = (0..4).filter(|&i| i != j).collect();
    let m = nalgebra::Matrix3::from_columns(&[col(rest[0]), col(rest[1]), col(rest[2])]);
    let inv = m.try_inverse().expect("determinant -2 l^2");
    let mut out = [[0.0; 3]; 4];
    for (k, &i) in rest.iter().enumerate() {
        out[i] = [inv[(k, 0)], inv[(k, 1)], inv[(k, 2)]];
    }
    out
}

fn rotor_plan(p: &ParamsA, j: usize, h: f64, g: &RelaxedGains, f_max: f64) -> Result<RotorPlan> {
    let eq = relaxed_hover(p, j, f_max)?;
    let k = lqr(p, &eq, h, g, f_max);
    let t = thrust_torque(p, &eq.thrust);
    let alloc = allocation(p, j);
    let mut table = [0.0; ROTOR_VALUES];
    for r in 0..2 {
        for c in 0..4 {
            table[ix::K + 4 * r + c] = k[r][c];
        }
    }
    table[ix::SPIN_X] = eq.n[0] / eq.n[2];
    table[ix::SPIN_Y] = eq.n[1] / eq.n[2];
    table[ix::NBAR_X] = eq.n[0];
    table[ix::NBAR_Y] = eq.n[1];
    table[ix::TAU_X] = t[0];
    table[ix::TAU_Y] = t[1];
    table[ix::INV_NZ] = 1.0 / -eq.n[2];
    for (i, row) in alloc.iter().enumerate() {
        for c in 0..3 {
            table[ix::ALLOC + 4 * i + c] = row[c];
        }
    }
    Ok(RotorPlan {
        eq,
        k,
        tau: [t[0], t[1]],
        alloc,
        table,
    })
}

/// Whether this tick is the law's first after detection (`detect <= step < detect + per`):
/// the relaxed-hover integral starts from zero there.
fn first_tick(step: u32, detect: u32, per: u32) -> bool {
    step - detect < per
}

/// `v` scaled down to norm `lim` when longer (2-vectors).
fn clamp2(x: f64, y: f64, lim: f64) -> (f64, f64) {
    let n2 = x * x + y * y;
    if n2 > lim * lim {
        let s = lim / n2.sqrt();
        (x * s, y * s)
    } else {
        (x, y)
    }
}

/// Twin of [`clamp2`].
#[inline(always)]
fn clamp2_twin<R: Lane>(x: R, y: R, lim: R) -> (R, R) {
    let n2 = x * x + y * y;
    let big = n2.ge(lim * lim);
    let s = R::select(
        big,
        lim / R::select(big, n2, R::splat(1.0)).sqrt(),
        R::splat(1.0),
    );
    (x * s, y * s)
}

impl FaultTolerantPlan {
    /// The relaxed-hover commands (motor speeds [rad/s], clamped) of one tick after
    /// detection; `st[0]` is the altitude integral [m s].
    fn relaxed<P: RefPlant>(&self, t: &Tick, st: &mut [f64], plant: &P) -> Vector4<f64> {
        let cv = plant.view();
        let o = &self.outer;
        let tb = &self.rotors[t.failed_rotor as usize].table;
        let iz0 = if first_tick(t.step, t.detect_step, self.per) {
            0.0
        } else {
            st[0]
        };
        let ex = cv.p[0] - t.p_ref[0];
        let ey = cv.p[1] - t.p_ref[1];
        let ez = cv.p[2] - t.p_ref[2];
        let iz = (iz0 + ez * t.h).clamp(-o[3], o[3]);
        let ax = -o[0] * ex - o[1] * cv.v[0];
        let ay = -o[0] * ey - o[1] * cv.v[1];
        let az = (-o[0] * ez - o[1] * cv.v[2] - o[2] * iz).min(o[5]);
        let (ax, ay) = clamp2(ax, ay, o[4]);
        let fz = az - o[8];
        let fn_ = (ax * ax + ay * ay + fz * fz).sqrt();
        let inv = 1.0 / fn_;
        let (ux, uy, uz) = (ax * inv, ay * inv, fz * inv);
        // The commanded up direction in the body: R^T u (columns of R are the body axes).
        let r = &cv.r;
        let nbx = r[(0, 0)] * ux + r[(1, 0)] * uy + r[(2, 0)] * uz;
        let nby = r[(0, 1)] * ux + r[(1, 1)] * uy + r[(2, 1)] * uz;
        let (dnx, dny) = clamp2(nbx - tb[ix::NBAR_X], nby - tb[ix::NBAR_Y], o[6]);
        // Rates against a rotation about n_bar at the current yaw rate (W_bar at the spin of
        // the equilibrium): while the spin builds up, the x, y rates of W_bar are not asked.
        let dwx = cv.w[0] - cv.w[2] * tb[ix::SPIN_X];
        let dwy = cv.w[1] - cv.w[2] * tb[ix::SPIN_Y];
        let k = ix::K;
        let tx =
            tb[ix::TAU_X] - (tb[k] * dwx + tb[k + 1] * dwy + tb[k + 2] * dnx + tb[k + 3] * dny);
        let ty =
            tb[ix::TAU_Y] - (tb[k + 4] * dwx + tb[k + 5] * dwy + tb[k + 6] * dnx + tb[k + 7] * dny);
        let thrust = o[7] * fn_ * tb[ix::INV_NZ];
        let mut w = Vector4::zeros();
        for i in 0..4 {
            let a = ix::ALLOC + 4 * i;
            let f = (tb[a] * thrust + tb[a + 1] * tx + tb[a + 2] * ty).clamp(0.0, o[10]);
            w[i] = (f * o[9]).sqrt();
        }
        st[0] = iz;
        plant.clamp(w)
    }
}

impl<R: Lane> FaultTolerantTwin<R> {
    /// Twin of [`FaultTolerantPlan::relaxed`]; `tb` the lanes' rotor tables, `first` the
    /// lanes at their first tick after detection.
    #[inline(always)]
    fn relaxed<P: TwinPlant<R>>(
        &self,
        tb: &[R; ROTOR_VALUES],
        first: R::Mask,
        t: &TwinTick<'_, R>,
        st: &mut [R],
        plant: &P,
    ) -> [R; 4] {
        let cv = plant.view();
        let o = self.outer.map(R::splat);
        let zero = R::splat(0.0);
        let iz0 = R::select(first, zero, st[0]);
        let ex = cv.p[0] - t.p_ref[0];
        let ey = cv.p[1] - t.p_ref[1];
        let ez = cv.p[2] - t.p_ref[2];
        let iz = min_t(max_t(iz0 + ez * t.h, -o[3]), o[3]);
        let ax = -o[0] * ex - o[1] * cv.v[0];
        let ay = -o[0] * ey - o[1] * cv.v[1];
        let az = min_t(-o[0] * ez - o[1] * cv.v[2] - o[2] * iz, o[5]);
        let (ax, ay) = clamp2_twin(ax, ay, o[4]);
        let fz = az - o[8];
        let fn_ = (ax * ax + ay * ay + fz * fz).sqrt();
        let inv = R::splat(1.0) / fn_;
        let (ux, uy, uz) = (ax * inv, ay * inv, fz * inv);
        let r = &cv.r;
        let nbx = r[0][0] * ux + r[0][1] * uy + r[0][2] * uz;
        let nby = r[1][0] * ux + r[1][1] * uy + r[1][2] * uz;
        let (dnx, dny) = clamp2_twin(nbx - tb[ix::NBAR_X], nby - tb[ix::NBAR_Y], o[6]);
        // Rates against a rotation about n_bar at the current yaw rate (W_bar at the spin of
        // the equilibrium): while the spin builds up, the x, y rates of W_bar are not asked.
        let dwx = cv.w[0] - cv.w[2] * tb[ix::SPIN_X];
        let dwy = cv.w[1] - cv.w[2] * tb[ix::SPIN_Y];
        let k = ix::K;
        let tx =
            tb[ix::TAU_X] - (tb[k] * dwx + tb[k + 1] * dwy + tb[k + 2] * dnx + tb[k + 3] * dny);
        let ty =
            tb[ix::TAU_Y] - (tb[k + 4] * dwx + tb[k + 5] * dwy + tb[k + 6] * dnx + tb[k + 7] * dny);
        let thrust = o[7] * fn_ * tb[ix::INV_NZ];
        let w: [R; 4] = core::array::from_fn(|i| {
            let a = ix::ALLOC + 4 * i;
            let f = min_t(
                max_t(tb[a] * thrust + tb[a + 1] * tx + tb[a + 2] * ty, zero),
                o[10],
            );
            (f * o[9]).sqrt()
        });
        st[0] = iz;
        plant.clamp(w)
    }
}

/// `min` of the twins (control::twin's).
#[inline(always)]
fn min_t<R: Lane>(a: R, b: R) -> R {
    R::select(a.ge(b), b, a)
}

/// `max` of the twins.
#[inline(always)]
fn max_t<R: Lane>(a: R, b: R) -> R {
    R::select(a.ge(b), a, b)
}

/// A per-lane mask from a per-lane predicate.
#[inline(always)]
fn lane_mask<R: Lane>(n: usize, f: impl Fn(usize) -> bool) -> R::Mask {
    let mut b = [0f32; 16];
    for (l, v) in b.iter_mut().enumerate().take(n) {
        *v = if f(l) { 1.0 } else { 0.0 };
    }
    R::load(&b[..n]).ge(R::splat(0.5))
}

impl Law for FaultTolerant {
    const NAME: &'static str = "fault_tolerant";
    const TASK: bool = true;
    const STATE: usize = super::LOOPS_STATE;
    const WGSL: &'static str = include_str!("../../shaders/law_fault_tolerant.wgsl");
    type Config = FaultTolerantConfig;
    type Plan = FaultTolerantPlan;
    type Twin<R: Lane> = FaultTolerantTwin<R>;
    type Uniforms = FaultTolerantUniforms;

    fn validate(c: &FaultTolerantConfig, s: &Scenario) -> Result<()> {
        Pid::validate(
            &PidConfig {
                gains: c.gains.clone(),
            },
            s,
        )?;
        if s.sim.model == ModelKind::B {
            return Err(bad(
                "sim.model",
                "b",
                "the fault_tolerant controller commands motor speeds in the \"+\" layout: use model a or q",
            ));
        }
        c.detection_delay
            .validate("controller.detection_delay", false)?;
        let (lo, _) = c.detection_delay.range(0.0);
        if lo.is_nan() || lo < 0.0 {
            return Err(bad(
                "controller.detection_delay",
                lo,
                "delays are >= 0 s (the smallest value it can draw is negative)",
            ));
        }
        let g = &c.relaxed;
        for (name, v) in [
            ("position_frequency", g.position_frequency),
            ("position_damping", g.position_damping),
            ("integral_limit", g.integral_limit),
            ("max_tilt", g.max_tilt),
            ("axis_error", g.axis_error),
            ("rate_error", g.rate_error),
        ] {
            positive(&format!("controller.relaxed.{name}"), v)?;
        }
        crate::scenario::nonneg("controller.relaxed.altitude_integral", g.altitude_integral)?;
        if g.max_tilt >= std::f64::consts::FRAC_PI_2 {
            return Err(bad(
                "controller.relaxed.max_tilt",
                g.max_tilt,
                "must be < pi/2 rad",
            ));
        }
        Ok(())
    }

    fn compile(c: &FaultTolerantConfig, ctx: &LawContext) -> Result<FaultTolerantPlan> {
        let v = &ctx.nominal;
        let p = &v.params;
        let (per, h) = (ctx.per, ctx.h);
        let f_max = p.c_t * v.w_max * v.w_max;
        let g = &c.relaxed;
        let rotors = [0, 1, 2, 3].map(|j| rotor_plan(p, j, h, g, f_max));
        let rotors = match rotors {
            [Ok(a), Ok(b), Ok(c2), Ok(d)] => [a, b, c2, d],
            [a, b, c2, d] => {
                return Err([a, b, c2, d]
                    .into_iter()
                    .find_map(|r| r.err())
                    .expect("one failed"));
            }
        };
        let wn = g.position_frequency;
        let outer = [
            wn * wn,
            2.0 * g.position_damping * wn,
            g.altitude_integral,
            g.integral_limit,
            p.g * g.max_tilt.tan(),
            0.5 * p.g,
            g.axis_error,
            p.m,
            p.g,
            1.0 / p.c_t,
            f_max,
            0.0,
        ];
        Ok(FaultTolerantPlan {
            pid: PidPlan {
                vehicle: *v,
                gains: c.gains.clone(),
            },
            delay: c.detection_delay,
            per,
            rotors: Box::new(rotors),
            outer,
        })
    }

    fn loop_gains(p: &FaultTolerantPlan) -> Option<&Gains> {
        Some(&p.pid.gains)
    }

    fn detection_delay(p: &FaultTolerantPlan) -> Option<Dist> {
        Some(p.delay)
    }

    fn uniforms(p: &FaultTolerantPlan) -> FaultTolerantUniforms {
        let mut u: FaultTolerantUniforms = bytemuck::Zeroable::zeroed();
        for (j, r) in p.rotors.iter().enumerate() {
            for (k, &v) in r.table.iter().enumerate() {
                u.rotors[j * ROTOR_ROWS + k / 4][k % 4] = v as f32;
            }
        }
        for (k, &v) in p.outer.iter().enumerate() {
            u.outer[k / 4][k % 4] = v as f32;
        }
        u.per[0] = p.per;
        u
    }

    fn twin_params<R: Lane>(p: &FaultTolerantPlan) -> FaultTolerantTwin<R> {
        FaultTolerantTwin {
            pid: ControlParams::new(&p.pid.vehicle, &p.pid.gains),
            rotors: core::array::from_fn(|j| p.rotors[j].table.map(|v| v as f32)),
            outer: p.outer.map(|v| v as f32),
            per: p.per,
        }
    }

    fn reference<P: RefPlant>(
        p: &FaultTolerantPlan,
        t: &Tick,
        st: &mut [f64],
        plant: &P,
    ) -> Vector4<f64> {
        if t.detect_step == NEVER || t.step < t.detect_step {
            return Pid::reference(&p.pid, t, st, plant);
        }
        p.relaxed(t, st, plant)
    }

    #[inline(always)]
    fn twin<R: Lane, P: TwinPlant<R>>(
        c: &FaultTolerantTwin<R>,
        t: &TwinTick<'_, R>,
        st: &mut [R],
        plant: &P,
    ) -> [R; 4] {
        let n = t.steps.len();
        let detected = |l: usize| t.detect_steps[l] != NEVER && t.steps[l] >= t.detect_steps[l];
        if !(0..n).any(detected) {
            return Pid::twin(&c.pid, t, st, plant);
        }
        // Each lane's rotor table: one splat when the lanes share the failed rotor.
        let r0 = t.failed_rotors[0];
        let tb: [R; ROTOR_VALUES] = if t.failed_rotors[..n].iter().all(|&r| r == r0) {
            c.rotors[r0 as usize].map(R::splat)
        } else {
            core::array::from_fn(|k| {
                let mut b = [0f32; 16];
                for (l, v) in b.iter_mut().enumerate().take(n) {
                    *v = c.rotors[t.failed_rotors[l] as usize][k];
                }
                R::load(&b[..n])
            })
        };
        let first = lane_mask::<R>(n, |l| {
            detected(l) && first_tick(t.steps[l], t.detect_steps[l], c.per)
        });
        if (0..n).all(detected) {
            return c.relaxed(&tb, first, t, st, plant);
        }
        let mut st_pid = [R::splat(0.0); super::LOOPS_STATE];
        st_pid.copy_from_slice(&st[..super::LOOPS_STATE]);
        let w_pid = Pid::twin(&c.pid, t, &mut st_pid, plant);
        let w_ftc = c.relaxed(&tb, first, t, st, plant);
        let m = lane_mask::<R>(n, detected);
        for (k, v) in st_pid.iter().enumerate() {
            st[k] = R::select(m, st[k], *v);
        }
        core::array::from_fn(|i| R::select(m, w_ftc[i], w_pid[i]))
    }
}
