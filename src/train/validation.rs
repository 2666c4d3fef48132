//! The validation set the inference-time searches (`tofu shape-prior`,
//! `tofu surface-sweep`) choose their settings on: rendered frame sets of
//! subjects that neither the networks (training seeds) nor the evaluation
//! (seeds 1…8) ever see.

use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::data::{Sample, SampleSource};
use crate::model::bundle::ModelConfig;
use crate::model::preprocess::network_views;
use crate::rig::Rig;
use crate::synth::FaceModel;

/// First validation subject seed: above every training subject, far from
/// the evaluation seeds (1…8).
pub const VALIDATION_SEED_BASE: u64 = 2_000_000;

/// Which validation frame sets a search renders.
#[derive(Debug, Clone)]
pub struct ValidationSet {
    /// Subjects, seeds from [`VALIDATION_SEED_BASE`].
    pub subjects: u64,
    /// Rendered frame sets.
    pub frames: usize,
    /// Views per frame set.
    pub views: usize,
    /// Seed of the poses and views.
    pub seed: u64,
}

/// One validation frame set with the model's inputs.
pub struct ValidationFrame {
    /// The rendered set and its ground truth.
    pub sample: Sample,
    /// (V, 3, H, W) network inputs.
    pub inputs: Tensor,
    /// (V, 3, 4) projections, model world units.
    pub projections: Tensor,
}

impl ValidationSet {
    /// The frame sets, rendered one at a time on `rig` for a model of
    /// `config`.
    pub fn frames<'a>(
        &self,
        model: &'a FaceModel,
        rig: &'a Rig,
        config: &'a ModelConfig,
        device: &'a Device,
    ) -> impl Iterator<Item = Result<ValidationFrame>> + 'a {
        let source = SampleSource::new(
            model,
            rig,
            VALIDATION_SEED_BASE..VALIDATION_SEED_BASE + self.subjects,
            config.metres_per_unit,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let views = self.views;
        (0..self.frames).map(move |_| {
            let sample = source.sample(views, &mut rng);
            let images: Vec<_> = sample.images.iter().collect();
            let cameras: Vec<_> = sample.cameras.iter().map(|&i| &rig.cameras[i]).collect();
            let (inputs, projections) = network_views(&images, &cameras, config, device)?;
            Ok(ValidationFrame {
                sample,
                inputs,
                projections,
            })
        })
    }
}
