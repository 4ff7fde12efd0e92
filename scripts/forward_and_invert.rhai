// A weak bead through the first-Born forward model of two opposed LED pairs, then back:
// the seed's Eq. 17 (Tikhonov, α by GCV) and the exact RI conversion.
//
//   qobm run scripts/forward_and_invert.rhai --set out=out/forward_and_invert

let out = param("out", "out/forward_and_invert");
let g = grid([32, 96, 96], [0.4, 0.12, 0.12]);                  // [z, y, x], µm
let o = optics(#{ wavelength_um: 0.72, n0: 1.40, na: 0.7 });
let s = source_lobe(g, o, #{ centre_na: 0.4, width_na: 0.3 });  // or mc_source(g, o, #{...})
let bead = sphere(g, #{ radius_um: 1.5, dn: 0.01 });
let otfs = [otf3d(g, o, pair(s, 0.0)), otf3d(g, o, pair(s, 90.0))];
let data = otfs.map(|t| otf_apply(t, bead));                    // (I1 − I2)/(I1 + I2)
let dn = deconvolve(data, otfs, #{ alpha: "auto" });
save(to_ri(dn, #{ n0: 1.40 }), `${out}/ri.tif`);
preview(dn, `${out}/dn_ortho.png`, #{ kind: "ortho" });

let peak = stats(dn).max;
print(`recovered peak Δn ${peak} (truth 0.01; Tikhonov spreads the bead along z)`);
if peak < 0.002 || peak > 0.02 { throw `peak Δn ${peak} is implausible for a 0.01 bead`; }
