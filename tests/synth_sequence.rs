//! Synthetic 30 fps performances: deterministic, smooth, and containing the
//! motions they promise (speech, blinks, head motion).

mod common;

use tofu_rig::synth::Subject;
use tofu_rig::synth::face_model::FACE_VERTICES;
use tofu_rig::synth::sequence::{PerformanceSpec, performance};

#[test]
fn performance_is_deterministic_smooth_and_lively() {
    let model = common::face_model();
    let subject = Subject::sample(model, 3);
    let spec = PerformanceSpec {
        fps: 30.0,
        frames: 180,
        seed: 9,
    };
    let frames = performance(model, &subject, &spec);
    assert_eq!(frames.len(), 180);
    assert_eq!(frames, performance(model, &subject, &spec));

    let blink = model.expression_index("eyeBlink_L").unwrap();
    assert!(
        frames.iter().any(|f| f.expression[blink] >= 0.9),
        "a blink in 6 s"
    );
    let jaw = model.expression_index("jawOpen").unwrap();
    let jaw_range = frames
        .iter()
        .map(|f| f.expression[jaw])
        .fold(0.0f32, f32::max);
    assert!(jaw_range > 0.1, "the jaw moves (max jawOpen {jaw_range})");

    let mut largest_step_m = 0.0f32;
    let mut head_travel_m = 0.0f32;
    let mut previous = model.evaluate(&frames[0]);
    for params in &frames[1..] {
        let vertices = model.evaluate(params);
        let step = FACE_VERTICES
            .map(|i| (vertices[i] - previous[i]).norm())
            .fold(0.0f32, f32::max);
        largest_step_m = largest_step_m.max(step);
        head_travel_m += (params.world_from_head.translation.vector).norm() / frames.len() as f32;
        previous = vertices;
    }
    // No face vertex jumps more than 2.5 cm between frames at 30 fps.
    assert!(largest_step_m < 0.025, "largest step {largest_step_m} m");
    assert!(
        head_travel_m > 0.001,
        "the head moves (mean offset {head_travel_m} m)"
    );
}
