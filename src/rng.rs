//! Counter-based integer RNG: a draw is a pure function of (seed, drone index, stream, counter),
//! built from the PCG output hash on `u32` with wrapping arithmetic only, so a WGSL twin gives
//! the same bits and a drone's draws never depend on N, chunking, backend or shard.

/// PCG-RXS-M-XS 32-bit output hash (O'Neill); a bijection on `u32`.
#[inline]
pub fn pcg_hash(x: u32) -> u32 {
    let state = x.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// 32 random bits for `(seed, drone, stream, counter)`.
#[inline]
pub fn draw_u32(seed: u64, drone: u64, stream: u32, counter: u32) -> u32 {
    let mut h = pcg_hash(counter);
    h = pcg_hash(h ^ stream);
    h = pcg_hash(h ^ drone as u32);
    h = pcg_hash(h ^ (drone >> 32) as u32);
    h = pcg_hash(h ^ seed as u32);
    pcg_hash(h ^ (seed >> 32) as u32)
}

/// Uniform in [0, 1) with 24 random bits (exactly representable in f32).
#[inline]
pub fn uniform(seed: u64, drone: u64, stream: u32, counter: u32) -> f64 {
    (draw_u32(seed, drone, stream, counter) >> 8) as f64 / (1u32 << 24) as f64
}

/// Uniform in [lo, hi).
#[inline]
pub fn uniform_in(seed: u64, drone: u64, stream: u32, counter: u32, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * uniform(seed, drone, stream, counter)
}

/// Key of one (seed, drone, stream): the hash chain of [`draw_u32`] without the counter. The
/// kernels compute it once per drone on the host and draw per step with [`draw_keyed`].
#[inline]
pub fn stream_key(seed: u64, drone: u64, stream: u32) -> u32 {
    let mut h = pcg_hash(stream);
    h = pcg_hash(h ^ drone as u32);
    h = pcg_hash(h ^ (drone >> 32) as u32);
    h = pcg_hash(h ^ seed as u32);
    pcg_hash(h ^ (seed >> 32) as u32)
}

/// 32 random bits for counter `counter` of a [`stream_key`]: two hashes, integer only.
#[inline]
pub fn draw_keyed(key: u32, counter: u32) -> u32 {
    pcg_hash(key ^ pcg_hash(counter))
}

/// The integer sum of four 16-bit uniforms from two draws, in [0, 4 (2^16 - 1)]: exact in f32.
#[inline]
pub fn irwin_hall_sum(d0: u32, d1: u32) -> u32 {
    (d0 & 0xffff) + (d0 >> 16) + (d1 & 0xffff) + (d1 >> 16)
}

/// `sqrt(3)`, the scale that gives the Irwin-Hall sum of four uniforms unit variance.
pub const SQRT_3: f64 = 1.732_050_807_568_877_2;

/// Approximately standard normal draw (Irwin-Hall, n = 4: mean 0, variance 1 up to the 2^-16
/// grid, bounded by +-2 sqrt 3) from counters `2 c` and `2 c + 1` of `key`. Integer up to one
/// subtraction and one multiplication, so CPU and GPU give the same bits.
#[inline]
pub fn normal_keyed(key: u32, c: u32) -> f64 {
    let c2 = c.wrapping_mul(2);
    let s = irwin_hall_sum(draw_keyed(key, c2), draw_keyed(key, c2.wrapping_add(1)));
    (s as f64 * (1.0 / 65536.0) - 2.0) * SQRT_3
}

/// f32 twin of [`normal_keyed`] (the same integer sum; `s 2^-16 - 2` is exact in f32).
#[inline]
pub fn normal_keyed_f32(key: u32, c: u32) -> f32 {
    let c2 = c.wrapping_mul(2);
    let s = irwin_hall_sum(draw_keyed(key, c2), draw_keyed(key, c2.wrapping_add(1)));
    (s as f32 * (1.0 / 65536.0) - 2.0) * SQRT_3 as f32
}
