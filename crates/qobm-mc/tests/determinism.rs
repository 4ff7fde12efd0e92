//! Bitwise-identical results for any thread count (RNG stream per batch, ordered reduction).

use qobm_core::progress::Job;
use qobm_mc::{run_slab, SlabOptions, Stack};

fn bits(r: &qobm_mc::SlabResult) -> Vec<u64> {
    [
        r.specular,
        r.diffuse_reflectance,
        r.absorbed,
        r.total_transmittance,
        r.unscattered_transmittance,
        r.roulette_net,
    ]
    .iter()
    .flat_map(|e| [e.mean.to_bits(), e.std_err.to_bits()])
    .collect()
}

#[test]
fn slab_is_bitwise_identical_across_thread_counts() {
    let s = Stack::parse("1.4,1,100,0.9,0.02; 1.37,0.5,80,0.8,inf", 1.0, 1.0).unwrap();
    let opts = SlabOptions {
        photons: 12_345,
        seed: 99,
        batch_size: 500,
    };
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| run_slab(&s, &opts, &Job::silent()).unwrap())
    };
    let r1 = run(1);
    for t in [2, 3] {
        assert_eq!(bits(&r1), bits(&run(t)), "{t} threads differ from 1");
    }
    // and the seed matters
    let other = run_slab(
        &s,
        &SlabOptions {
            seed: 100,
            ..opts.clone()
        },
        &Job::silent(),
    )
    .unwrap();
    assert_ne!(bits(&r1), bits(&other));
}

#[test]
fn cancellation_is_reported() {
    let s = Stack::parse("1.4,1,100,0.9,0.02", 1.0, 1.0).unwrap();
    let job = Job::silent();
    job.cancel();
    let e = run_slab(&s, &SlabOptions::default(), &job).unwrap_err();
    assert!(e.to_string().contains("cancel"), "{e}");
}
