//! Gusts ([`GustPlan`]) and random impulses ([`ImpulsePlan`]) compiled, with the impulses'
//! draws on the host (f64) and their f32 twins.

use crate::rng;

/// Gusts compiled: the first-order Gauss-Markov process `g+ = a g + b n` per control period
/// with `g0 = sigma n` (`n` standard normal per component), where `sigma` is the drone's drawn
/// intensity ([`DroneSetup::gust_intensity`]) and `b = sigma sqrt(1 - a^2)` keeps the variance
/// at `sigma^2` at every tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GustPlan {
    /// Decay per control period `a = exp(-h / time_constant)` [1].
    pub a: f64,
    /// `sqrt(1 - a^2)` [1].
    pub root: f64,
}

impl GustPlan {
    /// `(b, sigma)` [m/s] of a drone with gust intensity `intensity` [m/s]: the noise gain per
    /// control period and the initial standard deviation.
    pub fn gains(&self, intensity: f64) -> (f64, f64) {
        (intensity * self.root, intensity)
    }
}

/// Intervals of the impulse magnitude tables (piecewise-linear inverse CDFs).
pub const IMPULSE_TABLE: usize = 64;

/// Random force/torque impulses compiled for the engines. At each control tick a drone without
/// an impulse in effect starts one with probability `rate h` (draw `16 tick` of its impulse
/// stream below `threshold`); it lasts `steps` physics steps with a force of magnitude drawn
/// from `force_q` (draw `16 tick + 1`) along a random direction (normals `8 tick + 2..5`),
/// inertial frame, and a torque from `torque_q` (draw `16 tick + 2`, normals `8 tick + 5..8`),
/// body frame.
#[derive(Clone, Debug, PartialEq)]
pub struct ImpulsePlan {
    /// Start when the 32-bit draw is below this.
    pub threshold: u32,
    /// Duration in physics steps.
    pub steps: u32,
    /// Force magnitude [N] at the quantiles `k / IMPULSE_TABLE`.
    pub force_q: [f64; IMPULSE_TABLE + 1],
    /// Torque magnitude [N m] at the same quantiles.
    pub torque_q: [f64; IMPULSE_TABLE + 1],
}

/// The uniform in [0, 1) of a draw (24 bits), as the tables use it.
fn unit24(d: u32) -> f64 {
    (d >> 8) as f64 * (1.0 / (1u32 << 24) as f64)
}

/// Magnitude for draw `d` from a quantile table, interpolated linearly.
pub fn table_lookup(q: &[f64; IMPULSE_TABLE + 1], d: u32) -> f64 {
    let x = unit24(d) * IMPULSE_TABLE as f64;
    let k = (x as usize).min(IMPULSE_TABLE - 1);
    let frac = x - k as f64;
    q[k] + (q[k + 1] - q[k]) * frac
}

/// f32 twin of [`table_lookup`].
pub fn table_lookup_f32(q: &[f32; IMPULSE_TABLE + 1], d: u32) -> f32 {
    let x = (d >> 8) as f32 * (1.0 / (1u32 << 24) as f32) * IMPULSE_TABLE as f32;
    let k = (x as usize).min(IMPULSE_TABLE - 1);
    let frac = x - k as f32;
    q[k] + (q[k + 1] - q[k]) * frac
}

/// Unit vector from normals `c, c + 1, c + 2` of `key` (zero in the measure-zero case of three
/// zero draws).
pub fn random_direction(key: u32, c: u32) -> [f64; 3] {
    let n: [f64; 3] = core::array::from_fn(|k| rng::normal_keyed(key, c.wrapping_add(k as u32)));
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    let inv = if len > 0.0 { 1.0 / len } else { 0.0 };
    n.map(|v| v * inv)
}

/// f32 twin of [`random_direction`].
pub fn random_direction_f32(key: u32, c: u32) -> [f32; 3] {
    let n: [f32; 3] =
        core::array::from_fn(|k| rng::normal_keyed_f32(key, c.wrapping_add(k as u32)));
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    let inv = if len > 0.0 { 1.0 / len } else { 0.0 };
    n.map(|v| v * inv)
}

/// An impulse that starts at tick `tick`: force [N] (inertial) and torque [N m] (body).
pub fn impulse_draw(ip: &ImpulsePlan, key: u32, tick: u32) -> ([f64; 3], [f64; 3]) {
    let t16 = tick.wrapping_mul(16);
    let t8 = tick.wrapping_mul(8);
    let fm = table_lookup(&ip.force_q, rng::draw_keyed(key, t16.wrapping_add(1)));
    let tm = table_lookup(&ip.torque_q, rng::draw_keyed(key, t16.wrapping_add(2)));
    let fd = random_direction(key, t8.wrapping_add(2));
    let td = random_direction(key, t8.wrapping_add(5));
    (fd.map(|v| v * fm), td.map(|v| v * tm))
}

/// f32 twin of [`impulse_draw`].
pub fn impulse_draw_f32(
    fq: &[f32; IMPULSE_TABLE + 1],
    tq: &[f32; IMPULSE_TABLE + 1],
    key: u32,
    tick: u32,
) -> ([f32; 3], [f32; 3]) {
    let t16 = tick.wrapping_mul(16);
    let t8 = tick.wrapping_mul(8);
    let fm = table_lookup_f32(fq, rng::draw_keyed(key, t16.wrapping_add(1)));
    let tm = table_lookup_f32(tq, rng::draw_keyed(key, t16.wrapping_add(2)));
    let fd = random_direction_f32(key, t8.wrapping_add(2));
    let td = random_direction_f32(key, t8.wrapping_add(5));
    (fd.map(|v| v * fm), td.map(|v| v * tm))
}

/// Whether an impulse starts at tick `tick` (when none is in effect).
pub fn impulse_starts(ip: &ImpulsePlan, key: u32, tick: u32) -> bool {
    rng::draw_keyed(key, tick.wrapping_mul(16)) < ip.threshold
}
