//! The MCML photon-packet kernel (Wang, Jacques & Zheng 1995, *Comput. Methods Programs
//! Biomed.* 47:131): hop, drop, spin, boundary crossing with Fresnel reflection decided by a
//! random number, Russian roulette. Generic over a [`Tally`] so each scoring mode is
//! monomorphised: no dynamic dispatch and no allocation in the loop.

use rand_core::{RngCore, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::medium::Medium;

/// cos of ~1e-6 rad: directions closer to the z axis use the simplified spin (MCML COSZERO).
pub(crate) const COSZERO: f64 = 1.0 - 1.0e-12;
/// cos of ~π/2 − 1e-6 rad: grazing incidence is totally reflected (MCML COS90D).
pub(crate) const COS90D: f64 = 1.0e-6;
/// Russian roulette threshold weight (MCML WEIGHT).
pub const ROULETTE_THRESHOLD: f64 = 1.0e-4;
/// Russian roulette survival chance (MCML CHANCE).
pub const ROULETTE_CHANCE: f64 = 0.1;

/// The random stream of one photon batch: xoshiro256++ seeded from (seed, batch index) through
/// SplitMix64, so streams depend on the batch, never on the thread.
pub(crate) struct Rng(Xoshiro256PlusPlus);

impl Rng {
    pub fn for_batch(seed: u64, stream: u64, batch: u64) -> Rng {
        // Mix the three words (SplitMix64 finaliser) into one 64-bit seed; seed_from_u64 then
        // expands it with SplitMix64 into the 256-bit state.
        let mut h = seed ^ 0x9E37_79B9_7F4A_7C15;
        for w in [stream, batch] {
            h = splitmix(h ^ splitmix(w.wrapping_add(0xD1B5_4A32_D192_ED03)));
        }
        Rng(Xoshiro256PlusPlus::seed_from_u64(h))
    }
    /// Uniform in the open interval (0, 1) (53 random bits, never 0 or 1).
    #[inline(always)]
    pub fn uniform(&mut self) -> f64 {
        ((self.0.next_u64() >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A photon packet. Position in the medium's length unit, direction cosines, weight.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Photon {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub ux: f64,
    pub uy: f64,
    pub uz: f64,
    pub w: f64,
    /// Current layer index (1..=N inside the medium).
    pub layer: usize,
    /// Dimensionless step left over after hitting a boundary (MCML `sleft`).
    pub sleft: f64,
    pub dead: bool,
    /// Whether the packet has scattered at least once.
    pub scattered: bool,
}

impl Photon {
    pub fn new(pos: [f64; 3], dir: [f64; 3], w: f64, layer: usize) -> Photon {
        Photon {
            x: pos[0],
            y: pos[1],
            z: pos[2],
            ux: dir[0],
            uy: dir[1],
            uz: dir[2],
            w,
            layer,
            sleft: 0.0,
            dead: false,
            scattered: false,
        }
    }
}

/// What a scoring mode records. All methods default to doing nothing.
pub(crate) trait Tally {
    /// Weight `dw` deposited at the photon's position (MCML Drop).
    #[inline(always)]
    fn absorb(&mut self, _p: &Photon, _dw: f64) {}
    /// The photon left through the top surface (z = 0) into the medium above; its direction
    /// is already refracted (uz < 0). The photon is dead after this call.
    #[inline(always)]
    fn exit_top(&mut self, _p: &Photon) {}
    /// The photon left through the bottom of the last layer (uz > 0, refracted).
    #[inline(always)]
    fn exit_bottom(&mut self, _p: &Photon) {}
    /// The photon moved in a straight line from `z_from` to its current position.
    #[inline(always)]
    fn hop(&mut self, _p: &Photon, _z_from: f64, _step: f64) {}
    /// Russian roulette changed the weight from `before` to `after` (0 when killed).
    #[inline(always)]
    fn roulette(&mut self, _before: f64, _after: f64) {}
}

/// Fresnel reflectance for unpolarised light from index `n1` to `n2` at incidence cosine
/// `ca1` ≥ 0, and the cosine of the transmission angle (MCML `RFresnel`; Born & Wolf 1.5.3).
/// Total internal reflection gives r = 1.
#[inline]
pub fn fresnel(n1: f64, n2: f64, ca1: f64) -> (f64, f64) {
    if n1 == n2 {
        return (0.0, ca1);
    }
    if ca1 > COSZERO {
        let r = (n2 - n1) / (n2 + n1);
        return (r * r, ca1);
    }
    if ca1 < COS90D {
        return (1.0, 0.0);
    }
    let sa1 = (1.0 - ca1 * ca1).sqrt();
    let sa2 = n1 * sa1 / n2;
    if sa2 >= 1.0 {
        return (1.0, 0.0);
    }
    let ca2 = (1.0 - sa2 * sa2).sqrt();
    let cap = ca1 * ca2 - sa1 * sa2; // cos(a1 + a2)
    let cam = ca1 * ca2 + sa1 * sa2; // cos(a1 - a2)
    let sap = sa1 * ca2 + ca1 * sa2; // sin(a1 + a2)
    let sam = sa1 * ca2 - ca1 * sa2; // sin(a1 - a2)
                                     // r = ½ [sin²(a1−a2)/sin²(a1+a2) + tan²(a1−a2)/tan²(a1+a2)]
    let r = 0.5 * sam * sam * (cam * cam + cap * cap) / (sap * sap * cam * cam);
    (r, ca2)
}

/// Samples cos θ from the Henyey–Greenstein phase function (MCML `SpinTheta`, inverse CDF).
#[inline(always)]
pub fn hg_cos(g: f64, xi: f64) -> f64 {
    if g == 0.0 {
        2.0 * xi - 1.0
    } else {
        let t = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi);
        ((1.0 + g * g - t * t) / (2.0 * g)).clamp(-1.0, 1.0)
    }
}

/// New direction after scattering by polar cosine `cost` and azimuth drawn from `rng`
/// (MCML `Spin`).
#[inline(always)]
fn spin(p: &mut Photon, g: f64, rng: &mut Rng) {
    let cost = hg_cos(g, rng.uniform());
    let sint = (1.0 - cost * cost).sqrt();
    // Uniform azimuth ψ without trigonometry: a uniform point (a, b) in the unit disc has a
    // uniform polar angle α; (cos 2α, sin 2α) = ((a² − b²)/r², 2ab/r²) is then uniform on the
    // circle too (MCML draws ψ = 2πξ and takes cos ψ; same distribution, cheaper).
    let (cosp, sinp) = loop {
        let a = 2.0 * rng.uniform() - 1.0;
        let b = 2.0 * rng.uniform() - 1.0;
        let r2 = a * a + b * b;
        if r2 <= 1.0 && r2 > 1e-300 {
            break ((a * a - b * b) / r2, 2.0 * a * b / r2);
        }
    };
    let (ux, uy, uz) = (p.ux, p.uy, p.uz);
    if uz.abs() > COSZERO {
        p.ux = sint * cosp;
        p.uy = sint * sinp;
        p.uz = cost * uz.signum();
    } else {
        let temp = (1.0 - uz * uz).sqrt();
        p.ux = sint * (ux * uz * cosp - uy * sinp) / temp + ux * cost;
        p.uy = sint * (uy * uz * cosp + ux * sinp) / temp + uy * cost;
        p.uz = -sint * cosp * temp + uz * cost;
    }
    p.scattered = true;
}

/// Test hook: scatters a packet moving along `dir` (unit) `n` times from the same incoming
/// direction and returns the mean cosine between the incoming and new directions and the
/// largest deviation of |u| from 1.
pub fn spin_stats(dir: [f64; 3], g: f64, n: usize, seed: u64) -> (f64, f64) {
    let mut rng = Rng::for_batch(seed, 99, 0);
    let (mut s, mut dev) = (0.0, 0.0f64);
    for _ in 0..n {
        let mut p = Photon::new([0.0; 3], dir, 1.0, 1);
        spin(&mut p, g, &mut rng);
        s += p.ux * dir[0] + p.uy * dir[1] + p.uz * dir[2];
        dev = dev.max(((p.ux * p.ux + p.uy * p.uy + p.uz * p.uz).sqrt() - 1.0).abs());
    }
    (s / n as f64, dev)
}

#[inline(always)]
fn hop<T: Tally>(p: &mut Photon, s: f64, t: &mut T) {
    let z0 = p.z;
    p.x += s * p.ux;
    p.y += s * p.uy;
    p.z += s * p.uz;
    t.hop(p, z0, s);
}

/// The photon sits on a layer boundary moving up (uz < 0) or down (uz > 0): reflect or
/// transmit by comparing a random number with the Fresnel reflectance (MCML `CrossUpOrNot` /
/// `CrossDnOrNot`, statistical partial reflection).
#[inline(always)]
fn cross_or_not<T: Tally>(m: &Medium, p: &mut Photon, rng: &mut Rng, t: &mut T) {
    let up = p.uz < 0.0;
    let i = p.layer;
    let j = if up { i - 1 } else { i + 1 };
    let ni = m.layers[i].n;
    let nt = m.layers[j].n;
    let ca = p.uz.abs();
    let (r, ca2) = if ca <= COS90D {
        (1.0, 0.0)
    } else {
        fresnel(ni, nt, ca)
    };
    if rng.uniform() > r {
        // transmitted: Snell's law keeps n·sinθ, i.e. scales the transverse cosines
        let k = ni / nt;
        p.ux *= k;
        p.uy *= k;
        p.uz = if up { -ca2 } else { ca2 };
        if up && i == 1 {
            t.exit_top(p);
            p.dead = true;
        } else if !up && i == m.n_layers {
            t.exit_bottom(p);
            p.dead = true;
        } else {
            p.layer = j;
        }
    } else {
        p.uz = -p.uz;
    }
}

/// Traces one packet until it dies (escapes, or loses the roulette).
#[inline]
pub(crate) fn trace<T: Tally>(m: &Medium, p: &mut Photon, rng: &mut Rng, t: &mut T) {
    while !p.dead {
        let l = m.layers[p.layer];
        if l.clear {
            // MCML StepSizeInGlass: straight to the next boundary
            let s = if p.uz > 0.0 {
                (l.z1 - p.z) / p.uz
            } else if p.uz < 0.0 {
                (l.z0 - p.z) / p.uz
            } else {
                // travelling parallel to a clear layer: it never leaves; MCML would loop
                p.dead = true;
                t.roulette(p.w, 0.0);
                break;
            };
            hop(p, s, t);
            cross_or_not(m, p, rng, t);
        } else {
            // MCML StepSizeInTissue
            let s = if p.sleft == 0.0 {
                -rng.uniform().ln() / l.mut_
            } else {
                let s = p.sleft / l.mut_;
                p.sleft = 0.0;
                s
            };
            // MCML HitBoundary
            let db = if p.uz > 0.0 {
                (l.z1 - p.z) / p.uz
            } else if p.uz < 0.0 {
                (l.z0 - p.z) / p.uz
            } else {
                f64::INFINITY
            };
            if s > db {
                p.sleft = (s - db) * l.mut_;
                hop(p, db, t);
                cross_or_not(m, p, rng, t);
            } else {
                hop(p, s, t);
                // MCML Drop
                let dw = p.w * l.absorb_frac;
                p.w -= dw;
                t.absorb(p, dw);
                spin(p, l.g, rng);
            }
        }
        if !p.dead && p.w < m.roulette_w {
            // MCML Roulette
            if p.w == 0.0 {
                p.dead = true;
            } else if rng.uniform() < ROULETTE_CHANCE {
                let w = p.w / ROULETTE_CHANCE;
                t.roulette(p.w, w);
                p.w = w;
            } else {
                t.roulette(p.w, 0.0);
                p.w = 0.0;
                p.dead = true;
            }
        }
    }
}
