// Counter-based RNG: transcription of `rng::pcg_hash`, `rng::draw_keyed` and
// `rng::normal_keyed_f32` (src/rng.rs), integer operations only up to the final scaling, so a
// test checks the GPU's bits against the CPU's. SQRT_3 comes from the generated prelude.

// Twin of `rng::pcg_hash`.
fn pcg_hash(x: u32) -> u32 {
    let s = x * 747796405u + 2891336453u;
    let word = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (word >> 22u) ^ word;
}

// Twin of `rng::normal_keyed_f32`.
fn normal_keyed(key: u32, c: u32) -> f32 {
    let d0 = pcg_hash(key ^ pcg_hash(2u * c));
    let d1 = pcg_hash(key ^ pcg_hash(2u * c + 1u));
    let s = (d0 & 0xffffu) + (d0 >> 16u) + (d1 & 0xffffu) + (d1 >> 16u);
    return (f32(s) * (1.0 / 65536.0) - 2.0) * SQRT_3;
}

fn draw_keyed(key: u32, c: u32) -> u32 {
    return pcg_hash(key ^ pcg_hash(c));
}
