// Reconstruct an acquisition folder (acquisition.toml + one stack per LED, optional
// source.tif): opposed pairs subtracted, OTFs built (or read from the OTF cache),
// deconvolved, and dn.tif, ri.tif, previews, entropy.csv, provenance.json written.
//
//   qobm run protocols/reconstruct.rhai --set acq=qobm-demo/acq --set out=out/recon --set method=tikhonov

let acq = param("acq", "qobm-demo/acq");
let out = param("out", "out/recon");
let method = param("method", "tikhonov");
let alpha = param("alpha", "auto");

let dn = reconstruct(acq, out, #{ method: method, alpha: alpha });
print(`reconstructed ${acq} with ${method}: Δn volume ${dn.shape}, written to ${out}`);
