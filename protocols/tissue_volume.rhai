// Reproduces the seed's Figs. 3e and 4 on a simulated tissue scene: a seeded Δn volume with
// a band-limited texture, axon-like fibres and cell bodies with nuclei (tissue_phantom),
// imaged by qOBM (simulate: first-Born or multi-slice by phase delay, camera noise) and
// reconstructed with stack2d (2D) and 3D Tikhonov; the Shannon entropy per depth of OBM (the
// raw normalised difference), 2D and 3D on one plot (Fig. 3e), and a depth-coded maximum
// intensity projection of the 3D volume with its depth key (Fig. 4).
//
//   qobm run protocols/tissue_volume.rhai --set out=out/tissue
//
// Constants (--set): grid nz 48 × n 192 × n 192 at dz_um 0.5, dx_um 0.15; n0 1.40,
// wavelength_um 0.72, na 0.7; the scene: cells 8, axons 12, seed 1; model (auto, born,
// multislice), photons; out. Writes acq/, dn_2d.tif, dn_3d.tif, entropy.csv/.png (columns
// obm, 2D, 3D), mip_3d.png (depth-coded MIP + depth key), ortho.png (OBM | 2D | 3D, xy
// and xz) and provenance.json.

let out = param("out", "out/tissue");
let nz = param("nz", 48);
let n = param("n", 192);
let dz = param("dz_um", 0.5);
let dx = param("dx_um", 0.15);
let g = grid([nz, n, n], [dz, dx, dx]);
let o = optics(#{ wavelength_um: param("wavelength_um", 0.72), n0: param("n0", 1.40), na: param("na", 0.7) });

let scene = tissue_phantom(g, #{ cells: param("cells", 8), axons: param("axons", 12), seed: param("seed", 1) });
save(scene, `${out}/truth_dn.tif`);
let acq_dir = simulate(scene, o, #{ out: `${out}/acq`, model: param("model", "auto"), photons: param("photons", 20000.0), seed: param("seed", 1) });

let acq = read_acquisition(acq_dir);
let stacks = load_stacks(acq);
let source = acquisition_source(acq, g);
let diffs = [];
let otfs = [];
let otfs2d = [];
for p in acq.pairs {
    diffs.push(subtract(stacks[p.a], stacks[p.b]));
    otfs.push(otf3d(g, o, pair(source, p.azimuth_deg), #{ pad_z: 0 }));
    otfs2d.push(otf2d(g, o, pair(source, p.azimuth_deg)));
}
let dn2d = deconvolve(diffs, otfs2d, #{ method: "stack2d", slice_um: effective_slice(otfs), wavelength_um: o.wavelength_um });
let dn3d = deconvolve(diffs, otfs, #{ alpha: "auto" });
save(dn2d, `${out}/dn_2d.tif`);
save(dn3d, `${out}/dn_3d.tif`);

// Fig. 3e: Shannon entropy per depth, OBM, 2D and 3D on one plot
let zs = [];
for k in 0..nz { zs.push(k.to_float() * dz); }
save_profile(`${out}/entropy`, "z", zs, #{ obm: entropy(diffs[0]), "2D": entropy(dn2d), "3D": entropy(dn3d) });

// Fig. 4: depth-coded MIP with its depth key; and the three side by side
preview(dn3d, `${out}/mip_3d.png`, #{ kind: "mip" });
let vols = [diffs[0], dn2d, dn3d];
figure_grid(`${out}/ortho.png`, ["OBM", "2D", "3D Tikhonov"], ["xy", "xz"],
    [vols.map(|v| slice(v, "z", nz / 2)), vols.map(|v| slice(v, "y", n / 2))]);
write_provenance(`${out}/provenance.json`);
print(`tissue: mean entropy OBM ${mean(entropy(diffs[0]))}, 2D ${mean(entropy(dn2d))}, 3D ${mean(entropy(dn3d))} bits`);

fn mean(a) { let s = 0.0; for v in a { s += v; } s / a.len().to_float() }
