// Stage `tick`: the task's setpoint at a control tick (the law's commands follow in the
// kernel, from the plan's shaders/law_<name>.wgsl). Twin of `stage::tick::twin`
// (src/stage/tick.rs), same names and order of operations.

// The setpoint of a tick: position [m], velocity [m/s], acceleration [m/s^2] (the last two a
// trajectory's, zero otherwise), and the waypoint index after it.
struct Setpoint {
    p_ref: vec3<f32>,
    v_ref: vec3<f32>,
    a_ref: vec3<f32>,
    wp: u32,
}

// The task's setpoint at step `s` of the drone's episode, state `x`, waypoint `wp`; `p_ref`
// is kept without a task.
fn setpoint(x: State, s: u32, wp: u32, p_ref: vec3<f32>) -> Setpoint {
    var r = Setpoint(p_ref, vec3<f32>(0.0), vec3<f32>(0.0), wp);
    if (HAS_TASK) {
        if (u.task >= TASK_CIRCLE) {
            // `mc::Trajectory::twin`.
            let th = f32(bitcast<i32>(s * u.traj_step.x)) * PHASE_TO_RAD;
            let sc = sin_cos(th);
            let c0 = u.points[0].xyz;
            let rr = u.traj.x;
            let rw = u.traj.y;
            let rw2 = u.traj.z;
            if (u.task == TASK_FIGURE_EIGHT) {
                let ss = sc.x * sc.y;
                r.p_ref = vec3<f32>(c0.x + rr * sc.x, c0.y + rr * ss, c0.z);
                r.v_ref = vec3<f32>(rw * sc.y, rw * (sc.y * sc.y - sc.x * sc.x), 0.0);
                r.a_ref = vec3<f32>(-(rw2 * sc.x), -(rw2 * (4.0 * ss)), 0.0);
            } else {
                r.p_ref = vec3<f32>(c0.x + rr * sc.y, c0.y + rr * sc.x, c0.z);
                r.v_ref = vec3<f32>(-(rw * sc.x), rw * sc.y, 0.0);
                r.a_ref = vec3<f32>(-(rw2 * sc.y), -(rw2 * sc.x), 0.0);
            }
        } else if (u.task == TASK_WAYPOINTS) {
            let pos = ctrl_pos(x);
            let q = u.points[wp].xyz;
            let dd = vec3<f32>(pos.x - q.x, pos.y - q.y, pos.z - q.z);
            let dist = sqrt(dd.x * dd.x + dd.y * dd.y + dd.z * dd.z);
            if (wp + 1u < u.n_points && dist < u.radius) {
                r.wp = wp + 1u;
            }
            r.p_ref = u.points[r.wp].xyz;
        } else {
            let k = select(0u, 1u, u.task == TASK_STEP && s >= u.switch_step);
            r.p_ref = u.points[k].xyz;
        }
    }
    return r;
}
