//! Hostile and careless input that must not cost a take: the shipped sample
//! recording rewritten with one camera's clock or trigger counter broken, as
//! a capture rig breaks them. A careful person would still match every frame
//! set; so must the synchronizer (`tofu inspect`, `tofu replay`).

mod common;

use std::path::Path;

use anyhow::{Context, Result};
use tofu_rig::frame::ImageData;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::pipeline::inspect::synchronize_recording;
use tofu_rig::pipeline::replay::{ReplaySettings, ReplaySummary, replay};
use tofu_rig::recording::{
    ChunkCompression, ImageFormat, RecordedMessage, Recording, RecordingOptions, RecordingWriter,
    TimeRange, encode_image,
};
use tofu_rig::sync::SyncConfig;

/// Trigger and exposure of one frame.
type Stamp = (u64, u64);

/// The sample recording rewritten to `path` with `fault` applied to every
/// frame's (camera, trigger, exposure); JPEGs pass through unchanged.
fn rewritten(path: &Path, fault: impl Fn(usize, Stamp) -> Stamp) -> Result<Recording> {
    rewritten_with(path, fault, |_, _, image| image)
}

/// The sample rewritten with `fault` on the stamps and `damage` on each
/// (camera, trigger, image).
fn rewritten_with(
    path: &Path,
    fault: impl Fn(usize, Stamp) -> Stamp,
    damage: impl Fn(usize, u64, ImageData) -> ImageData,
) -> Result<Recording> {
    let sample = Recording::open(
        &common::repo_root().join("recordings/sample-8cam.mcap"),
        None,
    )?;
    let mut writer = writer_like(path, &sample)?;
    for message in sample.messages(TimeRange::default())? {
        let frame = match message? {
            RecordedMessage::Frame(frame) => frame,
            RecordedMessage::GroundTruth {
                trigger,
                exposure_ns,
                truth,
            } => {
                writer.write_ground_truth(trigger, exposure_ns, &truth)?;
                continue;
            }
        };
        let camera = frame.stamp.camera;
        let trigger = frame.stamp.trigger.context("the sample has triggers")?;
        let (trigger, exposure_ns) = fault(camera, (trigger, frame.stamp.exposure_ns));
        let damaged = damage(camera, trigger, frame.image);
        write_frame(
            &mut writer,
            sample.rig(),
            camera,
            (trigger, exposure_ns),
            &damaged,
        )?;
    }
    writer.finish()?;
    Ok(Recording::open(path, None)?)
}

/// JPEGs pass through the writers of these tests unchanged.
const FORMAT: ImageFormat = ImageFormat::Jpeg { quality: 95 };

/// A writer at `path` for a recording of `sample`'s rig and start time.
fn writer_like(path: &Path, sample: &Recording) -> Result<RecordingWriter> {
    let (start_ns, _) = sample.time_span_ns().context("time span")?;
    Ok(RecordingWriter::create(
        path,
        sample.rig(),
        &RecordingOptions {
            image_format: FORMAT,
            chunk_compression: ChunkCompression::None,
            start_time_ns: start_ns,
            sequence_is_trigger: true,
        },
    )?)
}

/// One frame of `camera` written with its (trigger, exposure).
fn write_frame(
    writer: &mut RecordingWriter,
    rig: &tofu_rig::rig::Rig,
    camera: usize,
    (trigger, exposure_ns): Stamp,
    image: &ImageData,
) -> Result<()> {
    let name = rig.cameras[camera].name.clone();
    let encoded = encode_image(FORMAT, name, exposure_ns, image).map_err(anyhow::Error::msg)?;
    Ok(writer.write_image(camera, trigger as u32, exposure_ns, &encoded)?)
}

/// Emitted sets with all 8 views, emitted sets, skipped sets.
fn synchronized(recording: &Recording) -> Result<(u64, u64, u64)> {
    let config = SyncConfig::for_rig(recording.rig());
    let result = synchronize_recording(recording, config, TimeRange::default())?;
    let report = result.report;
    for c in &report.cameras {
        assert_eq!(
            c.received,
            c.in_sets + c.duplicate + c.late + c.unmatched + c.outliers,
            "{c:?}"
        );
    }
    Ok((
        report.complete_sets,
        report.complete_sets + report.incomplete_sets,
        report.skipped_sets,
    ))
}

const HOUR_NS: u64 = 3_600_000_000_000;
const MS_NS: i64 = 1_000_000;

#[test]
fn one_stamp_hours_ahead_loses_no_set() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let recording = rewritten(&dir.path().join("ahead.mcap"), |camera, (trigger, t)| {
        if camera == 3 && trigger == 5 {
            (trigger, t + 10 * HOUR_NS)
        } else {
            (trigger, t)
        }
    })?;
    let (complete, emitted, skipped) = synchronized(&recording)?;
    // The frame is logged 10 h after the rest: its set goes on with 7 views.
    assert_eq!((emitted, skipped), (60, 0));
    assert_eq!(complete, 59);
    Ok(())
}

#[test]
fn a_camera_skewed_by_400_ms_loses_no_set() -> Result<()> {
    for skew_ms in [400i64, -400] {
        let dir = tempfile::tempdir()?;
        let recording = rewritten(
            &dir.path().join("skew.mcap"),
            |camera, (trigger, t)| match camera {
                6 => (trigger, t.saturating_add_signed(skew_ms * MS_NS)),
                _ => (trigger, t),
            },
        )?;
        let (complete, emitted, skipped) = synchronized(&recording)?;
        assert_eq!(
            (complete, emitted, skipped),
            (60, 60, 0),
            "skew {skew_ms} ms"
        );
        let config = SyncConfig::for_rig(recording.rig());
        let report = synchronize_recording(&recording, config, TimeRange::default())?.report;
        let offset = report.clocks[6].offset_ms.context("offset estimated")?;
        assert!((offset - skew_ms as f64).abs() < 1.0, "{offset} ms");
    }
    Ok(())
}

#[test]
fn trigger_counters_that_reset_or_stick_lose_no_set() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let reset = rewritten(
        &dir.path().join("reset.mcap"),
        |camera, (trigger, t)| match camera {
            2 if trigger >= 30 => (trigger - 30, t),
            _ => (trigger, t),
        },
    )?;
    assert_eq!(synchronized(&reset)?, (60, 60, 0), "counter reset at 30");
    let stuck = rewritten(
        &dir.path().join("stuck.mcap"),
        |camera, (trigger, t)| match camera {
            4 => (0, t),
            _ => (trigger, t),
        },
    )?;
    assert_eq!(synchronized(&stuck)?, (60, 60, 0), "counter stuck at 0");
    Ok(())
}

/// The first `sets` frame sets of `recording` replayed with the shipped model
/// without its surface refinement (faster; what is measured here is which
/// views are used).
fn replayed(recording: &Recording, sets: u64) -> Result<ReplaySummary> {
    let bundle = ModelBundle::load(
        &common::repo_root().join("models/tofu-lite.safetensors"),
        &candle_core::Device::Cpu,
    )?
    .without_surface_refinement();
    let settings = ReplaySettings {
        max_sets: Some(sets),
        queue: 1,
        ..ReplaySettings::default()
    };
    replay(recording, &bundle, &settings, &|_| {})
}

/// A black JPEG of the sample's size.
fn black_jpeg(like: &ImageData) -> Result<ImageData> {
    let (width, height) = like.dimensions()?;
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
        .encode_image(&image::RgbImage::new(width, height))?;
    Ok(ImageData::Jpeg(bytes))
}

#[test]
fn black_truncated_and_frozen_views_are_left_out_with_their_reason() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let first_cam5 = std::sync::Mutex::new(None::<ImageData>);
    let recording = rewritten_with(
        &dir.path().join("views.mcap"),
        |_, stamp| stamp,
        |camera, _, image| match (camera, &image) {
            (1, _) => black_jpeg(&image).expect("black JPEG"),
            (3, ImageData::Jpeg(bytes)) => ImageData::Jpeg(bytes[..bytes.len() / 2].to_vec()),
            (5, _) => {
                // Camera 5 sends its first frame again and again.
                let mut first = first_cam5.lock().unwrap();
                first.get_or_insert(image).clone()
            }
            _ => image,
        },
    )?;
    let summary = replayed(&recording, 2)?;
    assert_eq!(summary.sets_reconstructed, 2, "{:?}", summary.failed);
    let reasons: Vec<&str> = summary
        .views_left_out
        .iter()
        .map(|l| l.reason.as_str())
        .collect();
    let has = |camera: &str, what: &str| {
        reasons
            .iter()
            .any(|r| r.contains(&format!("camera `{camera}`")) && r.contains(what))
    };
    assert!(has("cam01", "black"), "{reasons:?}");
    assert!(has("cam03", "cannot decode JPEG"), "{reasons:?}");
    assert!(has("cam05", "frame set 0"), "{reasons:?}");
    assert!(summary.median_v2v_mm.is_some());
    Ok(())
}

/// `jpeg` with 40 bytes a third into its entropy-coded data replaced by
/// pseudo-random ones other than 0xFF (no marker appears, so the damage is
/// not seen by the decoder's structure checks).
fn scrambled_entropy(jpeg: &[u8], seed: u64) -> Vec<u8> {
    let start_of_scan = jpeg
        .windows(2)
        .position(|w| w == [0xFF, 0xDA])
        .expect("a JPEG has a scan");
    let header = u16::from_be_bytes([jpeg[start_of_scan + 2], jpeg[start_of_scan + 3]]) as usize;
    let entropy = start_of_scan + 2 + header;
    let at = entropy + (jpeg.len() - 2 - entropy) / 3;
    let mut damaged = jpeg.to_vec();
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    for byte in &mut damaged[at..at + 40] {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        *byte = (state % 255) as u8;
    }
    damaged
}

#[test]
fn a_jpeg_whose_entropy_data_is_scrambled_but_decodes_is_left_out_as_disagreeing() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let recording = rewritten_with(
        &dir.path().join("scrambled.mcap"),
        |_, stamp| stamp,
        |camera, trigger, image| match (camera, &image) {
            (3, ImageData::Jpeg(bytes)) => ImageData::Jpeg(scrambled_entropy(bytes, trigger + 1)),
            _ => image,
        },
    )?;
    let summary = replayed(&recording, 2)?;
    assert_eq!(summary.sets_reconstructed, 2, "{:?}", summary.failed);
    let left_out: Vec<(&str, u64)> = summary
        .views_left_out
        .iter()
        .map(|l| (l.reason.as_str(), l.sets))
        .collect();
    assert!(
        left_out
            .iter()
            .all(|(reason, _)| reason.contains("camera `cam03`")),
        "only the damaged camera is left out: {left_out:?}"
    );
    let disagreeing: u64 = left_out
        .iter()
        .filter(|(reason, _)| reason.contains("disagrees with the other views"))
        .map(|(_, sets)| sets)
        .sum();
    // Damage that lands where the face is not may leave a view that is
    // still right; the mesh is what must not be wrong.
    assert!(
        disagreeing >= 1,
        "the damage decodes and is still found: {left_out:?}"
    );
    // Seven good views make nearly the mesh that eight do.
    let sample = Recording::open(
        &common::repo_root().join("recordings/sample-8cam.mcap"),
        None,
    )?;
    let clean = replayed(&sample, 2)?
        .median_v2v_mm
        .context("ground truth")?;
    let v2v = summary
        .median_v2v_mm
        .context("the sample has ground truth")?;
    assert!(
        v2v < clean + 0.3,
        "median v2v {v2v} mm, undamaged {clean} mm"
    );
    Ok(())
}

fn tofu() -> std::process::Command {
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_tofu"));
    command.current_dir(common::repo_root());
    command
}

const SAMPLE: &str = "recordings/sample-8cam.mcap";

#[test]
fn outputs_that_cannot_be_written_fail_before_the_first_set() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let file = dir.path().join("a-file");
    std::fs::write(&file, "not a folder")?;
    let under_file = file.join("objs");
    let missing_dir = dir.path().join("missing").join("report.json");
    for (flag, path, expect) in [
        ("--out", &under_file, "a-file"),
        ("--report", &missing_dir, "does not exist"),
        (
            "--rrd",
            &dir.path().join("missing").join("x.rrd"),
            "does not exist",
        ),
        ("--usd", &dir.path().to_path_buf(), "is a folder"),
    ] {
        let started = std::time::Instant::now();
        let out = tofu()
            .args(["replay", SAMPLE, "--max-sets", "1", flag])
            .arg(path)
            .output()?;
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flag}: {stderr}");
        assert!(stderr.contains(expect), "{flag}: {stderr}");
        // Refused at the start: no frame set was reconstructed first.
        assert!(
            started.elapsed() < std::time::Duration::from_secs(4),
            "{flag} took {:?}",
            started.elapsed()
        );
    }
    Ok(())
}

/// Waits until `path` exists (a replay's first output), at most a minute.
fn wait_for(path: &Path) -> Result<()> {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while !path.exists() {
        anyhow::ensure!(
            std::time::Instant::now() < deadline,
            "{} never appeared",
            path.display()
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    Ok(())
}

#[test]
fn sigint_during_replay_finishes_the_sets_in_flight_and_writes_everything() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (objs, report, rrd) = (
        dir.path().join("objs"),
        dir.path().join("replay.json"),
        dir.path().join("replay.rrd"),
    );
    std::fs::write(&rrd, "the previous run's log")?;
    let child = tofu()
        .args([
            "replay",
            SAMPLE,
            "--no-surface-sweep",
            "--queue",
            "1",
            "--out",
        ])
        .arg(&objs)
        .arg("--report")
        .arg(&report)
        .arg("--rrd")
        .arg(&rrd)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()?;
    wait_for(&objs.join("frame_000000.obj"))?;
    // SAFETY: signalling our own child process.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
    let out = child.wait_with_output()?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("stopped by a signal"), "{stdout}");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report)?)?;
    assert_eq!(summary["interrupted"], true);
    let reconstructed = summary["sets_reconstructed"].as_u64().context("count")?;
    assert!((1..60).contains(&reconstructed), "{reconstructed}");
    // Every emitted set is accounted for; those queued behind the one being
    // reconstructed failed as interrupted instead of keeping the user waiting.
    let emitted = summary["sets_emitted"].as_u64().context("emitted")?;
    let failed = summary["failed"].as_array().context("failed")?;
    assert_eq!(emitted, reconstructed + failed.len() as u64, "{summary}");
    assert!(
        failed.iter().all(|f| f["reason"]
            .as_str()
            .is_some_and(|r| r.contains("interrupted"))),
        "{summary}"
    );
    // Every reconstructed set is written, whole; the .rrd replaced the old one.
    let objs_written = std::fs::read_dir(&objs)?
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "obj"))
        })
        .count();
    assert_eq!(objs_written as u64, reconstructed);
    let log = std::fs::read(&rrd)?;
    assert!(
        log.starts_with(b"RRF") || log.len() > 1000,
        "{} bytes",
        log.len()
    );
    assert!(!dir.path().join(".replay.rrd.partial").exists());
    Ok(())
}

#[test]
fn a_sink_that_fails_mid_run_keeps_the_summary_and_names_its_path() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (objs, report) = (dir.path().join("objs"), dir.path().join("replay.json"));
    let child = tofu()
        .args([
            "replay",
            SAMPLE,
            "--no-surface-sweep",
            "--max-sets",
            "6",
            "--out",
        ])
        .arg(&objs)
        .arg("--report")
        .arg(&report)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()?;
    wait_for(&objs.join("frame_000000.obj"))?;
    // The output folder vanishes under the run (a disk unmounted, a folder
    // removed by someone else).
    std::fs::remove_dir_all(&objs)?;
    let out = child.wait_with_output()?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("frame_0000"), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report)?)?;
    let emitted = summary["sets_emitted"].as_u64().context("emitted")?;
    let reconstructed = summary["sets_reconstructed"]
        .as_u64()
        .context("reconstructed")?;
    let failed = summary["failed"].as_array().context("failed")?;
    assert!(reconstructed >= 1);
    assert_eq!(emitted, reconstructed + failed.len() as u64, "{summary}");
    assert!(
        failed.iter().any(|f| f["reason"]
            .as_str()
            .is_some_and(|r| r.contains("not written"))),
        "{summary}"
    );
    assert!(summary["sink_failure"].is_string());
    Ok(())
}

/// The sample's bytes with `damage` done to them, written to `path`.
fn damaged_copy(path: &Path, damage: impl FnOnce(&mut Vec<u8>, &mcap::Summary)) -> Result<()> {
    let mut bytes = std::fs::read(common::repo_root().join(SAMPLE))?;
    let summary = mcap::Summary::read(&bytes)?.context("the sample has a summary")?;
    damage(&mut bytes, &summary);
    std::fs::write(path, bytes)?;
    Ok(())
}

#[test]
fn a_bit_flip_in_the_rig_attachment_falls_back_to_the_calibration_or_the_given_rig() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("flipped.mcap");
    damaged_copy(&path, |bytes, summary| {
        let rig = summary
            .attachment_indexes
            .iter()
            .find(|a| a.name == "rig.toml")
            .expect("rig attachment");
        bytes[(rig.offset + rig.length / 2) as usize] ^= 0x10;
    })?;
    let recording = Recording::open(&path, None)?;
    assert!(
        recording
            .notes()
            .iter()
            .any(|n| n.contains("rig.toml") && n.contains("calibration")),
        "{:?}",
        recording.notes()
    );
    assert_eq!(recording.rig().cameras.len(), 8);
    assert_eq!(synchronized(&recording)?, (60, 60, 0));
    let given = tofu_rig::rig::Rig::load(&common::rig_config("synthetic-8cam.toml"))?;
    let with_rig = Recording::open(&path, Some(&given))?;
    assert!(with_rig.notes().is_empty(), "{:?}", with_rig.notes());
    Ok(())
}

#[test]
fn a_chunk_whose_crc_alone_is_wrong_is_read_and_reported() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("crc.mcap");
    damaged_copy(&path, |bytes, summary| {
        let chunk = &summary.chunk_indexes[1];
        // Opcode, record length, start and end time, uncompressed size: the
        // CRC follows.
        let crc = chunk.chunk_start_offset as usize + 1 + 8 + 8 + 8 + 8;
        bytes[crc] ^= 0xFF;
    })?;
    let recording = Recording::open(&path, None)?;
    let (mut frames, mut notes) = (0, Vec::new());
    for message in recording.messages(TimeRange::default())? {
        match message {
            Ok(RecordedMessage::Frame(_)) => frames += 1,
            Ok(_) => {}
            Err(e) => notes.push(e.to_string()),
        }
    }
    assert_eq!(frames, 480, "{notes:?}");
    assert_eq!(notes.len(), 1, "{notes:?}");
    assert!(notes[0].contains("read although"), "{notes:?}");
    Ok(())
}

#[test]
fn a_rig_camera_without_images_leaves_the_others_in_use() -> Result<()> {
    let sample = common::repo_root().join(SAMPLE);
    let mut rig = Recording::open(&sample, None)?.rig().clone();
    let mut extra = rig.cameras[7].clone();
    extra.name = "cam08".into();
    rig.cameras.push(extra);
    let recording = Recording::open(&sample, Some(&rig))?;
    assert!(
        recording.notes().iter().any(|n| n.contains("cam08")),
        "{:?}",
        recording.notes()
    );
    let (complete, emitted, skipped) = synchronized(&recording)?;
    assert_eq!((complete, emitted, skipped), (0, 60, 0));
    Ok(())
}

#[test]
fn sizes_that_files_control_are_bounded_before_anything_is_allocated() -> Result<()> {
    use tofu_rig::rig::Rig;
    let shipped = std::fs::read_to_string(common::rig_config("synthetic-8cam.toml"))?;
    let block_at = shipped.find("[[camera]]").context("a camera block")?;
    let (head, cameras) = shipped.split_at(block_at);
    let first_block_end = cameras[1..]
        .find("[[camera]]")
        .map_or(cameras.len(), |i| i + 1);
    let block = &cameras[..first_block_end];
    // 600 cameras: refused by count (parsing them is cheap; building is not).
    let many: String = (0..600)
        .map(|i| block.replacen("name = \"cam00\"", &format!("name = \"c{i}\""), 1))
        .collect();
    let error = Rig::from_toml(&format!("{head}{many}"), "many.toml")
        .err()
        .context("600 cameras refused")?
        .to_string();
    assert!(error.contains("at most 512"), "{error}");
    // A description far larger than any rig: refused unparsed.
    let huge = format!("{head}{}", block.repeat(20_000));
    let started = std::time::Instant::now();
    let error = Rig::from_toml(&huge, "huge.toml")
        .err()
        .context("refused")?
        .to_string();
    assert!(error.contains("bytes"), "{error}");
    assert!(started.elapsed() < std::time::Duration::from_secs(1));
    // An absurd frame rate gets a message about the frame rate.
    let fast = shipped.replacen("fps = 30.0", "fps = 1e300", 1);
    let error = Rig::from_toml(&fast, "fast.toml")
        .err()
        .context("refused")?
        .to_string();
    assert!(error.contains("fps") && error.contains("10000"), "{error}");
    // Calibration text nested thousands deep: refused before the parser walks it.
    let nested = format!("{}{}", "[".repeat(5000), "]".repeat(5000));
    let started = std::time::Instant::now();
    let unit = tofu_rig::rig::import::LengthUnit::Metre;
    let error = tofu_rig::rig::import::camera_from_camera_info_yaml_str(&nested, "deep.yaml", unit)
        .err()
        .context("refused")?
        .to_string();
    assert!(error.contains("nested"), "{error}");
    assert!(started.elapsed() < std::time::Duration::from_secs(1));
    Ok(())
}

#[test]
fn a_bundle_whose_grid_would_not_fit_in_memory_is_refused_naming_the_field() -> Result<()> {
    let shipped = common::repo_root().join("models/tofu-lite.safetensors");
    let dir = tempfile::tempdir()?;
    for (field, set) in [
        (
            "global_grid.dim",
            (|c: &mut tofu_rig::model::config::ModelConfig| c.global_grid.dim = 4096) as fn(&mut _),
        ),
        ("global_rotations", |c| c.global_rotations = 1_000_000),
    ] {
        let mut bundle = ModelBundle::load(&shipped, &candle_core::Device::Cpu)?;
        set(&mut bundle.config);
        let path = dir.path().join("absurd.safetensors");
        bundle.save(&path)?;
        let error = ModelBundle::load(&path, &candle_core::Device::Cpu)
            .err()
            .context("refused")?
            .to_string();
        assert!(error.contains(field) && error.contains("absurd"), "{error}");
    }
    Ok(())
}

#[test]
fn a_folder_given_as_the_recording_is_named_as_a_folder() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let error = Recording::open(dir.path(), None)
        .err()
        .context("refused")?
        .to_string();
    assert!(error.contains("is a folder"), "{error}");
    Ok(())
}

#[test]
fn chunks_that_overlap_in_time_are_read_in_log_time_order() -> Result<()> {
    // Written one camera after another (as a recorder draining per-camera
    // queues under load may): every chunk spans the whole take.
    let sample = Recording::open(&common::repo_root().join(SAMPLE), None)?;
    let rig = sample.rig().clone();
    let mut frames: Vec<_> = sample
        .messages(TimeRange::default())?
        .filter_map(|m| match m {
            Ok(RecordedMessage::Frame(f)) => Some(f),
            _ => None,
        })
        .collect();
    frames.sort_by_key(|f| (f.stamp.camera, f.stamp.exposure_ns));
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("by-camera.mcap");
    let mut writer = writer_like(&path, &sample)?;
    for f in &frames {
        let stamp = (f.stamp.trigger.context("trigger")?, f.stamp.exposure_ns);
        write_frame(&mut writer, &rig, f.stamp.camera, stamp, &f.image)?;
    }
    writer.finish()?;
    let recording = Recording::open(&path, None)?;
    let mut last = 0;
    let mut count = 0;
    for message in recording.messages(TimeRange::default())? {
        if let RecordedMessage::Frame(f) = message? {
            assert!(f.stamp.exposure_ns >= last, "out of log-time order");
            last = f.stamp.exposure_ns;
            count += 1;
        }
    }
    assert_eq!(count, 480);
    assert_eq!(synchronized(&recording)?, (60, 60, 0));
    Ok(())
}

#[test]
fn a_camera_service_made_by_someone_else_with_other_settings_leaves_the_rest_of_the_rig_working()
-> Result<()> {
    use iceoryx2::prelude::*;
    use tofu_rig::transport::ipc::{FrameHeader, RigSubscriber, create_node, service_name};
    let mut rig = tofu_rig::rig::Rig::load(&common::rig_config("synthetic-8cam.toml"))?;
    rig.name = format!("hostile-{}", std::process::id());
    let node = create_node(&format!("hostile-test-{}", std::process::id()))?;
    // An outside grabber with iceoryx2's default settings got there first.
    let name = ServiceName::new(&service_name(&rig.name, "cam03"))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _foreign = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let subscriber = RigSubscriber::open(&node, &rig)?;
    let unavailable = subscriber.unavailable();
    let reason = unavailable[3].as_deref().context("cam03 left out")?;
    assert!(
        reason.contains("cam03") && reason.contains("subscriber buffer"),
        "{reason}"
    );
    assert_eq!(unavailable.iter().filter(|u| u.is_some()).count(), 1);
    Ok(())
}

#[test]
fn frames_whose_header_disagrees_are_counted_per_camera_with_their_reason() -> Result<()> {
    use iceoryx2::prelude::*;
    use tofu_rig::frame::PixelFormat;
    use tofu_rig::transport::ipc::{
        CameraPublisher, Delivery, FrameHeader, HAS_TRIGGER, HeaderProblem, MAX_SUBSCRIBERS,
        RawPixels, RigSubscriber, SUBSCRIBER_BUFFER, create_node, service_name,
    };
    let mut rig = tofu_rig::rig::Rig::load(&common::rig_config("synthetic-8cam.toml"))?;
    rig.name = format!("headers-{}", std::process::id());
    let node = create_node(&format!("headers-test-{}", std::process::id()))?;
    let mut subscriber = RigSubscriber::open(&node, &rig)?;
    // cam03: an outside grabber with the right settings and wrong headers.
    let name = ServiceName::new(&service_name(&rig.name, "cam03"))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .max_publishers(1)
        .max_subscribers(MAX_SUBSCRIBERS)
        .history_size(0)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .enable_safe_overflow(true)
        .open()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let foreign = service
        .publisher_builder()
        .initial_max_slice_len(512 * 376 * 3)
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let now_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)?
        .as_nanos() as u64;
    let good = FrameHeader {
        pixel_format: PixelFormat::Rgb8 as u32,
        width: 512,
        height: 376,
        stride: 512 * 3,
        flags: HAS_TRIGGER,
        reserved: 0,
        trigger: 0,
        exposure_ns: now_ns,
    };
    let bad = [
        (
            FrameHeader {
                stride: 512 * 3 + 4,
                ..good
            },
            512 * 376 * 3,
        ),
        (
            FrameHeader {
                pixel_format: 7,
                ..good
            },
            512 * 376 * 3,
        ),
        (
            FrameHeader {
                width: 256,
                height: 188,
                stride: 256 * 3,
                ..good
            },
            256 * 188 * 3,
        ),
        // CLOCK_MONOTONIC: an hour since boot.
        (
            FrameHeader {
                exposure_ns: 3_600_000_000_000,
                ..good
            },
            512 * 376 * 3,
        ),
        (
            FrameHeader {
                exposure_ns: 3_600_000_000_000,
                ..good
            },
            512 * 376 * 3,
        ),
    ];
    for (header, bytes) in bad {
        let mut sample = foreign
            .loan_slice_uninit(bytes)
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        *sample.user_header_mut() = header;
        sample
            .write_from_fn(|_| 0u8)
            .send()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    // cam00: tofu's own publisher, a good frame.
    let publisher = CameraPublisher::create(&node, &rig, 0)?;
    let pixels = vec![0u8; 512 * 376 * 3];
    let image = RawPixels {
        width: 512,
        height: 376,
        stride: 512 * 3,
        format: PixelFormat::Rgb8,
        pixels: &pixels,
    };
    publisher.publish(Some(0), now_ns, &image)?;

    let mut deliveries = Vec::new();
    subscriber.receive_into(&mut deliveries);
    let frames: Vec<usize> = deliveries
        .iter()
        .filter_map(|d| match d {
            Delivery::Frame(f) => Some(f.stamp.camera),
            Delivery::Rejected(_) => None,
        })
        .collect();
    assert_eq!(frames, vec![0], "the good frame of cam00 only");
    let cam03 = &subscriber.counts()[3];
    let refused: Vec<(HeaderProblem, u64)> =
        cam03.rejected.iter().map(|(p, r)| (*p, r.frames)).collect();
    assert_eq!(
        refused,
        vec![
            (HeaderProblem::PixelFormat, 1),
            (HeaderProblem::Size, 1),
            (HeaderProblem::Resolution, 1),
            (HeaderProblem::Clock, 2),
        ]
    );
    let first = &cam03.rejected[&HeaderProblem::Resolution].first;
    assert!(
        first.contains("256×188") && first.contains("512×376"),
        "{first}"
    );
    assert_eq!(cam03.frames, 0);
    assert_eq!(subscriber.counts()[0].frames, 1);
    Ok(())
}

#[test]
fn two_different_rig_attachments_are_not_silently_picked_from() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("two-rigs.mcap");
    let shipped = std::fs::read_to_string(common::rig_config("synthetic-8cam.toml"))?;
    let mut writer = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&path)?))?;
    for text in [
        shipped.clone(),
        shipped.replacen("fps = 30.0", "fps = 60.0", 1),
    ] {
        writer.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: "rig.toml".into(),
            media_type: "application/toml".into(),
            data: text.into_bytes().into(),
        })?;
    }
    writer.finish()?;
    drop(writer);
    let error = Recording::open(&path, None)
        .err()
        .context("refused")?
        .to_string();
    assert!(
        error.contains("two different `rig.toml` attachments"),
        "{error}"
    );
    Ok(())
}

/// The sample's calibration and pose messages and each camera's first image
/// copied into a file without the rig attachment, with `extra` messages
/// (topic, bytes) added.
fn calibration_only_copy(path: &Path, extra: &[(&str, Vec<u8>)]) -> Result<()> {
    let bytes = std::fs::read(common::repo_root().join(SAMPLE))?;
    let mut writer = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(path)?))?;
    let mut channels = std::collections::HashMap::new();
    for message in mcap::MessageStream::new(&bytes)? {
        let message = message?;
        let topic = message.channel.topic.clone();
        let first_image = topic.ends_with("/image") && !channels.contains_key(&topic);
        if first_image || topic.ends_with("/calibration") || topic == "/tf" {
            channels.insert(topic, message.channel.clone());
            writer.write(&message)?;
        }
    }
    for (topic, data) in extra {
        writer.write(&mcap::Message {
            channel: channels[*topic].clone(),
            sequence: 1,
            log_time: 1,
            publish_time: 1,
            data: std::borrow::Cow::Owned(data.clone()),
        })?;
    }
    writer.finish()?;
    Ok(())
}

#[test]
fn a_camera_recorded_with_two_calibrations_or_poses_is_refused_naming_both() -> Result<()> {
    use prost::Message as _;
    use tofu_rig::recording::schemas::{CameraCalibration, FrameTransforms};
    let bytes = std::fs::read(common::repo_root().join(SAMPLE))?;
    let (mut calibration, mut transforms) = (None, None);
    for message in mcap::MessageStream::new(&bytes)? {
        let message = message?;
        match message.channel.topic.as_str() {
            "/cam02/calibration" => calibration = Some(CameraCalibration::decode(&*message.data)?),
            "/tf" => transforms = Some(FrameTransforms::decode(&*message.data)?),
            _ => {}
        }
    }
    let dir = tempfile::tempdir()?;
    // The copy alone opens, its rig from the recorded calibration.
    let path = dir.path().join("calibrations.mcap");
    calibration_only_copy(&path, &[])?;
    assert_eq!(Recording::open(&path, None)?.rig().cameras.len(), 8);

    let mut recalibrated = calibration.context("cam02 calibration")?;
    recalibrated.k[0] += 5.0;
    calibration_only_copy(
        &path,
        &[("/cam02/calibration", recalibrated.encode_to_vec())],
    )?;
    let error = Recording::open(&path, None)
        .err()
        .context("refused")?
        .to_string();
    assert!(
        error.contains("camera `cam02` has two different calibrations") && error.contains("805"),
        "{error}"
    );

    let mut moved = transforms.context("poses")?;
    let cam05 = moved
        .transforms
        .iter_mut()
        .find(|t| t.child_frame_id == "cam05")
        .context("cam05 pose")?;
    cam05.translation.as_mut().context("translation")?.x += 0.01;
    calibration_only_copy(&path, &[("/tf", moved.encode_to_vec())])?;
    let error = Recording::open(&path, None)
        .err()
        .context("refused")?
        .to_string();
    assert!(
        error.contains("camera `cam05` has two different poses"),
        "{error}"
    );
    Ok(())
}
