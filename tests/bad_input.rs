//! Bad input gets a clear error naming the file, channel, camera or time, and
//! what is intact is still read: truncated files, damaged chunks, unknown
//! schemas and encodings, missing or broken calibration, images that do not
//! fit their calibration, empty images, duplicate and out-of-order frames,
//! recordings without frame sets, missing model and face-model files.

mod common;

use std::borrow::Cow;
use std::path::Path;
use std::process::Command;
use std::sync::Arc;

use anyhow::{Context, Result};
use tofu_rig::frame::{ImageData, PixelFormat};
use tofu_rig::recording::schemas::CameraCalibration;
use tofu_rig::recording::{
    ChunkCompression, ImageFormat, RecordedMessage, Recording, RecordingOptions, RecordingWriter,
    TimeRange, encode_image,
};
use tofu_rig::rig::Rig;
use tofu_rig::synth::faults::TimingFaults;
use tofu_rig::synth::record::{RecordSpec, record_synthetic};
use tofu_rig::synth::sequence::PerformanceSpec;

/// A short synthetic recording of the 4-camera rig (raw images, LZ4 chunks).
fn synthetic(path: &Path) -> Result<Rig> {
    let rig = Rig::load(&common::rig_config("sparse-4cam.toml"))?;
    let spec = RecordSpec {
        performance: PerformanceSpec {
            fps: 30.0,
            frames: 6,
            seed: 5,
        },
        subject_seed: 2,
        image_format: ImageFormat::Raw,
        faults: TimingFaults::default(),
        noise_sigma: 1.0,
        triggers: true,
        exposure_spread: 0.1,
    };
    record_synthetic(common::face_model(), &rig, &spec, path, |_| {})?;
    Ok(rig)
}

/// (camera, trigger, exposure) of one frame.
type FrameKey = (usize, u64, u64);

/// (camera, trigger, exposure) of every frame, and the read errors.
fn read_frames(recording: &Recording) -> Result<(Vec<FrameKey>, Vec<String>)> {
    let mut frames = Vec::new();
    let mut errors = Vec::new();
    for message in recording.messages(TimeRange::default())? {
        match message {
            Ok(RecordedMessage::Frame(f)) => frames.push((
                f.stamp.camera,
                f.stamp.trigger.unwrap_or(u64::MAX),
                f.stamp.exposure_ns,
            )),
            Ok(RecordedMessage::GroundTruth { .. }) => {}
            Err(e) => errors.push(e.to_string()),
        }
    }
    Ok((frames, errors))
}

fn error_of<T>(result: Result<T, impl std::fmt::Display>) -> String {
    match result {
        Ok(_) => panic!("expected an error"),
        Err(e) => {
            eprintln!("{e}");
            e.to_string()
        }
    }
}

fn tofu(args: &[&str]) -> Result<std::process::Output> {
    Ok(Command::new(env!("CARGO_BIN_EXE_tofu"))
        .current_dir(common::repo_root())
        .args(args)
        .output()?)
}

#[test]
fn a_truncated_recording_reads_what_is_intact() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (path, cut) = (dir.path().join("full.mcap"), dir.path().join("cut.mcap"));
    synthetic(&path)?;
    let (all, errors) = read_frames(&Recording::open(&path, None)?)?;
    assert!(errors.is_empty(), "{errors:?}");
    let bytes = std::fs::read(&path)?;
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5])?;

    let recording = Recording::open(&cut, None)?;
    let truncation = recording.truncation().context("reported as truncated")?;
    eprintln!("{truncation}");
    assert_eq!(truncation.file_bytes, (bytes.len() * 3 / 5) as u64);
    assert!(truncation.intact_bytes <= truncation.file_bytes);
    assert!(truncation.problem.contains("byte"), "{truncation}");
    let (frames, errors) = read_frames(&recording)?;
    assert!(errors.is_empty(), "{errors:?}");
    assert!(!frames.is_empty() && frames.len() < all.len());
    // What is read is the recording's beginning, frame for frame.
    let mut sorted_all = all[..frames.len()].to_vec();
    let mut sorted = frames.clone();
    sorted_all.sort();
    sorted.sort();
    assert_eq!(sorted, sorted_all);

    let out = tofu(&["inspect", cut.to_str().context("path")?])?;
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8(out.stdout)?;
    assert!(text.contains("truncated: no usable summary"), "{text}");

    // Not MCAP at all is still an error naming the file.
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not a recording")?;
    let message = error_of(Recording::open(&junk, None));
    assert!(
        message.contains("junk.mcap") && message.contains("MCAP"),
        "{message}"
    );
    Ok(())
}

#[test]
fn a_damaged_chunk_is_reported_and_the_rest_is_read() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (path, damaged) = (dir.path().join("full.mcap"), dir.path().join("bad.mcap"));
    synthetic(&path)?;
    let (all, _) = read_frames(&Recording::open(&path, None)?)?;
    let mut bytes = std::fs::read(&path)?;
    let middle = bytes.len() / 2;
    for b in &mut bytes[middle..middle + 4096] {
        *b ^= 0x5a;
    }
    std::fs::write(&damaged, &bytes)?;

    let recording = Recording::open(&damaged, None)?;
    let mut after_error = 0;
    let mut errors = Vec::new();
    let mut frames = 0;
    for message in recording.messages(TimeRange::default())? {
        match message {
            Ok(RecordedMessage::Frame(_)) => {
                frames += 1;
                after_error += usize::from(!errors.is_empty());
            }
            Ok(_) => {}
            Err(e) => errors.push(e.to_string()),
        }
    }
    eprintln!("{errors:?}");
    assert!(!errors.is_empty(), "the damage is reported");
    assert!(
        errors
            .iter()
            .all(|e| e.contains("bad.mcap") && e.contains("chunk at byte")),
        "{errors:?}"
    );
    assert!(frames < all.len() && frames >= all.len() - 2 * errors.len());
    assert!(after_error > 0, "reading goes on after the damaged chunk");
    Ok(())
}

/// Rewrites a recording message by message, changing channels with `edit`
/// (which may drop a channel's messages by returning None); the rig
/// attachment is dropped when `keep_rig` is false.
fn rewrite(
    from: &Path,
    to: &Path,
    keep_rig: bool,
    edit: impl Fn(&mcap::Channel<'static>, &[u8]) -> Option<(mcap::Channel<'static>, Vec<u8>)>,
) -> Result<()> {
    let bytes = std::fs::read(from)?;
    let mut writer = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(to)?))?;
    let mut channels: std::collections::HashMap<u16, Arc<mcap::Channel<'static>>> =
        Default::default();
    for message in mcap::MessageStream::new(&bytes)? {
        let message = message?;
        let Some((channel, data)) = edit(&message.channel, &message.data) else {
            continue;
        };
        let channel = channels
            .entry(message.channel.id)
            .or_insert_with(|| Arc::new(channel))
            .clone();
        writer.write(&mcap::Message {
            channel,
            data: Cow::Owned(data),
            ..message
        })?;
    }
    if keep_rig {
        let summary = mcap::Summary::read(&bytes)?.context("summary")?;
        for index in &summary.attachment_indexes {
            let attachment = mcap::read::attachment(&bytes, index)?;
            writer.attach(&attachment)?;
        }
    }
    writer.finish()?;
    Ok(())
}

fn with_schema(channel: &mcap::Channel<'static>, name: &str) -> mcap::Channel<'static> {
    let mut changed = channel.clone();
    if let Some(schema) = &channel.schema {
        changed.schema = Some(Arc::new(mcap::Schema {
            // An id of its own: the writer keeps one schema per id.
            id: schema.id + 1000,
            name: name.to_string(),
            ..(**schema).clone()
        }));
    }
    changed
}

#[test]
fn unknown_schemas_and_encodings_are_named_and_foreign_channels_ignored() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("full.mcap");
    synthetic(&path)?;
    let (all, _) = read_frames(&Recording::open(&path, None)?)?;

    let unknown_schema = |c: &mcap::Channel<'static>| match c.topic.as_str() {
        "/cam02/image" => with_schema(c, "acme.Image"),
        _ => c.clone(),
    };
    let unknown_encoding = |c: &mcap::Channel<'static>| {
        let mut c = c.clone();
        if c.topic == "/cam01/image" {
            c.message_encoding = "cbor".into();
        }
        c
    };
    type ChannelEdit<'a> = &'a dyn Fn(&mcap::Channel<'static>) -> mcap::Channel<'static>;
    let cases: [(&str, ChannelEdit, [&str; 2]); 2] = [
        (
            "schema.mcap",
            &unknown_schema,
            ["/cam02/image", "acme.Image"],
        ),
        ("encoding.mcap", &unknown_encoding, ["/cam01/image", "cbor"]),
    ];
    for (name, edit, parts) in cases {
        let edited = dir.path().join(name);
        rewrite(&path, &edited, true, |c, d| Some((edit(c), d.to_vec())))?;
        let message = error_of(Recording::open(&edited, None));
        for part in [name].iter().chain(&parts) {
            assert!(message.contains(part), "{message}");
        }
    }

    // A channel this program does not know (another tool's) is left alone.
    let foreign = dir.path().join("foreign.mcap");
    rewrite(&path, &foreign, true, |c, d| {
        let mut c = c.clone();
        if c.topic == "/ground_truth/face" {
            c = with_schema(&c, "acme.Audio");
            c.topic = "/audio".into();
        }
        Some((c, d.to_vec()))
    })?;
    let (frames, errors) = read_frames(&Recording::open(&foreign, None)?)?;
    assert!(errors.is_empty(), "{errors:?}");
    assert_eq!(frames.len(), all.len());
    Ok(())
}

#[test]
fn missing_or_broken_calibration_names_the_camera() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("full.mcap");
    synthetic(&path)?;

    // Without the rig attachment the rig comes from the calibration channels.
    let missing = dir.path().join("missing.mcap");
    rewrite(&path, &missing, false, |c, d| {
        (c.topic != "/cam02/calibration").then(|| (c.clone(), d.to_vec()))
    })?;
    let message = error_of(Recording::open(&missing, None));
    assert!(
        message.contains("missing.mcap") && message.contains("cam02"),
        "{message}"
    );

    for (name, value) in [("nan", f64::NAN), ("inf", f64::INFINITY), ("zero", 0.0)] {
        let broken = dir.path().join(format!("{name}.mcap"));
        rewrite(&path, &broken, false, |c, d| {
            let mut data = d.to_vec();
            if c.topic == "/cam01/calibration" {
                use prost::Message;
                let mut calibration = CameraCalibration::decode(d).ok()?;
                calibration.k[0] = value;
                data = calibration.encode_to_vec();
            }
            Some((c.clone(), data))
        })?;
        let message = error_of(Recording::open(&broken, None));
        assert!(
            message.contains(&format!("{name}.mcap")) && message.contains("cam01"),
            "{name}: {message}"
        );
    }
    Ok(())
}

/// A recording written frame by frame: `frames` are (camera, trigger, image).
fn handmade(path: &Path, rig: &Rig, frames: &[(usize, u64, ImageData)]) -> Result<()> {
    const START_NS: u64 = 1_700_000_000_000_000_000;
    let options = RecordingOptions {
        image_format: ImageFormat::Jpeg { quality: 80 },
        chunk_compression: ChunkCompression::Lz4,
        start_time_ns: START_NS,
        sequence_is_trigger: true,
    };
    let mut writer = RecordingWriter::create(path, rig, &options)?;
    let period_ns = (1e9 / rig.fps) as u64;
    for (camera, trigger, image) in frames {
        let exposure_ns = START_NS + trigger * period_ns;
        let name = rig.cameras[*camera].name.clone();
        let encoded = encode_image(options.image_format, name, exposure_ns, image)
            .map_err(anyhow::Error::msg)?;
        writer.write_image(*camera, *trigger as u32, exposure_ns, &encoded)?;
    }
    writer.finish()?;
    Ok(())
}

/// A raw test pattern; `variant` shifts it, as sensor noise makes every real
/// frame differ (a camera repeating its bytes is frozen).
fn grey(width: u32, height: u32, variant: u32) -> ImageData {
    ImageData::Raw {
        width,
        height,
        stride: width * 3,
        format: PixelFormat::Rgb8,
        data: (0..width * height * 3)
            .map(|i| ((i + variant) % 251) as u8)
            .collect(),
    }
}

/// `tofu replay REC --report` beside the recording: the output and the report.
fn replay_with_report(path: &Path) -> Result<(std::process::Output, serde_json::Value)> {
    let report = path.with_extension("json");
    let out = tofu(&[
        "replay",
        path.to_str().context("path")?,
        "--report",
        report.to_str().context("path")?,
    ])?;
    let text = std::fs::read_to_string(&report).with_context(|| format!("{out:?}"))?;
    Ok((out, serde_json::from_str(&text)?))
}

#[test]
fn replay_accounts_for_bad_views_and_sets_exactly() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let rig = Rig::load(&common::rig_config("synthetic-8cam.toml"))?;
    let size = rig.cameras[0].resolution;
    let good = |camera: u32, set: u32| grey(size.width, size.height, 8 * set + camera);
    let mut frames = Vec::new();
    for camera in 0..8 {
        // Set 0: all good. Set 1: cam00 the wrong size. Set 2: every view empty.
        frames.push((camera, 0, good(camera as u32, 0)));
        let wrong = if camera == 0 {
            grey(100, 80, 0)
        } else {
            good(camera as u32, 1)
        };
        frames.push((camera, 1, wrong));
        frames.push((camera, 2, ImageData::Jpeg(Vec::new())));
    }
    // Set 3: one camera only (too few views). Then a second cam03 frame for
    // set 0 and a cam05 frame for set 1 written after later ones.
    frames.push((4, 3, good(4, 3)));
    frames.push((3, 0, good(3, 0)));
    frames.push((5, 1, good(5, 1)));
    let path = dir.path().join("bad-views.mcap");
    handmade(&path, &rig, &frames)?;

    let (out, summary) = replay_with_report(&path)?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{out:?}");
    let n = |v: &serde_json::Value| v.as_u64().unwrap_or(u64::MAX);
    assert_eq!(n(&summary["sets_emitted"]), 3, "{summary}");
    assert_eq!(n(&summary["sets_reconstructed"]), 2, "{summary}");
    let failed = summary["failed"].as_array().context("failed")?;
    assert_eq!(failed.len(), 1);
    let reason = failed[0]["reason"].as_str().unwrap_or_default();
    assert!(
        reason.contains("0 usable views") && reason.contains("camera `cam07`"),
        "{reason}"
    );
    assert_eq!(summary["skipped"].as_array().map(Vec::len), Some(1));
    let left_out = summary["views_left_out"].as_array().context("left out")?;
    assert_eq!(left_out.len(), 1, "{left_out:?}");
    let reason = left_out[0]["reason"].as_str().unwrap_or_default();
    assert!(
        reason.contains("camera `cam00`") && reason.contains("100×80"),
        "{reason}"
    );
    // Frame accounting adds up per camera; the extra frames are counted.
    let mut extra = 0;
    for camera in summary["sync"]["cameras"].as_array().context("cameras")? {
        let parts =
            ["in_sets", "duplicate", "late", "unmatched", "outliers"].map(|k| n(&camera[k]));
        assert_eq!(
            n(&camera["received"]),
            parts.iter().sum::<u64>(),
            "{camera}"
        );
        extra += parts[1] + parts[2];
    }
    assert_eq!(extra, 2, "{summary}");
    assert!(stdout.contains("view left out"), "{stdout}");
    Ok(())
}

#[test]
fn a_recording_without_frame_sets_is_a_clear_error() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let rig = Rig::load(&common::rig_config("synthetic-8cam.toml"))?;
    let size = rig.cameras[0].resolution;
    let frames: Vec<_> = (0..3)
        .map(|t| (2, t, grey(size.width, size.height, t as u32)))
        .collect();
    let path = dir.path().join("one-camera.mcap");
    handmade(&path, &rig, &frames)?;
    let (out, summary) = replay_with_report(&path)?;
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("one-camera.mcap") && stderr.contains("no frame set reconstructed"),
        "{stderr}"
    );
    assert_eq!(summary["skipped"].as_array().map(Vec::len), Some(3));
    Ok(())
}

#[test]
fn missing_files_are_named() -> Result<()> {
    let sample = common::repo_root().join("recordings/sample-8cam.mcap");
    let sample = sample.to_str().context("path")?;
    for (args, named) in [
        (
            vec![
                "replay",
                sample,
                "--model",
                "/nonexistent/model.safetensors",
            ],
            "/nonexistent/model.safetensors",
        ),
        (
            vec!["replay", "/nonexistent/rec.mcap"],
            "/nonexistent/rec.mcap",
        ),
        (
            vec!["live", "--rig", "/nonexistent/rig.toml"],
            "/nonexistent/rig.toml",
        ),
        (
            vec!["eval", "--face-model", "/nonexistent/ict", "--frames", "1"],
            "/nonexistent/ict",
        ),
    ] {
        let out = tofu(&args)?;
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}");
        assert!(stderr.contains(named), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    Ok(())
}
