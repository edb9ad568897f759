//! Fixed-step integrators, input held over the step (oracle README "Time stepping"):
//!
//! * `euler`: `x+ = x + dt f(x)`
//! * `semi_implicit_euler` (symplectic): velocities first, `v+ = v + dt f_v(x)`, then the
//!   configuration with the new velocities, `c+ = c + dt f_c(c, v+)`
//! * `rk4`: `x+ = x + dt/6 (k1 + 2 k2 + 2 k3 + k4)`
//!
//! The environment (rotor factors, wind, external force and torque) is held over the step too
//! and handed to every derivative evaluation as an argument.
//!
//! Each exists for the f64 reference (nalgebra vectors) and for the f32 twin (lanes), with the
//! same names and order of operations; `shaders/integrate.wgsl` transcribes the twin.

use crate::lane::Lane;
use crate::model::{Env, Reference, Twin, TwinEnv};
use nalgebra::{SVector, Vector4};
use serde::{Deserialize, Serialize};

/// Which fixed-step scheme advances the state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Integrator {
    /// Explicit (forward) Euler, first order.
    Euler,
    /// Semi-implicit (symplectic) Euler, first order.
    SemiImplicitEuler,
    /// Classical fourth-order Runge-Kutta.
    Rk4,
}

impl Integrator {
    /// Name as used on the command line and in the oracle files.
    pub const fn name(self) -> &'static str {
        match self {
            Integrator::Euler => "euler",
            Integrator::SemiImplicitEuler => "semi_implicit_euler",
            Integrator::Rk4 => "rk4",
        }
    }

    /// Numeric code used by the GPU uniforms.
    pub const fn code(self) -> u32 {
        match self {
            Integrator::Euler => 0,
            Integrator::SemiImplicitEuler => 1,
            Integrator::Rk4 => 2,
        }
    }
}

impl std::str::FromStr for Integrator {
    type Err = crate::Error;
    fn from_str(s: &str) -> crate::Result<Self> {
        match s.to_ascii_lowercase().replace('-', "_").as_str() {
            "euler" => Ok(Integrator::Euler),
            "semi_implicit_euler" | "symplectic_euler" | "semi_implicit" => {
                Ok(Integrator::SemiImplicitEuler)
            }
            "rk4" => Ok(Integrator::Rk4),
            _ => Err(crate::Error::invalid(
                "integrator",
                s,
                "expected euler, semi_implicit_euler or rk4",
            )),
        }
    }
}

impl std::fmt::Display for Integrator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// f32 twin integrators, generic over the model, the environment and the lane width.
pub mod twin {
    use super::*;

    /// `x + h k`, component by component.
    #[inline(always)]
    pub fn axpy<R: Lane, const N: usize>(x: &[R; N], h: R, k: &[R; N]) -> [R; N] {
        core::array::from_fn(|i| x[i] + h * k[i])
    }

    /// One explicit Euler step.
    #[inline(always)]
    pub fn euler_step<R: Lane, const N: usize, M: Twin<N>, E: TwinEnv<R>>(
        x: &[R; N],
        u: &[R; 4],
        p: &M::Params<R>,
        e: &E,
        dt: R,
    ) -> [R; N] {
        let k1 = M::derivative(x, u, p, e);
        let mut out = axpy(x, dt, &k1);
        M::post_step(&mut out);
        out
    }

    /// One semi-implicit (symplectic) Euler step.
    #[inline(always)]
    pub fn semi_implicit_euler_step<R: Lane, const N: usize, M: Twin<N>, E: TwinEnv<R>>(
        x: &[R; N],
        u: &[R; 4],
        p: &M::Params<R>,
        e: &E,
        dt: R,
    ) -> [R; N] {
        let k1 = M::derivative(x, u, p, e);
        let xv: [R; N] = core::array::from_fn(|i| {
            if M::CONFIG[i] {
                x[i]
            } else {
                x[i] + dt * k1[i]
            }
        });
        let k2 = M::derivative(&xv, u, p, e);
        let mut out: [R; N] = core::array::from_fn(|i| {
            if M::CONFIG[i] {
                x[i] + dt * k2[i]
            } else {
                xv[i]
            }
        });
        M::post_step(&mut out);
        out
    }

    /// One classical RK4 step.
    #[inline(always)]
    pub fn rk4_step<R: Lane, const N: usize, M: Twin<N>, E: TwinEnv<R>>(
        x: &[R; N],
        u: &[R; 4],
        p: &M::Params<R>,
        e: &E,
        dt: R,
    ) -> [R; N] {
        let h2 = dt * R::splat(0.5);
        let h6 = dt / R::splat(6.0);
        let two = R::splat(2.0);
        let k1 = M::derivative(x, u, p, e);
        let k2 = M::derivative(&axpy(x, h2, &k1), u, p, e);
        let k3 = M::derivative(&axpy(x, h2, &k2), u, p, e);
        let k4 = M::derivative(&axpy(x, dt, &k3), u, p, e);
        let mut out: [R; N] =
            core::array::from_fn(|i| x[i] + h6 * (k1[i] + two * k2[i] + two * k3[i] + k4[i]));
        M::post_step(&mut out);
        out
    }

    /// A scheme as a type, so the engine picks it once outside its inner loop.
    pub trait Scheme {
        /// One step of `dt` [s] with input `u` and environment `e` held.
        fn step<R: Lane, const N: usize, M: Twin<N>, E: TwinEnv<R>>(
            x: &[R; N],
            u: &[R; 4],
            p: &M::Params<R>,
            e: &E,
            dt: R,
        ) -> [R; N];
    }

    /// [`euler_step`] as a [`Scheme`].
    pub struct Euler;
    /// [`semi_implicit_euler_step`] as a [`Scheme`].
    pub struct SemiImplicitEuler;
    /// [`rk4_step`] as a [`Scheme`].
    pub struct Rk4;

    impl Scheme for Euler {
        #[inline(always)]
        fn step<R: Lane, const N: usize, M: Twin<N>, E: TwinEnv<R>>(
            x: &[R; N],
            u: &[R; 4],
            p: &M::Params<R>,
            e: &E,
            dt: R,
        ) -> [R; N] {
            euler_step::<R, N, M, E>(x, u, p, e, dt)
        }
    }
    impl Scheme for SemiImplicitEuler {
        #[inline(always)]
        fn step<R: Lane, const N: usize, M: Twin<N>, E: TwinEnv<R>>(
            x: &[R; N],
            u: &[R; 4],
            p: &M::Params<R>,
            e: &E,
            dt: R,
        ) -> [R; N] {
            semi_implicit_euler_step::<R, N, M, E>(x, u, p, e, dt)
        }
    }
    impl Scheme for Rk4 {
        #[inline(always)]
        fn step<R: Lane, const N: usize, M: Twin<N>, E: TwinEnv<R>>(
            x: &[R; N],
            u: &[R; 4],
            p: &M::Params<R>,
            e: &E,
            dt: R,
        ) -> [R; N] {
            rk4_step::<R, N, M, E>(x, u, p, e, dt)
        }
    }
}

/// f64 reference integrators.
pub mod reference {
    use super::*;

    /// One explicit Euler step.
    pub fn euler_step<const N: usize, M: Reference<N>>(
        x: &SVector<f64, N>,
        u: &Vector4<f64>,
        p: &M::Params,
        env: &Env,
        dt: f64,
    ) -> SVector<f64, N> {
        let k1 = M::derivative(x, u, p, env);
        let mut out = x + k1 * dt;
        M::post_step(&mut out);
        out
    }

    /// One semi-implicit (symplectic) Euler step.
    pub fn semi_implicit_euler_step<const N: usize, M: Reference<N>>(
        x: &SVector<f64, N>,
        u: &Vector4<f64>,
        p: &M::Params,
        env: &Env,
        dt: f64,
    ) -> SVector<f64, N> {
        let k1 = M::derivative(x, u, p, env);
        let xv = SVector::<f64, N>::from_fn(|i, _| {
            if M::CONFIG[i] {
                x[i]
            } else {
                x[i] + dt * k1[i]
            }
        });
        let k2 = M::derivative(&xv, u, p, env);
        let mut out = SVector::<f64, N>::from_fn(|i, _| {
            if M::CONFIG[i] {
                x[i] + dt * k2[i]
            } else {
                xv[i]
            }
        });
        M::post_step(&mut out);
        out
    }

    /// One classical RK4 step.
    pub fn rk4_step<const N: usize, M: Reference<N>>(
        x: &SVector<f64, N>,
        u: &Vector4<f64>,
        p: &M::Params,
        env: &Env,
        dt: f64,
    ) -> SVector<f64, N> {
        let h2 = dt * 0.5;
        let h6 = dt / 6.0;
        let k1 = M::derivative(x, u, p, env);
        let k2 = M::derivative(&(x + k1 * h2), u, p, env);
        let k3 = M::derivative(&(x + k2 * h2), u, p, env);
        let k4 = M::derivative(&(x + k3 * dt), u, p, env);
        let mut out = x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * h6;
        M::post_step(&mut out);
        out
    }

    /// One step of `integrator` with input `u` and environment `env` held.
    pub fn step<const N: usize, M: Reference<N>>(
        integrator: Integrator,
        x: &SVector<f64, N>,
        u: &Vector4<f64>,
        p: &M::Params,
        env: &Env,
        dt: f64,
    ) -> SVector<f64, N> {
        match integrator {
            Integrator::Euler => euler_step::<N, M>(x, u, p, env, dt),
            Integrator::SemiImplicitEuler => semi_implicit_euler_step::<N, M>(x, u, p, env, dt),
            Integrator::Rk4 => rk4_step::<N, M>(x, u, p, env, dt),
        }
    }
}
