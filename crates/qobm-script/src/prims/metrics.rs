//! Figures of merit (qobm-recon's metrics): `bead_metrics`, `profile`, `save_profile`,
//! `entropy`.

use rhai::{Array, Dynamic, Engine, ImmutableString, Map};

use crate::registry::{OptType, OptionSpec, PrimitiveSpec, Registry, RhaiResult};
use crate::values::{rust_err, script_err, Vol};
use crate::Ctx;
use qobm_recon::metrics::{self, Bead};

/// A finite number as a float, anything else (an undefined width, no truth) as `()`.
fn num(v: f64) -> Dynamic {
    if v.is_finite() {
        Dynamic::from_float(v)
    } else {
        Dynamic::UNIT
    }
}

/// The numbers of a script array (integers converted); another element is an error
/// `<who>: <what> holds a <type>, not a number`.
fn numbers(who: &str, what: &str, a: &Array) -> RhaiResult<Vec<f64>> {
    a.iter()
        .map(|v| v.as_float().or_else(|_| v.as_int().map(|i| i as f64)))
        .collect::<Result<_, _>>()
        .map_err(|t| script_err(format!("{who}: {what} holds a {t}, not a number")))
}

fn floats(v: &[f64]) -> Array {
    v.iter().map(|x| Dynamic::from_float(*x)).collect()
}

/// Registers the metrics primitives.
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    let spec = reg.add(
        PrimitiveSpec::new(
            "bead_metrics",
            "bead_metrics(x: Volume, opts: Map) -> Map",
            "a bead's figures (seed Fig. 2): core Δn (within R/2) and its error %, FWHM_x, FWHM_z and FWHM_z/true, halo, projected path ∫Δn dz over the central disc and its error %, xy centre/edge, rel. RMSE against truth; () where undefined",
        )
        .option(OptionSpec::new("radius_um", OptType::Float, "bead radius").required().unit("µm").gt(0.0))
        .option(OptionSpec::new("dn", OptType::Float, "the bead's true Δn").required())
        .option(OptionSpec::new("center_um", OptType::Vec3, "bead centre [z, y, x] µm from voxel 0 (default: the grid centre)").unit("µm"))
        .option(OptionSpec::new("truth", OptType::Any("Volume"), "true Δn on the same grid (for rel_rmse)")),
    );
    engine.register_fn("bead_metrics", move |x: Vol, m: Map| -> RhaiResult<Map> {
        let o = spec.parse(Some(m))?;
        let g = *x.grid();
        let center_um = o
            .vec3("center_um")
            .unwrap_or_else(|| qobm_sim::phantom::center_of(&g));
        let bead = Bead {
            center_um,
            radius_um: o.f64("radius_um")?,
            dn: o.f64("dn")?,
        };
        let truth = o.cast::<Vol>("truth")?;
        let m = metrics::bead_metrics(x.view(), &g, &bead, truth.as_ref().map(|t| t.view()))
            .map_err(|e| rust_err(&e))?;
        let mut out = Map::new();
        for (k, v) in [
            ("rel_rmse", m.rel_rmse),
            ("core_dn", m.core_dn),
            ("core_err_pct", m.core_err_pct),
            ("fwhm_x_um", m.fwhm_x_um),
            ("fwhm_z_um", m.fwhm_z_um),
            ("fwhm_z_ratio", m.fwhm_z_ratio),
            ("halo_dn", m.halo_dn),
            ("opl_um", m.opl_um),
            ("opl_err_pct", m.opl_err_pct),
            ("centre_edge", m.centre_edge),
        ] {
            out.insert(k.into(), num(v));
        }
        Ok(out)
    });

    reg.add(PrimitiveSpec::new(
        "profile",
        "profile(x: Volume, axis: \"x\"|\"y\"|\"z\", at_um: [float; 3]) -> [float]",
        "the line of x along an axis through the voxel nearest at_um ([z, y, x] µm from voxel 0; a point outside the grid is an error)",
    ));
    engine.register_fn(
        "profile",
        |x: Vol, axis: ImmutableString, at: Array| -> RhaiResult<Array> {
            let at = numbers("profile", "at_um", &at)?;
            let at = <[f64; 3]>::try_from(at).map_err(|v| {
                script_err(format!(
                    "profile: at_um needs [z, y, x], got {} numbers",
                    v.len()
                ))
            })?;
            let lp = metrics::line_profiles(x.view(), x.grid(), at).map_err(|e| rust_err(&e))?;
            let [z, _, xx] = lp.voxel;
            let line: Vec<f64> = match axis.as_str() {
                "x" => lp.along_x,
                "z" => lp.along_z,
                "y" => x
                    .view()
                    .slice(ndarray::s![z, .., xx])
                    .iter()
                    .map(|v| *v as f64)
                    .collect(),
                other => {
                    return Err(script_err(format!(
                        "profile: axis {other:?}: expected \"x\", \"y\" or \"z\""
                    )))
                }
            };
            Ok(floats(&line))
        },
    );

    reg.add(PrimitiveSpec::new(
        "save_profile",
        "save_profile(path_stem: String, axis: String, pos_um: [float], series: Map) -> [String]",
        "writes <path_stem>.csv (<axis>_um, then one column per series, in the map's key order) and <path_stem>.png (legend with the names); returns both paths",
    ));
    engine.register_fn(
        "save_profile",
        |stem: ImmutableString,
         axis: ImmutableString,
         pos: Array,
         series: Map|
         -> RhaiResult<Array> {
            let pos = numbers("save_profile", "pos_um", &pos)?;
            let mut vals = Vec::with_capacity(series.len());
            for (k, v) in &series {
                let a = v.clone().into_array().map_err(|t| {
                    script_err(format!("save_profile: series {k:?} is a {t}, not an array"))
                })?;
                vals.push((
                    k.to_string(),
                    numbers("save_profile", &format!("series {k:?}"), &a)?,
                ));
            }
            let named: Vec<(&str, &[f64])> = vals
                .iter()
                .map(|(k, v)| (k.as_str(), v.as_slice()))
                .collect();
            let files =
                metrics::write_profile(std::path::Path::new(stem.as_str()), &axis, &pos, &named)
                    .map_err(|e| rust_err(&e))?;
            Ok(files
                .iter()
                .map(|p| Dynamic::from(p.display().to_string()))
                .collect())
        },
    );

    reg.add(PrimitiveSpec::new(
        "entropy",
        "entropy(x: Volume) -> [float]",
        "Shannon entropy (bits) of each z plane, 256-bin histogram over the whole volume's range (seed Fig. 3e)",
    ));
    engine.register_fn("entropy", |x: Vol| -> Array {
        floats(&metrics::entropy_per_plane(x.view(), 256))
    });

    reg.add(PrimitiveSpec::new(
        "argmax_um",
        "argmax_um(x: Volume) -> [float; 3]",
        "position [z, y, x] µm from voxel 0 of the voxel of largest |x| (the first in [z, y, x] order on ties): where the reconstruction's line profiles pass by default",
    ));
    reg.add(PrimitiveSpec::new(
        "save_table",
        "save_table(path: String, rows: [Map])",
        "writes a CSV table: the first row's keys as header (sorted, as script maps keep them), one line per row map (numbers, strings, () as empty); every row must have the same keys",
    ));
    let c = ctx.clone();
    engine.register_fn(
        "save_table",
        move |path: ImmutableString, rows: Array| -> RhaiResult<()> {
            let p = std::path::Path::new(path.as_str());
            let text = table_csv(rows)?;
            if let Some(d) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(d)
                    .map_err(|e| script_err(format!("save_table: {}: {e}", d.display())))?;
            }
            qobm_core::atomic::write_bytes(p, text.as_bytes())
                .map_err(|e| script_err(format!("save_table: {}: {e}", p.display())))?;
            if let Err(e) = c.provenance().output_file(p) {
                tracing::warn!("provenance: cannot hash {}: {e}", p.display());
            }
            Ok(())
        },
    );

    engine.register_fn("argmax_um", |x: Vol| -> Array {
        floats(
            &x.grid()
                .voxel_um_at(qobm_recon::pipeline::largest_abs_voxel(x.view())),
        )
    });
}

/// The CSV text of a table of row maps (header from the first row's keys).
fn table_csv(rows: Array) -> RhaiResult<String> {
    let mut maps = Vec::with_capacity(rows.len());
    for (i, r) in rows.into_iter().enumerate() {
        let t = r.type_name();
        maps.push(
            r.try_cast::<Map>()
                .ok_or_else(|| script_err(format!("save_table: rows[{i}] is {t}, not a map")))?,
        );
    }
    let Some(first) = maps.first() else {
        return Err(script_err("save_table: no rows"));
    };
    let keys: Vec<String> = first.keys().map(|k| k.to_string()).collect();
    let cell = |v: &Dynamic| -> String {
        if v.is_unit() {
            String::new()
        } else if let Ok(f) = v.as_float() {
            format!("{f:e}")
        } else {
            v.to_string().replace([',', '\n'], " ")
        }
    };
    let mut out = keys.join(",") + "\n";
    for (i, m) in maps.iter().enumerate() {
        let mine: Vec<String> = m.keys().map(|k| k.to_string()).collect();
        if mine != keys {
            return Err(script_err(format!(
                "save_table: rows[{i}] has keys {mine:?}, rows[0] has {keys:?}"
            )));
        }
        let line: Vec<String> = m.values().map(cell).collect();
        out += &(line.join(",") + "\n");
    }
    Ok(out)
}
