//! Reading recordings back: frames in time order with trigger counters,
//! time-range selection, ground truth, the rig from the attachment or given
//! and checked, and synchronization of what was read.

mod common;

use std::path::Path;

use anyhow::Result;
use tofu_rig::recording::{ImageFormat, RecordedMessage, Recording, RecordingOpenError, TimeRange};
use tofu_rig::rig::Rig;
use tofu_rig::sync::{SyncConfig, SyncEvent, Synchronizer};
use tofu_rig::synth::faults::TimingFaults;
use tofu_rig::synth::record::{RecordSpec, SYNTHETIC_START_NS, record_synthetic};
use tofu_rig::synth::sequence::PerformanceSpec;

const FRAMES: usize = 5;

fn write(path: &Path, faults: TimingFaults, image_format: ImageFormat) -> Result<Rig> {
    let rig = Rig::load(&common::rig_config("sparse-4cam.toml"))?;
    let spec = RecordSpec {
        performance: PerformanceSpec {
            fps: 30.0,
            frames: FRAMES,
            seed: 8,
        },
        subject_seed: 3,
        image_format,
        faults,
        noise_sigma: 1.0,
        triggers: true,
        exposure_spread: 0.1,
    };
    record_synthetic(common::face_model(), &rig, &spec, path, |_| {})?;
    Ok(rig)
}

#[test]
fn frames_come_back_in_order_with_triggers_and_truth() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("r.mcap");
    let rig = write(&path, TimingFaults::default(), ImageFormat::Raw)?;
    let recording = Recording::open(&path, None)?;
    assert_eq!(recording.rig(), &rig, "rig from the attachment");
    assert_eq!(recording.image_counts(), vec![FRAMES as u64; 4]);
    let mut last_time = 0;
    let (mut frames, mut truths) = (0, 0);
    for message in recording.messages(TimeRange::default())? {
        match message? {
            RecordedMessage::Frame(frame) => {
                assert!(frame.stamp.exposure_ns >= last_time);
                last_time = frame.stamp.exposure_ns;
                assert!(frame.stamp.trigger.is_some_and(|t| t < FRAMES as u64));
                let tofu_rig::frame::ImageData::Raw { width, height, .. } = frame.image else {
                    panic!("raw recording gives raw frames");
                };
                assert_eq!((width, height), (640, 480));
                frames += 1;
            }
            RecordedMessage::GroundTruth { truth, .. } => {
                assert_eq!(truth.vertex_count, 9409);
                truths += 1;
            }
        }
    }
    assert_eq!((frames, truths), (4 * FRAMES, FRAMES));
    Ok(())
}

#[test]
fn time_range_selects_frames() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("r.mcap");
    write(
        &path,
        TimingFaults::default(),
        ImageFormat::Jpeg { quality: 70 },
    )?;
    let recording = Recording::open(&path, None)?;
    let period = 1e9 / 30.0;
    let range = TimeRange {
        start_ns: Some(SYNTHETIC_START_NS + (1.5 * period) as u64),
        end_ns: Some(SYNTHETIC_START_NS + (3.5 * period) as u64),
    };
    let triggers: Vec<u64> = recording
        .messages(range)?
        .filter_map(|m| match m {
            Ok(RecordedMessage::Frame(f)) => f.stamp.trigger,
            _ => None,
        })
        .collect();
    assert_eq!(triggers, vec![2, 2, 2, 2, 3, 3, 3, 3]);
    Ok(())
}

#[test]
fn a_given_rig_must_match_the_recording() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("r.mcap");
    let rig = write(
        &path,
        TimingFaults::default(),
        ImageFormat::Jpeg { quality: 70 },
    )?;
    assert!(Recording::open(&path, Some(&rig)).is_ok());

    let mut other = rig.clone();
    other.cameras[2].intrinsics.fx += 5.0;
    let message = Recording::open(&path, Some(&other))
        .err()
        .expect("mismatch")
        .to_string();
    assert!(
        message.contains("r.mcap: camera `cam02`: recorded calibration: intrinsics"),
        "{message}"
    );

    let mut moved = rig.clone();
    moved.cameras[0].camera_from_world.translation.vector.x += 0.01;
    let message = Recording::open(&path, Some(&moved))
        .err()
        .expect("pose mismatch")
        .to_string();
    assert!(
        message.contains(
            "camera `cam00`: recorded pose (/tf): pose differs from the rig's by 10.000 mm"
        ),
        "{message}"
    );

    // A rig camera the recording has no images of: named, the others used.
    let mut renamed = rig.clone();
    renamed.cameras[1].name = "side".into();
    let recording = Recording::open(&path, Some(&renamed))?;
    assert!(
        recording.notes().iter().any(|n| n.contains("`side`")),
        "{:?}",
        recording.notes()
    );
    // Too few cameras with images for the rig's minimum views: refused,
    // naming the first camera without them.
    let mut most_renamed = rig.clone();
    for (i, camera) in most_renamed.cameras.iter_mut().enumerate().skip(1) {
        camera.name = format!("side{i}");
    }
    most_renamed.min_views = 2;
    let error = Recording::open(&path, Some(&most_renamed))
        .err()
        .expect("missing channels");
    assert!(
        matches!(error, RecordingOpenError::RigMismatch { ref camera, .. } if camera == "side1"),
        "{error}"
    );
    Ok(())
}

#[test]
fn not_an_mcap_file_is_a_clear_error() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("notes.mcap");
    std::fs::write(&path, b"these are not the frames you are looking for")?;
    let message = Recording::open(&path, None)
        .err()
        .expect("fails")
        .to_string();
    assert!(
        message.contains("notes.mcap: not a readable MCAP file"),
        "{message}"
    );
    let missing = Recording::open(&dir.path().join("absent.mcap"), None)
        .err()
        .expect("fails")
        .to_string();
    assert!(missing.contains("absent.mcap: cannot read"), "{missing}");
    Ok(())
}

#[test]
fn replayed_faulty_recording_synchronizes_with_exact_counts() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("r.mcap");
    let faults = TimingFaults {
        clock_offset_ms: 0.0,
        jitter_ms: 0.4,
        drop_probability: 0.25,
    };
    let rig = write(&path, faults, ImageFormat::Jpeg { quality: 70 })?;
    let recording = Recording::open(&path, None)?;
    let counts = recording.image_counts();
    let mut sync = Synchronizer::new(SyncConfig::for_rig(&rig));
    let mut events = Vec::new();
    for message in recording.messages(TimeRange::default())? {
        if let RecordedMessage::Frame(frame) = message? {
            events.extend(sync.push(frame.stamp, ()));
        }
    }
    events.extend(sync.finish());
    let report = sync.report();
    let mut sets = 0;
    for event in &events {
        if let SyncEvent::Set(set) = event {
            sets += 1;
            assert!(set.view_count() >= rig.min_views);
        }
    }
    // Each trigger became a set or a skipped set: none merged, none split.
    assert_eq!(events.len(), FRAMES);
    assert_eq!(sets as u64, report.complete_sets + report.incomplete_sets);
    for (camera, c) in report.cameras.iter().enumerate() {
        assert_eq!(c.received, counts[camera]);
        assert_eq!(
            c.received,
            c.in_sets + c.unmatched + c.duplicate + c.late + c.outliers
        );
        assert_eq!(c.in_sets + c.missing, sets as u64);
    }
    Ok(())
}

/// Without trigger counters the synchronizer matches by time: with jitter and
/// clock offsets inside the tolerance, every trigger becomes one set and each
/// camera's missing views are exactly the frames dropped on purpose.
#[test]
fn time_matching_counts_injected_drops_exactly() -> Result<()> {
    use tofu_rig::pipeline::inspect::synchronize_recording;

    let dir = tempfile::tempdir()?;
    let path = dir.path().join("untriggered.mcap");
    let rig = Rig::load(&common::rig_config("sparse-4cam.toml"))?;
    let frames = 12;
    let spec = RecordSpec {
        performance: PerformanceSpec {
            fps: 30.0,
            frames,
            seed: 21,
        },
        subject_seed: 3,
        image_format: ImageFormat::Jpeg { quality: 60 },
        // Worst spread between two cameras: 2 · (0.5 + 1.0) = 3 ms < 4 ms tolerance.
        faults: TimingFaults {
            clock_offset_ms: 0.5,
            jitter_ms: 1.0,
            drop_probability: 0.2,
        },
        noise_sigma: 1.0,
        triggers: false,
        exposure_spread: 0.0,
    };
    let written = record_synthetic(common::face_model(), &rig, &spec, &path, |_| {})?;
    let recording = Recording::open(&path, None)?;
    let result =
        synchronize_recording(&recording, SyncConfig::for_rig(&rig), TimeRange::default())?;
    let report = &result.report;
    assert_eq!(
        report.complete_sets + report.incomplete_sets + report.skipped_sets,
        frames as u64
    );
    for (camera, counts) in report.cameras.iter().enumerate() {
        let dropped = written.dropped_per_camera[camera];
        assert_eq!(counts.received, frames as u64 - dropped);
        assert_eq!(counts.duplicate + counts.late, 0);
        // A skipped set's frames are unmatched; an emitted set lacking the camera is missing.
        assert_eq!(
            counts.missing + (report.skipped_sets - counts.unmatched),
            dropped,
            "camera {camera}"
        );
    }
    assert!(
        written.dropped_per_camera.iter().sum::<u64>() > 0,
        "the seed drops some frames"
    );
    Ok(())
}

/// Copies a recording's messages (not its attachments) into a new file, as a
/// foreign tool would write it.
fn without_attachments(from: &Path, to: &Path) -> Result<()> {
    let bytes = std::fs::read(from)?;
    let mut writer = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(to)?))?;
    for message in mcap::MessageStream::new(&bytes)? {
        writer.write(&message?)?;
    }
    writer.finish()?;
    Ok(())
}

#[test]
fn a_recording_without_rig_gets_one_from_its_calibration() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (path, foreign) = (dir.path().join("r.mcap"), dir.path().join("foreign.mcap"));
    let rig = write(
        &path,
        TimingFaults::default(),
        ImageFormat::Jpeg { quality: 70 },
    )?;
    without_attachments(&path, &foreign)?;
    let recording = Recording::open(&foreign, None)?;
    let rebuilt = recording.rig();
    assert_eq!(rebuilt.name, "foreign");
    assert_eq!(rebuilt.cameras.len(), rig.cameras.len());
    for (a, b) in rig.cameras.iter().zip(&rebuilt.cameras) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.intrinsics, b.intrinsics);
        assert_eq!(a.distortion, b.distortion);
        let delta = a.camera_from_world.inverse() * b.camera_from_world;
        assert!(delta.translation.vector.norm() < 1e-9 && delta.rotation.angle() < 1e-9);
    }
    // 5 frames at 30 fps: the frame rate comes back from the image times.
    assert!((rebuilt.fps - 30.0).abs() < 0.5, "fps {}", rebuilt.fps);
    Ok(())
}

#[test]
fn a_recording_in_memory_reads_as_its_file_does() -> Result<()> {
    let path = common::repo_root().join("recordings/sample-8cam.mcap");
    let from_file = Recording::open(&path, None)?;
    let bytes = std::fs::read(&path)?;
    let from_bytes = Recording::from_bytes(bytes.clone(), "sample-8cam.mcap", None)?;
    assert_eq!(from_bytes.rig(), from_file.rig());
    assert_eq!(from_bytes.image_counts(), from_file.image_counts());
    assert_eq!(from_bytes.path(), "sample-8cam.mcap");
    let stamps = |recording: &Recording| -> Result<Vec<(usize, u64)>> {
        let mut stamps = Vec::new();
        for message in recording.messages(TimeRange::default())? {
            if let RecordedMessage::Frame(frame) = message? {
                stamps.push((frame.stamp.camera, frame.stamp.exposure_ns));
            }
        }
        Ok(stamps)
    };
    assert_eq!(stamps(&from_bytes)?, stamps(&from_file)?);
    // Bytes cut short are salvaged the same way as a cut file.
    let cut = &bytes[..bytes.len() / 2];
    let truncated = Recording::from_bytes(cut, "half.mcap", None)?;
    assert!(truncated.truncation().is_some());
    Ok(())
}
