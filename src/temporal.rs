//! Temporal stability of a reconstructed mesh sequence (same topology every
//! frame): a causal One-Euro filter for live use and a non-causal Gaussian
//! smoother for replay. Both separate the rigid head motion (the Kabsch pose
//! of each frame against the first) from the deformation, filter each on its
//! own, and recombine: fast head turns then need not blur the expression, and
//! a still face under a moving head does not lag.

use nalgebra::{Point3, UnitQuaternion, Vector3};

use crate::mesh::rigid::{Pose, rigid_pose};

/// One-Euro parameters (Casiez et al., CHI 2012): the cutoff frequency rises
/// with speed, `min_cutoff_hz + beta · |speed|`, so slow motion (jitter) is
/// smoothed hard and fast motion passes with little lag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OneEuroSettings {
    /// Cutoff at rest, Hz.
    pub min_cutoff_hz: f32,
    /// Cutoff increase per unit of speed (per metre per second for positions).
    pub beta: f32,
    /// Cutoff of the speed estimate, Hz.
    pub derivative_cutoff_hz: f32,
}

/// The One-Euro filter of one scalar.
#[derive(Debug, Clone, Copy, Default)]
struct OneEuro {
    /// Last filtered value and speed, once started.
    state: Option<(f32, f32)>,
}

fn smoothing(cutoff_hz: f32, dt_s: f32) -> f32 {
    let tau = 1.0 / (2.0 * std::f32::consts::PI * cutoff_hz.max(1e-6));
    1.0 / (1.0 + tau / dt_s)
}

impl OneEuro {
    fn filter(&mut self, x: f32, dt_s: f32, s: &OneEuroSettings) -> f32 {
        let Some((previous, speed)) = self.state else {
            self.state = Some((x, 0.0));
            return x;
        };
        let raw_speed = (x - previous) / dt_s;
        let a = smoothing(s.derivative_cutoff_hz, dt_s);
        let speed = speed + a * (raw_speed - speed);
        let cutoff = s.min_cutoff_hz + s.beta * speed.abs();
        let filtered = previous + smoothing(cutoff, dt_s) * (x - previous);
        self.state = Some((filtered, speed));
        filtered
    }
}

/// One-Euro settings of a mesh stream: the deformation (per vertex, in the
/// head frame) and the rigid head pose (translation, quaternion) apart, since
/// the head moves fast and is well determined by thousands of vertices while
/// per-vertex deformation is where the reconstruction's noise lives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshFilterSettings {
    /// Per-vertex deformation.
    pub shape: OneEuroSettings,
    /// Rigid head pose.
    pub pose: OneEuroSettings,
}

impl Default for MeshFilterSettings {
    /// The choice of docs/eval-temporal.md.
    fn default() -> Self {
        MeshFilterSettings {
            shape: OneEuroSettings {
                min_cutoff_hz: 4.0,
                beta: 20.0,
                derivative_cutoff_hz: 1.0,
            },
            pose: OneEuroSettings {
                min_cutoff_hz: 8.0,
                beta: 80.0,
                derivative_cutoff_hz: 1.0,
            },
        }
    }
}

/// Causal filter of a live mesh stream.
#[derive(Debug, Clone)]
pub struct OneEuroMeshFilter {
    settings: MeshFilterSettings,
    /// The first frame: the head frame the deformation is expressed in.
    reference: Option<Vec<Point3<f32>>>,
    pose: [OneEuro; 7],
    shape: Vec<[OneEuro; 3]>,
}

impl OneEuroMeshFilter {
    /// A filter with `settings`.
    pub fn new(settings: MeshFilterSettings) -> OneEuroMeshFilter {
        OneEuroMeshFilter {
            settings,
            reference: None,
            pose: [OneEuro::default(); 7],
            shape: Vec::new(),
        }
    }

    /// Filters the next frame, `dt_s` after the previous one. A frame with a
    /// different vertex count restarts the filter.
    pub fn filter(&mut self, vertices: &[Point3<f32>], dt_s: f32) -> Vec<Point3<f32>> {
        let dt_s = dt_s.max(1e-4);
        if self
            .reference
            .as_ref()
            .is_none_or(|r| r.len() != vertices.len())
        {
            self.reference = Some(vertices.to_vec());
            self.pose = [OneEuro::default(); 7];
            self.shape = vec![[OneEuro::default(); 3]; vertices.len()];
        }
        let reference = self.reference.as_ref().expect("set above");
        let pose = rigid_pose(reference, vertices);
        let MeshFilterSettings { shape: s, pose: p } = self.settings;
        // The quaternion's sign follows the previous filtered one (q ≡ −q).
        let mut q = pose.rotation.into_inner().coords;
        if let Some((previous, _)) = self.pose[3].state
            && previous * q[3] < 0.0
        {
            q = -q;
        }
        let raw = [
            pose.translation.x,
            pose.translation.y,
            pose.translation.z,
            q[3],
            q[0],
            q[1],
            q[2],
        ];
        let f: Vec<f32> = raw
            .iter()
            .zip(self.pose.iter_mut())
            .map(|(&x, filter)| filter.filter(x, dt_s, &p))
            .collect();
        let filtered_pose = Pose {
            translation: Vector3::new(f[0], f[1], f[2]),
            rotation: UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                f[3], f[4], f[5], f[6],
            )),
        };
        vertices
            .iter()
            .zip(self.shape.iter_mut())
            .map(|(v, filters)| {
                let local = pose.inverse_apply(v);
                let smoothed = Point3::new(
                    filters[0].filter(local.x, dt_s, &s),
                    filters[1].filter(local.y, dt_s, &s),
                    filters[2].filter(local.z, dt_s, &s),
                );
                filtered_pose.apply(&smoothed)
            })
            .collect()
    }
}

/// A temporal filter of the output mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TemporalFilter {
    /// Causal ([`OneEuroMeshFilter`]): live and replay.
    OneEuro(MeshFilterSettings),
    /// Non-causal ([`StreamingSmoother`]): replay only, each mesh comes
    /// out `radius` frame sets later.
    Smoother {
        /// Window ±frames.
        radius: usize,
        /// Gaussian σ, frames.
        sigma_frames: f32,
    },
}

impl TemporalFilter {
    /// The smoother `docs/eval-temporal.md` chose: ±2 frames, σ 1.
    pub const DEFAULT_SMOOTHER: TemporalFilter = TemporalFilter::Smoother {
        radius: 2,
        sigma_frames: 1.0,
    };
}

/// Non-causal smoothing of a whole sequence: every frame becomes the
/// Gaussian-weighted mean (σ = `sigma_frames`, window ±`radius` frames, cut
/// at the ends) of its neighbours, deformation in the head frame and pose
/// (translation, sign-aligned quaternion) separately.
pub fn smooth_sequence(
    frames: &[Vec<Point3<f32>>],
    radius: usize,
    sigma_frames: f32,
) -> Vec<Vec<Point3<f32>>> {
    let mut smoother = StreamingSmoother::new(radius, sigma_frames);
    let mut out: Vec<Vec<Point3<f32>>> = Vec::with_capacity(frames.len());
    for frame in frames {
        out.extend(
            smoother
                .push(frame.clone(), ())
                .into_iter()
                .map(|(f, ())| f),
        );
    }
    out.extend(smoother.finish().into_iter().map(|(f, ())| f));
    out
}

/// [`smooth_sequence`] frame by frame, for a stream: each frame comes out
/// `radius` frames after it went in (with whatever `T` rides along), and
/// [`StreamingSmoother::finish`] releases the last ones.
pub struct StreamingSmoother<T> {
    radius: usize,
    sigma_frames: f32,
    /// The first frame: every pose is measured against it.
    reference: Option<Vec<Point3<f32>>>,
    /// Frames not yet released and the `radius` before them: pose,
    /// deformation in the head frame, payload (taken when released).
    window: std::collections::VecDeque<(Pose, Vec<Point3<f32>>, Option<T>)>,
    /// Index in `window` of the next frame to release.
    next: usize,
}

impl<T> StreamingSmoother<T> {
    /// A smoother over ±`radius` frames with σ `sigma_frames`.
    pub fn new(radius: usize, sigma_frames: f32) -> Self {
        StreamingSmoother {
            radius,
            sigma_frames,
            reference: None,
            window: std::collections::VecDeque::new(),
            next: 0,
        }
    }

    /// Takes the next frame; returns the frames now complete, smoothed.
    pub fn push(&mut self, frame: Vec<Point3<f32>>, payload: T) -> Vec<(Vec<Point3<f32>>, T)> {
        let reference = self.reference.get_or_insert_with(|| frame.clone());
        let pose = rigid_pose(reference, &frame);
        let local = frame.iter().map(|v| pose.inverse_apply(v)).collect();
        self.window.push_back((pose, local, Some(payload)));
        let mut ready = Vec::new();
        while self.next + self.radius < self.window.len() {
            ready.push(self.release());
        }
        ready
    }

    /// Releases the frames still held (their windows cut at the end).
    pub fn finish(mut self) -> Vec<(Vec<Point3<f32>>, T)> {
        let mut ready = Vec::new();
        while self.next < self.window.len() {
            ready.push(self.release());
        }
        ready
    }

    /// Smooths and releases frame `next`, dropping frames no window needs.
    fn release(&mut self) -> (Vec<Point3<f32>>, T) {
        let t = self.next;
        let window = t.saturating_sub(self.radius)..(t + self.radius + 1).min(self.window.len());
        let sigma2 = (self.sigma_frames * self.sigma_frames).max(1e-6);
        let weights: Vec<(usize, f32)> = window
            .map(|s| {
                let d = s as f32 - t as f32;
                (s, (-0.5 * d * d / sigma2).exp())
            })
            .collect();
        let total: f32 = weights.iter().map(|(_, w)| w).sum();
        let anchor = self.window[t].0.rotation.into_inner().coords;
        let mut translation = Vector3::zeros();
        let mut q = nalgebra::Vector4::zeros();
        for &(s, w) in &weights {
            let pose = &self.window[s].0;
            translation += pose.translation * w;
            let qs = pose.rotation.into_inner().coords;
            q += if qs.dot(&anchor) < 0.0 { -qs } else { qs } * w;
        }
        let pose = Pose {
            translation: translation / total,
            rotation: UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q)),
        };
        let smoothed = (0..self.window[t].1.len())
            .map(|v| {
                let mean = weights.iter().fold(Vector3::zeros(), |sum, &(s, w)| {
                    sum + self.window[s].1[v].coords * w
                }) / total;
                pose.apply(&Point3::from(mean))
            })
            .collect();
        let payload = self.window[t]
            .2
            .take()
            .expect("each frame is released once");
        self.next += 1;
        while self.next > self.radius {
            self.window.pop_front();
            self.next -= 1;
        }
        (smoothed, payload)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::rigid::tests::cloud;

    #[test]
    fn the_streaming_smoother_releases_each_frame_radius_frames_later() {
        let face = cloud();
        let mut smoother = StreamingSmoother::new(2, 1.0);
        let mut released = Vec::new();
        for t in 0..7usize {
            let frame: Vec<_> = face
                .iter()
                .map(|p| p + Vector3::new(0.0, 0.0, 0.001 * (t * t) as f32))
                .collect();
            let out = smoother.push(frame, t);
            // Frame t − 2 comes out once frame t is in.
            assert_eq!(
                out.iter().map(|(_, i)| *i).collect::<Vec<_>>(),
                t.checked_sub(2).into_iter().collect::<Vec<_>>()
            );
            released.extend(out);
        }
        let rest = smoother.finish();
        assert_eq!(rest.iter().map(|(_, i)| *i).collect::<Vec<_>>(), vec![5, 6]);
        released.extend(rest);
        // A quadratic motion: the centre of a symmetric window is pulled
        // towards the neighbours' mean, i.e. ahead (up) of the true frame.
        let (frame, t) = &released[3];
        let true_z = face[0].z + 0.001 * (t * t) as f32;
        assert!(frame[0].z > true_z, "{} vs {true_z}", frame[0].z);
    }

    #[test]
    fn one_euro_smooths_jitter_and_follows_a_step() {
        let s = OneEuroSettings {
            min_cutoff_hz: 1.0,
            beta: 20.0,
            derivative_cutoff_hz: 1.0,
        };
        let mut f = OneEuro::default();
        let dt = 1.0 / 30.0;
        // Alternating ±1 mm jitter around 0: attenuated.
        let mut out = Vec::new();
        for i in 0..60 {
            out.push(f.filter(if i % 2 == 0 { 0.001 } else { -0.001 }, dt, &s));
        }
        assert!(out[30..].iter().all(|x| x.abs() < 0.0006), "{out:?}");
        // A 5 cm step is followed within a few frames (speed raises the cutoff).
        let mut g = OneEuro::default();
        g.filter(0.0, dt, &s);
        let after: Vec<f32> = (0..6).map(|_| g.filter(0.05, dt, &s)).collect();
        assert!(after[5] > 0.045, "{after:?}");
    }

    #[test]
    fn filters_leave_a_rigidly_moving_still_face_intact() {
        let face = cloud();
        let frames: Vec<Vec<Point3<f32>>> = (0..30)
            .map(|t| {
                let pose = Pose {
                    rotation: UnitQuaternion::from_euler_angles(0.0, 0.01 * t as f32, 0.0),
                    translation: Vector3::new(0.001 * t as f32, 0.0, 0.0),
                };
                face.iter().map(|p| pose.apply(p)).collect()
            })
            .collect();
        let smoothed = smooth_sequence(&frames, 3, 1.5);
        let mut live = OneEuroMeshFilter::new(MeshFilterSettings::default());
        for (t, frame) in frames.iter().enumerate() {
            let filtered = live.filter(frame, 1.0 / 30.0);
            // The shape is never deformed; the pose lags a little at most.
            let shape_error = rigid_pose(&face, &filtered);
            let aligned: Vec<_> = face.iter().map(|p| shape_error.apply(p)).collect();
            let deformation = aligned
                .iter()
                .zip(&filtered)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0f32, f32::max);
            assert!(deformation < 1e-4, "frame {t}: {deformation}");
            // Away from the ends a linear motion is reproduced by the smoother.
            if (3..27).contains(&t) {
                let error = smoothed[t]
                    .iter()
                    .zip(frame)
                    .map(|(a, b)| (a - b).norm())
                    .fold(0.0f32, f32::max);
                assert!(error < 2e-4, "frame {t}: {error}");
            }
        }
    }
}
