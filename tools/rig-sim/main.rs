//! `rig-sim`: a live synthetic capture rig. Renders a performance of the
//! synthetic subject once, then publishes it camera by camera over iceoryx2
//! in real time at the rig's frame rate (looping the rendered frames, the
//! trigger counter counting on), with the timing faults a real rig has:
//! per-camera clock offsets, timestamp jitter, dropped frames, and a camera
//! process that stops and restarts.
//!
//! With `--zenoh-connect` / `--zenoh-listen` the cameras publish over Zenoh
//! instead (a camera host on the network, same contract).
//!
//! `rig-sim --rig rig-config/synthetic-8cam.toml --seconds 10`

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use clap::Parser;
use tofu_rig::frame::PixelFormat;
use tofu_rig::rig::Rig;
use tofu_rig::synth::faults::{FaultInjector, TimingFaults};
use tofu_rig::synth::sequence::{PerformanceSpec, performance};
use tofu_rig::synth::{self, Exposure, FaceModel, Lighting, Subject};
use tofu_rig::transport::ipc::{self, CameraPublisher, RawPixels};
use tofu_rig::transport::network::{self, Endpoints, NetworkPublisher};

#[derive(Parser)]
#[command(
    name = "rig-sim",
    about = "Publish a synthetic rig over iceoryx2 (or Zenoh) in real time"
)]
struct Args {
    /// Rig description.
    #[arg(long, default_value = "rig-config/synthetic-8cam.toml")]
    rig: PathBuf,
    /// ICT-FaceKit folder [default: $TOFU_FACE_MODEL, else ../shared/facemodel/ict-facekit].
    #[arg(long)]
    face_model: Option<PathBuf>,
    /// Seed of the subject.
    #[arg(long, default_value_t = 1)]
    subject_seed: u64,
    /// Seed of the performance and the faults.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Distinct frames rendered before streaming (then looped).
    #[arg(long, default_value_t = 30)]
    rendered_frames: usize,
    /// Triggers to publish [default: endless; stop with Ctrl-C].
    #[arg(long)]
    triggers: Option<u64>,
    /// Frame rate [default: the rig's].
    #[arg(long)]
    fps: Option<f64>,
    /// Per-camera clock offset, drawn from ±this, ms.
    #[arg(long, default_value_t = 0.0)]
    clock_offset_ms: f64,
    /// Per-frame timestamp jitter, drawn from ±this, ms.
    #[arg(long, default_value_t = 0.0)]
    jitter_ms: f64,
    /// Probability of dropping each frame.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Leave the trigger counter out of the frame headers (sync by time only).
    #[arg(long)]
    no_trigger: bool,
    /// A camera whose process stops and restarts (by name).
    #[arg(long)]
    stall_camera: Option<String>,
    /// Trigger at which it stops.
    #[arg(long, default_value_t = 30)]
    stall_at: u64,
    /// Triggers it stays away.
    #[arg(long, default_value_t = 30)]
    stall_for: u64,
    /// A camera that stamps its exposures with its own free-running clock
    /// (ns since it started) instead of Unix time (by name).
    #[arg(long)]
    free_running_clock: Option<String>,
    /// Before streaming, wait until every camera has this many subscribers.
    #[arg(long, default_value_t = 0)]
    wait_subscribers: usize,
    /// Give up waiting for subscribers after this long, seconds.
    #[arg(long, default_value_t = 30.0)]
    wait_timeout_s: f64,
    /// Write one JSON line per delivered frame (camera, trigger, exposure_ns, hash).
    #[arg(long)]
    manifest: Option<PathBuf>,
    /// Publish over Zenoh to this endpoint (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    zenoh_connect: Vec<String>,
    /// Publish over Zenoh, listening on this endpoint (repeatable).
    #[arg(long)]
    zenoh_listen: Vec<String>,
    /// The host name Zenoh messages carry.
    #[arg(long, default_value = "rig-sim")]
    host: String,
}

/// One camera's way out: this host's shared memory or the network.
enum CameraOutput {
    SharedMemory(CameraPublisher),
    Network(NetworkPublisher),
}

impl CameraOutput {
    /// Sends a frame; how many subscribers it reached (over the network:
    /// 1, Zenoh does not say).
    fn publish(
        &self,
        trigger: Option<u64>,
        exposure_ns: u64,
        pixels: &RawPixels,
    ) -> anyhow::Result<usize> {
        Ok(match self {
            CameraOutput::SharedMemory(p) => p.publish(trigger, exposure_ns, pixels)?,
            CameraOutput::Network(p) => p.publish(trigger, exposure_ns, pixels).map(|()| 1)?,
        })
    }

    fn ready(&self, wanted: usize) -> bool {
        match self {
            CameraOutput::SharedMemory(p) => p.subscriber_count() >= wanted,
            CameraOutput::Network(p) => p.has_subscribers(),
        }
    }

    fn connect(&self) -> anyhow::Result<()> {
        if let CameraOutput::SharedMemory(p) = self {
            p.connect()?;
        }
        Ok(())
    }
}

fn main() -> std::process::ExitCode {
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {}", tofu_rig::error_report(&error));
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    // iceoryx2 warns about its missing optional config file on every start.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let rig = Rig::load(&args.rig)?;
    let fps = args.fps.unwrap_or(rig.fps);
    if !(fps.is_finite() && fps > 0.0) || args.rendered_frames == 0 {
        bail!("--fps must be positive and --rendered-frames at least 1");
    }
    let camera_named = |flag: &str, name: &Option<String>| -> anyhow::Result<Option<usize>> {
        name.as_ref()
            .map(|name| {
                rig.cameras
                    .iter()
                    .position(|c| &c.name == name)
                    .with_context(|| format!("{flag}: no camera `{name}` in rig `{}`", rig.name))
            })
            .transpose()
    };
    let stall_camera = camera_named("--stall-camera", &args.stall_camera)?;
    let free_running_camera = camera_named("--free-running-clock", &args.free_running_clock)?;

    let started = Instant::now();
    let frames = render(&args, &rig, fps)?;
    eprintln!(
        "rendered {} frame sets of {} cameras in {:.1} s",
        frames.len(),
        rig.cameras.len(),
        started.elapsed().as_secs_f64()
    );

    // The node also notices Ctrl-C / SIGTERM, over either transport.
    let node = ipc::create_node(&format!("rig-sim-{}", std::process::id()))?;
    let session = if args.zenoh_connect.is_empty() && args.zenoh_listen.is_empty() {
        None
    } else {
        Some(network::open_session(&Endpoints {
            listen: args.zenoh_listen.clone(),
            connect: args.zenoh_connect.clone(),
        })?)
    };
    let open = |camera: usize| -> anyhow::Result<CameraOutput> {
        Ok(match &session {
            None => CameraOutput::SharedMemory(CameraPublisher::create(&node, &rig, camera)?),
            Some(session) => CameraOutput::Network(NetworkPublisher::create(
                session,
                &rig.name,
                &rig.cameras[camera].name,
                &args.host,
            )?),
        })
    };
    let mut publishers: Vec<Option<CameraOutput>> = (0..rig.cameras.len())
        .map(|i| open(i).map(Some))
        .collect::<Result<_, _>>()?;
    if args.wait_subscribers > 0 {
        wait_for_subscribers(
            &node,
            &publishers,
            args.wait_subscribers,
            args.wait_timeout_s,
        )?;
    }

    let faults = TimingFaults {
        clock_offset_ms: args.clock_offset_ms,
        jitter_ms: args.jitter_ms,
        drop_probability: args.drop_rate,
    };
    let mut injector = FaultInjector::new(faults, rig.cameras.len(), args.seed);
    let period = Duration::from_secs_f64(1.0 / fps);
    let mut stats = vec![CameraStats::default(); rig.cameras.len()];
    let hashes: Vec<Vec<u64>> = frames
        .iter()
        .map(|set| {
            set.iter()
                .map(|image| tofu_rig::frame::content_hash(image.as_raw()))
                .collect()
        })
        .collect();
    let mut manifest = match &args.manifest {
        Some(path) => Some(std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        )),
        None => None,
    };
    let stream_start = Instant::now();
    let mut trigger = 0u64;
    while args.triggers.is_none_or(|n| trigger < n) {
        // Sleep until the trigger, waking for Ctrl-C / SIGTERM (iceoryx2's node wait).
        let due = stream_start + period * trigger as u32;
        let now = Instant::now();
        if due > now && node.wait(due - now).is_err() {
            break;
        }
        let trigger_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        let timing = injector.trigger(trigger_ns);
        let images = &frames[(trigger % frames.len() as u64) as usize];
        for (camera, image) in images.iter().enumerate() {
            if stall_camera == Some(camera) {
                let stalled = (args.stall_at..args.stall_at + args.stall_for).contains(&trigger);
                if stalled && publishers[camera].is_some() {
                    publishers[camera] = None; // the camera process goes away
                } else if !stalled && publishers[camera].is_none() {
                    publishers[camera] = Some(open(camera)?);
                    stats[camera].restarts += 1;
                }
            }
            let Some(publisher) = &publishers[camera] else {
                stats[camera].stalled += 1;
                continue;
            };
            let (mut exposure_ns, dropped) = timing[camera];
            if free_running_camera == Some(camera) {
                exposure_ns = stream_start.elapsed().as_nanos() as u64;
            }
            if dropped {
                stats[camera].dropped += 1;
                continue;
            }
            let (width, height) = image.dimensions();
            let trigger_field = (!args.no_trigger).then_some(trigger);
            let pixels = RawPixels {
                width,
                height,
                stride: width * 3,
                format: PixelFormat::Rgb8,
                pixels: image.as_raw(),
            };
            match publisher.publish(trigger_field, exposure_ns, &pixels) {
                Ok(0) => stats[camera].unreceived += 1,
                Ok(_) => {
                    stats[camera].sent += 1;
                    if let Some(out) = manifest.as_mut() {
                        let hash = hashes[(trigger % frames.len() as u64) as usize][camera];
                        let line = serde_json::json!({"camera": camera, "trigger": trigger_field, "exposure_ns": exposure_ns, "hash": hash.to_string()});
                        writeln!(out, "{line}")?;
                    }
                }
                Err(e) => {
                    eprintln!("warning: {e}");
                    stats[camera].failed += 1;
                }
            }
        }
        trigger += 1;
    }
    if let Some(mut out) = manifest {
        out.flush()?;
    }
    let seconds = stream_start.elapsed().as_secs_f64();
    println!(
        "published {trigger} triggers in {seconds:.2} s ({:.2} triggers/s) on rig `{}`",
        trigger as f64 / seconds.max(1e-9),
        rig.name
    );
    println!(
        "{:<10} {:>7} {:>8} {:>8} {:>11} {:>7} {:>9}",
        "camera", "sent", "dropped", "stalled", "unreceived", "failed", "restarts"
    );
    for (camera, s) in rig.cameras.iter().zip(&stats) {
        println!(
            "{:<10} {:>7} {:>8} {:>8} {:>11} {:>7} {:>9}",
            camera.name, s.sent, s.dropped, s.stalled, s.unreceived, s.failed, s.restarts
        );
    }
    Ok(())
}

#[derive(Debug, Clone, Copy, Default)]
struct CameraStats {
    sent: u64,
    dropped: u64,
    stalled: u64,
    unreceived: u64,
    failed: u64,
    restarts: u64,
}

/// Renders the performance once: per frame, per camera, an RGB image.
fn render(args: &Args, rig: &Rig, fps: f64) -> anyhow::Result<Vec<Vec<image::RgbImage>>> {
    let model = FaceModel::load(&synth::face_model::face_model_dir(
        args.face_model.as_deref(),
    ))?;
    let subject = Subject::sample(&model, args.subject_seed);
    let spec = PerformanceSpec {
        fps,
        frames: args.rendered_frames,
        seed: args.seed,
    };
    let lighting = Lighting::default();
    Ok(performance(&model, &subject, &spec)
        .iter()
        .enumerate()
        .map(|(frame, params)| {
            let exposures: Vec<Exposure> = (0..rig.cameras.len() as u64)
                .map(|camera| Exposure::for_frame(args.seed, frame as u64, camera))
                .collect();
            synth::render_frame(
                &model,
                &subject.appearance,
                params,
                &rig.cameras,
                &lighting,
                &exposures,
            )
            .1
            .into_iter()
            .map(|view| view.image)
            .collect()
        })
        .collect())
}

fn wait_for_subscribers(
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    publishers: &[Option<CameraOutput>],
    wanted: usize,
    timeout_s: f64,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
    loop {
        let ready = publishers.iter().flatten().all(|p| p.ready(wanted));
        if ready {
            publishers
                .iter()
                .flatten()
                .try_for_each(CameraOutput::connect)?;
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!(
                "timed out after {timeout_s} s waiting for {wanted} subscriber(s) on every camera"
            );
        }
        if node.wait(Duration::from_millis(10)).is_err() {
            bail!("interrupted while waiting for subscribers");
        }
    }
}
