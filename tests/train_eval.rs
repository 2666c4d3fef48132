//! The trainer end to end on the synthetic rig: two steps, a resume to a
//! third (same run folder, a stale log row of an unfinished step dropped)
//! that ends where three uninterrupted steps end
//! (weights and optimiser state are both checkpointed), the bundle it
//! writes loads and is evaluated on the held-out set.

mod common;

use tofu_rig::eval::{EvalSettings, evaluate};
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::pipeline::reconstruct::Probe;
use tofu_rig::rig::Rig;
use tofu_rig::train::data::Conditions;
use tofu_rig::train::{RateChange, TrainSettings, TrainedStages, train};

#[test]
fn training_checkpoints_resume_and_the_bundle_evaluates() {
    let model = common::face_model();
    let rig = Rig::load(&common::rig_config("synthetic-8cam.toml")).expect("rig");
    let dir = tempfile::tempdir().expect("temp dir");
    let run = dir.path().join("run");
    let bundle_path = dir.path().join("lite.safetensors");
    let mut settings = TrainSettings {
        steps: 2,
        learning_rate: 1e-3,
        // The resumed third step runs at a lower rate.
        learning_rate_changes: vec![RateChange {
            from_step: 2,
            learning_rate: 3e-4,
        }],
        subjects: 1,
        min_views: 4,
        local_vertices: 16,
        seed: 3,
        checkpoint_every: 2,
        stages: TrainedStages::All,
        local_start_noise_cm: None,
        init_from: None,
        dense_colour: Default::default(),
        // Randomised samples must resume bit for bit too.
        conditions: Conditions::Randomised,
    };
    train(model, &rig, &settings, &run, &bundle_path).expect("two steps");
    let weights_after_two = std::fs::read(run.join("checkpoint.safetensors")).expect("checkpoint");
    // A run stopped after a third step but before its checkpoint: that
    // step's log row goes, the resumed run logs it again.
    let mut log = std::fs::read_to_string(run.join("train-log.tsv")).expect("log");
    log.push_str("3\t4\t9.0\t9.0\t1.00\n");
    std::fs::write(run.join("train-log.tsv"), log).expect("log");
    settings.steps = 3;
    train(model, &rig, &settings, &run, &bundle_path).expect("resumed to three");
    let log = std::fs::read_to_string(run.join("train-log.tsv")).expect("log");
    let steps: Vec<&str> = log
        .lines()
        .skip(1)
        .map(|l| l.split('\t').next().unwrap())
        .collect();
    assert_eq!(steps, ["1", "2", "3"], "{log}");
    assert!(log.lines().skip(1).all(|l| {
        l.split('\t')
            .skip(2)
            .take(2)
            .all(|v| v.parse::<f32>().unwrap().is_finite())
    }));
    let weights_after_three =
        std::fs::read(run.join("checkpoint.safetensors")).expect("checkpoint");
    assert_ne!(
        weights_after_two, weights_after_three,
        "the third step changed no weight"
    );
    let straight = dir.path().join("straight");
    train(
        model,
        &rig,
        &settings,
        &straight,
        &dir.path().join("straight.safetensors"),
    )
    .expect("three steps in one go");
    assert!(
        weights_after_three
            == std::fs::read(straight.join("checkpoint.safetensors")).expect("checkpoint"),
        "a resumed run ended elsewhere than an uninterrupted one"
    );

    // The local stage alone, from the three-step weights, on noisy true
    // starts: only the local V2V's weights move.
    let local_run = dir.path().join("local");
    let local_settings = TrainSettings {
        steps: 1,
        stages: TrainedStages::Local,
        local_start_noise_cm: Some(0.3),
        init_from: Some(run.join("checkpoint.safetensors")),
        ..settings.clone()
    };
    train(
        model,
        &rig,
        &local_settings,
        &local_run,
        &dir.path().join("local.safetensors"),
    )
    .expect("a local-only step");
    let cpu = candle_core::Device::Cpu;
    let before = candle_core::safetensors::load(run.join("checkpoint.safetensors"), &cpu)
        .expect("checkpoint");
    let after = candle_core::safetensors::load(local_run.join("checkpoint.safetensors"), &cpu)
        .expect("checkpoint");
    let moved: Vec<&String> = before
        .iter()
        .filter(|(name, tensor)| {
            let diff = (*tensor - &after[*name]).unwrap().abs().unwrap();
            diff.max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0
        })
        .map(|(name, _)| name)
        .collect();
    assert!(!moved.is_empty(), "the local step moved nothing");
    assert!(
        moved
            .iter()
            .all(|name| name.starts_with("dense.densify_net.local_net.")),
        "{moved:?}"
    );
    let log = std::fs::read_to_string(local_run.join("train-log.tsv")).expect("log");
    assert!(log.starts_with("step\tviews\tstart_rmse_cm\t"), "{log}");

    let bundle = ModelBundle::load(&bundle_path, &candle_core::Device::Cpu).expect("bundle");
    assert!(bundle.config.shared_feature_net);
    let evaluation = evaluate(
        model,
        &rig,
        &bundle,
        &EvalSettings {
            frames: 1,
            view_counts: vec![4],
            seed: 1,
            conditions: Conditions::Studio,
            off_span_m: 0.0,
        },
    )
    .expect("evaluation");
    let rows = &evaluation.rows;
    assert!(rows.iter().any(|r| r.metric == "level 0 s2m"));
    assert!(
        rows.iter()
            .all(|r| r.stats.median_mm.is_finite() && r.stats.median_mm > 0.0)
    );
    // One curve and one per-vertex error list per view count, over every
    // output vertex.
    let vertices = bundle.hierarchy.levels[0].vertex_count;
    assert_eq!(evaluation.curves.len(), 1);
    assert_eq!(evaluation.curves[0].1.len(), vertices);
    assert!(evaluation.curves[0].1.is_sorted());
    assert_eq!(evaluation.per_vertex[0].1.len(), vertices);
}

/// The shipped model.
fn shipped() -> ModelBundle {
    ModelBundle::load(
        &common::repo_root().join("models/tofu-lite.safetensors"),
        &candle_core::Device::Cpu,
    )
    .expect("shipped model")
}

/// The shipped model without its surface refinement (faster; the scoring is
/// what is tested).
fn shipped_without_refinement() -> ModelBundle {
    shipped().without_surface_refinement()
}

/// A recording of this repository.
fn recording(path: &str) -> tofu_rig::recording::Recording {
    tofu_rig::recording::Recording::open(&common::repo_root().join(path), None)
        .unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// The outside recording of ../shared, its truth file's path and truth.
fn pathtraced_2001() -> (
    tofu_rig::recording::Recording,
    std::path::PathBuf,
    tofu_rig::eval::truth_file::TruthFile,
) {
    let shared = common::repo_root().join("../shared/recordings/pathtraced");
    let outside = tofu_rig::recording::Recording::open(&shared.join("pathtraced-2001.mcap"), None)
        .expect("outside");
    let truth_path = shared.join("pathtraced-2001_gt.npz");
    let truth = tofu_rig::eval::truth_file::TruthFile::read(&truth_path).expect("truth");
    (outside, truth_path, truth)
}

#[test]
fn recordings_are_scored_against_their_truth_in_the_recording_or_beside_it() {
    use tofu_rig::eval::FACE_REGIONS;
    use tofu_rig::eval::recording::{evaluate_recording, landmark_overlay, report};
    let model = common::face_model();
    let bundle = shipped_without_refinement();

    // The sample carries its truth: the scores agree with replay's own.
    let sample = recording("recordings/sample-8cam.mcap");
    let own = evaluate_recording(
        &sample,
        &bundle,
        model,
        None,
        Some(1),
        None,
        Probe::default(),
    )
    .expect("sample scored");
    assert_eq!(own.frames.len(), 1);
    let replayed = own.summary.median_v2v_mm.expect("replay measured it");
    assert!(
        (own.frames[0].v2v.median_mm - replayed).abs() < 1e-3,
        "{own:?}"
    );
    // Perturbed inputs: other bits, the same figures within a last-bit
    // change's spread, and the report says so.
    let perturbed = Probe {
        start_at_truth: false,
        perturb_seed: Some(1),
    };
    let moved = evaluate_recording(&sample, &bundle, model, None, Some(1), None, perturbed)
        .expect("perturbed sample scored");
    assert!(
        moved.meshes[0].0.vertices != own.meshes[0].0.vertices,
        "the perturbation reaches the mesh"
    );
    assert!(
        (moved.v2v.median_mm - own.v2v.median_mm).abs() < 0.05,
        "{} against {} mm",
        moved.v2v.median_mm,
        own.v2v.median_mm
    );
    assert!(report(&[moved], "tofu eval", "shipped", 1.0, "").contains("Perturbed"));
    assert_eq!(own.regions.len(), FACE_REGIONS.len());
    assert_eq!(own.regions.iter().map(|r| r.vertices).sum::<usize>(), 9409);
    assert!(
        own.regions.iter().all(|r| r.vertices > 100),
        "{:?}",
        own.regions
    );
    // Every stage the bundle runs is scored (without the sweep and fit: the
    // global stage, then the local stages' output), the output last and the
    // same as the whole-recording figure; the local stages bring the surface
    // nearer.
    let stages: Vec<&str> = own.stages.iter().map(|s| s.stage).collect();
    assert_eq!(stages, ["global stage", "output"]);
    assert_eq!(own.stages[1].v2v.median_mm, own.v2v.median_mm);
    assert!(
        own.stages[0].s2m.median_mm > own.s2m.median_mm,
        "{:?}",
        own.stages
    );

    // The outside recording's truth is beside it; s2m is never above v2v.
    let (outside, truth_path, truth) = pathtraced_2001();
    assert!(
        evaluate_recording(
            &outside,
            &bundle,
            model,
            None,
            Some(1),
            None,
            Probe::default()
        )
        .unwrap_err()
        .to_string()
        .contains("no reconstructed frame set has ground truth"),
        "a recording without truth is named"
    );
    let scored = evaluate_recording(
        &outside,
        &bundle,
        model,
        Some((truth_path.as_path(), &truth)),
        Some(1),
        None,
        Probe::default(),
    )
    .expect("outside scored");
    let frame = &scored.frames[0];
    assert!(frame.s2m.median_mm <= frame.v2v.median_mm, "{frame:?}");
    assert!(
        frame.v2v.median_mm > 0.1 && frame.v2v.median_mm < 30.0,
        "{frame:?}"
    );
    // Its first frame's true inner lip centres are 1.9 mm apart (numpy on
    // the truth file); the jaw landmarks are scored and summarised.
    let opening = frame
        .mouth_opening_mm
        .expect("the finest level has the lip landmarks");
    assert!((opening - 1.9).abs() < 0.1, "{frame:?}");
    let jaw = frame.jaw_landmarks_mm.expect("jaw landmarks");
    assert!(jaw > 0.0 && jaw < 30.0, "{frame:?}");
    assert_eq!(scored.widest_mouth().map(|f| f.index), Some(frame.index));
    let text = report(&[own, scored.clone()], "tofu eval", "shipped", 1.0, "");
    assert!(text.contains("| pathtraced-2001.mcap | 8 |"), "{text}");
    assert!(
        text.contains(&format!("{jaw:.2} mm (set {}, open 1.9 mm)", frame.index)),
        "{text}"
    );
    assert!(text.contains("jaw/chin"), "{text}");

    // Tracking as replay tracks: every set counted in one mode, and said.
    let tracking = bundle
        .tracking_settings(&Default::default())
        .expect("the bundle's tracking settings");
    let tracked = evaluate_recording(
        &outside,
        &bundle,
        model,
        Some((truth_path.as_path(), &truth)),
        Some(2),
        Some(tracking),
        Probe::default(),
    )
    .expect("scored when tracking");
    let counts = tracked.summary.tracking.expect("tracking counts");
    assert_eq!(counts.first, 1);
    assert_eq!(
        counts.tracked + counts.cut + counts.keyframe + counts.low_confidence,
        1
    );
    let text = report(&[tracked], "tofu eval --tracking", "shipped", 1.0, "");
    assert!(text.contains("tracking: "), "{text}");

    let picture = landmark_overlay(&outside, &scored, 0, model, &bundle).expect("overlay");
    assert!(picture.width() > 200 && picture.height() > 100);
    let green = picture.pixels().filter(|p| p.0 == [0, 200, 0]).count();
    let red = picture.pixels().filter(|p| p.0 == [230, 0, 0]).count();
    assert!(
        green > 100 && red > 100,
        "landmarks drawn: {green} green, {red} red"
    );
}

/// On an outside recording, one pass of the sweep and fit gets only part of
/// the way from where the learned stages land; further passes, each from
/// where the last ended, get further.
#[test]
fn further_passes_of_the_sweep_and_fit_go_on_from_the_first() {
    use tofu_rig::eval::recording::evaluate_recording;
    let model = common::face_model();
    let (outside, truth_path, truth) = pathtraced_2001();
    let mut bundle = shipped();
    let mut v2v = Vec::new();
    bundle.config.surface_settled = 0.0;
    for passes in [1, 2, 3] {
        bundle.config.surface_passes = passes;
        let score = evaluate_recording(
            &outside,
            &bundle,
            model,
            Some((&truth_path, &truth)),
            Some(1),
            None,
            Probe::default(),
        )
        .expect("scored");
        v2v.push(score.v2v.median_mm);
    }
    eprintln!("v2v after 1, 2, 3 passes: {v2v:?}");
    assert!(
        v2v[2] < 0.9 * v2v[0],
        "v2v with one and three passes: {v2v:?}"
    );
}

/// Started at the true mesh, the surface steps are measured on their own:
/// the global and local rows stay the networks' (millimetres off), the
/// sweep starts where the truth is, and a recording without its own truth
/// cannot be started from it.
#[test]
fn the_surface_steps_can_start_at_the_true_mesh() {
    use tofu_rig::eval::recording::{evaluate_recording, report};
    let model = common::face_model();
    let mut bundle = shipped();
    bundle.config.surface_passes = 1;
    let sample = recording("recordings/sample-8cam.mcap");
    let score = |start_at_truth| {
        let probe = Probe {
            start_at_truth,
            perturb_seed: None,
        };
        evaluate_recording(&sample, &bundle, model, None, Some(1), None, probe).expect("scored")
    };
    let (networks, truth) = (score(false), score(true));
    let stage = |s: &tofu_rig::eval::recording::RecordingScore, name: &str| {
        s.stages
            .iter()
            .find(|st| st.stage == name)
            .unwrap_or_else(|| panic!("no {name} row"))
            .v2v
            .median_mm
    };
    assert_eq!(
        stage(&networks, "local stages"),
        stage(&truth, "local stages"),
        "the networks' own row is kept"
    );
    assert!(stage(&truth, "local stages") > 1.0);
    assert!(
        stage(&truth, "surface sweep") < stage(&networks, "surface sweep"),
        "from the truth the sweep lands nearer: {} against {} mm",
        stage(&truth, "surface sweep"),
        stage(&networks, "surface sweep")
    );
    let text = report(&[truth], "tofu eval --start-at-truth", "shipped", 1.0, "");
    assert!(text.contains("Started at the truth"), "{text}");

    let tracking = bundle
        .tracking_settings(&Default::default())
        .expect("the bundle's tracking settings");
    let refused = tofu_rig::pipeline::reconstruct::Reconstructor::new(
        &bundle,
        sample.rig(),
        Some(tracking),
        &candle_core::Device::Cpu,
    )
    .expect("reconstructor")
    .start_at_truth(&bundle);
    assert!(
        refused.is_err_and(|e| e.to_string().contains("cannot track")),
        "a tracking replay cannot start every set at the truth"
    );

    let (outside, truth_path, truth) = pathtraced_2001();
    let error = evaluate_recording(
        &outside,
        &bundle,
        model,
        Some((&truth_path, &truth)),
        Some(1),
        None,
        Probe {
            start_at_truth: true,
            perturb_seed: None,
        },
    )
    .expect_err("no truth of its own to start from");
    assert!(
        error.to_string().contains("own /ground_truth/face"),
        "{error}"
    );
}

/// The surface fit keeps a wide-open jaw open: started at the true mesh of
/// a path-traced set whose mouth is open 32 mm, the output's jaw line stays
/// within a few millimetres of the truth (from the prior's mean, the fit
/// pulled it 11 mm closed).
#[test]
fn the_fit_does_not_pull_a_wide_jaw_closed() {
    use tofu_rig::eval::recording::evaluate_recording;
    let model = common::face_model();
    let bundle = shipped();
    let recording = recording("recordings/validation/pt-3102.mcap");
    let from_truth = Probe {
        start_at_truth: true,
        perturb_seed: None,
    };
    let score = evaluate_recording(&recording, &bundle, model, None, Some(3), None, from_truth)
        .expect("scored");
    let widest = score.widest_mouth().expect("a set with the mouth measured");
    let opening = widest.mouth_opening_mm.expect("opening");
    let jaw = widest.jaw_landmarks_mm.expect("jaw landmarks");
    assert!(opening > 30.0, "set {} open {opening} mm", widest.index);
    assert!(jaw < 4.0, "jaw landmarks {jaw} mm off at {opening} mm open");
}
