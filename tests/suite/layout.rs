//! Host/WGSL agreement without a GPU: every shader parses and validates with naga; the
//! uniform structs, the bindings and the workgroup size reflect exactly as the Rust side says.

use naga::valid::{Capabilities, ValidationFlags, Validator};
use quadbatch::ModelKind;
use quadbatch::backend::gpu::WORKGROUP_SIZE;
use quadbatch::backend::gpu::shaders::{WgslConst, WgslValue, prelude_constants};
use quadbatch::control::twin::CtrlUniforms;
use quadbatch::engine::gpu::{MC_BINDINGS, MC_UNIFORMS_FIELDS, McUniforms, generated_constants};

/// The Monte Carlo kernel of `model` (a or q).
fn mc_module(model: ModelKind) -> naga::Module {
    parse(model, quadbatch::engine::gpu::shader_source(model))
}

const MC_MODELS: [ModelKind; 3] = [ModelKind::A, ModelKind::B, ModelKind::Q];

fn parse(model: ModelKind, src: String) -> naga::Module {
    let m = naga::front::wgsl::parse_str(&src)
        .unwrap_or_else(|e| panic!("model {model}: {}", e.emit_to_string(&src)));
    Validator::new(ValidationFlags::all(), Capabilities::empty())
        .validate(&m)
        .unwrap_or_else(|e| panic!("model {model}: {}", e.emit_to_string(&src)));
    m
}

#[test]
fn every_shader_parses_and_validates() {
    for m in MC_MODELS {
        mc_module(m);
    }
    // The reset scatter kernel of the stepping API.
    parse(ModelKind::Q, quadbatch::engine::gpu::reset_shader_source());
}

#[test]
fn every_wgsl_file_is_part_of_a_module() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let sources: Vec<String> =
        MC_MODELS
            .iter()
            .map(|&m| quadbatch::engine::gpu::shader_source(m))
            .chain([quadbatch::engine::gpu::reset_shader_source()])
            .chain(quadbatch::laws::kernels().iter().flat_map(|law| {
                MC_MODELS.map(|m| quadbatch::engine::gpu::shader_source_for(m, law))
            }))
            .collect();
    let mut n = 0;
    for e in std::fs::read_dir(&dir).expect("shaders/") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "wgsl") {
            let text = std::fs::read_to_string(&p).expect("read");
            assert!(
                sources.iter().any(|s| s.contains(&text)),
                "{} is not assembled into any module",
                p.display()
            );
            n += 1;
        }
    }
    assert!(n >= 5, "expected the shader files, found {n}");
}

fn struct_members(module: &naga::Module, name: &str) -> (u32, Vec<naga::StructMember>) {
    module
        .types
        .iter()
        .find_map(|(_, t)| match (&t.name, &t.inner) {
            (Some(n), naga::TypeInner::Struct { members, span }) if n == name => {
                Some((*span, members.clone()))
            }
            _ => None,
        })
        .unwrap_or_else(|| panic!("{name} in WGSL"))
}

#[test]
fn monte_carlo_uniforms_bindings_and_entry_point_match_host() {
    for m in MC_MODELS {
        let module = mc_module(m);
        let (span, members) = struct_members(&module, "McUniforms");
        assert_eq!(
            span as usize,
            size_of::<McUniforms>(),
            "model {m}: McUniforms size"
        );
        assert_eq!(
            members.len(),
            MC_UNIFORMS_FIELDS.len(),
            "model {m}: member count"
        );
        for (mem, (name, off)) in members.iter().zip(MC_UNIFORMS_FIELDS) {
            assert_eq!(mem.name.as_deref(), Some(name), "model {m}: member order");
            assert_eq!(mem.offset as usize, off, "model {m}: offset of {name}");
        }
        let mut seen = 0;
        for (_, g) in module.global_variables.iter() {
            if let Some(b) = &g.binding {
                let name = g.name.clone().unwrap_or_default();
                let want = MC_BINDINGS
                    .iter()
                    .find(|(n, _)| *n == name)
                    .unwrap_or_else(|| panic!("model {m}: {name} not in MC_BINDINGS"));
                assert_eq!((b.group, b.binding), (0, want.1), "model {m}: {name}");
                seen += 1;
            }
        }
        assert_eq!(seen, MC_BINDINGS.len(), "model {m}: every binding declared");
        let names: Vec<&str> = module
            .entry_points
            .iter()
            .map(|e| e.name.as_str())
            .collect();
        // The plain plan's derivatives, then the step kernel of studies, the stepping API and
        // (with `HELD`) the plain plan.
        assert_eq!(
            names,
            ["mc_derivatives", "mc_step"],
            "model {m}: entry points"
        );
        for e in &module.entry_points {
            assert_eq!(
                e.workgroup_size,
                [WORKGROUP_SIZE, 1, 1],
                "model {m}: workgroup size of {}",
                e.name
            );
        }
    }
}

#[test]
fn reset_kernel_uniforms_and_bindings_match_host() {
    use quadbatch::engine::gpu::{RESET_BINDINGS, RESET_UNIFORMS_FIELDS, ResetUniforms};
    let module = parse(ModelKind::Q, quadbatch::engine::gpu::reset_shader_source());
    let (span, members) = struct_members(&module, "ResetUniforms");
    assert_eq!(
        span as usize,
        size_of::<ResetUniforms>(),
        "ResetUniforms size"
    );
    assert_eq!(members.len(), RESET_UNIFORMS_FIELDS.len(), "member count");
    for (mem, (name, off)) in members.iter().zip(RESET_UNIFORMS_FIELDS) {
        assert_eq!(mem.name.as_deref(), Some(name), "member order");
        assert_eq!(mem.offset as usize, off, "offset of {name}");
    }
    let mut seen = 0;
    for (_, g) in module.global_variables.iter() {
        if let Some(b) = &g.binding {
            let name = g.name.clone().unwrap_or_default();
            let want = RESET_BINDINGS
                .iter()
                .find(|(n, _)| *n == name)
                .unwrap_or_else(|| panic!("{name} not in RESET_BINDINGS"));
            assert_eq!((b.group, b.binding), (0, want.1), "{name}");
            seen += 1;
        }
    }
    assert_eq!(seen, RESET_BINDINGS.len(), "every binding declared");
    let names: Vec<&str> = module
        .entry_points
        .iter()
        .map(|e| e.name.as_str())
        .collect();
    assert_eq!(names, ["mc_reset"]);
    assert_eq!(
        module.entry_points[0].workgroup_size,
        [WORKGROUP_SIZE, 1, 1]
    );
}

/// The value of the module-scope constant `name`, when its initializer is a `u32` or `f32`
/// literal (as the generated declarations are).
fn constant(module: &naga::Module, name: &str) -> Option<WgslValue> {
    let (_, c) = module
        .constants
        .iter()
        .find(|(_, c)| c.name.as_deref() == Some(name))?;
    match module.global_expressions[c.init] {
        naga::Expression::Literal(naga::Literal::U32(v)) => Some(WgslValue::U32(v)),
        naga::Expression::Literal(naga::Literal::F32(v)) => Some(WgslValue::F32(v)),
        naga::Expression::Literal(naga::Literal::Bool(v)) => Some(WgslValue::Bool(v)),
        _ => None,
    }
}

fn assert_constants(module: &naga::Module, consts: &[WgslConst], what: &str) {
    for &(name, want) in consts {
        let got = constant(module, name)
            .unwrap_or_else(|| panic!("{what}: constant {name} missing or not a literal"));
        // Bits, so that an f32 constant must round-trip exactly.
        let bits = |v: WgslValue| match v {
            WgslValue::U32(v) => (0, v),
            WgslValue::F32(v) => (1, v.to_bits()),
            WgslValue::Bool(v) => (2, u32::from(v)),
        };
        assert_eq!(bits(got), bits(want), "{what}: value of {name}");
    }
}

#[test]
fn generated_constants_hold_the_rust_values() {
    assert_constants(
        &parse(ModelKind::Q, quadbatch::engine::gpu::reset_shader_source()),
        &prelude_constants(),
        "reset kernel",
    );
    for m in MC_MODELS {
        assert_constants(
            &mc_module(m),
            &generated_constants(m),
            &format!("Monte Carlo kernel {m}"),
        );
    }
}

#[test]
fn no_wgsl_file_defines_a_generated_constant() {
    let mut names: Vec<&str> = prelude_constants().iter().map(|c| c.0).collect();
    for m in MC_MODELS {
        names.extend(generated_constants(m).iter().map(|c| c.0));
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for e in std::fs::read_dir(&dir).expect("shaders/") {
        let p = e.expect("entry").path();
        if p.extension().is_none_or(|x| x != "wgsl") {
            continue;
        }
        let text = std::fs::read_to_string(&p).expect("read");
        for line in text.lines() {
            let Some(rest) = line.trim_start().strip_prefix("const ") else {
                continue;
            };
            let ident: String = rest
                .trim_start()
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            assert!(
                !names.contains(&ident.as_str()),
                "{} defines {ident} by hand: it is generated from Rust",
                p.display()
            );
        }
    }
}

#[test]
fn controller_uniform_layout_matches_host() {
    let fields = CtrlUniforms::fields();
    for m in MC_MODELS {
        let module = mc_module(m);
        let (span, members) = struct_members(&module, "CtrlUniforms");
        assert_eq!(
            span as usize,
            size_of::<CtrlUniforms>(),
            "model {m}: CtrlUniforms size"
        );
        assert_eq!(members.len(), fields.len(), "model {m}: member count");
        for (mem, (name, off)) in members.iter().zip(&fields) {
            assert_eq!(
                mem.name.as_deref(),
                Some(name.as_str()),
                "model {m}: member order"
            );
            assert_eq!(mem.offset as usize, *off, "model {m}: offset of {name}");
        }
    }
}

/// The kernel of every registered law (the registry of src/laws/mod.rs) assembles and validates
/// for every model, defines the law's interface, and its uniform block (`ctrl.law`) reflects as
/// the host lays it out after the built-in loops' constants.
#[test]
fn every_registered_law_assembles_with_its_uniform_block() {
    let laws = quadbatch::laws::kernels();
    let names: Vec<&str> = laws.iter().map(|k| k.name).collect();
    assert_eq!(
        names,
        quadbatch::laws::LAW_NAMES,
        "one kernel per registered law"
    );
    assert!(
        names.contains(&"pid") && names.contains(&"open_loop"),
        "{names:?}"
    );
    let loops = CtrlUniforms::fields();
    for law in &laws {
        for m in MC_MODELS {
            let src = quadbatch::engine::gpu::shader_source_for(m, law);
            let module = parse(m, src);
            for f in ["law_load", "law_store", "law_tick"] {
                assert!(
                    module
                        .functions
                        .iter()
                        .any(|(_, g)| g.name.as_deref() == Some(f)),
                    "law {}, model {m}: {f}",
                    law.name
                );
            }
            let (span, members) = struct_members(&module, "CtrlUniforms");
            let host = size_of::<CtrlUniforms>() + law.uniforms_size;
            assert_eq!(
                span as usize, host,
                "law {}, model {m}: ctrl size",
                law.name
            );
            let block = usize::from(!law.members.is_empty());
            assert_eq!(
                members.len(),
                loops.len() + block,
                "law {}: members",
                law.name
            );
            for (mem, (name, off)) in members.iter().zip(&loops) {
                assert_eq!(mem.name.as_deref(), Some(name.as_str()), "law {}", law.name);
                assert_eq!(mem.offset as usize, *off, "law {}: {name}", law.name);
            }
            if block == 1 {
                let last = members.last().expect("the law's block");
                assert_eq!(last.name.as_deref(), Some("law"), "law {}", law.name);
                assert_eq!(
                    last.offset as usize,
                    size_of::<CtrlUniforms>(),
                    "law {}",
                    law.name
                );
                let (span, inner) = struct_members(&module, "LawUniforms");
                assert_eq!(
                    span as usize, law.uniforms_size,
                    "law {}: block size",
                    law.name
                );
                assert_eq!(
                    inner.len(),
                    law.members.len(),
                    "law {}: block members",
                    law.name
                );
                for (mem, (name, _, off)) in inner.iter().zip(&law.members) {
                    assert_eq!(mem.name.as_deref(), Some(*name), "law {}", law.name);
                    assert_eq!(mem.offset as usize, *off, "law {}: {name}", law.name);
                }
            }
        }
    }
}

/// The override constants the study kernel's pipelines set (`kernel_overrides`) are exactly
/// those `mc.wgsl` declares, less the plain plan's `HELD`: a name set from Rust that the kernel
/// lacks would fail at pipeline creation, and one the kernel declares but Rust never sets
/// would silently keep its WGSL default (the recorded rows' layout, for instance).
#[test]
fn the_kernel_overrides_are_the_ones_the_engine_sets() {
    use quadbatch::engine::gpu::kernel_overrides;
    use quadbatch::mc::ActionKind;
    use std::collections::BTreeSet;
    let recorded = crate::common::scenario("dataset_f450.toml");
    assert!(recorded.record.is_some(), "dataset_f450 records");
    let plain = crate::common::scenario("robustness_f450.toml");
    for model in MC_MODELS {
        let module = mc_module(model);
        let declared: BTreeSet<String> = module
            .overrides
            .iter()
            .filter_map(|(_, o)| o.name.clone())
            .filter(|n| n != "HELD")
            .collect();
        for (s, record) in [(&recorded, true), (&plain, false)] {
            let mut s = s.clone();
            s.sim.model = model;
            let plan = crate::common::plan(&s, 4);
            for acts in ActionKind::ALL {
                let set: BTreeSet<String> = kernel_overrides(&plan, record, acts)
                    .iter()
                    .map(|(n, _)| n.to_string())
                    .collect();
                assert_eq!(
                    set,
                    declared,
                    "model {model}, recording {record}, actions {}",
                    acts.name()
                );
            }
        }
    }
}

/// The recorded rows' layout, for every model and every set of extra field groups (64): the
/// kernel's row holds the state, then the commands, speeds and setpoint read, the status, and
/// the whole environment when any of its groups is read, in raw-row order; each `REC_*`
/// override points at its group's raw values, `REC_WIDTH` is the row's length.
#[test]
fn the_recorded_rows_hold_what_the_writer_reads_where_the_overrides_say() {
    use quadbatch::engine::gpu::{device_row, kernel_overrides};
    use quadbatch::mc::ActionKind;
    use quadbatch::mc::record::{
        RAW_ACT, RAW_CMD, RAW_EXTRA, RAW_GROUPS, RAW_SETPOINT, RAW_STATUS, RAW_WIND,
    };
    use quadbatch::scenario::FieldGroup;
    let base = crate::common::scenario("dataset_f450.toml");
    for model in MC_MODELS {
        let nd = model.state_dim();
        for mask in 0..64u32 {
            let groups: Vec<FieldGroup> = (0..6)
                .filter(|b| mask >> b & 1 == 1)
                .map(|b| RAW_GROUPS[b].0)
                .collect();
            let mut s = base.clone();
            s.sim.model = model;
            s.record.as_mut().expect("record").fields = std::iter::once(FieldGroup::State)
                .chain(groups.clone())
                .collect();
            let plan = crate::common::plan(&s, 4);
            let reads = plan.record.as_ref().expect("plan").reads_extras();
            assert_eq!(
                reads,
                core::array::from_fn(|b| mask >> b & 1 == 1),
                "model {model}, {groups:?}"
            );
            let row = device_row(&plan);
            let env = reads[3..].contains(&true);
            let want: Vec<usize> = (0..nd)
                .chain(
                    (0..RAW_EXTRA)
                        .filter(|&f| {
                            f == RAW_STATUS
                                || (f >= RAW_WIND && env)
                                || RAW_GROUPS.iter().zip(reads).any(|(&(_, at, count), r)| {
                                    r && at < RAW_WIND && (at..at + count).contains(&f)
                                })
                        })
                        .map(|f| nd + f),
                )
                .collect();
            assert_eq!(row, want, "model {model}, {groups:?}");
            let o: std::collections::HashMap<&str, f64> =
                kernel_overrides(&plan, true, ActionKind::Builtin)
                    .into_iter()
                    .collect();
            assert_eq!(
                o["REC_WIDTH"],
                row.len() as f64,
                "model {model}, {groups:?}"
            );
            let at = |name: &str| nd + o[name] as usize;
            let placed = |name: &str, raw: usize, count: usize| {
                for k in 0..count {
                    assert_eq!(
                        row[at(name) + k],
                        nd + raw + k,
                        "model {model}, {groups:?}: {name} + {k}"
                    );
                }
            };
            placed("REC_STATUS", RAW_STATUS, 1);
            for (name, raw, count, read) in [
                ("REC_CMD", RAW_CMD, 4, reads[0]),
                ("REC_ACT", RAW_ACT, 4, reads[1]),
                ("REC_SETPOINT", RAW_SETPOINT, 3, reads[2]),
                ("REC_ENV", RAW_WIND, RAW_EXTRA - RAW_WIND, env),
            ] {
                if read {
                    placed(name, raw, count);
                }
            }
        }
    }
}

/// Every registered stage (src/stage/mod.rs) is in the kernel of every model and law, its WGSL
/// file is the one it embeds, and each function it names is defined under that name in its
/// WGSL, its f64 `reference` and its f32 `twin`.
#[test]
fn every_registered_stage_defines_its_functions_in_the_three_twins() {
    let stages = quadbatch::stage::STAGES;
    let names: Vec<&str> = stages.iter().map(|s| s.name).collect();
    assert_eq!(
        names,
        ["tick", "actuate", "environment", "check"],
        "the step's order"
    );
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for st in stages {
        let wgsl = std::fs::read_to_string(root.join(st.wgsl_path))
            .unwrap_or_else(|e| panic!("stage {}: {}: {e}", st.name, st.wgsl_path));
        assert_eq!(wgsl, st.wgsl, "stage {}: embedded WGSL", st.name);
        let rust_path = root.join(format!("src/stage/{}.rs", st.name));
        let rust = std::fs::read_to_string(&rust_path)
            .unwrap_or_else(|e| panic!("stage {}: {}: {e}", st.name, rust_path.display()));
        let (reference, twin) = rust
            .split_once("pub mod twin")
            .unwrap_or_else(|| panic!("stage {}: no `pub mod twin`", st.name));
        assert!(
            reference.contains("pub mod reference"),
            "stage {}: no `pub mod reference`",
            st.name
        );
        assert!(!st.functions.is_empty(), "stage {}: no functions", st.name);
        for f in st.functions {
            let defines =
                |src: &str| src.contains(&format!("fn {f}(")) || src.contains(&format!("fn {f}<"));
            assert!(
                defines(reference),
                "stage {}: reference lacks fn {f}",
                st.name
            );
            assert!(defines(twin), "stage {}: twin lacks fn {f}", st.name);
        }
    }
    for law in &quadbatch::laws::kernels() {
        for m in MC_MODELS {
            let module = parse(m, quadbatch::engine::gpu::shader_source_for(m, law));
            for st in stages {
                for f in st.functions {
                    assert!(
                        module
                            .functions
                            .iter()
                            .any(|(_, g)| g.name.as_deref() == Some(*f)),
                        "stage {}, law {}, model {m}: WGSL lacks fn {f}",
                        st.name,
                        law.name
                    );
                }
            }
        }
    }
}
