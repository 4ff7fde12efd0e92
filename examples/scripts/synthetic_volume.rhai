// Build a synthetic volume (a bead on a 32x64x64 grid), write it as a Fiji-ready TIFF
// stack plus PNG previews, and record what was done.
//
//   qobm run examples/scripts/synthetic_volume.rhai --set out=out/synthetic --set radius_um=2.0
//
// Outputs in `out` (default "out/synthetic"): bead.tif, bead_u16.tif, ortho.png,
// mip.png, fourier.png, provenance.json.

let out = param("out", "out/synthetic");
let radius_um = param("radius_um", 2.0);

let g = grid([32, 64, 64], [0.5, 0.1, 0.1]);          // [z, y, x], voxel in µm
let bead = sphere(g, #{ radius_um: radius_um, dn: 0.02 });

let s = stats(bead);
print(`bead: ${bead}, mean ${s.mean}, max ${s.max}`);
if (s.max - 0.02).abs() > 1e-7 { throw `the bead's index step should be 0.02, got ${s.max}`; }

save(bead, `${out}/bead.tif`);                        // 32-bit float, ImageJ hyperstack
save(scale(bead, 1e6), `${out}/bead_u16.tif`, #{ format: "u16" });
preview(bead, `${out}/ortho.png`, #{ kind: "ortho" });
preview(bead, `${out}/mip.png`, #{ kind: "mip" });
preview(bead, `${out}/fourier.png`, #{ kind: "fourier" });

note("radius_um", radius_um);
write_provenance(`${out}/provenance.json`);
