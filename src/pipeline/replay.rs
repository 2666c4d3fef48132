//! `tofu replay`: a recording through the synchronizer, the model and the
//! sinks ([`drive`], every set handed on in order: decode of set t+1
//! overlaps inference of t; a slow sink back-pressures inference). Every
//! frame set is accounted for: reconstructed, skipped by the synchronizer,
//! or failed, each with its reason.

use std::time::Duration;

use anyhow::Result;
use nalgebra::Point3;
use serde::Serialize;

use super::accounting::{FailedSet, LeftOutViews, SkippedEntry, StageLatencies};
use super::driver::{DriveSettings, FrameSource, Handover, SourceEvent, drive};
use super::interrupt;
use super::reconstruct::Probe;
use super::sinks::SinkSettings;
use crate::model::bundle::ModelBundle;
use crate::model::config::TrackingSettings;
use crate::model::device::ComputeDevice;
use crate::recording::{RecordedMessage, Recording, TimeRange, Truncation};
use crate::sync::{SyncConfig, SyncReport};
use crate::tracking::TrackingCounts;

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
    /// Where the model runs.
    pub device: ComputeDevice,
    /// What an evaluation changes about each set's reconstruction.
    pub probe: Probe,
    /// Frame sets reconstructed at once ([`DriveSettings::parallel_sets`];
    /// 0: one per core frame by frame on the CPU).
    pub parallel_sets: usize,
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
    /// What was read despite a problem (a damaged attachment, a rig camera
    /// without images).
    pub recording_notes: Vec<String>,
    /// Set when the file had no usable summary: how much of it was read.
    pub truncated: Option<Truncation>,
    /// Reading stopped at `max_sets`.
    pub stopped_at_max_sets: bool,
    /// Reading stopped at SIGINT or SIGTERM (the sets in flight finished).
    pub interrupted: bool,
    /// The sink that failed, naming its path; the replay stopped there.
    pub sink_failure: Option<String>,
    /// Wall time, s.
    pub seconds: f64,
    /// Reconstructed sets per second of wall time.
    pub fps: f64,
    /// Where the model ran.
    pub device: ComputeDevice,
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
    /// The most memory the process had resident, MiB (Linux).
    pub peak_resident_mib: Option<f64>,
}

/// A recording as a frame source: its frames and ground truth within a
/// time range, in log-time order.
pub struct RecordingSource<'a> {
    recording: &'a Recording,
    range: TimeRange,
}

impl<'a> RecordingSource<'a> {
    /// The messages of `recording` within `range`.
    pub fn new(recording: &'a Recording, range: TimeRange) -> RecordingSource<'a> {
        RecordingSource { recording, range }
    }
}

impl FrameSource for RecordingSource<'_> {
    /// Whether SIGINT or SIGTERM stopped the reading.
    type End = bool;

    fn has_ground_truth(&self) -> bool {
        true
    }

    fn run(&mut self, each: &mut dyn FnMut(SourceEvent) -> bool) -> Result<bool> {
        for message in self.recording.messages(self.range)? {
            if interrupt::requested() {
                return Ok(true);
            }
            let event = match message {
                Ok(RecordedMessage::Frame(frame)) => SourceEvent::Frame(frame),
                Ok(RecordedMessage::GroundTruth {
                    trigger,
                    exposure_ns,
                    truth,
                }) => SourceEvent::GroundTruth {
                    trigger: u64::from(trigger),
                    exposure_ns,
                    vertices: decode_vertices(&truth.vertices_f32le),
                },
                Err(e) => SourceEvent::Unreadable(e.to_string()),
            };
            if !each(event) {
                break;
            }
        }
        Ok(false)
    }
}

/// Replays `recording` through `bundle`; `progress` is called per finished set.
pub fn replay(
    recording: &Recording,
    bundle: &ModelBundle,
    settings: &ReplaySettings,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<ReplaySummary> {
    let mut sync = SyncConfig::for_rig(recording.rig());
    sync.emit_incomplete = !settings.complete_only;
    let drive_settings = DriveSettings {
        sync,
        handover: Handover::InOrder,
        capture_first: false,
        queue: settings.queue,
        max_sets: settings.max_sets,
        sinks: settings.sinks.clone(),
        tracking: settings.tracking,
        record: None,
        sample_every: Duration::from_secs(10),
        observer: None,
        device: settings.device,
        probe: settings.probe,
        parallel_sets: settings.parallel_sets,
    };
    let mut source = RecordingSource::new(recording, settings.range);
    let driven = drive(
        &mut source,
        recording.rig(),
        bundle,
        &drive_settings,
        progress,
    )?;
    let totals = driven.totals;
    Ok(ReplaySummary {
        recording: recording.path().to_string(),
        frames_per_camera: driven.sync.cameras.iter().map(|c| c.received).collect(),
        sync: driven.sync,
        sets_emitted: driven.emitted,
        sets_reconstructed: totals.reconstructed,
        skipped: driven.skipped.iter().map(SkippedEntry::from).collect(),
        unreadable_messages: driven.unreadable,
        stopped_at_max_sets: driven.stopped_at_max_sets,
        interrupted: driven.end,
        sink_failure: driven.sink_failure,
        truncated: recording.truncation().cloned(),
        recording_notes: recording.notes().to_vec(),
        seconds: driven.seconds,
        fps: totals.reconstructed as f64 / driven.seconds.max(1e-9),
        device: settings.device,
        latency: totals.latencies(),
        tracking: totals.tracking,
        median_v2v_mm: totals.median_v2v_mm(),
        sets_with_ground_truth: totals.v2v_medians.len() as u64,
        peak_resident_mib: super::driver::peak_resident_mib(),
        views_left_out: totals.left_out,
        failed: totals.failed,
    })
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
