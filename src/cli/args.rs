//! Argument groups shared by several commands, flattened into each, and
//! their conversion into the library's settings (done once, here).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use tofu_rig::files::{check_writable_file, write_atomically};
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::config::{TrackingOverrides, TrackingSettings};
use tofu_rig::model::device::ComputeDevice;
use tofu_rig::pipeline::sinks::{SinkSettings, TextureOutput};
use tofu_rig::recording::{Recording, TimeRange};
use tofu_rig::report::RunInfo;
use tofu_rig::rig::Rig;
use tofu_rig::synth::FaceModel;
use tofu_rig::synth::face_model::{face_model_dir, landmark_indices};
use tofu_rig::temporal::{MeshFilterSettings, TemporalFilter};
use tofu_rig::texture::TextureSettings;
use tofu_rig::train::validation::ValidationSet;
use tofu_rig::viz::RerunTarget;

/// The shipped default model.
pub const DEFAULT_MODEL: &str = "models/tofu-lite.safetensors";
/// The shipped default rig of the synthetic capture rig.
pub const DEFAULT_RIG: &str = "rig-config/synthetic-8cam.toml";

/// A model bundle to read.
#[derive(Args)]
pub struct ModelArgs {
    /// Model bundle.
    #[arg(long, default_value = DEFAULT_MODEL)]
    pub model: PathBuf,
}

impl ModelArgs {
    /// The bundle, on the CPU, checked by building its networks (a
    /// mis-shaped tensor is named with the file, not found mid-run).
    pub fn load(&self) -> anyhow::Result<ModelBundle> {
        let device = candle_core::Device::Cpu;
        let bundle = ModelBundle::load(&self.model, &device)?;
        tofu_rig::model::tofu::Tofu::new(&bundle, &device)
            .with_context(|| format!("model bundle {}", self.model.display()))?;
        Ok(bundle)
    }
}

/// The synthetic capture rig: a rig's cameras rendering the face model.
#[derive(Args)]
pub struct SyntheticRigArgs {
    /// Rig whose cameras render the views.
    #[arg(long, default_value = DEFAULT_RIG)]
    pub rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    pub face_model: Option<PathBuf>,
}

impl SyntheticRigArgs {
    /// The rig and the face model.
    pub fn load(&self) -> anyhow::Result<(Rig, FaceModel)> {
        let rig = Rig::load(&self.rig)?;
        let model = FaceModel::load(&face_model_dir(self.face_model.as_deref()))?;
        Ok((rig, model))
    }

    /// The rig and the face model, checked to render `views` views.
    pub fn load_for_views(&self, views: usize) -> anyhow::Result<(Rig, FaceModel)> {
        let rig = Rig::load(&self.rig)?;
        check_view_count(views, &rig, &self.rig)?;
        let model = FaceModel::load(&face_model_dir(self.face_model.as_deref()))?;
        Ok((rig, model))
    }
}

/// How a measurement of `model` on the synthetic rig ran, from `started`.
pub fn run_info(model: &ModelArgs, synthetic: &SyntheticRigArgs, started: Instant) -> RunInfo {
    RunInfo::of_this_process(
        &model.model,
        &synthetic.rig,
        started.elapsed().as_secs_f64(),
    )
}

/// A view count a command can render on `rig` (read from `rig_path`).
pub fn check_view_count(views: usize, rig: &Rig, rig_path: &Path) -> anyhow::Result<()> {
    if views < 2 || views > rig.cameras.len() {
        bail!(
            "--views {views}: the rig {} has {} cameras (at least 2 views needed)",
            rig_path.display(),
            rig.cameras.len()
        );
    }
    Ok(())
}

/// The validation frame sets an inference-time search measures on.
#[derive(Args)]
pub struct ValidationArgs {
    /// Validation subjects (seeds from 2 000 000).
    #[arg(long, default_value_t = 8)]
    pub validation_subjects: u64,
    /// Rendered validation frame sets.
    #[arg(long, default_value_t = 16)]
    pub frames: usize,
    /// Views per validation frame set.
    #[arg(long, default_value_t = 8)]
    pub views: usize,
    /// Seed of the validation poses and views [default: 5 shape-prior, 6 surface-sweep, 7 surface-fit].
    #[arg(long)]
    pub seed: Option<u64>,
}

impl ValidationArgs {
    /// The set, with the command's own seed unless one is given.
    pub fn set(&self, default_seed: u64) -> ValidationSet {
        ValidationSet {
            subjects: self.validation_subjects.max(1),
            frames: self.frames.max(1),
            views: self.views,
            seed: self.seed.unwrap_or(default_seed),
        }
    }
}

/// A markdown report.
#[derive(Args)]
pub struct ReportArgs {
    /// Markdown report to write (printed too).
    #[arg(long)]
    pub report: Option<PathBuf>,
}

impl ReportArgs {
    /// Prints the report and writes it (whole or not at all) when asked.
    pub fn publish(&self, text: &str) -> anyhow::Result<()> {
        println!("{text}");
        if let Some(path) = &self.report {
            write_atomically(path, |temporary| Ok(std::fs::write(temporary, text)?))?;
        }
        Ok(())
    }
}

/// A machine-readable summary.
#[derive(Args)]
pub struct SummaryArgs {
    /// Machine-readable summary (JSON).
    #[arg(long)]
    pub report: Option<PathBuf>,
}

impl SummaryArgs {
    /// Fails now, before any work, when the summary could not be written.
    pub fn check(&self) -> anyhow::Result<()> {
        self.report.as_deref().map_or(Ok(()), check_writable_file)
    }

    /// Writes `summary` as JSON (whole or not at all) when asked.
    pub fn write(&self, summary: &impl serde::Serialize) -> anyhow::Result<()> {
        if let Some(path) = &self.report {
            let text = serde_json::to_string_pretty(summary)?;
            write_atomically(path, |temporary| Ok(std::fs::write(temporary, &text)?))?;
        }
        Ok(())
    }
}

/// The model a reconstruction runs and how (replay and live).
#[derive(Args)]
pub struct ReconstructionArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Skip the bundle's surface sweep of the finest level and the surface fit that follows it: about 3 s less per 8-view frame set on 2 cores, the networks' mesh as it is, twice the surface distance and 1.6× the v2v (docs/training.md).
    #[arg(long)]
    pub no_surface_sweep: bool,
    #[command(flatten)]
    pub tracking: TrackingArgs,
    /// Where the model runs: cpu, or cuda / cuda:N in a build with `--features cuda` (docs/gpu.md).
    #[arg(long, default_value = "cpu")]
    pub device: ComputeDevice,
    /// Frame sets reconstructed at once, each on one compute thread: more sets per second, each later (1: the newest live set soonest) [default: one per core frame by frame on the CPU; 1 with --tracking and on a GPU].
    #[arg(long)]
    pub parallel_sets: Option<usize>,
}

impl ReconstructionArgs {
    /// The bundle as asked for, and the tracking settings when tracking.
    pub fn load(&self) -> anyhow::Result<(ModelBundle, Option<TrackingSettings>)> {
        let mut bundle = self.model.load()?;
        if self.no_surface_sweep {
            bundle = bundle.without_surface_refinement();
        }
        let tracking = self.tracking.settings(&bundle)?;
        Ok((bundle, tracking))
    }
}

/// Tracking mode (replay and live); unset values come from the model bundle
/// (`docs/temporal.md`).
#[derive(Args)]
pub struct TrackingArgs {
    /// Track: start each frame set from the previous mesh and run only the local stages, falling back to the whole network when unsure, after a cut and at keyframes.
    #[arg(long)]
    pub tracking: bool,
    /// Local levels refined when tracking (1: the coarsest refined level only, finer ones upsampled; 0: no network, the surface steps alone from the last finished surface) [default: the model's own; live, 0 where the model's surface steps can judge a tracked set].
    #[arg(long, requires = "tracking")]
    pub tracking_levels: Option<usize>,
    /// Whole network after this many tracked sets (0: only when needed).
    #[arg(long, requires = "tracking")]
    pub keyframe_every: Option<u32>,
    /// Fall back when the tracked soft-argmax spread exceeds the last full set's by this factor.
    #[arg(long, requires = "tracking")]
    pub max_spread_ratio: Option<f32>,
    /// Fall back when the tracked refinement moved the vertices farther than the last full set's by this factor.
    #[arg(long, requires = "tracking")]
    pub max_shift_ratio: Option<f32>,
    /// Fall back when the views' disagreement at the tracked points differs from the last full set's by more than this share, either way.
    #[arg(long, requires = "tracking")]
    pub max_disagreement_change: Option<f32>,
    /// Fall back when the tracked surface's median sweep minimum depth is below the last full set's by more than this share.
    #[arg(long, requires = "tracking")]
    pub max_depth_drop: Option<f32>,
    /// A gap in capture time longer than this (s) is a cut: the whole network runs [default: the model's own; live, at least 2 s].
    #[arg(long, requires = "tracking")]
    pub max_gap_s: Option<f64>,
    /// Most passes of the surface sweep and fit of a tracked set (0: the model's own).
    #[arg(long, requires = "tracking")]
    pub tracking_passes: Option<usize>,
    /// Rounds of each surface sweep of a tracked set (0: the model's own).
    #[arg(long, requires = "tracking")]
    pub tracking_rounds: Option<usize>,
    /// A tracked set's passes stop once one moved the mesh less than this (median), mm (default: the model's own).
    #[arg(long, value_name = "MM", requires = "tracking")]
    pub tracking_settled_mm: Option<f64>,
    /// Most iterations of each surface fit of a tracked set (0: the model's fit's own).
    #[arg(long, requires = "tracking")]
    pub tracking_fit_iterations: Option<usize>,
}

impl TrackingArgs {
    /// The tracking settings, or `None` without `--tracking`.
    pub fn settings(&self, bundle: &ModelBundle) -> anyhow::Result<Option<TrackingSettings>> {
        if !self.tracking {
            return Ok(None);
        }
        let overrides = TrackingOverrides {
            refined_levels: self.tracking_levels,
            keyframe_every: self.keyframe_every,
            max_spread_ratio: self.max_spread_ratio,
            max_shift_ratio: self.max_shift_ratio,
            max_disagreement_change: self.max_disagreement_change,
            max_depth_drop: self.max_depth_drop,
            max_gap_s: self.max_gap_s,
            surface_passes: self.tracking_passes,
            sweep_rounds: self.tracking_rounds,
            fit_iterations: self.tracking_fit_iterations,
            surface_settled: self
                .tracking_settled_mm
                .map(|mm| (mm / 1000.0 / bundle.config.metres_per_unit) as f32),
        };
        Ok(Some(bundle.tracking_settings(&overrides)?))
    }
}

/// Temporal filters selectable on the command line.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum MeshFilter {
    /// Every frame set reconstructed independently.
    None,
    /// The causal One-Euro filter (`tofu_rig::temporal`).
    OneEuro,
    /// The non-causal Gaussian smoother, ±2 frames, σ 1 (replay only: each mesh comes out 2 sets later).
    Smoother,
}

/// Where reconstructed meshes go (replay and live).
#[derive(Args)]
pub struct SinkArgs {
    /// Write the rerun log to this .rrd file.
    #[arg(long)]
    pub rrd: Option<PathBuf>,
    /// Start a rerun viewer and log to it.
    #[arg(long, conflicts_with_all = ["rrd", "connect"])]
    pub spawn: bool,
    /// Log to a running rerun viewer (gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, conflicts_with = "rrd")]
    pub connect: Option<String>,
    /// Folder for one OBJ per frame set (same topology, UVs).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// USD ASCII point cache (.usda) of all frame sets.
    #[arg(long)]
    pub usd: Option<PathBuf>,
    /// Leave the camera images out of the rerun log.
    #[arg(long)]
    pub no_images: bool,
    /// Log the coarser hierarchy levels too.
    #[arg(long)]
    pub levels: bool,
    /// Log the face model's 68 landmarks on the mesh (their indices are read from the face model's vertex_indices.json).
    #[arg(long)]
    pub landmarks: bool,
    /// ICT-FaceKit folder for --landmarks [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long, requires = "landmarks")]
    pub face_model: Option<PathBuf>,
    /// Temporal filter of the output mesh: none (each frame set on its own), one-euro (causal) or smoother (non-causal, replay only); settings from docs/eval-temporal.md.
    #[arg(long, value_enum, default_value_t = MeshFilter::None)]
    pub filter: MeshFilter,
    /// Bake an albedo texture per frame set into this folder (PNG in the mesh's UV layout; logged to rerun on the mesh).
    #[arg(long)]
    pub texture: Option<PathBuf>,
    /// Texture side, texels.
    #[arg(long, default_value_t = 1024)]
    pub texture_size: u32,
    /// With --texture, also write the geometry map (world position per texel, metres, OpenEXR).
    #[arg(long)]
    pub geometry_map: bool,
}

impl SinkArgs {
    /// The sinks asked for; `rrd_manifest`: write rerun's chunk manifest
    /// into an .rrd (memory grows with the recording until it is closed).
    pub fn settings(&self, rrd_manifest: bool) -> anyhow::Result<SinkSettings> {
        Ok(SinkSettings {
            rerun: match (&self.rrd, self.spawn, &self.connect) {
                (Some(path), _, _) => Some(RerunTarget::Save {
                    path: path.clone(),
                    manifest: rrd_manifest,
                }),
                (None, true, _) => Some(RerunTarget::Spawn),
                (None, false, Some(url)) => Some(RerunTarget::Connect(url.clone())),
                (None, false, None) => None,
            },
            log_images: !self.no_images,
            log_levels: self.levels,
            landmarks: self
                .landmarks
                .then(|| landmark_indices(&face_model_dir(self.face_model.as_deref())))
                .transpose()?,
            obj_dir: self.out.clone(),
            usd: self.usd.clone(),
            filter: match self.filter {
                MeshFilter::None => None,
                MeshFilter::OneEuro => Some(TemporalFilter::OneEuro(MeshFilterSettings::default())),
                MeshFilter::Smoother => Some(TemporalFilter::DEFAULT_SMOOTHER),
            },
            meshes: None,
            texture: self.texture.clone().map(|dir| TextureOutput {
                dir,
                settings: TextureSettings {
                    size: self.texture_size,
                    ..TextureSettings::default()
                },
                geometry_map: self.geometry_map,
            }),
        })
    }
}

/// A recording, the part of it read, and which frame sets count.
#[derive(Args)]
pub struct RecordingArgs {
    /// MCAP recording.
    pub recording: PathBuf,
    /// Rig TOML [default: the recording's rig.toml attachment].
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Start, seconds from the first message.
    #[arg(long)]
    pub start_s: Option<f64>,
    /// End, seconds from the first message.
    #[arg(long)]
    pub end_s: Option<f64>,
    /// Use only complete frame sets (else sets with at least the rig's minimum views too).
    #[arg(long)]
    pub complete_only: bool,
}

impl RecordingArgs {
    /// The recording opened (checked against the rig when one is given).
    pub fn open(&self) -> anyhow::Result<Recording> {
        let given = self.rig.as_deref().map(Rig::load).transpose()?;
        Ok(Recording::open(&self.recording, given.as_ref())?)
    }

    /// The selected time range of `recording`.
    pub fn range(&self, recording: &Recording) -> TimeRange {
        let (first_ns, _) = recording.time_span_ns().unwrap_or((0, 0));
        let at = |s: Option<f64>| s.map(|s| first_ns.saturating_add((s * 1e9).max(0.0) as u64));
        TimeRange {
            start_ns: at(self.start_s),
            end_ns: at(self.end_s),
        }
    }
}

/// When a live command stops (SIGINT/SIGTERM always).
#[derive(Args)]
pub struct StopArgs {
    /// Stop once every camera delivered this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop this many seconds after the first frame.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Stop when no frame arrived for this many seconds.
    #[arg(long)]
    pub idle_timeout_s: Option<f64>,
}

/// Where a live rig's frames come from.
#[derive(Args)]
pub struct TransportArgs {
    /// The frames' transport: shm (iceoryx2 on this host) or zenoh (TCP, from other hosts: `tofu bridge`, camera hosts).
    #[arg(long, default_value = "shm", value_parser = ["shm", "zenoh"])]
    pub transport: String,
    /// Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    pub zenoh_listen: Vec<String>,
    /// Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.5:7447.
    #[arg(long)]
    pub zenoh_connect: Vec<String>,
}

impl TransportArgs {
    /// The transport chosen.
    pub fn transport(&self) -> anyhow::Result<tofu_rig::pipeline::live_rig::Transport> {
        use tofu_rig::pipeline::live_rig::Transport;
        use tofu_rig::transport::network::Endpoints;
        match self.transport.as_str() {
            "zenoh" => {
                anyhow::ensure!(
                    !self.zenoh_listen.is_empty() || !self.zenoh_connect.is_empty(),
                    "--transport zenoh needs --zenoh-listen or --zenoh-connect (a Zenoh endpoint such as tcp/0.0.0.0:7447)"
                );
                Ok(Transport::Zenoh(Endpoints {
                    listen: self.zenoh_listen.clone(),
                    connect: self.zenoh_connect.clone(),
                }))
            }
            _ => {
                anyhow::ensure!(
                    self.zenoh_listen.is_empty() && self.zenoh_connect.is_empty(),
                    "--zenoh-listen and --zenoh-connect need --transport zenoh"
                );
                Ok(Transport::SharedMemory)
            }
        }
    }
}

impl StopArgs {
    /// The stop conditions.
    pub fn stop_when(&self) -> anyhow::Result<tofu_rig::pipeline::record::StopWhen> {
        Ok(tofu_rig::pipeline::record::StopWhen {
            frames_per_camera: self.frames,
            duration: seconds(self.seconds, "--seconds")?,
            idle: seconds(self.idle_timeout_s, "--idle-timeout-s")?,
        })
    }
}

/// A flag's seconds as a duration.
pub fn seconds(value: Option<f64>, flag: &str) -> anyhow::Result<Option<Duration>> {
    value
        .map(|s| {
            Duration::try_from_secs_f64(s).with_context(|| {
                format!("{flag} must be a non-negative number of seconds, got {s}")
            })
        })
        .transpose()
}
