//! `protocols/reconstruct.rhai`, built from the primitives one step per line, and
//! `qobm reconstruct` (the pipeline in one call) write bitwise-identical `dn.tif` on the same
//! acquisition — Tikhonov with α by GCV, and TV — and the result is a bead, not zeros.

mod common;
use common::*;

#[test]
fn protocol_and_cli_give_the_same_dn_tif() {
    let tmp = tempfile::tempdir().unwrap();
    let acq = tmp.path().join("acq");
    simulate("weak-bead", &acq, &[]);
    let protocol = repo_root().join("protocols/reconstruct.rhai");
    for (method, extra) in [("tikhonov", &[][..]), ("tv", &["--tv-iter", "6"][..])] {
        let cli = tmp.path().join(format!("cli_{method}"));
        let (a, c) = (acq.display().to_string(), cli.display().to_string());
        let mut args = vec!["-q", "reconstruct", &a, "--out", &c, "--method", method];
        args.extend_from_slice(extra);
        ok(&qobm(&args), &format!("qobm reconstruct --method {method}"));

        let prot = tmp.path().join(format!("protocol_{method}"));
        let mut sets = vec![
            ("acq", a.clone()),
            ("out", prot.display().to_string()),
            ("method", method.to_string()),
        ];
        if method == "tv" {
            sets.push(("tv_iter", "6".into()));
        }
        ok(
            &run_script(&protocol, &sets),
            &format!("reconstruct.rhai {method}"),
        );

        let (x, y) = (
            std::fs::read(cli.join("dn.tif")).unwrap(),
            std::fs::read(prot.join("dn.tif")).unwrap(),
        );
        assert!(
            x == y,
            "{method}: dn.tif differs between the CLI and the protocol"
        );
        // and it is the bead (3 µm, Δn 0.01 at the grid centre), reconstructed
        let dn = qobm_core::tiff::read_volume(&prot.join("dn.tif")).unwrap();
        let [nz, ny, nx] = dn.shape();
        let centre = dn.view()[[nz / 2, ny / 2, nx / 2]];
        let corner = dn.view()[[nz / 2, 2, 2]];
        assert!(
            centre > 0.004 && centre < 0.02 && corner.abs() < 0.3 * centre,
            "{method}: Δn at the centre {centre}, at a corner {corner}"
        );
        for f in [
            "ri.tif",
            "dn_ortho.png",
            "entropy.csv",
            "profile_x.csv",
            "provenance.json",
        ] {
            assert!(
                prot.join(f).is_file(),
                "{method}: the protocol wrote no {f}"
            );
        }
        // the profiles pass through the same voxel in both (the largest |Δn|)
        assert_eq!(
            std::fs::read_to_string(cli.join("profile_x.csv")).unwrap(),
            std::fs::read_to_string(prot.join("profile_x.csv")).unwrap(),
            "{method}: profile_x.csv"
        );
    }
    let t = std::fs::read(tmp.path().join("protocol_tikhonov/dn.tif")).unwrap();
    let v = std::fs::read(tmp.path().join("protocol_tv/dn.tif")).unwrap();
    assert!(
        t != v,
        "Tikhonov and TV gave the same bytes: the method was not passed on"
    );
}
