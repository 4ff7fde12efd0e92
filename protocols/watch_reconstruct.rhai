// The watched-folder protocol: one acquisition folder ACQ -> dn.tif, ri.tif, previews and
// provenance.json in the output folder OUT. `qobm watch` sets both constants for every
// acquisition (OUT is a temporary folder it renames when the run has succeeded); by hand:
//
//   qobm run protocols/watch_reconstruct.rhai --set ACQ=qobm-demo/acq --set OUT=out/acq
//
// One primitive per step, so a lab can change any of them (method, alpha, source, outputs).

let method = param("method", "tikhonov");
let alpha = param("alpha", "auto");

let acq = read_acquisition(ACQ);          // manifest: optics, voxel size, LEDs, opposed pairs
let stacks = load_stacks(acq);            // one [z, y, x] stack per LED, camera offset removed
let grid = stacks[0].grid;
let source = acq_source(acq, grid);       // S(u) at azimuth 0: source.tif or the default lobe

let diffs = [];
let otfs = [];
for p in acq.pairs {
    diffs.push(subtract(stacks[p.a], stacks[p.b]));                       // (a - b)/(a + b)
    otfs.push(otf3d(grid, acq.optics, pair(source, p.azimuth_deg), #{ pad_z: 0 }));
}

let dn = deconvolve(diffs, otfs, #{ method: method, alpha: alpha });      // Δn, seed Eq. 17
let ri = to_ri(dn, #{ n0: acq.optics.n0, wavelength_um: acq.optics.wavelength_um });

save(dn, `${OUT}/dn.tif`);
save(ri, `${OUT}/ri.tif`);
preview(ri, `${OUT}/ri_ortho.png`);
preview(dn, `${OUT}/dn_mip.png`, #{ kind: "mip" });
write_provenance(`${OUT}/provenance.json`);
print(`${ACQ}: ${diffs.len()} pairs, Δn ${dn.shape} written to ${OUT}`);
