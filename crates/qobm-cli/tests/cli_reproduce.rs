//! `qobm reproduce provenance.json`: simulate → reconstruct with 1 and 2 threads, and both
//! records reproduce (the fresh folders' bytes compared here too, not only by the tool's
//! hashes); one changed output byte and one changed input file each fail naming the
//! file. A script record re-runs its recorded text with its `--set` values: a changed
//! recorded value gives a difference naming the output; a run whose outputs cannot be
//! redirected is refused and its outputs are left alone.

mod common;
use common::*;

use std::path::Path;
use std::process::{Command, Output};

fn qobm_threads(threads: &str, dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(args)
        .current_dir(dir)
        .env("RUST_LOG", "error")
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .unwrap()
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn reconstructions_with_1_and_2_threads_reproduce_and_tampering_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let o = qobm_threads(
        "2",
        d,
        &["-q", "simulate", "--scene", "weak-bead", "--out", "acq"],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    for t in ["1", "2"] {
        let rec = format!("rec{t}");
        let o = qobm_threads(t, d, &["-q", "reconstruct", "acq", "--out", &rec]);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
        let prov: serde_json::Value =
            serde_json::from_slice(&read(&d.join(&rec).join("provenance.json"))).unwrap();
        assert_eq!(prov["threads"].as_u64(), Some(t.parse().unwrap()));
        // reproduced from elsewhere, with another thread count in the environment
        let fresh = d.join(format!("again{t}"));
        let o = qobm_threads(
            "3",
            &std::env::temp_dir(),
            &[
                "-q",
                "reproduce",
                &d.join(&rec).join("provenance.json").display().to_string(),
                "--out",
                &fresh.display().to_string(),
            ],
        );
        assert_eq!(code(&o), 0, "{}{}", stdout(&o), stderr(&o));
        assert!(
            stdout(&o).contains(&format!("with {t} thread(s)")),
            "{}",
            stdout(&o)
        );
        assert!(stdout(&o).contains("identical"), "{}", stdout(&o));
        for f in ["dn.tif", "ri.tif", "entropy.csv", "dn_ortho.png"] {
            assert!(
                read(&d.join(&rec).join(f)) == read(&fresh.join(f)),
                "{rec}/{f} differs from its reproduction"
            );
        }
    }

    // one output byte changed in rec1
    let dn = d.join("rec1/dn.tif");
    let mut bytes = read(&dn);
    let k = bytes.len() - 3;
    bytes[k] ^= 0x40;
    std::fs::write(&dn, &bytes).unwrap();
    let o = qobm_threads("2", d, &["-q", "reproduce", "rec1/provenance.json"]);
    assert_eq!(code(&o), 1, "{}", stdout(&o));
    let all = stdout(&o) + &stderr(&o);
    assert!(all.contains("rec1/dn.tif"), "{all}");
    assert!(!all.contains("ri.tif:"), "only the changed file: {all}");
    assert!(
        d.join("rec1-reproduced-1/dn.tif").is_file(),
        "default fresh folder"
    );

    // one input file changed: rec2 is not re-run
    let stack = std::fs::read_dir(d.join("acq"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "tif") && !p.ends_with("truth_dn.tif"))
        .unwrap();
    let mut bytes = read(&stack);
    bytes.push(0);
    std::fs::write(&stack, &bytes).unwrap();
    let o = qobm_threads(
        "2",
        d,
        &["-q", "reproduce", "rec2/provenance.json", "--out", "x"],
    );
    assert_eq!(code(&o), 1, "{}", stdout(&o));
    let name = stack.file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        stderr(&o).contains(&name) && stderr(&o).contains("changed"),
        "{}",
        stderr(&o)
    );
    assert!(!d.join("x").exists(), "nothing re-run");
    std::fs::remove_file(&stack).unwrap();
    let o = qobm_threads("2", d, &["-q", "reproduce", "rec2/provenance.json"]);
    assert_eq!(code(&o), 1);
    assert!(
        stderr(&o).contains(&name) && stderr(&o).contains("cannot read"),
        "{}",
        stderr(&o)
    );
}

const SCRIPT: &str = r#"let g = grid([8, 32, 32], [0.4, 0.12, 0.12]);
let o = optics(#{ wavelength_um: 0.72, n0: 1.40, na: 0.7 });
let s = source_lobe(g, o, #{ centre_na: 0.4, width_na: 0.3 });
let t = otf3d(g, o, pair(s, 0.0), #{ pad_z: 0, cache: false });
let d = otf_apply(t, sphere(g, #{ radius_um: 1.0, dn: dn }));
save(d, `${OUT}/d.tif`);
save(deconvolve([d], [t], #{ alpha: 0.01 }), `${OUT}/sub/dn.tif`);
write_provenance(`${OUT}/provenance.json`);
"#;

#[test]
fn a_script_record_reruns_its_text_and_set_values() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    script(d, "s.rhai", SCRIPT);
    let o = qobm_threads(
        "1",
        d,
        &[
            "-q", "run", "s.rhai", "--set", "OUT=out", "--set", "dn=0.01",
        ],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    // the recorded text is what re-runs, not the file as it is now
    std::fs::write(d.join("s.rhai"), "throw \"edited\";").unwrap();
    let o = qobm_threads(
        "2",
        d,
        &["-q", "reproduce", "out/provenance.json", "--out", "a"],
    );
    assert_eq!(code(&o), 0, "{}{}", stdout(&o), stderr(&o));
    assert!(read(&d.join("out/sub/dn.tif")) == read(&d.join("a/sub/dn.tif")));

    // another recorded --set value: the re-run differs, each output named
    let p = d.join("out/provenance.json");
    let text = String::from_utf8(read(&p))
        .unwrap()
        .replace("dn=0.01", "dn=0.02");
    std::fs::write(&p, text).unwrap();
    let o = qobm_threads(
        "2",
        d,
        &["-q", "reproduce", "out/provenance.json", "--out", "b"],
    );
    assert_eq!(code(&o), 1, "{}", stdout(&o));
    assert!(
        stdout(&o).contains("b/d.tif: re-run output: expected sha256"),
        "{}",
        stdout(&o)
    );
    assert!(stdout(&o).contains("b/sub/dn.tif"), "{}", stdout(&o));

    // outputs at a path no --set names: refused, the recorded outputs untouched
    script(d, "fixed.rhai", "save(sphere(grid([4, 8, 8], [1.0, 1.0, 1.0]), #{ radius_um: 2.0, dn: 0.01 }), \"fixed/v.tif\");\nwrite_provenance(\"fixed/provenance.json\");\n");
    let o = qobm_threads("1", d, &["-q", "run", "fixed.rhai"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let before = std::fs::metadata(d.join("fixed/v.tif"))
        .unwrap()
        .modified()
        .unwrap();
    let o = qobm_threads(
        "1",
        d,
        &["-q", "reproduce", "fixed/provenance.json", "--out", "c"],
    );
    assert_eq!(code(&o), 1);
    assert!(
        stderr(&o).contains("names its output folder"),
        "{}",
        stderr(&o)
    );
    let after = std::fs::metadata(d.join("fixed/v.tif"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(before, after);

    let o = qobm_threads("1", d, &["reproduce", "s.rhai"]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("s.rhai"), "{}", stderr(&o));
}
