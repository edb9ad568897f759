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
