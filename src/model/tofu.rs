//! The whole ToFu reconstruction of one frame set: per-view features, the
//! global stage (coarsest level, optionally averaged over rotated grids and
//! fitted by a shape prior), then per level upsampling and local
//! refinement, and a final unrefined upsampling to the finest level, as the
//! reference's two test scripts do one after the other; then, when the
//! bundle configures them, the finest level's surface sweep and surface fit.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::bundle::ModelBundle;
use super::config::{DenseColour, ModelConfig, SurfaceDetail, SurfaceSweep, TrackingSettings};
use super::feature_net::FeatureNet;
use super::global::{GlobalStage, random_rotation};
use super::local::LocalStage;
use super::preprocess::unnormalized_rgb;
use super::refine::shape_prior::ShapePrior;
use super::refine::surface_fit::FinestFit;
use super::refine::surface_sweep::{Swept, scale_to_median};
use super::sampler::view_disagreement;
use super::upsample::Upsampler;
use super::v2v::V2v;
use super::view_image::ViewImage;
use crate::mesh::Connectivity;
use crate::mesh::closest::NearSurface;
use crate::mesh::hierarchy::MeshHierarchy;
use crate::rig::Rig;

/// A built model.
pub struct Tofu {
    global_features: FeatureNet,
    /// `None` when both stages share the global feature net.
    dense_features: Option<FeatureNet>,
    global: GlobalStage,
    local: LocalStage,
    upsampler: Upsampler,
    levels: usize,
    /// `None` when the hierarchy's levels are not nested.
    tracking: Option<TrackingIndices>,
    /// The colour appended to the dense features.
    dense_colour: DenseColour,
    /// Rotations of the global grid averaged besides the unrotated one.
    global_rotations: Vec<Tensor>,
    /// Local levels refined frame by frame ([`ModelConfig::local_levels`]).
    local_levels: usize,
    /// Fitted to the global stage's points, when the bundle has one.
    shape_prior: Option<ShapePrior>,
    /// Moves the finest level onto photo-consistency, when configured.
    surface_sweep: Option<SurfaceSweep>,
    /// Fits a prior to the swept finest surface, when configured.
    surface_fit: Option<FinestFit>,
    /// Most passes of the sweep and the fit.
    surface_passes: usize,
    /// A pass that moved the finest level less than this (median, world
    /// units) is the last.
    surface_settled: f32,
    /// The median the sweep's minimum depths are scaled to from the second
    /// pass on ([`ModelConfig::relative_depths`]).
    relative_depths: Option<f32>,
    /// Moves the fitted finest level off the prior's span where the views
    /// are sure, when configured.
    surface_detail: Option<SurfaceDetail>,
    /// The finest level's triangles (for its normals) and neighbours.
    finest_mesh: Connectivity,
    /// Its closest-point index.
    finest_surface: NearSurface,
}

impl Tofu {
    /// Builds the networks of a bundle on `device`.
    pub fn new(bundle: &ModelBundle, device: &Device) -> Result<Tofu> {
        let global_vb = VarBuilder::from_tensors(bundle.global.clone(), DType::F32, device);
        let dense_vb = VarBuilder::from_tensors(bundle.dense.clone(), DType::F32, device);
        let mut tofu = Tofu::from_weights(
            &bundle.config,
            &bundle.hierarchy,
            global_vb,
            dense_vb,
            device,
        )?;
        tofu.shape_prior = bundle.shape_prior.clone();
        tofu = tofu.with_packed_networks(device.is_cpu())?;
        tofu.surface_fit = match (&bundle.config.surface_fit, &bundle.surface_prior) {
            (Some(settings), Some(prior)) => Some(
                FinestFit::new(*settings, prior.clone(), &bundle.hierarchy)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))?,
            ),
            _ => None,
        };
        Ok(tofu)
    }

    /// The model with its feature and V2V networks on packed weights for the
    /// CPU inference kernels (what [`Tofu::new`] builds on the CPU), or on
    /// candle's path (`packed` false: training, comparisons).
    pub fn with_packed_networks(self, packed: bool) -> Result<Tofu> {
        Ok(Tofu {
            global_features: self.global_features.with_packing(packed)?,
            dense_features: match &self.dense_features {
                Some(net) => Some(net.with_packing(packed)?),
                None => None,
            },
            global: self.global.with_packed_net(packed)?,
            local: self.local.with_packed_net(packed)?,
            ..self
        })
    }

    /// Builds the networks from weights under reference names: the global
    /// model's (`feature_net.model.*`, `sparse_point_net.global_net.*`) and
    /// the dense model's (`densify_net.local_net.*`, and its own
    /// `feature_net.model.*` unless the feature net is shared). A trainer
    /// passes builders over its variables.
    pub fn from_weights(
        config: &ModelConfig,
        hierarchy: &MeshHierarchy,
        global_vb: VarBuilder,
        dense_vb: VarBuilder,
        device: &Device,
    ) -> Result<Tofu> {
        let levels = hierarchy.levels.len();
        let coarsest = hierarchy.levels.last().map_or(0, |l| l.vertex_count);
        if levels < 2 || coarsest != config.global_v2v.out_channels {
            candle_core::bail!(
                "the hierarchy's coarsest level has {coarsest} vertices and {levels} levels; the global network predicts {} points",
                config.global_v2v.out_channels
            );
        }
        let global_net = V2v::new(
            &config.global_v2v,
            global_vb.pp("sparse_point_net.global_net"),
        )?;
        let local_net = V2v::new(&config.local_v2v, dense_vb.pp("densify_net.local_net"))?;
        let dense_features = if config.shared_feature_net {
            None
        } else {
            Some(FeatureNet::new(
                &config.feature_net,
                dense_vb.pp("feature_net.model"),
            )?)
        };
        Ok(Tofu {
            global_features: FeatureNet::new(
                &config.feature_net,
                global_vb.pp("feature_net.model"),
            )?,
            dense_features,
            global: GlobalStage::new(
                global_net,
                config.global_centre,
                config.global_grid.dim,
                config.global_grid.spacing,
                device,
            )?,
            local: LocalStage::new(
                local_net,
                hierarchy,
                &config.local_grid,
                config.dense_colour,
                device,
            )?,
            upsampler: Upsampler::new(hierarchy, device)?,
            levels,
            tracking: TrackingIndices::new(hierarchy, device)?,
            dense_colour: config.dense_colour,
            global_rotations: fixed_rotations(config.global_rotations.saturating_sub(1), device)?,
            local_levels: config.local_levels.unwrap_or(usize::MAX),
            shape_prior: None,
            surface_sweep: config.surface_sweep,
            surface_fit: None,
            surface_passes: config.surface_passes.max(1),
            surface_settled: config.surface_settled,
            relative_depths: config.relative_depths,
            surface_detail: config.surface_detail,
            finest_mesh: Connectivity::new(
                hierarchy.levels[0].vertex_count,
                &hierarchy.levels[0].faces,
            ),
            finest_surface: NearSurface::new(
                hierarchy.levels[0].vertex_count,
                &hierarchy.levels[0].faces,
            ),
        })
    }

    /// The networks of a bundle on `device`, the global grid placed for `rig`
    /// ([`Tofu::place_on_rig`]).
    pub fn for_rig(bundle: &ModelBundle, rig: &Rig, device: &Device) -> Result<Tofu> {
        let mut tofu = Tofu::new(bundle, device)?;
        tofu.place_on_rig(&bundle.config, rig)?;
        Ok(tofu)
    }

    /// Centres the global grid on `rig`'s capture volume when `config` says
    /// so (`global_on_capture_volume`); otherwise it stays at the config's
    /// centre.
    pub fn place_on_rig(&mut self, config: &ModelConfig, rig: &Rig) -> Result<()> {
        if !config.global_on_capture_volume {
            return Ok(());
        }
        let centre = rig.capture_volume.centre_in_world() / config.metres_per_unit;
        self.centre_global_grid([centre.x as f32, centre.y as f32, centre.z as f32])
    }

    /// Moves the global grid to `centre` (model world units), e.g. the
    /// rig's capture volume.
    pub fn centre_global_grid(&mut self, centre: [f32; 3]) -> Result<()> {
        self.global = self.global.recentred(centre)?;
        Ok(())
    }

    /// Per-view features of both stages (the same net's when shared).
    pub fn features(&self, inputs: &Tensor) -> Result<(Tensor, Tensor)> {
        let _span = tracing::debug_span!("feature_nets").entered();
        let global = self.global_features.forward(inputs)?;
        let dense = match &self.dense_features {
            Some(net) => net.forward(inputs)?,
            None => global.clone(),
        };
        Ok((global, self.with_colour(dense, inputs)?))
    }

    /// Per-view features of the local stage alone.
    fn dense_features(&self, inputs: &Tensor) -> Result<Tensor> {
        let _span = tracing::debug_span!("feature_nets").entered();
        let net = self
            .dense_features
            .as_ref()
            .unwrap_or(&self.global_features);
        self.with_colour(net.forward(inputs)?, inputs)
    }

    /// `dense` (V, F, H, W) with the input colour appended when the model
    /// samples it: the network input itself, or for contrast its RGB in
    /// 0…1 (the ImageNet normalisation undone, so ratios mean something).
    fn with_colour(&self, dense: Tensor, inputs: &Tensor) -> Result<Tensor> {
        match self.dense_colour {
            DenseColour::None => Ok(dense),
            DenseColour::Raw => Tensor::cat(&[&dense, inputs], 1),
            DenseColour::Contrast => Tensor::cat(&[&dense, &unnormalized_rgb(inputs)?], 1),
        }
    }

    /// The global stage.
    pub fn global(&self) -> &GlobalStage {
        &self.global
    }

    /// The local stage.
    pub fn local(&self) -> &LocalStage {
        &self.local
    }

    /// The upsampling between levels.
    pub fn upsampler(&self) -> &Upsampler {
        &self.upsampler
    }

    /// Triangles of the finest level.
    pub fn finest_faces(&self) -> &[[u32; 3]] {
        self.finest_mesh.faces()
    }

    /// Levels of the hierarchy.
    pub fn levels(&self) -> usize {
        self.levels
    }

    /// Reconstructs one frame set: `inputs` (V, 3, H, W) network inputs and
    /// `projections` (V, 3, 4) `K·[R|t]` in model world units. Returns the
    /// points of every level (index = level, 0 finest), model world units.
    /// The local levels refined are the bundle's
    /// ([`ModelConfig::local_levels`]).
    pub fn reconstruct(&self, inputs: &Tensor, projections: &Tensor) -> Result<Reconstruction> {
        self.reconstruct_starting(inputs, projections, None, self.local_levels)
    }

    /// [`Tofu::reconstruct`] with every local level refined, whatever the
    /// bundle's `local_levels`: a tracker's whole-network set, since the
    /// tracked sets after it are judged against its first refined level.
    pub fn reconstruct_every_level(
        &self,
        inputs: &Tensor,
        projections: &Tensor,
    ) -> Result<Reconstruction> {
        self.reconstruct_starting(inputs, projections, None, usize::MAX)
    }

    /// [`Tofu::reconstruct`] with the sweep, fit and detail started from
    /// `finest` (N₀, 3) instead of the networks' finest level: an
    /// evaluation that starts them at the true mesh measures what they do
    /// on their own. The networks' levels are computed and kept as usual.
    pub fn reconstruct_from_finest(
        &self,
        inputs: &Tensor,
        projections: &Tensor,
        finest: &Tensor,
    ) -> Result<Reconstruction> {
        self.reconstruct_starting(inputs, projections, Some(finest), self.local_levels)
    }

    fn reconstruct_starting(
        &self,
        inputs: &Tensor,
        projections: &Tensor,
        finest: Option<&Tensor>,
        local_levels: usize,
    ) -> Result<Reconstruction> {
        let (features, dense_features) = self.features(inputs)?;
        let coarsest = self.coarsest_points(&features, projections)?;
        let coarsest_level = self.levels - 1;
        let below = coarsest_level - 1;
        let up = self.upsampler.upsample(&coarsest, below)?;
        let mut reconstruction =
            self.descend(Some(&dense_features), projections, up, below, local_levels)?;
        reconstruction.levels.push(coarsest);
        let networks = match finest {
            Some(finest) if finest.dims() != reconstruction.levels[0].dims() => {
                return Err(candle_core::Error::Msg(format!(
                    "a finest level of shape {:?} cannot start the surface steps of one of {:?}",
                    finest.dims(),
                    reconstruction.levels[0].dims()
                )));
            }
            Some(finest) => Some(std::mem::replace(
                &mut reconstruction.levels[0],
                finest.clone(),
            )),
            None => None,
        };
        let steps = SurfaceSteps {
            passes: self.surface_passes,
            sweep_rounds: 0,
            settled: self.surface_settled,
            fit_iterations: 0,
            refit_iterations: self
                .surface_fit
                .as_ref()
                .map_or(0, |fit| fit.settings.refit_iterations),
        };
        self.finish_finest(inputs, projections, &mut reconstruction, &steps)?;
        if let Some(networks) = networks {
            // The networks' own finest level, not the start it was replaced by.
            reconstruction.finest_before_sweep = Some(networks);
        }
        Ok(reconstruction)
    }

    /// The coarsest level from global features: the global stage's points
    /// averaged over its grids ([`ModelConfig::global_rotations`]), then the
    /// shape prior fitted to them if the bundle has one.
    fn coarsest_points(&self, features: &Tensor, projections: &Tensor) -> Result<Tensor> {
        let grids = 1 + self.global_rotations.len();
        let _span = tracing::debug_span!("global_stage", grids).entered();
        let maps = tracing::debug_span!("view_maps")
            .in_scope(|| self.global.cpu_maps(features, projections))?;
        let mut sum = self
            .global
            .predict_with(features, projections, maps.as_ref())?;
        for rotation in &self.global_rotations {
            sum = (sum
                + self.global.rotated(rotation)?.predict_with(
                    features,
                    projections,
                    maps.as_ref(),
                )?)?;
        }
        let mean = (sum / (1 + self.global_rotations.len()) as f64)?;
        match &self.shape_prior {
            Some(prior) => {
                let _span = tracing::debug_span!("shape_prior").entered();
                prior.fit_tensor(&mean)
            }
            None => Ok(mean),
        }
    }

    /// Tracks one frame set from the previous frame's finest points
    /// `previous` (N₀, 3): the coarsest refined level is read off them and
    /// refined where the face is now, and the `settings.refined_levels`
    /// levels from there down are refined, the rest only upsampled; no
    /// global stage. The finest level's surface steps start from `previous`
    /// moved as the refined level moved (the last set's finished surface,
    /// carried along), with the tracked passes, sweep rounds and settling
    /// distance of `settings`. With no refined level (0) no network runs:
    /// the surface steps start from `previous` itself, and the coarser
    /// levels are read off it. The coarsest level is read off the refined
    /// one. Needs nested levels ([`MeshHierarchy::restriction`]).
    pub fn track(
        &self,
        inputs: &Tensor,
        projections: &Tensor,
        previous: &Tensor,
        settings: &TrackingSettings,
    ) -> Result<Reconstruction> {
        let tracking = self.tracking.as_ref().ok_or_else(|| {
            candle_core::Error::Msg(
                "tracking needs a hierarchy whose coarser levels are subsets of the finer ones (template indices per level)".into(),
            )
        })?;
        let dense_features = match settings.refined_levels {
            0 => None,
            _ => Some(self.dense_features(inputs)?),
        };
        let first = self.levels - 2;
        let start = previous.index_select(&tracking.from_finest, 0)?;
        let mut reconstruction = self.descend(
            dense_features.as_ref(),
            projections,
            start.clone(),
            first,
            settings.refined_levels,
        )?;
        let refined = &reconstruction.levels[first];
        let coarsest = refined.index_select(&tracking.coarsest_from_refined, 0)?;
        reconstruction.levels.push(coarsest);
        // The networks' finest level is only upsampled from the refined one:
        // the surface steps would start over from the networks' accuracy.
        // The last set's finished surface, moved as the refined level moved,
        // starts them where they ended (`docs/temporal.md`).
        if dense_features.is_none() {
            // No network moved anything: the surface steps go on from where
            // the last set's ended.
            reconstruction.levels[0] = previous.clone();
        }
        let networks = match self.surface_sweep {
            Some(_) if dense_features.is_some() => {
                let motion = (&reconstruction.levels[0]
                    - self.upsampler.upsample_to_finest(&start, first)?)?;
                Some(std::mem::replace(
                    &mut reconstruction.levels[0],
                    (previous + motion)?,
                ))
            }
            _ => None,
        };
        let steps = SurfaceSteps {
            passes: match settings.surface_passes {
                0 => self.surface_passes,
                passes => passes.min(self.surface_passes),
            },
            sweep_rounds: settings.sweep_rounds,
            settled: settings.surface_settled.unwrap_or(self.surface_settled),
            fit_iterations: settings.fit_iterations,
            refit_iterations: settings.fit_iterations,
        };
        self.finish_finest(inputs, projections, &mut reconstruction, &steps)?;
        if networks.is_some() {
            reconstruction.finest_before_sweep = networks;
        }
        Ok(reconstruction)
    }

    /// The configured surface sweep, then the surface fit and its resweep,
    /// of the finest level, in place, as many passes as `steps` allow; the
    /// meshes before the first pass's sweep and the last pass's fit are
    /// kept.
    fn finish_finest(
        &self,
        inputs: &Tensor,
        projections: &Tensor,
        reconstruction: &mut Reconstruction,
        steps: &SurfaceSteps,
    ) -> Result<()> {
        let Some(mut sweep) = self.surface_sweep else {
            return Ok(());
        };
        if steps.sweep_rounds > 0 {
            sweep.rounds = steps.sweep_rounds;
        }
        let views =
            tracing::debug_span!("view_images").in_scope(|| ViewImage::all(inputs, projections))?;
        let unswept = reconstruction.levels[0].clone();
        let mut last_sweep = None;
        for pass in 0..steps.passes {
            let start = reconstruction.levels[0].clone();
            let relative_depths = self.relative_depths.filter(|_| pass > 0);
            last_sweep = self.sweep_and_fit(
                &sweep,
                &views,
                reconstruction,
                relative_depths,
                match pass {
                    0 => steps.fit_iterations,
                    _ => steps.refit_iterations,
                },
            )?;
            let moved = median_distance(&start, &reconstruction.levels[0])?;
            tracing::debug!(pass, moved, "surface pass");
            if moved < steps.settled {
                break;
            }
        }
        reconstruction.surface = last_sweep.as_ref().map(|swept| SurfaceConfidence {
            median_depth: swept.median_depth,
        });
        if let (Some(detail), Some(last)) = (&self.surface_detail, last_sweep) {
            let fitted = reconstruction.levels[0].clone();
            let _span = tracing::debug_span!("surface_detail").entered();
            let moved = detail.follow(
                &super::tensor_points(&fitted)?,
                &last.swept.points,
                &last.swept.depths,
                &self.finest_mesh,
                &self.finest_surface,
            );
            reconstruction.levels[0] = super::points_tensor(&moved, fitted.device())?;
            reconstruction.finest_before_detail = Some(fitted);
        }
        reconstruction.finest_before_sweep = Some(unswept);
        Ok(())
    }

    /// One pass of the sweep, the fit (at most `fit_iterations`
    /// iterations, 0: its own) and its resweep over the finest level; the
    /// swept points and their minimum depths ([`Swept::depths`]) when a fit
    /// ran, scaled to the median `relative_depths` when given.
    fn sweep_and_fit(
        &self,
        sweep: &SurfaceSweep,
        views: &[ViewImage],
        reconstruction: &mut Reconstruction,
        relative_depths: Option<f32>,
        fit_iterations: usize,
    ) -> Result<Option<SweptSurface>> {
        let start = super::tensor_points(&reconstruction.levels[0])?;
        let mut swept = tracing::debug_span!("surface_sweep")
            .in_scope(|| sweep.sweep_in(views, start, &self.finest_mesh));
        let swept_tensor = super::points_tensor(&swept.points, reconstruction.levels[0].device())?;
        let Some(fit) = &self.surface_fit else {
            reconstruction.levels[0] = swept_tensor;
            return Ok(None);
        };
        let mut known: Vec<f32> = swept.depths.iter().flatten().copied().collect();
        let median_depth = super::median(&mut known);
        if let Some(median) = relative_depths {
            scale_to_median(&mut swept.depths, median);
        }
        let fitted = tracing::debug_span!("surface_fit").in_scope(|| {
            fit.fit(
                &swept.points,
                &swept.depths,
                fit_iterations,
                &self.upsampler,
                swept_tensor.device(),
            )
        })?;
        reconstruction.finest_before_fit = Some(swept_tensor);
        reconstruction.levels[0] = match fit.resweep(sweep) {
            Some(resweep) => resweep.refine_in(views, &fitted, &self.finest_mesh)?,
            None => fitted,
        };
        Ok(median_depth.map(|median_depth| SweptSurface {
            swept,
            median_depth,
        }))
    }

    /// From `points` of level `level`: refines them (unless `level` is the
    /// finest), then per finer level
    /// upsamples and refines (`refined_levels` levels refined in all, the
    /// rest upsampled only; none without `dense_features`); the finest
    /// level is always upsampled only. Levels `0..=level`, finest first.
    fn descend(
        &self,
        dense_features: Option<&Tensor>,
        projections: &Tensor,
        points: Tensor,
        level: usize,
        refined_levels: usize,
    ) -> Result<Reconstruction> {
        let mut levels = Vec::with_capacity(level + 1);
        let mut refined = Vec::new();
        let mut current = points;
        let maps = match (dense_features, refined_levels.min(level)) {
            (Some(features), 1..) => tracing::debug_span!("view_maps")
                .in_scope(|| self.local.cpu_maps(features, projections))?,
            _ => None,
        };
        for l in (1..=level).rev() {
            if l != level {
                current = self.upsampler.upsample(&current, l)?;
            }
            if let Some(dense_features) = dense_features.filter(|_| refined.len() < refined_levels)
            {
                let _span = tracing::debug_span!("local_stage", level = l).entered();
                let refinement = self.local.refine_with(
                    dense_features,
                    projections,
                    maps.as_ref(),
                    &current,
                    l,
                )?;
                let _span = tracing::debug_span!("view_disagreement").entered();
                let disagreement = match &maps {
                    Some(maps) => {
                        let rows = refinement.points.to_vec2::<f32>()?;
                        let points: Vec<[f32; 3]> =
                            rows.iter().map(|p| [p[0], p[1], p[2]]).collect();
                        maps.disagreement(&points)
                    }
                    None => view_disagreement(dense_features, projections, &refinement.points)?,
                };
                refined.push(LevelConfidence {
                    level: l,
                    spread: refinement.spread,
                    shift: refinement.shift,
                    disagreement,
                });
                current = refinement.points;
            }
            levels.push(current.clone());
        }
        levels.push(if level > 0 {
            self.upsampler.upsample(&current, 0)?
        } else {
            current
        });
        levels.reverse();
        Ok(Reconstruction {
            levels,
            refined,
            finest_before_sweep: None,
            finest_before_fit: None,
            finest_before_detail: None,
            surface: None,
        })
    }
}

/// How much of the surface steps a set runs.
struct SurfaceSteps {
    /// Most passes of the sweep and fit.
    passes: usize,
    /// Rounds of each sweep; 0: the sweep's own.
    sweep_rounds: usize,
    /// A pass that moved the mesh less than this (median, world units) is
    /// the last.
    settled: f32,
    /// Most iterations of the first pass's fit; 0: the fit's own.
    fit_iterations: usize,
    /// Most iterations of each later pass's fit; 0: the fit's own.
    refit_iterations: usize,
}

/// The last pass's swept finest level, with what the sweep read of it.
struct SweptSurface {
    /// Its depths as the fit and the detail weigh them (scaled where the
    /// pass reads them relative to their median).
    swept: Swept,
    /// The median of the depths as the sweep measured them (unscaled).
    median_depth: f32,
}

/// Median distance between corresponding rows of two (N, 3) point tensors.
fn median_distance(a: &Tensor, b: &Tensor) -> Result<f32> {
    let mut distances: Vec<f32> = (a - b)?.sqr()?.sum(1)?.sqrt()?.to_vec1()?;
    Ok(super::median(&mut distances).unwrap_or(0.0))
}

/// `count` rotations drawn from a fixed seed: the grids a model with
/// `global_rotations` = `count` + 1 averages, the same on every run.
pub fn fixed_rotations(count: usize, device: &Device) -> Result<Vec<Tensor>> {
    let mut rng = ChaCha8Rng::seed_from_u64(GLOBAL_ROTATION_SEED);
    (0..count)
        .map(|_| random_rotation(&mut rng, device))
        .collect()
}

/// Seed of the global stage's averaged grid rotations.
const GLOBAL_ROTATION_SEED: u64 = 99;

/// One frame set reconstructed.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    /// Points of every level (index = level, 0 finest), model world units.
    pub levels: Vec<Tensor>,
    /// Each refined level's confidence, coarsest first.
    pub refined: Vec<LevelConfidence>,
    /// The finest level as upsampled, before the surface sweep moved it
    /// (`None` without a sweep).
    pub finest_before_sweep: Option<Tensor>,
    /// The finest level as swept, before the surface fit replaced it
    /// (`None` without a fit).
    pub finest_before_fit: Option<Tensor>,
    /// The finest level as fitted, before the free-form detail moved it
    /// (`None` without the detail).
    pub finest_before_detail: Option<Tensor>,
    /// How sure the last sweep was of the surface (`None` where the
    /// surface steps read no minimum depths).
    pub surface: Option<SurfaceConfidence>,
}

/// How sure the last surface sweep was of the finished surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceConfidence {
    /// The median over the finest level of each vertex's sweep minimum
    /// depth ([`super::refine::surface_sweep::minimum_depth`]: 0 for a flat
    /// cost profile, towards 1 for a sharp minimum), as measured, before
    /// any scaling to [`ModelConfig::relative_depths`]. A mesh left where
    /// the face was reads far shallower minima than one on the face.
    pub median_depth: f32,
}

/// How sure the local stage was on one level (means over its vertices,
/// world units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelConfidence {
    /// Level.
    pub level: usize,
    /// Soft-argmax spread ([`super::local::Refinement::spread`]).
    pub spread: f32,
    /// Distance moved.
    pub shift: f32,
    /// How much the views disagree at the refined points
    /// ([`super::sampler::view_disagreement`]).
    pub disagreement: f32,
}

/// Index maps of tracking (nested hierarchies only).
struct TrackingIndices {
    /// Rows of the finest level that are the coarsest refined level's vertices.
    from_finest: Tensor,
    /// Rows of the coarsest refined level that are the coarsest level's.
    coarsest_from_refined: Tensor,
}

impl TrackingIndices {
    fn new(hierarchy: &MeshHierarchy, device: &Device) -> Result<Option<TrackingIndices>> {
        let levels = hierarchy.levels.len();
        if levels < 3 {
            return Ok(None); // no level between the global one and the finest to refine
        }
        let (Some(from_finest), Some(coarsest)) = (
            hierarchy.restriction(0, levels - 2),
            hierarchy.restriction(levels - 2, levels - 1),
        ) else {
            return Ok(None);
        };
        Ok(Some(TrackingIndices {
            from_finest: Tensor::new(from_finest.as_slice(), device)?,
            coarsest_from_refined: Tensor::new(coarsest.as_slice(), device)?,
        }))
    }
}
