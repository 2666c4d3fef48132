//! The whole ToFu reconstruction of one frame set: per-view features, the
//! global stage (coarsest level), then per level upsampling and local
//! refinement, and a final unrefined upsampling to the finest level, as the
//! reference's two test scripts do one after the other.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::bundle::{ModelBundle, ModelConfig};
use super::feature_net::FeatureNet;
use super::global::GlobalStage;
use super::local::LocalStage;
use super::upsample::Upsampler;
use super::v2v::V2v;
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
}

impl Tofu {
    /// Builds the networks of a bundle on `device`.
    pub fn new(bundle: &ModelBundle, device: &Device) -> Result<Tofu> {
        let global_vb = VarBuilder::from_tensors(bundle.global.clone(), DType::F32, device);
        let dense_vb = VarBuilder::from_tensors(bundle.dense.clone(), DType::F32, device);
        Tofu::from_weights(
            &bundle.config,
            &bundle.hierarchy,
            global_vb,
            dense_vb,
            device,
        )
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
                config.local_grid.dim,
                config.local_grid.spacing,
                device,
            )?,
            upsampler: Upsampler::new(hierarchy, device)?,
            levels,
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

    /// Per-view features of both stages (the same tensor when shared).
    pub fn features(&self, inputs: &Tensor) -> Result<(Tensor, Tensor)> {
        let global = self.global_features.forward(inputs)?;
        let dense = match &self.dense_features {
            Some(net) => net.forward(inputs)?,
            None => global.clone(),
        };
        Ok((global, dense))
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

    /// Levels of the hierarchy.
    pub fn levels(&self) -> usize {
        self.levels
    }

    /// Reconstructs one frame set: `inputs` (V, 3, H, W) network inputs and
    /// `projections` (V, 3, 4) `K·[R|t]` in model world units. Returns the
    /// points of every level (index = level, 0 finest), model world units.
    pub fn reconstruct(&self, inputs: &Tensor, projections: &Tensor) -> Result<Vec<Tensor>> {
        let (features, dense_features) = self.features(inputs)?;
        let volume = self.global.volume(&features, projections)?;
        let coarsest = self.global.points(&self.global.logits(&volume)?)?;
        let mut levels = vec![coarsest];
        for level in (1..self.levels - 1).rev() {
            let coarse = levels.last().expect("levels start with the global points");
            let up = self.upsampler.upsample(coarse, level)?;
            levels.push(
                self.local
                    .refine(&dense_features, projections, &up, level)?,
            );
        }
        let finest = self
            .upsampler
            .upsample(levels.last().expect("at least one level"), 0)?;
        levels.push(finest);
        levels.reverse();
        Ok(levels)
    }
}
