//! The surface sweep on the synthetic rig, where the true surface is known:
//! the true finest-level vertices pushed 3 mm off along their normals are
//! brought most of the way back, and vertices on the surface stay near it.

mod common;

use candle_core::{Device, Tensor};
use nalgebra::Point3;
use rand::SeedableRng;
use tofu_rig::mesh::closest::NearSurface;
use tofu_rig::mesh::vertex_normals;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::config::SurfaceSweep;
use tofu_rig::model::preprocess::network_views;
use tofu_rig::model::tensor_points;
use tofu_rig::model::tofu::Tofu;
use tofu_rig::rig::Rig;
use tofu_rig::train::data::SampleSource;

/// The synthetic 8-camera rig, the shipped bundle and one set of 8
/// rendered views with its truth, as the network reads them.
struct RenderedSet {
    rig: Rig,
    bundle: ModelBundle,
    sample: tofu_rig::train::data::Sample,
    inputs: Tensor,
    projections: Tensor,
}

/// [`RenderedSet`] of the sample drawn with `seed`.
fn rendered_set(seed: u64) -> RenderedSet {
    let device = Device::Cpu;
    let rig = Rig::load(&common::rig_config("synthetic-8cam.toml")).expect("rig");
    let bundle = ModelBundle::load(
        &common::repo_root().join("models/tofu-lite.safetensors"),
        &device,
    )
    .expect("model");
    let source = SampleSource::new(
        common::face_model(),
        &rig,
        [4],
        bundle.config.metres_per_unit,
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let sample = source.sample(8, &mut rng);
    let images: Vec<_> = sample.images.iter().collect();
    let cameras: Vec<_> = sample.views.iter().collect();
    let focus = rig.capture_volume.centre_in_world();
    let (inputs, projections) =
        network_views(&images, &cameras, &bundle.config, &focus, &device).expect("views");
    RenderedSet {
        rig,
        bundle,
        sample,
        inputs,
        projections,
    }
}

#[test]
fn the_sweep_brings_vertices_pushed_off_the_surface_back() {
    let device = Device::Cpu;
    let RenderedSet {
        bundle,
        sample,
        inputs,
        projections,
        ..
    } = rendered_set(3);
    let config = &bundle.config;
    let level0 = &bundle.hierarchy.levels[0];
    let ids = level0.template_ids.as_ref().expect("template ids");
    let truth: Vec<Point3<f32>> = ids
        .iter()
        .map(|&t| sample.face_vertices[t as usize])
        .collect();
    let mm = config.metres_per_unit as f32 * 1000.0;
    let normals = vertex_normals(&truth, &level0.faces);
    let pushed: Vec<f32> = truth
        .iter()
        .zip(&normals)
        .flat_map(|(p, n)| {
            let q = p + n * (3.0 / mm);
            [q.x, q.y, q.z]
        })
        .collect();
    let pushed = Tensor::from_vec(pushed, (truth.len(), 3), &device).expect("tensor");
    let sweep = SurfaceSweep {
        half_range: 6.0 / mm,
        steps_per_side: 6,
        rounds: 4,
        pooling_passes: 0,
        min_facing: 0.3,
        patch_spacing: 3.0 / mm,
    };
    let surface = NearSurface::new(level0.vertex_count, &level0.faces);
    let s2m_mm = |points: &Tensor| {
        let predicted = tensor_points(points).expect("points");
        common::median(
            truth
                .iter()
                .enumerate()
                .map(|(i, t)| (surface.distance(t, i, &predicted) * mm) as f64)
                .collect(),
        )
    };
    let before = s2m_mm(&pushed);
    let after = s2m_mm(
        &sweep
            .refine(&inputs, &projections, &pushed, &level0.faces)
            .expect("sweep"),
    );
    assert!((before - 3.0).abs() < 0.2, "start {before:.2} mm");
    assert!(after < 1.5, "3 mm off → {after:.2} mm");

    let on_surface: Vec<f32> = truth.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
    let on_surface = Tensor::from_vec(on_surface, (truth.len(), 3), &device).expect("tensor");
    let stayed = s2m_mm(
        &sweep
            .refine(&inputs, &projections, &on_surface, &level0.faces)
            .expect("sweep"),
    );
    assert!(stayed < 1.0, "on the surface → {stayed:.2} mm");
}

/// Depths read relative to each set's median (`ModelConfig::relative_depths`)
/// leave the first pass, which starts from the networks, as it was, and
/// change what the fit and the detail make of the passes after it.
#[test]
fn relative_depths_change_only_the_passes_after_the_first() {
    let device = Device::Cpu;
    let RenderedSet {
        rig,
        bundle: shipped,
        inputs,
        projections,
        ..
    } = rendered_set(5);
    let finest = |passes: usize, relative_depths: Option<f32>| {
        let mut bundle = shipped.clone();
        bundle.config.surface_passes = passes;
        bundle.config.surface_settled = 0.0;
        bundle.config.relative_depths = relative_depths;
        let tofu = Tofu::for_rig(&bundle, &rig, &device).expect("tofu");
        let levels = tofu
            .reconstruct(&inputs, &projections)
            .expect("reconstruct")
            .levels;
        tensor_points(&levels[0]).expect("points")
    };
    assert_eq!(
        finest(1, None),
        finest(1, Some(0.9)),
        "one pass: the depths read as they are"
    );
    let (absolute, relative) = (finest(2, None), finest(2, Some(0.9)));
    let largest_move = absolute
        .iter()
        .zip(&relative)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0f32, f32::max);
    assert!(
        largest_move > 1e-3,
        "the second pass weighs its depths relative to the set's median: moved {largest_move} units at most"
    );
}
