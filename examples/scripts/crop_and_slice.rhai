// Cut a region of interest out of a volume and take single planes: the voxel size
// travels with the data, so every written file keeps its scale in Fiji.
//
//   qobm run examples/scripts/crop_and_slice.rhai --set out=out/crop

let out = param("out", "out/crop");

let v = sphere(grid([20, 48, 48], [0.5, 0.2, 0.2]), #{ radius_um: 3.0, dn: 0.015 });
let roi = crop(v, #{ z: [5, 15], y: [12, 36], x: [12, 36] });   // half-open index ranges
if roi.shape != [10, 24, 24] { throw `roi shape ${roi.shape}`; }

let xy = slice(roi, "z", 5);         // [1, y, x]
let xz = slice(roi, "y", 12);        // [1, z, x]: rows are z
if xz.voxel != [0.2, 0.5, 0.2] { throw `xz voxel ${xz.voxel}`; }

// the crop keeps the whole bead's central plane: same maximum as the full volume
if stats(xy).max != stats(v).max { throw "the centre plane lost the bead"; }

save(roi, `${out}/roi.tif`);
save(xy, `${out}/xy.tif`);
save(xz, `${out}/xz.tif`);
print(info(roi));
