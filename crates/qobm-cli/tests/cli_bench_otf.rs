//! `qobm bench otf --quick`: it runs and prints the fast-vs-reference table with the
//! q_z-projection agreement (no timing thresholds: those depend on the machine).

mod common;
use common::*;

#[test]
fn bench_otf_quick_prints_the_table_and_the_agreement() {
    let o = qobm(&["bench", "otf", "--quick", "--repeats", "1"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    for row in [
        "| otf3d reference | 32×64×64 |",
        "| otf3d fast | 32×64×64 |",
        "| otf3d fast | 32×128×128 |",
    ] {
        assert!(s.contains(row), "missing {row:?} in\n{s}");
    }
    // The fast and reference q_z-projections must agree (the note carries the figure).
    let note = s
        .lines()
        .find(|l| l.contains("q_z-projections agree to"))
        .unwrap_or_else(|| panic!("no agreement note in\n{s}"));
    let v: f64 = note
        .split("agree to ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|t| t.parse().ok())
        .unwrap_or_else(|| panic!("unparsable note {note:?}"));
    assert!(v < 1e-4, "fast vs reference q_z-projections differ by {v}");
}
