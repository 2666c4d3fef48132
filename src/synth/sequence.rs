//! Synthetic performances at a fixed frame rate: expression keyframes blended
//! with smooth easing, speech-like jaw motion, blinks, gaze saccades and
//! smooth head motion. Deterministic in the seed; frame `i` is at `i / fps` s.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::face_model::{EXPRESSION_COUNT, FaceModel, FaceParams};
use super::{Subject, sample};

/// What a performance contains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerformanceSpec {
    /// Frames per second.
    pub fps: f64,
    /// Number of frames.
    pub frames: usize,
    /// Seed of everything that varies.
    pub seed: u64,
}

/// Per-frame face parameters of a performance.
pub fn performance(
    model: &FaceModel,
    subject: &Subject,
    spec: &PerformanceSpec,
) -> Vec<FaceParams> {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let duration_s = spec.frames as f64 / spec.fps;
    let keyframes = expression_keyframes(model, &mut rng, duration_s);
    let speech = Speech::sample(&mut rng, duration_s);
    let blinks = event_times(&mut rng, duration_s, 2.0..5.0);
    let saccades = saccades(&mut rng, duration_s);
    let head = HeadMotion::sample(&mut rng);
    let jaw_open = model.expression_index("jawOpen");
    let blink = [
        model.expression_index("eyeBlink_L"),
        model.expression_index("eyeBlink_R"),
    ];
    (0..spec.frames)
        .map(|frame| {
            let t = frame as f64 / spec.fps;
            let mut expression = keyframes.at(t);
            if let Some(jaw) = jaw_open {
                expression[jaw] = (expression[jaw] + speech.jaw_at(t)).min(1.0);
            }
            let closure = blinks
                .iter()
                .map(|&start| blink_closure(t - start))
                .fold(0.0, f32::max);
            for index in blink.into_iter().flatten() {
                expression[index] = expression[index].max(closure);
            }
            FaceParams {
                identity: subject.identity.clone(),
                expression,
                gaze_rad: gaze_at(&saccades, t),
                world_from_head: head.at(t),
                off_span: subject.off_span.clone(),
            }
        })
        .collect()
}

/// Expression targets at times, eased between with a smoothstep.
struct Keyframes {
    times: Vec<f64>,
    weights: Vec<Vec<f32>>,
}

fn expression_keyframes(model: &FaceModel, rng: &mut ChaCha8Rng, duration_s: f64) -> Keyframes {
    let mut times = vec![0.0];
    let mut weights = vec![vec![0.0; EXPRESSION_COUNT]];
    let mut t = 0.0;
    while t < duration_s {
        t += rng.random_range(0.5..1.4);
        times.push(t);
        weights.push(sample::sample_expression(model, rng));
    }
    Keyframes { times, weights }
}

impl Keyframes {
    fn at(&self, t: f64) -> Vec<f32> {
        let next = self
            .times
            .partition_point(|&k| k <= t)
            .min(self.times.len() - 1);
        let previous = next.saturating_sub(1);
        let span = self.times[next] - self.times[previous];
        let s = if span > 0.0 {
            ease((t - self.times[previous]) / span)
        } else {
            1.0
        } as f32;
        self.weights[previous]
            .iter()
            .zip(&self.weights[next])
            .map(|(a, b)| a + (b - a) * s)
            .collect()
    }
}

/// Smoothstep: zero velocity at both keyframes.
fn ease(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

/// Speaking segments with syllables at 3–6 Hz.
struct Speech {
    segments: Vec<(f64, f64, f64, f64)>, // start, end, syllable rate Hz, amplitude
}

impl Speech {
    fn sample(rng: &mut ChaCha8Rng, duration_s: f64) -> Speech {
        let mut segments = Vec::new();
        let mut t = rng.random_range(0.0..0.8);
        while t < duration_s {
            let length = rng.random_range(0.8..2.5);
            segments.push((
                t,
                t + length,
                rng.random_range(3.0..6.0),
                rng.random_range(0.15..0.4),
            ));
            t += length + rng.random_range(0.3..1.5);
        }
        Speech { segments }
    }

    fn jaw_at(&self, t: f64) -> f32 {
        self.segments
            .iter()
            .find(|(start, end, _, _)| (*start..*end).contains(&t))
            .map(|&(start, end, rate, amplitude)| {
                // Rectified sine per syllable, faded in and out over 0.15 s.
                let fade = ((t - start) / 0.15).min((end - t) / 0.15).min(1.0);
                let syllable = (std::f64::consts::PI * rate * (t - start)).sin().abs();
                (amplitude * syllable * fade) as f32
            })
            .unwrap_or(0.0)
    }
}

/// Times of events spaced by random intervals.
fn event_times(rng: &mut ChaCha8Rng, duration_s: f64, spacing_s: std::ops::Range<f64>) -> Vec<f64> {
    let mut times = Vec::new();
    let mut t = rng.random_range(0.2..spacing_s.start);
    while t < duration_s {
        times.push(t);
        t += rng.random_range(spacing_s.clone());
    }
    times
}

/// Eyelid closure of a blink that started `dt` seconds ago: closes in 70 ms,
/// reopens over 130 ms.
fn blink_closure(dt: f64) -> f32 {
    const CLOSE_S: f64 = 0.07;
    const OPEN_S: f64 = 0.13;
    if !(0.0..=CLOSE_S + OPEN_S).contains(&dt) {
        0.0
    } else if dt < CLOSE_S {
        (dt / CLOSE_S) as f32
    } else {
        (1.0 - (dt - CLOSE_S) / OPEN_S) as f32
    }
}

/// Gaze targets (yaw, pitch in radians) from given times on.
fn saccades(rng: &mut ChaCha8Rng, duration_s: f64) -> Vec<(f64, [f32; 2])> {
    let mut out = vec![(0.0, [0.0, 0.0])];
    for t in event_times(rng, duration_s, 0.4..1.6) {
        out.push((
            t,
            [rng.random_range(-0.3..0.3), rng.random_range(-0.2..0.2)],
        ));
    }
    out
}

/// Gaze at time t: each saccade moves the eyes to its target in 40 ms.
fn gaze_at(saccades: &[(f64, [f32; 2])], t: f64) -> [f32; 2] {
    const SACCADE_S: f64 = 0.04;
    let current = saccades.partition_point(|(start, _)| *start <= t).max(1) - 1;
    let (start, target) = saccades[current];
    let from = if current == 0 {
        target
    } else {
        saccades[current - 1].1
    };
    let s = ((t - start) / SACCADE_S).clamp(0.0, 1.0) as f32;
    [
        from[0] + (target[0] - from[0]) * s,
        from[1] + (target[1] - from[1]) * s,
    ]
}

/// Smooth head motion: each degree of freedom a sum of slow sinusoids.
struct HeadMotion {
    /// Per DOF (yaw, pitch, roll, x, y, z): (amplitude, frequency Hz, phase) terms.
    terms: [[(f64, f64, f64); 3]; 6],
}

impl HeadMotion {
    fn sample(rng: &mut ChaCha8Rng) -> HeadMotion {
        // Amplitudes in radians and metres: ±12° yaw, ±6° pitch, ±3° roll, ±1.5 cm.
        let limits = [0.21, 0.105, 0.052, 0.015, 0.01, 0.015];
        let terms = limits.map(|limit| {
            std::array::from_fn(|k| {
                (
                    limit / 3.0 * rng.random_range(0.5..1.0),
                    rng.random_range(0.05..0.5) * (k + 1) as f64,
                    rng.random_range(0.0..std::f64::consts::TAU),
                )
            })
        });
        HeadMotion { terms }
    }

    fn at(&self, t: f64) -> Isometry3<f32> {
        let value = |dof: usize| -> f32 {
            self.terms[dof]
                .iter()
                .map(|(a, f, phase)| a * (std::f64::consts::TAU * f * t + phase).sin())
                .sum::<f64>() as f32
        };
        Isometry3::from_parts(
            Translation3::new(value(3), value(4), value(5)),
            UnitQuaternion::from_euler_angles(value(1), value(0), value(2)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blink_closes_fully_and_reopens() {
        assert_eq!(blink_closure(-0.01), 0.0);
        assert_eq!(blink_closure(0.07), 1.0);
        assert_eq!(blink_closure(0.3), 0.0);
    }

    #[test]
    fn ease_has_fixed_ends() {
        assert_eq!(ease(0.0), 0.0);
        assert_eq!(ease(1.0), 1.0);
        assert_eq!(ease(0.5), 0.5);
    }

    #[test]
    fn gaze_moves_to_each_target() {
        let s = vec![(0.0, [0.0, 0.0]), (1.0, [0.2, -0.1])];
        assert_eq!(gaze_at(&s, 0.5), [0.0, 0.0]);
        assert_eq!(gaze_at(&s, 1.5), [0.2, -0.1]);
    }
}
