//! Acquisition-folder primitives (DESIGN.md, "The acquisition folder"): `read_acquisition`,
//! `load_stacks`, `acq_source` — the first steps of a protocol that reconstructs one folder
//! primitive by primitive (see `protocols/watch_reconstruct.rhai`).
//!
//! | Rhai type | Rust type | properties |
//! |---|---|---|
//! | `Acquisition` | [`AcqRef`] | `dir`, `complete`, `optics`, `voxel_um` ([dz, dy, dx] µm), `leds` ([#{name, azimuth_deg, stack}], `stack` a path), `pairs` ([#{a, b, azimuth_deg}], LED indices 180° apart), `source` (path or `()`), `offset_adu` |

use std::path::Path;
use std::sync::Arc;

use qobm_core::acquisition::{Acquisition, MANIFEST};
use qobm_core::Grid;
use qobm_optics::Source;
use qobm_recon::pipeline::{default_source, opposed_pairs};
use rhai::{Array, Dynamic, Engine, ImmutableString, Map, FLOAT, INT};

use crate::registry::{PrimitiveSpec, Registry, RhaiResult};
use crate::values::{float_array, rust_err};
use crate::Ctx;

/// A parsed acquisition manifest as scripts hold it (cheap to clone).
pub type AcqRef = Arc<Acquisition>;

/// Registers `read_acquisition`, `load_stacks`, `acq_source` and the `Acquisition` type.
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    types(engine);

    reg.add(PrimitiveSpec::new(
        "read_acquisition",
        "read_acquisition(dir: String) -> Acquisition",
        "Reads dir/acquisition.toml (complete = true required): optics, voxel_um, leds, opposed pairs, source, offset_adu; stacks are read by load_stacks",
    ));
    let c = ctx.clone();
    engine.register_fn(
        "read_acquisition",
        move |dir: ImmutableString| -> RhaiResult<AcqRef> {
            let dir = Path::new(dir.as_str());
            let a = c
                .timed("read_acquisition", || Acquisition::read(dir))
                .map_err(|e| rust_err(&e))?;
            // A folder without an opposed pair cannot be reconstructed: say so here.
            opposed_pairs(&a).map_err(|e| rust_err(&e))?;
            record_input(&c, &dir.join(MANIFEST));
            Ok(Arc::new(a))
        },
    );

    reg.add(PrimitiveSpec::new(
        "load_stacks",
        "load_stacks(acq: Acquisition) -> [Volume]",
        "Every LED's stack in manifest order, camera offset subtracted, with the manifest's voxel size; an error if shapes differ or the folder was rewritten meanwhile",
    ));
    let c = ctx.clone();
    engine.register_fn("load_stacks", move |a: AcqRef| -> RhaiResult<Array> {
        let vols = c
            .timed("load_stacks", || a.load_all())
            .map_err(|e| rust_err(&e))?;
        for i in 0..a.leds.len() {
            if let Some(p) = a.led_path(i) {
                record_input(&c, &p);
            }
        }
        Ok(vols.into_iter().map(Dynamic::from).collect())
    });

    reg.add(PrimitiveSpec::new(
        "acq_source",
        "acq_source(acq: Acquisition, grid: Grid) -> Source",
        "S(u) for azimuth 0: the acquisition's source file (resampled to grid if needed), else the reconstruction's default lobe (0.786 NA, width 0.357 NA)",
    ));
    let c = ctx.clone();
    engine.register_fn(
        "acq_source",
        move |a: AcqRef, g: Grid| -> RhaiResult<Source> {
            match a.source_path() {
                Some(p) if p.exists() => {
                    let s = Source::read(&p, &g).map_err(|e| rust_err(&e))?;
                    record_input(&c, &p);
                    Ok(s)
                }
                _ => default_source(&g, &a.optics).map_err(|e| rust_err(&e)),
            }
        },
    );
}

fn record_input(ctx: &Ctx, path: &Path) {
    if let Err(e) = ctx.provenance().input_file(path) {
        tracing::warn!("provenance: cannot hash {}: {e}", path.display());
    }
}

fn types(engine: &mut Engine) {
    engine.register_type_with_name::<AcqRef>("Acquisition");
    engine.register_get("dir", |a: &mut AcqRef| a.dir.display().to_string());
    engine.register_get("complete", |a: &mut AcqRef| a.complete);
    engine.register_get("optics", |a: &mut AcqRef| a.optics);
    engine.register_get("voxel_um", |a: &mut AcqRef| float_array(&a.voxel_um));
    engine.register_get("offset_adu", |a: &mut AcqRef| {
        a.camera_offset_adu.unwrap_or(0.0) as FLOAT
    });
    engine.register_get("source", |a: &mut AcqRef| match a.source_path() {
        Some(p) => Dynamic::from(p.display().to_string()),
        None => Dynamic::UNIT,
    });
    engine.register_get("leds", |a: &mut AcqRef| -> Array {
        (0..a.leds.len())
            .map(|i| {
                let mut m = Map::new();
                m.insert("name".into(), a.leds[i].name.clone().into());
                m.insert(
                    "azimuth_deg".into(),
                    (a.leds[i].azimuth_deg as FLOAT).into(),
                );
                let stack = a.led_path(i).unwrap_or_default();
                m.insert("stack".into(), stack.display().to_string().into());
                Dynamic::from_map(m)
            })
            .collect()
    });
    // read_acquisition checked that at least one pair exists
    engine.register_get("pairs", |a: &mut AcqRef| -> Array {
        opposed_pairs(a)
            .unwrap_or_default()
            .into_iter()
            .map(|(i, j)| {
                let mut m = Map::new();
                m.insert("a".into(), (i as INT).into());
                m.insert("b".into(), (j as INT).into());
                m.insert(
                    "azimuth_deg".into(),
                    (a.leds[i].azimuth_deg as FLOAT).into(),
                );
                Dynamic::from_map(m)
            })
            .collect()
    });
    let show = |a: &mut AcqRef| {
        format!(
            "Acquisition({}, {} LEDs, voxel {:?} µm)",
            a.dir.display(),
            a.leds.len(),
            a.voxel_um
        )
    };
    engine.register_fn("to_string", show);
    engine.register_fn("to_debug", show);
}
