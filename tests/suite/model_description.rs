//! Every model's description (`quadbatch::model::description`) is consistent in itself and
//! with the rest of the crate: names and units per state component, blocks covering the
//! state with units of their kind, the pitch index on an Euler block, parameters that validate
//! and hover, NED copies and altitude that read what the typed view computes, and WGSL files
//! that exist, are each named by one model, and assemble into kernels naga accepts. (The
//! engines' `McModel` against the description: `engine::reference`'s unit tests.)

use naga::valid::{Capabilities, ValidationFlags, Validator};
use quadbatch::ModelKind;
use quadbatch::model::description::{BlockKind, InputKind, StateParts};
use quadbatch::params::ParamsA;
use quadbatch::view::DroneState;
use std::collections::BTreeSet;
use std::path::Path;

fn random_parts(rng: &mut crate::common::Lcg) -> StateParts {
    let mut v3 = |s: f64| [rng.sym(s), rng.sym(s), rng.sym(s)];
    let position = v3(20.0);
    let velocity = v3(5.0);
    let rates = v3(4.0);
    StateParts {
        position,
        velocity,
        euler: (rng.sym(3.0), rng.sym(1.2), rng.sym(3.0)),
        rates,
    }
}

#[test]
fn names_units_and_blocks_cover_each_state() {
    let mut seen = BTreeSet::new();
    for m in ModelKind::ALL {
        let d = m.description();
        assert!(seen.insert(d.name), "model name {} used twice", d.name);
        assert_eq!(d.name.parse::<ModelKind>().expect("own name parses"), m);
        assert_eq!(m.to_string(), d.name, "Display is the name");
        let n = m.state_dim();
        assert_eq!(d.state_names.len(), n, "model {m}: one name per component");
        assert_eq!(d.state_units.len(), n, "model {m}: one unit per component");
        let names: BTreeSet<_> = d.state_names.iter().collect();
        assert_eq!(names.len(), n, "model {m}: state names unique");
        // The blocks cover 0..n in order, each as long as its kind and with its kind's unit.
        assert_eq!(
            d.blocks.len(),
            d.block_kinds.len(),
            "model {m}: a kind per block"
        );
        let mut next = 0;
        for (r, k) in d.blocks.iter().zip(d.block_kinds) {
            assert_eq!(
                r.start,
                next,
                "model {m}: block {} starts after the last",
                k.name()
            );
            assert_eq!(
                r.len(),
                k.components(),
                "model {m}: block {} length",
                k.name()
            );
            for c in r.clone() {
                assert_eq!(
                    d.state_units[c],
                    k.unit(),
                    "model {m}: unit of {} in block {}",
                    d.state_names[c],
                    k.name()
                );
            }
            next = r.end;
        }
        assert_eq!(next, n, "model {m}: blocks cover the state");
        // An Euler singularity is a pitch angle in an Euler block, and bounds the tilt limit.
        match d.pitch_index {
            Some(t) => {
                assert_eq!(d.state_names[t], "theta", "model {m}: pitch index");
                let b = d
                    .blocks
                    .iter()
                    .position(|r| r.contains(&t))
                    .expect("in a block");
                assert_eq!(d.block_kinds[b], BlockKind::EulerAngles, "model {m}");
                let lim = d
                    .tilt_limit_below
                    .expect("a singular model bounds the tilt limit");
                assert!(lim < std::f64::consts::FRAC_PI_2, "model {m}: {lim}");
            }
            None => {
                assert!(
                    d.tilt_limit_below.is_none(),
                    "model {m}: no singularity, no bound"
                );
                assert!(
                    !d.block_kinds.contains(&BlockKind::EulerAngles),
                    "model {m}"
                );
            }
        }
    }
}

#[test]
fn parameter_sets_validate_and_hover() {
    for m in ModelKind::ALL {
        let d = m.description();
        let set = d.params;
        assert_eq!(set.names.len(), m.param_dim(), "model {m}");
        assert_eq!(
            set.units.len(),
            set.names.len(),
            "model {m}: a unit per parameter"
        );
        assert!(set.units.iter().all(|u| !u.is_empty()), "model {m}: units");
        for preset in ["crazyflie2", "f450"] {
            let pa = ParamsA::preset(preset).expect("preset");
            let p = (set.from_a)(&pa);
            assert_eq!(p.len(), set.names.len(), "model {m}: from_a's length");
            (set.validate)(&p, "vehicle").expect("a preset validates");
            // Hover in the model's input units: the input of a rotor at model A's hover speed.
            // One sqrt and two products separate the two (each within half an ulp): 4 eps.
            let want = d.input.from_speed(pa.hover_speed(), pa.c_t);
            let got = (set.hover_input)(&p);
            assert!(
                (got - want).abs() <= 4.0 * f64::EPSILON * want,
                "model {m} {preset}: hover input {got} vs {want}"
            );
            let mut bad = p.clone();
            bad[0] = -1.0;
            assert!(
                (set.validate)(&bad, "vehicle").is_err(),
                "model {m}: m < 0 refused"
            );
        }
        let per_unit = match d.input {
            InputKind::MotorSpeeds => "rad/s",
            InputKind::RotorThrusts => "N",
        };
        assert_eq!(d.input.unit(), per_unit);
        assert!(
            d.input
                .action_fields()
                .iter()
                .all(|f| f.ends_with(&format!("[{per_unit}]"))),
            "model {m}: action fields in the input's unit"
        );
    }
}

#[test]
fn ned_copies_altitude_and_the_map_from_model_a_agree_with_the_view() {
    let mut rng = crate::common::Lcg::new(15);
    // As in tests/suite/view.rs: every view component goes through at most ~20 f64 operations
    // on values <= 20 in magnitude, B's rates through 1 / cos(theta) <= 2.8, so 20 x 20 x 2.8
    // eps < 2048 eps; the copies and sign flips are exact.
    let tol = 2048.0 * f64::EPSILON;
    for _ in 0..300 {
        let parts = random_parts(&mut rng);
        let xa = (ModelKind::A.description().compose)(&parts);
        let va = DroneState::from_state(ModelKind::A, &xa).expect("A");
        for m in ModelKind::ALL {
            let d = m.description();
            let x = (d.compose)(&parts);
            assert_eq!(x.len(), m.state_dim(), "model {m}: compose's length");
            let v = DroneState::from_state(m, &x).expect("view");
            let read = |a: [quadbatch::model::description::Axis; 3]| a.map(|a| a.read(&x));
            assert_eq!(
                read(d.ned.position),
                v.position.to_array(),
                "model {m}: position"
            );
            assert_eq!(
                read(d.ned.velocity),
                v.velocity.to_array(),
                "model {m}: velocity"
            );
            if let Some(w) = d.ned.body_rates {
                assert_eq!(read(w), v.body_rates.to_array(), "model {m}: body rates");
            }
            assert_eq!(d.altitude.read(&x), v.altitude(), "model {m}: altitude");
            // The map from model A's layout keeps the motion.
            let y = (d.from_model_a)(&xa);
            assert_eq!(y.len(), m.state_dim(), "model {m}: from_model_a's length");
            let w = DroneState::from_state(m, &y).expect("view");
            for (what, a, b) in [
                ("position", va.position, w.position),
                ("velocity", va.velocity, w.velocity),
                ("body rates", va.body_rates, w.body_rates),
            ] {
                assert!(
                    (a - b).abs().max_element() <= tol,
                    "model {m} {what}: {a} vs {b}"
                );
            }
            let dq = va.attitude.dot(w.attitude).abs();
            assert!((1.0 - dq).abs() <= tol, "model {m}: attitude");
        }
    }
}

#[test]
fn wgsl_files_exist_belong_to_one_model_and_assemble() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut owner: std::collections::BTreeMap<&str, Vec<ModelKind>> = Default::default();
    for m in ModelKind::ALL {
        let w = &m.description().wgsl;
        let mc = quadbatch::engine::gpu::shader_source(m);
        for f in w.files() {
            let text = std::fs::read_to_string(root.join(f.path))
                .unwrap_or_else(|e| panic!("model {m}: {}: {e}", f.path));
            assert_eq!(text, f.source, "model {m}: {} is the file's text", f.path);
            assert!(
                mc.contains(f.source),
                "model {m}: mc kernel holds {}",
                f.path
            );
        }
        owner.entry(w.derivative.path).or_default().push(m);
        for f in w.mc {
            owner.entry(f.path).or_default().push(m);
        }
        // The one kernel (studies, the stepping API and the plain plan).
        let module = naga::front::wgsl::parse_str(&mc)
            .unwrap_or_else(|e| panic!("model {m}: {}", e.emit_to_string(&mc)));
        Validator::new(ValidationFlags::all(), Capabilities::empty())
            .validate(&module)
            .unwrap_or_else(|e| panic!("model {m}: {}", e.emit_to_string(&mc)));
    }
    // Every model file in shaders/ is some model's, and a derivative is one model's only.
    for e in std::fs::read_dir(root.join("shaders")).expect("shaders/") {
        let name = e.expect("entry").file_name().into_string().expect("utf-8");
        if name.starts_with("model_") || name.starts_with("mc_model_") {
            let path = format!("shaders/{name}");
            let models = owner.get(path.as_str());
            assert_eq!(
                models.map(Vec::len),
                Some(1),
                "{path} is named by exactly one model: {models:?}"
            );
        }
    }
}
