//! Configuration of a model, stored in its bundle (`tofu_rig.config`): the
//! architecture, grids and placement, the refinement settings and how the
//! model tracks. Every part of the model reads its settings from here.

use serde::{Deserialize, Serialize};

use super::feature_net::FeatureNetConfig;
use super::v2v::V2vConfig;

/// A cubic sampling grid: `dim`³ points `spacing` apart (model world units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridConfig {
    /// Points per axis.
    pub dim: usize,
    /// Distance between points, model world units.
    pub spacing: f32,
}

/// Architecture and placement of a model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Feature net of both stages.
    pub feature_net: FeatureNetConfig,
    /// Global V2V.
    pub global_v2v: V2vConfig,
    /// Local V2V.
    pub local_v2v: V2vConfig,
    /// Global grid.
    pub global_grid: GridConfig,
    /// Global grid centre, model world units.
    pub global_centre: [f32; 3],
    /// Local grid around every vertex.
    pub local_grid: GridConfig,
    /// Metres per model world unit (the reference works in centimetres: 0.01).
    pub metres_per_unit: f64,
    /// One feature net serves both stages (its weights under `global.`).
    #[serde(default)]
    pub shared_feature_net: bool,
    /// Images are resized by this factor before the feature net.
    #[serde(default = "full_size")]
    pub input_scale: f64,
    /// The global grid is centred on the rig's capture volume instead of
    /// `global_centre`.
    #[serde(default)]
    pub global_on_capture_volume: bool,
    /// How this model tracks when asked to (its confidence thresholds are
    /// its own).
    #[serde(default)]
    pub tracking: TrackingSettings,
    /// Colour the local stage samples beside the dense features (3 channels
    /// after them): a pixel-scale cue, the dense features being bilinear
    /// upsamplings of an 8×-strided map.
    #[serde(default)]
    pub dense_colour: DenseColour,
    /// The global stage runs on this many grids (the first unrotated, the
    /// others turned by fixed random rotations) and averages the points:
    /// the net was trained on rotated grids, and its error partly depends
    /// on the rotation.
    #[serde(default = "one_grid")]
    pub global_rotations: usize,
    /// Local levels refined frame by frame, coarsest first, the finer ones
    /// only upsampled before the surface steps; `None`: every level.
    #[serde(default)]
    pub local_levels: Option<usize>,
    /// Photometric refinement of the finest level along its normals, which
    /// is otherwise only upsampled; `None` in bundles that predate it.
    #[serde(default)]
    pub surface_sweep: Option<SurfaceSweep>,
    /// A shape prior fitted to the finest surface after the sweep (the
    /// bundle's `surface_prior.*`); `None` in bundles that predate it.
    #[serde(default)]
    pub surface_fit: Option<SurfaceFit>,
    /// Passes of the sweep and the fit over the finest level, each starting
    /// where the one before ended: a sweep searches a few millimetres along
    /// the normals, so a start further off needs more than one.
    #[serde(default = "one_pass")]
    pub surface_passes: usize,
    /// Passes stop early once one moved the finest level by less than this
    /// (median over its vertices, model world units); 0 = every pass runs.
    #[serde(default)]
    pub surface_settled: f32,
    /// From the second pass on, each set's sweep minimum depths are scaled
    /// so that their median reads as this before the fit and the detail
    /// weigh them: images with less contrast than the renders the depth
    /// ramps were chosen on give shallower minima everywhere, and a fixed
    /// ramp then trusts almost nothing. The first pass, which starts from
    /// the networks, reads them as they are. `None`: never scaled.
    #[serde(default)]
    pub relative_depths: Option<f32>,
    /// Free-form detail after the last pass: the fitted surface moved along
    /// its normals where the views are sure it lies off the prior's span;
    /// `None` in bundles that predate it (the output stays in the span).
    #[serde(default)]
    pub surface_detail: Option<SurfaceDetail>,
    /// Every view resampled to one image scale at the capture volume before
    /// the feature net, instead of resized by `input_scale`; `None` in
    /// bundles that predate it.
    #[serde(default)]
    pub view_scale: Option<ViewScale>,
}

/// A fixed image scale at the capture volume, whatever the rig's focal
/// lengths, distances and image sizes: each view zoomed so that a metre at
/// the volume's centre spans `pixels_per_metre` input pixels, and cropped or
/// padded (edge pixels repeated) to `width × height` around the centre's
/// image. The network then sees a face at the size it learned, and its cost
/// does not grow with the sensor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ViewScale {
    /// Network-input pixels per metre at the capture volume's centre.
    pub pixels_per_metre: f64,
    /// Network input width, pixels.
    pub width: u32,
    /// Network input height, pixels.
    pub height: u32,
}

/// Largest global grid side (the reference's is 32): the global volume is
/// side³ points × channels × views.
pub const MAX_GLOBAL_GRID_DIM: usize = 128;
/// Largest local grid side (the reference's is 8), per vertex.
pub const MAX_LOCAL_GRID_DIM: usize = 32;
/// Most global grids averaged.
pub const MAX_GLOBAL_ROTATIONS: usize = 64;

fn one_grid() -> usize {
    1
}

fn one_pass() -> usize {
    1
}

/// Most passes of the sweep and the fit.
pub const MAX_SURFACE_PASSES: usize = 8;

/// Colour the local stage samples beside the dense features.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", from = "DenseColourField")]
pub enum DenseColour {
    /// None: the dense features alone.
    #[default]
    None,
    /// The network input's colour (ImageNet-normalised RGB).
    Raw,
    /// Local contrast: per view, the RGB (0…1) over a vertex's local grid
    /// divided by its mean over that grid, minus one, ×10. A camera's gain
    /// cancels, so the variance over views measures photo-consistency
    /// rather than how differently the cameras expose.
    Contrast,
}

impl std::str::FromStr for DenseColour {
    type Err = String;

    /// The lowercase names bundles store.
    fn from_str(text: &str) -> Result<DenseColour, String> {
        match text {
            "none" => Ok(DenseColour::None),
            "raw" => Ok(DenseColour::Raw),
            "contrast" => Ok(DenseColour::Contrast),
            _ => Err(format!("`{text}` is none of none, raw, contrast")),
        }
    }
}

impl DenseColour {
    /// Channels it appends to the dense features.
    pub fn channels(self) -> usize {
        match self {
            DenseColour::None => 0,
            DenseColour::Raw | DenseColour::Contrast => 3,
        }
    }
}

/// How bundles store [`DenseColour`]: a name, or the flag of the first
/// colour models (`true` = raw).
#[derive(Deserialize)]
#[serde(untagged)]
enum DenseColourField {
    Flag(bool),
    Name(DenseColourName),
}

#[derive(Deserialize)]
#[serde(rename_all = "lowercase")]
enum DenseColourName {
    None,
    Raw,
    Contrast,
}

impl From<DenseColourField> for DenseColour {
    fn from(field: DenseColourField) -> DenseColour {
        match field {
            DenseColourField::Flag(false) | DenseColourField::Name(DenseColourName::None) => {
                DenseColour::None
            }
            DenseColourField::Flag(true) | DenseColourField::Name(DenseColourName::Raw) => {
                DenseColour::Raw
            }
            DenseColourField::Name(DenseColourName::Contrast) => DenseColour::Contrast,
        }
    }
}

fn full_size() -> f64 {
    1.0
}

impl ModelConfig {
    /// The reference ToFu networks and grids.
    pub fn reference() -> ModelConfig {
        ModelConfig {
            feature_net: FeatureNetConfig::reference(),
            global_v2v: V2vConfig::reference_global(),
            local_v2v: V2vConfig::reference_local(),
            global_grid: GridConfig {
                dim: 32,
                spacing: 1.0,
            },
            global_centre: [0.0, 0.0, 0.5],
            local_grid: GridConfig {
                dim: 8,
                spacing: 0.25,
            },
            metres_per_unit: 0.01,
            shared_feature_net: false,
            input_scale: 1.0,
            global_on_capture_volume: false,
            tracking: TrackingSettings::default(),
            dense_colour: DenseColour::None,
            global_rotations: 1,
            local_levels: None,
            surface_sweep: None,
            surface_fit: None,
            surface_passes: 1,
            surface_settled: 0.0,
            relative_depths: None,
            surface_detail: None,
            view_scale: None,
        }
    }

    /// The lite architecture for CPUs, coarsest level of `coarse_vertices`:
    /// half-resolution input, one shared narrow feature net, a 3-level
    /// global V2V on a 32³ grid of 1 cm over the capture volume, and a 4³
    /// local grid of 0.3 cm with a 2-level local V2V; no batch norm.
    pub fn lite(coarse_vertices: usize) -> ModelConfig {
        ModelConfig {
            feature_net: FeatureNetConfig::lite(),
            global_v2v: V2vConfig::lite_global(coarse_vertices),
            local_v2v: V2vConfig::lite_local(),
            global_grid: GridConfig {
                dim: 32,
                spacing: 1.0,
            },
            global_centre: [0.0, 0.0, 0.0],
            local_grid: GridConfig {
                dim: 4,
                spacing: 0.3,
            },
            metres_per_unit: 0.01,
            shared_feature_net: true,
            input_scale: 0.5,
            global_on_capture_volume: true,
            tracking: TrackingSettings::default(),
            dense_colour: DenseColour::None,
            global_rotations: 1,
            local_levels: None,
            surface_sweep: None,
            surface_fit: None,
            surface_passes: 1,
            surface_settled: 0.0,
            relative_depths: None,
            surface_detail: None,
            view_scale: None,
        }
    }

    /// Settings a model can be built and run with, checked before anything
    /// is allocated (a bundle's configuration is input like any file):
    /// grids and rotation counts within bounds, finite positive scales.
    pub fn check(&self) -> Result<(), String> {
        let grid = |name: &str, grid: &GridConfig, max_dim: usize| {
            if !(2..=max_dim).contains(&grid.dim) {
                return Err(format!("{name}.dim {} is outside 2…{max_dim}", grid.dim));
            }
            if !(grid.spacing.is_finite() && grid.spacing > 0.0) {
                return Err(format!(
                    "{name}.spacing {} is not a positive length",
                    grid.spacing
                ));
            }
            Ok(())
        };
        grid("global_grid", &self.global_grid, MAX_GLOBAL_GRID_DIM)?;
        grid("local_grid", &self.local_grid, MAX_LOCAL_GRID_DIM)?;
        if !(1..=MAX_GLOBAL_ROTATIONS).contains(&self.global_rotations) {
            return Err(format!(
                "global_rotations {} is outside 1…{MAX_GLOBAL_ROTATIONS}",
                self.global_rotations
            ));
        }
        if !(self.input_scale.is_finite() && self.input_scale > 0.0 && self.input_scale <= 4.0) {
            return Err(format!(
                "input_scale {} is outside (0, 4]",
                self.input_scale
            ));
        }
        if !(1..=MAX_SURFACE_PASSES).contains(&self.surface_passes) {
            return Err(format!(
                "surface_passes {} is outside 1…{MAX_SURFACE_PASSES}",
                self.surface_passes
            ));
        }
        if !(self.surface_settled.is_finite() && self.surface_settled >= 0.0) {
            return Err(format!(
                "surface_settled {} is not a non-negative distance",
                self.surface_settled
            ));
        }
        if let Some(median) = self.relative_depths
            && !(median > 0.0 && median <= 1.0)
        {
            return Err(format!(
                "relative_depths {median} is not a minimum depth in (0, 1]"
            ));
        }
        if let Some(v) = self.view_scale
            && !(v.pixels_per_metre.is_finite()
                && v.pixels_per_metre > 0.0
                && (16..=4096).contains(&v.width)
                && (16..=4096).contains(&v.height))
        {
            return Err(format!(
                "view_scale {v:?} needs a positive scale and sides of 16…4096 pixels"
            ));
        }
        if !(self.metres_per_unit.is_finite() && self.metres_per_unit > 0.0) {
            return Err(format!(
                "metres_per_unit {} is not a positive length",
                self.metres_per_unit
            ));
        }
        if !self.global_centre.iter().all(|c| c.is_finite()) {
            return Err(format!(
                "global_centre {:?} is not finite",
                self.global_centre
            ));
        }
        Ok(())
    }

    /// The lite architecture with `colour` sampled by the local stage: the
    /// local V2V reads [mean, variance] of 8 features + 3 colours, and UV.
    pub fn lite_with_dense_colour(coarse_vertices: usize, colour: DenseColour) -> ModelConfig {
        let mut config = ModelConfig::lite(coarse_vertices);
        config.dense_colour = colour;
        config.local_v2v.in_channels =
            2 * (config.feature_net.out_channels + colour.channels()) + 2;
        config
    }
}

/// Settings of the sweep (model world units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SurfaceSweep {
    /// Largest offset tried on either side of the surface, model world
    /// units.
    pub half_range: f32,
    /// Offsets tried per side (2·steps + 1 in all).
    pub steps_per_side: usize,
    /// Rounds of sweep and move: one round moves a vertex part of the way
    /// (the profile's contrast is normalised around where it starts), so
    /// rounds are repeated over the same range.
    pub rounds: usize,
    /// Passes of summing each vertex's cost profile with its neighbours'
    /// before its minimum is taken.
    pub pooling_passes: usize,
    /// Spacing of the 3 × 3 patch on the tangent plane compared per offset,
    /// model world units (one pixel of the network input is ≈ 0.25 cm on
    /// the face; single samples are too noisy to place a vertex).
    pub patch_spacing: f32,
    /// A view counts for a vertex where the cosine between the normal and
    /// the direction to the camera is at least this.
    pub min_facing: f32,
}

/// Free-form detail over the fitted finest surface (model world units):
/// every vertex moved along the fitted normal towards the last pass's swept
/// surface, trusted by the depth of the sweep's minima there, the offsets
/// as smooth as `smoothness` asks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SurfaceDetail {
    /// Weight of a unit difference of offset across one mesh edge against
    /// a unit miss of a fully trusted distance: larger is smoother.
    pub smoothness: f32,
    /// How much the swept surface counts by the depth of its minima.
    pub depth_weighting: DepthWeighting,
    /// Largest offset from the fitted surface: detail the prior misses,
    /// not another surface.
    pub max_offset: f32,
}

/// How the finest surface is fitted. Distances in model units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SurfaceFit {
    /// The level the prior spans (its vertices a subset of the finest).
    pub level: usize,
    /// Points further off the fitted surface than this many standard
    /// deviations along its normal pull no harder (Huber) in the first half
    /// of the iterations and are left out in the second (the sweep's wrong
    /// surfaces are patches millimetres off, which a Huber weight still
    /// follows); `None` = plain least squares throughout.
    pub outlier_sigmas: Option<f32>,
    /// Levenberg–Marquardt iterations, each after matching every point to
    /// the fitted surface afresh.
    #[serde(default = "default_iterations")]
    pub iterations: usize,
    /// Most iterations of the fits of a set's passes after its first
    /// (0: `iterations`): their sweeps start from a fitted surface, so the
    /// swept points stand for a fitted face's vertices already and a long
    /// fit only slides them along the skin (`docs/model.md`, "Fourteenth
    /// session"). Tracked sets have
    /// [`TrackingSettings::fit_iterations`].
    #[serde(default = "default_refit_iterations")]
    pub refit_iterations: usize,
    /// How much each swept point counts by how sure the sweep was of it;
    /// `None` = all alike (bundles written before it).
    #[serde(default)]
    pub depth_weighting: Option<DepthWeighting>,
    /// Rounds of the bundle's sweep after the fit (0 = none).
    pub resweep_rounds: usize,
    /// What one swept point counts for against the prior (1 = one
    /// independent measurement with the prior's noise). The sweep's
    /// errors are shared by neighbouring points (pooled profiles, patches
    /// that overlap), so its points carry fewer independent measurements
    /// than there are points.
    #[serde(default = "unit_weight")]
    pub point_weight: f32,
}

/// A swept point's weight in the fit by the [`minimum_depth`] of its cost
/// profile: 0 up to `zero_at`, rising linearly to 1 at `full_at`; a point
/// no two views saw counts for nothing. The sweep's wrong patches are
/// mostly shallow minima (`docs/training.md`, "The finest level: a surface
/// fit").
///
/// [`minimum_depth`]: super::refine::surface_sweep::minimum_depth
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthWeighting {
    /// Depth at and below which a point counts for nothing.
    pub zero_at: f32,
    /// Depth from which a point counts fully.
    pub full_at: f32,
}

fn default_iterations() -> usize {
    8
}

fn default_refit_iterations() -> usize {
    SurfaceFit::REFIT_ITERATIONS
}

impl SurfaceFit {
    /// [`SurfaceFit::refit_iterations`] unless a bundle says otherwise:
    /// within the spread of the full 30 on the outside validation
    /// recordings, at 1.17× the sets per second (`docs/model.md`,
    /// "Fourteenth session").
    pub const REFIT_ITERATIONS: usize = 8;

    /// The iterations a fit capped at `cap` runs (0: no cap, its own
    /// [`SurfaceFit::iterations`]).
    pub fn iterations_capped_at(&self, cap: usize) -> usize {
        match cap {
            0 => self.iterations,
            cap => cap,
        }
    }
}

fn unit_weight() -> f32 {
    1.0
}

/// When to track and when to reconstruct in full.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingSettings {
    /// Local levels refined when tracking, from the coarsest refined one
    /// down; the finer ones are upsampled only. 0: no network runs on a
    /// tracked set, its surface steps alone start from the last finished
    /// surface (needs surface steps that read the sweep's minimum depths,
    /// which judge it).
    pub refined_levels: usize,
    /// Full inference after this many tracked frames (0: only when needed).
    pub keyframe_every: u32,
    /// Fall back when the tracked spread exceeds the last full frame's by
    /// this factor.
    pub max_spread_ratio: f32,
    /// Fall back when the tracked refinement moved the vertices farther
    /// than the last full frame's by this factor. A start beyond the local
    /// grid's reach moves them several times as far; on images unlike the
    /// training renders a local stage moves them about as far from any
    /// start, so a factor near 1 is noise there (`docs/temporal.md`).
    pub max_shift_ratio: f32,
    /// Fall back when the views' disagreement at the tracked points differs
    /// from the last full frame's by more than this share, either way.
    pub max_disagreement_change: f32,
    /// Fall back when the tracked surface's median sweep minimum depth
    /// ([`SurfaceConfidence`](super::tofu::SurfaceConfidence)) is below the
    /// last full frame's by more than this share: a face that jumped out
    /// from under the carried surface leaves it on shallow minima.
    pub max_depth_drop: f32,
    /// A gap in capture time longer than this is a cut, s.
    pub max_gap_s: f64,
    /// Most passes of the surface sweep and fit of a tracked set (they start
    /// from the last set's finished surface, moved as the tracked level
    /// moved); 0: the model's own [`ModelConfig::surface_passes`].
    pub surface_passes: usize,
    /// Rounds of each surface sweep of a tracked set; 0: the model's own
    /// [`SurfaceSweep::rounds`].
    pub sweep_rounds: usize,
    /// A tracked set's passes stop once one moved the mesh less than this
    /// (median, model world units); `None`: the model's own
    /// [`ModelConfig::surface_settled`]. A tracked set starts from the
    /// last finished surface, nearer than the networks put a full one.
    pub surface_settled: Option<f32>,
    /// Most iterations of each surface fit of a tracked set; 0: the
    /// model's own [`SurfaceFit::iterations`]. A tracked set's swept points
    /// stand for the vertices of a fitted surface already, so a long fit
    /// only slides them further (`docs/temporal.md`).
    pub fit_iterations: usize,
}

impl Default for TrackingSettings {
    /// One refined level and a keyframe every 10 sets: the fastest setting
    /// within 5 % of frame-by-frame v2v (aligned and in the world) in
    /// `docs/eval-temporal.md`; sweeps of 4 rounds from the carried surface,
    /// within 4 % of frame by frame on the path-traced recordings at 1.8×
    /// the speed (`docs/temporal.md`).
    fn default() -> Self {
        TrackingSettings {
            refined_levels: 1,
            keyframe_every: 10,
            max_spread_ratio: 1.2,
            max_shift_ratio: 1.5,
            max_disagreement_change: 0.1,
            max_depth_drop: 0.25,
            max_gap_s: 0.1,
            surface_passes: 0,
            sweep_rounds: 4,
            surface_settled: None,
            fit_iterations: 8,
        }
    }
}

/// Changes to a model's own [`TrackingSettings`] (unset: the model's value).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TrackingOverrides {
    /// [`TrackingSettings::refined_levels`].
    pub refined_levels: Option<usize>,
    /// [`TrackingSettings::keyframe_every`].
    pub keyframe_every: Option<u32>,
    /// [`TrackingSettings::max_spread_ratio`].
    pub max_spread_ratio: Option<f32>,
    /// [`TrackingSettings::max_shift_ratio`].
    pub max_shift_ratio: Option<f32>,
    /// [`TrackingSettings::max_disagreement_change`].
    pub max_disagreement_change: Option<f32>,
    /// [`TrackingSettings::max_depth_drop`].
    pub max_depth_drop: Option<f32>,
    /// [`TrackingSettings::max_gap_s`].
    pub max_gap_s: Option<f64>,
    /// [`TrackingSettings::surface_passes`].
    pub surface_passes: Option<usize>,
    /// [`TrackingSettings::sweep_rounds`].
    pub sweep_rounds: Option<usize>,
    /// [`TrackingSettings::surface_settled`].
    pub surface_settled: Option<f32>,
    /// [`TrackingSettings::fit_iterations`].
    pub fit_iterations: Option<usize>,
}

/// Why tracking settings cannot be used with a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackingSettingsError {
    /// More levels to refine than the model has.
    #[error("tracking refined levels {given}: the model refines at most {refinable} levels")]
    RefinedLevels {
        /// Asked for.
        given: usize,
        /// Levels the model refines.
        refinable: usize,
    },
    /// No refined level, on a model whose surface steps measure no sweep
    /// minimum depths to judge a tracked set by.
    #[error(
        "tracking with no refined level needs surface steps that measure the sweep's minimum depths (a surface sweep and a surface fit); this model has none"
    )]
    NothingToJudge,
    /// A threshold that must be a positive number.
    #[error("tracking `{setting}` must be a positive number, got {value}")]
    NotPositive {
        /// Field name.
        setting: &'static str,
        /// Given value.
        value: f64,
    },
    /// A share that must lie in 0…1.
    #[error("tracking `{setting}` must be a share from 0 to 1, got {value}")]
    NotAShare {
        /// Field name.
        setting: &'static str,
        /// Given value.
        value: f64,
    },
    /// A distance that must be finite and not negative.
    #[error("tracking `{setting}` must be a distance of 0 or more, got {value}")]
    NotADistance {
        /// Field name.
        setting: &'static str,
        /// Given value.
        value: f64,
    },
}

impl TrackingSettings {
    /// These settings with `overrides` applied, checked for a model that
    /// refines `refinable` levels and whose surface steps read the sweep's
    /// minimum depths or not (`reads_depths`).
    pub fn with_overrides(
        self,
        overrides: &TrackingOverrides,
        refinable: usize,
        reads_depths: bool,
    ) -> Result<TrackingSettings, TrackingSettingsError> {
        let positive = |setting: &'static str, value: Option<f64>, own: f64| match value {
            Some(v) if !(v.is_finite() && v > 0.0) => {
                Err(TrackingSettingsError::NotPositive { setting, value: v })
            }
            Some(v) => Ok(v),
            None => Ok(own),
        };
        let ratio = |setting, value: Option<f32>, own: f32| {
            positive(setting, value.map(f64::from), f64::from(own)).map(|v| v as f32)
        };
        let refined_levels = overrides.refined_levels.unwrap_or(self.refined_levels);
        if overrides.refined_levels.is_some() && refined_levels > refinable {
            return Err(TrackingSettingsError::RefinedLevels {
                given: refined_levels,
                refinable,
            });
        }
        if refined_levels == 0 && !reads_depths {
            return Err(TrackingSettingsError::NothingToJudge);
        }
        Ok(TrackingSettings {
            refined_levels,
            keyframe_every: overrides.keyframe_every.unwrap_or(self.keyframe_every),
            max_spread_ratio: ratio(
                "max_spread_ratio",
                overrides.max_spread_ratio,
                self.max_spread_ratio,
            )?,
            max_shift_ratio: ratio(
                "max_shift_ratio",
                overrides.max_shift_ratio,
                self.max_shift_ratio,
            )?,
            max_disagreement_change: ratio(
                "max_disagreement_change",
                overrides.max_disagreement_change,
                self.max_disagreement_change,
            )?,
            max_depth_drop: match overrides.max_depth_drop {
                Some(d) if !(0.0..=1.0).contains(&d) => {
                    return Err(TrackingSettingsError::NotAShare {
                        setting: "max_depth_drop",
                        value: f64::from(d),
                    });
                }
                Some(d) => d,
                None => self.max_depth_drop,
            },
            max_gap_s: positive("max_gap_s", overrides.max_gap_s, self.max_gap_s)?,
            surface_passes: overrides.surface_passes.unwrap_or(self.surface_passes),
            sweep_rounds: overrides.sweep_rounds.unwrap_or(self.sweep_rounds),
            fit_iterations: overrides.fit_iterations.unwrap_or(self.fit_iterations),
            surface_settled: match overrides.surface_settled {
                Some(d) if !(d.is_finite() && d >= 0.0) => {
                    return Err(TrackingSettingsError::NotADistance {
                        setting: "surface_settled",
                        value: f64::from(d),
                    });
                }
                Some(d) => Some(d),
                None => self.surface_settled,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracking_overrides_replace_only_what_is_given_and_are_checked() {
        let own = TrackingSettings::default();
        let changed = own
            .with_overrides(
                &TrackingOverrides {
                    keyframe_every: Some(3),
                    max_gap_s: Some(0.5),
                    ..TrackingOverrides::default()
                },
                2,
                true,
            )
            .unwrap();
        assert_eq!(changed.keyframe_every, 3);
        assert_eq!(changed.max_gap_s, 0.5);
        assert_eq!(changed.max_spread_ratio, own.max_spread_ratio);
        let levels = |n| TrackingOverrides {
            refined_levels: Some(n),
            ..TrackingOverrides::default()
        };
        assert_eq!(
            own.with_overrides(&levels(3), 2, true),
            Err(TrackingSettingsError::RefinedLevels {
                given: 3,
                refinable: 2
            })
        );
        assert_eq!(
            own.with_overrides(&levels(0), 2, true)
                .unwrap()
                .refined_levels,
            0,
            "the surface steps alone"
        );
        assert_eq!(
            own.with_overrides(&levels(0), 2, false),
            Err(TrackingSettingsError::NothingToJudge)
        );
        let drop = |d| TrackingOverrides {
            max_depth_drop: Some(d),
            ..TrackingOverrides::default()
        };
        assert_eq!(
            own.with_overrides(&drop(0.4), 2, false)
                .unwrap()
                .max_depth_drop,
            0.4
        );
        for bad in [-0.1, 1.5, f32::NAN] {
            assert!(own.with_overrides(&drop(bad), 2, true).is_err(), "{bad}");
        }
        let nan = TrackingOverrides {
            max_shift_ratio: Some(f32::NAN),
            ..TrackingOverrides::default()
        };
        assert!(matches!(
            own.with_overrides(&nan, 2, true),
            Err(TrackingSettingsError::NotPositive {
                setting: "max_shift_ratio",
                ..
            })
        ));
        let settled = |d| TrackingOverrides {
            surface_settled: Some(d),
            ..TrackingOverrides::default()
        };
        assert_eq!(own.surface_settled, None, "the model's own by default");
        assert_eq!(
            own.with_overrides(&settled(0.15), 2, true)
                .unwrap()
                .surface_settled,
            Some(0.15)
        );
        assert!(matches!(
            own.with_overrides(&settled(-1.0), 2, true),
            Err(TrackingSettingsError::NotADistance {
                setting: "surface_settled",
                ..
            })
        ));
    }

    #[test]
    fn tracking_settings_absent_from_older_bundles_take_the_defaults() {
        // The shipped bundle's tracking settings as it stores them.
        let older = serde_json::json!({
            "refined_levels": 1, "keyframe_every": 10, "max_spread_ratio": 1.2,
            "max_shift_ratio": 1.5, "max_disagreement_change": 0.1, "max_gap_s": 0.1,
            "surface_passes": 0, "sweep_rounds": 4, "surface_settled": 0.15
        });
        let read: TrackingSettings = serde_json::from_value(older).unwrap();
        let defaults = TrackingSettings::default();
        assert_eq!(read.max_depth_drop, defaults.max_depth_drop);
        assert_eq!(read.fit_iterations, 8);
        assert_eq!(read.surface_settled, Some(0.15));
        let fewer = TrackingOverrides {
            fit_iterations: Some(0),
            ..TrackingOverrides::default()
        };
        assert_eq!(
            read.with_overrides(&fewer, 2, true).unwrap().fit_iterations,
            0,
            "the model's fit's own"
        );
    }

    #[test]
    fn a_fit_stored_before_refits_were_capped_caps_them() {
        // The shipped bundle's surface fit as it stores it.
        let older = serde_json::json!({
            "level": 1, "outlier_sigmas": 1.0, "iterations": 30,
            "depth_weighting": {"zero_at": 0.5, "full_at": 0.8}, "resweep_rounds": 0
        });
        let read: SurfaceFit = serde_json::from_value(older).unwrap();
        assert_eq!(read.iterations, 30);
        assert_eq!(read.refit_iterations, SurfaceFit::REFIT_ITERATIONS);
        assert!(read.refit_iterations < read.iterations);
    }

    #[test]
    fn dense_colour_names_parse_as_bundles_store_them() {
        for colour in [DenseColour::None, DenseColour::Raw, DenseColour::Contrast] {
            let name = serde_json::to_string(&colour).unwrap();
            assert_eq!(name.trim_matches('"').parse::<DenseColour>(), Ok(colour));
        }
        assert!("bright".parse::<DenseColour>().is_err());
    }

    #[test]
    fn relative_depths_are_a_depth_and_absent_from_older_bundles() {
        let mut config = ModelConfig::lite(341);
        let stored = serde_json::to_value(&config).unwrap();
        let mut older = stored.clone();
        older.as_object_mut().unwrap().remove("relative_depths");
        let read: ModelConfig = serde_json::from_value(older).unwrap();
        assert_eq!(read.relative_depths, None);
        for median in [0.0, -0.2, 1.5, f32::NAN] {
            config.relative_depths = Some(median);
            assert!(config.check().is_err(), "{median}");
        }
        config.relative_depths = Some(0.58);
        assert_eq!(config.check(), Ok(()));
    }
}
