//! Training and evaluation samples from the synthetic rig: a subject (from a
//! seed pool), a random still pose, every camera rendered with its own gain
//! and noise, and the exact face-region vertices in model world units.
//! Training and evaluation draw subjects from disjoint seed ranges.

use nalgebra::Point3;
use rand::Rng;
use rand::seq::index::sample as sample_indices;

use candle_core::{Device, Tensor};

use crate::model::config::ModelConfig;
use crate::model::preprocess::network_views;
use crate::rig::{Camera, Rig};
use crate::synth::conditions::{perturbed_camera, random_exposure, random_lighting};
use crate::synth::face_model::FACE_VERTICES;
use crate::synth::{Exposure, FaceModel, Lighting, Subject, render_frame, sample_still};

/// First subject seed of the training pool; evaluation seeds lie below it.
pub const TRAINING_SEED_BASE: u64 = 1_000_000;

/// One synthetic frame set with its ground truth.
pub struct Sample {
    /// Index of the subject in the source's pool.
    pub subject: usize,
    /// Indices of the rig cameras used, ascending.
    pub cameras: Vec<usize>,
    /// Those cameras as rendered (moved when the conditions are randomised).
    pub views: Vec<Camera>,
    /// One image per used camera.
    pub images: Vec<image::RgbImage>,
    /// Face-region vertices (template topology), model world units.
    pub face_vertices: Vec<Point3<f32>>,
}

impl Sample {
    /// The network inputs and projections of this sample's views for a
    /// model of `config` on `rig` ([`network_views`]).
    pub fn network_views(
        &self,
        config: &ModelConfig,
        rig: &Rig,
        device: &Device,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let images: Vec<_> = self.images.iter().collect();
        let cameras: Vec<_> = self.views.iter().collect();
        let focus = rig.capture_volume.centre_in_world();
        network_views(&images, &cameras, config, &focus, device)
    }
}

/// The capture conditions samples are rendered under.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Conditions {
    /// The rig's cameras under the studio lighting, per-camera gain and
    /// noise only (the held-out evaluation's conditions).
    #[default]
    Studio,
    /// Every sample under its own lighting, backdrop, camera response and
    /// optics, its cameras moved ([`crate::synth::conditions`]).
    Randomised,
}

impl std::str::FromStr for Conditions {
    type Err = String;

    fn from_str(text: &str) -> Result<Conditions, String> {
        match text {
            "studio" => Ok(Conditions::Studio),
            "randomised" => Ok(Conditions::Randomised),
            _ => Err(format!("`{text}` is neither studio nor randomised")),
        }
    }
}

/// Renders samples of a pool of subjects on a rig.
pub struct SampleSource<'a> {
    model: &'a FaceModel,
    rig: &'a Rig,
    seeds: Vec<u64>,
    subjects: Vec<Subject>,
    metres_per_unit: f64,
    conditions: Conditions,
}

impl<'a> SampleSource<'a> {
    /// Subjects of seeds `seeds`.
    pub fn new(
        model: &'a FaceModel,
        rig: &'a Rig,
        seeds: impl IntoIterator<Item = u64>,
        metres_per_unit: f64,
    ) -> SampleSource<'a> {
        let seeds: Vec<u64> = seeds.into_iter().collect();
        SampleSource {
            model,
            rig,
            subjects: seeds
                .iter()
                .map(|&seed| Subject::sample(model, seed))
                .collect(),
            seeds,
            metres_per_unit,
            conditions: Conditions::Studio,
        }
    }

    /// The same source with every subject's face displaced off the face
    /// model's span by `rms_m` ([`Subject::off_span`]; 0 leaves them in it).
    pub fn off_span(mut self, rms_m: f32) -> SampleSource<'a> {
        if rms_m > 0.0 {
            let model = self.model;
            self.subjects = std::mem::take(&mut self.subjects)
                .into_iter()
                .zip(&self.seeds)
                .map(|(subject, &seed)| subject.off_span(model, seed, rms_m))
                .collect();
        }
        self
    }

    /// The same source rendering under `conditions`.
    pub fn under(mut self, conditions: Conditions) -> SampleSource<'a> {
        self.conditions = conditions;
        self
    }

    /// The subject of a sample (its appearance is the ground-truth albedo).
    pub fn subject(&self, index: usize) -> &Subject {
        &self.subjects[index]
    }

    /// A random sample seen by `views` cameras chosen at random (all if
    /// `views` ≥ the rig's camera count).
    pub fn sample(&self, views: usize, rng: &mut impl Rng) -> Sample {
        let subject_index = rng.random_range(0..self.subjects.len());
        let subject = &self.subjects[subject_index];
        let params = sample_still(self.model, subject, rng);
        let count = self.rig.cameras.len();
        let mut cameras: Vec<usize> = sample_indices(rng, count, views.clamp(1, count)).into_vec();
        cameras.sort_unstable();
        let (views, lighting, exposures) = match self.conditions {
            Conditions::Studio => {
                let exposures: Vec<Exposure> = cameras
                    .iter()
                    .map(|_| Exposure {
                        gain: rng.random_range(0.8..1.2),
                        noise_sigma: rng.random_range(0.5..3.0),
                        noise_seed: rng.random(),
                        ..Exposure::default()
                    })
                    .collect();
                let views = cameras.iter().map(|&i| self.rig.cameras[i].clone());
                (views.collect(), Lighting::default(), exposures)
            }
            Conditions::Randomised => {
                let views: Vec<Camera> = cameras
                    .iter()
                    .map(|&i| perturbed_camera(&self.rig.cameras[i], rng))
                    .collect();
                let exposures = cameras.iter().map(|_| random_exposure(rng)).collect();
                (views, random_lighting(rng), exposures)
            }
        };
        let (vertices, rendered) = render_frame(
            self.model,
            &subject.appearance,
            &params,
            &views,
            &lighting,
            &exposures,
        );
        let scale = (1.0 / self.metres_per_unit) as f32;
        Sample {
            subject: subject_index,
            cameras,
            views,
            images: rendered.into_iter().map(|v| v.image).collect(),
            face_vertices: vertices[FACE_VERTICES].iter().map(|p| p * scale).collect(),
        }
    }
}
