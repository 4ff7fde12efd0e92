// Reconstruct an acquisition folder (acquisition.toml + one stack per LED, optional
// source.tif or [source] model) step by step — the same steps, in the same order, as
// `qobm reconstruct` and the `reconstruct(...)` primitive, so both give the same dn.tif bit
// for bit. Change any line to change the method (a lab's own source, another α rule, ...).
//
//   qobm run protocols/reconstruct.rhai --set acq=qobm-demo/acq --set out=out/recon --set method=tv
//
// Constants (--set): acq, out; flat (a flat-field TIFF), pad_z (planes added along z, 0 =
// the periodic model), profile_at_um ("z,y,x" µm; default the largest |Δn|); every other key
// is a `deconvolve` option, typed by its declaration (`qobm primitives deconvolve`): method
// tikhonov|tv|stack2d, alpha a number, "auto"/"gcv" or "discrepancy", alpha_rel, pad,
// tv_iter, tv_lambda, ... A misspelt key or a wrong type is an error naming the option.

let acq_dir = param("acq", "qobm-demo/acq");
let out = param("out", "out/recon");
let opts = params;                                  // the rest go to deconvolve
opts.remove("acq");
opts.remove("out");
let pad_z = opts.remove("pad_z") ?? 0;
let flat_file = opts.remove("flat");
let profile_at = opts.remove("profile_at_um");
let method = opts.method ?? "tikhonov";

let acq = read_acquisition(acq_dir);               // optics, voxel size, LEDs, opposed pairs
let stacks = load_stacks(acq);                      // [z, y, x] per LED, camera offset removed
let grid = stacks[0].grid;
let optics = acq.optics;
let sub_opts = if flat_file == () { #{} } else { #{ flat: open(flat_file) } };

let diffs = [];
for p in acq.pairs {
    diffs.push(subtract(stacks[p.a], stacks[p.b], sub_opts));        // (a − b)/(a + b)
}
let source = acquisition_source(acq, grid);        // source.tif, or mc_source of [source] model (cached), else the default lobe

let otfs = [];
for p in acq.pairs {
    otfs.push(otf3d(grid, optics, pair(source, p.azimuth_deg), #{ pad_z: pad_z }));   // Δn OTF, cached
}
if method == "stack2d" {
    // the 2D baseline: per-plane 2D OTFs, slice thickness calibrated from the 3D OTFs (seed Eq. 3)
    let otfs3d = [];
    for p in acq.pairs { otfs3d.push(otf3d(grid, optics, pair(source, p.azimuth_deg), #{ pad_z: 0 })); }
    opts.slice_um = effective_slice(otfs3d);
    opts.wavelength_um = optics.wavelength_um;
    otfs = [];
    for p in acq.pairs { otfs.push(otf2d(grid, optics, pair(source, p.azimuth_deg))); }
}

let dn = deconvolve(diffs, otfs, opts);             // Δn: Tikhonov (seed Eq. 17), TV-ADMM or stack2d
let ri = to_ri(dn, #{ n0: optics.n0, wavelength_um: optics.wavelength_um });

save(dn, `${out}/dn.tif`);
save(ri, `${out}/ri.tif`);
preview(dn, `${out}/dn_ortho.png`);
preview(dn, `${out}/dn_mip.png`, #{ kind: "mip" });
preview(dn, `${out}/dn_fourier.png`, #{ kind: "fourier" });
preview(diffs[0], `${out}/dpc_ortho.png`);

let z = [];
for k in 0..dn.nz { z.push(k.to_float() * dn.voxel[0]); }
save_profile(`${out}/entropy`, "z", z, #{ entropy_bits: entropy(dn) });            // seed Fig. 3e

let at = if profile_at == () { argmax_um(dn) } else { `${profile_at}`.split(",").map(|s| { let t = s; t.trim(); parse_float(t) }) };
let xs = [];
for i in 0..dn.nx { xs.push(i.to_float() * dn.voxel[2]); }
save_profile(`${out}/profile_x`, "x", xs, #{ dn: profile(dn, "x", at) });
save_profile(`${out}/profile_z`, "z", z, #{ dn: profile(dn, "z", at) });

note("acquisition", acq_dir);
note("alpha_used", parse_float(dn.meta.alpha));        // the α the solver used, |T|² units
write_provenance(`${out}/provenance.json`);
print(`reconstructed ${acq_dir} with ${method} (α = ${dn.meta.alpha}): Δn ${dn.shape}, written to ${out}`);
