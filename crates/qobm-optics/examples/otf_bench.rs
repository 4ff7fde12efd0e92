//! OTF benchmark: fast vs reference on 32×64×64, and the fast method's cost in units of one
//! complex 3D FFT of the same size at 64×256×256 and 128×512×512.
//!
//! ```text
//! cargo run --release -p qobm-optics --example otf_bench            # full
//! cargo run --release -p qobm-optics --example otf_bench -- --quick # small sizes only
//! ```

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let quick = std::env::args().any(|a| a == "--quick");
    let sizes: Vec<[usize; 3]> = if quick {
        vec![[32, 128, 128]]
    } else {
        vec![[64, 256, 256], [128, 512, 512]]
    };
    let threads = rayon::current_num_threads();
    let rows = qobm_optics::bench::bench_otf(&sizes, Some([32, 64, 64]), 3)?;
    println!("threads: {threads}");
    print!("{}", qobm_optics::bench::bench_table(&rows));
    Ok(())
}
