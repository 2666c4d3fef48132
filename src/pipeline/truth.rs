//! The ground-truth join, sans-io: a recording logs a trigger's ground truth
//! after its images, so an emitted frame set waits until its truth (or a
//! frame of a later set) has been read; then it leaves with its truth, in
//! emission order. Sources without ground truth do not use it.

use std::collections::{HashMap, VecDeque};

use nalgebra::Point3;

use crate::sync::FrameSet;

/// A frame set and its ground truth (finest template vertices, metres).
pub type JoinedSet<T> = (FrameSet<T>, Option<Vec<Point3<f32>>>);

/// Emitted sets waiting for their ground truth, and truths waiting for sets.
#[derive(Debug)]
pub struct GroundTruthJoin<T> {
    tolerance_ns: u64,
    pending: VecDeque<FrameSet<T>>,
    /// Per trigger: exposure time and vertices.
    truths: HashMap<u64, (u64, Vec<Point3<f32>>)>,
}

impl<T> GroundTruthJoin<T> {
    /// Truth matches a set by trigger, else by exposure within
    /// `tolerance_ns` of the set's reference time.
    pub fn new(tolerance_ns: u64) -> GroundTruthJoin<T> {
        GroundTruthJoin {
            tolerance_ns,
            pending: VecDeque::new(),
            truths: HashMap::new(),
        }
    }

    /// Sets waiting.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// An emitted set, held until it can leave.
    pub fn push_set(&mut self, set: FrameSet<T>) {
        self.pending.push_back(set);
    }

    /// A frame exposed at `exposure_ns` was read: the sets more than the
    /// tolerance before it can have no later truth, so they leave (with
    /// the ones before them).
    pub fn frame_read(&mut self, exposure_ns: u64) -> Vec<JoinedSet<T>> {
        let tolerance_ns = self.tolerance_ns;
        self.release(|set| set.reference_ns.saturating_add(tolerance_ns) < exposure_ns)
    }

    /// Ground truth of `trigger` was read: its set leaves with it (and the
    /// sets before it).
    pub fn truth_read(
        &mut self,
        trigger: u64,
        exposure_ns: u64,
        vertices: Vec<Point3<f32>>,
    ) -> Vec<JoinedSet<T>> {
        self.truths.insert(trigger, (exposure_ns, vertices));
        self.release(|set| set.trigger == Some(trigger))
    }

    /// The source ended: every set leaves.
    pub fn finish(&mut self) -> Vec<JoinedSet<T>> {
        self.release(|_| true)
    }

    /// The pending sets up to the last one `ready` accepts, in order.
    fn release(&mut self, ready: impl Fn(&FrameSet<T>) -> bool) -> Vec<JoinedSet<T>> {
        let Some(last) = self.pending.iter().rposition(ready) else {
            return Vec::new();
        };
        let released: Vec<FrameSet<T>> = self.pending.drain(..=last).collect();
        released
            .into_iter()
            .map(|set| {
                let truth = self.take_truth(&set);
                (set, truth)
            })
            .collect()
    }

    /// The truth of a set: by trigger, else the nearest exposure within the
    /// tolerance.
    fn take_truth(&mut self, set: &FrameSet<T>) -> Option<Vec<Point3<f32>>> {
        if let Some(trigger) = set.trigger
            && let Some((_, v)) = self.truths.remove(&trigger)
        {
            return Some(v);
        }
        let key = self
            .truths
            .iter()
            .map(|(k, (t, _))| (*k, t.abs_diff(set.reference_ns)))
            .filter(|&(_, d)| d <= self.tolerance_ns)
            .min_by_key(|&(_, d)| d)
            .map(|(k, _)| k)?;
        self.truths.remove(&key).map(|(_, v)| v)
    }
}

/// Ground truth per predicted vertex: through the level's template indices
/// when it has them, else directly when the counts agree.
pub(crate) fn match_truth(
    truth: &[Point3<f32>],
    template_ids: Option<&[u32]>,
    vertices: usize,
) -> Option<Vec<Point3<f32>>> {
    match template_ids {
        Some(ids) if ids.len() == vertices => ids
            .iter()
            .map(|&i| truth.get(i as usize).copied())
            .collect(),
        None if truth.len() == vertices => Some(truth.to_vec()),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(index: u64, trigger: Option<u64>, reference_ns: u64) -> FrameSet<()> {
        FrameSet {
            index,
            trigger,
            reference_ns,
            views: Vec::new(),
        }
    }

    fn truth(x: f32) -> Vec<Point3<f32>> {
        vec![Point3::new(x, 0.0, 0.0)]
    }

    #[test]
    fn a_set_waits_for_its_truth_by_trigger() {
        let mut join = GroundTruthJoin::new(1_000);
        join.push_set(set(0, Some(7), 10_000));
        // A frame of the same set does not release it.
        assert!(join.frame_read(10_500).is_empty());
        let out = join.truth_read(7, 10_000, truth(1.0));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].0.index, 0);
        assert_eq!(out[0].1, Some(truth(1.0)));
        assert_eq!(join.pending(), 0);
    }

    #[test]
    fn a_later_frame_releases_earlier_sets_without_truth_in_order() {
        let mut join = GroundTruthJoin::new(1_000);
        join.push_set(set(0, None, 10_000));
        join.push_set(set(1, None, 43_000));
        let out = join.frame_read(44_500);
        let indices: Vec<u64> = out.iter().map(|(s, _)| s.index).collect();
        assert_eq!(indices, vec![0, 1]);
        assert!(out.iter().all(|(_, t)| t.is_none()));
    }

    #[test]
    fn truth_without_trigger_matches_the_nearest_exposure_within_tolerance() {
        let mut join = GroundTruthJoin::new(1_000);
        join.push_set(set(0, None, 10_000));
        // Truth logged under a trigger the set does not carry.
        assert!(join.truth_read(3, 10_400, truth(2.0)).is_empty());
        let out = join.finish();
        assert_eq!(out[0].1, Some(truth(2.0)));
        // Out of tolerance: no truth.
        join.push_set(set(1, None, 50_000));
        join.truth_read(4, 52_000, truth(3.0));
        assert_eq!(join.finish()[0].1, None);
    }
}
