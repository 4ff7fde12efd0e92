// A weak bead through the first-Born forward model of two opposed LED pairs, then back:
// the seed's Eq. 17 (Tikhonov, α by GCV) and the exact RI conversion.
//
//   qobm run examples/scripts/forward_and_invert.rhai --set out=out/forward_and_invert

let out = param("out", "out/forward_and_invert");
let g = grid([32, 96, 96], [0.4, 0.12, 0.12]);                  // [z, y, x], µm
let o = optics(#{ wavelength_um: 0.72, n0: 1.40, na: 0.7 });
let s = source_lobe(g, o, #{ centre_na: 0.4, width_na: 0.3 });  // or mc_source(g, o, #{...})
let bead = sphere(g, #{ radius_um: 1.5, dn: 0.01 });
// pad_z: 0 puts the OTF on the stack's own z grid, as `qobm reconstruct` does: planes padded
// with zeros would be fitted as measured zeros (see BENCHMARKS "z padding")
let otfs = [0.0, 90.0].map(|az| otf3d(g, o, pair(s, az), #{ pad_z: 0 }));
let data = otfs.map(|t| otf_apply(t, bead));                    // (I1 − I2)/(I1 + I2)
let dn = deconvolve(data, otfs, #{ alpha: "auto" });
save(to_ri(dn, #{ n0: 1.40 }), `${out}/ri.tif`);
preview(dn, `${out}/dn_ortho.png`, #{ kind: "ortho" });

let peak = stats(dn).max;
print(`recovered peak Δn ${peak} (truth 0.01; Tikhonov spreads the bead along z)`);
if peak < 0.002 || peak > 0.02 { throw `peak Δn ${peak} is implausible for a 0.01 bead`; }

// Figures of merit against the truth, and the seed's Fig. 2c–d line profiles through the
// bead centre (CSV + PNG), with the TV reconstruction beside Tikhonov.
let tv = deconvolve(data, otfs, #{ method: "tv" });
for r in [["tikhonov", dn], ["tv", tv]] {
    let m = bead_metrics(r[1], #{ radius_um: 1.5, dn: 0.01, truth: bead });
    print(`${r[0]}: core Δn ${m.core_dn} (${m.core_err_pct} %), ∫Δn dz ${m.opl_err_pct} %, FWHM_z/true ${m.fwhm_z_ratio}, rel. RMSE ${m.rel_rmse}`);
}
let c = [15.5 * 0.4, 47.5 * 0.12, 47.5 * 0.12];                  // the grid centre, µm
let z = [];
for i in 0..32 { z.push(i * 0.4); }
save_profile(`${out}/profile_z`, "z", z, #{
    truth: profile(bead, "z", c), tikhonov: profile(dn, "z", c), tv: profile(tv, "z", c)
});
