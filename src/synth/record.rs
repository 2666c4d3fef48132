//! Synthetic recordings: a performance rendered from every camera of a rig and
//! written as an MCAP recording with exact ground truth, optionally with the
//! timing faults a synchronizer must handle (per-camera clock offsets,
//! timestamp jitter, dropped frames). Deterministic in the seeds.

use std::path::Path;

use rayon::prelude::*;

use super::Subject;
use super::face_model::{FACE_VERTICES, FaceModel};
use super::faults::{FaultInjector, TimingFaults};
use super::render::{Exposure, Lighting, render_frame, vertex_visibility};
use super::sequence::{PerformanceSpec, performance};
use crate::frame::{ImageData, PixelFormat};
use crate::recording::schemas::{FaceGroundTruth, Quaternion, Timestamp, Vector3};
use crate::recording::{
    ChunkCompression, ImageFormat, RecordingOptions, RecordingWriteError, RecordingWriter,
    WORLD_FRAME, encode_image,
};
use crate::rig::Rig;

/// 2026-01-01T00:00:00Z: the fixed start of synthetic recordings, so that
/// the same seeds give the same bytes.
pub const SYNTHETIC_START_NS: u64 = 1_767_225_600_000_000_000;

/// A vertex counts as visible in a view within this depth of the z-buffer.
const VISIBILITY_TOLERANCE_M: f32 = 0.002;

/// What to record.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSpec {
    /// The performance (frame rate, length, motion seed).
    pub performance: PerformanceSpec,
    /// Seed of the subject (identity and appearance).
    pub subject_seed: u64,
    /// How images are stored.
    pub image_format: ImageFormat,
    /// Injected timing faults (none by default: a hardware-triggered rig).
    pub faults: TimingFaults,
    /// Sensor noise, 8-bit units.
    pub noise_sigma: f32,
    /// Store trigger counters as image sequence numbers (a hardware-triggered
    /// rig); without, frames can only be matched by time.
    pub triggers: bool,
    /// Per-camera exposure gains are drawn from 1 ± this (cameras of a real
    /// rig never match exactly); 0 gives every camera gain 1.
    pub exposure_spread: f32,
}

/// What a synthetic recording holds.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RecordReport {
    /// Frames (triggers) rendered.
    pub frames: usize,
    /// Images written.
    pub images: u64,
    /// Images dropped by the injected faults, per camera (rig order).
    pub dropped_per_camera: Vec<u64>,
    /// The per-camera clock offsets applied, ms.
    pub clock_offsets_ms: Vec<f64>,
}

/// Renders `spec`'s performance from every camera of `rig` and writes it to
/// `path`. `on_frame` is called after each frame (for progress).
pub fn record_synthetic(
    model: &FaceModel,
    rig: &Rig,
    spec: &RecordSpec,
    path: &Path,
    mut on_frame: impl FnMut(usize),
) -> Result<RecordReport, RecordingWriteError> {
    let subject = Subject::sample(model, spec.subject_seed);
    let frames = performance(model, &subject, &spec.performance);
    let mut faults = FaultInjector::new(spec.faults, rig.cameras.len(), spec.performance.seed);
    let mut writer = RecordingWriter::create(
        path,
        rig,
        &RecordingOptions {
            image_format: spec.image_format,
            chunk_compression: ChunkCompression::Zstd,
            start_time_ns: SYNTHETIC_START_NS,
            sequence_is_trigger: spec.triggers,
        },
    )?;
    let mut report = RecordReport {
        frames: frames.len(),
        dropped_per_camera: vec![0; rig.cameras.len()],
        clock_offsets_ms: faults.clock_offsets_ms().to_vec(),
        ..RecordReport::default()
    };
    let gains = camera_gains(rig.cameras.len(), spec.exposure_spread, spec.subject_seed);
    let period_ns = 1e9 / spec.performance.fps;
    for (frame, params) in frames.iter().enumerate() {
        let trigger_ns = SYNTHETIC_START_NS + (frame as f64 * period_ns).round() as u64;
        let exposures: Vec<Exposure> = (0..rig.cameras.len())
            .map(|camera| Exposure {
                gain: gains[camera],
                noise_sigma: spec.noise_sigma,
                ..Exposure::for_frame(spec.performance.seed, frame as u64, camera as u64)
            })
            .collect();
        let (vertices, views) = render_frame(
            model,
            &subject.appearance,
            params,
            &rig.cameras,
            &Lighting::default(),
            &exposures,
        );
        let timing = faults.trigger(trigger_ns);
        let format = writer.image_format();
        let encoded = views
            .par_iter()
            .zip(&rig.cameras)
            .zip(&timing)
            .map(|((view, camera), &(timestamp_ns, _))| {
                let (width, height) = view.image.dimensions();
                let raw = ImageData::Raw {
                    width,
                    height,
                    stride: width * 3,
                    format: PixelFormat::Rgb8,
                    data: view.image.as_raw().clone(),
                };
                encode_image(format, camera.name.clone(), timestamp_ns, &raw)
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|message| RecordingWriteError::Io {
                path: path.display().to_string(),
                message,
            })?;
        for (camera, image) in encoded.iter().enumerate() {
            let (timestamp_ns, dropped) = timing[camera];
            if dropped {
                report.dropped_per_camera[camera] += 1;
            } else {
                let sequence = if spec.triggers { frame as u32 } else { 0 };
                writer.write_image(camera, sequence, timestamp_ns, image)?;
                report.images += 1;
            }
        }
        let visibility = rig
            .cameras
            .iter()
            .zip(&views)
            .map(|(camera, view)| {
                pack_bits(&vertex_visibility(
                    view,
                    camera,
                    &vertices,
                    FACE_VERTICES,
                    VISIBILITY_TOLERANCE_M,
                ))
            })
            .collect();
        let head = params.world_from_head;
        let truth = FaceGroundTruth {
            timestamp: Some(Timestamp::from_nanos(trigger_ns)),
            frame_id: WORLD_FRAME.into(),
            vertex_count: FACE_VERTICES.len() as u32,
            vertices_f32le: vertices[FACE_VERTICES]
                .iter()
                .flat_map(|v| [v.x, v.y, v.z])
                .flat_map(f32::to_le_bytes)
                .collect(),
            identity: params.identity.clone(),
            expression: params.expression.clone(),
            gaze_rad: params.gaze_rad.to_vec(),
            head_translation: Some(Vector3 {
                x: head.translation.x as f64,
                y: head.translation.y as f64,
                z: head.translation.z as f64,
            }),
            head_rotation: Some(Quaternion {
                x: head.rotation.i as f64,
                y: head.rotation.j as f64,
                z: head.rotation.k as f64,
                w: head.rotation.w as f64,
            }),
            visibility,
        };
        writer.write_ground_truth(frame as u32, trigger_ns, &truth)?;
        on_frame(frame);
    }
    writer.finish()?;
    Ok(report)
}

/// Per-camera exposure gains 1 ± `spread`, fixed for a rig and seed.
fn camera_gains(cameras: usize, spread: f32, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6a1e);
    (0..cameras)
        .map(|_| {
            if spread > 0.0 {
                1.0 + rng.random_range(-spread..=spread)
            } else {
                1.0
            }
        })
        .collect()
}

/// One bit per flag, least significant bit first.
pub fn pack_bits(flags: &[bool]) -> Vec<u8> {
    flags
        .chunks(8)
        .map(|chunk| {
            chunk
                .iter()
                .enumerate()
                .fold(0u8, |byte, (i, &f)| byte | ((f as u8) << i))
        })
        .collect()
}

/// Inverse of [`pack_bits`] for `count` flags.
pub fn unpack_bits(bytes: &[u8], count: usize) -> Vec<bool> {
    (0..count)
        .map(|i| bytes.get(i / 8).is_some_and(|b| b >> (i % 8) & 1 == 1))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bits_round_trip() {
        let flags = [
            true, false, true, true, false, false, false, true, true, false,
        ];
        let packed = pack_bits(&flags);
        assert_eq!(packed, vec![0b1000_1101, 0b01]);
        assert_eq!(unpack_bits(&packed, flags.len()), flags);
    }
}
