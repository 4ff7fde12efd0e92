//! `qobm cluster` on one machine: a 3 × 2 mosaic of simulated fields planned and run with
//! `run-local`; every field image equals a standalone `qobm reconstruct --format ome-zarr`
//! of that field (read back with zarrs and with zarr-python); a worker SIGKILLed midway is
//! resumed from its journal without redoing verified blocks; bad input is refused.

mod cli_cluster_util;
#[path = "../../qobm-core/tests/pyenv/mod.rs"]
mod pyenv;

use cli_cluster_util::*;
use qobm_cluster::state::Event;
use std::path::Path;
use std::process::{Command, Stdio};

#[test]
fn run_local_equals_standalone_reconstructions_and_resumes_after_sigkill() {
    let tmp = tempfile::tempdir().unwrap();
    let m = mosaic(tmp.path());
    let a = tmp.path().join("a.zarr");
    ok(&plan(&m, &a, &[]), "plan a");
    ok(
        &q(&[
            "-q",
            "cluster",
            "run-local",
            &a.display().to_string(),
            "--jobs",
            "2",
        ]),
        "run-local a",
    );
    let st: serde_json::Value = serde_json::from_str(&ok(
        &q(&["cluster", "status", &a.display().to_string(), "--json"]),
        "status",
    ))
    .unwrap();
    assert_eq!(st["totals"]["done"], 6, "{st}");
    assert_eq!(st["totals"]["fields_done"], 6, "{st}");
    let text = ok(
        &q(&["cluster", "status", &a.display().to_string()]),
        "status",
    );
    assert!(text.contains("6 tasks: 6 done"), "{text}");

    // Every field equals a standalone reconstruction with the plan's flags.
    let p = qobm_cluster::plan::read_plan(&a).unwrap();
    let py = pyenv::python("zarr, numpy");
    for (i, f) in p.fields.iter().enumerate() {
        let out = tmp.path().join(format!("standalone-{i}"));
        let mut args = vec![
            "-q".to_string(),
            "reconstruct".into(),
            f.dir.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--format".into(),
            "ome-zarr".into(),
        ];
        args.extend(p.recon_args.iter().cloned());
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        ok(&q(&args), "standalone reconstruct");
        let image = qobm_cluster::task::field_path(&a, &f.name);
        let (s1, v1) = qobm_cluster::task::read_level0(&image).unwrap();
        let (s2, v2) = qobm_cluster::task::read_level0(&out.join("dn.zarr")).unwrap();
        assert_eq!(s1, vec![8, 256, 256]);
        assert_eq!(s1, s2);
        assert!(
            bits(&v1) == bits(&v2),
            "{}: differs from the standalone dn.zarr",
            f.name
        );
        assert!(v1.iter().any(|&x| x != 0.0) && v1.iter().all(|x| x.is_finite()));
        if i == 0 {
            // zarr-python reads the same voxels from the cluster store.
            let raw = tmp.path().join("py.f32");
            let code = format!(
                "import zarr, numpy\na = zarr.open_group({:?}, mode='r')['0'][...]\n\
                 assert a.shape == (8, 256, 256), a.shape\nopen({:?}, 'wb').write(a.astype('<f4').tobytes())",
                image.display().to_string(),
                raw.display().to_string()
            );
            let o = Command::new(&py).args(["-c", &code]).output().unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let b = std::fs::read(&raw).unwrap();
            let pv: Vec<u32> = b
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            assert!(pv == bits(&v1), "zarr-python reads other voxels");
        }
    }

    // Stitching. The sim rig's stage is exact (15 µm = 100 voxels a step): a pair the
    // registration accepts must agree with the stage within a voxel (it measures the
    // reconstructions, whose noise differs field to field), and where one field alone
    // covers the mosaic (rows and columns 0..100 are field 0's only) the mosaic is that field.
    let ss = a.display().to_string();
    let sj: serde_json::Value = serde_json::from_str(&ok(
        &q(&["-q", "cluster", "stitch", &ss, "--json"]),
        "stitch",
    ))
    .unwrap();
    assert_eq!(sj["shape"], serde_json::json!([8, 356, 456]), "{sj}");
    assert_eq!(sj["uncovered_voxels"], 0, "{sj}");
    let pairs = sj["pairs"].as_array().unwrap();
    assert!(pairs.len() >= 7, "neighbouring pairs registered: {sj}");
    let mut accepted = 0;
    for pr in pairs {
        let off: Vec<f64> = (0..2)
            .map(|k| {
                pr["measured_vox"][k].as_f64().unwrap() - pr["nominal_vox"][k].as_f64().unwrap()
            })
            .collect();
        eprintln!(
            "stitch pair {} – {}: {off:?} voxels off the stage, confidence {:.2}, {}",
            pr["a"],
            pr["b"],
            pr["confidence"].as_f64().unwrap(),
            pr["status"]
        );
        if pr["status"] == "accepted" {
            accepted += 1;
            assert!(
                off.iter().all(|d| d.abs() < 1.0),
                "an accepted registration is off the exact stage: {pr}"
            );
        }
    }
    assert!(
        2 * accepted >= pairs.len(),
        "fewer than half the pairs registered: {sj}"
    );
    for (i, f) in p.fields.iter().enumerate() {
        for k in 0..2 {
            let d = (sj["positions_um"][i][k].as_f64().unwrap() - f.stage_um[1 - k])
                / f.voxel_um[1 + k];
            assert!(
                d.abs() < 1.0,
                "field {} placed {d} voxels off the exact stage: {sj}",
                f.name
            );
        }
    }
    let (ms, mv) = qobm_cluster::task::read_level0(&a.join("mosaic")).unwrap();
    assert_eq!(ms, vec![8, 356, 456]);
    let (_, f0) =
        qobm_cluster::task::read_level0(&qobm_cluster::task::field_path(&a, &p.fields[0].name))
            .unwrap();
    let (mut num, mut den) = (0f64, 0f64);
    for z in 0..8 {
        for y in 0..100 {
            for x in 0..100 {
                let m = mv[(z * 356 + y) * 456 + x] as f64;
                let f = f0[(z * 256 + y) * 256 + x] as f64;
                num += (m - f).powi(2);
                den += f * f;
            }
        }
    }
    let rel = (num / den).sqrt();
    assert!(
        rel < 1e-2,
        "mosaic vs field 0 where it alone covers: relative L2 {rel:.2e}"
    );
    eprintln!("stitch: mosaic vs field 0 (its own region) relative L2 {rel:.2e}");

    // The same mosaic in 2 tasks of 3 fields; the worker of task 0 SIGKILLed midway.
    let b = tmp.path().join("b.zarr");
    ok(&plan(&m, &b, &["--fields-per-task", "3"]), "plan b");
    let bs = b.display().to_string();
    let rl = Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(["-q", "cluster", "run-local", &bs, "--jobs", "1"])
        .env("RUST_LOG", "error")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let names = fields(&b);
    let task0: Vec<String> = names[..3].to_vec();
    wait_for(120, "a journaled block of task 0", || {
        task0.iter().any(|n| journal_blocks(&b, n) >= 1)
    });
    let pid = events(&b, 0)
        .iter()
        .find_map(|e| match e {
            Event::Started { pid, .. } => Some(*pid),
            _ => None,
        })
        .expect("task 0 started");
    // SAFETY: kill(2) of the worker's pid, which run-local has not reaped yet.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0);
    let o = rl.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(1),
        "a killed worker fails run-local: {e}"
    );
    assert!(e.contains("1 of 2 tasks failed: [0]"), "{e}");
    // The other task went on.
    assert!(matches!(events(&b, 1).last(), Some(Event::Done { .. })));
    let st = ok(&q(&["cluster", "status", &bs]), "status after the kill");
    assert!(
        st.contains("2 tasks: 1 done, 0 running, 1 started") && st.contains("started"),
        "without a queue the killed task shows as started: {st}"
    );
    let before = field_states(&b, &task0);
    assert!(
        before
            .iter()
            .any(|(_, s)| matches!(s, Some(Some(k)) if *k >= 1) || matches!(s, Some(None))),
        "{before:?}"
    );
    let n0 = events(&b, 0).len();
    ok(
        &q(&["-q", "cluster", "run-local", &bs, "--jobs", "2"]),
        "run-local b again",
    );
    let ev = events(&b, 0);
    assert_restart_reused(&ev[n0..], &before);
    assert!(matches!(ev.last(), Some(Event::Done { .. })));
    // Task 1 was done: its restart only checked its images.
    let ev1 = events(&b, 1);
    assert_eq!(
        ev1.iter()
            .filter(|e| matches!(e, Event::FieldDone { .. }))
            .count(),
        3
    );
    assert_eq!(
        ev1.iter()
            .filter(|e| matches!(e, Event::FieldSkipped { .. }))
            .count(),
        3
    );
    assert_same_fields(&a, &b);
}

#[test]
fn bad_input_is_refused_naming_what_is_wrong() {
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let s = tmp.path().join("s.zarr");
    let e = fails(&plan(&empty, &s, &[]), "plan without mosaic.toml");
    assert!(
        e.contains("mosaic.toml") && e.contains("cannot read"),
        "{e}"
    );
    assert!(!s.exists());

    // A mosaic whose second field's folder is missing (two fields: one real, one not).
    let m = tmp.path().join("m");
    std::fs::create_dir_all(&m).unwrap();
    let rig = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/rigs/sim.toml");
    let plan_file = tmp.path().join("p.toml");
    std::fs::write(
        &plan_file,
        "format = \"qobm-plan/1\"\nleds = [\"a\", \"c\"]\nframes = 1\nsettle_ms = 0\n[z]\nstart_um = 0.0\nstep_um = 0.5\nplanes = 4\n\
         [[xy]]\nx_um = 0.0\ny_um = 0.0\n[[xy]]\nx_um = 5.0\ny_um = 0.0\n",
    )
    .unwrap();
    ok(
        &q(&[
            "-q",
            "acquire",
            "--rig",
            &rig.display().to_string(),
            "--plan",
            &plan_file.display().to_string(),
            "--out",
            &m.display().to_string(),
            "--set",
            "sample.scale=1.0",
            "--set",
            "camera.real_time=false",
        ]),
        "acquire",
    );
    std::fs::rename(m.join("x+5.0_y+0.0"), tmp.path().join("moved")).unwrap();
    let e = fails(&plan(&m, &s, &[]), "plan with a missing field folder");
    assert!(
        e.contains("mosaic.toml")
            && e.contains("field 1 (\"x+5.0_y+0.0\")")
            && e.contains("does not exist"),
        "{e}"
    );
    std::fs::rename(tmp.path().join("moved"), m.join("x+5.0_y+0.0")).unwrap();

    // A store of another plan is refused, saying what differs; the same plan is accepted.
    ok(&plan(&m, &s, &[]), "plan");
    let again = ok(&plan(&m, &s, &[]), "the same plan again");
    assert!(again.contains("already planned"), "{again}");
    let e = fails(&plan(&m, &s, &["--threads", "2"]), "another plan");
    assert!(e.contains("another plan") && e.contains("threads"), "{e}");
    let ss = s.display().to_string();
    let e = fails(
        &q(&["cluster", "run-task", "--store", &ss, "--task", "2"]),
        "task out of range",
    );
    assert!(
        e.contains("task 2 is out of range") && e.contains("2 tasks"),
        "{e}"
    );
    let e = fails(
        &Command::new(env!("CARGO_BIN_EXE_qobm"))
            .args(["cluster", "run-task", "--store", &ss])
            .env_remove("SLURM_ARRAY_TASK_ID")
            .output()
            .unwrap(),
        "no task",
    );
    assert!(
        e.contains("--task") && e.contains("SLURM_ARRAY_TASK_ID"),
        "{e}"
    );
    let e = fails(
        &q(&["cluster", "status", &empty.display().to_string()]),
        "status of a non-store",
    );
    assert!(e.contains("not a qobm cluster store"), "{e}");
    let st = ok(&q(&["cluster", "status", &ss]), "status");
    assert!(
        st.contains("2 tasks: 0 done") && st.contains("2 remaining"),
        "{st}"
    );
}

#[test]
fn a_protocol_plan_puts_each_fields_protocol_output_in_the_store() {
    let tmp = tempfile::tempdir().unwrap();
    let m = mosaic(tmp.path());
    let proto = tmp.path().join("reconstruct.rhai");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../protocols/reconstruct.rhai"),
        &proto,
    )
    .unwrap();
    let (ps, s) = (proto.display().to_string(), tmp.path().join("p.zarr"));
    let ss = s.display().to_string();
    let extra = ["--protocol", ps.as_str(), "--set", "alpha_rel=0.05"];
    ok(&plan(&m, &s, &extra), "plan with a protocol");
    ok(
        &q(&["-q", "cluster", "run-local", &ss, "--jobs", "2"]),
        "run-local of the protocol plan",
    );
    let st = ok(&q(&["cluster", "status", &ss]), "status");
    assert!(st.contains("6 tasks: 6 done"), "{st}");
    // protocols/reconstruct.rhai is `qobm reconstruct` step by step: every field image is a
    // standalone (untiled) reconstruction's dn.tif, read with the TIFF reader.
    let p = qobm_cluster::plan::read_plan(&s).unwrap();
    for (i, f) in p.fields.iter().enumerate() {
        let out = tmp.path().join(format!("standalone-{i}"));
        let (d, o) = (f.dir.display().to_string(), out.display().to_string());
        ok(
            &q(&["-q", "reconstruct", &d, "--out", &o, "--alpha-rel", "0.05"]),
            "standalone reconstruct",
        );
        let want = qobm_core::tiff::read_volume(&out.join("dn.tif")).unwrap();
        let (shape, got) =
            qobm_cluster::task::read_level0(&qobm_cluster::task::field_path(&s, &f.name)).unwrap();
        assert_eq!(shape, vec![8, 256, 256]);
        let want: Vec<f32> = want.view().iter().copied().collect();
        assert!(
            bits(&got) == bits(&want),
            "{}: the store's image is not the protocol's dn.tif",
            f.name
        );
    }
    assert!(
        !s.join("tasks")
            .join("work")
            .join(&p.fields[0].name)
            .exists(),
        "the work folder is removed once the field is in the store"
    );

    // acq and out are the task's; a protocol changed after planning is refused; a failing
    // protocol fails its task naming the protocol and the field.
    let e = fails(
        &plan(
            &m,
            &tmp.path().join("x.zarr"),
            &["--protocol", &ps, "--set", "out=/tmp/x"],
        ),
        "--set out",
    );
    assert!(e.contains("each task sets acq"), "{e}");
    let bad = tmp.path().join("bad.rhai");
    std::fs::write(&bad, "let x = 1;\n").unwrap();
    let (bs, b) = (bad.display().to_string(), tmp.path().join("b.zarr"));
    ok(
        &plan(&m, &b, &["--protocol", &bs]),
        "plan with a script that saves nothing",
    );
    let b_s = b.display().to_string();
    let e = fails(
        &q(&["cluster", "run-task", "--store", &b_s, "--task", "0"]),
        "no dn.tif",
    );
    assert!(e.contains("bad.rhai") && e.contains("wrote no"), "{e}");
    std::fs::write(&bad, "throw \"no such field\";\n").unwrap();
    let e = fails(
        &q(&["cluster", "run-task", "--store", &b_s, "--task", "1"]),
        "changed",
    );
    assert!(e.contains("changed since the plan"), "{e}");
}
