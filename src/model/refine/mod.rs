//! Classical refinement around the networks: the coarsest level's shape
//! prior, the finest level's photometric surface sweep along the normals,
//! the surface fit of a finer level's prior to the swept surface, and the
//! free-form detail that follows the views off the fit's span.

pub mod shape_prior;
pub mod surface_detail;
pub mod surface_fit;
pub mod surface_sweep;

/// Why refinement settings cannot run on a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RefineSettingsError {
    /// A setting outside the values it can take.
    #[error("{setting} {value} is not {expected}")]
    OutOfRange {
        /// Field name.
        setting: &'static str,
        /// Given value.
        value: f64,
        /// What it must be.
        expected: &'static str,
    },
    /// The surface detail follows the sweep's surface; there is no sweep.
    #[error("surface_detail needs the surface sweep it follows (surface_sweep is not configured)")]
    DetailWithoutSweep,
    /// The depth weighting's ramp runs backwards or leaves 0…1.
    #[error("depth_weighting needs 0 ≤ zero_at < full_at ≤ 1, not {zero_at} and {full_at}")]
    DepthRamp {
        /// Depth of weight 0.
        zero_at: f32,
        /// Depth of weight 1.
        full_at: f32,
    },
    /// The fitted level is not in the hierarchy.
    #[error("surface_fit: level {level} of {levels} levels")]
    NoSuchLevel {
        /// Asked for.
        level: usize,
        /// Levels of the hierarchy.
        levels: usize,
    },
    /// The prior spans another number of points than the level.
    #[error("surface_fit: `surface_prior.mean` has {prior} points, level {level} has {vertices}")]
    PriorSize {
        /// Points of the prior.
        prior: usize,
        /// The level.
        level: usize,
        /// Its vertices.
        vertices: usize,
    },
    /// The level's vertices are not a subset of the finest level's.
    #[error("surface_fit: level {level} is not nested in the finest level")]
    NotNested {
        /// The level.
        level: usize,
    },
}

impl RefineSettingsError {
    /// `setting` at `value` is not `expected`.
    pub fn out_of_range(
        setting: &'static str,
        value: impl Into<f64>,
        expected: &'static str,
    ) -> RefineSettingsError {
        RefineSettingsError::OutOfRange {
            setting,
            value: value.into(),
            expected,
        }
    }
}
