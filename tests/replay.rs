//! Replay of the shipped sample recording end to end with the shipped model:
//! every emitted frame set is reconstructed, the rerun log is written, the
//! OBJ and USD exports hold the (smoothed, held back and released at the end) mesh of every set in the
//! model's topology, and a texture is baked per set.

mod common;

use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::pipeline::replay::{ReplaySettings, replay};
use tofu_rig::pipeline::sinks::{SinkSettings, TextureOutput};
use tofu_rig::recording::Recording;
use tofu_rig::texture::TextureSettings;
use tofu_rig::viz::RerunTarget;

fn sample() -> Recording {
    Recording::open(
        &common::repo_root().join("recordings/sample-8cam.mcap"),
        None,
    )
    .expect("sample")
}

fn shipped_model() -> ModelBundle {
    ModelBundle::load(
        &common::repo_root().join("models/tofu-lite.safetensors"),
        &candle_core::Device::Cpu,
    )
    .expect("shipped model")
}

#[test]
fn sample_replays_into_rerun_obj_and_usd() {
    let recording = sample();
    let bundle = shipped_model();
    let dir = tempfile::tempdir().expect("temp dir");
    let settings = ReplaySettings {
        max_sets: Some(2),
        queue: 2,
        sinks: SinkSettings {
            rerun: Some(RerunTarget::Save {
                path: dir.path().join("out.rrd"),
                manifest: true,
            }),
            log_images: true,
            log_levels: true,
            landmarks: Some(
                tofu_rig::synth::face_model::landmark_indices(&common::face_model_dir())
                    .expect("landmark indices"),
            ),
            obj_dir: Some(dir.path().join("obj")),
            usd: Some(dir.path().join("face.usda")),
            texture: Some(TextureOutput {
                dir: dir.path().join("texture"),
                settings: TextureSettings {
                    size: 128,
                    ..TextureSettings::default()
                },
                geometry_map: true,
            }),
            filter: Some(tofu_rig::temporal::TemporalFilter::DEFAULT_SMOOTHER),
            meshes: None,
        },
        ..Default::default()
    };
    let summary = replay(&recording, &bundle, &settings, &|_| {}).expect("replay");
    assert_eq!(summary.sets_emitted, 2);
    assert_eq!(summary.sets_reconstructed, 2, "{:?}", summary.failed);
    assert!(summary.failed.is_empty());
    assert!(summary.stopped_at_max_sets);
    assert_eq!(summary.sets_with_ground_truth, 2);
    assert!(summary.median_v2v_mm.is_some_and(|m| m.is_finite()));
    assert!(summary.latency.reconstruct.is_some() && summary.latency.end_to_end.is_some());

    let vertices = bundle.hierarchy.levels[0].vertex_count;
    for index in 0..2 {
        let obj = tofu_rig::mesh::read_obj(&dir.path().join(format!("obj/frame_{index:06}.obj")))
            .expect("obj");
        assert_eq!(obj.positions.len(), vertices);
        assert_eq!(obj.polygons.len(), bundle.hierarchy.levels[0].faces.len());
        assert!(obj.positions.iter().flatten().all(|v| v.is_finite()));
        let albedo = image::open(
            dir.path()
                .join(format!("texture/frame_{index:06}_albedo.png")),
        )
        .expect("albedo png");
        assert_eq!((albedo.width(), albedo.height()), (128, 128));
        assert!(
            dir.path()
                .join(format!("texture/frame_{index:06}_geometry.exr"))
                .is_file()
        );
    }
    let usda = std::fs::read_to_string(dir.path().join("face.usda")).expect("usda");
    assert!(usda.contains("        0: [") && usda.contains("        1: ["));
    let rrd = std::fs::metadata(dir.path().join("out.rrd")).expect("rrd");
    assert!(rrd.len() > 100_000, "rrd of {} bytes", rrd.len());
}

/// A rig with lens distortion: its images are undistorted before the model,
/// which then sees what a pinhole rig with the same intrinsics and poses
/// sees: the meshes agree with those of the same performance recorded
/// through ideal lenses. Measured with the surface fit left out: 0.83 mm
/// apart (median; what is left is the networks' and the sweep's response to
/// resampled pixels; 0.76 mm with an earlier model, which measured 1.52 mm
/// without undistortion). The fit is left out because on one 4-view set it
/// amplifies that response (1.55 mm with the shipped 100-component fit,
/// 0.97 mm with the 60-component one before), which is not what this tests.
#[test]
fn a_rig_with_lens_distortion_reconstructs_like_its_pinhole_twin() {
    use tofu_rig::recording::ImageFormat;
    use tofu_rig::rig::Rig;
    use tofu_rig::synth::faults::TimingFaults;
    use tofu_rig::synth::record::{RecordSpec, record_synthetic};
    use tofu_rig::synth::sequence::PerformanceSpec;

    let dir = tempfile::tempdir().expect("temp dir");
    // The sample rig's lenses, made strongly barrel-shaped.
    let mut distorted = Rig::load(&common::rig_config("sparse-4cam.toml")).expect("rig");
    for camera in &mut distorted.cameras {
        camera.distortion = tofu_rig::rig::Distortion::PlumbBob {
            k1: -1.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
            k3: 0.0,
        };
    }
    let pinhole = distorted.undistorted();
    let spec = RecordSpec {
        performance: PerformanceSpec {
            fps: 30.0,
            frames: 1,
            seed: 11,
        },
        subject_seed: 4,
        image_format: ImageFormat::Png,
        faults: TimingFaults::default(),
        noise_sigma: 0.0,
        triggers: true,
        exposure_spread: 0.0,
    };
    let mut bundle = shipped_model();
    bundle.config.surface_fit = None;
    bundle.surface_prior = None;
    // One sweep: repeated passes would compound its sub-millimetre answer to
    // resampling differences, which is not what this compares.
    bundle.config.surface_passes = 1;
    let mut meshes = Vec::new();
    for (name, rig) in [("distorted", &distorted), ("pinhole", &pinhole)] {
        let path = dir.path().join(format!("{name}.mcap"));
        record_synthetic(common::face_model(), rig, &spec, &path, |_| {}).expect("record");
        let recording = Recording::open(&path, None).expect("open");
        let obj_dir = dir.path().join(name);
        let settings = ReplaySettings {
            sinks: SinkSettings {
                obj_dir: Some(obj_dir.clone()),
                ..Default::default()
            },
            ..Default::default()
        };
        let summary = replay(&recording, &bundle, &settings, &|_| {}).expect("replay");
        assert_eq!(
            summary.sets_reconstructed, 1,
            "{name}: {:?}",
            summary.failed
        );
        let obj = tofu_rig::mesh::read_obj(&obj_dir.join("frame_000000.obj")).expect("obj");
        meshes.push(obj.positions);
    }
    let mut apart_mm: Vec<f32> = meshes[0]
        .iter()
        .zip(&meshes[1])
        .map(|(a, b)| {
            let d: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
            d.sqrt() * 1000.0
        })
        .collect();
    apart_mm.sort_by(f32::total_cmp);
    let median = apart_mm[apart_mm.len() / 2];
    eprintln!("distorted rig vs pinhole twin: median {median:.3} mm apart");
    assert!(median < 1.1, "meshes {median:.3} mm apart");
}

/// Frame by frame, several sets reconstructed at once (each on one compute
/// thread) reach the sinks in capture order with the meshes of one set at
/// a time; tracking, which starts each set from the one before, refuses
/// more than one.
#[test]
fn parallel_sets_reach_the_sinks_in_order_with_the_same_meshes() {
    let recording = sample();
    let bundle = shipped_model();
    let meshes = |parallel_sets: usize| {
        let (sender, receiver) = crossbeam_channel::unbounded();
        let settings = ReplaySettings {
            max_sets: Some(4),
            parallel_sets,
            sinks: SinkSettings {
                meshes: Some(sender),
                ..Default::default()
            },
            ..Default::default()
        };
        let summary = replay(&recording, &bundle, &settings, &|_| {}).expect("replay");
        assert_eq!(summary.sets_reconstructed, 4, "{:?}", summary.failed);
        drop(settings);
        receiver
            .iter()
            .map(|mesh| (mesh.index, mesh.vertices))
            .collect::<Vec<_>>()
    };
    let one_at_a_time = meshes(1);
    let indices: Vec<u64> = one_at_a_time.iter().map(|(index, _)| *index).collect();
    assert_eq!(indices, [0, 1, 2, 3]);
    assert_eq!(meshes(3), one_at_a_time);

    let tracking = ReplaySettings {
        max_sets: Some(1),
        parallel_sets: 2,
        tracking: Some(Default::default()),
        ..Default::default()
    };
    let error = replay(&recording, &bundle, &tracking, &|_| {})
        .expect_err("two parallel sets cannot track")
        .to_string();
    assert!(error.contains("cannot track"), "{error}");
}
