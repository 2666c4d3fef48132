//! Tracking mode with the shipped model on the synthetic rig: when it tracks,
//! when it falls back to the whole network, and what a tracked frame is.

mod common;

use anyhow::Result;
use candle_core::{Device, Tensor};
use nalgebra::{Point3, Translation3};
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::config::TrackingSettings;
use tofu_rig::model::preprocess::network_views;
use tofu_rig::model::tofu::Tofu;
use tofu_rig::rig::Rig;
use tofu_rig::synth::sequence::{PerformanceSpec, performance};
use tofu_rig::synth::{Exposure, FaceParams, Lighting, Subject, render_frame};
use tofu_rig::tracking::{FrameMode, FullReason, Tracker, TrackingCounts};

struct Scene {
    rig: Rig,
    bundle: ModelBundle,
    tofu: Tofu,
    subject: Subject,
}

impl Scene {
    fn new() -> Result<Scene> {
        let rig = Rig::load(&common::rig_config("synthetic-8cam.toml"))?;
        let bundle = ModelBundle::load(
            &common::repo_root().join("models/tofu-lite.safetensors"),
            &Device::Cpu,
        )?;
        let tofu = Tofu::for_rig(&bundle, &rig, &Device::Cpu)?;
        let subject = Subject::sample(common::face_model(), 3);
        Ok(Scene {
            rig,
            bundle,
            tofu,
            subject,
        })
    }

    /// `frames` frames of the subject's performance drawn with `seed`.
    fn acting(&self, frames: usize, seed: u64) -> Vec<FaceParams> {
        let spec = PerformanceSpec {
            fps: self.rig.fps,
            frames,
            seed,
        };
        performance(common::face_model(), &self.subject, &spec)
    }

    /// Network inputs of `params` seen by every camera.
    fn views(&self, params: &FaceParams, frame: u64) -> Result<(Tensor, Tensor)> {
        let cameras = &self.rig.cameras;
        let exposures: Vec<Exposure> = (0..cameras.len() as u64)
            .map(|c| Exposure::for_frame(7, frame, c))
            .collect();
        let (_, views) = render_frame(
            common::face_model(),
            &self.subject.appearance,
            params,
            cameras,
            &Lighting::default(),
            &exposures,
        );
        let images: Vec<_> = views.iter().map(|v| &v.image).collect();
        let camera_refs: Vec<_> = cameras.iter().collect();
        Ok(network_views(
            &images,
            &camera_refs,
            &self.bundle.config,
            &self.rig.capture_volume.centre_in_world(),
            &Device::Cpu,
        )?)
    }
}

fn points(tensor: &Tensor) -> Result<Vec<Point3<f32>>> {
    Ok(tensor
        .to_vec2::<f32>()?
        .into_iter()
        .map(|p| Point3::new(p[0], p[1], p[2]))
        .collect())
}

#[test]
fn tracks_between_keyframes_and_falls_back_after_a_cut_or_a_jump() -> Result<()> {
    let _ = tracing_subscriber::fmt()
        .with_max_level(tracing::Level::DEBUG)
        .with_test_writer()
        .try_init();
    let scene = Scene::new()?;
    for refined_levels in [1, 0] {
        tracks_and_falls_back(&scene, refined_levels)
            .map_err(|e| e.context(format!("{refined_levels} refined level(s)")))?;
    }
    Ok(())
}

/// The cut and jump sequence of the test above, tracking with
/// `refined_levels` local levels (0: the surface steps alone, judged by the
/// sweep's depths).
fn tracks_and_falls_back(scene: &Scene, refined_levels: usize) -> Result<()> {
    let acting = scene.acting(4, 11);
    let settings = TrackingSettings {
        keyframe_every: 2,
        refined_levels,
        ..TrackingSettings::default()
    };
    let mut tracker = Tracker::new(settings);
    let period = 1.0 / scene.rig.fps;
    let mut step = |params: &FaceParams, frame: u64, capture_s: f64| -> Result<FrameMode> {
        let (inputs, projections) = scene.views(params, frame)?;
        Ok(tracker
            .reconstruct(&scene.tofu, &inputs, &projections, capture_s)?
            .1)
    };
    assert_eq!(
        step(&acting[0], 0, 0.0)?,
        FrameMode::Full(FullReason::First)
    );
    assert_eq!(step(&acting[1], 1, period)?, FrameMode::Tracked);
    assert_eq!(step(&acting[2], 2, 2.0 * period)?, FrameMode::Tracked);
    assert_eq!(
        step(&acting[3], 3, 3.0 * period)?,
        FrameMode::Full(FullReason::Keyframe)
    );
    // A second later: a cut.
    assert_eq!(
        step(&acting[3], 4, 1.0 + 3.0 * period)?,
        FrameMode::Full(FullReason::Cut)
    );
    assert_eq!(step(&acting[3], 5, 1.0 + 4.0 * period)?, FrameMode::Tracked);
    // The head 4 cm away one frame later: the tracked mesh is unsure.
    let mut jumped = acting[3].clone();
    jumped.world_from_head = Translation3::new(0.04, 0.0, 0.0) * jumped.world_from_head;
    assert_eq!(
        step(&jumped, 6, 1.0 + 5.0 * period)?,
        FrameMode::Full(FullReason::LowConfidence)
    );
    assert_eq!(
        tracker.counts(),
        TrackingCounts {
            tracked: 3,
            first: 1,
            cut: 1,
            keyframe: 1,
            low_confidence: 1,
        }
    );
    Ok(())
}

#[test]
fn a_tracked_frame_starts_from_the_previous_mesh_and_keeps_every_level() -> Result<()> {
    let scene = Scene::new()?;
    let params = scene.acting(1, 5).remove(0);
    let (inputs, projections) = scene.views(&params, 0)?;
    let full = scene.tofu.reconstruct(&inputs, &projections)?;
    let tracked = scene.tofu.track(
        &inputs,
        &projections,
        &full.levels[0],
        &TrackingSettings::default(),
    )?;
    let hierarchy = &scene.bundle.hierarchy;
    assert_eq!(tracked.levels.len(), hierarchy.levels.len());
    for (level, points) in tracked.levels.iter().enumerate() {
        assert_eq!(points.dim(0)?, hierarchy.levels[level].vertex_count);
    }
    // One level refined (the coarsest local one), from the previous finest
    // mesh read at that level's vertices: each vertex moves at most the
    // local grid's reach along an axis.
    assert_eq!(tracked.refined.len(), 1);
    let refined = tracked.refined[0].level;
    assert_eq!(refined, hierarchy.levels.len() - 2);
    let rows = hierarchy.restriction(0, refined).expect("nested levels");
    let previous = points(&full.levels[0])?;
    let reach = scene.tofu.local().reach();
    for (i, p) in points(&tracked.levels[refined])?.iter().enumerate() {
        let start = previous[rows[i] as usize];
        let moved = p - start;
        assert!(
            moved.iter().all(|d| d.abs() <= reach + 1e-4),
            "vertex {i} moved {moved:?}, reach {reach}"
        );
    }
    // The coarsest level is read off the refined one.
    let coarse_rows = hierarchy
        .restriction(refined, hierarchy.levels.len() - 1)
        .expect("nested levels");
    let refined_points = points(&tracked.levels[refined])?;
    for (i, p) in points(&tracked.levels[hierarchy.levels.len() - 1])?
        .iter()
        .enumerate()
    {
        assert_eq!(*p, refined_points[coarse_rows[i] as usize]);
    }
    // The surface steps start from the previous finished surface carried
    // along; the networks' own finest level, upsampled from the refined
    // ones, is kept as the finest level before the sweep.
    let networks = scene.tofu.upsampler().upsample(&tracked.levels[1], 0)?;
    let kept = tracked.finest_before_sweep.as_ref().expect("a sweep ran");
    assert_eq!(points(kept)?, points(&networks)?);
    assert_ne!(points(&tracked.levels[0])?, points(&networks)?);

    // No refined level: no network runs, the surface steps start from the
    // previous finished surface itself, every coarser level is read off it,
    // and the sweep's depths judge the result.
    let surface_only = TrackingSettings {
        refined_levels: 0,
        ..TrackingSettings::default()
    };
    let tracked = scene
        .tofu
        .track(&inputs, &projections, &full.levels[0], &surface_only)?;
    assert!(tracked.refined.is_empty());
    let start = tracked.finest_before_sweep.as_ref().expect("a sweep ran");
    assert_eq!(points(start)?, previous);
    for (i, p) in points(&tracked.levels[refined])?.iter().enumerate() {
        assert_eq!(*p, previous[rows[i] as usize]);
    }
    assert_ne!(
        points(&tracked.levels[0])?,
        previous,
        "the surface steps ran"
    );
    let depth = tracked
        .surface
        .expect("the sweep's depths read")
        .median_depth;
    assert!((0.0..=1.0).contains(&depth), "{depth}");
    Ok(())
}

#[test]
fn a_bundle_refines_its_local_levels_frame_by_frame_and_tracking_still_judges() -> Result<()> {
    let scene = Scene::new()?;
    let acting = scene.acting(2, 11);
    let (inputs, projections) = scene.views(&acting[0], 0)?;
    let levels = scene.bundle.hierarchy.levels.len();
    for local_levels in [0, 1] {
        let mut bundle = scene.bundle.clone();
        bundle.config.local_levels = Some(local_levels);
        let tofu = Tofu::for_rig(&bundle, &scene.rig, &Device::Cpu)?;
        let full = tofu.reconstruct(&inputs, &projections)?;
        // The coarsest local levels refined, the finer ones only upsampled.
        let refined: Vec<usize> = full.refined.iter().map(|c| c.level).collect();
        let expected: Vec<usize> = (0..local_levels).map(|i| levels - 2 - i).collect();
        assert_eq!(refined, expected, "{local_levels} local level(s)");
        for level in 1..levels - 1 - local_levels {
            let upsampled = tofu.upsampler().upsample(&full.levels[level + 1], level)?;
            assert_eq!(
                points(&full.levels[level])?,
                points(&upsampled)?,
                "level {level}"
            );
        }
        let networks = tofu.upsampler().upsample(&full.levels[1], 0)?;
        let kept = full.finest_before_sweep.as_ref().expect("a sweep ran");
        assert_eq!(points(kept)?, points(&networks)?);
        // A tracker's whole-network set refines every level, so the set
        // after it is judged and tracked.
        let mut tracker = Tracker::new(TrackingSettings::default());
        let period = 1.0 / scene.rig.fps;
        let mut modes = Vec::new();
        for (frame, params) in acting.iter().enumerate() {
            let (inputs, projections) = scene.views(params, frame as u64)?;
            let (result, mode) =
                tracker.reconstruct(&tofu, &inputs, &projections, frame as f64 * period)?;
            if frame == 0 {
                assert_eq!(result.refined.len(), levels - 2);
            }
            modes.push(mode);
        }
        assert_eq!(
            modes,
            [FrameMode::Full(FullReason::First), FrameMode::Tracked],
            "{local_levels} local level(s)"
        );
    }
    Ok(())
}
