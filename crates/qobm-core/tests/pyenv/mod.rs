//! The Python the independent-reader tests run (tifffile, numpy, zarr): `$QOBM_TIFFFILE_PYTHON`
//! if set, else the git-ignored venv `crates/qobm-core/tests/fixtures/.venv`. A missing or
//! incomplete venv is created here (`python3 -m venv`, `pip install tifffile numpy zarr`, what
//! `.ci/run` also does), so the tests never skip: they run, or fail saying what is missing.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;
use std::sync::Mutex;

/// The packages the cross-checks import.
const PACKAGES: [&str; 3] = ["tifffile", "numpy", "zarr"];

static BOOTSTRAP: Mutex<()> = Mutex::new(());

fn imports(py: &PathBuf, modules: &str) -> bool {
    Command::new(py)
        .args(["-c", &format!("import {modules}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

fn venv_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("qobm-core/tests/fixtures/.venv")
}

/// A Python that imports `modules` (comma-separated, e.g. `"tifffile, numpy"`); creates the
/// fixtures venv when needed; panics with the reason when that is impossible.
pub fn python(modules: &str) -> PathBuf {
    if let Some(p) = std::env::var_os("QOBM_TIFFFILE_PYTHON").map(PathBuf::from) {
        assert!(
            imports(&p, modules),
            "QOBM_TIFFFILE_PYTHON={} cannot import {modules}",
            p.display()
        );
        return p;
    }
    let dir = venv_dir();
    let py = dir.join("bin/python");
    let _guard = BOOTSTRAP.lock().unwrap_or_else(|e| e.into_inner());
    if imports(&py, modules) {
        return py;
    }
    eprintln!(
        "creating {} with {PACKAGES:?} for the cross-checks",
        dir.display()
    );
    if !py.exists() {
        let st = Command::new("python3")
            .arg("-m")
            .arg("venv")
            .arg(&dir)
            .status();
        assert!(
            st.map(|s| s.success()).unwrap_or(false),
            "cannot create the venv {} with `python3 -m venv` (on Debian: apt-get install python3-venv, or run ./.ci/run)",
            dir.display()
        );
    }
    let st = Command::new(&py)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .args(PACKAGES)
        .status();
    assert!(
        st.map(|s| s.success()).unwrap_or(false) && imports(&py, modules),
        "pip could not install {PACKAGES:?} into {} (network? run ./.ci/run)",
        dir.display()
    );
    py
}
