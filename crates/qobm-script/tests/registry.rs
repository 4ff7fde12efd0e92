//! The registry and the engine agree, and option maps are parsed by the spec.

use std::collections::BTreeSet;

use qobm_core::progress::Job;
use qobm_script::{ErrorKind, Runtime};

/// Names of the functions registered directly on the engine (not Rhai's packages).
fn engine_fn_names(rt: &Runtime) -> BTreeSet<String> {
    rt.engine()
        .gen_fn_signatures(false)
        .into_iter()
        .filter_map(|sig| sig.split('(').next().map(|s| s.trim().to_string()))
        .collect()
}

#[test]
fn every_registered_primitive_is_callable() {
    let rt = Runtime::new();
    let names = engine_fn_names(&rt);
    assert!(
        rt.registry().len() >= 20,
        "only {} primitives",
        rt.registry().len()
    );
    for p in rt.registry().iter() {
        assert!(
            names.contains(p.name),
            "primitive '{}' is in the registry but not in the engine",
            p.name
        );
    }
}

#[test]
fn every_engine_function_is_in_the_registry() {
    // Getters (get$x), operators and to_string/to_debug are not primitives; everything
    // else a script can call must be described in the registry.
    let rt = Runtime::new();
    for name in engine_fn_names(&rt) {
        let is_op = !name
            .chars()
            .next()
            .is_some_and(|c| c.is_alphabetic() || c == '_');
        if is_op
            || name.starts_with("get$")
            || name.starts_with("set$")
            || name == "to_string"
            || name == "to_debug"
        {
            continue;
        }
        assert!(
            rt.registry().get(&name).is_some(),
            "engine function '{name}' has no registry entry"
        );
    }
}

#[test]
fn render_lists_options_with_type_default_and_unit() {
    let rt = Runtime::new();
    let text = rt.registry().render();
    assert!(
        text.contains("sphere(grid: Grid, opts: Map) -> Volume"),
        "{text}"
    );
    assert!(
        text.contains("- radius_um: float (> 0), required [µm]"),
        "{text}"
    );
    assert!(
        text.contains("- tv_relax: float (in (0, 2)) = 1.5"),
        "{text}"
    );
    assert!(text.contains("- na: float (> 0, < n0), required"), "{text}");
    assert!(
        text.contains("- format: \"f32\"|\"u16\" = \"f32\""),
        "{text}"
    );
    assert!(
        text.contains("- wavelength_um: float (> 0) = 0.72 [µm]"),
        "{text}"
    );
    assert!(
        text.contains("- alpha: float|\"auto\"|\"gcv\"|\"discrepancy\" (>= 0) = \"auto\""),
        "{text}"
    );
}

fn run_err(src: &str) -> qobm_script::ScriptError {
    let mut rt = Runtime::new();
    rt.run_source("t.rhai", src, &[], &Job::silent())
        .expect_err("script should fail")
}

#[test]
fn unknown_option_key_lists_the_accepted_keys() {
    let e =
        run_err("let g = grid([4, 4, 4], [1.0, 1.0, 1.0]);\nlet v = sphere(g, #{ radius: 1.0 });");
    let msg = e.to_string();
    assert_eq!((e.line, e.column), (Some(2), Some(9)), "{msg}");
    assert!(msg.contains("sphere: unknown option 'radius'"), "{msg}");
    assert!(
        msg.contains("accepted options: radius_um, dn, center_um"),
        "{msg}"
    );
}

#[test]
fn wrong_option_type_is_reported_with_expected_and_given_type() {
    let e = run_err(
        "let g = grid([4, 4, 4], [1.0, 1.0, 1.0]);\nlet v = sphere(g, #{ radius_um: \"big\" });",
    );
    let msg = e.to_string();
    assert!(
        msg.contains("option 'radius_um' must be float, got string \"big\""),
        "{msg}"
    );
    let e = run_err("let o = optics(#{ n0: 1.33, na: true });");
    assert!(
        e.to_string()
            .contains("option 'na' must be float, got bool true"),
        "{e}"
    );
    let e = run_err(
        "let g = grid([4, 4, 4], [1.0, 1.0, 1.0]);\nlet v = crop(zeros(g), #{ z: [0, 1.5] });",
    );
    assert!(
        e.to_string().contains("option 'z' must be [int, int]"),
        "{e}"
    );
}

#[test]
fn bad_choice_and_missing_required_option() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v.tif");
    let src = format!(
        "let v = zeros(grid([2, 2, 2], [1.0, 1.0, 1.0]));\nsave(v, \"{}\", #{{ format: \"u8\" }});",
        p.display()
    );
    let e = run_err(&src);
    assert!(
        e.to_string()
            .contains("option 'format' = \"u8\" is not one of f32, u16"),
        "{e}"
    );
    assert!(
        !p.exists(),
        "nothing may be written when the options are wrong"
    );
    let e = run_err("let o = optics(#{ n0: 1.33 });");
    assert!(
        e.to_string().contains("missing required option 'na'"),
        "{e}"
    );
}

#[test]
fn defaults_are_applied() {
    let mut rt = Runtime::new();
    let r = rt
        .run_source(
            "t.rhai",
            "optics(#{ n0: 1.33, na: 0.5 }).wavelength_um",
            &[],
            &Job::silent(),
        )
        .unwrap();
    assert_eq!(r.value.as_float().unwrap(), 0.72);
    // integers are accepted where a float is expected
    let r = rt
        .run_source(
            "t.rhai",
            "optics(#{ n0: 2, na: 1 }).n0",
            &[],
            &Job::silent(),
        )
        .unwrap();
    assert_eq!(r.value.as_float().unwrap(), 2.0);
}

#[test]
fn rust_errors_keep_their_message() {
    // Grid::new rejects a negative voxel size with a message naming the field.
    let e = run_err("let x = 1;\n  let g = grid([4, 4, 4], [1.0, -1.0, 1.0]);");
    assert_eq!(e.kind, ErrorKind::Runtime);
    assert_eq!((e.line, e.column), (Some(2), Some(11)), "{e}");
    assert!(e.to_string().contains("invalid dy_um = -1"), "{e}");
}

#[test]
fn ranges_are_checked_by_the_declaration_with_the_script_line() {
    // NA below n0: a relation between two options, declared on `na`.
    let e = run_err("let x = 1;\n  let o = optics(#{ n0: 1.0, na: 1.2 });");
    assert_eq!((e.line, e.column), (Some(2), Some(11)), "{e}");
    assert!(
        e.to_string()
            .contains("optics: option 'na' = 1.2 must be below 'n0' = 1"),
        "{e}"
    );
    // Iterations >= 1, checked before the acquisition folder is even looked at.
    let e = run_err("let a = 1;\nlet b = 2;\nreconstruct(\"no/such\", \"out\", #{ tv_iter: 0 });");
    assert_eq!(e.line, Some(3), "{e}");
    assert!(
        e.to_string()
            .contains("reconstruct: option 'tv_iter' = 0: must be >= 1"),
        "{e}"
    );
    // An open interval, and a list whose elements are range-checked.
    let e = run_err("reconstruct(\"a\", \"b\", #{ tv_relax: 2.0 });");
    assert!(
        e.to_string().contains("'tv_relax' = 2: must be in (0, 2)"),
        "{e}"
    );
    let e = run_err("let g = grid([4, 4, 4], [1.0, 1.0, 1.0]);\nsphere(g, #{ radius_um: 0 });");
    assert!(
        e.to_string().contains("'radius_um' = 0: must be > 0"),
        "{e}"
    );
    // Non-finite numbers are not numbers.
    let e = run_err("let g = grid([4, 4, 4], [1.0, 1.0, 1.0]);\nnoise(g, #{ sigma: 1.0 / 0.0 });");
    assert!(
        e.to_string().contains("option 'sigma' must be float"),
        "{e}"
    );
}

#[test]
fn alpha_is_a_number_or_a_named_rule() {
    use qobm_recon::Alpha;
    use qobm_script::prims::recon::{alpha_option, reconstruct_spec};
    let spec = reconstruct_spec();
    let alpha = |pairs: &[(&str, rhai::Dynamic)]| {
        let m: rhai::Map = pairs
            .iter()
            .map(|(k, v)| ((*k).into(), v.clone()))
            .collect();
        spec.parse(Some(m)).and_then(|o| alpha_option(&o))
    };
    assert_eq!(alpha(&[]).unwrap(), Alpha::Gcv);
    assert_eq!(
        alpha(&[("alpha", 0.01_f64.into())]).unwrap(),
        Alpha::Fixed(0.01)
    );
    assert_eq!(
        alpha(&[("alpha", 2_i64.into())]).unwrap(),
        Alpha::Fixed(2.0)
    );
    assert_eq!(alpha(&[("alpha", "gcv".into())]).unwrap(), Alpha::Gcv);
    assert_eq!(
        alpha(&[("alpha", "discrepancy".into())]).unwrap(),
        Alpha::Discrepancy { tau: 1.0 }
    );
    assert_eq!(
        alpha(&[("alpha_rel", 0.1_f64.into())]).unwrap(),
        Alpha::Relative(0.1)
    );
    let e = alpha(&[("alpha", "fast".into())]).unwrap_err().to_string();
    assert!(
        e.contains(
            "option 'alpha' must be float|\"auto\"|\"gcv\"|\"discrepancy\", got string \"fast\""
        ),
        "{e}"
    );
    let e = alpha(&[("alpha", (-1.0_f64).into())])
        .unwrap_err()
        .to_string();
    assert!(e.contains("'alpha' = -1: must be >= 0"), "{e}");
    // Both given: rejected, not one silently overriding the other.
    let e = alpha(&[("alpha", 0.01_f64.into()), ("alpha_rel", 0.1_f64.into())])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("options 'alpha_rel' and 'alpha' conflict"),
        "{e}"
    );
}

#[test]
fn a_choice_is_read_back_as_its_enum() {
    use qobm_recon::pipeline::Method;
    use qobm_script::prims::recon::reconstruct_spec;
    let spec = reconstruct_spec();
    let mut m = rhai::Map::new();
    m.insert("method".into(), "tv".into());
    let o = spec.parse(Some(m)).unwrap();
    assert_eq!(o.choice::<Method>("method").unwrap(), Method::Tv);
    assert_eq!(
        o.choice::<qobm_core::fft::PadMode>("pad").unwrap(),
        qobm_core::fft::PadMode::Zero
    );
    let mut m = rhai::Map::new();
    m.insert("method".into(), "admm".into());
    let e = spec.parse(Some(m)).unwrap_err().to_string();
    assert!(
        e.contains("option 'method' = \"admm\" is not one of tikhonov, tv, stack2d"),
        "{e}"
    );
}

#[test]
fn every_declaration_is_consistent() {
    // Every default passes its own type and range; every option named in a conflict or a
    // `below` relation exists in the same primitive; text parsing agrees with the map
    // parser on the defaults.
    let rt = Runtime::new();
    for p in rt.registry().iter() {
        for o in &p.options {
            if let Some(d) = &o.default {
                if let Err(e) = o.check(p.name, d.clone()) {
                    panic!("default of {}.{}: {e}", p.name, o.name);
                }
                let text = d.to_string();
                let back = o
                    .parse_text(p.name, &text)
                    .unwrap_or_else(|e| panic!("{}.{} from text {text:?}: {e}", p.name, o.name));
                assert_eq!(back.to_string(), text, "{}.{}", p.name, o.name);
            }
            for other in o.conflicts.iter().chain(o.below.iter()) {
                assert!(
                    p.get(other).is_some(),
                    "{}.{} refers to unknown option {other}",
                    p.name,
                    o.name
                );
            }
            assert!(
                o.ty.choices().is_empty()
                    == !matches!(
                        o.ty,
                        qobm_script::OptType::Choice(_) | qobm_script::OptType::FloatOr(_)
                    ),
                "{}.{}",
                p.name,
                o.name
            );
        }
    }
}

#[test]
fn text_values_parse_like_map_values() {
    use qobm_script::prims::recon::reconstruct_spec;
    let spec = reconstruct_spec();
    let get = |k: &str| spec.get(k).unwrap();
    assert_eq!(
        get("alpha")
            .parse_text("r", "0.01")
            .unwrap()
            .as_float()
            .unwrap(),
        0.01
    );
    assert_eq!(
        get("alpha")
            .parse_text("r", "discrepancy")
            .unwrap()
            .into_string()
            .unwrap(),
        "discrepancy"
    );
    let e = get("alpha")
        .parse_text("r", "fast")
        .unwrap_err()
        .to_string();
    assert!(e.contains("option 'alpha' must be float|"), "{e}");
    let at = get("profile_at_um").parse_text("r", "1, 2.5,3").unwrap();
    assert_eq!(at.to_string(), "[1.0, 2.5, 3.0]");
    assert!(get("profile_at_um").parse_text("r", "1,2").is_err());
    assert!(get("tv_iter").parse_text("r", "2.5").is_err());
    let e = get("flat")
        .parse_text("r", "f.tif")
        .unwrap_err()
        .to_string();
    assert!(e.contains("cannot be given as text"), "{e}");
}

#[test]
fn any_options_cast_to_custom_types() {
    use qobm_script::{OptType, OptionSpec, PrimitiveSpec};
    let spec = PrimitiveSpec::new("p", "p(opts: Map)", "test").option(OptionSpec::new(
        "grid",
        OptType::Any("Grid"),
        "a grid",
    ));
    let g = qobm_core::Grid::new([1, 2, 3], [1.0, 1.0, 1.0]).unwrap();
    let mut m = rhai::Map::new();
    m.insert("grid".into(), rhai::Dynamic::from(g));
    let o = spec.parse(Some(m)).unwrap();
    assert_eq!(o.cast::<qobm_core::Grid>("grid").unwrap(), Some(g));
    let err = o.cast::<qobm_core::Optics>("grid").unwrap_err().to_string();
    assert!(err.contains("option 'grid' must be Optics"), "{err}");
    assert_eq!(
        spec.parse(None)
            .unwrap()
            .cast::<qobm_core::Grid>("grid")
            .unwrap(),
        None
    );
}

#[test]
fn primitives_are_grouped_by_module() {
    let rt = Runtime::new();
    assert_eq!(rt.registry().module_of("fft"), Some("core"));
    let text = rt.registry().render();
    assert!(text.starts_with("== core ==\ngrid("), "{text}");
}
