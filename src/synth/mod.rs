//! The synthetic capture rig: the ICT-FaceKit face model, sampled identities
//! and expressions, rendered from calibrated cameras with exact ground truth.

pub mod appearance;
pub mod conditions;
pub mod face_model;
pub mod faults;
pub mod off_span;
pub mod record;
pub mod render;
pub mod sample;
pub mod sequence;

use std::sync::Arc;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use appearance::Appearance;
pub use face_model::{FaceModel, FaceModelError, FaceParams, ShapeIndex};
pub use render::{Exposure, Lighting, RenderedView, Scene, render_frame, render_views};

/// Albedo texture side used for synthetic subjects, texels.
pub const ALBEDO_SIZE: u32 = 1024;

/// A synthetic person: identity coefficients and appearance, from one seed.
#[derive(Debug, Clone)]
pub struct Subject {
    /// Identity coefficients.
    pub identity: Vec<f32>,
    /// Albedo and eye colour.
    pub appearance: Appearance,
    /// Where the subject's face leaves the model's span
    /// ([`off_span::off_span_displacement`]); `None` inside it.
    pub off_span: Option<Arc<[Vector3<f32>]>>,
}

impl Subject {
    /// Samples a subject; the same seed always gives the same subject.
    pub fn sample(model: &FaceModel, seed: u64) -> Subject {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let identity = sample::sample_identity(&mut rng);
        let params = FaceParams {
            identity: identity.clone(),
            ..FaceParams::neutral()
        };
        let head = model.shape(&params);
        let appearance = Appearance::generate(model, &head, rng.random(), ALBEDO_SIZE);
        Subject {
            identity,
            appearance,
            off_span: None,
        }
    }

    /// This subject (of `seed`) with its face displaced off the model's
    /// span by `rms_m` (root mean square over the face region); the same
    /// seed gives the same displacement.
    pub fn off_span(self, model: &FaceModel, seed: u64, rms_m: f32) -> Subject {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ OFF_SPAN_SEED);
        let displacement = off_span::off_span_displacement(model, rms_m, &mut rng);
        Subject {
            off_span: Some(displacement.into()),
            ..self
        }
    }
}

/// Mixed into a subject's seed for its off-span displacement.
const OFF_SPAN_SEED: u64 = 0x0ff5_9a11;

/// A random face pose of `subject` for one still frame: sampled expression,
/// gaze, and a small head rotation (±15° yaw, ±10° pitch, ±5° roll) and shift
/// (±2 cm) about the origin.
pub fn sample_still(model: &FaceModel, subject: &Subject, rng: &mut impl Rng) -> FaceParams {
    let expression = sample::sample_expression(model, rng);
    let mut angle = |limit_deg: f32| rng.random_range(-limit_deg..=limit_deg).to_radians();
    let (yaw, pitch, roll) = (angle(15.0), angle(10.0), angle(5.0));
    let gaze_rad = [angle(15.0), angle(10.0)];
    let mut shift = || rng.random_range(-0.02f32..=0.02);
    FaceParams {
        identity: subject.identity.clone(),
        expression,
        gaze_rad,
        world_from_head: Isometry3::from_parts(
            Translation3::new(shift(), shift(), shift()),
            UnitQuaternion::from_euler_angles(pitch, yaw, roll),
        ),
        off_span: subject.off_span.clone(),
    }
}

/// Tiles views into one image, `columns` wide, each labelled by position only.
pub fn contact_sheet(views: &[RenderedView], columns: u32) -> image::RgbImage {
    let columns = columns.max(1);
    let (w, h) = views
        .iter()
        .map(|v| (v.image.width(), v.image.height()))
        .fold((1, 1), |(a, b), (c, d)| (a.max(c), b.max(d)));
    let rows = (views.len() as u32).div_ceil(columns).max(1);
    let gap = 4;
    let mut sheet = image::RgbImage::from_pixel(
        columns * (w + gap) + gap,
        rows * (h + gap) + gap,
        image::Rgb([24, 24, 24]),
    );
    for (i, view) in views.iter().enumerate() {
        let (col, row) = (i as u32 % columns, i as u32 / columns);
        image::imageops::overlay(
            &mut sheet,
            &view.image,
            (gap + col * (w + gap)) as i64,
            (gap + row * (h + gap)) as i64,
        );
    }
    sheet
}
