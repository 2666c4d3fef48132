//! `tofu inspect`: what a recording holds and how its frames synchronize,
//! without decoding images: per camera frames, duplicates, late and unmatched
//! frames, and missing views, plus every skipped set with its reason.

use crate::recording::{
    RecordedMessage, Recording, RecordingOpenError, RecordingReadError, TimeRange,
};
use crate::sync::{SkippedSet, SyncConfig, SyncEvent, SyncReport, Synchronizer};

/// The synchronization of a recording.
#[derive(Debug, Clone)]
pub struct RecordingSync {
    /// Frame accounting.
    pub report: SyncReport,
    /// Sets not emitted, in time order.
    pub skipped: Vec<SkippedSet>,
    /// Ground-truth messages seen.
    pub ground_truth: u64,
    /// Messages that could not be decoded (reading went on past them).
    pub read_errors: Vec<RecordingReadError>,
}

/// Runs the recording's frames within `range` through the synchronizer.
pub fn synchronize_recording(
    recording: &Recording,
    config: SyncConfig,
    range: TimeRange,
) -> Result<RecordingSync, RecordingOpenError> {
    let mut sync = Synchronizer::new(config);
    let mut skipped = Vec::new();
    let mut ground_truth = 0;
    let mut read_errors = Vec::new();
    let take = |events: Vec<SyncEvent<()>>, skipped: &mut Vec<SkippedSet>| {
        skipped.extend(events.into_iter().filter_map(|e| match e {
            SyncEvent::Skipped(s) => Some(s),
            SyncEvent::Set(_) => None,
        }));
    };
    for message in recording.messages(range)? {
        match message {
            Ok(RecordedMessage::Frame(frame)) => take(sync.push(frame.stamp, ()), &mut skipped),
            Ok(RecordedMessage::GroundTruth { .. }) => ground_truth += 1,
            Err(e) => read_errors.push(e),
        }
    }
    take(sync.finish(), &mut skipped);
    Ok(RecordingSync {
        report: sync.report().clone(),
        skipped,
        ground_truth,
        read_errors,
    })
}
