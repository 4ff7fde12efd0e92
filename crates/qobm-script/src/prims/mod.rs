//! Primitive modules, one per domain. **Every primitive is registered here, never around
//! the registry.**
//!
//! # How to add a primitive
//!
//! 1. In your domain's file `prims/<domain>.rs` (create it if new: `optics.rs`, `sim.rs`,
//!    `mc.rs`, `recon.rs`, ...), inside `pub fn register(engine: &mut Engine, reg: &mut
//!    Registry, ctx: &Ctx)`, describe the primitive and keep the returned spec:
//!
//!    ```ignore
//!    let spec = reg.add(
//!        PrimitiveSpec::new("blur", "blur(vol: Volume, opts?: Map) -> Volume",
//!                           "Gaussian blur of a volume (allocates the result)")
//!            .option(OptionSpec::new("sigma_um", OptType::Float, "kernel width").default(1.0).unit("µm"))
//!            .option(OptionSpec::new("mode", OptType::Choice(&["zero", "reflect"]), "edges").default("zero")),
//!    );
//!    ```
//! 2. Register the Rust function with Rhai, parsing options **only** through
//!    `spec.parse(map)` (unknown keys, types and defaults are handled there). Rhai has no
//!    optional arguments: register the overload without the map too, passing `None`:
//!
//!    ```ignore
//!    let (s, c) = (spec.clone(), ctx.clone());
//!    engine.register_fn("blur", move |v: Vol, o: Map| blur(&s, &c, v, Some(o)));
//!    let (s, c) = (spec, ctx.clone());
//!    engine.register_fn("blur", move |v: Vol| blur(&s, &c, v, None));
//!
//!    fn blur(spec: &PrimitiveSpec, ctx: &Ctx, v: Vol, o: Option<Map>) -> RhaiResult<Vol> {
//!        let o = spec.parse(o)?;
//!        let sigma = o.f64("sigma_um")?;
//!        my_kernel::blur(&v, sigma, &ctx.job()).map_err(|e| rust_err(&e))   // keep the cause chain
//!    }
//!    ```
//!    Kernels know nothing of Rhai: the closure converts, validates and forwards. Long
//!    kernels take `&ctx.job()` (progress + Ctrl-C); random ones take a `seed` option and
//!    record it with `ctx.provenance().seed(name, seed)`; files read are recorded with
//!    `ctx.provenance().input_file(path)`.
//! 3. New value types (e.g. `Source`): `engine.register_type_with_name::<Source>("Source")`
//!    plus getters, in your module. They must be `Clone + Send + Sync` and cheap to clone
//!    (Arc inside).
//! 4. A new module: add `pub mod <domain>;` below and one entry in [`MODULES`]; add your
//!    crate to `crates/qobm-script/Cargo.toml`. Nothing else.
//!
//! The test `every_registered_primitive_is_callable` (tests/registry.rs) fails if a spec
//! is registered without a function of that name, and `qobm primitives` prints them all.

use rhai::Engine;

use crate::{Ctx, Registry};

pub mod acq;
pub mod core;
pub mod hw;
pub mod mc;
pub mod metrics;
pub mod optics;
pub mod recon;
pub mod sim;

/// A module's registration function.
pub type RegisterFn = fn(&mut Engine, &mut Registry, &Ctx);

/// Every primitive module, in the order `qobm primitives` lists them.
pub const MODULES: &[(&str, RegisterFn)] = &[
    ("core", core::register),
    ("optics", optics::register),
    ("sim", sim::register),
    ("mc", mc::register),
    ("recon", recon::register),
    ("metrics", metrics::register),
    ("acq", acq::register),
    ("hw", hw::register),
];

/// Registers every module's primitives into `engine` and `reg`.
pub fn register_all(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    for (_, f) in MODULES {
        f(engine, reg, ctx);
    }
}
