//! Lane arithmetic shared by the f32 CPU twin: one code path for a single drone (`f32`) and for
//! 8 or 16 drones at once (`wide::f32x8`, `wide::f32x16`), written so that every line has a WGSL counterpart.
//!
//! The trigonometry lives here too. WGSL only guarantees `sin`/`cos` to 2^-11 absolute, far
//! coarser than the f32 error budget of the spec (SPEC sec. 7.3), so quadbatch never calls the
//! driver's: [`sin_cos`] is a Cody-Waite range reduction plus minimax polynomials that compile to
//! the same additions and multiplications in Rust and in `shaders/common.wgsl`.

use core::ops::{Add, Div, Mul, Neg, Sub};

/// A number of drones processed in lock step: `f32` (one) or `wide::f32x8` (eight).
pub trait Lane:
    Copy
    + Send
    + Sync
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// Lane mask (the result of a comparison).
    type Mask: Copy;
    /// Drones per lane value.
    const WIDTH: usize;
    /// The same value in every lane.
    fn splat(v: f32) -> Self;
    /// Round to the nearest integer, ties to even (WGSL `round`).
    fn round_ties_even(self) -> Self;
    /// Largest integer not above the value (WGSL `floor`).
    fn floor(self) -> Self;
    /// Absolute value.
    fn abs(self) -> Self;
    /// Square root (WGSL `sqrt`, correctly rounded on every target we run).
    fn sqrt(self) -> Self;
    /// `self == other`, lane by lane.
    fn eq(self, other: Self) -> Self::Mask;
    /// `self >= other`, lane by lane.
    fn ge(self, other: Self) -> Self::Mask;
    /// Lanes whose value is neither NaN nor infinite.
    fn finite(self) -> Self::Mask;
    /// `if m { a } else { b }`, lane by lane (WGSL `select(b, a, m)`).
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
    /// Mask conjunction.
    fn and(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    /// Mask disjunction.
    fn or(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    /// Mask negation.
    fn not(a: Self::Mask) -> Self::Mask;
    /// True when any lane is set.
    fn any(m: Self::Mask) -> bool;
    /// True when every lane is set.
    #[inline(always)]
    fn all(m: Self::Mask) -> bool {
        !Self::any(Self::not(m))
    }
    /// Load `WIDTH` consecutive values.
    fn load(s: &[f32]) -> Self;
    /// Store `WIDTH` consecutive values.
    fn store(self, s: &mut [f32]);
    /// Lane `i` of a mask.
    fn mask_lane(m: Self::Mask, i: usize) -> bool;
    /// `(sin x, cos x)` from the polynomials `(s, c)` of the reduced argument and the quadrant
    /// count `j` (an integer value): quadrant `q = j mod 4` taken from the low bits of `j` as an
    /// integer, signs applied by flipping the sign bit. Mirrors the integer tail of `sin_cos` in
    /// `shaders/common.wgsl`; exact, so no rounding depends on how it is written.
    fn quadrant(j: Self, s: Self, c: Self) -> (Self, Self);
}

impl Lane for f32 {
    type Mask = bool;
    const WIDTH: usize = 1;
    #[inline(always)]
    fn splat(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn round_ties_even(self) -> Self {
        f32::round_ties_even(self)
    }
    #[inline(always)]
    fn floor(self) -> Self {
        f32::floor(self)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f32::abs(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    #[inline(always)]
    fn eq(self, other: Self) -> bool {
        self == other
    }
    #[inline(always)]
    fn ge(self, other: Self) -> bool {
        self >= other
    }
    #[inline(always)]
    fn finite(self) -> bool {
        self.is_finite()
    }
    #[inline(always)]
    fn select(m: bool, a: Self, b: Self) -> Self {
        if m { a } else { b }
    }
    #[inline(always)]
    fn and(a: bool, b: bool) -> bool {
        a & b
    }
    #[inline(always)]
    fn or(a: bool, b: bool) -> bool {
        a | b
    }
    #[inline(always)]
    fn not(a: bool) -> bool {
        !a
    }
    #[inline(always)]
    fn any(m: bool) -> bool {
        m
    }
    #[inline(always)]
    fn load(s: &[f32]) -> Self {
        s[0]
    }
    #[inline(always)]
    fn store(self, s: &mut [f32]) {
        s[0] = self;
    }
    #[inline(always)]
    fn mask_lane(m: bool, _i: usize) -> bool {
        m
    }
    #[inline(always)]
    fn quadrant(j: Self, s: Self, c: Self) -> (Self, Self) {
        // WGSL's i32(f32) clamps to [-2^31, I32_MAX_F32]; two's complement keeps j mod 4 in
        // the low bits.
        let q = j.min(I32_MAX_F32) as i32 as u32;
        let odd = (q & 1) != 0;
        let sin_abs = if odd { c } else { s };
        let cos_abs = if odd { s } else { c };
        let sin_sign = (q & 2) << 30;
        let cos_sign = (q.wrapping_add(1) & 2) << 30;
        (
            f32::from_bits(sin_abs.to_bits() ^ sin_sign),
            f32::from_bits(cos_abs.to_bits() ^ cos_sign),
        )
    }
}

/// The largest f32 below 2^31: where WGSL's `i32(f32)` clamps, and the quadrant logic of
/// [`sin_cos`] with it, so that twin and kernel agree for any argument.
const I32_MAX_F32: f32 = 2_147_483_520.0;

/// The `wide` vector types share one implementation.
macro_rules! impl_wide_lane {
    ($t:ty, $i:ty, $n:literal) => {
        impl Lane for $t {
            type Mask = $t;
            const WIDTH: usize = $n;
            #[inline(always)]
            fn splat(v: f32) -> Self {
                <$t>::splat(v)
            }
            #[inline(always)]
            fn round_ties_even(self) -> Self {
                <$t>::round_ties_even(self)
            }
            #[inline(always)]
            fn floor(self) -> Self {
                <$t>::floor(self)
            }
            #[inline(always)]
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn eq(self, other: Self) -> Self {
                self.simd_eq(other)
            }
            #[inline(always)]
            fn ge(self, other: Self) -> Self {
                self.simd_ge(other)
            }
            #[inline(always)]
            fn finite(self) -> Self {
                self.is_finite()
            }
            #[inline(always)]
            fn select(m: Self, a: Self, b: Self) -> Self {
                m.select(a, b)
            }
            #[inline(always)]
            fn and(a: Self, b: Self) -> Self {
                a & b
            }
            #[inline(always)]
            fn or(a: Self, b: Self) -> Self {
                a | b
            }
            #[inline(always)]
            fn not(a: Self) -> Self {
                !a
            }
            #[inline(always)]
            fn any(m: Self) -> bool {
                m.any()
            }
            #[inline(always)]
            fn load(s: &[f32]) -> Self {
                let a: [f32; $n] = s[..$n].try_into().expect("lane load needs WIDTH values");
                <$t>::new(a)
            }
            #[inline(always)]
            fn store(self, s: &mut [f32]) {
                s[..$n].copy_from_slice(&self.to_array());
            }
            #[inline(always)]
            fn mask_lane(m: Self, i: usize) -> bool {
                m.to_array()[i].to_bits() != 0
            }
            #[inline(always)]
            fn quadrant(j: Self, s: Self, c: Self) -> (Self, Self) {
                // j holds integers, so rounding converts them exactly; clamped first like
                // WGSL's i32(f32) (below -2^31 and for NaN, cvtps2dq's 0x80000000 is WGSL's
                // lower clamp; its quadrant, like the upper clamp's, is 0).
                let q = j.min(Self::splat(I32_MAX_F32)).round_int();
                let one = <$i>::splat(1);
                let two = <$i>::splat(2);
                let odd: Self = bytemuck::cast((q & one).simd_eq(one));
                let sin_abs = odd.select(c, s);
                let cos_abs = odd.select(s, c);
                let sin_sign = (q & two) << 30;
                let cos_sign = ((q + one) & two) << 30;
                (
                    bytemuck::cast(bytemuck::cast::<Self, $i>(sin_abs) ^ sin_sign),
                    bytemuck::cast(bytemuck::cast::<Self, $i>(cos_abs) ^ cos_sign),
                )
            }
        }
    };
}

impl_wide_lane!(wide::f32x8, wide::i32x8, 8);
impl_wide_lane!(wide::f32x16, wide::i32x16, 16);

// Cody-Waite split of pi/2 (cephes' sinf constants, doubled): the first two parts have few
// mantissa bits, so `j * PIO2_1` and `j * PIO2_2` are exact for |j| < 2^13 and the reduction
// keeps ~1 ulp accuracy for |x| up to about 8e3 rad.
pub(crate) const FRAC_2_PI: f32 = core::f32::consts::FRAC_2_PI;
pub(crate) const PIO2_1: f32 = 1.570_312_5;
pub(crate) const PIO2_2: f32 = 4.837_513e-4;
pub(crate) const PIO2_3: f32 = 7.549_79e-8;
// Minimax polynomials on [-pi/4, pi/4] (cephes sinf/cosf).
pub(crate) const SIN_C1: f32 = -1.666_665_5e-1;
pub(crate) const SIN_C2: f32 = 8.332_161e-3;
pub(crate) const SIN_C3: f32 = -1.951_529_6e-4;
pub(crate) const COS_C1: f32 = 4.166_664_6e-2;
pub(crate) const COS_C2: f32 = -1.388_731_6e-3;
pub(crate) const COS_C3: f32 = 2.443_315_7e-5;

/// The minimax polynomials of [`sin_cos`] on the reduced argument `r` in [-pi/4, pi/4].
#[inline(always)]
fn sin_cos_poly<R: Lane>(r: R) -> (R, R) {
    let z = r * r;
    let s = r + r * z * (R::splat(SIN_C1) + z * (R::splat(SIN_C2) + z * R::splat(SIN_C3)));
    let c = R::splat(1.0) - R::splat(0.5) * z
        + z * z * (R::splat(COS_C1) + z * (R::splat(COS_C2) + z * R::splat(COS_C3)));
    (s, c)
}

/// `(sin x, cos x)` in f32, x in rad: within 2 ulp of max(|value|, 1/2) for |x| up to 8e3 rad
/// (about 1 ulp where the value is large; ~1e-7 absolute near its zeros).
///
/// Mirrors `sin_cos` in `shaders/common.wgsl` operation for operation.
#[inline(always)]
pub fn sin_cos<R: Lane>(x: R) -> (R, R) {
    let j = (x * R::splat(FRAC_2_PI)).round_ties_even();
    // |x| <= pi/4 in every lane (roll and pitch nearly always): j = 0, so the reduction gives
    // r = x exactly and the quadrant is 0; skipping both gives the same bits, ~40 % fewer
    // operations. The kernels take the general path: same result.
    if R::all(j.eq(R::splat(0.0))) {
        return sin_cos_poly(x);
    }
    let r = ((x - j * R::splat(PIO2_1)) - j * R::splat(PIO2_2)) - j * R::splat(PIO2_3);
    let (s, c) = sin_cos_poly(r);
    // Quadrant j mod 4: (sin, cos) = (s, c), (c, -s), (-s, -c), (-c, s).
    R::quadrant(j, s, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Spacing of f32 values at magnitude `v` (2^-23 relative, subnormals aside).
    fn ulp(v: f64) -> f64 {
        let e = v.abs().max(f64::from(f32::MIN_POSITIVE)).log2().floor();
        (e - 23.0).exp2()
    }

    #[test]
    fn sin_cos_is_within_two_ulp_in_every_quadrant_and_lanes_agree() {
        // SPEC sec. 7.3 assumes sin/cos to ~1 ulp, and shows the derivative budget holding even
        // at 2^-21 absolute (8 ulp of 1/2). Bound: 2 ulp of max(|value|, 1/2), i.e. relative
        // where the value is large, absolute (2^-23) near the zeros, where the rounding of the
        // reduced argument is what remains. Sweep |x| <= 8e3 rad (the reduction's documented
        // range) densely, plus the neighbours of every quadrant boundary k pi/4 in
        // [-64 pi, 64 pi], where the reduced argument and the quadrant count change.
        let mut xs: Vec<f32> = (-400_000..=400_000).map(|k| k as f32 * 0.02).collect();
        for k in -256..=256 {
            let b = (k as f64 * core::f64::consts::FRAC_PI_4) as f32;
            let mut x = b;
            for _ in 0..8 {
                xs.push(x);
                xs.push(-x);
                x = f32::from_bits(x.to_bits() + 1);
            }
        }
        let mut worst = 0.0f64;
        for chunk in xs.chunks_exact(16) {
            let (s16, c16) = sin_cos(wide::f32x16::new(chunk.try_into().unwrap()));
            let (s16, c16) = (s16.to_array(), c16.to_array());
            for (i, &x) in chunk.iter().enumerate() {
                let (s, c) = sin_cos(x);
                assert_eq!(s.to_bits(), s16[i].to_bits(), "sin lanes {x}");
                assert_eq!(c.to_bits(), c16[i].to_bits(), "cos lanes {x}");
                let (se, ce) = f64::from(x).sin_cos();
                for (got, want) in [(s, se), (c, ce)] {
                    let e = (f64::from(got) - want).abs() / ulp(want.abs().max(0.5));
                    worst = worst.max(e);
                    assert!(e <= 2.0, "x = {x}: {got} vs {want}: {e} ulp");
                }
            }
        }
        eprintln!("worst sin_cos error {worst:.3} ulp");
    }

    #[test]
    fn small_angle_path_gives_the_general_paths_bits() {
        // Lane 1 holds a large angle, so the group takes the general path; lane 0 alone (a
        // scalar) takes the small-angle path. Both must agree bit for bit.
        let n = 20_000;
        for k in 0..=n {
            let x = -core::f32::consts::FRAC_PI_4 * 1.01
                + 2.02 * core::f32::consts::FRAC_PI_4 * k as f32 / n as f32;
            let (s1, c1) = sin_cos(x);
            let mut a = [3.0f32; 8];
            a[0] = x;
            let (s8, c8) = sin_cos(wide::f32x8::new(a));
            assert_eq!(s1.to_bits(), s8.to_array()[0].to_bits(), "sin {x}");
            assert_eq!(c1.to_bits(), c8.to_array()[0].to_bits(), "cos {x}");
        }
    }
}
