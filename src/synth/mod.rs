//! The synthetic capture rig: the ICT-FaceKit face model, sampled identities
//! and expressions, rendered from calibrated cameras with exact ground truth.

pub mod face_model;

pub use face_model::{FaceModel, FaceModelError, FaceParams, ShapeIndex};
