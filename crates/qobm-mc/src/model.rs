//! A manifest's `[source] model = { tissue = ..., fibre = ... }` (DESIGN.md, "Rig, plan and
//! mosaic") → [`McSourceOptions`] → S(u) through [`mc_source`] and its cache.
//!
//! Keys of the model table (every other key is an error naming it):
//!
//! | key | value | default |
//! |---|---|---|
//! | `tissue` | a preset name ([`Tissue::PRESETS`]) or `{ n, mua_per_cm, mus_per_cm, g }` | required |
//! | `fibre` | [`Fibre`]'s fields (`core_diameter_mm`, `na`, `cant_deg`, `offset_mm`, `height_mm`), each optional | [`Fibre::default`] |
//! | `depth_um`, `fov_radius_um`, `tissue_thickness_cm`, `n_above`, `target_rel_err`, `max_photons`, `seed` | as in [`McSourceOptions`] | [`McSourceOptions::default`] |
//!
//! ```
//! let m: toml::Table = r#"
//! tissue = "grey_matter"
//! fibre = { offset_mm = 3.0 }
//! depth_um = 80.0
//! "#.parse().unwrap();
//! let o = qobm_mc::McSourceOptions::from_model(&m).unwrap();
//! assert_eq!((o.tissue.mus_per_cm, o.fibre.offset_mm, o.depth_um), (80.0, 3.0, 80.0));
//! assert_eq!(o.fibre.na, 0.39); // unset fields keep the defaults
//! let bad: toml::Table = "tissue = \"grey_matter\"\ndepth = 80.0".parse().unwrap();
//! assert!(qobm_mc::McSourceOptions::from_model(&bad).unwrap_err().to_string().contains("depth"));
//! ```

use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use serde::Deserialize;

use crate::{mc_source, Fibre, McError, McSourceOptions, McSourceResult, Result, Tissue};

#[derive(Deserialize)]
#[serde(untagged)]
enum TissueSpec {
    Preset(String),
    Custom {
        n: f64,
        mua_per_cm: f64,
        mus_per_cm: f64,
        g: f64,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelSpec {
    tissue: TissueSpec,
    #[serde(default)]
    fibre: Option<Fibre>,
    depth_um: Option<f64>,
    fov_radius_um: Option<f64>,
    tissue_thickness_cm: Option<f64>,
    n_above: Option<f64>,
    target_rel_err: Option<f64>,
    max_photons: Option<u64>,
    seed: Option<u64>,
}

impl McSourceOptions {
    /// The options a manifest's `[source] model` table describes (see the [module
    /// docs](crate::model)); unset keys keep [`McSourceOptions::default`]. An unknown key,
    /// an unknown tissue preset or a value of the wrong type is an error naming it.
    pub fn from_model(model: &toml::Table) -> Result<McSourceOptions> {
        let spec: ModelSpec =
            toml::Value::Table(model.clone())
                .try_into()
                .map_err(|e: toml::de::Error| {
                    McError::invalid("source.model", model.to_string().trim(), e.to_string())
                })?;
        let d = McSourceOptions::default();
        let tissue = match spec.tissue {
            TissueSpec::Preset(name) => Tissue::preset(&name)?,
            TissueSpec::Custom {
                n,
                mua_per_cm,
                mus_per_cm,
                g,
            } => Tissue::custom(n, mua_per_cm, mus_per_cm, g)?,
        };
        Ok(McSourceOptions {
            tissue,
            fibre: spec.fibre.unwrap_or(d.fibre.clone()),
            depth_um: spec.depth_um.unwrap_or(d.depth_um),
            fov_radius_um: spec.fov_radius_um.unwrap_or(d.fov_radius_um),
            tissue_thickness_cm: spec.tissue_thickness_cm.unwrap_or(d.tissue_thickness_cm),
            n_above: spec.n_above.unwrap_or(d.n_above),
            target_rel_err: spec.target_rel_err.unwrap_or(d.target_rel_err),
            max_photons: spec.max_photons.unwrap_or(d.max_photons),
            seed: spec.seed.unwrap_or(d.seed),
            ..d
        })
    }
}

/// S(u) for azimuth 0 from a manifest's `[source] model` on `grid`'s lateral frequency grid:
/// [`McSourceOptions::from_model`] then [`mc_source`] (cached; progress and cancellation
/// through `job`).
pub fn model_source(
    model: &toml::Table,
    grid: &Grid,
    optics: &Optics,
    job: &Job,
) -> Result<McSourceResult> {
    let o = McSourceOptions::from_model(model)?;
    mc_source(&o, grid, optics, job)
}
