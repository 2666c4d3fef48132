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
//! Closing: a set closes when it is complete and all earlier sets are closed,
//! when the newest exposure seen is more than `tolerance + reorder window`
//! past its reference time, when more than `max_open_sets` are open (bounded
//! memory for live use), or at [`Synchronizer::finish`]. A closed set with all
//! views, or (by policy) with at least `min_views`, is emitted; otherwise it is
//! skipped and its frames are counted as unmatched.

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
}

impl SyncConfig {
    /// The rig's cameras, tolerance and minimum views; incomplete sets emitted;
    /// stragglers awaited for two frame periods; at most 8 open sets.
    pub fn for_rig(rig: &Rig) -> SyncConfig {
        let period_ns = 1e9 / rig.fps;
        SyncConfig {
            cameras: rig.cameras.len(),
            tolerance_ns: (rig.sync_tolerance_ms * 1e6).round() as u64,
            min_views: rig.min_views,
            emit_incomplete: true,
            reorder_window_ns: (2.0 * period_ns).round() as u64,
            max_open_sets: 8,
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
/// `received = in_sets + duplicate + late + unmatched`.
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
    /// Emitted sets that lack this camera.
    pub missing: u64,
}

/// Everything the synchronizer saw.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize)]
pub struct SyncReport {
    /// Per camera, rig order.
    pub cameras: Vec<CameraCounts>,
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
    reference_ns: u64,
    trigger: Option<u64>,
    views: Vec<Option<(FrameStamp, T)>>,
}

impl<T> OpenSet<T> {
    fn is_complete(&self) -> bool {
        self.views.iter().all(Option::is_some)
    }
}

/// The state machine; see the module docs.
pub struct Synchronizer<T> {
    config: SyncConfig,
    open: VecDeque<OpenSet<T>>,
    newest_exposure_ns: u64,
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
            newest_exposure_ns: 0,
            last_closed_ns: None,
            last_closed_trigger: None,
            recently_closed: VecDeque::new(),
            next_index: 0,
            report: SyncReport {
                cameras: vec![CameraCounts::default(); config.cameras],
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
        self.newest_exposure_ns = self.newest_exposure_ns.max(stamp.exposure_ns);
        if self.is_late(&stamp) {
            if self.closed_set_had(&stamp) {
                self.report.cameras[camera].duplicate += 1;
            } else {
                self.report.cameras[camera].late += 1;
            }
        } else {
            self.insert(stamp, payload);
        }
        self.close_ready(false)
    }

    /// Closes every open set (end of stream).
    pub fn finish(&mut self) -> Vec<SyncEvent<T>> {
        self.close_ready(true)
    }

    fn is_late(&self, stamp: &FrameStamp) -> bool {
        match (stamp.trigger, self.last_closed_trigger) {
            (Some(trigger), Some(last)) => trigger <= last,
            (Some(_), None) => false,
            (None, _) => self.last_closed_ns.is_some_and(|last| {
                stamp.exposure_ns <= last.saturating_add(self.config.tolerance_ns)
            }),
        }
    }

    /// Whether the closed set this frame belongs to already had its camera.
    fn closed_set_had(&self, stamp: &FrameStamp) -> bool {
        self.recently_closed
            .iter()
            .any(|(reference_ns, trigger, present)| {
                let same_set = match (stamp.trigger, trigger) {
                    (Some(a), Some(b)) => a == *b,
                    _ => reference_ns.abs_diff(stamp.exposure_ns) <= self.config.tolerance_ns,
                };
                same_set && present[stamp.camera]
            })
    }

    fn insert(&mut self, stamp: FrameStamp, payload: T) {
        let tolerance = self.config.tolerance_ns;
        let target = match stamp.trigger {
            Some(trigger) => self.open.iter().position(|s| s.trigger == Some(trigger)),
            None => self
                .open
                .iter()
                .enumerate()
                .filter(|(_, s)| {
                    s.trigger.is_none() && s.reference_ns.abs_diff(stamp.exposure_ns) <= tolerance
                })
                .min_by_key(|(_, s)| s.reference_ns.abs_diff(stamp.exposure_ns))
                .map(|(i, _)| i),
        };
        match target {
            Some(i) if self.open[i].views[stamp.camera].is_some() => {
                self.report.cameras[stamp.camera].duplicate += 1;
            }
            Some(i) => self.open[i].views[stamp.camera] = Some((stamp, payload)),
            None => {
                let mut views: Vec<Option<(FrameStamp, T)>> =
                    (0..self.config.cameras).map(|_| None).collect();
                views[stamp.camera] = Some((stamp, payload));
                let set = OpenSet {
                    reference_ns: stamp.exposure_ns,
                    trigger: stamp.trigger,
                    views,
                };
                // Keep open sets in time order (trigger order when triggered).
                let at = self
                    .open
                    .partition_point(|s| match (s.trigger, set.trigger) {
                        (Some(a), Some(b)) => a < b,
                        _ => s.reference_ns <= set.reference_ns,
                    });
                self.open.insert(at, set);
            }
        }
    }

    fn close_ready(&mut self, all: bool) -> Vec<SyncEvent<T>> {
        let mut events = Vec::new();
        let wait_ns = self.config.tolerance_ns + self.config.reorder_window_ns;
        while let Some(front) = self.open.front() {
            let expired = self.newest_exposure_ns > front.reference_ns.saturating_add(wait_ns);
            let overfull = self.open.len() > self.config.max_open_sets.max(1);
            if !(all || front.is_complete() || expired || overfull) {
                break;
            }
            let set = self.open.pop_front().expect("front exists");
            events.push(self.close(set));
        }
        events
    }

    fn close(&mut self, set: OpenSet<T>) -> SyncEvent<T> {
        self.last_closed_ns = Some(
            self.last_closed_ns
                .map_or(set.reference_ns, |l| l.max(set.reference_ns)),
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
            .push_back((set.reference_ns, set.trigger, present_flags));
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
                    reference_ns: set.reference_ns,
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
                    reference_ns: set.reference_ns,
                    trigger: set.trigger,
                    views: set.views,
                })
            }
        }
    }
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
                c.in_sets + c.duplicate + c.late + c.unmatched,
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
}
