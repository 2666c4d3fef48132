//! Timing faults of a simulated rig, drawn deterministically from a seed:
//! per-camera clock offsets, per-image timestamp jitter and dropped images.
//! Used by synthetic recordings and by the live rig simulator alike.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Timing faults injected into image timestamps and delivery.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TimingFaults {
    /// Each camera's clock is offset by a constant drawn from ±this, ms.
    pub clock_offset_ms: f64,
    /// Each image's timestamp moves by a value drawn from ±this, ms.
    pub jitter_ms: f64,
    /// Probability that an image is dropped.
    pub drop_probability: f64,
}

/// Draws the faults of every trigger, camera by camera, in a fixed order.
pub struct FaultInjector {
    faults: TimingFaults,
    rng: ChaCha8Rng,
    clock_offsets_ms: Vec<f64>,
}

impl FaultInjector {
    /// Offsets are drawn here, once per camera.
    pub fn new(faults: TimingFaults, cameras: usize, seed: u64) -> FaultInjector {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xfa17);
        let clock_offsets_ms = (0..cameras)
            .map(|_| symmetric(&mut rng, faults.clock_offset_ms))
            .collect();
        FaultInjector {
            faults,
            rng,
            clock_offsets_ms,
        }
    }

    /// Each camera's constant clock offset, ms.
    pub fn clock_offsets_ms(&self) -> &[f64] {
        &self.clock_offsets_ms
    }

    /// For a trigger at `trigger_ns`: per camera, the exposure time its clock
    /// stamps and whether the image is dropped.
    pub fn trigger(&mut self, trigger_ns: u64) -> Vec<(u64, bool)> {
        let probability = self.faults.drop_probability.clamp(0.0, 1.0);
        (0..self.clock_offsets_ms.len())
            .map(|camera| {
                let shift_ms =
                    self.clock_offsets_ms[camera] + symmetric(&mut self.rng, self.faults.jitter_ms);
                let dropped = probability > 0.0 && self.rng.random_bool(probability);
                (
                    trigger_ns.saturating_add_signed((shift_ms * 1e6).round() as i64),
                    dropped,
                )
            })
            .collect()
    }
}

/// Uniform in [−limit, limit]; 0 without drawing when the limit is 0, so a
/// fault-free run does not depend on the fault stream.
fn symmetric(rng: &mut ChaCha8Rng, limit: f64) -> f64 {
    if limit > 0.0 {
        rng.random_range(-limit..=limit)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_faults_means_exact_trigger_times() {
        let mut injector = FaultInjector::new(TimingFaults::default(), 3, 1);
        assert_eq!(injector.trigger(1000), vec![(1000, false); 3]);
    }

    #[test]
    fn jitter_stays_within_bounds_around_the_offset() {
        let faults = TimingFaults {
            clock_offset_ms: 2.0,
            jitter_ms: 0.5,
            drop_probability: 0.0,
        };
        let mut injector = FaultInjector::new(faults, 4, 9);
        let offsets = injector.clock_offsets_ms().to_vec();
        for _ in 0..100 {
            for (camera, (exposure, dropped)) in
                injector.trigger(1_000_000_000).into_iter().enumerate()
            {
                let shift_ms = (exposure as f64 - 1e9) / 1e6;
                assert!((shift_ms - offsets[camera]).abs() <= 0.5 + 1e-6);
                assert!(!dropped);
            }
        }
    }
}
