// Reconstruct an acquisition folder (acquisition.toml + one stack per LED, optional
// source.tif): opposed pairs subtracted, OTFs built (or read from the OTF cache),
// deconvolved, and dn.tif, ri.tif, previews, entropy.csv, provenance.json written.
//
//   qobm run protocols/reconstruct.rhai --set acq=qobm-demo/acq --set out=out/recon --set method=tv
//
// Every other --set key is a `reconstruct` option, typed by its declaration
// (`qobm primitives reconstruct`): alpha is a number (--set alpha=0.01), "auto"/"gcv" or
// "discrepancy"; alpha_rel a number; method tikhonov|tv|stack2d; tv_iter >= 1; ...
// A misspelt key or a wrong type is an error naming the option.

let acq = param("acq", "qobm-demo/acq");
let out = param("out", "out/recon");
let opts = params;
opts.remove("acq");
opts.remove("out");

let dn = reconstruct(acq, out, opts);
let method = if "method" in opts { opts.method } else { "tikhonov" };
print(`reconstructed ${acq} with ${method}: Δn volume ${dn.shape}, written to ${out}`);
