//! Training and evaluation samples from the synthetic rig: a subject (from a
//! seed pool), a random still pose, every camera rendered with its own gain
//! and noise, and the exact face-region vertices in model world units.
//! Training and evaluation draw subjects from disjoint seed ranges.

use nalgebra::Point3;
use rand::Rng;
use rand::seq::index::sample as sample_indices;

use crate::rig::Rig;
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
    /// One image per used camera.
    pub images: Vec<image::RgbImage>,
    /// Face-region vertices (template topology), model world units.
    pub face_vertices: Vec<Point3<f32>>,
}

/// Renders samples of a pool of subjects on a rig.
pub struct SampleSource<'a> {
    model: &'a FaceModel,
    rig: &'a Rig,
    subjects: Vec<Subject>,
    metres_per_unit: f64,
}

impl<'a> SampleSource<'a> {
    /// Subjects of seeds `seeds`.
    pub fn new(
        model: &'a FaceModel,
        rig: &'a Rig,
        seeds: impl IntoIterator<Item = u64>,
        metres_per_unit: f64,
    ) -> SampleSource<'a> {
        SampleSource {
            model,
            rig,
            subjects: seeds
                .into_iter()
                .map(|seed| Subject::sample(model, seed))
                .collect(),
            metres_per_unit,
        }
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
        let chosen: Vec<_> = cameras
            .iter()
            .map(|&i| self.rig.cameras[i].clone())
            .collect();
        let exposures: Vec<Exposure> = cameras
            .iter()
            .map(|_| Exposure {
                gain: rng.random_range(0.8..1.2),
                noise_sigma: rng.random_range(0.5..3.0),
                noise_seed: rng.random(),
            })
            .collect();
        let (vertices, views) = render_frame(
            self.model,
            &subject.appearance,
            &params,
            &chosen,
            &Lighting::default(),
            &exposures,
        );
        let scale = (1.0 / self.metres_per_unit) as f32;
        Sample {
            subject: subject_index,
            cameras,
            images: views.into_iter().map(|v| v.image).collect(),
            face_vertices: vertices[FACE_VERTICES].iter().map(|p| p * scale).collect(),
        }
    }
}
