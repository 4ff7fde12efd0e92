use qobm_core::CoreError;

/// Errors raised by qobm-recon; each carries what a user needs to find the bad input.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReconError {
    /// A NaN or ±Inf sample in an input stack.
    #[error("{source_name}: non-finite value {value} at plane z = {plane} (y = {y}, x = {x})")]
    NonFinite {
        /// The file the stack came from, or a description such as `stack 1` when unknown.
        source_name: String,
        /// z index (focus plane, 0-based).
        plane: usize,
        /// Row.
        y: usize,
        /// Column.
        x: usize,
        /// The value found.
        value: f32,
    },
    /// Two arrays that must agree in shape do not.
    #[error("shape mismatch in {context}: expected {expected:?}, got {got:?}")]
    ShapeMismatch {
        /// Where the mismatch was found, naming the offending input.
        context: String,
        /// Expected shape.
        expected: Vec<usize>,
        /// Shape found.
        got: Vec<usize>,
    },
    /// A parameter outside its allowed range.
    #[error("invalid {field} = {value}: {reason}")]
    InvalidParameter {
        /// Option name (with unit where ambiguous).
        field: &'static str,
        /// Offending value, formatted.
        value: String,
        /// What is allowed.
        reason: String,
    },
    /// `to_ri` met a scattering potential with no real refractive index (n² < 0).
    #[error(
        "scattering potential V = {value} at voxel {index:?} gives n² = {n2} < 0 (no real index)"
    )]
    NoRealIndex {
        /// Voxel `[z, y, x]`.
        index: [usize; 3],
        /// V in rad²/µm².
        value: f32,
        /// The resulting n².
        n2: f64,
    },
    /// An error from qobm-core (I/O, cancellation, ...).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// An error from qobm-optics (OTF, source).
    #[error(transparent)]
    Optics(#[from] qobm_optics::OpticsError),
    /// The acquisition cannot be reconstructed as it is (e.g. no opposed LED pair).
    #[error("{dir}: {reason}")]
    Acquisition {
        /// The acquisition folder.
        dir: String,
        /// What is missing or inconsistent.
        reason: String,
    },
}

impl ReconError {
    pub(crate) fn invalid(
        field: &'static str,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Self {
        ReconError::InvalidParameter {
            field,
            value: value.to_string(),
            reason: reason.into(),
        }
    }
    /// Whether this error is a user cancellation.
    pub fn is_cancelled(&self) -> bool {
        matches!(
            self,
            ReconError::Core(CoreError::Cancelled)
                | ReconError::Optics(qobm_optics::OpticsError::Core(CoreError::Cancelled))
        )
    }
}

/// The name under which a volume's origin is reported in errors: its `file` (or `path`)
/// metadata entry when present, else `fallback`.
pub fn source_name(meta: &std::collections::BTreeMap<String, String>, fallback: &str) -> String {
    meta.get("file")
        .or_else(|| meta.get("path"))
        .or_else(|| meta.get("source_file"))
        .cloned()
        .unwrap_or_else(|| fallback.to_string())
}
