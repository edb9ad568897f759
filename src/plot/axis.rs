//! Axes of the figures: linear and log tick values that are the decimals they look like, and
//! the text of ticks and labels.

use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;

/// A 1-2-5 step giving about `n` ticks over `span`, as `(m, e)` for `m 10^e`.
fn nice_step(span: f64, n: f64) -> (i64, i32) {
    let raw = span / n;
    let e = raw.log10().floor() as i32;
    let m = match raw / 10f64.powi(e) {
        r if r < 1.5 => 1,
        r if r < 3.5 => 2,
        r if r < 7.5 => 5,
        _ => 10,
    };
    (m, e)
}

/// Multiples of the step `(m, e)` within `[lo, hi]`, each rebuilt by [`pow10`] so that tick
/// values are the decimals they look like.
fn multiples(lo: f64, hi: f64, (m, e): (i64, i32)) -> Vec<f64> {
    let step = pow10(m, e);
    let (first, last) = ((lo / step).ceil(), (hi / step).floor());
    // A degenerate or non-finite axis gets no ticks rather than a runaway loop.
    if !(step > 0.0 && first.is_finite() && last.is_finite() && last - first < 1000.0) {
        return Vec::new();
    }
    (first as i64..=last as i64)
        .map(|k| pow10(k * m, e))
        .collect()
}

/// A linear axis labelled at ticks of our choosing. plotters' own f64 ticks carry no step, so
/// their labels could only be formatted with too many decimals or too few; its
/// `WithKeyPoints` over f64 has no label formatter, so `configure_mesh` refuses it.
pub(super) struct Axis {
    inner: RangedCoordf64,
    bold: Vec<f64>,
    light: Vec<f64>,
}

impl Ranged for Axis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(v, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.inner.range()
    }
}

/// A linear axis over `[lo, hi]` labelled at a 1-2-5 step (about eight labels) with a light
/// mesh at about forty, and the decimals its labels need.
pub(super) fn linear_axis(lo: f64, hi: f64) -> (Axis, usize) {
    let bold = nice_step(hi - lo, 8.0);
    let light = nice_step(hi - lo, 40.0);
    let axis = Axis {
        inner: (lo..hi).into(),
        bold: multiples(lo, hi, bold),
        light: multiples(lo, hi, light),
    };
    (axis, (-bold.1).max(0) as usize)
}

/// `m 10^e` rounded to the nearest double, so that 3e-1 prints as 0.3.
fn pow10(m: i64, e: i32) -> f64 {
    format!("{m}e{e}").parse().unwrap_or(f64::NAN)
}

/// Labelled and light tick values of a log axis over `[lo, hi]`: powers of ten over many
/// decades, 1-2-5 over a few, every digit over one or two, and evenly spaced ticks under a
/// decade. plotters' own log ticks are powers of ten only, which leaves a histogram narrower
/// than a decade with one label or none.
pub(super) fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let decades = (hi / lo).log10();
    let within = |m: &[i64]| -> Vec<f64> {
        let (e0, e1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
        (e0..=e1)
            .flat_map(|e| m.iter().map(move |&m| pow10(m, e)))
            .filter(|v| (lo..=hi).contains(v))
            .collect()
    };
    let digits: Vec<i64> = (1..10).collect();
    if decades > 4.0 {
        return (within(&[1]), within(&[1]));
    }
    if decades > 1.5 {
        return (within(&[1, 2, 5]), within(&digits));
    }
    if decades > 1.0 {
        return (within(&digits), within(&digits));
    }
    let ticks = multiples(lo, hi, nice_step(hi - lo, 8.0));
    (ticks.clone(), ticks)
}

/// A tick value as its shortest exact text, with an exponent only outside 1e-3..1e5.
pub(super) fn round_label(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// `v` to four significant digits, without an exponent in the usual range.
pub(super) fn significant(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let mag = v.abs().log10().floor();
    if !(-3.0..6.0).contains(&mag) {
        return format!("{v:.3e}");
    }
    let d = (3.0 - mag).max(0.0) as usize;
    format!("{v:.d$}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_values_are_the_decimals_they_look_like() {
        assert_eq!(multiples(-0.21, 0.21, (1, -1)), [-0.2, -0.1, 0.0, 0.1, 0.2]);
        let (bold, _) = log_ticks(0.62, 1.35);
        assert_eq!(bold, [0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3]);
        let (bold, light) = log_ticks(0.01, 30.0);
        assert_eq!(
            bold,
            [0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0]
        );
        assert!(light.contains(&0.03) && light.contains(&30.0), "{light:?}");
    }
}
