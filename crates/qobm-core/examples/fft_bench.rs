//! Timing driver for the 3D FFT engine, called by `benches/fft_vs_scipy.py`.
//!
//! ```text
//! cargo run --release -p qobm-core --example fft_bench -- \
//!     --shape 64x256x256 --kind c2c --threads 2 --warmup 1 --reps 5
//! ```
//!
//! `--info` prints the detected CPU features (rustfft's AVX path needs avx + fma).
//! Otherwise prints one JSON object per line: `{"shape":[z,y,x],"kind":..,"threads":..,
//! "median_ms":..,"min_ms":..,"times_ms":[..]}`. Kinds: `c2c` (in-place forward
//! [`fft::fft3`] on complex64 data; the input is restored between repetitions, untimed),
//! `r2c` ([`fft::rfft3`], allocates its `[z, y, x/2+1]` output like numpy does),
//! `r2c_into` ([`fft::rfft3_into`], reusing one output buffer),
//! `c2r` ([`fft::irfft3`] of an r2c spectrum; the clone of the spectrum it consumes
//! is excluded from the timing), `ax0`/`ax1`/`ax2` (one unnormalised pass along z/y/x),
//! `pad` ([`fft::pad`] Reflect of f32 data to the next smooth size >= 1.25x per axis),
//! `fftshift` ([`fft::fftshift`] of complex data).

use std::time::Instant;

use ndarray::Array3;
use qobm_core::fft::{self, Direction};
use qobm_core::C32;

struct Args {
    shapes: Vec<[usize; 3]>,
    kinds: Vec<String>,
    threads: usize,
    warmup: usize,
    reps: usize,
}

fn parse_shape(s: &str) -> Result<[usize; 3], String> {
    let v: Vec<usize> = s
        .split('x')
        .map(|p| {
            p.parse::<usize>()
                .map_err(|e| format!("bad shape {s:?}: {e}"))
        })
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [z, y, x] => Ok([*z, *y, *x]),
        _ => Err(format!("shape {s:?} must be ZxYxX")),
    }
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        shapes: vec![],
        kinds: vec![],
        threads: 2,
        warmup: 1,
        reps: 5,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut val = || it.next().ok_or_else(|| format!("{k} needs a value"));
        match k.as_str() {
            "--shape" => a.shapes.push(parse_shape(&val()?)?),
            "--kind" => a.kinds.push(val()?),
            "--threads" => a.threads = val()?.parse().map_err(|e| format!("--threads: {e}"))?,
            "--warmup" => a.warmup = val()?.parse().map_err(|e| format!("--warmup: {e}"))?,
            "--info" => {
                print_info();
                std::process::exit(0);
            }
            "--reps" => a.reps = val()?.parse().map_err(|e| format!("--reps: {e}"))?,
            _ => return Err(format!("unknown argument {k}")),
        }
    }
    if a.shapes.is_empty() {
        a.shapes = vec![[64, 256, 256]];
    }
    if a.kinds.is_empty() {
        a.kinds = vec!["c2c".into()];
    }
    if a.reps == 0 {
        return Err("--reps must be >= 1".into());
    }
    Ok(a)
}

/// Deterministic pseudo-random values in [-1, 1) (SplitMix64), no dependency needed.
fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 40) as f32) / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// CPU time of all threads of this process in ms (Linux /proc/self/task/*/schedstat), or
/// NaN elsewhere; with a busy machine it is a steadier measure than wall time.
fn cpu_ms() -> f64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    let mut ns = 0u64;
    for e in dir.flatten() {
        if let Ok(s) = std::fs::read_to_string(e.path().join("schedstat")) {
            ns += s
                .split_whitespace()
                .next()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0);
        }
    }
    ns as f64 * 1e-6
}

/// Wall-clock and CPU milliseconds of each timed repetition.
fn time_kind(
    kind: &str,
    sh: [usize; 3],
    warmup: usize,
    reps: usize,
) -> Result<Vec<(f64, f64)>, String> {
    let n = sh.iter().product::<usize>();
    let dim = (sh[0], sh[1], sh[2]);
    let mut times = Vec::with_capacity(reps);
    match kind {
        "c2c" => {
            let re = noise(n, 1);
            let im = noise(n, 2);
            let orig: Vec<C32> = re.iter().zip(&im).map(|(&r, &i)| C32::new(r, i)).collect();
            drop((re, im));
            let mut a = Array3::from_shape_vec(dim, orig.clone()).map_err(|e| e.to_string())?;
            for r in 0..warmup + reps {
                if let Some(s) = a.as_slice_mut() {
                    s.copy_from_slice(&orig);
                }
                let (t, c0) = (Instant::now(), cpu_ms());
                fft::fft3(&mut a, Direction::Forward);
                let dt = (t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c0);
                if r >= warmup {
                    times.push(dt);
                }
            }
        }
        "ax0" | "ax1" | "ax2" => {
            // One unnormalised 1D pass along a single axis (for profiling the passes).
            let ax = usize::from(kind.as_bytes()[2] - b'0');
            let re = noise(n, 5);
            let mut buf: Vec<C32> = re.iter().map(|&r| C32::new(r, -r)).collect();
            drop(re);
            for r in 0..warmup + reps {
                let (t, c0) = (Instant::now(), cpu_ms());
                fft::fft_axis_raw(&mut buf, sh, ax, Direction::Forward);
                let dt = (t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c0);
                // Keep the values bounded between repetitions (untimed).
                let s = 1.0 / (sh[ax] as f32).sqrt();
                buf.iter_mut().for_each(|v| *v *= s);
                if r >= warmup {
                    times.push(dt);
                }
            }
        }
        "r2c" => {
            let a = Array3::from_shape_vec(dim, noise(n, 3)).map_err(|e| e.to_string())?;
            for r in 0..warmup + reps {
                let (t, c0) = (Instant::now(), cpu_ms());
                let s = fft::rfft3(a.view());
                let dt = (t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c0);
                std::hint::black_box(&s);
                drop(s);
                if r >= warmup {
                    times.push(dt);
                }
            }
        }
        "r2c_into" => {
            let a = Array3::from_shape_vec(dim, noise(n, 3)).map_err(|e| e.to_string())?;
            let mut s = fft::rfft3(a.view());
            for r in 0..warmup + reps {
                let (t, c0) = (Instant::now(), cpu_ms());
                fft::rfft3_into(a.view(), &mut s);
                let dt = (t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c0);
                std::hint::black_box(&s);
                if r >= warmup {
                    times.push(dt);
                }
            }
        }
        "pad" => {
            // Reflect-pad to the next 2·3·5-smooth size >= 1.25x on every axis (f32).
            let a = Array3::from_shape_vec(dim, noise(n, 6)).map_err(|e| e.to_string())?;
            let to = sh.map(|v| fft::next_smooth(v + v / 4));
            for r in 0..warmup + reps {
                let (t, c0) = (Instant::now(), cpu_ms());
                let p = fft::pad(a.view(), to, fft::PadMode::Reflect);
                let dt = (t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c0);
                std::hint::black_box(&p);
                drop(p);
                if r >= warmup {
                    times.push(dt);
                }
            }
        }
        "fftshift" => {
            let a: Array3<C32> = Array3::from_shape_vec(dim, noise(n, 7))
                .map_err(|e| e.to_string())?
                .mapv(|v| C32::new(v, -v));
            for r in 0..warmup + reps {
                let (t, c0) = (Instant::now(), cpu_ms());
                let s = fft::fftshift(a.view());
                let dt = (t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c0);
                std::hint::black_box(&s);
                drop(s);
                if r >= warmup {
                    times.push(dt);
                }
            }
        }
        "c2r" => {
            let a = Array3::from_shape_vec(dim, noise(n, 4)).map_err(|e| e.to_string())?;
            let spec = fft::rfft3(a.view());
            drop(a);
            for r in 0..warmup + reps {
                let s = spec.clone();
                let (t, c0) = (Instant::now(), cpu_ms());
                let out = fft::irfft3(s, sh[2]);
                let dt = (t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c0);
                std::hint::black_box(&out);
                drop(out);
                if r >= warmup {
                    times.push(dt);
                }
            }
        }
        _ => {
            return Err(format!(
                "unknown kind {kind:?} (c2c, r2c, r2c_into, c2r, ax0, ax1, ax2, pad, fftshift)"
            ))
        }
    }
    Ok(times)
}

/// Prints the CPU features that decide rustfft's code path (its planner picks the AVX
/// kernels when avx and fma are detected at run time).
fn print_info() {
    #[cfg(target_arch = "x86_64")]
    let (avx, avx2, fma) = (
        std::arch::is_x86_feature_detected!("avx"),
        std::arch::is_x86_feature_detected!("avx2"),
        std::arch::is_x86_feature_detected!("fma"),
    );
    #[cfg(not(target_arch = "x86_64"))]
    let (avx, avx2, fma) = (false, false, false);
    println!(
        "{{\"arch\":\"{}\",\"avx\":{avx},\"avx2\":{avx2},\"fma\":{fma},\"rustfft_avx_path\":{}}}",
        std::env::consts::ARCH,
        avx && fma
    );
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

fn main() {
    let args = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("fft_bench: {e}");
            std::process::exit(2);
        }
    };
    let pool = match rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build()
    {
        Ok(p) => p,
        Err(e) => {
            eprintln!("fft_bench: thread pool: {e}");
            std::process::exit(1);
        }
    };
    for &sh in &args.shapes {
        for kind in &args.kinds {
            let res = pool.install(|| time_kind(kind, sh, args.warmup, args.reps));
            let times = match res {
                Ok(t) => t,
                Err(e) => {
                    eprintln!("fft_bench: {e}");
                    std::process::exit(1);
                }
            };
            let wall: Vec<f64> = times.iter().map(|t| t.0).collect();
            let cpu: Vec<f64> = times.iter().map(|t| t.1).collect();
            let list = |v: &[f64]| {
                v.iter()
                    .map(|t| format!("{t:.3}"))
                    .collect::<Vec<_>>()
                    .join(",")
            };
            println!(
                "{{\"shape\":[{},{},{}],\"kind\":\"{}\",\"threads\":{},\"median_ms\":{:.3},\"min_ms\":{:.3},\"cpu_median_ms\":{:.3},\"times_ms\":[{}],\"cpu_ms\":[{}]}}",
                sh[0],
                sh[1],
                sh[2],
                kind,
                args.threads,
                median(&wall),
                wall.iter().copied().fold(f64::INFINITY, f64::min),
                median(&cpu),
                list(&wall),
                list(&cpu)
            );
        }
    }
}
