// Reproduces the seed's Fig. 2 (bead validation): a bead simulated by multi-slice (beam
// propagation) under the source of a scattering medium (Monte Carlo, 1 % intralipid), then
// reconstructed four ways — OBM (the raw normalised difference), 2D (stack2d), 3D Tikhonov
// (seed Eq. 17, α by GCV) and 3D TV — as one figure, columns by method and rows xy and xz
// through the centre (Fig. 2a–b); the x and z traces through the centre with the truth
// (Fig. 2c–d); the bead metrics table printed and saved.
//
//   qobm run protocols/seed_bead_validation.rhai --set out=out/seed_bead
//
// Constants (--set), defaults the seed's: radius_um 5, dn 0.048 (polystyrene 1.581 in
// Meltmount n0 1.533), wavelength_um 0.72, na 0.7; grid nz 64 × n 256 × n 256 at dz_um 0.5,
// dx_um 0.15; tissue (the scattering medium, mc_source preset) intralipid_1pct,
// max_photons; camera (true: 16-bit camera noise), photons, seed; tv_iter; out.
// Writes acq/ (the simulated acquisition), figure.png, trace_x.csv/.png, trace_z.csv/.png,
// metrics.csv, dn_<method>.tif and provenance.json.

let out = param("out", "out/seed_bead");
let nz = param("nz", 64);
let n = param("n", 256);
let dz = param("dz_um", 0.5);
let dx = param("dx_um", 0.15);
let r = param("radius_um", 5.0);
let dn_true = param("dn", 0.048);
let g = grid([nz, n, n], [dz, dx, dx]);
let o = optics(#{ wavelength_um: param("wavelength_um", 0.72), n0: param("n0", 1.533), na: param("na", 0.7) });

// the sample and the illumination: the bead, and S(u) after the scattering medium
let truth = sphere(g, #{ radius_um: r, dn: dn_true });
let s = mc_source(g, o, #{ tissue: param("tissue", "intralipid_1pct"), n: o.n0, max_photons: param("max_photons", 2000000), seed: param("seed", 1) });
let acq_dir = simulate(truth, o, #{
    out: `${out}/acq`, model: "multislice", source: s,
    camera: param("camera", true), photons: param("photons", 20000.0), seed: param("seed", 1),
});

// reconstruction, as protocols/reconstruct.rhai does it
let acq = read_acquisition(acq_dir);
let stacks = load_stacks(acq);
let diffs = [];
let otfs = [];
let otfs2d = [];
for p in acq.pairs {
    diffs.push(subtract(stacks[p.a], stacks[p.b]));                         // OBM: (a − b)/(a + b)
    otfs.push(otf3d(g, o, pair(s, p.azimuth_deg), #{ pad_z: 0 }));
    otfs2d.push(otf2d(g, o, pair(s, p.azimuth_deg)));
}
let rec = #{
    "2D": deconvolve(diffs, otfs2d, #{ method: "stack2d", slice_um: effective_slice(otfs), wavelength_um: o.wavelength_um }),
    tikhonov: deconvolve(diffs, otfs, #{ alpha: "auto" }),
    tv: deconvolve(diffs, otfs, #{ method: "tv", tv_iter: param("tv_iter", 20) }),
};

// Fig. 2a–b: columns OBM, 2D, 3D Tikhonov, 3D TV; rows xy and xz through the centre
let cols = [["OBM", diffs[0]], ["2D", rec["2D"]], ["3D Tikhonov", rec.tikhonov], ["3D TV", rec.tv]];
let xy = cols.map(|c| slice(c[1], "z", nz / 2));
let xz = cols.map(|c| slice(c[1], "y", n / 2));
figure_grid(`${out}/figure.png`, cols.map(|c| c[0]), ["xy", "xz"], [xy, xz]);

// Fig. 2c–d: traces through the centre, with the truth
let c = [(nz / 2).to_float() * dz, (n / 2).to_float() * dx, (n / 2).to_float() * dx];
let xs = [];
for i in 0..n { xs.push(i.to_float() * dx); }
let zs = [];
for k in 0..nz { zs.push(k.to_float() * dz); }
for axis in [["x", xs], ["z", zs]] {
    let a = axis[0];
    save_profile(`${out}/trace_${a}`, a, axis[1], #{
        truth: profile(truth, a, c), "2D": profile(rec["2D"], a, c),
        tikhonov: profile(rec.tikhonov, a, c), tv: profile(rec.tv, a, c),
    });
}

// the metrics table (seed Fig. 2 / Supplement 1): core Δn, widths, halo, projected path
let table = [];
for m in ["2D", "tikhonov", "tv"] {
    let b = bead_metrics(rec[m], #{ radius_um: r, dn: dn_true, truth: truth });
    b.method = m;
    table.push(b);
    save(rec[m], `${out}/dn_${m}.tif`);
    print(`${m}: core Δn ${b.core_dn} (${b.core_err_pct} %), ∫Δn dz error ${b.opl_err_pct} %, FWHM_z/true ${b.fwhm_z_ratio}, halo ${b.halo_dn}`);
}
save_table(`${out}/metrics.csv`, table);
write_provenance(`${out}/provenance.json`);
