//! `tofu live`: a running rig over iceoryx2 through the synchronizer, the
//! model and the sinks, as fast as the machine allows.
//!
//! This thread drains the shared-memory queues (iceoryx2 ports stay on the
//! thread that made them) into the synchronizer; every emitted frame set goes
//! to a newest-wins slot ([`LatestSlot`]) read by the reconstruction thread,
//! so a model slower than the rig skips sets (counted) instead of falling
//! behind or growing memory. With `record`, every received frame is also
//! written to an MCAP file by a third thread, so the session's raw data is
//! kept whatever the reconstruction does. A camera that stops publishing
//! leaves incomplete sets (reconstructed while at least the rig's minimum
//! views remain) and is used again as soon as its frames return.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Result;
use serde::Serialize;

use super::latest::{LatestSlot, Taken};
use super::record::{StopReason, StopWhen, receive_frames, write_frames};
use super::stages::{
    FailedSet, Keep, LeftOutViews, Preparation, SinkSettings, SinkTotals, Sinks, StageLatencies,
};
use crate::frame::{Frame, ImageData};
use crate::model::bundle::ModelBundle;
use crate::recording::ChunkCompression;
use crate::rig::Rig;
use crate::sync::{FrameSet, SyncConfig, SyncEvent, SyncReport, Synchronizer};
use crate::temporal::TemporalFilter;
use crate::tracking::{TrackingCounts, TrackingSettings};
use crate::transport::ipc::{self, RigSubscriber};

/// What to run and where the results go.
#[derive(Debug, Clone)]
pub struct LiveSettings {
    /// When to stop (SIGINT/SIGTERM always).
    pub stop: StopWhen,
    /// Reconstruct only complete sets (else sets with the rig's minimum views).
    pub complete_only: bool,
    /// Where the meshes go.
    pub sinks: SinkSettings,
    /// Track from the previous reconstructed set when possible
    /// (`crate::tracking`; a set too long after it is a cut).
    pub tracking: Option<TrackingSettings>,
    /// Also record every received frame (raw, LZ4 chunks) into this MCAP file.
    pub record: Option<PathBuf>,
    /// Frames buffered for the recorder.
    pub record_queue: usize,
    /// How often counters and memory are sampled.
    pub sample_every: Duration,
}

impl Default for LiveSettings {
    fn default() -> Self {
        LiveSettings {
            stop: StopWhen::default(),
            complete_only: false,
            sinks: SinkSettings::default(),
            tracking: None,
            record: None,
            record_queue: 64,
            sample_every: Duration::from_secs(10),
        }
    }
}

/// Counters and memory at one moment of a live run.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LiveSample {
    /// Since the processor started, s.
    pub seconds: f64,
    /// Frames received, all cameras.
    pub frames: u64,
    /// Frame sets emitted by the synchronizer.
    pub sets_emitted: u64,
    /// Sets replaced by a newer one before reconstruction.
    pub sets_replaced: u64,
    /// Sets reconstructed.
    pub sets_reconstructed: u64,
    /// Resident memory of this process, MiB (none where /proc is missing).
    pub rss_mib: Option<f64>,
    /// Heap memory in use (allocated and not freed), MiB (glibc only): flat
    /// while RSS grows means the allocator keeps freed memory, not a leak.
    pub heap_mib: Option<f64>,
}

/// Per camera, what happened to its frames.
#[derive(Debug, Clone, Serialize)]
pub struct LiveCamera {
    /// Camera name.
    pub name: String,
    /// Triggers skipped between consecutive frames (lost before or in transport).
    pub trigger_gaps: u64,
    /// Frames whose header did not match their payload (dropped).
    pub malformed: u64,
    /// Frames written to the recording.
    pub recorded: u64,
}

/// Everything a live run did, machine-readable. Every emitted set is
/// reconstructed, replaced by a newer one (the live policy) or failed:
/// `sets_emitted = sets_reconstructed + sets_replaced + failed.len()`.
#[derive(Debug, Clone, Serialize)]
pub struct LiveSummary {
    /// Rig name.
    pub rig: String,
    /// Why it stopped.
    pub stopped_by: StopReason,
    /// From the first frame to the last, s.
    pub seconds: f64,
    /// Per camera, rig order.
    pub cameras: Vec<LiveCamera>,
    /// The synchronizer's accounting (per camera: received, in sets, missing…).
    pub sync: SyncReport,
    /// Frame sets emitted by the synchronizer.
    pub sets_emitted: u64,
    /// Sets replaced by a newer one before the model was free.
    pub sets_replaced: u64,
    /// Sets reconstructed.
    pub sets_reconstructed: u64,
    /// Emitted sets that could not be reconstructed, with reasons.
    pub failed: Vec<FailedSet>,
    /// Views left out of reconstructed sets (bad image, wrong size…), by reason.
    pub views_left_out: Vec<LeftOutViews>,
    /// Reconstructed sets by the number of views they used.
    pub views_used: std::collections::BTreeMap<usize, u64>,
    /// Reconstructed sets per second.
    pub fps: f64,
    /// Per-stage latencies.
    #[serde(flatten)]
    pub latency: StageLatencies,
    /// Sets per reconstruction mode, when tracking.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracking: Option<TrackingCounts>,
    /// The MCAP file the frames went to, if any.
    pub recording: Option<String>,
    /// Counters and memory over time.
    pub samples: Vec<LiveSample>,
}

/// A set emitted by the synchronizer and when.
type Emitted = (FrameSet<ImageData>, Instant);

/// Counters shared between the receiving and the reconstruction thread.
#[derive(Default)]
struct Shared {
    frames: AtomicU64,
    emitted: AtomicU64,
}

/// Runs the live pipeline on `rig` until `settings.stop` says so.
pub fn run_live(rig: &Rig, bundle: &ModelBundle, settings: &LiveSettings) -> Result<LiveSummary> {
    if matches!(settings.sinks.filter, Some(TemporalFilter::Smoother { .. })) {
        anyhow::bail!(
            "the smoother needs later frame sets; a live run filters with one-euro (causal)"
        );
    }
    let preparation = Preparation::new(rig, bundle, Keep::for_sinks(&settings.sinks));
    let mut reconstructor = preparation.reconstructor(settings.tracking)?;
    let node = ipc::create_node(&format!("tofu-live-{}", std::process::id()))?;
    let mut subscriber = RigSubscriber::open(&node, rig)?;
    let mut sinks = Sinks::open(&settings.sinks, &preparation.rig, bundle)?;
    let mut sync_config = SyncConfig::for_rig(rig);
    sync_config.emit_incomplete = !settings.complete_only;
    let mut sync = Synchronizer::<ImageData>::new(sync_config);
    let slot = LatestSlot::<Emitted>::default();
    let shared = Shared::default();
    let started = Instant::now();
    let (to_recorder, from_receiver) =
        crossbeam_channel::bounded::<Frame>(settings.record_queue.max(1));

    std::thread::scope(|scope| {
        let recording = settings.record.as_ref().map(|path| {
            scope.spawn(move || {
                write_frames(
                    path,
                    rig,
                    crate::recording::ImageFormat::Raw,
                    ChunkCompression::Lz4,
                    from_receiver,
                )
            })
        });
        let reconstructing = scope.spawn(|| -> Result<(SinkTotals, Vec<LiveSample>)> {
            let mut samples = Vec::new();
            let mut next_sample = Instant::now();
            loop {
                if Instant::now() >= next_sample {
                    samples.push(sample(started, &shared, &slot, &sinks.totals));
                    next_sample += settings.sample_every;
                }
                let (set, emitted) = match slot.take(Duration::from_millis(100)) {
                    Taken::Item(item) => item,
                    Taken::Empty => continue,
                    Taken::Closed => break,
                };
                let done = preparation
                    .prepare(set, emitted, None)
                    .and_then(|prepared| reconstructor.reconstruct(prepared));
                match done {
                    Ok(done) => {
                        let metrics = [
                            ("sets/replaced", slot.replaced() as f64),
                            ("memory/rss_mib", resident_mib().unwrap_or(f64::NAN)),
                            ("memory/heap_mib", heap_in_use_mib().unwrap_or(f64::NAN)),
                        ];
                        if let Err(e) = sinks.push(done, &metrics) {
                            slot.close();
                            return Err(e);
                        }
                    }
                    Err(failed) => sinks.fail(failed),
                }
            }
            samples.push(sample(started, &shared, &slot, &sinks.totals));
            Ok((sinks.finish()?, samples))
        });

        let recording_frames = recording.is_some();
        let hand_over = |events: Vec<SyncEvent<ImageData>>| {
            for event in events {
                if let SyncEvent::Set(set) = event {
                    shared.emitted.fetch_add(1, Ordering::Relaxed);
                    slot.put((set, Instant::now()));
                }
            }
        };
        let received = receive_frames(&node, &mut subscriber, &settings.stop, &mut |frame| {
            shared.frames.fetch_add(1, Ordering::Relaxed);
            if recording_frames && to_recorder.send(frame.clone()).is_err() {
                return false; // the recorder failed; its error is reported below
            }
            hand_over(sync.push(frame.stamp, frame.image));
            !reconstructing.is_finished()
        });
        hand_over(sync.finish());
        slot.close();
        drop(to_recorder);
        let recorded = recording
            .map(|writer| writer.join().expect("the writer thread does not panic"))
            .transpose()?;
        let (totals, samples) = reconstructing
            .join()
            .expect("the reconstruction thread does not panic")?;
        let seconds = received.seconds;
        Ok(LiveSummary {
            rig: rig.name.clone(),
            stopped_by: received.stopped_by,
            seconds,
            cameras: rig
                .cameras
                .iter()
                .enumerate()
                .map(|(c, camera)| LiveCamera {
                    name: camera.name.clone(),
                    trigger_gaps: received.counts[c].trigger_gaps,
                    malformed: subscriber.counts()[c].malformed,
                    recorded: recorded.as_ref().map_or(0, |r| r[c]),
                })
                .collect(),
            sync: sync.report().clone(),
            sets_emitted: shared.emitted.load(Ordering::Relaxed),
            sets_replaced: slot.replaced(),
            sets_reconstructed: totals.reconstructed,
            views_used: totals.views_used.clone(),
            fps: totals.reconstructed as f64 / started.elapsed().as_secs_f64().max(1e-9),
            latency: totals.latencies(),
            tracking: totals.tracking,
            recording: settings.record.as_ref().map(|p| p.display().to_string()),
            samples,
            views_left_out: totals.left_out,
            failed: totals.failed,
        })
    })
}

fn sample(
    started: Instant,
    shared: &Shared,
    slot: &LatestSlot<Emitted>,
    totals: &SinkTotals,
) -> LiveSample {
    return_freed_memory();
    LiveSample {
        seconds: started.elapsed().as_secs_f64(),
        frames: shared.frames.load(Ordering::Relaxed),
        sets_emitted: shared.emitted.load(Ordering::Relaxed),
        sets_replaced: slot.replaced(),
        sets_reconstructed: totals.reconstructed,
        rss_mib: resident_mib(),
        heap_mib: heap_in_use_mib(),
    }
}

/// Hands memory the allocator holds but nothing uses back to the system
/// (glibc's `malloc_trim`): a long run's resident size then follows its heap
/// instead of keeping the high-water mark of every arena, which grows in
/// steps whenever the load changes (measured in `docs/soak.md`).
fn return_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free pages of the allocator's arenas.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Heap bytes in use by this process, MiB (glibc's `mallinfo2`: small
/// blocks in use plus mmapped large ones).
pub fn heap_in_use_mib() -> Option<f64> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallinfo2 only reads the allocator's statistics.
        let info = unsafe { libc::mallinfo2() };
        Some((info.uordblks + info.hblkhd) as f64 / (1024.0 * 1024.0))
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        None
    }
}

/// This process's resident set size, MiB (Linux /proc).
pub fn resident_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}
