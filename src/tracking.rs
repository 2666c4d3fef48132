//! Tracking mode for sequences: after a full reconstruction, the next frame
//! set starts from its mesh and runs only the local stages, or none, before
//! its surface steps ([`Tofu::track`]): no global stage. Full inference
//! comes back for the first frame, after a cut (a gap or a step back in
//! capture time), after every `keyframe_every` tracked frames (a keyframe:
//! bounds drift), and when the tracked frame's result is unsure; such a
//! frame is then reconstructed again in full.
//! Unsure, measured against the last full frame: on the first refined level
//! (when one is refined), the local stage's soft-argmax spread grew by more
//! than `max_spread_ratio`, its vertices moved more than `max_shift_ratio`
//! times as far as the least the local stage moved them since (and at) the
//! last full frame (a tracked start lies no farther from the surface than
//! the global stage's, so it should move them no farther; much farther
//! means it started beyond the grid's reach: the face jumped), or how much
//! the views disagree at the refined points changed by more than
//! `max_disagreement_change` either way (a mesh left behind by a jump sits
//! on background, where views often agree *more*); and on the finished
//! surface (when the surface steps read the sweep's minimum depths), its
//! median minimum depth fell by more than `max_depth_drop` (a surface left
//! where the face was finds no sharp minimum). `docs/temporal.md` has the
//! measurements behind the defaults.

use candle_core::{Result, Tensor};
use serde::Serialize;

use crate::model::config::TrackingSettings;
use crate::model::tofu::{LevelConfidence, Reconstruction, SurfaceConfidence, Tofu};

/// Why a frame set was reconstructed in full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FullReason {
    /// Nothing to track from.
    First,
    /// A gap or a step back in capture time.
    Cut,
    /// `keyframe_every` tracked frames since the last full one.
    Keyframe,
    /// The tracked result was unsure; it was discarded.
    LowConfidence,
}

/// How one frame set was reconstructed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameMode {
    /// Local stages from the previous frame.
    Tracked,
    /// The whole network.
    Full(FullReason),
}

/// Frame sets per mode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TrackingCounts {
    /// Tracked.
    pub tracked: u64,
    /// Full: the first.
    pub first: u64,
    /// Full: after a cut.
    pub cut: u64,
    /// Full: keyframes.
    pub keyframe: u64,
    /// Full: the tracked result was unsure (tracked, then redone).
    pub low_confidence: u64,
}

impl std::fmt::Display for TrackingCounts {
    /// `N sets tracked; whole network for M (first …, after a cut …,
    /// keyframes …, unsure when tracked …)`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} sets tracked; whole network for {} (first {}, after a cut {}, keyframes {}, unsure when tracked {})",
            self.tracked,
            self.first + self.cut + self.keyframe + self.low_confidence,
            self.first,
            self.cut,
            self.keyframe,
            self.low_confidence
        )
    }
}

impl TrackingCounts {
    /// Counts one set reconstructed in `mode`.
    pub fn count(&mut self, mode: FrameMode) {
        let counter = match mode {
            FrameMode::Tracked => &mut self.tracked,
            FrameMode::Full(FullReason::First) => &mut self.first,
            FrameMode::Full(FullReason::Cut) => &mut self.cut,
            FrameMode::Full(FullReason::Keyframe) => &mut self.keyframe,
            FrameMode::Full(FullReason::LowConfidence) => &mut self.low_confidence,
        };
        *counter += 1;
    }
}

/// Tracking state over one sequence.
pub struct Tracker {
    settings: TrackingSettings,
    /// The last result's finest points, model units.
    previous: Option<Tensor>,
    /// Confidence of the first refined level at the last full frame.
    full: Option<LevelConfidence>,
    /// Confidence of the finished surface at the last full frame.
    full_surface: Option<SurfaceConfidence>,
    /// The least shift of the first refined level since (and at) the last
    /// full frame, model units.
    least_shift: Option<f32>,
    tracked_since_full: u32,
    last_capture_s: Option<f64>,
    counts: TrackingCounts,
}

impl Tracker {
    /// A tracker with nothing to track from yet.
    pub fn new(settings: TrackingSettings) -> Tracker {
        Tracker {
            settings,
            previous: None,
            full: None,
            full_surface: None,
            least_shift: None,
            tracked_since_full: 0,
            last_capture_s: None,
            counts: TrackingCounts::default(),
        }
    }

    /// Reconstructs the frame set captured at `capture_s` (`inputs`,
    /// `projections` as for [`Tofu::reconstruct`]), tracking when it can.
    pub fn reconstruct(
        &mut self,
        tofu: &Tofu,
        inputs: &Tensor,
        projections: &Tensor,
        capture_s: f64,
    ) -> Result<(Reconstruction, FrameMode)> {
        let cut = self
            .last_capture_s
            .is_some_and(|last| capture_s - last > self.settings.max_gap_s || capture_s < last);
        self.last_capture_s = Some(capture_s);
        let reason = match &self.previous {
            None => FullReason::First,
            Some(_) if cut => FullReason::Cut,
            Some(_)
                if self.settings.keyframe_every > 0
                    && self.tracked_since_full >= self.settings.keyframe_every =>
            {
                FullReason::Keyframe
            }
            Some(previous) => {
                let tracked = tofu.track(inputs, projections, previous, &self.settings)?;
                let c = tracked.refined.first();
                tracing::debug!(
                    capture_s,
                    spread = c.map(|c| c.spread),
                    shift = c.map(|c| c.shift),
                    disagreement = c.map(|c| c.disagreement),
                    median_depth = tracked.surface.map(|s| s.median_depth),
                    "tracked"
                );
                if self.confident(&tracked) {
                    if let (Some(least), Some(now)) = (self.least_shift, tracked.refined.first()) {
                        self.least_shift = Some(least.min(now.shift));
                    }
                    self.previous = Some(tracked.levels[0].clone());
                    self.tracked_since_full += 1;
                    self.counts.count(FrameMode::Tracked);
                    return Ok((tracked, FrameMode::Tracked));
                }
                FullReason::LowConfidence
            }
        };
        let mode = FrameMode::Full(reason);
        let full = tofu.reconstruct_every_level(inputs, projections)?;
        let c = full.refined.first();
        tracing::debug!(
            capture_s,
            ?reason,
            spread = c.map(|c| c.spread),
            shift = c.map(|c| c.shift),
            disagreement = c.map(|c| c.disagreement),
            median_depth = full.surface.map(|s| s.median_depth),
            "whole network"
        );
        self.set_full(&full);
        self.counts.count(mode);
        Ok((full, mode))
    }

    /// The last set's result replaced by `full`, the whole network run again
    /// on fewer views (the last result, in mode `was`, had a view that
    /// disagreed with the others): tracking goes on from `full`, and the set
    /// counts as a whole-network set. Returns its mode.
    pub fn replace_last(&mut self, full: &Reconstruction, was: FrameMode) -> FrameMode {
        let mode = match was {
            FrameMode::Tracked => FrameMode::Full(FullReason::LowConfidence),
            full_mode => full_mode,
        };
        if was == FrameMode::Tracked {
            self.counts.tracked -= 1;
            self.counts.count(mode);
        }
        self.set_full(full);
        mode
    }

    /// Tracking goes on from the full reconstruction `full`.
    fn set_full(&mut self, full: &Reconstruction) {
        self.full = full.refined.first().copied();
        self.full_surface = full.surface;
        self.least_shift = self.full.map(|c| c.shift);
        self.previous = Some(full.levels[0].clone());
        self.tracked_since_full = 0;
    }

    /// Whether a tracked result is as sure as the last full one, by every
    /// signal it has: its first refined level's unless none was refined,
    /// its finished surface's where the surface steps read the sweep's
    /// minimum depths. A set with neither is never sure.
    fn confident(&self, tracked: &Reconstruction) -> bool {
        let refined = match (tracked.refined.first(), self.full) {
            (Some(now), Some(full)) => Some(self.level_sure(now, &full)),
            (None, _) if self.settings.refined_levels == 0 => None,
            _ => Some(false),
        };
        let surface = match (tracked.surface, self.full_surface) {
            (Some(now), Some(full)) => {
                Some(now.median_depth >= full.median_depth * (1.0 - self.settings.max_depth_drop))
            }
            (None, None) => None,
            _ => Some(false),
        };
        match (refined, surface) {
            (None, None) => false,
            (refined, surface) => refined.unwrap_or(true) && surface.unwrap_or(true),
        }
    }

    /// Whether the first refined level `now` is as sure as the last full
    /// set's `full`.
    fn level_sure(&self, now: &LevelConfidence, full: &LevelConfidence) -> bool {
        let change = (now.disagreement / full.disagreement.max(f32::MIN_POSITIVE) - 1.0).abs();
        let least_shift = self.least_shift.unwrap_or(full.shift);
        now.spread <= full.spread * self.settings.max_spread_ratio
            && now.shift <= least_shift * self.settings.max_shift_ratio
            && change <= self.settings.max_disagreement_change
    }

    /// Frame sets per mode so far.
    pub fn counts(&self) -> TrackingCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(refined: Vec<LevelConfidence>, median_depth: Option<f32>) -> Reconstruction {
        Reconstruction {
            levels: Vec::new(),
            refined,
            finest_before_sweep: None,
            finest_before_fit: None,
            finest_before_detail: None,
            surface: median_depth.map(|median_depth| SurfaceConfidence { median_depth }),
        }
    }

    fn confidence(spread: f32, shift: f32, disagreement: f32) -> LevelConfidence {
        LevelConfidence {
            level: 2,
            spread,
            shift,
            disagreement,
        }
    }

    #[test]
    fn unsure_when_spread_shift_or_disagreement_leave_their_bounds() {
        // The last full set: spread 0.26, shift 0.15, disagreement 0.21;
        // the least shift since, 0.1.
        let mut tracker = Tracker::new(TrackingSettings::default());
        tracker.full = Some(confidence(0.26, 0.15, 0.21));
        tracker.least_shift = Some(0.1);
        let sure = |now| tracker.confident(&result(vec![now], None));
        assert!(sure(confidence(0.27, 0.07, 0.21)));
        assert!(sure(confidence(0.27, 0.14, 0.21)), "1.4× the least shift");
        assert!(!sure(confidence(0.33, 0.07, 0.21)), "spread 1.27×");
        assert!(
            !sure(confidence(0.27, 0.16, 0.21)),
            "moved 1.6× as far as the least since the full set"
        );
        assert!(!sure(confidence(0.27, 0.07, 0.18)), "disagreement −14 %");
        assert!(!sure(confidence(0.27, 0.07, 0.24)), "disagreement +14 %");
    }

    #[test]
    fn a_surface_tracked_set_is_judged_by_its_sweep_depths() {
        // No refined level: the last full set's surface read a median
        // minimum depth of 0.66.
        let mut tracker = Tracker::new(TrackingSettings {
            refined_levels: 0,
            ..TrackingSettings::default()
        });
        tracker.full = Some(confidence(0.26, 0.15, 0.21));
        tracker.full_surface = Some(SurfaceConfidence { median_depth: 0.66 });
        let sure = |depth| tracker.confident(&result(Vec::new(), depth));
        assert!(sure(Some(0.69)), "sharper than the full set");
        assert!(sure(Some(0.52)), "21 % shallower");
        assert!(!sure(Some(0.48)), "27 % shallower");
        assert!(!sure(Some(0.30)), "the face jumped away");
        assert!(!sure(None), "nothing to judge by");

        // With a refined level, both must hold.
        tracker.settings.refined_levels = 1;
        tracker.least_shift = Some(0.1);
        let sure = |level, depth| tracker.confident(&result(vec![level], depth));
        assert!(sure(confidence(0.27, 0.07, 0.21), Some(0.66)));
        assert!(!sure(confidence(0.27, 0.07, 0.21), Some(0.30)));
        assert!(!sure(confidence(0.33, 0.07, 0.21), Some(0.66)));
        tracker.full_surface = None;
        let sure = |level, depth| tracker.confident(&result(vec![level], depth));
        assert!(
            sure(confidence(0.27, 0.07, 0.21), None),
            "a model whose surface steps read no depths: the level alone"
        );
    }
}
