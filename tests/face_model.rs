//! The ICT-FaceKit face model: loading, the original per-shape OBJ format
//! against the stored deltas, evaluation, and a missing model folder.

mod common;

use anyhow::Result;
use half::f16;
use tofu_rig::synth::face_model::{FACE_VERTICES, FaceModel, FaceParams, ShapeIndex};

/// Largest error of an f16-stored delta d (cm) read back: half an f16 ulp of
/// |d| (2⁻¹¹·|d|), plus the OBJ file's 6 printed digits; in metres.
fn f16_tolerance_m(delta_m: f32) -> f32 {
    let delta_cm = delta_m.abs() * 100.0;
    let half_ulp_cm = (delta_cm * 2f32.powi(-11)).max(f16::MIN_POSITIVE_SUBNORMAL.to_f32());
    (half_ulp_cm + 1e-4 * 2.0) / 100.0
}

fn assert_shape_obj_matches(file: &str, shape: ShapeIndex) -> Result<()> {
    let model = common::face_model();
    let from_obj = model.delta_from_obj(&common::face_model_dir().join(file))?;
    let stored = model.shape_delta(shape);
    let mut worst = 0.0f32;
    for (a, b) in from_obj.iter().zip(stored) {
        for axis in 0..3 {
            let error = (a[axis] - b[axis]).abs();
            assert!(error <= f16_tolerance_m(b[axis]), "{file}: {a:?} vs {b:?}");
            worst = worst.max(error);
        }
    }
    // f16 rounding of deltas of up to a few cm stays well under 0.01 mm.
    assert!(worst < 1e-5, "{file}: worst {worst} m");
    Ok(())
}

#[test]
fn identity000_obj_equals_neutral_plus_stored_delta() -> Result<()> {
    assert_shape_obj_matches("identity000.obj", ShapeIndex::Identity(0))
}

#[test]
fn jaw_open_obj_equals_neutral_plus_stored_delta() -> Result<()> {
    let jaw_open = common::face_model()
        .expression_index("jawOpen")
        .expect("jawOpen exists");
    assert_shape_obj_matches("jawOpen.obj", ShapeIndex::Expression(jaw_open))
}

#[test]
fn face_topology_is_the_face_area() {
    let model = common::face_model();
    assert_eq!(model.vertex_count(), 26719);
    let face = &model.face_topology;
    assert_eq!(face.vertex_count, FACE_VERTICES.end);
    // The face area is 9230 quads, each split in two.
    assert_eq!(face.triangles.len(), 2 * 9230);
    assert!(
        face.triangle_materials
            .iter()
            .all(|&m| face.materials[m as usize] == "M_Face")
    );
}

#[test]
fn jaw_open_lowers_the_chin_in_metres() {
    let model = common::face_model();
    let mut params = FaceParams::neutral();
    let neutral = model.evaluate(&params);
    params.expression[model.expression_index("jawOpen").unwrap()] = 1.0;
    let open = model.evaluate(&params);
    // The chin landmark (8 of the 68) drops by centimetres.
    let chin = model.landmarks[8] as usize;
    let drop_m = neutral[chin].y - open[chin].y;
    assert!((0.01..0.06).contains(&drop_m), "chin dropped {drop_m} m");
    // Metres: the head is about 0.25 m wide.
    let width = neutral.iter().map(|p| p.x).fold(f32::MIN, f32::max)
        - neutral.iter().map(|p| p.x).fold(f32::MAX, f32::min);
    assert!((0.2..0.3).contains(&width), "head width {width} m");
}

#[test]
fn gaze_rotates_only_the_eyeballs() {
    let model = common::face_model();
    let mut params = FaceParams::neutral();
    let ahead = model.evaluate(&params);
    params.gaze_rad = [0.3, 0.0];
    let turned = model.evaluate(&params);
    let moved: Vec<usize> = (0..ahead.len())
        .filter(|&i| ahead[i] != turned[i])
        .collect();
    assert!(!moved.is_empty());
    assert!(moved.iter().all(|i| (21451..24591).contains(i)));
}

#[test]
fn missing_model_folder_names_the_path() {
    let error = FaceModel::load(std::path::Path::new("/no/such/facekit"))
        .err()
        .expect("fails");
    let message = error.to_string();
    assert!(
        message.contains("/no/such/facekit/generic_neutral_mesh.obj"),
        "{message}"
    );
}
