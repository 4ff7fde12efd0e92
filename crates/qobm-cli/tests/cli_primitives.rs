//! `qobm primitives` prints every registered primitive.

mod common;
use common::*;

#[test]
fn lists_every_registered_primitive_with_its_options() {
    let o = qobm(&["primitives"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let out = stdout(&o);
    let rt = qobm_script::Runtime::new();
    for p in rt.registry().iter() {
        let first = p.signature.lines().next().unwrap();
        assert!(
            out.lines().any(|l| l == first),
            "signature of '{}' missing:\n{out}",
            p.name
        );
        assert!(out.contains(p.doc), "doc of '{}' missing", p.name);
        for opt in &p.options {
            assert!(
                out.contains(&format!("- {}: {}", opt.name, opt.ty)),
                "option {}.{} missing",
                p.name,
                opt.name
            );
        }
    }
    for name in [
        "open", "save", "info", "preview", "fft", "ifft", "add", "sub", "scale", "crop", "slice",
        "stats",
    ] {
        assert!(
            rt.registry().get(name).is_some(),
            "primitive {name} missing from the registry"
        );
    }
}

#[test]
fn one_primitive_by_name_and_unknown_name() {
    let o = qobm(&["primitives", "crop"]);
    assert_eq!(code(&o), 0);
    let out = stdout(&o);
    assert!(
        out.starts_with("crop(vol: Volume, opts: Map) -> Volume"),
        "{out}"
    );
    assert!(!out.contains("sphere("), "{out}");
    let o = qobm(&["primitives", "nosuch"]);
    assert_eq!(code(&o), 1);
    assert!(
        stderr(&o).contains("no primitive named 'nosuch'; known: grid, optics"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn markdown_listing_is_docs_primitives_md() {
    let o = qobm(&["primitives", "--markdown"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let md = stdout(&o);
    assert_eq!(
        md,
        qobm_script::Runtime::new().registry().render_markdown(),
        "--markdown must print the registry's declarations"
    );
    assert!(md.contains("| `tv_iter` | `int` | 20 |  | >= 1 |"), "{md}");
    let doc = std::fs::read_to_string(repo_root().join("docs/PRIMITIVES.md")).unwrap_or_default();
    assert!(
        doc == md,
        "docs/PRIMITIVES.md is stale; regenerate it with:\n    cargo run -p qobm-cli -- primitives --markdown > docs/PRIMITIVES.md"
    );
}
