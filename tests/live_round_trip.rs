//! Two processes over iceoryx2: `rig-sim` publishes a synthetic rig (with
//! dropped frames) while `tofu record` writes what it receives; replaying the
//! recording gives exactly the frames and frame sets that were sent.

mod common;

use std::collections::BTreeSet;
use std::process::Command;
use std::time::Duration;

use anyhow::{Context, Result};
use common::{Reaped, wait_with_deadline};
use tofu_rig::recording::{RecordedMessage, Recording, TimeRange};
use tofu_rig::rig::Rig;
use tofu_rig::sync::{SyncConfig, SyncEvent, Synchronizer};

const TRIGGERS: u64 = 24;

/// (camera, trigger, exposure, content hash) of every frame.
type FrameKey = (usize, u64, u64, u64);

/// Frame sets as (trigger, cameras present).
fn sets_of(rig: &Rig, frames: &[FrameKey]) -> Vec<(Option<u64>, Vec<usize>)> {
    let mut sorted = frames.to_vec();
    sorted.sort_by_key(|&(camera, _, exposure, _)| (exposure, camera));
    let mut sync = Synchronizer::new(SyncConfig::for_rig(rig));
    let mut events = Vec::new();
    for (camera, trigger, exposure_ns, _) in sorted {
        let stamp = tofu_rig::frame::FrameStamp {
            camera,
            trigger: Some(trigger),
            exposure_ns,
        };
        events.extend(sync.push(stamp, ()));
    }
    events.extend(sync.finish());
    events
        .into_iter()
        .filter_map(|e| match e {
            SyncEvent::Set(set) => Some((
                set.trigger,
                (0..rig.cameras.len())
                    .filter(|&c| set.views[c].is_some())
                    .collect(),
            )),
            SyncEvent::Skipped(_) => None,
        })
        .collect()
}

#[test]
fn rig_sim_to_record_to_replay_round_trip() -> Result<()> {
    let dir = tempfile::tempdir()?;
    // A rig name of its own: this test's services cannot meet another run's.
    let (rig, rig_path) = common::rig_of_its_own("sparse-4cam.toml", "roundtrip", dir.path())?;
    let recording_path = dir.path().join("live.mcap");
    let manifest_path = dir.path().join("sent.jsonl");

    let mut recorder = Reaped::spawn(
        Command::new(env!("CARGO_BIN_EXE_tofu"))
            .args(["record", "--rig"])
            .arg(&rig_path)
            .arg("-o")
            .arg(&recording_path)
            .args(["--idle-timeout-s", "3"]),
    )?;
    let mut simulator = Reaped::spawn(
        Command::new(env!("CARGO_BIN_EXE_rig-sim"))
            .arg("--rig")
            .arg(&rig_path)
            .args([
                "--rendered-frames",
                "2",
                "--triggers",
                &TRIGGERS.to_string(),
                "--drop-rate",
                "0.1",
                "--seed",
                "4",
            ])
            .args([
                "--wait-subscribers",
                "1",
                "--wait-timeout-s",
                "60",
                "--manifest",
            ])
            .arg(&manifest_path)
            .env("TOFU_FACE_MODEL", common::face_model_dir()),
    )?;
    let sim = wait_with_deadline(&mut simulator, Duration::from_secs(120), "rig-sim")?;
    assert!(
        sim.status.success(),
        "rig-sim failed: {}",
        String::from_utf8_lossy(&sim.stderr)
    );
    let record = wait_with_deadline(&mut recorder, Duration::from_secs(60), "tofu record")?;
    assert!(
        record.status.success(),
        "tofu record failed: {}",
        String::from_utf8_lossy(&record.stderr)
    );
    let record_out = String::from_utf8(record.stdout)?;
    assert!(record_out.contains("stopped by Idle"), "{record_out}");

    let mut sent: Vec<FrameKey> = Vec::new();
    for line in std::fs::read_to_string(&manifest_path)?.lines() {
        let v: serde_json::Value = serde_json::from_str(line)?;
        sent.push((
            v["camera"].as_u64().context("camera")? as usize,
            v["trigger"].as_u64().context("trigger")?,
            v["exposure_ns"].as_u64().context("exposure")?,
            v["hash"].as_str().context("hash")?.parse()?,
        ));
    }
    assert!(
        sent.len() as u64 > TRIGGERS * 4 / 2,
        "most frames are sent ({})",
        sent.len()
    );
    assert!(
        sent.len() < (TRIGGERS * 4) as usize,
        "some frames are dropped on purpose"
    );

    let recording = Recording::open(&recording_path, Some(&rig))?;
    let mut received: Vec<FrameKey> = Vec::new();
    for message in recording.messages(TimeRange::default())? {
        if let RecordedMessage::Frame(frame) = message? {
            let trigger = frame
                .stamp
                .trigger
                .context("recorded frames keep their trigger")?;
            received.push((
                frame.stamp.camera,
                trigger,
                frame.stamp.exposure_ns,
                frame.image.content_hash(),
            ));
        }
    }
    let sent_set: BTreeSet<FrameKey> = sent.iter().copied().collect();
    let received_set: BTreeSet<FrameKey> = received.iter().copied().collect();
    assert_eq!(received.len(), sent.len(), "every sent frame recorded once");
    assert_eq!(
        received_set, sent_set,
        "recorded frames are the sent frames, bit for bit"
    );
    assert_eq!(
        sets_of(&rig, &received),
        sets_of(&rig, &sent),
        "replay gives the same frame sets"
    );
    Ok(())
}
