//! Commands that read a rig's frames: `replay`, `live`, `record`, `bridge`
//! and `inspect`, and the summaries they print.

use std::path::PathBuf;

use clap::Args;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::config::TrackingSettings;
use tofu_rig::pipeline::accounting::{FailedSet, LeftOutViews, SkippedEntry, StageLatencies};
use tofu_rig::recording::{ChunkCompression, ImageFormat};
use tofu_rig::rig::Rig;
use tofu_rig::sync::SyncReport;
use tofu_rig::tracking::TrackingCounts;
use tofu_rig::transport::contract::ReceiveCounts;

use super::args::{
    ReconstructionArgs, RecordingArgs, SinkArgs, StopArgs, SummaryArgs, TrackingArgs,
    TransportArgs, seconds,
};

#[derive(Args)]
pub struct ReplayArgs {
    #[command(flatten)]
    source: RecordingArgs,
    #[command(flatten)]
    reconstruction: ReconstructionArgs,
    /// Stop after this many frame sets.
    #[arg(long)]
    max_sets: Option<u64>,
    #[command(flatten)]
    summary: SummaryArgs,
    /// Frame sets buffered between stages.
    #[arg(long, default_value_t = 2)]
    queue: usize,
    #[command(flatten)]
    sinks: SinkArgs,
}

#[derive(Args)]
pub struct LiveArgs {
    /// Rig description (names the services to subscribe to).
    #[arg(long)]
    rig: PathBuf,
    #[command(flatten)]
    transport: TransportArgs,
    #[command(flatten)]
    reconstruction: ReconstructionArgs,
    /// Also record every received frame (raw, LZ4) into this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    #[command(flatten)]
    stop: StopArgs,
    /// Reconstruct only complete frame sets.
    #[arg(long)]
    complete_only: bool,
    /// Write rerun's chunk manifest (the .rrd footer, for random access) into --rrd: rerun keeps it in memory until the file closes, so memory grows with the session; without it memory stays flat and `rerun rrd optimize` adds it afterwards.
    #[arg(long, requires = "rrd")]
    rrd_manifest: bool,
    /// Seconds between samples of counters and memory (in the report).
    #[arg(long, default_value_t = 10.0)]
    sample_every_s: f64,
    /// Serve session control over HTTP on this address (GET /status, POST /takes, POST /takes/stop, GET /metrics), e.g. 127.0.0.1:8700.
    #[arg(long)]
    control: Option<std::net::SocketAddr>,
    /// Token every control request must carry (Authorization: Bearer TOKEN) [default: $TOFU_CONTROL_TOKEN]; needed to bind beyond localhost.
    #[arg(long, requires = "control")]
    control_token: Option<String>,
    /// Folder the takes started over --control are written to.
    #[arg(long, default_value = "takes", requires = "control")]
    takes_dir: PathBuf,
    #[command(flatten)]
    summary: SummaryArgs,
    #[command(flatten)]
    sinks: SinkArgs,
}

#[derive(Args)]
pub struct BridgeArgs {
    /// Rig description (names the services to forward).
    #[arg(long)]
    rig: PathBuf,
    /// A camera of the rig on this host (repeatable; all when none is given).
    #[arg(long = "camera")]
    cameras: Vec<String>,
    /// Zenoh endpoint of the processor to connect to (repeatable), e.g. tcp/10.0.0.2:7447.
    #[arg(long)]
    zenoh_connect: Vec<String>,
    /// Zenoh endpoint to listen on instead (repeatable).
    #[arg(long)]
    zenoh_listen: Vec<String>,
    /// This host's name in every message [default: the host name].
    #[arg(long)]
    host: Option<String>,
    /// JPEG-encode raw frames at this quality (1–100) before sending, for links slower than raw pixels need.
    #[arg(long)]
    jpeg_quality: Option<u8>,
    #[command(flatten)]
    stop: StopArgs,
    #[command(flatten)]
    summary: SummaryArgs,
}

#[derive(Args)]
pub struct InspectArgs {
    #[command(flatten)]
    source: RecordingArgs,
}

#[derive(Args)]
pub struct LiveRecordArgs {
    /// Rig description (names the services to subscribe to).
    #[arg(long)]
    rig: PathBuf,
    #[command(flatten)]
    transport: TransportArgs,
    /// Output MCAP file.
    #[arg(short, long)]
    output: PathBuf,
    /// Image storage: raw (lossless, as received), png (lossless) or jpeg.
    #[arg(long, default_value = "raw", value_parser = ["raw", "png", "jpeg"])]
    format: String,
    /// JPEG quality (1–100).
    #[arg(long, default_value_t = 90)]
    quality: u8,
    #[command(flatten)]
    stop: StopArgs,
    /// Frames buffered between receiving and writing [default: 2 s of the rig's frames].
    #[arg(long)]
    queue: Option<usize>,
    /// Chunk compression: lz4 (keeps up with raw frames), zstd (smaller) or none.
    #[arg(long, default_value = "lz4", value_parser = ["lz4", "zstd", "none"])]
    compression: String,
}

/// An image storage named on the command line.
pub fn image_format(name: &str, quality: u8) -> ImageFormat {
    match name {
        "png" => ImageFormat::Png,
        "raw" => ImageFormat::Raw,
        _ => ImageFormat::Jpeg { quality },
    }
}

pub fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    use tofu_rig::pipeline::replay::{ReplaySettings, replay};

    args.summary.check()?;
    let recording = args.source.open()?;
    let (bundle, tracking) = args.reconstruction.load()?;
    let settings = ReplaySettings {
        range: args.source.range(&recording),
        max_sets: args.max_sets,
        complete_only: args.source.complete_only,
        queue: args.queue,
        sinks: args.sinks.settings(true)?,
        tracking,
        device: args.reconstruction.device,
        probe: Default::default(),
        parallel_sets: args.reconstruction.parallel_sets.unwrap_or(0),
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
    // Ctrl-C finishes the sets in flight and writes everything out.
    tofu_rig::pipeline::interrupt::stop_on_signals();
    let summary = replay(&recording, &bundle, &settings, &|done| {
        bar.set_position(done)
    })?;
    bar.finish_and_clear();
    print_replay_summary(&summary, recording.rig());
    if let (Some(path), None) = (&args.sinks.rrd, &summary.sink_failure) {
        println!("rerun log: {}", path.display());
    }
    args.summary.write(&summary)?;
    if let Some(failure) = &summary.sink_failure {
        anyhow::bail!("{failure}");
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

fn print_replay_summary(s: &tofu_rig::pipeline::replay::ReplaySummary, rig: &Rig) {
    println!("{}: rig `{}`", s.recording, rig.name);
    if let Some(truncation) = &s.truncated {
        println!("truncated: {truncation}");
    }
    for note in &s.recording_notes {
        println!("note: {note}");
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
        } else if s.interrupted {
            " (stopped by a signal: the set being reconstructed was finished, those after it are failed as interrupted)"
        } else {
            ""
        }
    );
    print_failed(&s.failed);
    print_left_out(&s.views_left_out);
    print_clocks(rig, &s.sync);
    print_skipped_and_unreadable(&s.skipped, &s.unreadable_messages);
    println!(
        "{:.2} frame sets/s over {:.1} s (model on {})",
        s.fps, s.seconds, s.device
    );
    print_tracking(s.tracking);
    print_latencies(&s.latency);
    if let Some(m) = s.median_v2v_mm {
        println!(
            "error against ground truth ({} sets): median v2v {m:.2} mm",
            s.sets_with_ground_truth
        );
    }
    if let Some(peak) = s.peak_resident_mib {
        println!("peak resident memory: {peak:.0} MiB");
    }
}

/// The least cut gap of live tracking, s. Live, the newest set wins, so the
/// next set reconstructed was captured when the last one finished: a whole
/// network set later on a CPU (about a second on 2 cores). A recording's
/// gap of that length is frames lost; live it is the processor's own
/// pace, and the tracked set's confidence still catches a face that moved
/// too far in it.
const LIVE_MAX_GAP_S: f64 = 2.0;

/// Live tracking as the model tracks, with what live differs in where the
/// command line left it open: the cut gap at least [`LIVE_MAX_GAP_S`], and
/// no refined level where the model's surface steps can judge a set (live,
/// the surface steps alone reconstructed 1.7 times the sets of one refined
/// level, whose tests judged a third of the attempts unsure;
/// `docs/temporal.md`, "Tracking without a refined level").
fn live_tracking(
    mut tracking: TrackingSettings,
    given: &TrackingArgs,
    bundle: &ModelBundle,
) -> TrackingSettings {
    if given.max_gap_s.is_none() {
        tracking.max_gap_s = tracking.max_gap_s.max(LIVE_MAX_GAP_S);
    }
    if given.tracking_levels.is_none() && bundle.reads_sweep_depths() {
        tracking.refined_levels = 0;
    }
    tracking
}

pub fn live(args: LiveArgs) -> anyhow::Result<()> {
    use tofu_rig::pipeline::live::{LiveSettings, run_live};

    args.summary.check()?;
    let rig = Rig::load(&args.rig)?;
    let (bundle, tracking) = args.reconstruction.load()?;
    let tracking = tracking.map(|t| live_tracking(t, &args.reconstruction.tracking, &bundle));
    let sample_every = seconds(Some(args.sample_every_s), "--sample-every-s")?
        .unwrap_or(std::time::Duration::from_secs(10));
    let control = args
        .control
        .map(|address| tofu_rig::pipeline::control::ControlSettings {
            address,
            token: args
                .control_token
                .clone()
                .or_else(|| std::env::var("TOFU_CONTROL_TOKEN").ok())
                .filter(|t| !t.is_empty()),
            takes_dir: args.takes_dir.clone(),
        });
    let settings = LiveSettings {
        control,
        transport: args.transport.transport()?,
        stop: args.stop.stop_when()?,
        complete_only: args.complete_only,
        sinks: args.sinks.settings(args.rrd_manifest)?,
        tracking,
        record: args.record.clone(),
        sample_every,
        device: args.reconstruction.device,
        parallel_sets: args.reconstruction.parallel_sets.unwrap_or(0),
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
    print_live_summary(&summary, &rig);
    args.summary.write(&summary)?;
    match &summary.sink_failure {
        Some(failure) => anyhow::bail!("{failure}"),
        None => Ok(()),
    }
}

fn print_live_summary(s: &tofu_rig::pipeline::live::LiveSummary, rig: &Rig) {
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
        "{:<10} {:>9} {:>8} {:>8} {:>10} {:>6} {:>9} {:>10} {:>10} {:>8} {:>9}",
        "camera",
        "received",
        "in sets",
        "missing",
        "duplicate",
        "late",
        "unmatched",
        "trig gaps",
        "refused",
        "rx errs",
        "recorded"
    );
    for (camera, counts) in s.cameras.iter().zip(&s.sync.cameras) {
        println!(
            "{:<10} {:>9} {:>8} {:>8} {:>10} {:>6} {:>9} {:>10} {:>10} {:>8} {:>9}",
            camera.name,
            counts.received,
            counts.in_sets,
            counts.missing,
            counts.duplicate,
            counts.late,
            counts.unmatched,
            camera.trigger_gaps,
            camera.transport.rejected_frames(),
            camera.transport.receive_errors,
            camera.recorded
        );
    }
    print_clocks(rig, &s.sync);
    print_network(&s.cameras);
    for camera in &s.cameras {
        if let Some(reason) = &camera.unavailable {
            println!("  camera `{}` left out: {reason}", camera.name);
        }
        print_refused(&camera.name, &camera.transport);
    }
    print_failed(&s.failed);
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
    if let Some(peak) = s.peak_resident_mib {
        println!("peak resident memory: {peak:.0} MiB");
    }
    if let Some(path) = &s.recording {
        println!("frames recorded into {path}");
    }
    for take in &s.takes {
        let written: u64 = take.written.iter().flatten().sum();
        println!(
            "take `{}`: {written} frames in {:.1} s into {} ({} dropped by its writer's queue)",
            take.request.name, take.seconds, take.path, take.dropped
        );
    }
}

/// Names each reason a camera's frames were refused for, with the first
/// one's header values.
/// Over the network: each camera's host and its clock against this host's,
/// naming the hosts whose clocks are off.
fn print_network(cameras: &[tofu_rig::pipeline::live::LiveCamera]) {
    if cameras.iter().all(|c| c.network.is_none()) {
        return;
    }
    println!(
        "{:<10} {:<16} {:>14} {:>12} {:>12}",
        "camera", "host", "offset (ms)", "median (ms)", "drift (ppm)"
    );
    let mut off_hosts = std::collections::BTreeSet::new();
    for camera in cameras {
        let Some(network) = &camera.network else {
            continue;
        };
        let hosts: Vec<&str> = network.hosts.keys().map(String::as_str).collect();
        let host = if hosts.is_empty() {
            "(none yet)".to_string()
        } else {
            hosts.join(",")
        };
        match &network.clock {
            Some(clock) => {
                println!(
                    "{:<10} {:<16} {:>14.2} {:>12.2} {:>12}{}",
                    camera.name,
                    host,
                    clock.offset_ms,
                    clock.median_ms,
                    clock
                        .drift_ppm
                        .map_or("-".to_string(), |d| format!("{d:.1}")),
                    if clock.off { "  clock off" } else { "" }
                );
                if clock.off {
                    off_hosts.insert(host);
                }
            }
            None => println!("{:<10} {:<16} {:>14}", camera.name, host, "-"),
        }
    }
    for host in off_hosts {
        println!(
            "  host `{host}`: its capture clock is off against this host's (arrival minus exposure below -{} ms or above {} ms): sync its clock (PTP, chrony)",
            tofu_rig::transport::network::CLOCK_AHEAD_LIMIT_MS,
            tofu_rig::transport::network::CLOCK_BEHIND_LIMIT_MS
        );
    }
}

fn print_refused(camera: &str, counts: &ReceiveCounts) {
    for (problem, refused) in &counts.rejected {
        println!(
            "  camera `{camera}`: {} frames refused, {problem} (first: {})",
            refused.frames, refused.first
        );
    }
}

/// Names every camera whose clock or counter is off (`tolerance_ms`: the
/// rig's sync tolerance).
fn print_clocks(rig: &Rig, report: &SyncReport) {
    for (camera, clock) in rig.cameras.iter().zip(&report.clocks) {
        if !clock.is_off(rig.sync_tolerance_ms) {
            continue;
        }
        let mut notes = Vec::new();
        if let Some(offset) = clock.offset_ms {
            notes.push(format!("offset {offset:+.1} ms against the others"));
        }
        if let Some(drift) = clock.drift_ppm {
            notes.push(format!("drift {drift:+.1} ppm"));
        }
        if clock.outlier_stamps > 0 {
            notes.push(format!("{} outlier stamps", clock.outlier_stamps));
        }
        if clock.trigger_resets > 0 {
            notes.push(format!(
                "trigger counter re-anchored on its exposure times {} times",
                clock.trigger_resets
            ));
        }
        println!("  clock of camera `{}`: {}", camera.name, notes.join(", "));
    }
}

fn print_skipped_and_unreadable(skipped: &[SkippedEntry], unreadable: &[String]) {
    for k in skipped {
        println!(
            "  skipped set at {} ns (trigger {:?}, cameras {:?}): {}",
            k.reference_ns, k.trigger, k.cameras, k.reason
        );
    }
    for e in unreadable {
        println!("  unreadable: {e}");
    }
}

fn print_failed(failed: &[FailedSet]) {
    for f in failed {
        println!(
            "  failed set {} at {} ns: {}",
            f.index, f.reference_ns, f.reason
        );
    }
}

fn print_left_out(left_out: &[LeftOutViews]) {
    for l in left_out {
        println!(
            "  view left out of {} reconstructed sets (first: set {}): {}",
            l.sets, l.first_set, l.reason
        );
    }
}

fn print_tracking(counts: Option<TrackingCounts>) {
    if let Some(counts) = counts {
        println!("tracking: {counts}");
    }
}

fn print_latencies(latency: &StageLatencies) {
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

pub fn inspect(args: InspectArgs) -> anyhow::Result<()> {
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
    for note in recording.notes() {
        println!("note: {note}");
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
        "{:<10} {:>8} {:>8} {:>10} {:>6} {:>10} {:>8} {:>8}",
        "camera", "received", "in sets", "duplicate", "late", "unmatched", "outliers", "missing"
    );
    for (camera, c) in rig.cameras.iter().zip(&report.cameras) {
        println!(
            "{:<10} {:>8} {:>8} {:>10} {:>6} {:>10} {:>8} {:>8}",
            camera.name,
            c.received,
            c.in_sets,
            c.duplicate,
            c.late,
            c.unmatched,
            c.outliers,
            c.missing
        );
    }
    if report.unknown_camera > 0 {
        println!("frames of unknown cameras: {}", report.unknown_camera);
    }
    print_clocks(rig, report);
    let skipped: Vec<SkippedEntry> = result.skipped.iter().map(SkippedEntry::from).collect();
    let unreadable: Vec<String> = result.read_errors.iter().map(|e| e.to_string()).collect();
    print_skipped_and_unreadable(&skipped, &unreadable);
    Ok(())
}

pub fn record_live(args: LiveRecordArgs) -> anyhow::Result<()> {
    use tofu_rig::pipeline::record::{LiveRecordOptions, record_live};

    let rig = Rig::load(&args.rig)?;
    tofu_rig::files::check_writable_file(&args.output)?;
    let options = LiveRecordOptions {
        image_format: image_format(&args.format, args.quality),
        stop: args.stop.stop_when()?,
        queue_frames: args
            .queue
            .unwrap_or_else(|| tofu_rig::pipeline::record::record_queue_frames(&rig)),
        chunk_compression: match args.compression.as_str() {
            "zstd" => ChunkCompression::Zstd,
            "none" => ChunkCompression::None,
            _ => ChunkCompression::Lz4,
        },
    };
    eprintln!(
        "recording rig `{}` ({} cameras) into {}; Ctrl-C stops",
        rig.name,
        rig.cameras.len(),
        args.output.display()
    );
    let report = record_live(&rig, &args.transport.transport()?, &args.output, &options)?;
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
        "{:<10} {:>8} {:>13} {:>10} {:>14}",
        "camera", "written", "trigger gaps", "refused", "receive errors"
    );
    for (camera, counts) in rig.cameras.iter().zip(&report.cameras) {
        println!(
            "{:<10} {:>8} {:>13} {:>10} {:>14}",
            camera.name,
            counts.written,
            counts.trigger_gaps,
            counts.received.rejected_frames(),
            counts.received.receive_errors
        );
    }
    for ((camera, reason), counts) in rig
        .cameras
        .iter()
        .zip(&report.unavailable)
        .zip(&report.cameras)
    {
        if let Some(reason) = reason {
            println!("  camera `{}` left out: {reason}", camera.name);
        }
        print_refused(&camera.name, &counts.received);
    }
    Ok(())
}

pub fn bridge(args: BridgeArgs) -> anyhow::Result<()> {
    use tofu_rig::pipeline::bridge::{BridgeSettings, run_bridge};
    use tofu_rig::transport::network::Endpoints;

    args.summary.check()?;
    anyhow::ensure!(
        !args.zenoh_connect.is_empty() || !args.zenoh_listen.is_empty(),
        "tofu bridge needs --zenoh-connect (the processor's Zenoh endpoint, e.g. tcp/10.0.0.2:7447) or --zenoh-listen"
    );
    let rig = Rig::load(&args.rig)?;
    let host = args.host.clone().unwrap_or_else(host_name);
    let settings = BridgeSettings {
        cameras: args.cameras.clone(),
        endpoints: Endpoints {
            listen: args.zenoh_listen.clone(),
            connect: args.zenoh_connect.clone(),
        },
        host: host.clone(),
        jpeg_quality: args.jpeg_quality,
        stop: args.stop.stop_when()?,
    };
    eprintln!(
        "bridge: rig `{}` from this host's shared memory to Zenoh as host `{host}`; Ctrl-C stops",
        rig.name
    );
    let report = run_bridge(&rig, &settings)?;
    println!(
        "bridged {:.1} s, stopped by {:?}",
        report.seconds, report.stopped_by
    );
    println!(
        "{:<10} {:>9} {:>10} {:>10} {:>12}",
        "camera", "received", "forwarded", "trig gaps", "send errors"
    );
    for camera in &report.cameras {
        println!(
            "{:<10} {:>9} {:>10} {:>10} {:>12}",
            camera.name,
            camera.received.frames,
            camera.forwarded,
            camera.trigger_gaps,
            camera.send_errors
        );
        print_refused(&camera.name, &camera.received);
    }
    args.summary.write(&report)?;
    Ok(())
}

/// This host's name (`/etc/hostname`, else `HOSTNAME`, else "localhost").
fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "localhost".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tracking_args(levels: Option<usize>, max_gap_s: Option<f64>) -> TrackingArgs {
        TrackingArgs {
            tracking: true,
            tracking_levels: levels,
            keyframe_every: None,
            max_spread_ratio: None,
            max_shift_ratio: None,
            max_disagreement_change: None,
            max_depth_drop: None,
            max_gap_s,
            tracking_passes: None,
            tracking_rounds: None,
            tracking_settled_mm: None,
            tracking_fit_iterations: None,
        }
    }

    fn shipped() -> ModelBundle {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tofu-lite.safetensors");
        ModelBundle::load(&path, &candle_core::Device::Cpu).expect("the shipped bundle")
    }

    #[test]
    fn live_tracks_on_the_surface_steps_and_cuts_late_unless_told() {
        let bundle = shipped();
        let own = bundle.config.tracking;
        assert_eq!(own.refined_levels, 1, "the shipped bundle's own");
        let open = tracking_args(None, None);
        let live = live_tracking(open.settings(&bundle).unwrap().unwrap(), &open, &bundle);
        assert_eq!(live.refined_levels, 0);
        assert_eq!(live.max_gap_s, LIVE_MAX_GAP_S);

        let told = tracking_args(Some(1), Some(0.1));
        let live = live_tracking(told.settings(&bundle).unwrap().unwrap(), &told, &bundle);
        assert_eq!((live.refined_levels, live.max_gap_s), (1, 0.1));

        // Surface steps that measure no depths cannot judge a set alone.
        let bare = shipped().without_surface_refinement();
        let live = live_tracking(open.settings(&bare).unwrap().unwrap(), &open, &bare);
        assert_eq!(live.refined_levels, own.refined_levels);
    }
}
