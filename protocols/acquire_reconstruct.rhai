// Acquire a through-focus stack on a rig, then reconstruct it (Tikhonov, seed Eq. 17) and
// write dn.tif, ri.tif, previews (orthogonal slices, MIP, |FFT|), entropy.csv and
// provenance.json.
//
//   qobm run protocols/acquire_reconstruct.rhai --set rig=examples/rigs/sim.toml \
//       --set plan=examples/plans/bead.toml --set out=out/bead
//
// `scale` and `planes` shrink the sim rig's sample and the stack (CI uses them);
// `overrides` passes more rig/plan keys ("key=value;key=value", plan keys prefixed `plan.`).

let rig = param("rig", "examples/rigs/sim.toml");
let plan = param("plan", "examples/plans/bead.toml");
let out = param("out", "out/acquire_reconstruct");
let planes = param("planes", "");
let overrides = param("overrides", "");

let sets = [];
if `${planes}` != "" { sets.push(`plan.z.planes=${planes}`); }
for s in `${overrides}`.split(";") { if s != "" { sets.push(s); } }

let acq = acquire(rig, plan, `${out}/acq`, #{ set: sets });
print(`acquired ${acq}`);
let dn = reconstruct(acq, `${out}/recon`, #{ method: "tikhonov", alpha: "auto" });
print(`reconstructed: dn volume ${dn.shape}, written to ${out}/recon`);
