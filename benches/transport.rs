//! Transport and replay throughput:
//! - iceoryx2 and Zenoh (loopback TCP): latency from publishing a frame set
//!   (8 × 512×376 RGB) on one thread to having all of it on another, at the
//!   rig's 30 sets/s, and how many sets arrived complete;
//! - MCAP replay of the shipped sample: frame sets/s read and synchronized,
//!   and with JPEG decoding, against real time (30 fps);
//! - the live recorder's writer: raw frames (the sample's images) encoded and
//!   written per second by one thread, per chunk compression, against the
//!   rig's rate (cameras × fps).
//!
//! `cargo bench --bench transport`

use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tofu_rig::frame::{ImageData, PixelFormat};
use tofu_rig::pipeline::live_rig::{LiveRig, Transport};
use tofu_rig::recording::{
    ChunkCompression, ImageFormat, RecordedMessage, Recording, RecordingOptions, RecordingWriter,
    TimeRange, encode_image,
};
use tofu_rig::rig::Rig;
use tofu_rig::sync::{SyncConfig, SyncEvent, Synchronizer};
use tofu_rig::transport::contract::Delivery;
use tofu_rig::transport::ipc::{self, CameraPublisher, RawPixels};
use tofu_rig::transport::network::{self, Endpoints, NetworkPublisher};

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// One camera's sending end over either transport.
enum Sender {
    SharedMemory(CameraPublisher),
    Network(NetworkPublisher),
}

/// Latency from publishing a frame set on one thread to having all of it
/// (copied out) on another: over iceoryx2, or over Zenoh on loopback TCP
/// (two sessions, as two hosts would have).
/// `jpeg`: over Zenoh, each frame is this JPEG file instead of raw rows.
fn transport_latency(
    rig: &Rig,
    sets: u64,
    network: bool,
    jpeg: Option<&[u8]>,
    pause: Duration,
) -> anyhow::Result<()> {
    let mut rig = rig.clone();
    rig.name = format!("bench-{}-{}", std::process::id(), network);
    let cameras = rig.cameras.len();
    let (w, h) = (
        rig.cameras[0].resolution.width,
        rig.cameras[0].resolution.height,
    );
    let pixels = vec![128u8; (w * h * 3) as usize];
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let transport = if network {
        Transport::Zenoh(Endpoints {
            listen: vec![endpoint.clone()],
            connect: Vec::new(),
        })
    } else {
        Transport::SharedMemory
    };
    let ready = std::sync::Barrier::new(2);
    // Once everything is sent, the receiver has 2 s more to get it.
    let sent = std::sync::OnceLock::<Instant>::new();
    let latencies = std::thread::scope(|scope| -> anyhow::Result<Vec<f64>> {
        let rig_ref = &rig;
        let ready_ref = &ready;
        let sent_ref = &sent;
        let transport = &transport;
        let receiver = scope.spawn(move || -> anyhow::Result<Vec<f64>> {
            let opened = LiveRig::open(rig_ref, transport, "bench-sub");
            ready_ref.wait();
            let mut subscriber = opened?;
            let mut latest = vec![0u64; sets as usize];
            let mut seen = vec![0usize; sets as usize];
            let mut done = 0;
            let mut batch = Vec::new();
            let deadline = Instant::now() + Duration::from_secs(60);
            let waiting = || {
                Instant::now() < deadline
                    && sent_ref
                        .get()
                        .is_none_or(|t| t.elapsed() < Duration::from_secs(2))
            };
            while done < sets && waiting() {
                subscriber.receive_into(&mut batch);
                let arrived = now_ns();
                for delivery in batch.drain(..) {
                    let Delivery::Frame(frame) = delivery else {
                        continue;
                    };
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
        ready.wait();
        let node = ipc::create_node(&format!("bench-pub-{}", std::process::id()))?;
        let session = if network {
            Some(network::open_session(&Endpoints {
                listen: Vec::new(),
                connect: vec![endpoint.clone()],
            })?)
        } else {
            None
        };
        let publishers: Vec<Sender> = (0..cameras)
            .map(|i| -> anyhow::Result<Sender> {
                Ok(match &session {
                    None => Sender::SharedMemory(CameraPublisher::create(&node, rig_ref, i)?),
                    Some(session) => Sender::Network(NetworkPublisher::create(
                        session,
                        &rig_ref.name,
                        &rig_ref.cameras[i].name,
                        "bench",
                    )?),
                })
            })
            .collect::<anyhow::Result<_>>()?;
        // Until every camera's subscriber is reachable.
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            let connected = publishers.iter().all(|p| match p {
                Sender::SharedMemory(p) => p.subscriber_count() > 0,
                Sender::Network(p) => p.has_subscribers(),
            });
            if connected {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        for publisher in &publishers {
            if let Sender::SharedMemory(p) = publisher {
                p.connect()?;
            }
        }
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
                match publisher {
                    Sender::SharedMemory(p) => {
                        p.publish(Some(trigger), t0, &image)?;
                    }
                    Sender::Network(p) => match jpeg {
                        Some(file) => p.send(tofu_rig::frame::Frame {
                            stamp: tofu_rig::frame::FrameStamp {
                                camera: 0,
                                trigger: Some(trigger),
                                exposure_ns: t0,
                            },
                            image: ImageData::Jpeg(file.to_vec()),
                        })?,
                        None => p.publish(Some(trigger), t0, &image)?,
                    },
                }
            }
            std::thread::sleep(pause);
        }
        let send_seconds = started.elapsed().as_secs_f64();
        let _ = sent.set(Instant::now());
        let latencies = receiver.join().expect("receiver thread")?;
        let frame_bytes = jpeg.map_or(pixels.len(), <[u8]>::len);
        println!(
            "{}: {sets} sets of {cameras} × {w}×{h} {} published in {send_seconds:.2} s ({:.0} ms pauses: {:.1} sets/s, {:.1} MB/s)",
            if network {
                "zenoh over loopback TCP"
            } else {
                "iceoryx2"
            },
            if jpeg.is_some() { "JPEG" } else { "rgb8" },
            pause.as_secs_f64() * 1e3,
            sets as f64 / send_seconds,
            (sets * cameras as u64 * frame_bytes as u64) as f64 / send_seconds / 1e6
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

/// The first JPEG image of a recording (a real frame's size and content).
fn first_jpeg(path: &std::path::Path) -> anyhow::Result<Vec<u8>> {
    let recording = Recording::open(path, None)?;
    for message in recording.messages(TimeRange::default())? {
        if let RecordedMessage::Frame(frame) = message?
            && let ImageData::Jpeg(bytes) = frame.image
        {
            return Ok(bytes);
        }
    }
    anyhow::bail!("{}: no JPEG image", path.display())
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

/// The live recorder's work per frame (`pipeline::record::write_frames`):
/// the copy handed to it, the message encoding, the chunked write.
fn recorder_throughput(
    sample: &std::path::Path,
    frames: usize,
    compression: ChunkCompression,
) -> anyhow::Result<()> {
    let recording = Recording::open(sample, None)?;
    let rig = recording.rig().clone();
    let mut images = Vec::new();
    for message in recording.messages(TimeRange::default())? {
        if let RecordedMessage::Frame(frame) = message? {
            let rgb = frame.image.to_rgb()?;
            let (width, height) = rgb.dimensions();
            images.push((
                frame.stamp.camera,
                ImageData::Raw {
                    width,
                    height,
                    stride: width * 3,
                    format: PixelFormat::Rgb8,
                    data: rgb.into_raw(),
                },
            ));
            if images.len() == 8 * rig.cameras.len() {
                break;
            }
        }
    }
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("recorder.mcap");
    let options = RecordingOptions {
        image_format: ImageFormat::Raw,
        chunk_compression: compression,
        start_time_ns: now_ns(),
        sequence_is_trigger: true,
    };
    let mut writer = RecordingWriter::create(&path, &rig, &options)?;
    let (mut copying, mut encoding, mut writing) = (Duration::ZERO, Duration::ZERO, Duration::ZERO);
    let mut bytes = 0u64;
    let started = Instant::now();
    for i in 0..frames {
        let (camera, image) = &images[i % images.len()];
        let t0 = Instant::now();
        let image = std::hint::black_box(image.clone());
        let t1 = Instant::now();
        let name = rig.cameras[*camera].name.clone();
        let encoded =
            encode_image(ImageFormat::Raw, name, now_ns(), &image).map_err(anyhow::Error::msg)?;
        let t2 = Instant::now();
        let trigger = (i / rig.cameras.len()) as u32;
        writer.write_image(*camera, trigger, now_ns(), &encoded)?;
        let t3 = Instant::now();
        (copying, encoding, writing) = (
            copying + (t1 - t0),
            encoding + (t2 - t1),
            writing + (t3 - t2),
        );
        if let ImageData::Raw { data, .. } = &image {
            bytes += data.len() as u64;
        }
    }
    writer.finish()?;
    let seconds = started.elapsed().as_secs_f64();
    let file = std::fs::metadata(&path)?.len();
    let per_frame = |d: Duration| d.as_secs_f64() * 1e3 / frames as f64;
    let needed = rig.cameras.len() as f64 * rig.fps;
    println!(
        "recorder, raw frames, {compression:?} chunks: {frames} frames in {seconds:.2} s = {:.0} frames/s \
         ({:.1} MB/s of pixels, file {:.0} % of them; the rig needs {needed:.0} frames/s); \
         per frame: copy {:.2} ms, encode {:.2} ms, write {:.2} ms, close {:.0} ms",
        frames as f64 / seconds,
        bytes as f64 / seconds / 1e6,
        100.0 * file as f64 / bytes as f64,
        per_frame(copying),
        per_frame(encoding),
        per_frame(writing),
        (seconds - (copying + encoding + writing).as_secs_f64()) * 1e3,
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let rig = Rig::load(&root.join("rig-config/synthetic-8cam.toml"))?;
    // At the rig's rate (33 ms between sets), then as fast as they go.
    let rig_rate = Duration::from_millis(33);
    transport_latency(&rig, 300, false, None, rig_rate)?;
    transport_latency(&rig, 300, true, None, rig_rate)?;
    let sample_jpeg = first_jpeg(&root.join("recordings/sample-8cam.mcap"))?;
    transport_latency(&rig, 300, true, Some(&sample_jpeg), rig_rate)?;
    // Throughput: shorter pauses until sets no longer arrive complete.
    for pause_ms in [16, 8, 4] {
        let pause = Duration::from_millis(pause_ms);
        transport_latency(&rig, 300, false, None, pause)?;
        transport_latency(&rig, 300, true, None, pause)?;
    }
    let sample = root.join("recordings/sample-8cam.mcap");
    replay_throughput(&sample, false)?;
    replay_throughput(&sample, true)?;
    for compression in [ChunkCompression::Lz4, ChunkCompression::None] {
        recorder_throughput(&sample, 2400, compression)?;
    }
    Ok(())
}
