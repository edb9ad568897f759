// Stage `environment`: the gust and impulses at each control tick, the environment of each
// physics step. Twin of `stage::environment::twin` (src/stage/environment.rs), same names and
// order of operations.

// What the stage carries for one drone (`DYN_GUST`, `FLAG_IMPULSE_END`, `DYN_IMP_F`,
// `DYN_IMP_T` columns): the gust [m/s], the first step without the current impulse, its force
// [N] and torque [N m].
struct Air {
    gust: vec3<f32>,
    imp_end: u32,
    imp_f: vec3<f32>,
    imp_t: vec3<f32>,
}

// A drone's draws for the stage: its gust and impulse stream keys, its gust gains.
struct AirDraws {
    gust_key: u32,
    imp_key: u32,
    gust_b: f32,
    gust_sigma: f32,
}

// Control tick `tick` of the episode at step `s`: the gust advances, an impulse may start.
fn environment_tick(a: Air, dr: AirDraws, s: u32, tick: u32) -> Air {
    var r = a;
    if (HAS_GUST) {
        // Components spelled out: a dynamically indexed vector lands in memory on some
        // drivers (llvmpipe), which costs far more than the three lines.
        let nz = vec3<f32>(normal_keyed(dr.gust_key, 3u * tick), normal_keyed(dr.gust_key, 3u * tick + 1u), normal_keyed(dr.gust_key, 3u * tick + 2u));
        r.gust = select(u.gust_a * a.gust + dr.gust_b * nz, dr.gust_sigma * nz, tick == 0u);
    }
    if (HAS_IMPULSE && s >= a.imp_end && draw_keyed(dr.imp_key, 16u * tick) < u.impulse_threshold) {
        let fm = table_lookup(true, draw_keyed(dr.imp_key, 16u * tick + 1u));
        let tm = table_lookup(false, draw_keyed(dr.imp_key, 16u * tick + 2u));
        r.imp_f = random_direction(dr.imp_key, 8u * tick + 2u) * fm;
        r.imp_t = random_direction(dr.imp_key, 8u * tick + 5u) * tm;
        let e = s + u.impulse_steps;
        r.imp_end = select(e, 0xffffffffu, e < s);
    }
    return r;
}

// The environment of step `s`: rotor factors `kt`, `kq` (the actuate stage's), wind plus gust,
// the impulse while it lasts.
fn environment(a: Air, kt: vec4<f32>, kq: vec4<f32>, s: u32) -> McEnv {
    let on = s < a.imp_end;
    return McEnv(kt, kq, u.wind.xyz + a.gust, select(vec3<f32>(0.0), a.imp_f, on), select(vec3<f32>(0.0), a.imp_t, on));
}
