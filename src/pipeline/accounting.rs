//! What a run's frame sets became: per-stage latencies, the sets that
//! failed and why, the views left out, and the totals the summaries report.

use serde::Serialize;

use crate::sync::SkippedSet;
use crate::tracking::TrackingCounts;

/// Latency percentiles of one stage, ms.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Latency {
    /// Median.
    pub p50_ms: f64,
    /// 95th percentile.
    pub p95_ms: f64,
}

impl Latency {
    /// Percentiles of `ms`; none for no samples.
    pub fn of(mut ms: Vec<f64>) -> Option<Latency> {
        if ms.is_empty() {
            return None;
        }
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
        Some(Latency {
            p50_ms: at(0.5),
            p95_ms: at(0.95),
        })
    }
}

/// Per-stage latencies over the reconstructed sets.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct StageLatencies {
    /// Decode and network-input preparation per set.
    pub prepare: Option<Latency>,
    /// The model per set.
    pub reconstruct: Option<Latency>,
    /// The model per tracked set, when tracking.
    pub reconstruct_tracked: Option<Latency>,
    /// The model per set reconstructed in full, when tracking.
    pub reconstruct_full: Option<Latency>,
    /// rerun and exports per set.
    pub sinks: Option<Latency>,
    /// From the set's emission by the synchronizer to its sinks being done.
    pub end_to_end: Option<Latency>,
}

/// A frame set that was emitted but not reconstructed.
#[derive(Debug, Clone, Serialize)]
pub struct FailedSet {
    /// Frame-set index.
    pub index: u64,
    /// Exposure time of its first frame, ns.
    pub reference_ns: u64,
    /// Why.
    #[serde(serialize_with = "as_text")]
    pub reason: SetFailure,
}

/// Why an emitted frame set was not reconstructed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SetFailure {
    /// Fewer usable views than the rig needs; `problems` name the cameras
    /// left out and why.
    #[error("{usable} usable views, the rig needs {needed}{}", problems_note(.problems))]
    TooFewViews {
        /// Views that could be used.
        usable: usize,
        /// The rig's minimum.
        needed: usize,
        /// Why each other view could not be used.
        problems: Vec<String>,
    },
    /// The views could not be made into network inputs.
    #[error("network input: {0}")]
    NetworkInput(String),
    /// The model failed on the set.
    #[error("reconstruction: {0}")]
    Reconstruction(String),
    /// SIGINT or SIGTERM came before its reconstruction began; the run
    /// stopped after the set being reconstructed.
    #[error("interrupted (SIGINT/SIGTERM) before its reconstruction began")]
    Interrupted,
    /// A sink failed on the set (or before it); the run stopped.
    #[error("not written: {0}")]
    Sink(String),
    /// The model's output holds NaN or an infinity (a level's vertex).
    #[error("reconstruction: level {level} has non-finite vertices")]
    NonFinite {
        /// Hierarchy level (0 finest).
        level: usize,
    },
}

fn problems_note(problems: &[String]) -> String {
    if problems.is_empty() {
        String::new()
    } else {
        format!(" ({})", problems.join("; "))
    }
}

/// Reports keep the reason as its message.
fn as_text<S: serde::Serializer>(reason: &SetFailure, serializer: S) -> Result<S::Ok, S::Error> {
    serializer.collect_str(reason)
}

const MAX_LEFT_OUT_REASONS: usize = 64;
const OTHER_REASONS: &str = "other reasons";

/// Views of reconstructed sets that were left out for one reason.
#[derive(Debug, Clone, Serialize)]
pub struct LeftOutViews {
    /// Why (names the camera).
    pub reason: String,
    /// Sets it happened in.
    pub sets: u64,
    /// The first of them.
    pub first_set: u64,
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

/// What the sinks saw.
#[derive(Debug, Default)]
pub struct SinkTotals {
    /// Sets that reached every sink.
    pub reconstructed: u64,
    /// Sets that failed, with reasons.
    pub failed: Vec<FailedSet>,
    /// Prepare time per reconstructed set, ms.
    pub prepare_ms: Vec<f64>,
    /// Model time per reconstructed set, ms.
    pub reconstruct_ms: Vec<f64>,
    /// Sink time per reconstructed set, ms.
    pub sink_ms: Vec<f64>,
    /// From emission to the sinks being done, per set, ms.
    pub end_to_end_ms: Vec<f64>,
    /// Per set with ground truth, its median v2v, mm.
    pub v2v_medians: Vec<f64>,
    /// Reconstructed sets by the number of views they used.
    pub views_used: std::collections::BTreeMap<usize, u64>,
    /// Views left out of reconstructed sets, by reason.
    pub left_out: Vec<LeftOutViews>,
    /// Sets per mode, when tracking.
    pub tracking: Option<TrackingCounts>,
    /// Model time of tracked sets, when tracking.
    pub tracked_ms: Vec<f64>,
    /// Model time of sets reconstructed in full, when tracking.
    pub full_ms: Vec<f64>,
}

impl SinkTotals {
    /// Counts the views left out of reconstructed set `set` by reason.
    /// Distinct reasons are kept up to a bound (a live run may go on for
    /// days); the rest are counted together.
    pub fn count_left_out(&mut self, reasons: &[String], set: u64) {
        for reason in reasons {
            let reason = if self.left_out.len() < MAX_LEFT_OUT_REASONS
                || self.left_out.iter().any(|l| &l.reason == reason)
            {
                reason.as_str()
            } else {
                OTHER_REASONS
            };
            match self.left_out.iter_mut().find(|l| l.reason == reason) {
                Some(known) => known.sets += 1,
                None => self.left_out.push(LeftOutViews {
                    reason: reason.to_string(),
                    sets: 1,
                    first_set: set,
                }),
            }
        }
    }

    /// Percentiles of every stage.
    pub fn latencies(&self) -> StageLatencies {
        StageLatencies {
            prepare: Latency::of(self.prepare_ms.clone()),
            reconstruct: Latency::of(self.reconstruct_ms.clone()),
            reconstruct_tracked: Latency::of(self.tracked_ms.clone()),
            reconstruct_full: Latency::of(self.full_ms.clone()),
            sinks: Latency::of(self.sink_ms.clone()),
            end_to_end: Latency::of(self.end_to_end_ms.clone()),
        }
    }

    /// Median over sets with ground truth of their median v2v, mm.
    pub fn median_v2v_mm(&self) -> Option<f64> {
        Latency::of(self.v2v_medians.clone()).map(|l| l.p50_ms)
    }
}
