//! The whole ToFu reconstruction of one frame set: per-view features, the
//! global stage (coarsest level), then per level upsampling and local
//! refinement, and a final unrefined upsampling to the finest level, as the
//! reference's two test scripts do one after the other.

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::bundle::ModelBundle;
use super::feature_net::FeatureNet;
use super::global::GlobalStage;
use super::local::LocalStage;
use super::upsample::Upsampler;
use super::v2v::V2v;

/// A loaded model.
pub struct Tofu {
    global_features: FeatureNet,
    global: GlobalStage,
    dense_features: FeatureNet,
    local: LocalStage,
    upsampler: Upsampler,
    levels: usize,
}

impl Tofu {
    /// Builds the networks of a bundle on `device`.
    pub fn new(bundle: &ModelBundle, device: &Device) -> Result<Tofu> {
        let config = &bundle.config;
        let levels = bundle.hierarchy.levels.len();
        let coarsest = bundle.hierarchy.levels.last().map_or(0, |l| l.vertex_count);
        if levels < 2 || coarsest != config.global_v2v.out_channels {
            candle_core::bail!(
                "the hierarchy's coarsest level has {coarsest} vertices and {levels} levels; the global network predicts {} points",
                config.global_v2v.out_channels
            );
        }
        let global_vb =
            VarBuilder::from_tensors(bundle.global.clone(), candle_core::DType::F32, device);
        let dense_vb =
            VarBuilder::from_tensors(bundle.dense.clone(), candle_core::DType::F32, device);
        let global_net = V2v::new(
            &config.global_v2v,
            global_vb.pp("sparse_point_net.global_net"),
        )?;
        let local_net = V2v::new(&config.local_v2v, dense_vb.pp("densify_net.local_net"))?;
        Ok(Tofu {
            global_features: FeatureNet::new(
                &config.feature_net,
                global_vb.pp("feature_net.model"),
            )?,
            global: GlobalStage::new(
                global_net,
                config.global_centre,
                config.global_grid.dim,
                config.global_grid.spacing,
                device,
            )?,
            dense_features: FeatureNet::new(&config.feature_net, dense_vb.pp("feature_net.model"))?,
            local: LocalStage::new(
                local_net,
                &bundle.hierarchy,
                config.local_grid.dim,
                config.local_grid.spacing,
                device,
            )?,
            upsampler: Upsampler::new(&bundle.hierarchy, device)?,
            levels,
        })
    }

    /// Reconstructs one frame set: `inputs` (V, 3, H, W) network inputs and
    /// `projections` (V, 3, 4) `K·[R|t]` in model world units. Returns the
    /// points of every level (index = level, 0 finest), model world units.
    pub fn reconstruct(&self, inputs: &Tensor, projections: &Tensor) -> Result<Vec<Tensor>> {
        let features = self.global_features.forward(inputs)?;
        let volume = self.global.volume(&features, projections)?;
        let coarsest = self.global.points(&self.global.logits(&volume)?)?;
        let dense_features = self.dense_features.forward(inputs)?;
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
