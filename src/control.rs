//! Cascaded PID for the "+" layout of models A and Q: position -> velocity -> attitude
//! (geometric, on rotation matrices) -> body rate -> mixer, with saturation of every setpoint
//! and clamped integrators (anti-windup). Frames are model A's: NED inertial, FRD body, thrust
//! along -z_B.
//!
//! As for the models, the controller exists twice with the same function names and order of
//! operations: [`mod@reference`] (f64, nalgebra) and [`twin`] (f32 over [`Lane`] values), the one a
//! kernel transcribes. It uses the *nominal* vehicle of the scenario, not each drone's drawn
//! parameters: a robustness study asks how the controller copes with the difference.
//!
//! Laws (setpoint position `p_ref`, yaw `psi_ref`, control period `h`):
//! ```text
//! v_sp  = clamp_norm(kp_pos (p_ref - p), max_velocity)
//! e_v   = v_sp - v;  i_v = clamp(i_v + h e_v, +-integral_limit)
//! f     = g e3 - (kp_vel e_v + ki_vel i_v)            // (T/m) R e3 wanted, z down
//! f_z  >= g / 10;  |f_xy| <= f_z tan(max_tilt)
//! b3 = f/|f|, b2 = (b3 x x_c)/|..|, b1 = b2 x b3,  x_c = (cos psi_ref, sin psi_ref, 0)
//! e_R   = vee(R_d^T R - R^T R_d) / 2;  w_sp = clamp_norm(-kp_att e_R, max_rate)
//! e_w   = w_sp - w;  i_w = clamp(i_w + h e_w, +-integral_limit)
//! tau   = I (kp_rate e_w + ki_rate i_w) + w x I w;  T = m f . (R e3)
//! mixer: S13 = (T + tau_psi/k)/2, S24 = (T - tau_psi/k)/2, k = c_Q/c_T
//!        F1,3 = (S13 +- tau_theta/l)/2,  F2,4 = (S24 +- tau_phi/l)/2
//! w_i   = sqrt(clamp(F_i / c_T, w_min^2, w_max^2))
//! (every division by a constant is a product with its reciprocal, computed once)
//! ```

use crate::lane::Lane;
use crate::params::ParamsA;
use crate::scenario::Gains;

/// What the controller knows of the vehicle and its motors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControlVehicle {
    /// Nominal parameters.
    pub params: ParamsA,
    /// Lowest motor speed [rad/s].
    pub w_min: f64,
    /// Highest motor speed [rad/s].
    pub w_max: f64,
}

/// f64 reference (nalgebra).
pub mod reference {
    use super::*;
    use nalgebra::{Matrix3, Vector3, Vector4};

    /// Integrator states of one drone.
    #[derive(Clone, Copy, Debug, Default, PartialEq)]
    pub struct ControlState {
        /// Velocity-error integral [m].
        pub vel_int: Vector3<f64>,
        /// Rate-error integral [rad].
        pub rate_int: Vector3<f64>,
    }

    /// Compares squares, so that the root and the division happen only when clamping.
    fn clamp_norm(v: Vector3<f64>, max: f64) -> Vector3<f64> {
        let n2 = v.norm_squared();
        if n2 > max * max {
            v * (max / n2.sqrt())
        } else {
            v
        }
    }

    fn clamp_each(v: Vector3<f64>, lim: f64) -> Vector3<f64> {
        v.map(|x| x.clamp(-lim, lim))
    }

    /// `clamp_each(int + e h, lim)`: one integrator step with anti-windup.
    fn integrate_clamped(int: Vector3<f64>, e: Vector3<f64>, h: f64, lim: f64) -> Vector3<f64> {
        clamp_each(int + e * h, lim)
    }

    /// Position loop: the velocity setpoint [m/s] (NED) towards `p_ref` [m] from `p` [m].
    pub fn position_loop(p: &Vector3<f64>, p_ref: &Vector3<f64>, k: &Gains) -> Vector3<f64> {
        clamp_norm((p_ref - p) * k.position_p, k.max_velocity)
    }

    /// A velocity command [m/s] (NED) limited as the position loop limits its own.
    pub fn velocity_setpoint(v_cmd: &Vector3<f64>, k: &Gains) -> Vector3<f64> {
        clamp_norm(*v_cmd, k.max_velocity)
    }

    /// Velocity and attitude loops: collective thrust [N] and the body-rate setpoint [rad/s]
    /// (FRD) that track the velocity setpoint `v_sp` [m/s] at yaw `psi_ref` [rad]; updates the
    /// velocity integrator.
    #[allow(
        clippy::too_many_arguments,
        reason = "the physical inputs of one control law"
    )]
    pub fn attitude_loop(
        v_sp: &Vector3<f64>,
        v: &Vector3<f64>,
        r: &Matrix3<f64>,
        psi_ref: f64,
        veh: &ControlVehicle,
        k: &Gains,
        st: &mut ControlState,
        h: f64,
    ) -> (f64, Vector3<f64>) {
        let pa = &veh.params;
        let e_v = v_sp - v;
        st.vel_int = integrate_clamped(st.vel_int, e_v, h, k.integral_limit);
        let a_sp = e_v * k.velocity_p + st.vel_int * k.velocity_i;
        let mut f = Vector3::new(0.0, 0.0, pa.g) - a_sp;
        // Validation keeps g > 0, so the floor keeps f away from zero.
        f[2] = f[2].max(0.1 * pa.g);
        let horiz2 = f[0] * f[0] + f[1] * f[1];
        let horiz_max = f[2] * k.max_tilt.tan();
        if horiz2 > horiz_max * horiz_max {
            let s = horiz_max / horiz2.sqrt();
            f[0] *= s;
            f[1] *= s;
        }
        let b3 = f * (1.0 / f.norm());
        let xc = Vector3::new(psi_ref.cos(), psi_ref.sin(), 0.0);
        let b2u = b3.cross(&xc);
        let b2 = b2u * (1.0 / b2u.norm());
        let b1 = b2.cross(&b3);
        let r_d = Matrix3::from_columns(&[b1, b2, b3]);
        let e_m = r_d.transpose() * r - r.transpose() * r_d;
        let e_r = Vector3::new(e_m[(2, 1)], e_m[(0, 2)], e_m[(1, 0)]) * 0.5;
        let w_sp = clamp_norm(-e_r * k.attitude_p, k.max_rate);
        let thrust = pa.m * f.dot(&r.column(2));
        (thrust, w_sp)
    }

    /// A body-rate command [rad/s] (FRD) limited as the attitude loop limits its own.
    pub fn rate_setpoint(w_cmd: &Vector3<f64>, k: &Gains) -> Vector3<f64> {
        clamp_norm(*w_cmd, k.max_rate)
    }

    /// Rate loop: the body torque [N m] (FRD) that tracks the rate setpoint `w_sp` [rad/s] from
    /// the body rates `w`; updates the rate integrator.
    pub fn rate_loop(
        w_sp: &Vector3<f64>,
        w: &Vector3<f64>,
        veh: &ControlVehicle,
        k: &Gains,
        st: &mut ControlState,
        h: f64,
    ) -> Vector3<f64> {
        let pa = &veh.params;
        let e_w = w_sp - w;
        st.rate_int = integrate_clamped(st.rate_int, e_w, h, k.integral_limit);
        let alpha = e_w * k.rate_p + st.rate_int * k.rate_i;
        let inertia = Vector3::new(pa.ixx, pa.iyy, pa.izz);
        inertia.component_mul(&alpha) + w.cross(&inertia.component_mul(w))
    }

    /// Collective thrust [N] and body torque [N m] (FRD) for one control period of `h` [s]:
    /// [`position_loop`], [`attitude_loop`], [`rate_loop`]; updates the integrators. `r` is the
    /// body -> inertial rotation, `w` the body rates [rad/s].
    #[allow(
        clippy::too_many_arguments,
        reason = "the physical inputs of one control law"
    )]
    pub fn pid_wrench(
        p: &Vector3<f64>,
        v: &Vector3<f64>,
        r: &Matrix3<f64>,
        w: &Vector3<f64>,
        p_ref: &Vector3<f64>,
        psi_ref: f64,
        veh: &ControlVehicle,
        k: &Gains,
        st: &mut ControlState,
        h: f64,
    ) -> (f64, Vector3<f64>) {
        let v_sp = position_loop(p, p_ref, k);
        let (thrust, w_sp) = attitude_loop(&v_sp, v, r, psi_ref, veh, k, st, h);
        let tau = rate_loop(&w_sp, w, veh, k, st, h);
        (thrust, tau)
    }

    /// [`pid_wrench`] then the "+" [`mix`]: motor speeds [rad/s] (models A and Q).
    #[allow(
        clippy::too_many_arguments,
        reason = "the physical inputs of one control law"
    )]
    pub fn pid_control(
        p: &Vector3<f64>,
        v: &Vector3<f64>,
        r: &Matrix3<f64>,
        w: &Vector3<f64>,
        p_ref: &Vector3<f64>,
        psi_ref: f64,
        veh: &ControlVehicle,
        k: &Gains,
        st: &mut ControlState,
        h: f64,
    ) -> Vector4<f64> {
        let (thrust, tau) = pid_wrench(p, v, r, w, p_ref, psi_ref, veh, k, st, h);
        mix(thrust, &tau, veh)
    }

    /// "+" mixer: collective thrust [N] and body torque [N m] to motor speeds [rad/s].
    pub fn mix(thrust: f64, tau: &Vector3<f64>, veh: &ControlVehicle) -> Vector4<f64> {
        let pa = &veh.params;
        // Reciprocals once (the twin holds them as constants): products in the loop.
        let inv_kq = pa.c_t / pa.c_q;
        let inv_l = 1.0 / pa.l;
        let inv_c_t = 1.0 / pa.c_t;
        let s13 = (thrust + tau[2] * inv_kq) * 0.5;
        let s24 = (thrust - tau[2] * inv_kq) * 0.5;
        let f = Vector4::new(
            (s13 + tau[1] * inv_l) * 0.5,
            (s24 + tau[0] * inv_l) * 0.5,
            (s13 - tau[1] * inv_l) * 0.5,
            (s24 - tau[0] * inv_l) * 0.5,
        );
        let (lo, hi) = (veh.w_min * veh.w_min, veh.w_max * veh.w_max);
        f.map(|fi| (fi * inv_c_t).clamp(lo, hi).sqrt())
    }

    /// "x" mixer of model B: collective thrust [N] and body torque [N m] in FRD to rotor thrusts
    /// [N] (rotors 1 front-left, 2 rear-left, 3 front-right, 4 rear-right), clamped to
    /// `[w_min, w_max]`, which are thrusts for model B. Inverts `tau_FLU = [b/2 (F1+F2-F3-F4),
    /// -a/2 (F1-F2+F3-F4), k_Q (F1-F2-F3+F4)]` with `tau_FLU = (tau_x, -tau_y, -tau_z)`.
    pub fn mix_x(thrust: f64, tau: &Vector3<f64>, veh: &ControlVehicle) -> Vector4<f64> {
        let pb = veh.params.to_b();
        let bx = tau[0] * (2.0 / pb.b);
        let by = tau[1] * (2.0 / pb.a);
        let c = -tau[2] * (1.0 / pb.k_q);
        let f = Vector4::new(
            (thrust + bx + by + c) * 0.25,
            (thrust + bx - by - c) * 0.25,
            (thrust - bx + by - c) * 0.25,
            (thrust - bx - by + c) * 0.25,
        );
        f.map(|fi| fi.clamp(veh.w_min, veh.w_max))
    }
}

/// f32 twin over lanes, same names and order of operations as [`mod@reference`].
pub mod twin {
    use super::*;

    type V3<R> = [R; 3];

    /// Integrator states, one value per lane.
    #[derive(Clone, Copy, Debug)]
    pub struct ControlState<R> {
        /// Velocity-error integral [m].
        pub vel_int: V3<R>,
        /// Rate-error integral [rad].
        pub rate_int: V3<R>,
    }

    impl<R: Lane> Default for ControlState<R> {
        fn default() -> Self {
            ControlState {
                vel_int: [R::splat(0.0); 3],
                rate_int: [R::splat(0.0); 3],
            }
        }
    }

    /// The field kinds of [`control_params!`] as types (a path, where a type macro would keep
    /// the structs from deriving).
    #[doc(hidden)]
    #[allow(non_camel_case_types, reason = "named as the kinds of the field list")]
    pub mod field_kind {
        /// One lane value per field.
        pub mod lane {
            /// One value.
            pub type scalar<R> = R;
            /// Three values.
            pub type vec3<R> = [R; 3];
        }
        /// The f32 uniform's member.
        pub mod host {
            /// One value.
            pub type scalar = f32;
            /// A `vec4<f32>`, w unused.
            pub type vec3 = [f32; 4];
        }
    }

    /// Defines, from one field list, [`ControlParams`] (one lane value per field), its f32
    /// uniform [`CtrlUniforms`] (same names and order), the WGSL struct of that uniform and its
    /// (name, offset) list for the layout test, so that a constant is never copied by hand
    /// between the twin and the kernel. `scalar` fields are one value, `vec3` fields three (a
    /// `vec4<f32>` in the uniform, w unused, so they go first: WGSL aligns them on 16 bytes).
    macro_rules! control_params {
        (@wgsl scalar) => { "f32" };
        (@wgsl vec3) => { "vec4<f32>" };
        (@words scalar) => { 1 };
        (@words vec3) => { 4 };
        (@aligned scalar, $o:expr) => { true };
        (@aligned vec3, $o:expr) => { $o % 16 == 0 };
        (@upload scalar, $v:expr) => { $v };
        (@upload vec3, $v:expr) => { [$v[0], $v[1], $v[2], 0.0] };
        ($($(#[doc = $doc:literal])* $name:ident: $kind:ident,)*) => {
            /// Controller constants, one value per lane (the nominal vehicle and the gains).
            #[derive(Clone, Copy, Debug)]
            pub struct ControlParams<R> {
                $($(#[doc = $doc])* pub(crate) $name: field_kind::lane::$kind<R>,)*
            }

            /// 32-bit words of the fields of [`CtrlUniforms`].
            const CTRL_WORDS: usize = 0 $(+ control_params!(@words $kind))*;
            /// Padding words that round [`CtrlUniforms`] up to WGSL's 16-byte struct size.
            pub const CTRL_PAD: usize = (4 - CTRL_WORDS % 4) % 4;

            /// The uniform `ctrl` of the Monte Carlo kernel (binding 6 of mc.wgsl): the fields
            /// of [`ControlParams<f32>`], same names and units, `vec3` fields padded to `vec4`.
            #[repr(C)]
            #[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
            pub struct CtrlUniforms {
                $($(#[doc = $doc])* pub $name: field_kind::host::$kind,)*
                /// Padding.
                pub _pad: [u32; CTRL_PAD],
            }

            $(const _: () = assert!(
                control_params!(@aligned $kind, core::mem::offset_of!(CtrlUniforms, $name)),
                "vec4 members start on 16 bytes"
            );)*
            const _: () = assert!(size_of::<CtrlUniforms>() % 16 == 0, "CtrlUniforms size");

            impl CtrlUniforms {
                /// The WGSL struct `CtrlUniforms`, generated into the Monte Carlo kernel's
                /// prelude.
                pub fn wgsl() -> String {
                    let mut s = String::from(
                        "// Generated by control_params! in src/control.rs: do not edit.\nstruct CtrlUniforms {\n",
                    );
                    $(s.push_str(&format!(
                        "    {}: {},\n",
                        stringify!($name),
                        control_params!(@wgsl $kind)
                    ));)*
                    for k in 0..CTRL_PAD {
                        s.push_str(&format!("    _pad{k}: u32,\n"));
                    }
                    s.push_str("}\n");
                    s
                }

                /// Name and byte offset of every member of the WGSL struct, in order (checked
                /// against the assembled module by a naga test).
                pub fn fields() -> Vec<(String, usize)> {
                    let mut v = vec![$((
                        stringify!($name).to_string(),
                        core::mem::offset_of!(CtrlUniforms, $name),
                    ),)*];
                    let pad = core::mem::offset_of!(CtrlUniforms, _pad);
                    v.extend((0..CTRL_PAD).map(|k| (format!("_pad{k}"), pad + 4 * k)));
                    v
                }
            }

            impl From<&ControlParams<f32>> for CtrlUniforms {
                /// The twin's f32 constants themselves, so the GPU cannot round differently.
                fn from(c: &ControlParams<f32>) -> Self {
                    CtrlUniforms {
                        $($name: control_params!(@upload $kind, c.$name),)*
                        _pad: [0; CTRL_PAD],
                    }
                }
            }
        };
    }

    control_params! {
        /// Nominal inertia diagonal [kg m^2].
        inertia: vec3,
        /// Nominal mass [kg].
        m: scalar,
        /// Gravity [m/s^2].
        g: scalar,
        /// 1 / arm length [1/m].
        inv_l: scalar,
        /// 1 / thrust coefficient c_T [s^2/(rad^2 N)].
        inv_c_t: scalar,
        /// c_T / c_Q [1/m].
        inv_kq: scalar,
        /// Model B "x" mixer: 2 / b [1/m].
        two_over_b: scalar,
        /// Model B "x" mixer: 2 / a [1/m].
        two_over_a: scalar,
        /// Model B "x" mixer: 1 / k_Q [1/m].
        inv_k_q_b: scalar,
        /// Lowest rotor thrust [N] (model B, whose actuator limits are thrusts).
        f_min: scalar,
        /// Highest rotor thrust [N] (model B).
        f_max: scalar,
        /// Lowest squared motor speed [rad^2/s^2].
        w2_min: scalar,
        /// Highest squared motor speed [rad^2/s^2].
        w2_max: scalar,
        /// Position gain [1/s].
        position_p: scalar,
        /// Velocity gain [1/s].
        velocity_p: scalar,
        /// Velocity integral gain [1/s^2].
        velocity_i: scalar,
        /// Attitude gain [1/s].
        attitude_p: scalar,
        /// Rate gain [1/s].
        rate_p: scalar,
        /// Rate integral gain [1/s^2].
        rate_i: scalar,
        /// Velocity setpoint limit [m/s].
        max_velocity: scalar,
        /// tan of the tilt setpoint limit.
        tan_max_tilt: scalar,
        /// Rate setpoint limit [rad/s].
        max_rate: scalar,
        /// Integrator clamp [m] (velocity) and [rad] (rate).
        integral_limit: scalar,
    }

    impl<R: Lane> ControlParams<R> {
        /// Rounds the nominal vehicle and the gains to f32 lanes.
        pub fn new(veh: &ControlVehicle, k: &Gains) -> Self {
            let s = |x: f64| R::splat(x as f32);
            let pa = &veh.params;
            let pb = pa.to_b();
            ControlParams {
                m: s(pa.m),
                g: s(pa.g),
                inertia: [s(pa.ixx), s(pa.iyy), s(pa.izz)],
                inv_l: s(1.0 / pa.l),
                inv_c_t: s(1.0 / pa.c_t),
                inv_kq: s(pa.c_t / pa.c_q),
                two_over_b: s(2.0 / pb.b),
                two_over_a: s(2.0 / pb.a),
                inv_k_q_b: s(1.0 / pb.k_q),
                f_min: s(veh.w_min),
                f_max: s(veh.w_max),
                w2_min: s(veh.w_min * veh.w_min),
                w2_max: s(veh.w_max * veh.w_max),
                position_p: s(k.position_p),
                velocity_p: s(k.velocity_p),
                velocity_i: s(k.velocity_i),
                attitude_p: s(k.attitude_p),
                rate_p: s(k.rate_p),
                rate_i: s(k.rate_i),
                max_velocity: s(k.max_velocity),
                tan_max_tilt: s(k.max_tilt.tan()),
                max_rate: s(k.max_rate),
                integral_limit: s(k.integral_limit),
            }
        }
    }

    #[inline(always)]
    fn min<R: Lane>(a: R, b: R) -> R {
        R::select(a.ge(b), b, a)
    }
    #[inline(always)]
    fn max<R: Lane>(a: R, b: R) -> R {
        R::select(a.ge(b), a, b)
    }
    /// Clamp that lets NaN through (as `f64::clamp` does), so a broken state stays visible.
    #[inline(always)]
    fn clamp<R: Lane>(x: R, lo: R, hi: R) -> R {
        R::select(x.eq(x), min(max(x, lo), hi), x)
    }
    /// `a > b`.
    #[inline(always)]
    fn gt<R: Lane>(a: R, b: R) -> R::Mask {
        R::not(b.ge(a))
    }
    #[inline(always)]
    fn sub3<R: Lane>(a: V3<R>, b: V3<R>) -> V3<R> {
        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
    }
    #[inline(always)]
    fn scale3<R: Lane>(a: V3<R>, s: R) -> V3<R> {
        [a[0] * s, a[1] * s, a[2] * s]
    }
    #[inline(always)]
    fn dot3<R: Lane>(a: V3<R>, b: V3<R>) -> R {
        a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    }
    #[inline(always)]
    fn cross3<R: Lane>(a: V3<R>, b: V3<R>) -> V3<R> {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    }
    #[inline(always)]
    fn clamp_norm<R: Lane>(v: V3<R>, max_n: R) -> V3<R> {
        let n2 = dot3(v, v);
        let over = gt(n2, max_n * max_n);
        // Lanes within the limit keep v exactly, so a group with none over skips the root and
        // the division: the same result, faster.
        if !R::any(over) {
            return v;
        }
        // Divides only where the norm exceeds the limit, which validation keeps > 0.
        let s = R::select(
            over,
            max_n / R::select(over, n2, R::splat(1.0)).sqrt(),
            R::splat(1.0),
        );
        scale3(v, s)
    }
    #[inline(always)]
    fn clamp_each<R: Lane>(v: V3<R>, lim: R) -> V3<R> {
        v.map(|x| clamp(x, -lim, lim))
    }
    /// `clamp_each(int + e h, lim)`: one integrator step with anti-windup.
    #[inline(always)]
    fn integrate_clamped<R: Lane>(int: V3<R>, e: V3<R>, h: R, lim: R) -> V3<R> {
        clamp_each(
            [int[0] + e[0] * h, int[1] + e[1] * h, int[2] + e[2] * h],
            lim,
        )
    }

    /// Position loop: the velocity setpoint [m/s] (NED) towards `p_ref` [m] from `p` [m].
    #[inline(always)]
    pub fn position_loop<R: Lane>(p: V3<R>, p_ref: V3<R>, c: &ControlParams<R>) -> V3<R> {
        clamp_norm(scale3(sub3(p_ref, p), c.position_p), c.max_velocity)
    }

    /// A velocity command [m/s] (NED) limited as the position loop limits its own.
    #[inline(always)]
    pub fn velocity_setpoint<R: Lane>(v_cmd: V3<R>, c: &ControlParams<R>) -> V3<R> {
        clamp_norm(v_cmd, c.max_velocity)
    }

    /// Velocity and attitude loops: collective thrust [N] and the body-rate setpoint [rad/s]
    /// (FRD) that track `v_sp` [m/s]; `r` is the body -> inertial rotation as columns
    /// `[b1, b2, b3]`, `heading` the `sin_cos` of the yaw setpoint.
    #[allow(
        clippy::too_many_arguments,
        reason = "the physical inputs of one control law"
    )]
    #[inline(always)]
    pub fn attitude_loop<R: Lane>(
        v_sp: V3<R>,
        v: V3<R>,
        r: [V3<R>; 3],
        heading: (R, R),
        c: &ControlParams<R>,
        st: &mut ControlState<R>,
        h: R,
    ) -> (R, V3<R>) {
        let e_v = sub3(v_sp, v);
        st.vel_int = integrate_clamped(st.vel_int, e_v, h, c.integral_limit);
        let a_sp: V3<R> =
            core::array::from_fn(|k| e_v[k] * c.velocity_p + st.vel_int[k] * c.velocity_i);
        let mut f = [-a_sp[0], -a_sp[1], c.g - a_sp[2]];
        f[2] = max(f[2], R::splat(0.1) * c.g);
        let horiz2 = f[0] * f[0] + f[1] * f[1];
        let horiz_max = f[2] * c.tan_max_tilt;
        let over = gt(horiz2, horiz_max * horiz_max);
        if R::any(over) {
            let s = R::select(
                over,
                horiz_max / R::select(over, horiz2, R::splat(1.0)).sqrt(),
                R::splat(1.0),
            );
            f[0] = f[0] * s;
            f[1] = f[1] * s;
        }
        let b3 = scale3(f, R::splat(1.0) / dot3(f, f).sqrt());
        let (s_psi, c_psi) = heading;
        let xc = [c_psi, s_psi, R::splat(0.0)];
        let b2u = cross3(b3, xc);
        let b2 = scale3(b2u, R::splat(1.0) / dot3(b2u, b2u).sqrt());
        let b1 = cross3(b2, b3);
        let r_d = [b1, b2, b3];
        // (R_d^T R - R^T R_d)_{ij} = r_d[i] . r[j] - r[i] . r_d[j]; vee picks (2,1), (0,2), (1,0).
        let e_r = [
            (dot3(r_d[2], r[1]) - dot3(r[2], r_d[1])) * R::splat(0.5),
            (dot3(r_d[0], r[2]) - dot3(r[0], r_d[2])) * R::splat(0.5),
            (dot3(r_d[1], r[0]) - dot3(r[1], r_d[0])) * R::splat(0.5),
        ];
        let w_sp = clamp_norm(scale3(e_r, -c.attitude_p), c.max_rate);
        let thrust = c.m * dot3(f, r[2]);
        (thrust, w_sp)
    }

    /// A body-rate command [rad/s] (FRD) limited as the attitude loop limits its own.
    #[inline(always)]
    pub fn rate_setpoint<R: Lane>(w_cmd: V3<R>, c: &ControlParams<R>) -> V3<R> {
        clamp_norm(w_cmd, c.max_rate)
    }

    /// Rate loop: the body torque [N m] (FRD) that tracks `w_sp` [rad/s] from the body rates
    /// `w`; updates the rate integrator.
    #[inline(always)]
    pub fn rate_loop<R: Lane>(
        w_sp: V3<R>,
        w: V3<R>,
        c: &ControlParams<R>,
        st: &mut ControlState<R>,
        h: R,
    ) -> V3<R> {
        let e_w = sub3(w_sp, w);
        st.rate_int = integrate_clamped(st.rate_int, e_w, h, c.integral_limit);
        let alpha: V3<R> = core::array::from_fn(|k| e_w[k] * c.rate_p + st.rate_int[k] * c.rate_i);
        let iw = [
            c.inertia[0] * w[0],
            c.inertia[1] * w[1],
            c.inertia[2] * w[2],
        ];
        let gyro = cross3(w, iw);
        core::array::from_fn(|k| c.inertia[k] * alpha[k] + gyro[k])
    }

    /// Collective thrust [N] and body torque [N m] (FRD) for one control period of `h` [s]:
    /// [`position_loop`], [`attitude_loop`], [`rate_loop`]. `r` is the body -> inertial
    /// rotation as columns `[b1, b2, b3]`, `w` the body rates [rad/s], `heading` the `sin_cos`
    /// of the yaw setpoint (constant per task: the caller computes it once).
    #[allow(
        clippy::too_many_arguments,
        reason = "the physical inputs of one control law"
    )]
    #[inline(always)]
    pub fn pid_wrench<R: Lane>(
        p: V3<R>,
        v: V3<R>,
        r: [V3<R>; 3],
        w: V3<R>,
        p_ref: V3<R>,
        heading: (R, R),
        c: &ControlParams<R>,
        st: &mut ControlState<R>,
        h: R,
    ) -> (R, V3<R>) {
        let v_sp = position_loop(p, p_ref, c);
        let (thrust, w_sp) = attitude_loop(v_sp, v, r, heading, c, st, h);
        let tau = rate_loop(w_sp, w, c, st, h);
        (thrust, tau)
    }

    /// [`pid_wrench`] then the "+" [`mix`]: motor speeds [rad/s] (models A and Q).
    #[allow(
        clippy::too_many_arguments,
        reason = "the physical inputs of one control law"
    )]
    #[inline(always)]
    pub fn pid_control<R: Lane>(
        p: V3<R>,
        v: V3<R>,
        r: [V3<R>; 3],
        w: V3<R>,
        p_ref: V3<R>,
        heading: (R, R),
        c: &ControlParams<R>,
        st: &mut ControlState<R>,
        h: R,
    ) -> [R; 4] {
        let (thrust, tau) = pid_wrench(p, v, r, w, p_ref, heading, c, st, h);
        mix(thrust, tau, c)
    }

    /// "+" mixer: collective thrust [N] and body torque [N m] to motor speeds [rad/s].
    #[inline(always)]
    pub fn mix<R: Lane>(thrust: R, tau: V3<R>, c: &ControlParams<R>) -> [R; 4] {
        let half = R::splat(0.5);
        let s13 = (thrust + tau[2] * c.inv_kq) * half;
        let s24 = (thrust - tau[2] * c.inv_kq) * half;
        let f = [
            (s13 + tau[1] * c.inv_l) * half,
            (s24 + tau[0] * c.inv_l) * half,
            (s13 - tau[1] * c.inv_l) * half,
            (s24 - tau[0] * c.inv_l) * half,
        ];
        f.map(|fi| clamp(fi * c.inv_c_t, c.w2_min, c.w2_max).sqrt())
    }

    /// "x" mixer of model B, same operations as [`reference::mix_x`]: rotor thrusts [N].
    #[inline(always)]
    pub fn mix_x<R: Lane>(thrust: R, tau: V3<R>, c: &ControlParams<R>) -> [R; 4] {
        let quarter = R::splat(0.25);
        let bx = tau[0] * c.two_over_b;
        let by = tau[1] * c.two_over_a;
        let cz = -tau[2] * c.inv_k_q_b;
        let f = [
            (thrust + bx + by + cz) * quarter,
            (thrust + bx - by - cz) * quarter,
            (thrust - bx + by - cz) * quarter,
            (thrust - bx - by + cz) * quarter,
        ];
        f.map(|fi| clamp(fi, c.f_min, c.f_max))
    }

    /// Columns `[b1, b2, b3]` of the rotation of a unit quaternion `[qx, qy, qz, qw]`.
    #[inline(always)]
    pub fn rotation_from_quaternion<R: Lane>(q: [R; 4]) -> [V3<R>; 3] {
        let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
        let one = R::splat(1.0);
        let two = R::splat(2.0);
        [
            [
                one - two * (y * y + z * z),
                two * (x * y + w * z),
                two * (x * z - w * y),
            ],
            [
                two * (x * y - w * z),
                one - two * (x * x + z * z),
                two * (y * z + w * x),
            ],
            [
                two * (x * z + w * y),
                two * (y * z - w * x),
                one - two * (x * x + y * y),
            ],
        ]
    }
}
