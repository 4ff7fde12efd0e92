//! Hardware primitives (qobm-hw): `acquire`, a through-focus acquisition of a plan on a rig,
//! written as an acquisition folder (DESIGN.md) with frames streamed to disk.

use std::path::{Path, PathBuf};

use qobm_hw::acquire::{acquire, dry_run};
use qobm_hw::plan::Plan;
use qobm_hw::rig::{split_sets, RigFile};
use rhai::{Array, Engine, ImmutableString, Map};

use crate::registry::{OptType, OptionSpec, PrimitiveSpec, Registry, RhaiResult};
use crate::values::{rust_err, script_err};
use crate::Ctx;

/// Registers `acquire`.
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    let spec = reg.add(
        PrimitiveSpec::new(
            "acquire",
            "acquire(rig: String, plan: String, out: String, opts?: Map) -> String",
            "Acquires the plan's through-focus stacks on the rig (sim, serial devices or a folder camera) into the acquisition folder `out` (complete = false until the last frame); returns the folder",
        )
        .option(OptionSpec::new("set", OptType::Any("Array"), "overrides [\"key.path=value\", ...] of the rig file; `plan.` prefixed keys override the plan"))
        .option(OptionSpec::new("dry_run", OptType::Bool, "only check the plan and log the moves and expected time; touch no device").default(false)),
    );
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn(
        "acquire",
        move |rig: ImmutableString, plan: ImmutableString, out: ImmutableString, m: Map| {
            run(&s, &c, &rig, &plan, &out, Some(m))
        },
    );
    let (s, c) = (spec, ctx.clone());
    engine.register_fn(
        "acquire",
        move |rig: ImmutableString, plan: ImmutableString, out: ImmutableString| {
            run(&s, &c, &rig, &plan, &out, None)
        },
    );
}

fn run(
    spec: &PrimitiveSpec,
    ctx: &Ctx,
    rig_path: &str,
    plan_path: &str,
    out: &str,
    m: Option<Map>,
) -> RhaiResult<String> {
    let o = spec.parse(m)?;
    let mut sets = Vec::new();
    for v in o.cast::<Array>("set")?.unwrap_or_default() {
        let s = v.into_immutable_string().map_err(|t| {
            script_err(format!(
                "acquire: option 'set' holds a {t}, strings \"key=value\" expected"
            ))
        })?;
        sets.push(s.to_string());
    }
    let (rig_sets, plan_sets) = split_sets(&sets);
    let rig = RigFile::load(Path::new(rig_path), &rig_sets).map_err(|e| rust_err(&e))?;
    let plan = Plan::load(Path::new(plan_path), &plan_sets).map_err(|e| rust_err(&e))?;
    {
        let mut p = ctx.provenance();
        for f in [rig_path, plan_path] {
            if let Err(e) = p.input_file(Path::new(f)) {
                tracing::warn!("provenance: cannot hash {f}: {e}");
            }
        }
        p.param("acquire.set", sets.clone().into());
    }
    if o.bool("dry_run")? {
        let d = dry_run(&rig, &plan).map_err(|e| rust_err(&e))?;
        for s in &d.steps {
            tracing::info!("{s}");
        }
        tracing::info!("dry run: {} frames, expected {:.1} s", d.frames, d.seconds);
        return Ok(out.to_string());
    }
    let out = PathBuf::from(out);
    let job = ctx.job();
    let r = ctx.timed("acquire", || {
        acquire(&rig, &plan, &out, &job).map_err(|e| rust_err(&e))
    })?;
    let mut p = ctx.provenance();
    for f in &r.fields {
        let m = f.dir.join(qobm_core::acquisition::MANIFEST);
        if let Err(e) = p.output_file(&m) {
            tracing::warn!("provenance: cannot hash {}: {e}", m.display());
        }
    }
    Ok(out.display().to_string())
}
