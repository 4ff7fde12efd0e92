// fft followed by ifft gives the volume back: check the round-trip error of the 3D FFT
// engine on a non-power-of-two grid and fail loudly if it exceeds the f32 bound.
//
//   qobm run examples/scripts/fft_roundtrip.rhai --set out=/tmp/fft
//
// Writes `out/spectrum.tif` (2 channels: real, imaginary, FFT order) and a Fourier preview.

let out = param("out", "out/fft_roundtrip");

let g = grid([24, 40, 60], [0.5, 0.108, 0.108]);       // 2·3·5-smooth, not powers of two
// a bead on seeded white noise: every frequency of the grid carries signal
let v = sphere(g, #{ radius_um: 1.5, dn: 0.01 }) + noise(g, #{ sigma: 0.001, seed: 1 });

let spec = fft(v);
let back = real(ifft(spec));
let err = stats(back - v).rms / stats(v).rms;           // relative RMS error
print(`fft round trip: relative rms error ${err}`);
if err > 1e-5 { throw `fft round-trip error ${err} exceeds 1e-5`; }

// Parseval: sum |F|^2 = N · sum |v|^2 (forward transform unnormalised)
let n = g.len;
let e_space = stats(v).rms * stats(v).rms * n;
let e_freq = stats(spec).rms * stats(spec).rms;         // stats of |F|
let parseval = (e_freq / e_space - 1.0).abs();
print(`Parseval relative mismatch ${parseval}`);
if parseval > 1e-4 { throw `Parseval mismatch ${parseval}`; }

save(spec, `${out}/spectrum.tif`);
preview(v, `${out}/fourier.png`, #{ kind: "fourier" });
