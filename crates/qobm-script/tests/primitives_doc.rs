//! docs/PRIMITIVES.md is generated from the primitives' declarations and must be current.

#[test]
fn primitives_md_is_generated_from_the_declarations() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/PRIMITIVES.md");
    let want = qobm_script::Runtime::new().registry().render_markdown();
    if std::env::var_os("QOBM_UPDATE_DOCS").is_some() {
        qobm_core::atomic::write_bytes(&path, want.as_bytes()).unwrap();
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    if have != want {
        let line = have
            .lines()
            .zip(want.lines())
            .position(|(a, b)| a != b)
            .unwrap_or_else(|| have.lines().count().min(want.lines().count()));
        panic!(
            "docs/PRIMITIVES.md is stale (first difference at line {}: have {:?}, want {:?}).\n\
             Regenerate it with:\n    cargo run -p qobm-cli -- primitives --markdown > docs/PRIMITIVES.md\n\
             or: QOBM_UPDATE_DOCS=1 cargo test -p qobm-script --test primitives_doc",
            line + 1,
            have.lines().nth(line).unwrap_or("<end of file>"),
            want.lines().nth(line).unwrap_or("<end of file>"),
        );
    }
    // The generated file documents what a user meets: the typed α and the enum choices.
    assert!(
        want.contains("| `alpha` | `float\\|\"auto\"\\|\"gcv\"\\|\"discrepancy\"` |"),
        "{want}"
    );
    assert!(want.contains("### `reconstruct`"), "{want}");
}
