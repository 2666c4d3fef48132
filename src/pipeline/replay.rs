//! `tofu replay`: a recording through the synchronizer, the model and the
//! sinks. Three stages run concurrently over bounded channels: a reader
//! (messages → synchronizer → decoded, resized network inputs), inference
//! (the model, multi-threaded inside), and sinks (rerun, OBJ, USD). Decode
//! of set t+1 overlaps inference of t; a slow sink back-pressures inference.
//! Every frame set is accounted for: reconstructed, skipped by the
//! synchronizer, or failed, each with its reason.

use std::collections::{HashMap, VecDeque};
use std::time::Instant;

use anyhow::Result;
use crossbeam_channel::bounded;
use nalgebra::Point3;
use serde::Serialize;

use super::stages::{
    FailedSet, Keep, LeftOutViews, Preparation, Prepared, Reconstructed, SinkSettings, Sinks,
    StageLatencies,
};
use crate::frame::ImageData;
use crate::model::bundle::ModelBundle;
use crate::recording::{RecordedMessage, Recording, RecordingReadError, TimeRange, Truncation};
use crate::sync::{FrameSet, SkippedSet, SyncConfig, SyncEvent, SyncReport, Synchronizer};
use crate::tracking::{TrackingCounts, TrackingSettings};

/// What to replay and where the results go.
#[derive(Debug, Clone, Default)]
pub struct ReplaySettings {
    /// Part of the recording read.
    pub range: TimeRange,
    /// Stop after this many emitted frame sets.
    pub max_sets: Option<u64>,
    /// Reconstruct only complete sets (else sets with the rig's minimum views).
    pub complete_only: bool,
    /// Frame sets buffered between stages.
    pub queue: usize,
    /// Where the meshes go.
    pub sinks: SinkSettings,
    /// Track from the previous set when possible (`crate::tracking`).
    pub tracking: Option<TrackingSettings>,
}

/// A set the synchronizer closed without emitting.
#[derive(Debug, Clone, Serialize)]
pub struct SkippedEntry {
    /// Exposure time of its first frame, ns.
    pub reference_ns: u64,
    /// Trigger, if any.
    pub trigger: Option<u64>,
    /// Cameras present.
    pub cameras: Vec<usize>,
    /// Why.
    pub reason: String,
}

impl From<&SkippedSet> for SkippedEntry {
    fn from(s: &SkippedSet) -> Self {
        SkippedEntry {
            reference_ns: s.reference_ns,
            trigger: s.trigger,
            cameras: s.cameras.clone(),
            reason: format!("{:?}", s.reason),
        }
    }
}

/// Everything a replay did, machine-readable.
#[derive(Debug, Clone, Serialize)]
pub struct ReplaySummary {
    /// Recording path.
    pub recording: String,
    /// Frames read per camera (rig order).
    pub frames_per_camera: Vec<u64>,
    /// The synchronizer's accounting: per camera received = in sets +
    /// duplicate + late + unmatched; complete, incomplete and skipped sets.
    pub sync: SyncReport,
    /// Frame sets emitted by the synchronizer.
    pub sets_emitted: u64,
    /// Frame sets reconstructed.
    pub sets_reconstructed: u64,
    /// Emitted sets not reconstructed.
    pub failed: Vec<FailedSet>,
    /// Views left out of reconstructed sets (bad image, wrong size…), by reason.
    pub views_left_out: Vec<LeftOutViews>,
    /// Sets the synchronizer skipped.
    pub skipped: Vec<SkippedEntry>,
    /// Messages that could not be decoded, and damaged chunks skipped.
    pub unreadable_messages: Vec<String>,
    /// Set when the file had no usable summary: how much of it was read.
    pub truncated: Option<Truncation>,
    /// Reading stopped at `max_sets`.
    pub stopped_at_max_sets: bool,
    /// Wall time, s.
    pub seconds: f64,
    /// Reconstructed sets per second of wall time.
    pub fps: f64,
    /// Per-stage latencies.
    #[serde(flatten)]
    pub latency: StageLatencies,
    /// Sets per reconstruction mode, when tracking.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracking: Option<TrackingCounts>,
    /// Median over sets with ground truth of the per-set median v2v, mm.
    pub median_v2v_mm: Option<f64>,
    /// Sets that had ground truth.
    pub sets_with_ground_truth: u64,
}

enum Stage<T> {
    Item(T),
    Failed(FailedSet),
}

/// What the reader stage ends with.
struct ReadOutcome {
    report: SyncReport,
    skipped: Vec<SkippedSet>,
    read_errors: Vec<RecordingReadError>,
    emitted: u64,
    stopped: bool,
}

/// Replays `recording` through `bundle`; `progress` is called per finished set.
pub fn replay(
    recording: &Recording,
    bundle: &ModelBundle,
    settings: &ReplaySettings,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<ReplaySummary> {
    let rig = recording.rig();
    let preparation = Preparation::new(rig, bundle, Keep::for_sinks(&settings.sinks));
    let mut reconstructor = preparation.reconstructor(settings.tracking)?;
    let mut sinks = Sinks::open(&settings.sinks, &preparation.rig, bundle)?;
    let mut sync_config = SyncConfig::for_rig(rig);
    sync_config.emit_incomplete = !settings.complete_only;
    let queue = settings.queue.max(1);
    let (to_model, from_reader) = bounded::<Stage<Prepared>>(queue);
    let (to_sinks, from_model) = bounded::<Stage<Reconstructed>>(queue);
    let started = Instant::now();

    let (outcome, sink_result) = std::thread::scope(|scope| {
        let reader = scope
            .spawn(|| read_and_prepare(recording, &preparation, sync_config, settings, to_model));
        let sinking = scope.spawn(move || -> Result<_> {
            for stage in from_model {
                match stage {
                    Stage::Failed(failed) => sinks.fail(failed),
                    Stage::Item(done) => {
                        sinks.push(done, &[])?;
                        progress(sinks.totals.reconstructed);
                    }
                }
            }
            sinks.finish()
        });
        // Inference on this thread.
        for stage in from_reader {
            let out = match stage {
                Stage::Failed(failed) => Stage::Failed(failed),
                Stage::Item(prepared) => match reconstructor.reconstruct(prepared) {
                    Ok(done) => Stage::Item(done),
                    Err(failed) => Stage::Failed(failed),
                },
            };
            if to_sinks.send(out).is_err() {
                break; // the sinks failed; their error is reported below
            }
        }
        drop(to_sinks);
        (
            reader.join().expect("reader thread"),
            sinking.join().expect("sink thread"),
        )
    });
    let outcome = outcome?;
    let totals = sink_result?;
    let seconds = started.elapsed().as_secs_f64();
    Ok(ReplaySummary {
        recording: recording.path().to_string(),
        frames_per_camera: outcome.report.cameras.iter().map(|c| c.received).collect(),
        sync: outcome.report,
        sets_emitted: outcome.emitted,
        sets_reconstructed: totals.reconstructed,
        skipped: outcome.skipped.iter().map(SkippedEntry::from).collect(),
        unreadable_messages: outcome.read_errors.iter().map(|e| e.to_string()).collect(),
        stopped_at_max_sets: outcome.stopped,
        truncated: recording.truncation().cloned(),
        seconds,
        fps: totals.reconstructed as f64 / seconds.max(1e-9),
        latency: totals.latencies(),
        tracking: totals.tracking,
        median_v2v_mm: totals.median_v2v_mm(),
        sets_with_ground_truth: totals.v2v_medians.len() as u64,
        views_left_out: totals.left_out,
        failed: totals.failed,
    })
}

/// The reader stage: messages → synchronizer → prepared sets. An emitted set
/// waits until a frame of a later set (or its ground truth) has been read,
/// because a recording logs a trigger's ground truth after its images.
fn read_and_prepare(
    recording: &Recording,
    preparation: &Preparation,
    sync_config: SyncConfig,
    settings: &ReplaySettings,
    out: crossbeam_channel::Sender<Stage<Prepared>>,
) -> Result<ReadOutcome> {
    let rig = recording.rig();
    let mut reader = Reader {
        preparation,
        out,
        tolerance_ns: (rig.sync_tolerance_ms * 1e6) as u64,
        limit: settings.max_sets.unwrap_or(u64::MAX),
        pending: VecDeque::new(),
        truths: HashMap::new(),
        outcome: ReadOutcome {
            report: SyncReport::default(),
            skipped: Vec::new(),
            read_errors: Vec::new(),
            emitted: 0,
            stopped: false,
        },
    };
    let mut sync = Synchronizer::<ImageData>::new(sync_config);
    let tolerance_ns = reader.tolerance_ns;
    let mut going = true;
    for message in recording.messages(settings.range)? {
        match message {
            Ok(RecordedMessage::Frame(frame)) => {
                let exposure_ns = frame.stamp.exposure_ns;
                reader.take(sync.push(frame.stamp, frame.image));
                going = reader
                    .release(|set| set.reference_ns.saturating_add(tolerance_ns) < exposure_ns);
            }
            Ok(RecordedMessage::GroundTruth {
                trigger,
                exposure_ns,
                truth,
            }) => {
                reader.truths.insert(
                    trigger as u64,
                    (exposure_ns, decode_vertices(&truth.vertices_f32le)),
                );
                going = reader.release(|set| set.trigger == Some(trigger as u64));
            }
            Err(e) => reader.outcome.read_errors.push(e),
        }
        if !going {
            break;
        }
    }
    if going && !reader.outcome.stopped {
        reader.take(sync.finish());
    }
    reader.release(|_| true);
    reader.outcome.report = sync.report().clone();
    Ok(reader.outcome)
}

/// State of the reader stage.
struct Reader<'a> {
    preparation: &'a Preparation<'a>,
    out: crossbeam_channel::Sender<Stage<Prepared>>,
    tolerance_ns: u64,
    limit: u64,
    pending: VecDeque<FrameSet<ImageData>>,
    truths: HashMap<u64, (u64, Vec<Point3<f32>>)>,
    outcome: ReadOutcome,
}

impl Reader<'_> {
    /// Queues emitted sets (up to the limit) and records skipped ones.
    fn take(&mut self, events: Vec<SyncEvent<ImageData>>) {
        for event in events {
            match event {
                SyncEvent::Skipped(s) => self.outcome.skipped.push(s),
                SyncEvent::Set(_) if self.outcome.emitted >= self.limit => {
                    self.outcome.stopped = true;
                }
                SyncEvent::Set(set) => {
                    self.outcome.emitted += 1;
                    self.pending.push_back(set);
                }
            }
        }
    }

    /// Prepares and sends the pending sets (in order) up to the last one
    /// `ready` accepts; false once the limit is reached or the model stage
    /// has gone.
    fn release(&mut self, ready: impl Fn(&FrameSet<ImageData>) -> bool) -> bool {
        let done = |reader: &Self| !(reader.outcome.stopped && reader.pending.is_empty());
        let Some(last) = self.pending.iter().rposition(ready) else {
            return done(self);
        };
        for set in self.pending.drain(..=last).collect::<Vec<_>>() {
            let truth = take_truth(&mut self.truths, &set, self.tolerance_ns);
            let stage = match self.preparation.prepare(set, Instant::now(), truth) {
                Ok(prepared) => Stage::Item(prepared),
                Err(failed) => Stage::Failed(failed),
            };
            if self.out.send(stage).is_err() {
                return false;
            }
        }
        done(self)
    }
}

fn decode_vertices(bytes: &[u8]) -> Vec<Point3<f32>> {
    bytes
        .chunks_exact(12)
        .map(|b| {
            let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
            Point3::new(f(0), f(4), f(8))
        })
        .collect()
}

/// The ground truth of a set: by trigger, else the nearest exposure within
/// the rig's tolerance.
fn take_truth(
    truths: &mut HashMap<u64, (u64, Vec<Point3<f32>>)>,
    set: &FrameSet<ImageData>,
    tolerance_ns: u64,
) -> Option<Vec<Point3<f32>>> {
    if let Some(trigger) = set.trigger
        && let Some((_, v)) = truths.remove(&trigger)
    {
        return Some(v);
    }
    let key = truths
        .iter()
        .map(|(k, (t, _))| (*k, t.abs_diff(set.reference_ns)))
        .filter(|&(_, d)| d <= tolerance_ns)
        .min_by_key(|&(_, d)| d)
        .map(|(k, _)| k)?;
    truths.remove(&key).map(|(_, v)| v)
}
