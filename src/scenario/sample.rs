//! Deterministic per-drone sampling: the vehicle, the rotors' manufacturing spread and the
//! initial state of drone `i`, from the counter-based RNG keyed by (seed, drone index,
//! stream, counter).

use super::dist::Dist;
use super::schema::Scenario;
use super::validate::params_in_f32;
use crate::error::Result;
use crate::params::ParamsA;
use crate::rng;

/// Streams of the counter-based RNG, one per kind of draw.
mod stream {
    pub(super) const VEHICLE: u32 = 100;
    pub(super) const ROTOR_SPREAD: u32 = 101;
    pub(super) const INITIAL: u32 = 102;
}

impl Scenario {
    /// The nominal vehicle the controller assumes: every parameter at the centre of its
    /// distribution (fixed value, midpoint, mean, median, or the preset value for `relative`).
    pub fn nominal(&self) -> Result<ParamsA> {
        self.sample_vehicle_with(|_, d, nominal| d.center(nominal))
    }

    /// Builds one vehicle, each parameter from `pick(name, dist, nominal)`.
    fn sample_vehicle_with(&self, mut pick: impl FnMut(u32, &Dist, f64) -> f64) -> Result<ParamsA> {
        let v = &self.vehicle;
        let nominal = self.preset_params();
        let nom = |f: fn(&ParamsA) -> f64| nominal.as_ref().map_or(f64::NAN, f);
        let mut draw = |k: u32, d: &Option<Dist>, n: f64| match d {
            Some(d) => pick(k, d, n),
            None => n,
        };
        let mut p = ParamsA {
            m: draw(0, &v.m, nom(|p| p.m)),
            g: v.g.unwrap_or_else(|| nom(|p| p.g)),
            ixx: draw(1, &v.ixx, nom(|p| p.ixx)),
            iyy: draw(2, &v.iyy, nom(|p| p.iyy)),
            izz: draw(3, &v.izz, nom(|p| p.izz)),
            l: draw(4, &v.l, nom(|p| p.l)),
            c_t: draw(5, &v.c_t, nom(|p| p.c_t)),
            c_q: draw(6, &v.c_q, nom(|p| p.c_q)),
            d_v: nominal.map_or([0.0; 3], |p| p.d_v),
            d_omega: nominal.map_or([0.0; 3], |p| p.d_omega),
        };
        if p.g.is_nan() {
            p.g = crate::params::G;
        }
        for k in 0..3 {
            if let Some(a) = &v.d_v {
                p.d_v[k] = pick(7 + k as u32, &a[k], p.d_v[k]);
            }
            if let Some(a) = &v.d_omega {
                p.d_omega[k] = pick(10 + k as u32, &a[k], p.d_omega[k]);
            }
        }
        Ok(p)
    }

    /// Vehicle of drone `i` (model A/Q parameters; [`ParamsA::to_b`] for model B).
    pub fn sample_vehicle(&self, seed: u64, i: u64) -> Result<ParamsA> {
        let p = self.sample_vehicle_with(|k, d, nominal| {
            d.sample(nominal, rng::uniform(seed, i, stream::VEHICLE, k))
        })?;
        p.validate(&format!("vehicle of drone {i}"))?;
        // The library's own check of what the f32 engines receive (as `Batch::set_params`
        // does): every parameter of the model rounded to f32, then validated, so that a draw
        // that vanishes or overflows in f32 is refused rather than run.
        params_in_f32(
            self.sim.model,
            &p,
            &format!("vehicle of drone {i} (in f32)"),
        )?;
        Ok(p)
    }

    /// Per-rotor effectiveness factors `(c_T, c_Q)` of drone `i` from the manufacturing spread.
    pub fn sample_rotor_factors(&self, seed: u64, i: u64) -> [[f64; 2]; 4] {
        let v = &self.vehicle;
        core::array::from_fn(|r| {
            let u = |k: u32| rng::uniform(seed, i, stream::ROTOR_SPREAD, 2 * r as u32 + k);
            [
                1.0 - v.rotor_c_t_spread + 2.0 * v.rotor_c_t_spread * u(0),
                1.0 - v.rotor_c_q_spread + 2.0 * v.rotor_c_q_spread * u(1),
            ]
        })
    }

    /// Initial state of drone `i` in model A layout `[x, y, z, vx, vy, vz, phi, theta, psi, p,
    /// q, r]` (convert with [`crate::model::q::from_model_a`] for Q).
    pub fn sample_initial(&self, seed: u64, i: u64) -> [f64; 12] {
        let ini = &self.initial;
        let blocks = [&ini.position, &ini.velocity, &ini.attitude, &ini.rates];
        let mut x = [0.0; 12];
        for (b, arr) in blocks.iter().enumerate() {
            for (k, d) in arr.iter().enumerate() {
                let c = 3 * b + k;
                x[c] = d.sample(0.0, rng::uniform(seed, i, stream::INITIAL, c as u32));
            }
        }
        x
    }
}
