//! `tofu live` against `rig-sim` over iceoryx2: a camera process that dies and
//! comes back, a camera on the wrong clock, the processor restarted (and
//! killed) while the rig publishes, and live recordings stopped by signals
//! stay complete and readable.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use anyhow::{Context, Result, ensure};
use common::{Reaped, succeeded, wait_with_deadline};
use tofu_rig::recording::{RecordedMessage, Recording, TimeRange};
use tofu_rig::rig::Rig;

fn rig_sim(rig_path: &Path, args: &[&str]) -> Result<Reaped> {
    common::rig_sim(rig_path, 3, args)
}

fn tofu(args: &[&str]) -> Result<Reaped> {
    Reaped::spawn(
        Command::new(env!("CARGO_BIN_EXE_tofu"))
            .current_dir(common::repo_root())
            .args(args),
    )
}

/// Waits for rig-sim, then for `tofu live`, both successful; live's stdout.
fn both_finish(sim: &mut Reaped, live: &mut Reaped) -> Result<String> {
    let limit = Duration::from_secs(120);
    succeeded(&wait_with_deadline(sim, limit, "rig-sim")?, "rig-sim")?;
    succeeded(&wait_with_deadline(live, limit, "tofu live")?, "tofu live")
}

fn signal(child: &Reaped, name: &str) -> Result<()> {
    let status = Command::new("kill")
        .arg(format!("-{name}"))
        .arg(child.child.id().to_string())
        .status()?;
    ensure!(status.success(), "kill -{name} failed");
    Ok(())
}

fn report(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
    Ok(serde_json::from_str(&text)?)
}

fn as_u64(value: &serde_json::Value, what: &str) -> Result<u64> {
    value
        .as_u64()
        .with_context(|| format!("{what} in the report"))
}

/// Frames per camera and the triggers of one camera in a recording.
fn recorded_frames(path: &Path, rig: &Rig, camera: usize) -> Result<(Vec<u64>, Vec<u64>)> {
    let recording = Recording::open(path, Some(rig))?;
    let mut triggers = Vec::new();
    for message in recording.messages(TimeRange::default())? {
        if let RecordedMessage::Frame(frame) = message?
            && frame.stamp.camera == camera
        {
            triggers.push(frame.stamp.trigger.context("trigger kept")?);
        }
    }
    Ok((recording.image_counts(), triggers))
}

/// Frames rig-sim delivered per camera, from its manifest.
fn delivered_per_camera(manifest: &Path, cameras: usize) -> Result<Vec<u64>> {
    let mut counts = vec![0; cameras];
    for line in std::fs::read_to_string(manifest)?.lines() {
        let v: serde_json::Value = serde_json::from_str(line)?;
        counts[as_u64(&v["camera"], "camera")? as usize] += 1;
    }
    Ok(counts)
}

#[test]
fn a_camera_that_goes_away_is_left_out_then_used_again() -> Result<()> {
    const TRIGGERS: u64 = 40;
    const STALL_AT: u64 = 10;
    const STALL_FOR: u64 = 12;
    let dir = tempfile::tempdir()?;
    let (rig, rig_path) = common::rig_of_its_own("synthetic-8cam.toml", "live-stall", dir.path())?;
    let report_path = dir.path().join("live.json");
    let recording_path = dir.path().join("live.mcap");
    let manifest = dir.path().join("sent.jsonl");
    let rig_arg = rig_path.to_str().context("path")?;

    let mut live = tofu(&[
        "live",
        "--rig",
        rig_arg,
        "--idle-timeout-s",
        "3",
        "--sample-every-s",
        "1",
        "--record",
        recording_path.to_str().context("path")?,
        "--report",
        report_path.to_str().context("path")?,
    ])?;
    let mut sim = rig_sim(
        &rig_path,
        &[
            "--triggers",
            &TRIGGERS.to_string(),
            "--fps",
            "10",
            "--stall-camera",
            "cam01",
            "--stall-at",
            &STALL_AT.to_string(),
            "--stall-for",
            &STALL_FOR.to_string(),
            "--wait-subscribers",
            "1",
            "--wait-timeout-s",
            "60",
            "--manifest",
            manifest.to_str().context("path")?,
        ],
    )?;
    let stdout = both_finish(&mut sim, &mut live)?;
    assert!(stdout.contains("stopped by Idle"), "{stdout}");

    let summary = report(&report_path)?;
    let delivered = delivered_per_camera(&manifest, rig.cameras.len())?;
    assert!(delivered[1] <= TRIGGERS - STALL_FOR, "{delivered:?}");
    for (camera, &sent) in delivered.iter().enumerate() {
        let sync = &summary["sync"]["cameras"][camera];
        assert_eq!(
            as_u64(&sync["received"], "received")?,
            sent,
            "camera {camera}: {}",
            summary["cameras"][camera]
        );
        assert_eq!(
            as_u64(&sync["in_sets"], "in sets")?,
            sent,
            "camera {camera}: {sync} {}",
            summary["sync"]["clocks"][camera]
        );
        let recorded = as_u64(&summary["cameras"][camera]["recorded"], "recorded")?;
        assert_eq!(
            recorded, sent,
            "every received frame recorded, camera {camera}"
        );
    }
    // Sets go on without the camera while it is away.
    let emitted = as_u64(&summary["sets_emitted"], "emitted")?;
    assert_eq!(emitted, delivered.iter().copied().max().unwrap_or(0));
    assert_eq!(
        as_u64(&summary["sync"]["incomplete_sets"], "incomplete")?,
        emitted - delivered[1]
    );
    // Every emitted set is reconstructed, replaced by a newer one, or failed.
    let reconstructed = as_u64(&summary["sets_reconstructed"], "reconstructed")?;
    let replaced = as_u64(&summary["sets_replaced"], "replaced")?;
    let failed = summary["failed"].as_array().context("failed")?.len() as u64;
    assert!(reconstructed >= 1, "{summary}");
    assert_eq!(reconstructed + replaced + failed, emitted);
    assert_eq!(failed, 0, "{summary}");
    let samples = summary["samples"].as_array().context("samples")?;
    assert!(samples.len() >= 2 && samples.iter().all(|s| s["rss_mib"].as_f64().is_some()));

    // The recording holds the frames, and the camera's frames after it came back.
    let (counts, triggers) = recorded_frames(&recording_path, &rig, 1)?;
    assert_eq!(counts, delivered);
    assert!(triggers.iter().any(|&t| t < STALL_AT));
    assert!(triggers.iter().any(|&t| t >= STALL_AT + STALL_FOR));
    assert!(
        !triggers
            .iter()
            .any(|&t| (STALL_AT..STALL_AT + STALL_FOR).contains(&t))
    );
    Ok(())
}

#[test]
fn a_camera_on_its_own_clock_is_refused_and_named_while_the_rig_goes_on() -> Result<()> {
    const TRIGGERS: u64 = 20;
    let dir = tempfile::tempdir()?;
    let (rig, rig_path) = common::rig_of_its_own("synthetic-8cam.toml", "live-clock", dir.path())?;
    let report_path = dir.path().join("live.json");
    let rig_arg = rig_path.to_str().context("path")?;
    let mut live = tofu(&[
        "live",
        "--rig",
        rig_arg,
        "--no-surface-sweep",
        "--idle-timeout-s",
        "2",
        "--report",
        report_path.to_str().context("path")?,
        "--rrd",
        dir.path().join("live.rrd").to_str().context("path")?,
    ])?;
    let mut sim = rig_sim(
        &rig_path,
        &[
            "--triggers",
            &TRIGGERS.to_string(),
            "--fps",
            "10",
            "--free-running-clock",
            "cam05",
            "--wait-subscribers",
            "1",
            "--wait-timeout-s",
            "60",
        ],
    )?;
    let stdout = both_finish(&mut sim, &mut live)?;
    assert!(
        stdout.contains(&format!(
            "camera `cam05`: {TRIGGERS} frames refused, exposure clock is not Unix time"
        )),
        "{stdout}"
    );
    let summary = report(&report_path)?;
    for (camera, counts) in summary["cameras"]
        .as_array()
        .context("cameras")?
        .iter()
        .enumerate()
    {
        let refused = &counts["rejected"];
        let received = as_u64(&summary["sync"]["cameras"][camera]["received"], "received")?;
        if camera == 5 {
            assert_eq!(as_u64(&refused["clock"]["frames"], "refused")?, TRIGGERS);
            assert_eq!(received, 0);
        } else {
            assert!(
                refused.as_object().is_some_and(|r| r.is_empty()),
                "{counts}"
            );
            assert_eq!(received, TRIGGERS, "camera {}", rig.cameras[camera].name);
        }
    }
    // The other seven cameras make every set.
    assert_eq!(as_u64(&summary["sets_emitted"], "emitted")?, TRIGGERS);
    assert_eq!(
        as_u64(&summary["sync"]["incomplete_sets"], "incomplete")?,
        TRIGGERS
    );
    assert!(as_u64(&summary["sets_reconstructed"], "reconstructed")? >= 1);
    Ok(())
}

#[test]
fn the_processor_restarts_and_signals_close_live_recordings() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (rig, rig_path) =
        common::rig_of_its_own("synthetic-8cam.toml", "live-restart", dir.path())?;
    let rig_arg = rig_path.to_str().context("path")?;
    // Publishes until the test ends (the watchdog kills it).
    let mut sim = rig_sim(
        &rig_path,
        &[
            "--triggers",
            "1200",
            "--fps",
            "10",
            "--wait-subscribers",
            "1",
            "--wait-timeout-s",
            "60",
        ],
    )?;

    // A first processor stops by itself after a few frames.
    let mut first = tofu(&["live", "--rig", rig_arg, "--frames", "5"])?;
    let out = succeeded(
        &wait_with_deadline(&mut first, Duration::from_secs(120), "first tofu live")?,
        "first tofu live",
    )?;
    assert!(out.contains("stopped by FrameLimit"), "{out}");

    // A second one is killed outright, leaving its shared-memory ports behind.
    let mut killed = tofu(&["live", "--rig", rig_arg, "--seconds", "60"])?;
    std::thread::sleep(Duration::from_secs(3));
    killed.child.kill()?;
    killed.child.wait()?;

    // The recorder after it still connects; SIGTERM closes its file properly.
    let recorded = dir.path().join("record.mcap");
    let mut recorder = tofu(&[
        "record",
        "--rig",
        rig_arg,
        "-o",
        recorded.to_str().context("path")?,
    ])?;
    std::thread::sleep(Duration::from_secs(3));
    signal(&recorder, "TERM")?;
    let out = succeeded(
        &wait_with_deadline(&mut recorder, Duration::from_secs(60), "tofu record")?,
        "tofu record",
    )?;
    assert!(out.contains("stopped by Signal"), "{out}");
    let written: u64 = out
        .split_whitespace()
        .skip_while(|w| !w.ends_with(".mcap:"))
        .nth(1)
        .context("frames written in the record summary")?
        .parse()?;
    let (counts, _) = recorded_frames(&recorded, &rig, 0)?;
    assert!(written > 0);
    assert_eq!(counts.iter().sum::<u64>(), written, "{out}");

    // And a live processor recording the session, stopped by SIGINT.
    let session = dir.path().join("session.mcap");
    let report_path = dir.path().join("live.json");
    let mut live = tofu(&[
        "live",
        "--rig",
        rig_arg,
        "--record",
        session.to_str().context("path")?,
        "--report",
        report_path.to_str().context("path")?,
    ])?;
    std::thread::sleep(Duration::from_secs(4));
    signal(&live, "INT")?;
    let out = succeeded(
        &wait_with_deadline(&mut live, Duration::from_secs(120), "tofu live")?,
        "tofu live",
    )?;
    assert!(out.contains("stopped by Signal"), "{out}");
    let summary = report(&report_path)?;
    let (counts, _) = recorded_frames(&session, &rig, 0)?;
    for (camera, &in_file) in counts.iter().enumerate() {
        let received = as_u64(&summary["sync"]["cameras"][camera]["received"], "received")?;
        assert!(received > 0);
        assert_eq!(
            in_file, received,
            "nothing received is lost, camera {camera}"
        );
    }
    drop(sim.child.kill());
    let _ = wait_with_deadline(&mut sim, Duration::from_secs(10), "rig-sim");
    Ok(())
}
