//! The frame-set synchronizer: a sans-io state machine. Frames (stamp plus any
//! payload) go in; synchronized frame sets and skipped sets come out, in
//! time order; every frame is accounted for in the [`SyncReport`].
//!
//! Matching: by trigger counter when a frame has one, else by exposure time
//! within the rig's tolerance (a frame joins the open set whose reference time
//! is nearest and within tolerance; a rig's tolerance is below half a frame
//! period, so two triggers never merge). A frame is used at most once: a second
//! frame of the same camera for the same set is a duplicate, a frame for a set
//! already closed is late.
//!
//! Real clocks and counters, per camera:
//! - A stamp farther than `outlier_window_ns` from the other cameras' time
//!   (their median) is an outlier: a triggered frame still joins its set by
//!   its counter, an untriggered one cannot be placed and is dropped; both
//!   are counted, and an outlier moves nothing on.
//! - A trigger counter that disagrees with the camera's own exposure times
//!   by more than stamp jitter explains (a reset, a stuck counter) is
//!   re-anchored on them: its next trigger is the previous one plus the
//!   frame periods elapsed; each re-anchoring is counted.
//! - Each camera's clock offset against the others (the median of its
//!   stamps minus each set's median stamp) and its drift are estimated from
//!   the sets it is in, reported, and taken out of its stamps before they
//!   are matched by time or compared.
//!
//! Closing: a set closes when it is complete and all earlier sets are closed;
//! when every camera missing from it has moved past it by its own progress
//! (a later trigger, or an exposure more than `tolerance + reorder window`
//! after it) or has been silent for `stale_window_ns` of the others' time; when
//! more than `max_open_sets` are open (bounded memory for live use); or at
//! [`Synchronizer::finish`]. One camera far ahead or behind therefore closes
//! nothing early. A closed set with all views, or (by policy) with at least
//! `min_views`, is emitted; otherwise it is skipped and its frames are counted
//! as unmatched.

use std::collections::VecDeque;

use crate::frame::FrameStamp;
use crate::rig::Rig;

/// How the synchronizer groups and closes sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyncConfig {
    /// Cameras in the rig (indices 0..cameras).
    pub cameras: usize,
    /// Largest spread of exposure times within one set, ns.
    pub tolerance_ns: u64,
    /// Fewest views of an emitted incomplete set.
    pub min_views: usize,
    /// Emit sets with at least `min_views` but not all views (else skip them).
    pub emit_incomplete: bool,
    /// How long past its reference time a set waits for stragglers, ns.
    pub reorder_window_ns: u64,
    /// Most sets open at once; beyond it the oldest closes early.
    pub max_open_sets: usize,
    /// The rig's frame period, ns (counts triggers between a camera's frames).
    pub frame_period_ns: u64,
    /// A stamp this far from the other cameras' time is an outlier, ns.
    pub outlier_window_ns: u64,
    /// A camera silent for this long of the others' time is not waited for, ns.
    pub stale_window_ns: u64,
}

impl SyncConfig {
    /// The rig's cameras, tolerance and minimum views; incomplete sets emitted;
    /// stragglers awaited for two frame periods; up to a second of sets open
    /// (at least 8), so a camera up to about a second behind the others still
    /// lands in its sets; outliers beyond 2 s; a camera silent for half a
    /// second not waited for.
    pub fn for_rig(rig: &Rig) -> SyncConfig {
        let period_ns = 1e9 / rig.fps;
        SyncConfig {
            cameras: rig.cameras.len(),
            tolerance_ns: (rig.sync_tolerance_ms * 1e6).round() as u64,
            min_views: rig.min_views,
            emit_incomplete: true,
            reorder_window_ns: (2.0 * period_ns).round() as u64,
            max_open_sets: (rig.fps.ceil() as usize).clamp(8, 240),
            frame_period_ns: period_ns.round() as u64,
            outlier_window_ns: 2_000_000_000,
            stale_window_ns: 500_000_000,
        }
    }
}

/// A synchronized set: at most one frame per camera.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSet<T> {
    /// Position among emitted sets, from 0.
    pub index: u64,
    /// Exposure time of the set's first frame, ns.
    pub reference_ns: u64,
    /// Trigger counter, when the frames carried one.
    pub trigger: Option<u64>,
    /// Per camera (rig order), its frame if it has one.
    pub views: Vec<Option<(FrameStamp, T)>>,
}

impl<T> FrameSet<T> {
    /// Number of cameras present.
    pub fn view_count(&self) -> usize {
        self.views.iter().filter(|v| v.is_some()).count()
    }
}

/// Why a set was not emitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SkipReason {
    /// Fewer views than the minimum.
    TooFewViews {
        /// Views present.
        views: usize,
        /// The minimum.
        min_views: usize,
    },
    /// Not all views, and incomplete sets are not emitted.
    Incomplete {
        /// Views present.
        views: usize,
    },
}

/// A set that was closed without being emitted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedSet {
    /// Exposure time of its first frame, ns.
    pub reference_ns: u64,
    /// Trigger counter, if any.
    pub trigger: Option<u64>,
    /// Cameras that had a frame in it.
    pub cameras: Vec<usize>,
    /// Why it was skipped.
    pub reason: SkipReason,
}

/// What the synchronizer produces.
#[derive(Debug, Clone, PartialEq)]
pub enum SyncEvent<T> {
    /// A set to reconstruct.
    Set(FrameSet<T>),
    /// A set not emitted, with the reason.
    Skipped(SkippedSet),
}

/// Per-camera frame accounting. After [`Synchronizer::finish`],
/// `received = in_sets + duplicate + late + unmatched + outliers`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct CameraCounts {
    /// Frames pushed.
    pub received: u64,
    /// Frames in emitted sets.
    pub in_sets: u64,
    /// Second frames of this camera for one set, open or just closed (dropped).
    pub duplicate: u64,
    /// Frames for sets already closed (dropped).
    pub late: u64,
    /// Frames in skipped sets.
    pub unmatched: u64,
    /// Untriggered frames whose stamp was an outlier (dropped: they cannot
    /// be placed).
    pub outliers: u64,
    /// Emitted sets that lack this camera.
    pub missing: u64,
}

/// One camera's clock and counter against the rest of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct CameraClock {
    /// Its stamps minus the sets' median stamps (median of the recent
    /// sets), ms; none before it shared sets with two other cameras.
    pub offset_ms: Option<f64>,
    /// How fast that offset changes, parts per million; none before its
    /// sets span a second.
    pub drift_ppm: Option<f64>,
    /// Frames whose stamp was far from the other cameras' time.
    pub outlier_stamps: u64,
    /// Times its trigger counter disagreed with its exposure times and was
    /// re-anchored on them (a reset, a stuck or skipping counter).
    pub trigger_resets: u64,
}

impl CameraClock {
    /// Whether anything about this clock needs a person's attention: an
    /// outlier, a counter re-anchored, or an offset beyond `tolerance_ms`.
    pub fn is_off(&self, tolerance_ms: f64) -> bool {
        self.outlier_stamps > 0
            || self.trigger_resets > 0
            || self.offset_ms.is_some_and(|o| o.abs() > tolerance_ms)
    }
}

/// Everything the synchronizer saw.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct SyncReport {
    /// Per camera, rig order.
    pub cameras: Vec<CameraCounts>,
    /// Per camera, its clock and counter (rig order).
    pub clocks: Vec<CameraClock>,
    /// Emitted sets with every camera.
    pub complete_sets: u64,
    /// Emitted sets missing some cameras.
    pub incomplete_sets: u64,
    /// Sets closed without being emitted.
    pub skipped_sets: u64,
    /// Frames naming a camera the rig does not have (dropped).
    pub unknown_camera: u64,
}

struct OpenSet<T> {
    /// Reference time: the first non-outlier frame's corrected exposure.
    reference_ns: Option<u64>,
    /// Exposure of its first frame, when every frame was an outlier.
    first_ns: u64,
    trigger: Option<u64>,
    views: Vec<Option<(FrameStamp, T)>>,
}

impl<T> OpenSet<T> {
    fn is_complete(&self) -> bool {
        self.views.iter().all(Option::is_some)
    }

    fn reference(&self) -> u64 {
        self.reference_ns.unwrap_or(self.first_ns)
    }
}

/// Samples of a camera's clock kept for its estimate.
const CLOCK_SAMPLES: usize = 64;

/// How far a counter may disagree with its camera's exposure times before it
/// is re-anchored (at least two frame periods): more than stamp jitter,
/// less than a reset or a garbage counter.
const COUNTER_JITTER_NS: u64 = 250_000_000;

/// What the synchronizer knows of one camera.
#[derive(Debug, Clone, Default)]
struct CameraState {
    /// Newest non-outlier exposure, its own clock, ns.
    newest_ns: Option<u64>,
    /// The others' time when it last delivered a frame, ns.
    seen_at_ns: Option<u64>,
    /// Its last non-outlier triggered frame: rig trigger and exposure.
    last_trigger: Option<(u64, u64)>,
    /// Newest rig trigger it delivered (outliers included).
    newest_trigger: Option<u64>,
    /// Rig trigger = its counter + this.
    trigger_offset: i64,
    /// Its counter's period as its exposure times show it, ns (a rig may
    /// run at another rate than its description says).
    counter_period_ns: Option<f64>,
    /// (set's median stamp, its stamp − that), ns, the newest last.
    clock_samples: VecDeque<(f64, f64)>,
    /// Median of the samples' offsets, ns.
    offset_ns: i64,
}

impl CameraState {
    /// Its newest exposure with its clock offset taken out.
    fn corrected_newest(&self) -> Option<u64> {
        self.newest_ns.map(|n| corrected(n, self.offset_ns))
    }
}

/// `exposure_ns` with a clock offset taken out.
fn corrected(exposure_ns: u64, offset_ns: i64) -> u64 {
    exposure_ns.saturating_add_signed(-offset_ns)
}

fn median(values: &mut [u64]) -> Option<u64> {
    values.sort_unstable();
    values.get(values.len() / 2).copied()
}

/// The state machine; see the module docs.
pub struct Synchronizer<T> {
    config: SyncConfig,
    open: VecDeque<OpenSet<T>>,
    cameras: Vec<CameraState>,
    /// The others' time when the first frame came.
    started_at_ns: Option<u64>,
    last_closed_ns: Option<u64>,
    last_closed_trigger: Option<u64>,
    /// The latest closed sets (reference, trigger, cameras present), to tell
    /// a duplicate of a used frame from a late one.
    recently_closed: VecDeque<(u64, Option<u64>, Vec<bool>)>,
    next_index: u64,
    report: SyncReport,
}

impl<T> Synchronizer<T> {
    /// A synchronizer with nothing open.
    pub fn new(config: SyncConfig) -> Synchronizer<T> {
        Synchronizer {
            config,
            open: VecDeque::new(),
            cameras: vec![CameraState::default(); config.cameras],
            started_at_ns: None,
            last_closed_ns: None,
            last_closed_trigger: None,
            recently_closed: VecDeque::new(),
            next_index: 0,
            report: SyncReport {
                cameras: vec![CameraCounts::default(); config.cameras],
                clocks: vec![CameraClock::default(); config.cameras],
                ..SyncReport::default()
            },
        }
    }

    /// The accounting so far.
    pub fn report(&self) -> &SyncReport {
        &self.report
    }

    /// Sets currently open.
    pub fn open_sets(&self) -> usize {
        self.open.len()
    }

    /// Takes a frame; returns the sets it closed, oldest first.
    pub fn push(&mut self, stamp: FrameStamp, payload: T) -> Vec<SyncEvent<T>> {
        let camera = stamp.camera;
        if camera >= self.config.cameras {
            self.report.unknown_camera += 1;
            return Vec::new();
        }
        self.report.cameras[camera].received += 1;
        let offset_ns = self.cameras[camera].offset_ns;
        let corrected_ns = corrected(stamp.exposure_ns, offset_ns);
        let outlier = self
            .time_of_others(camera)
            .is_some_and(|others| others.abs_diff(corrected_ns) > self.config.outlier_window_ns);
        if outlier {
            self.report.clocks[camera].outlier_stamps += 1;
            if stamp.trigger.is_none() {
                // Nothing places it: no counter, and its time is wrong.
                self.report.cameras[camera].outliers += 1;
                return self.close_ready(false);
            }
        }
        let trigger = stamp
            .trigger
            .map(|t| self.rig_trigger(camera, t, stamp, outlier));
        let state = &mut self.cameras[camera];
        if let Some(trigger) = trigger {
            state.newest_trigger = Some(state.newest_trigger.map_or(trigger, |n| n.max(trigger)));
        }
        if !outlier {
            state.newest_ns = Some(
                state
                    .newest_ns
                    .map_or(stamp.exposure_ns, |n| n.max(stamp.exposure_ns)),
            );
        }
        let now = self.time_of_all();
        self.started_at_ns = self.started_at_ns.or(now);
        self.cameras[camera].seen_at_ns = now;
        let matched = FrameStamp {
            camera,
            trigger,
            exposure_ns: stamp.exposure_ns,
        };
        if self.is_late(&matched, corrected_ns) {
            if self.closed_set_had(&matched, corrected_ns) {
                self.report.cameras[camera].duplicate += 1;
            } else {
                self.report.cameras[camera].late += 1;
            }
        } else {
            self.insert(matched, corrected_ns, outlier, payload);
        }
        self.close_ready(false)
    }

    /// Closes every open set (end of stream).
    pub fn finish(&mut self) -> Vec<SyncEvent<T>> {
        self.close_ready(true)
    }

    /// The median corrected time of the cameras other than `camera`, when
    /// at least two of them have delivered.
    fn time_of_others(&self, camera: usize) -> Option<u64> {
        let mut times: Vec<u64> = self
            .cameras
            .iter()
            .enumerate()
            .filter(|&(c, _)| c != camera)
            .filter_map(|(_, s)| s.corrected_newest())
            .collect();
        if times.len() < 2 {
            return None;
        }
        median(&mut times)
    }

    /// The median corrected time of every camera that has delivered.
    fn time_of_all(&self) -> Option<u64> {
        let mut times: Vec<u64> = self
            .cameras
            .iter()
            .filter_map(CameraState::corrected_newest)
            .collect();
        median(&mut times)
    }

    /// The rig trigger of `camera`'s counter value `counter`: re-anchored on
    /// the camera's own exposure times when the counter disagrees with them
    /// (an outlier stamp is not trusted for that).
    fn rig_trigger(
        &mut self,
        camera: usize,
        counter: u64,
        stamp: FrameStamp,
        outlier: bool,
    ) -> u64 {
        let state = &mut self.cameras[camera];
        let period = state
            .counter_period_ns
            .map_or(self.config.frame_period_ns as i128, |p| p.round() as i128)
            .max(1);
        let mapped = (counter as i128 + state.trigger_offset as i128).max(0) as u64;
        if outlier {
            return mapped;
        }
        if let Some((last_trigger, last_ns)) = state.last_trigger {
            let elapsed = stamp.exposure_ns as i128 - last_ns as i128;
            let counted = mapped as i128 - last_trigger as i128;
            // Software exposure stamps jitter by tens of milliseconds on a
            // loaded host (95 ms measured under a parallel build), so a
            // counter is only distrusted when it disagrees with the time by
            // more than that can explain, or stands still while time moves.
            let tolerance = (COUNTER_JITTER_NS as i128).max(2 * period);
            let disagrees = (elapsed - counted * period).abs() > tolerance;
            let stuck = counted == 0 && elapsed >= period / 2;
            let steps = (elapsed + period / 2).div_euclid(period);
            let predicted = (last_trigger as i128 + steps).max(0) as u64;
            if !disagrees && counted > 0 && elapsed > 0 {
                // Follow the rate the counter actually runs at.
                let observed = elapsed as f64 / counted as f64;
                let estimate = state.counter_period_ns.get_or_insert(observed);
                *estimate += 0.1 * (observed - *estimate);
            }
            if (disagrees || stuck) && predicted != mapped {
                state.trigger_offset = predicted as i64 - counter as i64;
                self.report.clocks[camera].trigger_resets += 1;
                state.last_trigger = Some((predicted, stamp.exposure_ns));
                return predicted;
            }
        }
        state.last_trigger = Some((mapped, stamp.exposure_ns));
        mapped
    }

    fn is_late(&self, stamp: &FrameStamp, corrected_ns: u64) -> bool {
        match (stamp.trigger, self.last_closed_trigger) {
            (Some(trigger), Some(last)) => trigger <= last,
            (Some(_), None) => false,
            (None, _) => self
                .last_closed_ns
                .is_some_and(|last| corrected_ns <= last.saturating_add(self.config.tolerance_ns)),
        }
    }

    /// Whether the closed set this frame belongs to already had its camera.
    fn closed_set_had(&self, stamp: &FrameStamp, corrected_ns: u64) -> bool {
        self.recently_closed
            .iter()
            .any(|(reference_ns, trigger, present)| {
                let same_set = match (stamp.trigger, trigger) {
                    (Some(a), Some(b)) => a == *b,
                    _ => reference_ns.abs_diff(corrected_ns) <= self.config.tolerance_ns,
                };
                same_set && present[stamp.camera]
            })
    }

    fn insert(&mut self, stamp: FrameStamp, corrected_ns: u64, outlier: bool, payload: T) {
        let tolerance = self.config.tolerance_ns;
        let target = match stamp.trigger {
            Some(trigger) => self.open.iter().position(|s| s.trigger == Some(trigger)),
            None => self
                .open
                .iter()
                .enumerate()
                .filter(|(_, s)| {
                    s.trigger.is_none() && s.reference().abs_diff(corrected_ns) <= tolerance
                })
                .min_by_key(|(_, s)| s.reference().abs_diff(corrected_ns))
                .map(|(i, _)| i),
        };
        match target {
            Some(i) if self.open[i].views[stamp.camera].is_some() => {
                self.report.cameras[stamp.camera].duplicate += 1;
            }
            Some(i) => {
                let set = &mut self.open[i];
                if !outlier && set.reference_ns.is_none() {
                    set.reference_ns = Some(corrected_ns);
                }
                set.views[stamp.camera] = Some((stamp, payload));
            }
            None => {
                let mut views: Vec<Option<(FrameStamp, T)>> =
                    (0..self.config.cameras).map(|_| None).collect();
                views[stamp.camera] = Some((stamp, payload));
                let set = OpenSet {
                    reference_ns: (!outlier).then_some(corrected_ns),
                    first_ns: stamp.exposure_ns,
                    trigger: stamp.trigger,
                    views,
                };
                // Keep open sets in time order (trigger order when triggered).
                let at = self
                    .open
                    .partition_point(|s| match (s.trigger, set.trigger) {
                        (Some(a), Some(b)) => a < b,
                        _ => s.reference() <= set.reference(),
                    });
                self.open.insert(at, set);
            }
        }
    }

    /// Whether every camera missing from `set` has moved past it by its own
    /// progress, or has gone silent.
    fn passed_by_all(&self, set: &OpenSet<T>, now: Option<u64>) -> bool {
        let wait_ns = self.config.tolerance_ns + self.config.reorder_window_ns;
        let stale = |seen: Option<u64>| match (now, seen.or(self.started_at_ns)) {
            (Some(now), Some(seen)) => now > seen.saturating_add(self.config.stale_window_ns),
            _ => false,
        };
        set.views
            .iter()
            .zip(&self.cameras)
            .filter(|(view, _)| view.is_none())
            .all(|(_, camera)| {
                // A counter says where a camera is, whatever its clock.
                let passed = match (set.trigger, camera.newest_trigger) {
                    (Some(k), Some(newest)) => newest > k,
                    _ => camera
                        .corrected_newest()
                        .is_some_and(|n| n > set.reference().saturating_add(wait_ns)),
                };
                passed || stale(camera.seen_at_ns)
            })
    }

    fn close_ready(&mut self, all: bool) -> Vec<SyncEvent<T>> {
        let mut events = Vec::new();
        let now = self.time_of_all();
        while let Some(front) = self.open.front() {
            let overfull = self.open.len() > self.config.max_open_sets.max(1);
            if !(all || front.is_complete() || overfull || self.passed_by_all(front, now)) {
                break;
            }
            let set = self.open.pop_front().expect("front exists");
            events.push(self.close(set));
        }
        events
    }

    /// Each member's stamp against the set's median stamp, for the clock
    /// estimates (sets of at least three cameras).
    fn sample_clocks(&mut self, set: &OpenSet<T>) {
        let mut stamps: Vec<u64> = set
            .views
            .iter()
            .flatten()
            .map(|(s, _)| s.exposure_ns)
            .collect();
        if stamps.len() < 3 {
            return;
        }
        let Some(centre) = median(&mut stamps) else {
            return;
        };
        for (camera, view) in set.views.iter().enumerate() {
            let Some((stamp, _)) = view else { continue };
            let state = &mut self.cameras[camera];
            if state.clock_samples.len() >= CLOCK_SAMPLES {
                state.clock_samples.pop_front();
            }
            state
                .clock_samples
                .push_back((centre as f64, stamp.exposure_ns as f64 - centre as f64));
            let mut offsets: Vec<f64> = state.clock_samples.iter().map(|s| s.1).collect();
            offsets.sort_by(f64::total_cmp);
            let offset = offsets[offsets.len() / 2];
            state.offset_ns = offset as i64;
            let clock = &mut self.report.clocks[camera];
            clock.offset_ms = Some(offset / 1e6);
            clock.drift_ppm = drift_ppm(&state.clock_samples);
        }
    }

    fn close(&mut self, set: OpenSet<T>) -> SyncEvent<T> {
        self.sample_clocks(&set);
        let reference_ns = set.reference();
        self.last_closed_ns = Some(
            self.last_closed_ns
                .map_or(reference_ns, |l| l.max(reference_ns)),
        );
        if let Some(trigger) = set.trigger {
            self.last_closed_trigger =
                Some(self.last_closed_trigger.map_or(trigger, |l| l.max(trigger)));
        }
        if self.recently_closed.len() >= self.config.max_open_sets.max(1) * 2 {
            self.recently_closed.pop_front();
        }
        let present_flags = set.views.iter().map(Option::is_some).collect();
        self.recently_closed
            .push_back((reference_ns, set.trigger, present_flags));
        let views = set.views.iter().filter(|v| v.is_some()).count();
        let complete = views == self.config.cameras;
        let skip = if complete {
            None
        } else if views < self.config.min_views {
            Some(SkipReason::TooFewViews {
                views,
                min_views: self.config.min_views,
            })
        } else if !self.config.emit_incomplete {
            Some(SkipReason::Incomplete { views })
        } else {
            None
        };
        let present: Vec<usize> = (0..self.config.cameras)
            .filter(|&c| set.views[c].is_some())
            .collect();
        match skip {
            Some(reason) => {
                self.report.skipped_sets += 1;
                for &camera in &present {
                    self.report.cameras[camera].unmatched += 1;
                }
                SyncEvent::Skipped(SkippedSet {
                    reference_ns,
                    trigger: set.trigger,
                    cameras: present,
                    reason,
                })
            }
            None => {
                if complete {
                    self.report.complete_sets += 1;
                } else {
                    self.report.incomplete_sets += 1;
                }
                for (camera, view) in set.views.iter().enumerate() {
                    if view.is_some() {
                        self.report.cameras[camera].in_sets += 1;
                    } else {
                        self.report.cameras[camera].missing += 1;
                    }
                }
                let index = self.next_index;
                self.next_index += 1;
                SyncEvent::Set(FrameSet {
                    index,
                    reference_ns,
                    trigger: set.trigger,
                    views: set.views,
                })
            }
        }
    }
}

/// The least-squares slope of (time, offset) samples in parts per million,
/// once they span a second.
fn drift_ppm(samples: &VecDeque<(f64, f64)>) -> Option<f64> {
    let n = samples.len() as f64;
    let (first, last) = (samples.front()?.0, samples.back()?.0);
    if n < 3.0 || last - first < 1e9 {
        return None;
    }
    let mean_t = samples.iter().map(|s| s.0).sum::<f64>() / n;
    let mean_o = samples.iter().map(|s| s.1).sum::<f64>() / n;
    let (mut covariance, mut variance) = (0.0, 0.0);
    for (t, o) in samples {
        covariance += (t - mean_t) * (o - mean_o);
        variance += (t - mean_t) * (t - mean_t);
    }
    (variance > 0.0).then(|| covariance / variance * 1e6)
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: u64 = 33_333_333;
    const MS: u64 = 1_000_000;

    fn config(cameras: usize) -> SyncConfig {
        SyncConfig {
            cameras,
            tolerance_ns: MS,
            min_views: 2,
            emit_incomplete: true,
            reorder_window_ns: 2 * PERIOD,
            max_open_sets: 8,
            frame_period_ns: PERIOD,
            outlier_window_ns: 2_000 * MS,
            stale_window_ns: 500 * MS,
        }
    }

    fn stamp(camera: usize, exposure_ns: u64) -> FrameStamp {
        FrameStamp {
            camera,
            trigger: None,
            exposure_ns,
        }
    }

    /// Emitted sets as (reference time, cameras present).
    type Emitted = Vec<(u64, Vec<usize>)>;

    /// Pushes all frames then finishes; returns the emitted and skipped sets and the report.
    fn run(config: SyncConfig, frames: &[FrameStamp]) -> (Emitted, Vec<SkippedSet>, SyncReport) {
        let mut sync = Synchronizer::new(config);
        let mut events = Vec::new();
        for (i, s) in frames.iter().enumerate() {
            events.extend(sync.push(*s, i));
        }
        events.extend(sync.finish());
        let mut sets = Vec::new();
        let mut skipped = Vec::new();
        for event in events {
            match event {
                SyncEvent::Set(set) => sets.push((
                    set.reference_ns,
                    (0..config.cameras)
                        .filter(|&c| set.views[c].is_some())
                        .collect(),
                )),
                SyncEvent::Skipped(s) => skipped.push(s),
            }
        }
        let report = sync.report().clone();
        for c in &report.cameras {
            assert_eq!(
                c.received,
                c.in_sets + c.duplicate + c.late + c.unmatched + c.outliers,
                "{c:?}"
            );
        }
        (sets, skipped, report)
    }

    #[test]
    fn jittered_frames_group_by_trigger_time() {
        let jitter = [0, 300_000, 700_000, 100_000];
        let frames: Vec<FrameStamp> = (0..5u64)
            .flat_map(|t| (0..4).map(move |c| stamp(c, t * PERIOD + jitter[c])))
            .collect();
        let (sets, skipped, report) = run(config(4), &frames);
        assert_eq!(sets.len(), 5);
        assert!(sets.iter().all(|(_, cams)| cams.len() == 4));
        assert!(skipped.is_empty());
        assert_eq!(report.complete_sets, 5);
    }

    #[test]
    fn offset_beyond_tolerance_never_matches() {
        // Camera 1's clock is 5 ms ahead: with 1 ms tolerance its frames never
        // join camera 0's, and each lonely frame is skipped, not merged.
        let frames: Vec<FrameStamp> = (0..3u64)
            .flat_map(|t| [stamp(0, t * PERIOD), stamp(1, t * PERIOD + 5 * MS)])
            .collect();
        let (sets, skipped, report) = run(config(2), &frames);
        assert!(sets.is_empty());
        assert_eq!(skipped.len(), 6);
        assert_eq!(report.cameras[0].unmatched, 3);
        assert_eq!(report.cameras[1].unmatched, 3);
    }

    #[test]
    fn drops_make_incomplete_sets_and_are_counted() {
        let mut frames = Vec::new();
        for t in 0..6u64 {
            for c in 0..3 {
                // Camera 2 drops every other frame; at t = 4 two cameras drop.
                let dropped = (c == 2 && t % 2 == 1) || (t == 4 && c > 0);
                if !dropped {
                    frames.push(stamp(c, t * PERIOD));
                }
            }
        }
        let (sets, skipped, report) = run(config(3), &frames);
        assert_eq!(sets.len(), 5);
        assert_eq!(skipped.len(), 1, "t = 4 has one view, below min_views 2");
        assert_eq!(report.complete_sets, 2, "t = 0, 2");
        assert_eq!(report.incomplete_sets, 3, "t = 1, 3, 5 lack camera 2");
        assert_eq!(report.cameras[2].missing, 3);
        assert_eq!(report.cameras[0].unmatched, 1);
    }

    #[test]
    fn duplicates_are_dropped_once_counted() {
        let frames = [
            stamp(0, 0),
            stamp(1, 0),
            stamp(1, 200_000),
            stamp(0, PERIOD),
            stamp(1, PERIOD),
        ];
        let (sets, _, report) = run(config(2), &frames);
        assert_eq!(sets.len(), 2);
        assert_eq!(report.cameras[1].duplicate, 1);
    }

    #[test]
    fn reordered_frames_within_the_window_still_match() {
        // Camera 1's frame for t = 0 arrives after t = 1 frames.
        let frames = [
            stamp(0, 0),
            stamp(0, PERIOD),
            stamp(1, PERIOD),
            stamp(1, 100),
        ];
        let (sets, _, report) = run(config(2), &frames);
        assert_eq!(sets.len(), 2);
        assert_eq!(sets[0].0, 0);
        assert!(sets.iter().all(|(_, c)| c.len() == 2));
        assert_eq!(report.complete_sets, 2);
    }

    #[test]
    fn frames_after_their_set_closed_are_late() {
        let mut frames = vec![stamp(0, 0)];
        frames.extend((1..5u64).flat_map(|t| [stamp(0, t * PERIOD), stamp(1, t * PERIOD)]));
        // Camera 1's frame of t = 0 arrives 4 periods late: its set closed.
        frames.push(stamp(1, 50));
        let (sets, skipped, report) = run(config(2), &frames);
        assert_eq!(report.cameras[1].late, 1);
        assert_eq!(sets.len(), 4);
        assert_eq!(skipped.len(), 1);
    }

    #[test]
    fn trigger_counters_group_regardless_of_clocks() {
        // Clocks disagree by 10 ms, far beyond tolerance, but triggers agree.
        let frames: Vec<FrameStamp> = (0..4u64)
            .flat_map(|t| {
                (0..2).map(move |c| FrameStamp {
                    camera: c,
                    trigger: Some(t),
                    exposure_ns: t * PERIOD + c as u64 * 10 * MS,
                })
            })
            .collect();
        let (sets, _, report) = run(config(2), &frames);
        assert_eq!(sets.len(), 4);
        assert_eq!(report.complete_sets, 4);
    }

    #[test]
    fn bounded_open_sets_close_early() {
        let mut config = config(2);
        config.max_open_sets = 2;
        config.reorder_window_ns = u64::MAX / 4;
        let mut sync = Synchronizer::new(config);
        for t in 0..10u64 {
            sync.push(stamp(0, t * PERIOD), ());
            assert!(sync.open_sets() <= 2);
        }
        sync.finish();
        assert_eq!(sync.report().skipped_sets, 10);
    }

    #[test]
    fn unknown_camera_is_counted() {
        let (_, _, report) = run(config(2), &[stamp(5, 0)]);
        assert_eq!(report.unknown_camera, 1);
    }

    /// How frames arrive.
    #[derive(Clone, Copy)]
    enum Arrival {
        /// In stamp order, as a recording logs them.
        ByStamp,
        /// In capture order whatever the stamps, as a live rig delivers them.
        Live,
    }

    /// An 8-camera rig at 30 fps, 60 triggers; `fault` may change or drop a
    /// camera's frame.
    fn rig_stream(
        triggered: bool,
        arrival: Arrival,
        fault: impl Fn(usize, u64, FrameStamp) -> Option<FrameStamp>,
    ) -> (Emitted, Vec<SkippedSet>, SyncReport) {
        let mut frames = Vec::new();
        for t in 0..60u64 {
            for c in 0..8 {
                let stamp = FrameStamp {
                    camera: c,
                    trigger: triggered.then_some(t),
                    exposure_ns: 1_000 * PERIOD + t * PERIOD + (c as u64 * 37_000),
                };
                frames.extend(fault(c, t, stamp));
            }
        }
        if let Arrival::ByStamp = arrival {
            frames.sort_by_key(|s| s.exposure_ns);
        }
        let mut config = config(8);
        config.min_views = 4;
        config.max_open_sets = 30;
        run(config, &frames)
    }

    fn all_complete(sets: &Emitted, skipped: &[SkippedSet]) -> bool {
        sets.len() == 60 && sets.iter().all(|(_, c)| c.len() == 8) && skipped.is_empty()
    }

    #[test]
    fn one_stamp_hours_ahead_closes_nothing_early() {
        let hours_ahead = |c: usize, t: u64, mut s: FrameStamp| {
            if c == 3 && t == 5 {
                s.exposure_ns += 10 * 3600 * 1_000_000_000;
            }
            Some(s)
        };
        // Live, triggered: the frame still joins its set by its counter.
        let (sets, skipped, report) = rig_stream(true, Arrival::Live, hours_ahead);
        assert!(
            all_complete(&sets, &skipped),
            "{} sets, {skipped:?}",
            sets.len()
        );
        assert_eq!(report.clocks[3].outlier_stamps, 1);
        // Untriggered: it cannot be placed; it is counted, and the rest match.
        let (sets, skipped, report) = rig_stream(false, Arrival::Live, hours_ahead);
        assert_eq!(sets.len(), 60, "{skipped:?}");
        assert_eq!(sets.iter().filter(|(_, c)| c.len() == 7).count(), 1);
        assert_eq!(report.cameras[3].outliers, 1);
        assert_eq!(report.cameras[3].in_sets, 59);
        // Logged 10 h late, it comes after every other frame: its set went on
        // with 7 views and it is late; nothing else is lost.
        for triggered in [true, false] {
            let (sets, skipped, report) = rig_stream(triggered, Arrival::ByStamp, hours_ahead);
            assert_eq!(sets.len(), 60, "{skipped:?}");
            assert_eq!(sets.iter().filter(|(_, c)| c.len() == 8).count(), 59);
            assert_eq!(report.cameras[3].late + report.cameras[3].outliers, 1);
        }
    }

    #[test]
    fn a_camera_skewed_by_400_ms_either_way_lands_in_its_sets() {
        for (skew_ms, arrival) in [400i64, -400]
            .into_iter()
            .flat_map(|s| [(s, Arrival::ByStamp), (s, Arrival::Live)])
        {
            let skewed = |c: usize, _: u64, mut s: FrameStamp| {
                if c == 5 {
                    s.exposure_ns = s.exposure_ns.saturating_add_signed(skew_ms * MS as i64);
                }
                Some(s)
            };
            let (sets, skipped, report) = rig_stream(true, arrival, skewed);
            assert!(
                all_complete(&sets, &skipped),
                "skew {skew_ms} ms: {skipped:?}"
            );
            let offset = report.clocks[5].offset_ms.expect("estimated");
            assert!((offset - skew_ms as f64).abs() < 1.0, "{offset}");
            assert!(report.clocks[5].is_off(1.0));
            assert!(!report.clocks[0].is_off(1.0), "{:?}", report.clocks[0]);
        }
    }

    #[test]
    fn trigger_counters_that_reset_or_stick_are_re_anchored_on_time() {
        let reset = |c: usize, t: u64, mut s: FrameStamp| {
            if c == 2 {
                s.trigger = s.trigger.map(|_| if t < 30 { t } else { t - 30 });
            }
            Some(s)
        };
        let (sets, skipped, report) = rig_stream(true, Arrival::ByStamp, reset);
        assert!(all_complete(&sets, &skipped), "{skipped:?}");
        assert_eq!(report.clocks[2].trigger_resets, 1);
        let stuck = |c: usize, _: u64, mut s: FrameStamp| {
            if c == 6 {
                s.trigger = Some(0);
            }
            Some(s)
        };
        let (sets, skipped, report) = rig_stream(true, Arrival::ByStamp, stuck);
        assert!(all_complete(&sets, &skipped), "{skipped:?}");
        assert_eq!(report.clocks[6].trigger_resets, 59);
        // A camera that drops frames is not a reset: its counter skips with
        // its exposure times.
        let drops = |c: usize, t: u64, s: FrameStamp| (c != 1 || t % 3 != 0).then_some(s);
        let (sets, _, report) = rig_stream(true, Arrival::ByStamp, drops);
        assert_eq!(sets.len(), 60);
        assert_eq!(report.clocks[1].trigger_resets, 0);
        assert_eq!(report.cameras[1].missing, 20);
        // Nor is a camera stamped in software on a loaded host: every third
        // stamp 95 ms late (measured under a parallel build), delivered in
        // capture order.
        let jitter = |c: usize, t: u64, mut s: FrameStamp| {
            if c == 3 && t % 3 == 1 {
                s.exposure_ns += 95_000_000;
            }
            Some(s)
        };
        let (sets, skipped, report) = rig_stream(true, Arrival::Live, jitter);
        assert!(all_complete(&sets, &skipped), "{skipped:?}");
        assert_eq!(report.clocks[3].trigger_resets, 0);
        assert_eq!(report.cameras[3].duplicate, 0);
    }

    #[test]
    fn clock_offset_and_drift_are_estimated_per_camera() {
        // Camera 4 runs 100 ppm fast from a 0.3 ms offset, over 60 frames (2 s).
        let drifting = |c: usize, t: u64, mut s: FrameStamp| {
            if c == 4 {
                let elapsed = t * PERIOD;
                s.exposure_ns += 300_000 + elapsed / 10_000;
            }
            Some(s)
        };
        let (sets, skipped, report) = rig_stream(true, Arrival::ByStamp, drifting);
        assert!(all_complete(&sets, &skipped));
        let clock = report.clocks[4];
        let drift = clock.drift_ppm.expect("two seconds of sets");
        assert!((drift - 100.0).abs() < 10.0, "{drift} ppm");
        assert!(
            clock.offset_ms.is_some_and(|o| o > 0.3 && o < 0.6),
            "{clock:?}"
        );
        assert!(report.clocks[0].drift_ppm.is_some_and(|d| d.abs() < 10.0));
    }

    #[test]
    fn a_silent_camera_is_not_waited_for_beyond_the_stale_window() {
        let mut config = config(3);
        config.max_open_sets = 1000;
        let mut sync = Synchronizer::new(config);
        let mut emitted = 0;
        for t in 0..40u64 {
            for c in 0..3 {
                // Camera 2 stops after 5 frames.
                if c < 2 || t < 5 {
                    let events = sync.push(stamp(c, t * PERIOD), ());
                    emitted += events.len();
                }
            }
        }
        // Sets lacking camera 2 close once it has been silent for 0.5 s
        // (15 periods), not only at the end of the stream.
        assert!(sync.open_sets() < 20, "{} open", sync.open_sets());
        assert!(emitted > 20);
    }
}
