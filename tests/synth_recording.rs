//! Synthetic MCAP recordings: byte-for-byte determinism, the schemas,
//! channels, timestamps and sequence numbers read back, ground truth equal to
//! the model, and injected timing faults accounted for exactly.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use prost::Message;
use tofu_rig::recording::schemas::{CameraCalibration, CompressedImage, FaceGroundTruth};
use tofu_rig::recording::{GROUND_TRUTH_TOPIC, ImageFormat, RIG_ATTACHMENT, TF_TOPIC};
use tofu_rig::rig::Rig;
use tofu_rig::synth::FaceParams;
use tofu_rig::synth::face_model::FACE_VERTICES;
use tofu_rig::synth::faults::TimingFaults;
use tofu_rig::synth::record::{
    RecordReport, RecordSpec, SYNTHETIC_START_NS, record_synthetic, unpack_bits,
};
use tofu_rig::synth::sequence::PerformanceSpec;

const FRAMES: usize = 4;

fn spec(seed: u64, faults: TimingFaults) -> RecordSpec {
    RecordSpec {
        performance: PerformanceSpec {
            fps: 30.0,
            frames: FRAMES,
            seed,
        },
        subject_seed: 2,
        image_format: ImageFormat::Jpeg { quality: 80 },
        faults,
        noise_sigma: 1.5,
        triggers: true,
        exposure_spread: 0.1,
    }
}

fn record(path: &Path, spec: &RecordSpec) -> Result<(Rig, RecordReport)> {
    let rig = Rig::load(&common::rig_config("sparse-4cam.toml"))?;
    let report = record_synthetic(common::face_model(), &rig, spec, path, |_| {})?;
    Ok((rig, report))
}

/// A message as read back: (sequence, log time, body).
type Recorded = (u32, u64, Vec<u8>);

/// Messages per topic.
fn read_topics(bytes: &[u8]) -> Result<BTreeMap<String, Vec<Recorded>>> {
    let mut topics: BTreeMap<String, Vec<Recorded>> = BTreeMap::new();
    for message in mcap::MessageStream::new(bytes)? {
        let message = message?;
        topics
            .entry(message.channel.topic.clone())
            .or_default()
            .push((
                message.sequence,
                message.log_time,
                message.data.into_owned(),
            ));
    }
    Ok(topics)
}

#[test]
fn same_seed_gives_identical_bytes() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (a, b, c) = (
        dir.path().join("a.mcap"),
        dir.path().join("b.mcap"),
        dir.path().join("c.mcap"),
    );
    record(&a, &spec(1, TimingFaults::default()))?;
    record(&b, &spec(1, TimingFaults::default()))?;
    record(&c, &spec(2, TimingFaults::default()))?;
    let (a, b, c) = (std::fs::read(&a)?, std::fs::read(&b)?, std::fs::read(&c)?);
    let first_difference = a.iter().zip(&b).position(|(x, y)| x != y);
    assert!(
        a.len() == b.len() && first_difference.is_none(),
        "same seed: {} vs {} bytes, first difference at {first_difference:?}",
        a.len(),
        b.len()
    );
    assert!(a != c, "another seed gives another recording");
    Ok(())
}

#[test]
fn recording_reads_back_with_schemas_channels_and_times() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("rec.mcap");
    let (rig, report) = record(&path, &spec(3, TimingFaults::default()))?;
    assert_eq!(report.images, (FRAMES * rig.cameras.len()) as u64);
    let bytes = std::fs::read(&path)?;

    let summary = mcap::Summary::read(&bytes)?.context("summary present")?;
    let mut schema_of: BTreeMap<String, String> = BTreeMap::new();
    for channel in summary.channels.values() {
        let schema = channel
            .schema
            .as_ref()
            .context("every channel has a schema")?;
        assert_eq!(schema.encoding, "protobuf");
        assert_eq!(channel.message_encoding, "protobuf");
        schema_of.insert(channel.topic.clone(), schema.name.clone());
    }
    assert_eq!(schema_of.len(), 2 * rig.cameras.len() + 2);
    for camera in &rig.cameras {
        assert_eq!(
            schema_of[&format!("/{}/image", camera.name)],
            "foxglove.CompressedImage"
        );
        assert_eq!(
            schema_of[&format!("/{}/calibration", camera.name)],
            "foxglove.CameraCalibration"
        );
    }
    assert_eq!(schema_of[TF_TOPIC], "foxglove.FrameTransforms");
    assert_eq!(schema_of[GROUND_TRUTH_TOPIC], "tofu.FaceGroundTruth");

    // The rig travels as an attachment and reads back equal.
    let index = summary
        .attachment_indexes
        .iter()
        .find(|a| a.name == RIG_ATTACHMENT)
        .context("rig attachment")?;
    let attachment = mcap::read::attachment(&bytes, index)?;
    let attached = Rig::from_toml(std::str::from_utf8(&attachment.data)?, "attachment")?;
    assert_eq!(attached, rig);

    let topics = read_topics(&bytes)?;
    let period_ns = 1e9 / 30.0;
    for camera in &rig.cameras {
        let images = &topics[&format!("/{}/image", camera.name)];
        assert_eq!(images.len(), FRAMES);
        for (frame, (sequence, log_time, body)) in images.iter().enumerate() {
            // Hardware trigger: every camera shares the exposure time.
            assert_eq!(*sequence as usize, frame);
            assert_eq!(
                *log_time,
                SYNTHETIC_START_NS + (frame as f64 * period_ns).round() as u64
            );
            let image = CompressedImage::decode(body.as_slice())?;
            assert_eq!(image.format, "jpeg");
            assert_eq!(image.frame_id, camera.name);
            let decoded = image::load_from_memory(&image.data)?;
            assert_eq!(
                (decoded.width(), decoded.height()),
                (camera.resolution.width, camera.resolution.height)
            );
        }
        let calibration = CameraCalibration::decode(
            topics[&format!("/{}/calibration", camera.name)][0]
                .2
                .as_slice(),
        )?;
        assert_eq!(calibration.k[0], camera.intrinsics.fx);
        assert_eq!(calibration.d, camera.distortion.coefficients());
        assert_eq!(calibration.distortion_model, "plumb_bob");
    }
    Ok(())
}

#[test]
fn ground_truth_matches_the_model() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("gt.mcap");
    let (rig, _) = record(&path, &spec(4, TimingFaults::default()))?;
    let topics = read_topics(&std::fs::read(&path)?)?;
    let truths = &topics[GROUND_TRUTH_TOPIC];
    assert_eq!(truths.len(), FRAMES);
    let model = common::face_model();
    for (_, _, body) in truths {
        let truth = FaceGroundTruth::decode(body.as_slice())?;
        let (t, q) = (
            truth.head_translation.unwrap(),
            truth.head_rotation.unwrap(),
        );
        let params = FaceParams {
            identity: truth.identity.clone(),
            expression: truth.expression.clone(),
            gaze_rad: [truth.gaze_rad[0], truth.gaze_rad[1]],
            world_from_head: Isometry3::from_parts(
                Translation3::new(t.x as f32, t.y as f32, t.z as f32),
                UnitQuaternion::new_unchecked(Quaternion::new(
                    q.w as f32, q.x as f32, q.y as f32, q.z as f32,
                )),
            ),
            off_span: None,
        };
        let expected = model.evaluate(&params);
        let recorded = truth.vertices();
        assert_eq!(recorded.len(), FACE_VERTICES.len());
        assert_eq!(truth.vertex_count as usize, FACE_VERTICES.len());
        for (r, e) in recorded.iter().zip(&expected[FACE_VERTICES]) {
            for axis in 0..3 {
                assert!((r[axis] - e[axis]).abs() < 1e-6, "{r:?} vs {e:?}");
            }
        }
        assert_eq!(truth.visibility.len(), rig.cameras.len());
        let seen = unpack_bits(&truth.visibility[1], FACE_VERTICES.len());
        let count = seen.iter().filter(|&&s| s).count();
        assert!(
            count > 1000 && count < FACE_VERTICES.len(),
            "{count} visible in cam01"
        );
    }
    Ok(())
}

#[test]
fn injected_faults_are_counted_exactly() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("faults.mcap");
    let faults = TimingFaults {
        clock_offset_ms: 3.0,
        jitter_ms: 0.5,
        drop_probability: 0.3,
    };
    let (rig, report) = record(&path, &spec(5, faults))?;
    let topics = read_topics(&std::fs::read(&path)?)?;
    let dropped: u64 = report.dropped_per_camera.iter().sum();
    assert_eq!(report.images + dropped, (FRAMES * rig.cameras.len()) as u64);
    let period_ns = 1e9 / 30.0;
    for (index, camera) in rig.cameras.iter().enumerate() {
        let images = topics
            .get(&format!("/{}/image", camera.name))
            .map(Vec::len)
            .unwrap_or(0);
        assert_eq!(
            images as u64 + report.dropped_per_camera[index],
            FRAMES as u64,
            "{}",
            camera.name
        );
        for (sequence, log_time, _) in topics
            .get(&format!("/{}/image", camera.name))
            .into_iter()
            .flatten()
        {
            let trigger = SYNTHETIC_START_NS as f64 + *sequence as f64 * period_ns;
            let shift_ms = (*log_time as f64 - trigger) / 1e6;
            let offset = report.clock_offsets_ms[index];
            assert!(
                (shift_ms - offset).abs() <= 0.5 + 1e-6,
                "{}: shift {shift_ms} ms, offset {offset}",
                camera.name
            );
        }
    }
    Ok(())
}

/// The shipped sample recording is exactly what its documented command writes
/// (recordings/README.md), and reads back with 8 cameras and ground truth.
#[test]
fn shipped_sample_recording_is_current() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let regenerated = dir.path().join("sample-8cam.mcap");
    let rig = common::rig_config("synthetic-8cam.toml");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_tofu"))
        .args(["synth", "record", "--rig"])
        .arg(&rig)
        .args(["--seconds", "2", "--quality", "75", "-o"])
        .arg(&regenerated)
        .env("TOFU_FACE_MODEL", common::face_model_dir())
        .output()?;
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let shipped = std::fs::read(common::repo_root().join("recordings/sample-8cam.mcap"))?;
    let fresh = std::fs::read(&regenerated)?;
    assert!(
        shipped == fresh,
        "recordings/sample-8cam.mcap is stale: regenerate it (recordings/README.md)"
    );
    let topics = read_topics(&shipped)?;
    let cameras = topics.keys().filter(|t| t.ends_with("/image")).count();
    assert_eq!(cameras, 8);
    assert_eq!(topics[GROUND_TRUTH_TOPIC].len(), 60);
    Ok(())
}
