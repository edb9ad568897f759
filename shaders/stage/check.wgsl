// Stage `check`: the outcome limits on the state a step produced and the metrics the outcome
// reports. Twin of `stage::check::twin` (src/stage/check.rs), same names and order of
// operations.

// What the outcome reports of the flight so far (`DYN_SUM_SQ`, `DYN_MAX_E2`, `DYN_MIN_COS`):
// the sum of squared distances to the setpoint [m^2], their maximum, the smallest tilt cosine.
struct Metrics {
    sum_sq: f32,
    max_e2: f32,
    min_cos: f32,
}

// The status the new state meets (STATUS_ACTIVE: none) and the metrics with it.
struct Checked {
    status: u32,
    m: Metrics,
}

// Checks the state `nx` a step produced against the limits, in order: non-finite (the metrics
// untouched), ground, tilt, position error.
fn check(nx: State, p_ref: vec3<f32>, m: Metrics) -> Checked {
    if (!all_finite(nx)) {
        return Checked(STATUS_DIVERGED, m);
    }
    let d3 = ctrl_pos(nx) - p_ref;
    let e2 = d3.x * d3.x + d3.y * d3.y + d3.z * d3.z;
    let ct = cos_tilt(nx);
    let r = Metrics(m.sum_sq + e2, select(m.max_e2, e2, e2 >= m.max_e2), select(m.min_cos, ct, m.min_cos >= ct));
    var status = STATUS_ACTIVE;
    if (!(altitude(nx) >= u.ground_altitude)) {
        status = STATUS_GROUND;
    } else if (!(ct >= u.cos_max_tilt)) {
        status = STATUS_TILT;
    } else if (!(u.max_position_error2 >= e2)) {
        status = STATUS_POSITION_ERROR;
    }
    return Checked(status, r);
}
