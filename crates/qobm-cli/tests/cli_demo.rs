//! The README's first command: `qobm demo` simulates a bead acquisition (multi-slice, camera
//! noise) and reconstructs it with Tikhonov and TV. Every output is written, and the
//! summary's figures stay within the accuracy bound (core Δn and projected path within
//! ±10 % of the truth for both methods).

mod common;
use common::{code, qobm, stderr, stdout};

/// The signed percentage that ends the `key` figure on the line of `method`: the last number
/// before the first `%` after `key` ("core Δn 0.01028 (+2.8 %)" → 2.8, "∫Δn dz -4.5 %" → −4.5).
fn pct(out: &str, method: &str, key: &str) -> f64 {
    let line = out
        .lines()
        .find(|l| l.trim_start().starts_with(method))
        .unwrap_or_else(|| panic!("no {method} line in:\n{out}"));
    let at = line
        .find(key)
        .unwrap_or_else(|| panic!("no {key:?} in {line}"))
        + key.len();
    let upto = &line[at..at
        + line[at..]
            .find('%')
            .unwrap_or_else(|| panic!("no % in {line}"))];
    let last = upto
        .split_whitespace()
        .last()
        .unwrap_or_default()
        .trim_start_matches('(');
    last.parse()
        .unwrap_or_else(|_| panic!("cannot read {key:?} ({last:?}) in {line}"))
}

#[test]
fn demo_writes_every_output_and_stays_quantitative() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let o = qobm(&["-q", "demo", "--out", &out.display().to_string()]);
    assert_eq!(code(&o), 0, "demo failed:\n{}", stderr(&o));
    for f in [
        "acq/acquisition.toml",
        "acq/source.tif",
        "acq/truth_dn.tif",
        "recon/dn.tif",
        "recon/ri.tif",
        "recon/provenance.json",
        "recon/profile_z.csv",
        "recon-tv/dn.tif",
        "recon-tv/provenance.json",
        "profiles_x.csv",
        "profiles_z.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let s = stdout(&o);
    let tik_opl = pct(&s, "tikhonov", "∫Δn dz");
    let tik_core = pct(&s, "tikhonov", "core Δn");
    assert!(tik_core.abs() < 10.0, "Tikhonov core {tik_core} %\n{s}");
    let tv_core = pct(&s, "tv", "core Δn");
    let tv_opl = pct(&s, "tv", "∫Δn dz");
    assert!(
        tik_opl.abs() < 10.0,
        "Tikhonov projected path {tik_opl} %\n{s}"
    );
    assert!(tv_core.abs() < 10.0, "TV core {tv_core} %\n{s}");
    assert!(tv_opl.abs() < 10.0, "TV projected path {tv_opl} %\n{s}");
    let csv = std::fs::read_to_string(out.join("profiles_z.csv")).unwrap();
    assert_eq!(csv.lines().next(), Some("z_um,truth,tikhonov,tv"));
}
