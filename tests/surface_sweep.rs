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

impl RenderedSet {
    /// The true finest-level vertices of the set.
    fn finest_truth(&self) -> Vec<Point3<f32>> {
        let ids = self.bundle.hierarchy.levels[0]
            .template_ids
            .as_ref()
            .expect("template ids");
        ids.iter()
            .map(|&t| self.sample.face_vertices[t as usize])
            .collect()
    }
}

#[test]
fn the_sweep_brings_vertices_pushed_off_the_surface_back() {
    let device = Device::Cpu;
    let set = rendered_set(3);
    let truth = set.finest_truth();
    let RenderedSet {
        bundle,
        inputs,
        projections,
        ..
    } = set;
    let config = &bundle.config;
    let level0 = &bundle.hierarchy.levels[0];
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
/// and the shorter fit of a refit (`SurfaceFit::refit_iterations`) leave
/// the first pass, which starts from the networks, as it was, and change
/// what the passes after it make of their sweeps.
#[test]
fn only_the_passes_after_the_first_read_relative_depths_and_refit_briefly() {
    let device = Device::Cpu;
    let RenderedSet {
        rig,
        bundle: shipped,
        inputs,
        projections,
        ..
    } = rendered_set(5);
    let finest = |passes: usize, relative_depths: Option<f32>, refit_iterations: usize| {
        let mut bundle = shipped.clone();
        bundle.config.surface_passes = passes;
        bundle.config.surface_settled = 0.0;
        bundle.config.relative_depths = relative_depths;
        let fit = bundle.config.surface_fit.as_mut().expect("the shipped fit");
        fit.refit_iterations = refit_iterations;
        let tofu = Tofu::for_rig(&bundle, &rig, &device).expect("tofu");
        let levels = tofu
            .reconstruct(&inputs, &projections)
            .expect("reconstruct")
            .levels;
        tensor_points(&levels[0]).expect("points")
    };
    let first = finest(1, None, 8);
    assert_eq!(
        first,
        finest(1, Some(0.9), 8),
        "one pass: the depths read as they are"
    );
    assert_eq!(
        first,
        finest(1, None, 2),
        "one pass: the fit's own iterations"
    );
    let largest_move = |a: &[Point3<f32>], b: &[Point3<f32>]| {
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0f32, f32::max)
    };
    let absolute = finest(2, None, 8);
    let relative = finest(2, Some(0.9), 8);
    let moved = largest_move(&absolute, &relative);
    assert!(
        moved > 1e-3,
        "the second pass weighs its depths relative to the set's median: moved {moved} units at most"
    );
    let refit_longer = finest(2, None, 0);
    let moved = largest_move(&absolute, &refit_longer);
    assert!(
        moved > 1e-3,
        "the second pass's fit stops at its refit iterations: moved {moved} units at most"
    );
}

/// A sweep's depths are those of the profiles its last round placed the
/// points by: two rounds' are the second round's, from where the first
/// left the points; with no round, those of the profiles where the points
/// stand. On the true surface most minima are deep.
#[test]
fn a_sweeps_depths_are_its_last_rounds() {
    let set = rendered_set(3);
    let truth = set.finest_truth();
    let faces = &set.bundle.hierarchy.levels[0].faces;
    let shipped = set.bundle.config.surface_sweep.expect("the shipped sweep");
    let sweep = |rounds: usize, from: &[Point3<f32>]| {
        SurfaceSweep { rounds, ..shipped }
            .sweep(&set.inputs, &set.projections, from, faces)
            .expect("sweep")
    };
    let once = sweep(1, &truth);
    let twice = sweep(2, &truth);
    let once_more = sweep(1, &once.points);
    assert_eq!(twice.points, once_more.points);
    assert_eq!(twice.depths, once_more.depths);
    let standing = sweep(0, &truth);
    assert_eq!(standing.points, truth, "no round moves nothing");
    assert_eq!(standing.depths, once.depths);
    assert_ne!(once.depths, twice.depths, "each round measures its own");

    let mut known: Vec<f64> = twice.depths.iter().flatten().map(|&d| d as f64).collect();
    assert!(
        known.len() > truth.len() / 2,
        "{} of {} vertices seen by two views",
        known.len(),
        truth.len()
    );
    known.sort_by(f64::total_cmp);
    let median = known[known.len() / 2];
    assert!(
        median > 0.3,
        "median minimum depth {median:.2} on the true surface"
    );
}
