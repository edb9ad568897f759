//! Typed `glam` views of a drone's state: the same motion stored by models A, Q and B gives
//! the same view, and the attitude rotates like the model's own rotation matrix.

use glam::DVec3;
use quadbatch::ModelKind;
use quadbatch::view::DroneState;

/// A model A state with every component exercised, pitch within +-1.2 rad.
fn state_a(rng: &mut crate::common::Lcg) -> [f64; 12] {
    let mut x = [0.0; 12];
    for (k, v) in x.iter_mut().enumerate() {
        *v = match k {
            7 => rng.sym(1.2),
            6 | 8 => rng.sym(3.0),
            _ => rng.sym(2.0),
        };
    }
    x
}

#[test]
fn every_model_gives_the_same_view_of_the_same_motion() {
    let mut rng = crate::common::Lcg::new(14);
    // Every component goes through at most ~20 f64 operations on values of magnitude <= 3
    // (each within half an ulp), the B rates through one product with 1 / cos(theta) <=
    // 1 / cos(1.2) = 2.8: 20 x 3 x 2.8 x eps < 256 eps covers it.
    let tol = 256.0 * f64::EPSILON;
    for _ in 0..500 {
        let xa = state_a(&mut rng);
        let a = DroneState::from_state(ModelKind::A, &xa).expect("A");
        let q = DroneState::from_state(ModelKind::Q, &quadbatch::model::q::from_model_a(&xa))
            .expect("Q");
        let b = DroneState::from_state(ModelKind::B, &quadbatch::model::b::from_model_a(&xa))
            .expect("B");
        for (name, v) in [("Q", q), ("B", b)] {
            for (what, x, y) in [
                ("position", a.position, v.position),
                ("velocity", a.velocity, v.velocity),
                ("body rates", a.body_rates, v.body_rates),
            ] {
                assert!(
                    (x - y).abs().max_element() <= tol,
                    "{name} {what}: {x} vs {y}"
                );
            }
            // q and -q are one rotation.
            let d = a.attitude.dot(v.attitude).abs();
            assert!(
                (1.0 - d).abs() <= tol,
                "{name} attitude: {} vs {}",
                a.attitude,
                v.attitude
            );
        }
        // The attitude is model A's rotation body -> NED.
        let r = quadbatch::model::a::reference::rotation(xa[6], xa[7], xa[8]);
        let e = nalgebra::Vector3::new(0.3, -0.5, 0.8);
        let want = r * e;
        let got = a.attitude * DVec3::new(e.x, e.y, e.z);
        let diff = (got - DVec3::new(want.x, want.y, want.z))
            .abs()
            .max_element();
        assert!(diff <= tol, "rotation: {got} vs {want}");
        // |phi|, |psi| < 3 < pi and |theta| < pi/2: the angles come back themselves.
        let (roll, pitch, yaw) = a.euler();
        for (what, got, want) in [
            ("roll", roll, xa[6]),
            ("pitch", pitch, xa[7]),
            ("yaw", yaw, xa[8]),
        ] {
            assert!((got - want).abs() <= tol, "{what} {got} vs {want}");
        }
        // Tilt from the attitude: cos(tilt) = cos(phi) cos(theta).
        let cos_tilt = xa[6].cos() * xa[7].cos();
        assert!((a.tilt().cos() - cos_tilt).abs() <= tol, "tilt");
    }
    assert!(
        DroneState::from_state(ModelKind::Q, &[0.0; 12]).is_err(),
        "a state of the wrong length is an error"
    );
}
