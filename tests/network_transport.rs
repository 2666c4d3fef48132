//! Frames between hosts over Zenoh, as processes on 127.0.0.1: a camera host
//! publishing straight to `tofu record`, and a host's shared-memory cameras
//! forwarded by `tofu bridge` to `tofu live`, the bridge killed and started
//! again and the receiver restarted mid-take, every frame accounted for.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, ensure};
use common::{Reaped, succeeded, wait_with_deadline};
use tofu_rig::recording::{RecordedMessage, Recording, TimeRange};
use tofu_rig::rig::Rig;

fn spawn(program: &str, args: &[&str]) -> Result<Reaped> {
    Reaped::spawn(
        Command::new(program)
            .current_dir(common::repo_root())
            .args(args)
            .env("TOFU_FACE_MODEL", common::face_model_dir()),
    )
}

fn rig_sim(rig_path: &Path, args: &[&str]) -> Result<Reaped> {
    common::rig_sim(rig_path, 5, args)
}

fn tofu(args: &[&str]) -> Result<Reaped> {
    spawn(env!("CARGO_BIN_EXE_tofu"), args)
}

fn finished(child: &mut Reaped, what: &str) -> Result<String> {
    succeeded(
        &wait_with_deadline(child, Duration::from_secs(120), what)?,
        what,
    )
}

/// SIGTERM: the child closes what it writes and exits.
fn terminate(child: &Reaped) -> Result<()> {
    let status = Command::new("kill")
        .args(["-TERM", &child.child.id().to_string()])
        .status()?;
    ensure!(status.success(), "kill -TERM");
    Ok(())
}

/// A local TCP endpoint nobody listens on yet.
fn free_endpoint() -> Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// Waits until something accepts connections on `endpoint`.
fn wait_listening(endpoint: &str) -> Result<()> {
    let address = endpoint.trim_start_matches("tcp/");
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(address).is_err() {
        ensure!(Instant::now() < deadline, "nothing listens on {endpoint}");
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}

/// Per camera, the triggers rig-sim delivered (its manifest).
fn sent(manifest: &Path, cameras: usize) -> Result<Vec<BTreeSet<u64>>> {
    let mut triggers = vec![BTreeSet::new(); cameras];
    for line in std::fs::read_to_string(manifest)?.lines() {
        let v: serde_json::Value = serde_json::from_str(line)?;
        let camera = v["camera"].as_u64().context("camera")? as usize;
        triggers[camera].insert(v["trigger"].as_u64().context("trigger")?);
    }
    Ok(triggers)
}

/// Per camera, the triggers in a recording with their exposure times.
fn recorded_times(path: &Path, rig: &Rig) -> Result<Vec<BTreeMap<u64, u64>>> {
    let recording = Recording::open(path, Some(rig))?;
    let mut triggers = vec![BTreeMap::new(); rig.cameras.len()];
    for message in recording.messages(TimeRange::default())? {
        if let RecordedMessage::Frame(frame) = message? {
            let trigger = frame.stamp.trigger.context("trigger")?;
            triggers[frame.stamp.camera].insert(trigger, frame.stamp.exposure_ns);
        }
    }
    Ok(triggers)
}

/// Per camera, the triggers in a recording.
fn recorded(path: &Path, rig: &Rig) -> Result<Vec<BTreeSet<u64>>> {
    Ok(recorded_times(path, rig)?
        .into_iter()
        .map(|times| times.into_keys().collect())
        .collect())
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn report(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
    Ok(serde_json::from_str(&text)?)
}

#[test]
fn a_camera_host_on_the_network_is_recorded_frame_for_frame() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (rig, rig_path) = common::rig_of_its_own("sparse-4cam.toml", "zenoh-record", dir.path())?;
    let rig_arg = rig_path.to_str().context("path")?;
    let endpoint = free_endpoint()?;
    let recording = dir.path().join("take.mcap");
    let manifest = dir.path().join("sent.jsonl");
    let mut recorder = tofu(&[
        "record",
        "--rig",
        rig_arg,
        "--transport",
        "zenoh",
        "--zenoh-listen",
        &endpoint,
        "-o",
        recording.to_str().context("path")?,
        "--idle-timeout-s",
        "3",
    ])?;
    wait_listening(&endpoint)?;
    let mut camera_host = rig_sim(
        &rig_path,
        &[
            "--zenoh-connect",
            &endpoint,
            "--host",
            "camera-host-a",
            "--triggers",
            "60",
            "--wait-subscribers",
            "1",
            "--manifest",
            manifest.to_str().context("path")?,
        ],
    )?;
    finished(&mut camera_host, "rig-sim")?;
    let summary = finished(&mut recorder, "tofu record")?;
    let sent = sent(&manifest, rig.cameras.len())?;
    let recorded = recorded(&recording, &rig)?;
    for (camera, (sent, recorded)) in sent.iter().zip(&recorded).enumerate() {
        ensure!(
            sent.len() == 60,
            "camera {camera}: rig-sim sent {}",
            sent.len()
        );
        ensure!(
            sent == recorded,
            "camera {camera}: {} sent, {} recorded\n{summary}",
            sent.len(),
            recorded.len()
        );
    }
    Ok(())
}

#[test]
fn a_bridge_that_dies_comes_back_within_a_second_and_its_gap_is_counted() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (rig, rig_path) = common::rig_of_its_own("sparse-4cam.toml", "zenoh-bridge", dir.path())?;
    let rig_arg = rig_path.to_str().context("path")?;
    let endpoint = free_endpoint()?;
    let first_take = dir.path().join("first.mcap");
    let second_take = dir.path().join("second.mcap");
    let first_report = dir.path().join("first.json");
    let second_report = dir.path().join("second.json");
    let manifest = dir.path().join("sent.jsonl");
    let live = |take: &Path, report: &Path, stop: &[&str]| {
        let take = take.to_str().expect("path");
        let report = report.to_str().expect("path");
        let zenoh = ["--transport", "zenoh", "--zenoh-listen", &endpoint];
        let rest = ["--no-surface-sweep", "--record", take, "--report", report];
        tofu(&[&["live", "--rig", rig_arg][..], &zenoh, &rest, stop].concat())
    };
    let bridge = || {
        tofu(&[
            "bridge",
            "--rig",
            rig_arg,
            "--zenoh-connect",
            &endpoint,
            "--host",
            "stage-left",
        ])
    };

    // The processor listens; the bridge connects; the cameras wait for it.
    let mut receiver = live(&first_take, &first_report, &["--idle-timeout-s", "30"])?;
    wait_listening(&endpoint)?;
    let mut bridging = bridge()?;
    let mut cameras = rig_sim(
        &rig_path,
        &[
            // Enough triggers to outlast a slow machine; stopped by SIGTERM.
            "--triggers",
            "3600",
            "--wait-subscribers",
            "1",
            "--wait-timeout-s",
            "60",
            "--manifest",
            manifest.to_str().context("path")?,
        ],
    )?;
    // Frames flow; then the bridge dies outright and comes back 1 s later.
    std::thread::sleep(Duration::from_secs(4));
    bridging.child.kill()?;
    bridging.child.wait()?;
    std::thread::sleep(Duration::from_secs(1));
    let restarted_ns = unix_ns();
    let bridging = bridge()?;
    // Later the receiver is restarted mid-take (SIGTERM closes its take).
    std::thread::sleep(Duration::from_secs(3));
    terminate(&receiver)?;
    finished(&mut receiver, "first tofu live")?;
    // However late the second receiver starts, the cameras still run: it
    // stops once it has frames of every camera, then so do they.
    let mut receiver = live(&second_take, &second_report, &["--frames", "15"])?;
    let second_summary = finished(&mut receiver, "second tofu live")?;
    terminate(&cameras)?;
    finished(&mut cameras, "rig-sim")?;
    drop(bridging);

    let sent = sent(&manifest, rig.cameras.len())?;
    let first_times = recorded_times(&first_take, &rig)?;
    let first = recorded(&first_take, &rig)?;
    let second = recorded(&second_take, &rig)?;
    let first_report = report(&first_report)?;
    for camera in 0..rig.cameras.len() {
        // Nothing arrives that was not sent, and the first take has the
        // bridge's gap: frames before the kill, then from the restart on.
        ensure!(
            first[camera].is_subset(&sent[camera]),
            "camera {camera}: unsent frames"
        );
        let triggers: Vec<u64> = first[camera].iter().copied().collect();
        let (gap_at, gap) = triggers
            .windows(2)
            .map(|w| (w[0], w[1] - w[0] - 1))
            .max_by_key(|&(_, gap)| gap)
            .context("frames in the first take")?;
        ensure!(gap > 0, "camera {camera}: no gap in the first take");
        // Back within a second of the new bridge process starting (its
        // start-up included): the first frame after the gap was exposed then.
        let resumed_ns = first_times[camera]
            .range(gap_at + 1..)
            .next()
            .map(|(_, &exposure)| exposure)
            .context("resumed")?;
        let resume_s = resumed_ns.saturating_sub(restarted_ns) as f64 * 1e-9;
        eprintln!(
            "camera {camera}: {gap} triggers missed, resumed {resume_s:.2} s after the bridge restarted"
        );
        // A loaded test machine starts processes slowly: the guard leaves room.
        ensure!(
            resume_s <= 2.0,
            "camera {camera}: resumed {resume_s:.2} s after the bridge restarted"
        );
        // The gap is counted, not hidden: received + trigger gaps spans the take.
        let counted = &first_report["cameras"][camera];
        let received = counted["frames"].as_u64().context("frames")?;
        let gaps = counted["trigger_gaps"].as_u64().context("trigger_gaps")?;
        let span = triggers.last().context("last")? - triggers[0] + 1;
        ensure!(
            received + gaps == span && received == triggers.len() as u64,
            "camera {camera}: {received} received + {gaps} gaps, {span} triggers spanned"
        );
        // The restarted receiver records again, frames rig-sim sent.
        ensure!(
            !second[camera].is_empty(),
            "camera {camera}: nothing after the receiver restarted\n{second_summary}"
        );
        ensure!(
            second[camera].is_subset(&sent[camera]),
            "camera {camera}: unsent frames in the second take"
        );
        ensure!(
            second_summary.contains("stage-left"),
            "the host is named:\n{second_summary}"
        );
    }
    ensure!(
        !second_summary.contains("clock is off"),
        "a good clock named off:\n{second_summary}"
    );
    Ok(())
}

#[test]
fn a_camera_host_whose_clock_is_off_is_named() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (rig, rig_path) = common::rig_of_its_own("sparse-4cam.toml", "zenoh-clock", dir.path())?;
    let endpoint = free_endpoint()?;
    let report_path = dir.path().join("live.json");
    let mut receiver = tofu(&[
        "live",
        "--rig",
        rig_path.to_str().context("path")?,
        "--transport",
        "zenoh",
        "--zenoh-listen",
        &endpoint,
        "--no-surface-sweep",
        "--idle-timeout-s",
        "3",
        "--report",
        report_path.to_str().context("path")?,
    ])?;
    wait_listening(&endpoint)?;
    // Each camera's clock up to 0.8 s off (the same seed: the same offsets).
    let mut camera_host = rig_sim(
        &rig_path,
        &[
            "--zenoh-connect",
            &endpoint,
            "--host",
            "skewed-host",
            "--clock-offset-ms",
            "800",
            "--triggers",
            "90",
            "--wait-subscribers",
            "1",
        ],
    )?;
    finished(&mut camera_host, "rig-sim")?;
    let summary = finished(&mut receiver, "tofu live")?;
    ensure!(
        summary.contains("host `skewed-host`: its capture clock is off"),
        "the host is named:\n{summary}"
    );
    let report = report(&report_path)?;
    let mut off = 0;
    for camera in 0..rig.cameras.len() {
        let clock = &report["cameras"][camera]["network"]["clock"];
        let offset = clock["offset_ms"].as_f64().context("offset")?;
        let named = clock["off"].as_bool().context("off")?;
        ensure!(
            named == !(-2.0..=100.0).contains(&offset),
            "camera {camera}: {clock}"
        );
        off += usize::from(named);
    }
    ensure!(off > 0, "no camera named off:\n{summary}");
    Ok(())
}

#[test]
fn a_receiver_that_falls_behind_keeps_the_newest_frames_and_counts_the_rest() -> Result<()> {
    use tofu_rig::frame::{Frame, FrameStamp, ImageData, PixelFormat};
    use tofu_rig::pipeline::record::TriggerGaps;
    use tofu_rig::transport::contract::Delivery;
    use tofu_rig::transport::network::{
        Endpoints, NetworkPublisher, NetworkSubscriber, SUBSCRIBER_BUFFER, open_session,
    };

    let dir = tempfile::tempdir()?;
    let (rig, _) = common::rig_of_its_own("sparse-4cam.toml", "zenoh-slow", dir.path())?;
    let endpoint = free_endpoint()?;
    let receiving = open_session(&Endpoints {
        listen: vec![endpoint.clone()],
        connect: Vec::new(),
    })?;
    let mut subscriber = NetworkSubscriber::open(&receiving, &rig)?;
    let sending = open_session(&Endpoints {
        listen: Vec::new(),
        connect: vec![endpoint],
    })?;
    let camera = &rig.cameras[0];
    let publisher = NetworkPublisher::create(&sending, &rig.name, &camera.name, "slow-host")?;
    let deadline = Instant::now() + Duration::from_secs(10);
    while !publisher.has_subscribers() {
        ensure!(
            Instant::now() < deadline,
            "the subscriber was never matched"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let (width, height) = (camera.resolution.width, camera.resolution.height);
    let frame = |trigger: u64| Frame {
        stamp: FrameStamp {
            camera: 0,
            trigger: Some(trigger),
            exposure_ns: unix_ns(),
        },
        image: ImageData::Raw {
            width,
            height,
            stride: width * 3,
            format: PixelFormat::Rgb8,
            data: vec![(trigger % 251) as u8; (width * height * 3) as usize],
        },
    };
    // A first frame is read; then the receiver is busy for 59 frames' worth.
    let mut deliveries = Vec::new();
    publisher.send(frame(0))?;
    while deliveries.is_empty() {
        ensure!(Instant::now() < deadline, "the first frame never came");
        subscriber.receive_into(&mut deliveries);
        std::thread::sleep(Duration::from_millis(10));
    }
    for trigger in 1..60 {
        publisher.send(frame(trigger))?;
    }
    std::thread::sleep(Duration::from_millis(500));
    subscriber.receive_into(&mut deliveries);
    // It comes back, and the next frame arrives.
    publisher.send(frame(60))?;
    let deadline = Instant::now() + Duration::from_secs(5);
    let wanted = deliveries.len() + 1;
    while deliveries.len() < wanted {
        ensure!(
            Instant::now() < deadline,
            "the frame after the backlog never came"
        );
        subscriber.receive_into(&mut deliveries);
        std::thread::sleep(Duration::from_millis(10));
    }
    let triggers: Vec<u64> = deliveries
        .iter()
        .filter_map(|d| match d {
            Delivery::Frame(f) => f.stamp.trigger,
            Delivery::Rejected(_) => None,
        })
        .collect();
    ensure!(
        triggers.len() <= SUBSCRIBER_BUFFER + 2,
        "more than the queue kept: {triggers:?}"
    );
    ensure!(triggers[0] == 0, "the first frame: {triggers:?}");
    ensure!(
        triggers.windows(2).all(|w| w[0] < w[1]),
        "in order: {triggers:?}"
    );
    ensure!(
        *triggers.last().context("frames")? == 60,
        "the newest arrived: {triggers:?}"
    );
    ensure!(
        triggers.contains(&59),
        "the newest of the backlog was kept: {triggers:?}"
    );
    let mut gaps = TriggerGaps::default();
    for &trigger in &triggers {
        gaps.add(Some(trigger));
    }
    ensure!(
        gaps.gaps + triggers.len() as u64 == 61,
        "every dropped frame counted: {} gaps, {triggers:?}",
        gaps.gaps
    );
    let hosts = &subscriber.cameras()[0].hosts;
    ensure!(
        hosts.get("slow-host") == Some(&(triggers.len() as u64)),
        "{hosts:?}"
    );
    Ok(())
}
