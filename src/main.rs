//! `tofu`: the command-line front end. Parses arguments into typed settings and
//! hands them to the library; every error is printed once, here.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};
use nalgebra::{Point3, Vector3};
use tofu_rig::rig::import::{self, LengthUnit, RigSettings};
use tofu_rig::rig::{self, Rig};

#[derive(Parser)]
#[command(
    name = "tofu",
    version,
    about = "Multi-view face capture to a mesh in one topology (ToFu)"
)]
struct Cli {
    /// More log output on stderr: -v progress of each stage, -vv every frame set.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Rig descriptions: check and import.
    #[command(subcommand)]
    Rig(RigCommand),
    /// The synthetic capture rig (face model rendered from a rig's cameras).
    #[command(subcommand)]
    Synth(SynthCommand),
    /// Record a live rig (iceoryx2 shared memory) into an MCAP file.
    Record(LiveRecordArgs),
    /// Reconstruct every frame set of a recording: rerun log, exports, summary.
    Replay(ReplayArgs),
    /// Reconstruct a running rig (iceoryx2 shared memory), newest frame set first: rerun, exports, summary.
    Live(LiveArgs),
    /// Summarise a recording and how its frames synchronize into frame sets.
    Inspect(InspectArgs),
    /// Train the lite model on the synthetic rig (resumes from the run folder).
    Train(TrainArgs),
    /// Measure a model on the held-out synthetic set; writes a markdown report.
    Eval(EvalArgs),
    /// Give a trained model the coarsest level's shape prior and global grid rotations that measure best on validation subjects.
    ShapePrior(ShapePriorArgs),
    /// Give a trained model the finest level's surface sweep (photometric refinement along normals) that measures best on validation subjects.
    SurfaceSweep(SurfaceSweepArgs),
    /// Give a model with a surface sweep the surface fit (a shape prior of a finer level fitted to the swept surface, then swept again) that measures best on validation subjects.
    SurfaceFit(SurfaceFitArgs),
    /// Temporal stability on a synthetic 30 fps sequence: frame by frame vs the One-Euro filter vs the smoother.
    EvalTemporal(EvalTemporalArgs),
    /// Bake textures on the held-out synthetic set and score them against the ground-truth albedo.
    EvalTexture(EvalTextureArgs),
    /// Check this port against a reference-parity fixture folder; non-zero exit if any output is over its tolerance.
    Parity {
        /// Fixture folder (cameras.json, views, weights_manifest.json, outputs.safetensors, parity_report.json).
        dir: PathBuf,
        /// Check this reference-architecture bundle's weights and hierarchy
        /// (e.g. from `tofu convert-reference`) instead of the fixture's recipe.
        #[arg(long)]
        bundle: Option<PathBuf>,
    },
    /// Convert the reference implementation's released checkpoints and resampling pickle into a model bundle.
    ConvertReference(ConvertReferenceArgs),
}

#[derive(Args)]
struct ConvertReferenceArgs {
    /// Global model checkpoint (torch zip archive).
    #[arg(long, default_value = "sparse_model.pth.tar")]
    sparse: PathBuf,
    /// Dense model checkpoint (torch zip archive).
    #[arg(long, default_value = "dense_model.pth.tar")]
    dense: PathBuf,
    /// Mesh hierarchy pickle.
    #[arg(long, default_value = "resampling_matrices_with_normals.pkl")]
    resampling: PathBuf,
    /// Bundle to write.
    #[arg(long, default_value = "models/tofu-reference.safetensors")]
    out: PathBuf,
}

/// Temporal filters selectable on the command line.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum MeshFilter {
    /// Every frame set reconstructed independently.
    None,
    /// The causal One-Euro filter (`tofu_rig::temporal`).
    OneEuro,
    /// The non-causal Gaussian smoother, ±2 frames, σ 1 (replay only: each mesh comes out 2 sets later).
    Smoother,
}

#[derive(Args)]
struct ReplayArgs {
    #[command(flatten)]
    source: RecordingArgs,
    /// Model bundle.
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    model: PathBuf,
    /// Stop after this many frame sets.
    #[arg(long)]
    max_sets: Option<u64>,
    /// Skip the bundle's surface sweep of the finest level and the surface fit that follows it: about 3 s less per 8-view frame set on 2 cores, the networks' mesh as it is, twice the surface distance and 1.6× the v2v (docs/training.md).
    #[arg(long)]
    no_surface_sweep: bool,
    /// Machine-readable summary (JSON).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Frame sets buffered between stages.
    #[arg(long, default_value_t = 2)]
    queue: usize,
    #[command(flatten)]
    sinks: SinkArgs,
    #[command(flatten)]
    tracking: TrackingArgs,
}

#[derive(Args)]
struct LiveArgs {
    /// Rig description (names the services to subscribe to).
    #[arg(long)]
    rig: PathBuf,
    /// Model bundle.
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    model: PathBuf,
    /// Also record every received frame (raw, LZ4) into this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Stop this many seconds after the first frame.
    #[arg(long)]
    seconds: Option<f64>,
    /// Stop when no frame arrived for this many seconds.
    #[arg(long)]
    idle_timeout_s: Option<f64>,
    /// Stop once every camera delivered this many frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Reconstruct only complete frame sets.
    #[arg(long)]
    complete_only: bool,
    /// Skip the bundle's surface sweep of the finest level and the surface fit that follows it: about 3 s less per 8-view frame set on 2 cores, the networks' mesh as it is, twice the surface distance and 1.6× the v2v (docs/training.md).
    #[arg(long)]
    no_surface_sweep: bool,
    /// Write rerun's chunk manifest (the .rrd footer, for random access) into --rrd: rerun keeps it in memory until the file closes, so memory grows with the session; without it memory stays flat and `rerun rrd optimize` adds it afterwards.
    #[arg(long, requires = "rrd")]
    rrd_manifest: bool,
    /// Seconds between samples of counters and memory (in the report).
    #[arg(long, default_value_t = 10.0)]
    sample_every_s: f64,
    /// Machine-readable summary (JSON).
    #[arg(long)]
    report: Option<PathBuf>,
    #[command(flatten)]
    sinks: SinkArgs,
    #[command(flatten)]
    tracking: TrackingArgs,
}

/// Tracking mode (replay and live); unset values come from the model bundle
/// (`docs/temporal.md`).
#[derive(Args)]
struct TrackingArgs {
    /// Track: start each frame set from the previous mesh and run only the local stages, falling back to the whole network when unsure, after a cut and at keyframes.
    #[arg(long)]
    tracking: bool,
    /// Local levels refined when tracking (1: the coarsest refined level only, finer ones upsampled).
    #[arg(long, requires = "tracking")]
    tracking_levels: Option<usize>,
    /// Whole network after this many tracked sets (0: only when needed).
    #[arg(long, requires = "tracking")]
    keyframe_every: Option<u32>,
    /// Fall back when the tracked soft-argmax spread exceeds the last full set's by this factor.
    #[arg(long, requires = "tracking")]
    max_spread_ratio: Option<f32>,
    /// Fall back when the tracked refinement moved the vertices farther than the last full set's by this factor.
    #[arg(long, requires = "tracking")]
    max_shift_ratio: Option<f32>,
    /// Fall back when the views' disagreement at the tracked points differs from the last full set's by more than this share, either way.
    #[arg(long, requires = "tracking")]
    max_disagreement_change: Option<f32>,
    /// A gap in capture time longer than this (s) is a cut: the whole network runs.
    #[arg(long, requires = "tracking")]
    max_gap_s: Option<f64>,
}

impl TrackingArgs {
    /// The tracking settings, or `None` without `--tracking`.
    fn settings(
        &self,
        bundle: &tofu_rig::model::bundle::ModelBundle,
    ) -> anyhow::Result<Option<tofu_rig::tracking::TrackingSettings>> {
        if !self.tracking {
            return Ok(None);
        }
        let mut settings = bundle.config.tracking;
        if let Some(levels) = self.tracking_levels {
            let refinable = bundle.hierarchy.levels.len().saturating_sub(2);
            if levels == 0 || levels > refinable {
                bail!("--tracking-levels {levels}: the model refines 1 to {refinable} levels");
            }
            settings.refined_levels = levels;
        }
        if let Some(n) = self.keyframe_every {
            settings.keyframe_every = n;
        }
        for (name, value) in [
            ("--max-spread-ratio", self.max_spread_ratio),
            ("--max-shift-ratio", self.max_shift_ratio),
            ("--max-disagreement-change", self.max_disagreement_change),
        ] {
            if value.is_some_and(|v| !(v.is_finite() && v > 0.0)) {
                bail!("{name} must be a positive number");
            }
        }
        settings.max_spread_ratio = self.max_spread_ratio.unwrap_or(settings.max_spread_ratio);
        settings.max_shift_ratio = self.max_shift_ratio.unwrap_or(settings.max_shift_ratio);
        settings.max_disagreement_change = self
            .max_disagreement_change
            .unwrap_or(settings.max_disagreement_change);
        if let Some(gap) = self.max_gap_s {
            if !(gap.is_finite() && gap > 0.0) {
                bail!("--max-gap-s must be a positive number of seconds");
            }
            settings.max_gap_s = gap;
        }
        Ok(Some(settings))
    }
}

/// Where reconstructed meshes go (replay and live).
#[derive(Args)]
struct SinkArgs {
    /// Write the rerun log to this .rrd file.
    #[arg(long)]
    rrd: Option<PathBuf>,
    /// Start a rerun viewer and log to it.
    #[arg(long, conflicts_with_all = ["rrd", "connect"])]
    spawn: bool,
    /// Log to a running rerun viewer (gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, conflicts_with = "rrd")]
    connect: Option<String>,
    /// Folder for one OBJ per frame set (same topology, UVs).
    #[arg(long)]
    out: Option<PathBuf>,
    /// USD ASCII point cache (.usda) of all frame sets.
    #[arg(long)]
    usd: Option<PathBuf>,
    /// Leave the camera images out of the rerun log.
    #[arg(long)]
    no_images: bool,
    /// Log the coarser hierarchy levels too.
    #[arg(long)]
    levels: bool,
    /// Log the face model's 68 landmarks on the mesh (their indices are read from the face model's vertex_indices.json).
    #[arg(long)]
    landmarks: bool,
    /// ICT-FaceKit folder for --landmarks [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long, requires = "landmarks")]
    face_model: Option<PathBuf>,
    /// Temporal filter of the output mesh: none (each frame set on its own), one-euro (causal) or smoother (non-causal, replay only); settings from docs/eval-temporal.md.
    #[arg(long, value_enum, default_value_t = MeshFilter::None)]
    filter: MeshFilter,
    /// Bake an albedo texture per frame set into this folder (PNG in the mesh's UV layout; logged to rerun on the mesh).
    #[arg(long)]
    texture: Option<PathBuf>,
    /// Texture side, texels.
    #[arg(long, default_value_t = 1024)]
    texture_size: u32,
    /// With --texture, also write the geometry map (world position per texel, metres, OpenEXR).
    #[arg(long)]
    geometry_map: bool,
}

#[derive(Args)]
struct EvalArgs {
    /// Model bundle.
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    model: PathBuf,
    /// Rig whose cameras render the evaluation views.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
    /// View counts, comma-separated (each at most the rig's cameras).
    #[arg(long, value_delimiter = ',', default_value = "4,8")]
    views: Vec<usize>,
    /// Frame sets per view count.
    #[arg(long, default_value_t = 16)]
    frames: usize,
    /// Seed of the held-out poses.
    #[arg(long, default_value_t = 2024)]
    seed: u64,
    /// Markdown report to write (printed too).
    #[arg(long)]
    report: Option<PathBuf>,
    /// PNG of the cumulative level-0 v2v error curves (full face), one per view count.
    #[arg(long)]
    plot_cdf: Option<PathBuf>,
    /// PNG of the mean per-vertex v2v error on the face, seen from the front, at the last view count of --views.
    #[arg(long)]
    heat_map: Option<PathBuf>,
}

#[derive(Args)]
struct ShapePriorArgs {
    /// Trained model bundle (any prior it has is replaced).
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    model: PathBuf,
    /// Where to write the bundle with the chosen prior (may be --model).
    #[arg(long)]
    out: PathBuf,
    /// Rig whose cameras render the validation views.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
    /// Training-range identities whose shapes build the prior.
    #[arg(long, default_value_t = 400)]
    subjects: usize,
    /// Random expressions per identity.
    #[arg(long, default_value_t = 10)]
    expressions: usize,
    /// Component counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "10,20,40")]
    components: Vec<usize>,
    /// Noise variances to try (model units², per coordinate), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0.3,1,3,10")]
    noise_variances: Vec<f32>,
    /// Global grid counts to try, comma-separated (1 = unrotated only).
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    rotations: Vec<usize>,
    /// Validation subjects (seeds from 2 000 000).
    #[arg(long, default_value_t = 8)]
    validation_subjects: u64,
    /// Rendered validation frame sets.
    #[arg(long, default_value_t = 16)]
    frames: usize,
    /// Views per validation frame set.
    #[arg(long, default_value_t = 8)]
    views: usize,
    /// Seed of the validation poses and views.
    #[arg(long, default_value_t = 5)]
    seed: u64,
    /// Markdown report to write (printed too).
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Args)]
struct SurfaceSweepArgs {
    /// Trained model bundle (any sweep it has is replaced).
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    model: PathBuf,
    /// Where to write the bundle with the chosen sweep (may be --model).
    #[arg(long)]
    out: PathBuf,
    /// Rig whose cameras render the validation views.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
    /// Half ranges to try, mm, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "4")]
    half_ranges_mm: Vec<f32>,
    /// Offsets per side of the surface.
    #[arg(long, default_value_t = 6)]
    steps_per_side: usize,
    /// Round counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "2,4,6,8")]
    rounds: Vec<usize>,
    /// Cost pooling pass counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pooling_passes: Vec<usize>,
    /// Facing thresholds to try (cosine between normal and camera direction), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0.6,0.7,0.8")]
    min_facings: Vec<f32>,
    /// Tangent-patch spacings to try, mm, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "3,4")]
    patch_spacings_mm: Vec<f32>,
    /// Validation subjects (seeds from 2 000 000).
    #[arg(long, default_value_t = 8)]
    validation_subjects: u64,
    /// Rendered validation frame sets.
    #[arg(long, default_value_t = 16)]
    frames: usize,
    /// Views per validation frame set.
    #[arg(long, default_value_t = 8)]
    views: usize,
    /// Seed of the validation poses and views.
    #[arg(long, default_value_t = 6)]
    seed: u64,
    /// Markdown report to write (printed too).
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Args)]
struct SurfaceFitArgs {
    /// Model bundle with a surface sweep (any fit it has is replaced).
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    model: PathBuf,
    /// Where to write the bundle with the chosen fit (may be --model).
    #[arg(long)]
    out: PathBuf,
    /// Rig whose cameras render the validation views.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
    /// Hierarchy level the prior spans (1 = the level above the finest).
    #[arg(long, default_value_t = 1)]
    level: usize,
    /// Training-range identities whose shapes build the prior.
    #[arg(long, default_value_t = 200)]
    subjects: usize,
    /// Random expressions per identity.
    #[arg(long, default_value_t = 8)]
    expressions: usize,
    /// Component counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "60,100")]
    components: Vec<usize>,
    /// Standard deviations of the swept surface along its normals to try, mm, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1.25,1.5,2")]
    normal_sigmas_mm: Vec<f32>,
    /// Huber thresholds to try, standard deviations along the normal, comma-separated (0 = none); points beyond it are left out in the second half of the iterations.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    outlier_sigmas: Vec<f32>,
    /// Gauss–Newton iteration counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "30")]
    iterations: Vec<usize>,
    /// Weightings of the swept points by the depth of their sweep cost minimum to try, comma-separated: `none`, or `ZERO:FULL` (weight 0 at depth ZERO and below, 1 from FULL; depths 0…1).
    #[arg(long, value_delimiter = ',', default_value = "none,0.5:0.8", value_parser = parse_depth_weighting)]
    depth_weightings: Vec<Option<tofu_rig::model::surface_fit::DepthWeighting>>,
    /// Resweep round counts up to this many are tried (0 included).
    #[arg(long, default_value_t = 2)]
    max_resweep_rounds: usize,
    /// Validation subjects (seeds from 2 000 000).
    #[arg(long, default_value_t = 8)]
    validation_subjects: u64,
    /// Rendered validation frame sets.
    #[arg(long, default_value_t = 16)]
    frames: usize,
    /// Views per validation frame set.
    #[arg(long, default_value_t = 8)]
    views: usize,
    /// Seed of the validation poses and views.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Markdown report to write (printed too).
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Args)]
struct EvalTemporalArgs {
    /// Model bundle.
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    model: PathBuf,
    /// Rig whose cameras render the sequence.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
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
    /// Markdown report to write (printed too).
    #[arg(long)]
    report: Option<PathBuf>,
    /// PNG of a few vertex trajectories (truth black, frame by frame red, best One-Euro blue, best smoother green).
    #[arg(long)]
    plot: Option<PathBuf>,
}

#[derive(Args)]
struct EvalTextureArgs {
    /// Model bundle.
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    model: PathBuf,
    /// Rig whose cameras render the evaluation views.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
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
    /// Markdown report to write (printed too).
    #[arg(long)]
    report: Option<PathBuf>,
    /// PNG contact sheet of the first frame.
    #[arg(long)]
    sheet: Option<PathBuf>,
}

#[derive(Args)]
struct TrainArgs {
    /// Rig whose cameras render the training views.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
    /// Run folder: checkpoint, state and training log (resumed when present).
    #[arg(long, default_value = "runs/lite")]
    run: PathBuf,
    /// Model bundle written at every checkpoint.
    #[arg(long, default_value = "models/tofu-lite.safetensors")]
    bundle: PathBuf,
    /// Total steps.
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    /// Adam learning rate from the first step.
    #[arg(long, default_value_t = 1e-3)]
    learning_rate: f64,
    /// A later learning rate from a step on, STEP=RATE (e.g. 2100=3e-4); repeatable.
    #[arg(long, value_name = "STEP=RATE")]
    learning_rate_from: Vec<tofu_rig::train::RateChange>,
    /// Training subjects.
    #[arg(long, default_value_t = 32)]
    subjects: usize,
    /// Fewest views per sample.
    #[arg(long, default_value_t = 4)]
    min_views: usize,
    /// Vertices per refined level in each step's loss.
    #[arg(long, default_value_t = 256)]
    local_vertices: usize,
    /// Sampling seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 25)]
    checkpoint_every: u64,
    /// Networks that learn (local: the local V2V alone, the rest frozen).
    #[arg(long, value_enum, default_value_t = tofu_rig::train::TrainedStages::All)]
    stages: tofu_rig::train::TrainedStages,
    /// Start the local stage's chain at the true coarsest vertices plus
    /// Gaussian noise of this σ per axis (cm) instead of the global output.
    #[arg(long)]
    local_start_noise_cm: Option<f64>,
    /// Weights a new run starts from (a run's checkpoint.safetensors).
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Colour the local stage samples beside the features (raw: the network
    /// input; contrast: normalised over each vertex's grid per view).
    #[arg(long, value_enum, default_value_t = tofu_rig::model::bundle::DenseColour::None)]
    dense_colour: tofu_rig::model::bundle::DenseColour,
}

#[derive(Args)]
struct InspectArgs {
    #[command(flatten)]
    source: RecordingArgs,
}

/// A recording, the part of it read, and which frame sets count.
#[derive(Args)]
struct RecordingArgs {
    /// MCAP recording.
    recording: PathBuf,
    /// Rig TOML [default: the recording's rig.toml attachment].
    #[arg(long)]
    rig: Option<PathBuf>,
    /// Start, seconds from the first message.
    #[arg(long)]
    start_s: Option<f64>,
    /// End, seconds from the first message.
    #[arg(long)]
    end_s: Option<f64>,
    /// Use only complete frame sets (else sets with at least the rig's minimum views too).
    #[arg(long)]
    complete_only: bool,
}

impl RecordingArgs {
    /// The recording opened (checked against the rig when one is given).
    fn open(&self) -> anyhow::Result<tofu_rig::recording::Recording> {
        let given = self.rig.as_deref().map(Rig::load).transpose()?;
        Ok(tofu_rig::recording::Recording::open(
            &self.recording,
            given.as_ref(),
        )?)
    }

    /// The selected time range of `recording`.
    fn range(&self, recording: &tofu_rig::recording::Recording) -> tofu_rig::recording::TimeRange {
        let (first_ns, _) = recording.time_span_ns().unwrap_or((0, 0));
        let at = |s: Option<f64>| s.map(|s| first_ns.saturating_add((s * 1e9).max(0.0) as u64));
        tofu_rig::recording::TimeRange {
            start_ns: at(self.start_s),
            end_ns: at(self.end_s),
        }
    }
}

#[derive(Args)]
struct LiveRecordArgs {
    /// Rig description (names the services to subscribe to).
    #[arg(long)]
    rig: PathBuf,
    /// Output MCAP file.
    #[arg(short, long)]
    output: PathBuf,
    /// Image storage: raw (lossless, as received), png (lossless) or jpeg.
    #[arg(long, default_value = "raw", value_parser = ["raw", "png", "jpeg"])]
    format: String,
    /// JPEG quality (1–100).
    #[arg(long, default_value_t = 90)]
    quality: u8,
    /// Stop once every camera delivered this many frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Stop this many seconds after the first frame.
    #[arg(long)]
    seconds: Option<f64>,
    /// Stop when no frame arrived for this many seconds.
    #[arg(long)]
    idle_timeout_s: Option<f64>,
    /// Frames buffered between receiving and writing.
    #[arg(long, default_value_t = 64)]
    queue: usize,
    /// Chunk compression: lz4 (keeps up with raw frames), zstd (smaller) or none.
    #[arg(long, default_value = "lz4", value_parser = ["lz4", "zstd", "none"])]
    compression: String,
}

#[derive(Subcommand)]
enum SynthCommand {
    /// Render one frame of a sampled subject in every view into a contact sheet PNG.
    Sheet(SheetArgs),
    /// Render a 30 fps performance and write it as an MCAP recording with ground truth.
    Record(RecordArgs),
}

#[derive(Args)]
struct RecordArgs {
    /// Rig description.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
    /// Seed of the subject (identity and appearance).
    #[arg(long, default_value_t = 1)]
    subject_seed: u64,
    /// Seed of the performance (expressions, motion, noise, faults).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Length, seconds.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Frame rate [default: the rig's].
    #[arg(long)]
    fps: Option<f64>,
    /// Image storage: jpeg, png (lossless) or raw (rgb8).
    #[arg(long, default_value = "jpeg", value_parser = ["jpeg", "png", "raw"])]
    format: String,
    /// JPEG quality (1–100).
    #[arg(long, default_value_t = 85)]
    quality: u8,
    /// Sensor noise, 8-bit units.
    #[arg(long, default_value_t = 1.5)]
    noise: f32,
    /// Per-camera clock offset, drawn from ±this, ms.
    #[arg(long, default_value_t = 0.0)]
    clock_offset_ms: f64,
    /// Per-image timestamp jitter, drawn from ±this, ms.
    #[arg(long, default_value_t = 0.0)]
    jitter_ms: f64,
    /// Probability of dropping each image.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Leave trigger counters out (frames then match by time only).
    #[arg(long)]
    no_trigger: bool,
    /// Per-camera exposure gains drawn from 1 ± this.
    #[arg(long, default_value_t = 0.0)]
    exposure_spread: f32,
    /// Output MCAP file.
    #[arg(short, long)]
    output: PathBuf,
}

#[derive(Args)]
struct SheetArgs {
    /// Rig description.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
    /// Seed of the subject and its pose.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Views per row.
    #[arg(long, default_value_t = 4)]
    columns: u32,
    /// Output PNG.
    #[arg(short, long)]
    output: PathBuf,
    /// Also write the subject's albedo texture (UV layout) to this PNG.
    #[arg(long)]
    albedo: Option<PathBuf>,
}

#[derive(Subcommand)]
enum RigCommand {
    /// Load and validate a rig TOML, then print its cameras and coverage.
    Check {
        /// Rig description (rig-config/*.toml).
        rig: PathBuf,
    },
    /// Convert calibration files into a rig TOML (validated, then summarised).
    Import(ImportArgs),
}

#[derive(Args)]
struct ImportArgs {
    /// Calibration files: one reference calibration JSON (all cameras), or one
    /// OpenCV/ROS CameraInfo YAML per camera.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output rig TOML.
    #[arg(short, long)]
    output: PathBuf,
    /// Unit of the translations in the inputs [default: cm for reference JSON, m for YAML].
    #[arg(long, value_parser = parse_unit)]
    units: Option<LengthUnit>,
    /// Rig name [default: the output file stem].
    #[arg(long)]
    name: Option<String>,
    /// Nominal frame rate, frames per second.
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    /// Largest timestamp spread of one frame set, milliseconds.
    #[arg(long, default_value_t = 1.0)]
    sync_tolerance_ms: f64,
    /// Fewest views to reconstruct a frame set [default: half the cameras, at least 2].
    #[arg(long)]
    min_views: Option<usize>,
    /// Capture volume centre "x,y,z" in metres [default: where the optical axes converge].
    #[arg(long, value_parser = parse_vector)]
    volume_centre: Option<Vector3<f64>>,
    /// Capture volume size "x,y,z" in metres.
    #[arg(long, value_parser = parse_vector, default_value = "0.3,0.3,0.3")]
    volume_size: Vector3<f64>,
}

fn parse_unit(text: &str) -> Result<LengthUnit, String> {
    text.parse()
}

fn parse_vector(text: &str) -> Result<Vector3<f64>, String> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("expected three comma-separated numbers: {e}"))?;
    match values[..] {
        [x, y, z] => Ok(Vector3::new(x, y, z)),
        _ => Err(format!(
            "expected three comma-separated numbers, got {}",
            values.len()
        )),
    }
}

fn main() -> ExitCode {
    // Output piped into `head` ends the program quietly, as with other tools.
    // SAFETY: done first, before any thread exists; SIG_DFL is a valid handler.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    let level = match cli.verbose {
        0 => tracing::Level::WARN,
        1 => tracing::Level::INFO,
        _ => tracing::Level::DEBUG,
    };
    tracing_subscriber::fmt()
        .with_max_level(level)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    // iceoryx2 warns about its missing optional config file on every start.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {}", tofu_rig::error_report(&error));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Rig(RigCommand::Check { rig }) => {
            let rig = Rig::load(&rig)?;
            print!("{}", rig::check_report(&rig));
            Ok(())
        }
        Command::Rig(RigCommand::Import(args)) => import_rig(args),
        Command::Synth(SynthCommand::Sheet(args)) => synth_sheet(args),
        Command::Synth(SynthCommand::Record(args)) => synth_record(args),
        Command::Record(args) => record_live(args),
        Command::Inspect(args) => inspect(args),
        Command::Train(args) => train(args),
        Command::Replay(args) => replay(args),
        Command::Live(args) => live(args),
        Command::Eval(args) => eval(args),
        Command::ShapePrior(args) => shape_prior(args),
        Command::SurfaceSweep(args) => surface_sweep(args),
        Command::SurfaceFit(args) => surface_fit(args),
        Command::EvalTexture(args) => eval_texture(args),
        Command::EvalTemporal(args) => eval_temporal(args),
        Command::Parity { dir, bundle } => parity(&dir, bundle.as_deref()),
        Command::ConvertReference(args) => convert_reference(args),
    }
}

/// The face model from the flag, `$TOFU_FACE_MODEL` or the default folder.
fn load_face_model(
    explicit: Option<&std::path::Path>,
) -> anyhow::Result<tofu_rig::synth::FaceModel> {
    use tofu_rig::synth::face_model::face_model_dir;
    Ok(tofu_rig::synth::FaceModel::load(&face_model_dir(explicit))?)
}

/// The bundle replay and live reconstruct with, its surface sweep dropped
/// when asked.
fn load_reconstruction_bundle(
    path: &std::path::Path,
    no_surface_sweep: bool,
) -> anyhow::Result<tofu_rig::model::bundle::ModelBundle> {
    let mut bundle = tofu_rig::model::bundle::ModelBundle::load(path, &candle_core::Device::Cpu)?;
    if no_surface_sweep {
        // The surface fit fits the swept surface: it goes with the sweep.
        bundle.config.surface_sweep = None;
        bundle.config.surface_fit = None;
        bundle.surface_prior = None;
    }
    Ok(bundle)
}

fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    use tofu_rig::pipeline::replay::{ReplaySettings, replay};

    let recording = args.source.open()?;
    let bundle = load_reconstruction_bundle(&args.model, args.no_surface_sweep)?;
    let settings = ReplaySettings {
        range: args.source.range(&recording),
        max_sets: args.max_sets,
        complete_only: args.source.complete_only,
        queue: args.queue,
        sinks: sink_settings(&args.sinks, true)?,
        tracking: args.tracking.settings(&bundle)?,
    };
    let expected = recording.image_counts().into_iter().max().unwrap_or(0);
    let expected = args.max_sets.map_or(expected, |m| m.min(expected));
    let bar = indicatif::ProgressBar::new(expected);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} frame sets, {per_sec} [{elapsed_precise} < {eta_precise}]",
        )
        .expect("valid template"),
    );
    let summary = replay(&recording, &bundle, &settings, &|done| {
        bar.set_position(done)
    })?;
    bar.finish_and_clear();
    print_replay_summary(&summary, recording.rig());
    if let Some(path) = &args.sinks.rrd {
        println!("rerun log: {}", path.display());
    }
    if let Some(path) = &args.report {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if summary.sets_reconstructed == 0 {
        anyhow::bail!(
            "{}: no frame set reconstructed ({} emitted, {} failed, {} skipped by the synchronizer, {} frames read)",
            summary.recording,
            summary.sets_emitted,
            summary.failed.len(),
            summary.skipped.len(),
            summary.frames_per_camera.iter().sum::<u64>()
        );
    }
    Ok(())
}

/// The sinks `args` ask for; `rrd_manifest`: write rerun's chunk manifest
/// into an .rrd (memory grows with the recording until it is closed).
fn sink_settings(
    args: &SinkArgs,
    rrd_manifest: bool,
) -> anyhow::Result<tofu_rig::pipeline::stages::SinkSettings> {
    use tofu_rig::pipeline::stages::{SinkSettings, TextureOutput};
    use tofu_rig::temporal::TemporalFilter;
    use tofu_rig::texture::TextureSettings;
    use tofu_rig::viz::RerunTarget;

    Ok(SinkSettings {
        rerun: match (&args.rrd, args.spawn, &args.connect) {
            (Some(path), _, _) => Some(RerunTarget::Save {
                path: path.clone(),
                manifest: rrd_manifest,
            }),
            (None, true, _) => Some(RerunTarget::Spawn),
            (None, false, Some(url)) => Some(RerunTarget::Connect(url.clone())),
            (None, false, None) => None,
        },
        log_images: !args.no_images,
        log_levels: args.levels,
        landmarks: args
            .landmarks
            .then(|| {
                tofu_rig::synth::face_model::landmark_indices(
                    &tofu_rig::synth::face_model::face_model_dir(args.face_model.as_deref()),
                )
            })
            .transpose()?,
        obj_dir: args.out.clone(),
        usd: args.usd.clone(),
        filter: match args.filter {
            MeshFilter::None => None,
            MeshFilter::OneEuro => Some(TemporalFilter::OneEuro(
                tofu_rig::temporal::MeshFilterSettings::default(),
            )),
            MeshFilter::Smoother => Some(TemporalFilter::DEFAULT_SMOOTHER),
        },
        texture: args.texture.clone().map(|dir| TextureOutput {
            dir,
            settings: TextureSettings {
                size: args.texture_size,
                ..TextureSettings::default()
            },
            geometry_map: args.geometry_map,
        }),
    })
}

fn print_replay_summary(s: &tofu_rig::pipeline::replay::ReplaySummary, rig: &Rig) {
    println!("{}: rig `{}`", s.recording, rig.name);
    if let Some(truncation) = &s.truncated {
        println!("truncated: {truncation}");
    }
    let frames: Vec<String> = rig
        .cameras
        .iter()
        .zip(&s.frames_per_camera)
        .map(|(c, n)| format!("{} {n}", c.name))
        .collect();
    println!("frames in: {}", frames.join(", "));
    println!(
        "frame sets: {} emitted, {} reconstructed, {} failed, {} skipped by the synchronizer{}",
        s.sets_emitted,
        s.sets_reconstructed,
        s.failed.len(),
        s.skipped.len(),
        if s.stopped_at_max_sets {
            " (stopped at --max-sets)"
        } else {
            ""
        }
    );
    for f in &s.failed {
        println!(
            "  failed set {} at {} ns: {}",
            f.index, f.reference_ns, f.reason
        );
    }
    print_left_out(&s.views_left_out);
    for k in &s.skipped {
        println!(
            "  skipped set at {} ns (trigger {:?}, cameras {:?}): {}",
            k.reference_ns, k.trigger, k.cameras, k.reason
        );
    }
    for e in &s.unreadable_messages {
        println!("  unreadable: {e}");
    }
    println!("{:.2} frame sets/s over {:.1} s", s.fps, s.seconds);
    print_tracking(s.tracking);
    print_latencies(&s.latency);
    if let Some(m) = s.median_v2v_mm {
        println!(
            "error against ground truth ({} sets): median v2v {m:.2} mm",
            s.sets_with_ground_truth
        );
    }
}

fn live(args: LiveArgs) -> anyhow::Result<()> {
    use tofu_rig::pipeline::live::{LiveSettings, run_live};
    use tofu_rig::pipeline::record::StopWhen;

    let rig = Rig::load(&args.rig)?;
    let bundle = load_reconstruction_bundle(&args.model, args.no_surface_sweep)?;
    let sample_every = seconds(Some(args.sample_every_s), "--sample-every-s")?
        .unwrap_or(std::time::Duration::from_secs(10));
    let settings = LiveSettings {
        stop: StopWhen {
            frames_per_camera: args.frames,
            duration: seconds(args.seconds, "--seconds")?,
            idle: seconds(args.idle_timeout_s, "--idle-timeout-s")?,
        },
        complete_only: args.complete_only,
        sinks: sink_settings(&args.sinks, args.rrd_manifest)?,
        tracking: args.tracking.settings(&bundle)?,
        record: args.record.clone(),
        sample_every,
        ..LiveSettings::default()
    };
    eprintln!(
        "live: rig `{}` ({} cameras){}; Ctrl-C stops",
        rig.name,
        rig.cameras.len(),
        args.record
            .as_ref()
            .map(|p| format!(", recording into {}", p.display()))
            .unwrap_or_default()
    );
    let summary = run_live(&rig, &bundle, &settings)?;
    print_live_summary(&summary);
    if let Some(path) = &args.report {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn print_live_summary(s: &tofu_rig::pipeline::live::LiveSummary) {
    println!(
        "live rig `{}`: {:.1} s, stopped by {:?}",
        s.rig, s.seconds, s.stopped_by
    );
    println!(
        "frame sets: {} emitted ({} complete, {} incomplete), {} skipped by the synchronizer; {} reconstructed, {} replaced by newer sets, {} failed",
        s.sets_emitted,
        s.sync.complete_sets,
        s.sync.incomplete_sets,
        s.sync.skipped_sets,
        s.sets_reconstructed,
        s.sets_replaced,
        s.failed.len()
    );
    println!(
        "{:<10} {:>9} {:>8} {:>8} {:>10} {:>6} {:>9} {:>10} {:>9}",
        "camera",
        "received",
        "in sets",
        "missing",
        "duplicate",
        "late",
        "unmatched",
        "trig gaps",
        "recorded"
    );
    for (camera, counts) in s.cameras.iter().zip(&s.sync.cameras) {
        println!(
            "{:<10} {:>9} {:>8} {:>8} {:>10} {:>6} {:>9} {:>10} {:>9}",
            camera.name,
            counts.received,
            counts.in_sets,
            counts.missing,
            counts.duplicate,
            counts.late,
            counts.unmatched,
            camera.trigger_gaps,
            camera.recorded
        );
    }
    for f in &s.failed {
        println!(
            "  failed set {} at {} ns: {}",
            f.index, f.reference_ns, f.reason
        );
    }
    print_left_out(&s.views_left_out);
    let views: Vec<String> = s
        .views_used
        .iter()
        .map(|(views, sets)| format!("{sets} with {views} views"))
        .collect();
    println!("reconstructed: {}", views.join(", "));
    println!("{:.2} frame sets/s", s.fps);
    print_tracking(s.tracking);
    print_latencies(&s.latency);
    if let Some(last) = s.samples.last().and_then(|l| l.rss_mib) {
        let first = s.samples.iter().find_map(|l| l.rss_mib).unwrap_or(last);
        println!("resident memory: {first:.0} MiB at start, {last:.0} MiB at the end");
    }
    if let Some(path) = &s.recording {
        println!("frames recorded into {path}");
    }
}

fn print_left_out(left_out: &[tofu_rig::pipeline::stages::LeftOutViews]) {
    for l in left_out {
        println!(
            "  view left out of {} reconstructed sets (first: set {}): {}",
            l.sets, l.first_set, l.reason
        );
    }
}

fn print_tracking(counts: Option<tofu_rig::tracking::TrackingCounts>) {
    if let Some(c) = counts {
        println!(
            "tracking: {} sets tracked; whole network for {} (first {}, after a cut {}, keyframes {}, unsure when tracked {})",
            c.tracked,
            c.first + c.cut + c.keyframe + c.low_confidence,
            c.first,
            c.cut,
            c.keyframe,
            c.low_confidence
        );
    }
}

fn print_latencies(latency: &tofu_rig::pipeline::stages::StageLatencies) {
    for (name, latency) in [
        ("prepare", latency.prepare),
        ("reconstruct", latency.reconstruct),
        ("  tracked", latency.reconstruct_tracked),
        ("  full", latency.reconstruct_full),
        ("sinks", latency.sinks),
        ("end to end", latency.end_to_end),
    ] {
        if let Some(l) = latency {
            println!(
                "  {name:<12} p50 {:>9.1} ms  p95 {:>9.1} ms",
                l.p50_ms, l.p95_ms
            );
        }
    }
}

/// Right end of the cumulative error curves, mm.
const CDF_MAX_MM: f64 = 30.0;
/// Error shown red in the heat map, mm.
const HEAT_MAP_MAX_MM: f64 = 20.0;

fn eval(args: EvalArgs) -> anyhow::Result<()> {
    use tofu_rig::eval::{EvalSettings, evaluate, markdown};
    let rig = Rig::load(&args.rig)?;
    for &views in &args.views {
        check_view_count(views, &rig, &args.rig)?;
    }
    let model = load_face_model(args.face_model.as_deref())?;
    let bundle =
        tofu_rig::model::bundle::ModelBundle::load(&args.model, &candle_core::Device::Cpu)?;
    let started = std::time::Instant::now();
    let evaluation = evaluate(
        &model,
        &rig,
        &bundle,
        &EvalSettings {
            frames: args.frames.max(1),
            view_counts: args.views.clone(),
            seed: args.seed,
        },
    )?;
    let seconds = started.elapsed().as_secs_f64();
    let mut pictures = String::new();
    if let Some(path) = &args.plot_cdf {
        let curves: Vec<&[f64]> = evaluation
            .curves
            .iter()
            .map(|(_, d)| d.as_slice())
            .collect();
        tofu_rig::eval::plot::cumulative_curves(&curves, CDF_MAX_MM)
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
        let colours = ["red", "blue", "green", "orange"];
        let legend: Vec<String> = evaluation
            .curves
            .iter()
            .zip(colours.iter().cycle())
            .map(|((views, _), colour)| format!("{colour} {views} views"))
            .collect();
        pictures += &format!(
            "Cumulative level-0 v2v error, full face: `{}` (x 0–{CDF_MAX_MM} mm, grid every 5 mm; y 0–100 %, grid every 25 %; {}).\n\n",
            path.display(),
            legend.join(", ")
        );
    }
    if let (Some(path), Some((views, errors))) = (&args.heat_map, evaluation.per_vertex.last()) {
        let neutral = model.evaluate(&tofu_rig::synth::FaceParams::neutral());
        let level0 = &bundle.hierarchy.levels[0];
        let ids = level0
            .template_ids
            .as_ref()
            .context("the bundle's finest level has no template indices")?;
        let vertices: Vec<Point3<f32>> = ids.iter().map(|&t| neutral[t as usize]).collect();
        tofu_rig::eval::plot::error_heat_map(
            &vertices,
            &level0.faces,
            errors,
            HEAT_MAP_MAX_MM,
            600,
        )
        .save(path)
        .with_context(|| format!("writing {}", path.display()))?;
        pictures += &format!(
            "Mean per-vertex v2v error at {views} views on the neutral face, from the front: `{}` (blue 0 mm, cyan, green, yellow, red ≥ {HEAT_MAP_MAX_MM} mm).\n\n",
            path.display()
        );
    }
    let rows = evaluation.rows;
    let frame_sets = args.frames * args.views.len();
    let command: Vec<String> = std::env::args().collect();
    let text = format!(
        "# Evaluation of {}\n\nCommand: `{}`\n\nHeld-out synthetic set: {} frame sets per view count, rig {}, subjects 1–{} (training uses seeds ≥ {}), pose seed {}. {} frame sets reconstructed in {:.1} s ({:.2} s each, CPU).\n\n{}{}",
        args.model.display(),
        command.join(" "),
        args.frames,
        args.rig.display(),
        tofu_rig::eval::EVAL_SUBJECTS,
        tofu_rig::train::data::TRAINING_SEED_BASE,
        args.seed,
        frame_sets,
        seconds,
        seconds / frame_sets.max(1) as f64,
        pictures,
        markdown(&rows)
    );
    print_report(&text, args.report.as_deref())?;
    Ok(())
}

/// A view count a command can render on `rig` (read from `rig_path`).
fn check_view_count(views: usize, rig: &Rig, rig_path: &Path) -> anyhow::Result<()> {
    if views < 2 || views > rig.cameras.len() {
        bail!(
            "--views {views}: the rig {} has {} cameras (at least 2 views needed)",
            rig_path.display(),
            rig.cameras.len()
        );
    }
    Ok(())
}

/// Prints a markdown report and writes it to `path` when given.
fn print_report(text: &str, path: Option<&Path>) -> anyhow::Result<()> {
    println!("{text}");
    if let Some(path) = path {
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn surface_sweep(args: SurfaceSweepArgs) -> anyhow::Result<()> {
    use tofu_rig::train::sweep::{SweepSettings, markdown, select_surface_sweep};
    use tofu_rig::train::validation::{VALIDATION_SEED_BASE, ValidationSet};
    let rig = Rig::load(&args.rig)?;
    check_view_count(args.views, &rig, &args.rig)?;
    let model = load_face_model(args.face_model.as_deref())?;
    let bundle =
        tofu_rig::model::bundle::ModelBundle::load(&args.model, &candle_core::Device::Cpu)?;
    let mm_per_unit = bundle.config.metres_per_unit * 1000.0;
    let started = std::time::Instant::now();
    let settings = SweepSettings {
        half_ranges: args
            .half_ranges_mm
            .iter()
            .map(|mm| (*mm as f64 / mm_per_unit) as f32)
            .collect(),
        steps_per_side: args.steps_per_side.max(1),
        rounds: args.rounds.clone(),
        pooling_passes: args.pooling_passes.clone(),
        min_facings: args.min_facings.clone(),
        patch_spacings: args
            .patch_spacings_mm
            .iter()
            .map(|mm| (*mm as f64 / mm_per_unit) as f32)
            .collect(),
        validation: ValidationSet {
            subjects: args.validation_subjects.max(1),
            frames: args.frames.max(1),
            views: args.views,
            seed: args.seed,
        },
    };
    let selection = select_surface_sweep(&model, &rig, &bundle, &settings, |message| {
        tracing::info!("{message}")
    })?;
    selection.bundle.save(&args.out)?;
    let command: Vec<String> = std::env::args().collect();
    let text = format!(
        "# Surface sweep of {}\n\nCommand: `{}`\n\nValidation: {} frame sets of {} views rendered on rig {}, subjects {}–{} (never seen by the networks nor the evaluation), pose seed {}; errors over every finest-level vertex (s2m: ground-truth vertex to the predicted surface). {} offsets per side. Chosen: lowest median s2m among the settings that raise the median v2v by at most {:.0} %. Written to {}. {:.1} s on this machine (CPU).\n\n{}",
        args.model.display(),
        command.join(" "),
        settings.validation.frames,
        settings.validation.views,
        args.rig.display(),
        VALIDATION_SEED_BASE,
        VALIDATION_SEED_BASE + settings.validation.subjects - 1,
        settings.validation.seed,
        settings.steps_per_side,
        tofu_rig::train::sweep::V2V_TOLERANCE * 100.0,
        args.out.display(),
        started.elapsed().as_secs_f64(),
        markdown(&selection, mm_per_unit)
    );
    print_report(&text, args.report.as_deref())?;
    Ok(())
}

fn surface_fit(args: SurfaceFitArgs) -> anyhow::Result<()> {
    use tofu_rig::train::fit::{FitSettings, markdown, select_surface_fit};
    use tofu_rig::train::validation::{VALIDATION_SEED_BASE, ValidationSet};
    let rig = Rig::load(&args.rig)?;
    check_view_count(args.views, &rig, &args.rig)?;
    let model = load_face_model(args.face_model.as_deref())?;
    let bundle =
        tofu_rig::model::bundle::ModelBundle::load(&args.model, &candle_core::Device::Cpu)?;
    let mm_per_unit = bundle.config.metres_per_unit * 1000.0;
    let units = |mm: &Vec<f32>| -> Vec<f32> {
        mm.iter()
            .map(|mm| (*mm as f64 / mm_per_unit) as f32)
            .collect()
    };
    let started = std::time::Instant::now();
    let settings = FitSettings {
        level: args.level,
        subjects: args.subjects.max(1),
        expressions: args.expressions.max(1),
        components: args.components.clone(),
        normal_sigmas: units(&args.normal_sigmas_mm),
        outlier_sigmas: args
            .outlier_sigmas
            .iter()
            .map(|&h| (h > 0.0).then_some(h))
            .collect(),
        iterations: args.iterations.clone(),
        depth_weightings: args.depth_weightings.clone(),
        max_resweep_rounds: args.max_resweep_rounds,
        validation: ValidationSet {
            subjects: args.validation_subjects.max(1),
            frames: args.frames.max(1),
            views: args.views,
            seed: args.seed,
        },
    };
    let selection = select_surface_fit(&model, &rig, &bundle, &settings, |message| {
        tracing::info!("{message}")
    })?;
    selection.bundle.save(&args.out)?;
    let command: Vec<String> = std::env::args().collect();
    let text = format!(
        "# Surface fit of {}\n\nCommand: `{}`\n\nPrior: level {} over {} training-range identities × {} random expressions (head frame, no rendering). Validation: {} frame sets of {} views rendered on rig {}, subjects {}–{} (never seen by the networks nor the evaluation), pose seed {}; errors over every finest-level vertex (s2m: ground-truth vertex to the predicted surface). Chosen: among the settings whose median s2m is no higher than the sweep's alone and whose median v2v is within {:.0} % of the lowest of them, the lowest median s2m. Written to {}. {:.1} s on this machine (CPU).\n\n{}",
        args.model.display(),
        command.join(" "),
        settings.level,
        settings.subjects,
        settings.expressions,
        settings.validation.frames,
        settings.validation.views,
        args.rig.display(),
        VALIDATION_SEED_BASE,
        VALIDATION_SEED_BASE + settings.validation.subjects - 1,
        settings.validation.seed,
        tofu_rig::train::sweep::V2V_TOLERANCE * 100.0,
        args.out.display(),
        started.elapsed().as_secs_f64(),
        markdown(&selection, mm_per_unit)
    );
    print_report(&text, args.report.as_deref())?;
    Ok(())
}

/// `none`, or `ZERO:FULL` depths of a [`DepthWeighting`].
///
/// [`DepthWeighting`]: tofu_rig::model::surface_fit::DepthWeighting
fn parse_depth_weighting(
    text: &str,
) -> Result<Option<tofu_rig::model::surface_fit::DepthWeighting>, String> {
    if text == "none" {
        return Ok(None);
    }
    let (zero, full) = text
        .split_once(':')
        .ok_or_else(|| format!("`{text}` is neither `none` nor ZERO:FULL"))?;
    let depth = |d: &str| {
        d.trim()
            .parse::<f32>()
            .map_err(|e| format!("`{d}` in `{text}`: {e}"))
    };
    Ok(Some(tofu_rig::model::surface_fit::DepthWeighting {
        zero_at: depth(zero)?,
        full_at: depth(full)?,
    }))
}

fn shape_prior(args: ShapePriorArgs) -> anyhow::Result<()> {
    use tofu_rig::train::prior::{PriorSettings, markdown, select_shape_prior};
    use tofu_rig::train::validation::{VALIDATION_SEED_BASE, ValidationSet};
    let rig = Rig::load(&args.rig)?;
    check_view_count(args.views, &rig, &args.rig)?;
    let model = load_face_model(args.face_model.as_deref())?;
    let bundle =
        tofu_rig::model::bundle::ModelBundle::load(&args.model, &candle_core::Device::Cpu)?;
    let started = std::time::Instant::now();
    let settings = PriorSettings {
        subjects: args.subjects.max(1),
        expressions: args.expressions.max(1),
        components: args.components.clone(),
        noise_variances: args.noise_variances.clone(),
        rotations: args.rotations.clone(),
        validation: ValidationSet {
            subjects: args.validation_subjects.max(1),
            frames: args.frames.max(1),
            views: args.views,
            seed: args.seed,
        },
    };
    let selection = select_shape_prior(&model, &rig, &bundle, &settings, |message| {
        tracing::info!("{message}")
    })?;
    selection.bundle.save(&args.out)?;
    let chosen = &selection.trials[selection.chosen];
    let command: Vec<String> = std::env::args().collect();
    let text = format!(
        "# Shape prior and global grids of {}\n\nCommand: `{}`\n\nPrior: principal components of the coarsest level over {} training-range identities (seeds from {}) × {} random expressions, head frame, no rendering. Validation: {} frame sets of {} views rendered on rig {}, subjects {}–{} (never seen by the networks nor the evaluation), pose seed {}; error = coarsest-level v2v over all its vertices. Chosen (lowest median): {} grid(s), {}. Written to {}. {:.1} s on this machine (CPU).\n\n{}",
        args.model.display(),
        command.join(" "),
        settings.subjects,
        tofu_rig::train::data::TRAINING_SEED_BASE,
        settings.expressions,
        settings.validation.frames,
        settings.validation.views,
        args.rig.display(),
        VALIDATION_SEED_BASE,
        VALIDATION_SEED_BASE + settings.validation.subjects - 1,
        settings.validation.seed,
        chosen.rotations,
        match chosen.prior {
            Some((k, n)) => format!("a prior of {k} components with noise variance {n}"),
            None => "no prior".into(),
        },
        args.out.display(),
        started.elapsed().as_secs_f64(),
        markdown(&selection)
    );
    print_report(&text, args.report.as_deref())?;
    Ok(())
}

fn train(args: TrainArgs) -> anyhow::Result<()> {
    let rig = Rig::load(&args.rig)?;
    let model = load_face_model(args.face_model.as_deref())?;
    if args.min_views < 2 || args.min_views > rig.cameras.len() {
        bail!(
            "--min-views must be between 2 and the rig's {} cameras",
            rig.cameras.len()
        );
    }
    let settings = tofu_rig::train::TrainSettings {
        steps: args.steps,
        learning_rate: args.learning_rate,
        learning_rate_changes: args.learning_rate_from,
        subjects: args.subjects.max(1),
        min_views: args.min_views,
        local_vertices: args.local_vertices.max(1),
        seed: args.seed,
        checkpoint_every: args.checkpoint_every.max(1),
        stages: args.stages,
        local_start_noise_cm: args.local_start_noise_cm,
        init_from: args.init_from,
        dense_colour: args.dense_colour,
    };
    if let Some(sigma) = settings.local_start_noise_cm
        && !(sigma.is_finite() && sigma >= 0.0)
    {
        bail!("--local-start-noise-cm must be a non-negative number of cm, got {sigma}");
    }
    if let Some(parent) = args.bundle.parent() {
        std::fs::create_dir_all(parent)?;
    }
    tofu_rig::train::train(&model, &rig, &settings, &args.run, &args.bundle)
}

fn image_format(name: &str, quality: u8) -> tofu_rig::recording::ImageFormat {
    use tofu_rig::recording::ImageFormat;
    match name {
        "png" => ImageFormat::Png,
        "raw" => ImageFormat::Raw,
        _ => ImageFormat::Jpeg { quality },
    }
}

fn seconds(value: Option<f64>, flag: &str) -> anyhow::Result<Option<std::time::Duration>> {
    value
        .map(|s| {
            std::time::Duration::try_from_secs_f64(s).with_context(|| {
                format!("{flag} must be a non-negative number of seconds, got {s}")
            })
        })
        .transpose()
}

/// A filter may move the true motion by at most this much (mean, mm) to be
/// chosen: smoothing must not cost fast motion.
const MAX_TRUE_MOTION_ERROR_MM: f64 = 1.0;

/// Means over regions of one method's figures.
#[derive(Clone)]
struct MethodMeans {
    name: String,
    v2v: f64,
    world_v2v: f64,
    acceleration: f64,
    on_truth: f64,
    lag_ms: f64,
}

/// The tracking settings `eval-temporal` compares: the model's own and
/// variants of it (refined levels, keyframe interval), in one order
/// whatever the model's own are.
fn tracking_variants(
    own: tofu_rig::tracking::TrackingSettings,
) -> Vec<tofu_rig::tracking::TrackingSettings> {
    let mut variants = vec![own];
    for (refined_levels, keyframe_every) in [(1, 0), (1, 2), (1, 3), (1, 5), (1, 10), (2, 10)] {
        let variant = tofu_rig::tracking::TrackingSettings {
            refined_levels,
            keyframe_every,
            ..own
        };
        if !variants.contains(&variant) {
            variants.push(variant);
        }
    }
    variants.sort_by_key(|v| (v.refined_levels, v.keyframe_every));
    variants
}

fn eval_temporal(args: EvalTemporalArgs) -> anyhow::Result<()> {
    use tofu_rig::eval::temporal::{
        REGIONS, TemporalEvalSettings, evaluate_temporal, markdown, reconstruct_sequences,
    };
    use tofu_rig::temporal::{MeshFilterSettings, OneEuroSettings};
    if !(1..=tofu_rig::eval::EVAL_SUBJECTS).contains(&args.subject) {
        bail!(
            "--subject {}: held-out subjects are 1…{}",
            args.subject,
            tofu_rig::eval::EVAL_SUBJECTS
        );
    }
    let rig = Rig::load(&args.rig)?;
    let model = load_face_model(args.face_model.as_deref())?;
    let bundle =
        tofu_rig::model::bundle::ModelBundle::load(&args.model, &candle_core::Device::Cpu)?;
    let mut one_euro = Vec::new();
    let one = |min_cutoff_hz, beta| OneEuroSettings {
        min_cutoff_hz,
        beta,
        derivative_cutoff_hz: 1.0,
    };
    for pose in [one(4.0, 80.0), one(8.0, 80.0)] {
        for min_cutoff_hz in [0.5, 1.0, 2.0, 4.0] {
            for beta in [0.0, 5.0, 20.0] {
                one_euro.push(MeshFilterSettings {
                    shape: one(min_cutoff_hz, beta),
                    pose,
                });
            }
        }
    }
    let settings = TemporalEvalSettings {
        frames: args.frames.max(4),
        hold_frames: args.hold_frames.max(2),
        fps: rig.fps,
        subject_seed: args.subject,
        seed: args.seed,
        one_euro,
        smoothers: vec![(2, 1.0), (4, 2.0), (6, 3.0)],
        tracking: tracking_variants(bundle.config.tracking),
    };
    let sequences = reconstruct_sequences(&model, &rig, &bundle, &settings)?;
    let rows = evaluate_temporal(&sequences, &settings);
    // Per method, the mean over regions; the choice: the lowest acceleration
    // error among the methods within 5 % of frame-by-frame v2v.
    let mut methods: Vec<MethodMeans> = Vec::new();
    for chunk in rows.chunks(REGIONS.len()) {
        let n = chunk.len() as f64;
        let mean = |f: fn(&tofu_rig::eval::temporal::TemporalRow) -> f64| {
            chunk.iter().map(f).sum::<f64>() / n
        };
        methods.push(MethodMeans {
            name: chunk[0].method.clone(),
            v2v: mean(|r| r.v2v_mm),
            world_v2v: mean(|r| r.world_v2v_mm),
            acceleration: mean(|r| r.acceleration_error),
            on_truth: mean(|r| r.true_motion_error_mm.unwrap_or(0.0)),
            lag_ms: chunk[0].lag_ms,
        });
    }
    let raw = methods[0].clone();
    let best = |prefix: &str| {
        methods
            .iter()
            .filter(|m| {
                m.name.starts_with(prefix)
                    && m.v2v <= 1.05 * raw.v2v
                    && m.on_truth <= MAX_TRUE_MOTION_ERROR_MM
            })
            .min_by(|a, b| a.acceleration.total_cmp(&b.acceleration))
    };
    let describe = |prefix: &str| match best(prefix) {
        Some(m) => format!(
            "{}: acceleration error {:.0} % of frame by frame, v2v {:+.1} %, {:.2} mm from the true motion when applied to it",
            m.name,
            100.0 * m.acceleration / raw.acceleration,
            100.0 * (m.v2v / raw.v2v - 1.0),
            m.on_truth
        ),
        None => format!(
            "no {prefix} setting within 5 % of frame-by-frame v2v and {MAX_TRUE_MOTION_ERROR_MM} mm of the true motion"
        ),
    };
    if let Some(path) = &args.plot {
        let chosen: Vec<String> = ["One-Euro", "smoother"]
            .iter()
            .filter_map(|p| best(p).map(|m| m.name.clone()))
            .collect();
        tofu_rig::eval::temporal::plot_trajectories(&sequences, &settings, &chosen)
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    // Tracking: the fastest setting within 5 % of frame-by-frame v2v, both
    // after alignment and in the world (tracking must follow the head too).
    let tracking_runs: Vec<(String, &MethodMeans, f64)> = sequences
        .tracked
        .iter()
        .filter_map(|run| {
            let name = tofu_rig::eval::temporal::tracking_name(&run.settings);
            let m = methods.iter().find(|m| m.name == name)?;
            let speed_up = sequences.full_seconds_per_frame / run.seconds_per_frame.max(1e-9);
            Some((name, m, speed_up))
        })
        .collect();
    let mut tracking_summary: String = tracking_runs
        .iter()
        .map(|(name, m, speed_up)| {
            format!(
                "- {name}: v2v {:+.1} % and world v2v {:+.1} % against frame by frame, acceleration error {:.0} % of it, {:.0} ms behind it, {speed_up:.2}× faster\n",
                100.0 * (m.v2v / raw.v2v - 1.0),
                100.0 * (m.world_v2v / raw.world_v2v - 1.0),
                100.0 * m.acceleration / raw.acceleration,
                m.lag_ms
            )
        })
        .collect();
    let chosen = tracking_runs
        .iter()
        .filter(|(_, m, _)| m.v2v <= 1.05 * raw.v2v && m.world_v2v <= 1.05 * raw.world_v2v)
        .max_by(|a, b| a.2.total_cmp(&b.2));
    tracking_summary.push_str(&match chosen {
        Some((name, _, speed_up)) => format!(
            "\nChosen tracking setting (the fastest within 5 % of frame-by-frame v2v, aligned and in the world): {name}, {speed_up:.2}× faster.\n"
        ),
        None => "\nNo tracking setting stays within 5 % of frame-by-frame v2v (aligned and in the world).\n".to_string(),
    });
    let command: Vec<String> = std::env::args().collect();
    let text = format!(
        "# Temporal evaluation of {}\n\nCommand: `{}`\n\nSynthetic sequence on rig {} ({} cameras, {} fps): held-out subject {}, a {}-frame performance (speech, blinks, gaze, head motion; seed {}) and a {}-frame still pose under fresh sensor noise per frame. Every frame reconstructed independently, then each method applied; every output frame rigidly aligned to its true frame before measuring. Regions: lips / eyes = output vertices within 1.5 cm of a mouth / eye landmark on the neutral face, rest = the others. On true motion: each method applied to the true sequence itself, its mean distance from the truth and the delay that best aligns it with the truth (what the filter alone costs on this motion). Means over regions, frame by frame: v2v {:.2} mm, acceleration error {:.2} mm/frame². Choice per family: the lowest acceleration error (mean over regions) among the settings within 5 % of frame-by-frame v2v and at most 1 mm (mean) from the true motion when applied to it.\n\nBest One-Euro: {}.\n\nBest smoother: {}.\n\nTracking (the same rendered frames; each run starts with the whole network; lag: against frame by frame; capture time and model time measured on this machine, rendering excluded):\n\n{}\n{}\n{}",
        args.model.display(),
        command.join(" "),
        args.rig.display(),
        rig.cameras.len(),
        rig.fps,
        args.subject,
        settings.frames,
        args.seed,
        settings.hold_frames,
        raw.v2v,
        raw.acceleration,
        describe("One-Euro"),
        describe("smoother"),
        tracking_summary,
        tofu_rig::eval::temporal::speed_markdown(&sequences),
        markdown(&rows)
    );
    print_report(&text, args.report.as_deref())?;
    Ok(())
}

fn eval_texture(args: EvalTextureArgs) -> anyhow::Result<()> {
    use tofu_rig::eval::texture::{TextureEvalSettings, evaluate_texture, markdown};
    use tofu_rig::texture::TextureSettings;
    let rig = Rig::load(&args.rig)?;
    check_view_count(args.views, &rig, &args.rig)?;
    let model = load_face_model(args.face_model.as_deref())?;
    let bundle =
        tofu_rig::model::bundle::ModelBundle::load(&args.model, &candle_core::Device::Cpu)?;
    let bake = TextureSettings {
        size: args.size,
        ..TextureSettings::default()
    };
    let started = std::time::Instant::now();
    let result = evaluate_texture(
        &model,
        &rig,
        &bundle,
        &TextureEvalSettings {
            frames: args.frames.max(1),
            views: args.views,
            bake: bake.clone(),
            seed: args.seed,
        },
    )?;
    let seconds = started.elapsed().as_secs_f64();
    let command: Vec<String> = std::env::args().collect();
    let text = format!(
        "# Texture evaluation of {}\n\nCommand: `{}`\n\nHeld-out synthetic set: {} frame sets of {} views, rig {}, subjects 1–{}, pose seed {}; textures of {}² texels (face UV square). Bake settings: {:?}. On-surface texels seen by some view (ground-truth mesh): {:.1} %. Scores over those texels, 8-bit sRGB, against the subject's ground-truth albedo resampled at the texel centres; averages over the frame sets. Bake time: one bake from all the frame set's views. Whole run {:.1} s.\n\n{}",
        args.model.display(),
        command.join(" "),
        args.frames,
        args.views,
        args.rig.display(),
        tofu_rig::eval::EVAL_SUBJECTS,
        args.seed,
        args.size,
        bake,
        100.0 * result.seen_fraction,
        seconds,
        markdown(&result)
    );
    print_report(&text, args.report.as_deref())?;
    if let Some(path) = &args.sheet {
        result
            .contact_sheet
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn convert_reference(args: ConvertReferenceArgs) -> anyhow::Result<()> {
    use tofu_rig::model::reference::{ReferenceFiles, convert};

    let conversion = convert(&ReferenceFiles {
        sparse_model: args.sparse.clone(),
        dense_model: args.dense.clone(),
        resampling: args.resampling.clone(),
    })?;
    for (path, state) in [
        (&args.sparse, &conversion.global),
        (&args.dense, &conversion.dense),
    ] {
        println!(
            "{}: {} tensors, {} sparse buffers, {} integer entries skipped",
            path.display(),
            state.tensors.len(),
            state.sparse.len(),
            state.skipped.len()
        );
    }
    let hierarchy = &conversion.bundle.hierarchy;
    let counts: Vec<String> = hierarchy
        .levels
        .iter()
        .map(|l| l.vertex_count.to_string())
        .collect();
    println!(
        "{}: levels of {} vertices; upsampling matrices from {}",
        args.resampling.display(),
        counts.join(", "),
        if conversion.upsampling_from_checkpoint {
            "the dense checkpoint's densify_net.mr.U_* buffers"
        } else {
            "the pickle"
        }
    );
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    conversion.bundle.save(&args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn parity(dir: &std::path::Path, bundle: Option<&std::path::Path>) -> anyhow::Result<()> {
    use tofu_rig::model::parity::ParityFixture;

    let device = candle_core::Device::Cpu;
    let mut fixture = ParityFixture::open(dir, &device)?;
    if let Some(path) = bundle {
        fixture = fixture.with_bundle(tofu_rig::model::bundle::ModelBundle::load(path, &device)?);
    }
    use tofu_rig::model::parity::DENSE_SCOPE;
    let mut checks = fixture.check_inputs_and_features()?;
    let (global, pts_global) = fixture.check_global_stage()?;
    checks.extend(global);
    checks.extend(fixture.check_dense_stage(fixture.output("pts_global")?, DENSE_SCOPE)?);
    checks.extend(fixture.check_dense_stage(&pts_global, "end_to_end")?);
    println!(
        "{:<24} {:<36} {:>12} {:>10}  result",
        "output", "scope", "max |Δ|", "tolerance"
    );
    for check in &checks {
        let verdict = if check.passed() { "ok" } else { "OVER" };
        println!(
            "{:<24} {:<36} {:>12.3e} {:>10.1e}  {verdict}",
            check.output, check.scope, check.max_abs_error, check.tolerance
        );
    }
    let over = checks.iter().filter(|c| !c.passed()).count();
    println!("{} outputs checked, {over} over tolerance", checks.len());
    if over > 0 {
        bail!("{over} outputs over tolerance");
    }
    Ok(())
}

fn inspect(args: InspectArgs) -> anyhow::Result<()> {
    use tofu_rig::pipeline::inspect::synchronize_recording;
    use tofu_rig::sync::SyncConfig;

    let recording = args.source.open()?;
    let rig = recording.rig();
    let (first_ns, last_ns) = recording.time_span_ns().unwrap_or((0, 0));
    let range = args.source.range(&recording);
    let mut config = SyncConfig::for_rig(rig);
    config.emit_incomplete = !args.source.complete_only;
    let result = synchronize_recording(&recording, config, range)?;
    let report = &result.report;
    println!(
        "{}: rig `{}`, {} cameras, {:.3} s, {} ground-truth frames",
        recording.path(),
        rig.name,
        rig.cameras.len(),
        last_ns.saturating_sub(first_ns) as f64 / 1e9,
        result.ground_truth
    );
    if let Some(truncation) = recording.truncation() {
        println!("truncated: {truncation}");
    }
    println!(
        "frame sets: {} complete, {} incomplete, {} skipped (tolerance {} ms, min views {})",
        report.complete_sets,
        report.incomplete_sets,
        report.skipped_sets,
        rig.sync_tolerance_ms,
        rig.min_views
    );
    println!(
        "{:<10} {:>8} {:>8} {:>10} {:>6} {:>10} {:>8}",
        "camera", "received", "in sets", "duplicate", "late", "unmatched", "missing"
    );
    for (camera, c) in rig.cameras.iter().zip(&report.cameras) {
        println!(
            "{:<10} {:>8} {:>8} {:>10} {:>6} {:>10} {:>8}",
            camera.name, c.received, c.in_sets, c.duplicate, c.late, c.unmatched, c.missing
        );
    }
    if report.unknown_camera > 0 {
        println!("frames of unknown cameras: {}", report.unknown_camera);
    }
    for skipped in &result.skipped {
        println!(
            "skipped set at {} ns (trigger {:?}): {:?}, cameras {:?}",
            skipped.reference_ns, skipped.trigger, skipped.reason, skipped.cameras
        );
    }
    for error in &result.read_errors {
        println!("unreadable: {error}");
    }
    Ok(())
}

fn record_live(args: LiveRecordArgs) -> anyhow::Result<()> {
    use tofu_rig::pipeline::record::{LiveRecordOptions, StopWhen, record_live};

    let rig = Rig::load(&args.rig)?;
    let options = LiveRecordOptions {
        image_format: image_format(&args.format, args.quality),
        stop: StopWhen {
            frames_per_camera: args.frames,
            duration: seconds(args.seconds, "--seconds")?,
            idle: seconds(args.idle_timeout_s, "--idle-timeout-s")?,
        },
        queue_frames: args.queue,
        chunk_compression: match args.compression.as_str() {
            "zstd" => tofu_rig::recording::ChunkCompression::Zstd,
            "none" => tofu_rig::recording::ChunkCompression::None,
            _ => tofu_rig::recording::ChunkCompression::Lz4,
        },
    };
    eprintln!(
        "recording rig `{}` ({} cameras) into {}; Ctrl-C stops",
        rig.name,
        rig.cameras.len(),
        args.output.display()
    );
    let report = record_live(&rig, &args.output, &options)?;
    let written: u64 = report.cameras.iter().map(|c| c.written).sum();
    let seconds = report.seconds.max(1e-9);
    println!(
        "wrote {}: {written} frames in {:.2} s ({:.1} frames/s, {:.1} MB/s of pixels), stopped by {:?}",
        args.output.display(),
        report.seconds,
        written as f64 / seconds,
        report.pixel_bytes as f64 / 1e6 / seconds,
        report.stopped_by
    );
    println!(
        "{:<10} {:>8} {:>13} {:>10}",
        "camera", "written", "trigger gaps", "malformed"
    );
    for (camera, counts) in rig.cameras.iter().zip(&report.cameras) {
        println!(
            "{:<10} {:>8} {:>13} {:>10}",
            camera.name, counts.written, counts.trigger_gaps, counts.malformed
        );
    }
    Ok(())
}

fn synth_record(args: RecordArgs) -> anyhow::Result<()> {
    use tofu_rig::recording::ImageFormat;
    use tofu_rig::synth::faults::TimingFaults;
    use tofu_rig::synth::record::{RecordSpec, record_synthetic};
    use tofu_rig::synth::sequence::PerformanceSpec;

    let rig = Rig::load(&args.rig)?;
    let model = load_face_model(args.face_model.as_deref())?;
    let fps = args.fps.unwrap_or(rig.fps);
    if !(fps.is_finite() && fps > 0.0 && args.seconds.is_finite() && args.seconds > 0.0) {
        bail!(
            "--fps and --seconds must be positive (got {fps} fps, {} s)",
            args.seconds
        );
    }
    if !(0.0..=1.0).contains(&args.drop_rate) {
        bail!(
            "--drop-rate must be a probability in [0, 1], got {}",
            args.drop_rate
        );
    }
    let image_format = match args.format.as_str() {
        "png" => ImageFormat::Png,
        "raw" => ImageFormat::Raw,
        _ => ImageFormat::Jpeg {
            quality: args.quality,
        },
    };
    let spec = RecordSpec {
        performance: PerformanceSpec {
            fps,
            frames: (args.seconds * fps).round().max(1.0) as usize,
            seed: args.seed,
        },
        subject_seed: args.subject_seed,
        image_format,
        faults: TimingFaults {
            clock_offset_ms: args.clock_offset_ms,
            jitter_ms: args.jitter_ms,
            drop_probability: args.drop_rate,
        },
        noise_sigma: args.noise,
        triggers: !args.no_trigger,
        exposure_spread: args.exposure_spread,
    };
    let progress = indicatif::ProgressBar::new(spec.performance.frames as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} frames, {per_sec}, ETA {eta}",
        )
        .expect("valid progress template"),
    );
    let started = std::time::Instant::now();
    let report = record_synthetic(&model, &rig, &spec, &args.output, |_| progress.inc(1))?;
    progress.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(&args.output)
        .map(|m| m.len())
        .unwrap_or(0);
    println!(
        "wrote {}: {} frames × {} cameras of rig `{}`, {} images, {:.2} MB, in {:.1} s ({:.1} frames/s)",
        args.output.display(),
        report.frames,
        rig.cameras.len(),
        rig.name,
        report.images,
        bytes as f64 / 1e6,
        seconds,
        report.frames as f64 / seconds
    );
    let dropped: u64 = report.dropped_per_camera.iter().sum();
    if dropped > 0 || args.clock_offset_ms > 0.0 {
        for (camera, (drops, offset)) in rig.cameras.iter().zip(
            report
                .dropped_per_camera
                .iter()
                .zip(&report.clock_offsets_ms),
        ) {
            println!(
                "  {:<10} dropped {drops:>4}  clock offset {offset:+.3} ms",
                camera.name
            );
        }
    }
    Ok(())
}

fn synth_sheet(args: SheetArgs) -> anyhow::Result<()> {
    use rand::SeedableRng;
    use tofu_rig::synth::{self, Exposure, Lighting, Subject};

    let rig = Rig::load(&args.rig)?;
    let model = load_face_model(args.face_model.as_deref())?;
    let subject = Subject::sample(&model, args.seed);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed ^ 0x5eed);
    let params = synth::sample_still(&model, &subject, &mut rng);
    let exposures: Vec<Exposure> = (0..rig.cameras.len() as u64)
        .map(|camera| Exposure::for_frame(args.seed, 0, camera))
        .collect();
    let started = std::time::Instant::now();
    let (_, views) = synth::render_frame(
        &model,
        &subject.appearance,
        &params,
        &rig.cameras,
        &Lighting::default(),
        &exposures,
    );
    let elapsed = started.elapsed().as_secs_f64();
    synth::contact_sheet(&views, args.columns)
        .save(&args.output)
        .with_context(|| format!("writing {}", args.output.display()))?;
    println!(
        "wrote {} ({} views of rig `{}` in {:.3} s, {:.1} views/s)",
        args.output.display(),
        views.len(),
        rig.name,
        elapsed,
        views.len() as f64 / elapsed
    );
    if let Some(path) = args.albedo {
        subject
            .appearance
            .to_image()
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn import_rig(args: ImportArgs) -> anyhow::Result<()> {
    let is_json = |p: &PathBuf| {
        p.extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("json"))
    };
    let cameras = if args.inputs.iter().all(is_json) {
        if args.inputs.len() != 1 {
            bail!(
                "give one reference calibration JSON (it holds all cameras), got {}",
                args.inputs.len()
            );
        }
        let unit = args.units.unwrap_or(LengthUnit::Centimetre);
        import::cameras_from_reference_json(&args.inputs[0], unit)?
    } else if args.inputs.iter().any(is_json) {
        bail!(
            "mix of JSON and YAML inputs: import either one reference JSON or CameraInfo YAML files"
        );
    } else {
        let unit = args.units.unwrap_or(LengthUnit::Metre);
        args.inputs
            .iter()
            .map(|path| import::camera_from_camera_info_yaml(path, unit))
            .collect::<Result<Vec<_>, _>>()?
    };
    let name = args.name.unwrap_or_else(|| {
        args.output
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "imported".into())
    });
    let settings = RigSettings {
        name,
        fps: args.fps,
        sync_tolerance_ms: args.sync_tolerance_ms,
        min_views: args.min_views,
        volume_centre_m: args.volume_centre.map(Point3::from),
        volume_size_m: args.volume_size,
    };
    let inputs: Vec<String> = args
        .inputs
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    let rig = import::assemble_rig(cameras, &settings, &inputs.join(", "))?;
    rig.save(&args.output)
        .with_context(|| format!("writing {}", args.output.display()))?;
    println!("wrote {}", args.output.display());
    print!("{}", rig::check_report(&rig));
    Ok(())
}
