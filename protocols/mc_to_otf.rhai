// From the fibre and the tissue to the transfer functions (the seed's Sec. 3 and Fig. 1c–e):
// a Monte Carlo source S(u) for a fibre geometry in grey matter → source.tif and its picture
// beside the detection pupil → the opposed-pair Δn OTFs (0° and 90°) and their Fourier views.
//
//   qobm run protocols/mc_to_otf.rhai --set out=out/mc_to_otf
//
// Constants (--set): out; nz, n (grid [nz, n, n]), dz_um, dx_um; wavelength_um, n0, na
// (n0 defaults to grey matter's 1.37); tissue (grey_matter, white_matter, intralipid_1pct),
// fibre_core_mm, fibre_na, fibre_cant_deg, fibre_offset_mm, depth_um; max_photons, seed.
// Writes source.tif, source.png (S(u) beside the pupil), otf_<az>.tif
// (2 channels: real, imaginary), otf_fourier.png (|T| in k_x–k_y at q_z = 0 and k_x–k_z at
// q_y = 0 for both pairs), source_stats.csv and provenance.json.

let out = param("out", "out/mc_to_otf");
let nz = param("nz", 32);
let n = param("n", 128);
let g = grid([nz, n, n], [param("dz_um", 0.5), param("dx_um", 0.15), param("dx_um", 0.15)]);
let o = optics(#{ wavelength_um: param("wavelength_um", 0.72), n0: param("n0", 1.37), na: param("na", 0.7) });

// the Monte Carlo source of one LED (azimuth 0): adjoint photon transport, cached
let s = mc_source(g, o, #{
    tissue: param("tissue", "grey_matter"),
    fibre_core_mm: param("fibre_core_mm", 1.0),
    fibre_na: param("fibre_na", 0.39),
    fibre_cant_deg: param("fibre_cant_deg", 35.0),
    fibre_offset_mm: param("fibre_offset_mm", 1.5),
    depth_um: param("depth_um", 50.0),
    max_photons: param("max_photons", 2000000),
    seed: param("seed", 1),
});
save_source(s, `${out}/source.tif`);

// its picture beside the pupil P(u) = 1 for |u| <= NA/λ0 (only S inside it reaches the OTF)
let sv = source_volume(s, o);
let pupil = source_volume(source_disc(g, o, o.na), o);      // uniform over the pupil
figure_grid(`${out}/source.png`, ["S(u)", "pupil P(u)"], ["u_x–u_y (cycles/µm)"], [[sv, pupil]]);
print(`source: ${sv.meta.in_pupil} of S inside the pupil (radius ${sv.meta.pupil_radius} cycles/µm)`);
save_table(`${out}/source_stats.csv`, [#{
    in_pupil: parse_float(sv.meta.in_pupil),
    pupil_radius: parse_float(sv.meta.pupil_radius),
    centroid_ux: s.centroid[1], centroid_uy: s.centroid[0],
}]);

// the pair OTFs on the stack's own z grid, and their Fourier views
let cols = [];
let xy = [];
let xz = [];
for az in [0.0, 90.0] {
    let t = otf3d(g, o, pair(s, az), #{ pad_z: 0 });
    let tv = otf_volume(t);
    save(tv, `${out}/otf_${az}.tif`);
    let m = fftshift(abs(tv));
    cols.push(`|T| pair ${az}°`);
    xy.push(slice(m, "z", m.nz / 2));
    xz.push(slice(m, "y", m.ny / 2));
}
figure_grid(`${out}/otf_fourier.png`, cols, ["k_x–k_y, q_z = 0", "k_x–k_z, q_y = 0"], [xy, xz]);
write_provenance(`${out}/provenance.json`);
