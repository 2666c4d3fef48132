//! The validation set the inference-time searches (`tofu shape-prior`,
//! `tofu surface-sweep`, `tofu surface-fit`) choose their settings on: rendered frame sets of
//! subjects that neither the networks (training seeds) nor the evaluation
//! (seeds 1…8) ever see; and the trials and scores of the finest-level
//! searches.

use anyhow::Result;
use candle_core::{Device, Tensor};
use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::data::{Sample, SampleSource};
use crate::mesh::closest::NearSurface;
use crate::mesh::hierarchy::HierarchyLevel;
use crate::model::bundle::ModelBundle;
use crate::model::config::ModelConfig;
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
    /// The set in a report's words, rendered on the rig at `rig_path`.
    pub fn describe(&self, rig_path: &str) -> String {
        format!(
            "{} frame sets of {} views rendered on rig {rig_path}, subjects {}–{} (never seen by the networks nor the evaluation), pose seed {}",
            self.frames,
            self.views,
            VALIDATION_SEED_BASE,
            VALIDATION_SEED_BASE + self.subjects.max(1) - 1,
            self.seed
        )
    }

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
            let (inputs, projections) = sample.network_views(config, rig, device)?;
            Ok(ValidationFrame {
                sample,
                inputs,
                projections,
            })
        })
    }
}

/// One setting a finest-level search tried (`None`: the bundle without
/// the step searched for) and the finest level's errors on the validation
/// set.
#[derive(Debug, Clone)]
pub struct FinestTrial<S> {
    /// The setting; `None` = without the step.
    pub setting: Option<S>,
    /// s2m median and mean, mm.
    pub s2m_mm: (f64, f64),
    /// v2v median and mean, mm.
    pub v2v_mm: (f64, f64),
}

/// A finest-level search's outcome.
pub struct FinestSelection<S> {
    /// Every setting tried, the one without the step first.
    pub trials: Vec<FinestTrial<S>>,
    /// Index of the chosen trial.
    pub chosen: usize,
    /// The input bundle with the chosen setting.
    pub bundle: ModelBundle,
}

/// The finest level's distances per trial over the validation frame sets.
pub struct FinestScores {
    surface: NearSurface,
    mm_per_unit: f64,
    s2m: Vec<Vec<f64>>,
    v2v: Vec<Vec<f64>>,
}

impl FinestScores {
    /// For `trials` trials on the topology of `finest`.
    pub fn new(finest: &HierarchyLevel, trials: usize, mm_per_unit: f64) -> FinestScores {
        FinestScores {
            surface: NearSurface::new(finest.vertex_count, &finest.faces),
            mm_per_unit,
            s2m: vec![Vec::new(); trials],
            v2v: vec![Vec::new(); trials],
        }
    }

    /// Adds trial `trial`'s `predicted` finest level against `truth`.
    pub fn score(&mut self, trial: usize, truth: &[Point3<f32>], predicted: &[Point3<f32>]) {
        for (i, t) in truth.iter().enumerate() {
            let s = self.surface.distance(t, i, predicted) as f64;
            self.s2m[trial].push(s * self.mm_per_unit);
            self.v2v[trial].push((predicted[i] - t).norm() as f64 * self.mm_per_unit);
        }
    }

    /// The trials of `settings`, in trial order.
    pub fn into_trials<S>(
        self,
        settings: impl IntoIterator<Item = Option<S>>,
    ) -> Vec<FinestTrial<S>> {
        settings
            .into_iter()
            .zip(self.s2m.into_iter().zip(self.v2v))
            .map(|(setting, (s, v))| FinestTrial {
                setting,
                s2m_mm: median_and_mean(s),
                v2v_mm: median_and_mean(v),
            })
            .collect()
    }
}

fn median_and_mean(mut values: Vec<f64>) -> (f64, f64) {
    values.sort_by(f64::total_cmp);
    let median = values.get(values.len() / 2).copied().unwrap_or(f64::NAN);
    let mean = values.iter().sum::<f64>() / values.len().max(1) as f64;
    (median, mean)
}
