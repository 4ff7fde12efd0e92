//! Slab-mode throughput and accuracy on MCML's standard slab (van de Hulst case:
//! n = 1, µa = 10, µs = 90 /cm, g = 0.75, d = 0.02 cm) and the other validation cases.
//!
//! `cargo run --release -p qobm-mc --example mc_bench -- [photons] [threads...]`
//! (`MC_CASES=0,2` selects cases by index; default all)

use qobm_core::progress::Job;
use qobm_mc::{run_slab, SlabOptions, Stack};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let photons: u64 = args
        .first()
        .and_then(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    let threads: Vec<usize> = if args.len() > 1 {
        args[1..].iter().filter_map(|a| a.parse().ok()).collect()
    } else {
        vec![1, 2]
    };
    let cases = [
        ("van de Hulst slab", "1.0,10,90,0.75,0.02", 1.0, 1.0),
        ("semi-inf n=1.5 g=0", "1.5,10,90,0,inf", 1.0, 1.0),
        ("semi-inf n=1 g=0", "1.0,10,90,0,inf", 1.0, 1.0),
        (
            "two-layer MCCL/MCML",
            "1.3,20,200,0.7,0.01; 1.4,10,200,0.9,inf",
            1.0,
            1.0,
        ),
    ];
    let only: Option<Vec<usize>> = std::env::var("MC_CASES")
        .ok()
        .map(|v| v.split(',').filter_map(|x| x.trim().parse().ok()).collect());
    for (ci, (name, spec, na, nb)) in cases.iter().enumerate() {
        if only.as_ref().is_some_and(|o| !o.contains(&ci)) {
            continue;
        }
        let s = Stack::parse(spec, *na, *nb).expect("valid case");
        for &t in &threads {
            if ci > 0 && t != threads[0] {
                continue;
            }
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .expect("pool");
            let opts = SlabOptions {
                photons,
                seed: 1,
                batch_size: 10_000,
            };
            let r = pool
                .install(|| run_slab(&s, &opts, &Job::silent()))
                .expect("run");
            println!(
                "{name:22} threads={t} photons={photons} time={:.3}s rate={:.3e}/s  Rsp={:.5} Rd={:.5}±{:.5} A={:.5}±{:.5} Tt={:.5}±{:.5} Tb={:.5}±{:.5}",
                r.seconds,
                photons as f64 / r.seconds,
                r.specular.mean,
                r.diffuse_reflectance.mean,
                r.diffuse_reflectance.std_err,
                r.absorbed.mean,
                r.absorbed.std_err,
                r.total_transmittance.mean,
                r.total_transmittance.std_err,
                r.unscattered_transmittance.mean,
                r.unscattered_transmittance.std_err
            );
        }
    }
}
