//! Transport and replay throughput:
//! - iceoryx2: latency from publishing a frame set (8 × 512×376 RGB) on one
//!   thread to having all of it on another, and the sustained frame-set rate;
//! - MCAP replay of the shipped sample: frame sets/s read and synchronized,
//!   and with JPEG decoding, against real time (30 fps).
//!
//! `cargo bench --bench transport`

use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tofu_rig::frame::{ImageData, PixelFormat};
use tofu_rig::recording::{RecordedMessage, Recording, TimeRange};
use tofu_rig::rig::Rig;
use tofu_rig::sync::{SyncConfig, SyncEvent, Synchronizer};
use tofu_rig::transport::ipc::{self, CameraPublisher, RawPixels, RigSubscriber};

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn ipc_latency(rig: &Rig, sets: u64) -> anyhow::Result<()> {
    let mut rig = rig.clone();
    rig.name = format!("bench-{}", std::process::id());
    let cameras = rig.cameras.len();
    let (w, h) = (
        rig.cameras[0].resolution.width,
        rig.cameras[0].resolution.height,
    );
    let pixels = vec![128u8; (w * h * 3) as usize];
    let ready = std::sync::Barrier::new(2);
    let latencies = std::thread::scope(|scope| -> anyhow::Result<Vec<f64>> {
        let rig_ref = &rig;
        let ready_ref = &ready;
        let receiver = scope.spawn(move || -> anyhow::Result<Vec<f64>> {
            let node = ipc::create_node(&format!("bench-sub-{}", std::process::id()))?;
            let mut subscriber = RigSubscriber::open(&node, rig_ref)?;
            ready_ref.wait();
            let mut latest = vec![0u64; sets as usize];
            let mut seen = vec![0usize; sets as usize];
            let mut done = 0;
            let mut batch = Vec::new();
            let deadline = Instant::now() + Duration::from_secs(60);
            while done < sets && Instant::now() < deadline {
                subscriber.receive_into(&mut batch);
                let arrived = now_ns();
                for frame in batch.drain(..) {
                    let set = frame.stamp.trigger.unwrap_or(0) as usize;
                    latest[set] = latest[set].max(arrived - frame.stamp.exposure_ns.min(arrived));
                    seen[set] += 1;
                    if seen[set] == cameras {
                        done += 1;
                    }
                }
            }
            Ok(latest
                .iter()
                .zip(&seen)
                .filter(|(_, s)| **s == cameras)
                .map(|(l, _)| *l as f64 / 1e3)
                .collect())
        });
        let node = ipc::create_node(&format!("bench-pub-{}", std::process::id()))?;
        let publishers: Vec<CameraPublisher> = (0..cameras)
            .map(|i| CameraPublisher::create(&node, rig_ref, i))
            .collect::<Result<_, _>>()?;
        ready.wait();
        std::thread::sleep(Duration::from_millis(50));
        publishers.iter().try_for_each(CameraPublisher::connect)?;
        let image = RawPixels {
            width: w,
            height: h,
            stride: w * 3,
            format: PixelFormat::Rgb8,
            pixels: &pixels,
        };
        let started = Instant::now();
        for trigger in 0..sets {
            let t0 = now_ns();
            for publisher in &publishers {
                publisher.publish(Some(trigger), t0, &image)?;
            }
            // 3 ms between sets: well under any rig's period, no queue overflow.
            std::thread::sleep(Duration::from_millis(3));
        }
        let send_seconds = started.elapsed().as_secs_f64();
        let latencies = receiver.join().expect("receiver thread")?;
        println!(
            "iceoryx2: {sets} sets of {cameras} × {w}×{h} rgb8 published in {send_seconds:.2} s (3 ms pauses)"
        );
        Ok(latencies)
    })?;
    let mut sorted = latencies.clone();
    sorted.sort_by(f64::total_cmp);
    println!(
        "  publish→all received per frame set: p50 {:.1} µs, p95 {:.1} µs, max {:.1} µs ({} of {sets} sets complete)",
        percentile(&sorted, 0.5),
        percentile(&sorted, 0.95),
        sorted.last().copied().unwrap_or(0.0),
        sorted.len()
    );
    Ok(())
}

fn replay_throughput(path: &std::path::Path, decode: bool) -> anyhow::Result<()> {
    let recording = Recording::open(path, None)?;
    let rig = recording.rig().clone();
    let started = Instant::now();
    let mut sync = Synchronizer::new(SyncConfig::for_rig(&rig));
    let mut sets = 0u64;
    let mut count = |events: Vec<SyncEvent<ImageData>>| -> anyhow::Result<()> {
        for event in events {
            if let SyncEvent::Set(set) = event {
                if decode {
                    for (_, image) in set.views.iter().flatten() {
                        std::hint::black_box(image.to_rgb()?);
                    }
                }
                sets += 1;
            }
        }
        Ok(())
    };
    for message in recording.messages(TimeRange::default())? {
        if let RecordedMessage::Frame(frame) = message? {
            count(sync.push(frame.stamp, frame.image))?;
        }
    }
    count(sync.finish())?;
    let seconds = started.elapsed().as_secs_f64();
    let (first, last) = recording.time_span_ns().unwrap_or((0, 0));
    let recorded_seconds = (last - first) as f64 / 1e9 + 1.0 / rig.fps;
    println!(
        "replay {}{}: {sets} frame sets in {seconds:.3} s = {:.1} sets/s ({:.1}× real time)",
        path.display(),
        if decode { " + JPEG decode" } else { "" },
        sets as f64 / seconds,
        recorded_seconds / seconds
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let rig = Rig::load(&root.join("rig-config/synthetic-8cam.toml"))?;
    ipc_latency(&rig, 300)?;
    let sample = root.join("recordings/sample-8cam.mcap");
    replay_throughput(&sample, false)?;
    replay_throughput(&sample, true)?;
    Ok(())
}
