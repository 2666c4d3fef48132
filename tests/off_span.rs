//! Faces off the face model's span on the synthetic rig: the shipped
//! bundle with and without its free-form detail, on one
//! held-out subject displaced by smooth bumps that no shape of the model
//! explains. The fit alone stays in the span; the detail follows the swept
//! surface off it.

mod common;

use candle_core::Device;
use nalgebra::Point3;
use rand::SeedableRng;
use tofu_rig::mesh::closest::NearSurface;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::tensor_points;
use tofu_rig::model::tofu::Tofu;
use tofu_rig::rig::Rig;
use tofu_rig::train::data::SampleSource;

#[test]
fn the_detail_follows_a_face_off_the_span() {
    let device = Device::Cpu;
    let model = common::face_model();
    let rig = Rig::load(&common::rig_config("synthetic-8cam.toml")).expect("rig");
    let mut bundle = ModelBundle::load(
        &common::repo_root().join("models/tofu-lite.safetensors"),
        &device,
    )
    .expect("model");
    let config = bundle.config.clone();
    let mm = config.metres_per_unit as f32 * 1000.0;
    let source = SampleSource::new(model, &rig, [5], config.metres_per_unit).off_span(0.002);
    let sample = source.sample(8, &mut rand_chacha::ChaCha8Rng::seed_from_u64(11));
    let (inputs, projections) = sample.network_views(&config, &rig, &device).expect("views");
    let level0 = &bundle.hierarchy.levels[0];
    let ids = level0.template_ids.clone().expect("template ids");
    let surface = NearSurface::new(level0.vertex_count, &level0.faces);
    let truth: Vec<Point3<f32>> = ids
        .iter()
        .map(|&t| sample.face_vertices[t as usize])
        .collect();
    let s2m_mm = |tofu: &Tofu| {
        let reconstruction = tofu
            .reconstruct(&inputs, &projections)
            .expect("reconstruct");
        let output = tensor_points(&reconstruction.levels[0]).expect("points");
        let s2m = common::median(
            truth
                .iter()
                .enumerate()
                .map(|(i, t)| f64::from(surface.distance(t, i, &output) * mm))
                .collect(),
        );
        (s2m, reconstruction)
    };

    let shipped_detail = bundle
        .config
        .surface_detail
        .expect("the shipped bundle has the detail");
    bundle.config.surface_detail = None;
    let (in_span, plain) = s2m_mm(&Tofu::for_rig(&bundle, &rig, &device).expect("tofu"));
    assert!(plain.finest_before_detail.is_none());

    bundle.config.surface_detail = Some(shipped_detail);
    let max_offset_mm = f64::from(shipped_detail.max_offset * mm);
    let (detailed, with_detail) = s2m_mm(&Tofu::for_rig(&bundle, &rig, &device).expect("tofu"));
    let fitted = with_detail
        .finest_before_detail
        .as_ref()
        .expect("the fitted surface is kept");
    let moved = tensor_points(fitted)
        .expect("points")
        .iter()
        .zip(tensor_points(&with_detail.levels[0]).expect("points"))
        .map(|(a, b)| f64::from((a - b).norm() * mm))
        .fold(0.0, f64::max);
    eprintln!(
        "s2m {in_span:.3} mm with the fit alone, {detailed:.3} mm with the detail (moved ≤ {moved:.2} mm)"
    );
    assert!(
        moved > 0.5 && moved <= max_offset_mm + 1e-3,
        "the detail moves vertices, at most its largest offset: {moved:.2} mm"
    );
    assert!(
        detailed < in_span - 0.03,
        "off the span by 2 mm RMS: s2m {in_span:.2} mm with the fit alone, {detailed:.2} mm with the detail"
    );
}
