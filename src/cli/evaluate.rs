//! Commands that measure a model on the synthetic capture rig: `eval`,
//! `eval-temporal` and `eval-texture`; and its speed: `bench-model`.

use std::path::PathBuf;
use std::time::Instant;

use super::args::{
    ModelArgs, ReportArgs, SyntheticRigArgs, TrackingArgs, check_view_count, run_info,
};
use anyhow::{Context, bail};
use clap::Args;

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    synthetic: SyntheticRigArgs,
    /// View counts, comma-separated (each at most the rig's cameras).
    #[arg(long, value_delimiter = ',', default_value = "4,8")]
    views: Vec<usize>,
    /// Frame sets per view count.
    #[arg(long, default_value_t = 16)]
    frames: usize,
    /// Seed of the held-out poses.
    #[arg(long, default_value_t = 2024)]
    seed: u64,
    /// Capture conditions of the held-out sets: studio (the rig's cameras,
    /// fixed lighting) or randomised (as training's randomised samples).
    #[arg(long, default_value = "studio")]
    conditions: tofu_rig::train::data::Conditions,
    /// Displace every held-out face off the face model's span by this much
    /// (root mean square over the face, mm): smooth bumps no identity,
    /// expression, rigid motion or scale of the model explains.
    #[arg(long, default_value_t = 0.0)]
    off_span_mm: f32,
    #[command(flatten)]
    report: ReportArgs,
    /// PNG of the cumulative level-0 v2v error curves (full face), one per view count.
    #[arg(long)]
    plot_cdf: Option<PathBuf>,
    /// PNG of the mean per-vertex v2v error on the face, seen from the front, at the last view count of --views.
    #[arg(long)]
    heat_map: Option<PathBuf>,
    /// Evaluate on these recordings with true meshes instead of the held-out synthetic set (repeatable): each replayed as `tofu replay` does, scored per region and per frame.
    #[arg(long)]
    recording: Vec<PathBuf>,
    /// True meshes of the (one) recording as a numpy .npz (`verts`, `timestamps_ns`) [default: the recording's /ground_truth/face, else NAME_gt.npz beside it].
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Frame sets per recording (all when not given).
    #[arg(long)]
    max_sets: Option<u64>,
    /// PNG of output (red) against true (green) landmarks on three views of one set of the first recording.
    #[arg(long)]
    landmarks_picture: Option<PathBuf>,
    /// The set drawn by --landmarks-picture [default: the one with the worst jaw/chin].
    #[arg(long)]
    landmarks_set: Option<u64>,
    /// Tracking, with --recording (on the synthetic sequence: `tofu eval-temporal`).
    #[command(flatten)]
    tracking: TrackingArgs,
    /// With --recording: start the surface sweep, fit and detail of every set at its true mesh (the recording's /ground_truth/face) instead of the networks' result, to measure what those steps do on their own.
    #[arg(long, conflicts_with = "tracking")]
    start_at_truth: bool,
    /// With --recording: add seeded noise of a thousandth of an 8-bit step to every network input, to measure how far the figures move with a last-bit change (run a few seeds: the spread a choice between settings has to beat).
    #[arg(long)]
    perturb_seed: Option<u64>,
}

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    use tofu_rig::eval::{EvalSettings, evaluate, report, write_pictures};
    if !args.recording.is_empty() {
        return eval_recordings(args);
    }
    if args.perturb_seed.is_some() {
        bail!("--perturb-seed needs --recording");
    }
    if args.start_at_truth {
        bail!(
            "--start-at-truth needs --recording: the held-out synthetic sets start from the networks"
        );
    }
    if args.tracking.tracking {
        bail!(
            "--tracking needs --recording: the held-out synthetic sets are single frames (`tofu eval-temporal` measures tracking on a synthetic sequence)"
        );
    }
    let (rig, model) = args.synthetic.load()?;
    for &views in &args.views {
        check_view_count(views, &rig, &args.synthetic.rig)?;
    }
    let bundle = args.model.load()?;
    let settings = EvalSettings {
        frames: args.frames.max(1),
        view_counts: args.views.clone(),
        seed: args.seed,
        conditions: args.conditions,
        off_span_m: args.off_span_mm.max(0.0) / 1000.0,
    };
    let started = Instant::now();
    let evaluation = evaluate(&model, &rig, &bundle, &settings)?;
    let run = run_info(&args.model, &args.synthetic, started);
    let pictures = write_pictures(
        &evaluation,
        &model,
        &bundle,
        args.plot_cdf.as_deref(),
        args.heat_map.as_deref(),
    )?;
    args.report
        .publish(&report(&evaluation, &settings, &run, &pictures))
}

/// `tofu eval --recording …`: accuracy on recordings with true meshes.
fn eval_recordings(args: EvalArgs) -> anyhow::Result<()> {
    use tofu_rig::eval::recording::{evaluate_recording, landmark_overlay, overlay_frame, report};
    use tofu_rig::eval::truth_file::TruthFile;
    use tofu_rig::recording::Recording;
    if args.truth.is_some() && args.recording.len() > 1 {
        bail!(
            "--truth names the true meshes of one recording; {} given",
            args.recording.len()
        );
    }
    let model = tofu_rig::synth::FaceModel::load(&tofu_rig::synth::face_model::face_model_dir(
        args.synthetic.face_model.as_deref(),
    ))?;
    let bundle = args.model.load()?;
    let tracking = args.tracking.settings(&bundle)?;
    let started = Instant::now();
    let mut scores = Vec::new();
    let mut recordings = Vec::new();
    for path in &args.recording {
        let recording = Recording::open(path, None)?;
        let beside = path.with_file_name(format!(
            "{}_gt.npz",
            path.file_stem().unwrap_or_default().to_string_lossy()
        ));
        let truth_path = args
            .truth
            .clone()
            .or_else(|| beside.exists().then_some(beside));
        let truth = truth_path
            .as_deref()
            .map(|p| TruthFile::read(p).map(|t| (p.to_path_buf(), t)))
            .transpose()?;
        let score = evaluate_recording(
            &recording,
            &bundle,
            &model,
            truth.as_ref().map(|(p, t)| (p.as_path(), t)),
            args.max_sets,
            tracking,
            tofu_rig::pipeline::reconstruct::Probe {
                start_at_truth: args.start_at_truth,
                perturb_seed: args.perturb_seed,
            },
        )?;
        scores.push(score);
        recordings.push(recording);
    }
    let mut pictures = String::new();
    if let Some(path) = &args.landmarks_picture {
        let score = &scores[0];
        let frame = overlay_frame(score, args.landmarks_set).with_context(|| {
            format!(
                "--landmarks-set: set {:?} was not scored",
                args.landmarks_set
            )
        })?;
        landmark_overlay(&recordings[0], score, frame, &model, &bundle)?
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
        pictures = format!(
            "Landmarks of set {} of {} (its worst jaw/chin unless chosen): `{}`, three views cropped to the face and enlarged 2×: true (green) and output (red) landmark vertices, joined by yellow lines.\n\n",
            score.frames[frame].index,
            score.recording,
            path.display()
        );
    }
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let model_path = args.model.model.display().to_string();
    args.report.publish(&report(
        &scores,
        &command,
        &model_path,
        started.elapsed().as_secs_f64(),
        &pictures,
    ))
}

#[derive(Args)]
pub struct EvalTemporalArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    synthetic: SyntheticRigArgs,
    /// Frames of the performance.
    #[arg(long, default_value_t = 60)]
    frames: usize,
    /// Frames of the held still pose (jitter).
    #[arg(long, default_value_t = 20)]
    hold_frames: usize,
    /// Held-out subject seed (1…8).
    #[arg(long, default_value_t = 1)]
    subject: u64,
    /// Seed of the performance and the sensor noise.
    #[arg(long, default_value_t = 2024)]
    seed: u64,
    #[command(flatten)]
    report: ReportArgs,
    /// PNG of a few vertex trajectories (truth black, frame by frame red, best One-Euro blue, best smoother green).
    #[arg(long)]
    plot: Option<PathBuf>,
}

pub fn eval_temporal(args: EvalTemporalArgs) -> anyhow::Result<()> {
    use tofu_rig::eval::temporal::{
        TemporalEvalSettings, evaluate_temporal, plot_trajectories, reconstruct_sequences, report,
    };
    if !(1..=tofu_rig::eval::EVAL_SUBJECTS).contains(&args.subject) {
        bail!(
            "--subject {}: held-out subjects are 1…{}",
            args.subject,
            tofu_rig::eval::EVAL_SUBJECTS
        );
    }
    let (rig, model) = args.synthetic.load()?;
    let bundle = args.model.load()?;
    let settings = TemporalEvalSettings::standard(
        &rig,
        args.frames,
        args.hold_frames,
        args.subject,
        args.seed,
        bundle.config.tracking,
        bundle.reads_sweep_depths(),
    );
    let started = Instant::now();
    let sequences = reconstruct_sequences(&model, &rig, &bundle, &settings)?;
    let rows = evaluate_temporal(&sequences, &settings);
    let run = run_info(&args.model, &args.synthetic, started);
    let temporal = report(&sequences, &settings, &rows, &rig, &run);
    if let Some(path) = &args.plot {
        plot_trajectories(&sequences, &settings, &temporal.chosen_filters)
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    args.report.publish(&temporal.text)
}

#[derive(Args)]
pub struct EvalTextureArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    synthetic: SyntheticRigArgs,
    /// Views per frame set.
    #[arg(long, default_value_t = 8)]
    views: usize,
    /// Frame sets.
    #[arg(long, default_value_t = 4)]
    frames: usize,
    /// Texture side, texels.
    #[arg(long, default_value_t = 2048)]
    size: u32,
    /// Seed of the held-out poses.
    #[arg(long, default_value_t = 2024)]
    seed: u64,
    #[command(flatten)]
    report: ReportArgs,
    /// PNG contact sheet of the first frame.
    #[arg(long)]
    sheet: Option<PathBuf>,
}

pub fn eval_texture(args: EvalTextureArgs) -> anyhow::Result<()> {
    use tofu_rig::eval::texture::{TextureEvalSettings, evaluate_texture, report};
    use tofu_rig::texture::TextureSettings;
    let (rig, model) = args.synthetic.load_for_views(args.views)?;
    let bundle = args.model.load()?;
    let settings = TextureEvalSettings {
        frames: args.frames.max(1),
        views: args.views,
        bake: TextureSettings {
            size: args.size,
            ..TextureSettings::default()
        },
        seed: args.seed,
    };
    let started = Instant::now();
    let result = evaluate_texture(&model, &rig, &bundle, &settings)?;
    let run = run_info(&args.model, &args.synthetic, started);
    args.report.publish(&report(&result, &settings, &run))?;
    if let Some(path) = &args.sheet {
        result
            .contact_sheet
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

#[derive(Args)]
pub struct BenchModelArgs {
    /// The lite model: the bundle of --model on blank views of --rig's cameras.
    #[arg(long)]
    lite: bool,
    /// The reference architecture: recipe weights and hierarchy of the --fixture folder on 15 views.
    #[arg(long)]
    reference: bool,
    #[command(flatten)]
    model: ModelArgs,
    /// Rig whose cameras give the lite model's views.
    #[arg(long, default_value = super::args::DEFAULT_RIG)]
    rig: PathBuf,
    /// Reference-parity fixture folder.
    #[arg(long, default_value = "../shared/fixtures/tofu-reference-parity")]
    fixture: PathBuf,
    /// Where the networks run: cpu, or cuda / cuda:N in a build with `--features cuda`.
    #[arg(long, default_value = "cpu")]
    device: tofu_rig::model::device::ComputeDevice,
    /// Timed runs (the median per stage is printed); a GPU runs one more first, untimed (kernel compilation, allocator).
    #[arg(long, default_value_t = 1)]
    repeats: usize,
}

/// Per-stage time of the lite model and/or the reference architecture.
pub fn bench_model(args: BenchModelArgs) -> anyhow::Result<()> {
    use tofu_rig::eval::speed::{Work, blank_set, reference_set};
    let device = args.device.open()?;
    println!(
        "device {}, {} CPU threads",
        args.device,
        candle_core::utils::get_num_threads()
    );
    let both = !args.lite && !args.reference;
    if args.lite || both {
        let bundle = tofu_rig::model::bundle::ModelBundle::load(&args.model.model, &device)?;
        let rig = tofu_rig::rig::Rig::load(&args.rig)?;
        let model = tofu_rig::model::tofu::Tofu::new(&bundle, &device)?;
        let (inputs, projections) = blank_set(&bundle, &rig, &device)?;
        print_stage_medians("lite", &model, &inputs, &projections, &Work::LITE, &args)?;
    }
    if args.reference || both {
        let (model, inputs, projections) = reference_set(&args.fixture, &device)
            .with_context(|| format!("fixture {}", args.fixture.display()))?;
        print_stage_medians(
            "reference",
            &model,
            &inputs,
            &projections,
            &Work::REFERENCE,
            &args,
        )?;
    }
    Ok(())
}

fn print_stage_medians(
    label: &str,
    model: &tofu_rig::model::tofu::Tofu,
    inputs: &candle_core::Tensor,
    projections: &candle_core::Tensor,
    work: &tofu_rig::eval::speed::Work,
    args: &BenchModelArgs,
) -> anyhow::Result<()> {
    use tofu_rig::eval::speed::stage_times;
    if !inputs.device().is_cpu() {
        stage_times(model, inputs, projections, work)?;
    }
    let runs = (0..args.repeats.max(1))
        .map(|_| stage_times(model, inputs, projections, work))
        .collect::<candle_core::Result<Vec<_>>>()?;
    for (i, stage) in runs[0].iter().enumerate() {
        let mut seconds: Vec<f64> = runs.iter().map(|run| run[i].seconds).collect();
        seconds.sort_by(f64::total_cmp);
        let median = tofu_rig::eval::speed::StageTime {
            seconds: seconds[seconds.len() / 2],
            ..stage.clone()
        };
        println!("{label}: {median}");
    }
    Ok(())
}
