//! `tofu record`: subscribe to a live rig (iceoryx2 or Zenoh) and write every frame
//! into an MCAP recording (same schemas and calibration as synthetic ones).
//!
//! Two threads: this one drains the shared-memory queues (iceoryx2 ports stay
//! on the thread that made them) and hands frames over a bounded channel to
//! a writer thread that encodes and writes them. When the writer falls behind,
//! the channel fills, draining pauses and the oldest frames are overwritten in
//! shared memory; such losses show as trigger gaps, counted per camera.
//! Stopping (limits, idle timeout, SIGINT, SIGTERM) closes the file properly.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use super::live_rig::{LiveRig, LiveRigError, Transport};
use crate::frame::Frame;
use crate::recording::{
    ChunkCompression, ImageFormat, RecordingOptions, RecordingWriteError, RecordingWriter,
    encode_image,
};
use crate::rig::Rig;
use crate::transport::contract::{Delivery, ReceiveCounts};

/// When a live recording stops (whichever comes first; SIGINT/SIGTERM always).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StopWhen {
    /// Every camera has delivered this many frames.
    pub frames_per_camera: Option<u64>,
    /// This long after the first frame.
    pub duration: Option<Duration>,
    /// No frame for this long, once frames have arrived.
    pub idle: Option<Duration>,
}

/// Options of a live recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveRecordOptions {
    /// How images are stored.
    pub image_format: ImageFormat,
    /// When to stop.
    pub stop: StopWhen,
    /// How chunks are compressed (LZ4 keeps up with raw frames live).
    pub chunk_compression: ChunkCompression,
    /// Frames buffered between the receiving and the writing thread
    /// (default: [`record_queue_frames`]).
    pub queue_frames: usize,
}

/// The recorder's queue by default: this long of the rig's frames, so that
/// a writer held up by a loaded machine (a parallel build, a model using every
/// core) catches up instead of the frames being overwritten in shared
/// memory. Memory is spent only while the writer is behind.
pub const RECORD_BUFFER: Duration = Duration::from_secs(2);

/// Frames in [`RECORD_BUFFER`] of `rig` (every camera at its frame rate).
pub fn record_queue_frames(rig: &Rig) -> usize {
    let frames = rig.cameras.len() as f64 * rig.fps * RECORD_BUFFER.as_secs_f64();
    (frames.ceil() as usize).max(1)
}

/// Why recording stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum StopReason {
    /// Every camera delivered the requested frames.
    FrameLimit,
    /// The requested duration passed.
    Duration,
    /// No frames arrived for the idle timeout.
    Idle,
    /// SIGINT or SIGTERM.
    Signal,
    /// The stage frames are handed to stopped on an error, which it reports.
    ConsumerFailed,
}

/// Per-camera accounting of a live recording.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LiveCameraCounts {
    /// Frames written.
    pub written: u64,
    /// Triggers skipped between consecutive frames (lost before or in transport).
    pub trigger_gaps: u64,
    /// What its service delivered: frames, frames refused for their header
    /// (by reason), failed receives.
    pub received: ReceiveCounts,
}

/// What a live recording did.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveRecordReport {
    /// Per camera, rig order.
    pub cameras: Vec<LiveCameraCounts>,
    /// Why it stopped.
    pub stopped_by: StopReason,
    /// From the first frame to the last, seconds.
    pub seconds: f64,
    /// Bytes of pixel data received.
    pub pixel_bytes: u64,
    /// Per camera, why its service could not be opened (recorded without it).
    pub unavailable: Vec<Option<String>>,
}

/// Why a live recording failed (what was written up to then is closed properly
/// where the file could still be written).
#[derive(Debug, thiserror::Error)]
pub enum LiveRecordError {
    /// The transport could not be opened.
    #[error(transparent)]
    Transport(#[from] LiveRigError),
    /// The recording could not be written.
    #[error(transparent)]
    Write(#[from] RecordingWriteError),
}

/// Records the live rig, its frames over `transport`, into `path` until
/// `options.stop` says so.
pub fn record_live(
    rig: &Rig,
    transport: &Transport,
    path: &Path,
    options: &LiveRecordOptions,
) -> Result<LiveRecordReport, LiveRecordError> {
    let mut subscriber = LiveRig::open(rig, transport, "tofu-record")?;
    let (sender, receiver) = crossbeam_channel::bounded::<Frame>(options.queue_frames.max(1));
    let format = options.image_format;

    std::thread::scope(|scope| {
        let writing = scope.spawn(move || {
            write_frames(path, rig, format, options.chunk_compression, receiver, None)
        });
        let received = receive_frames(
            &mut subscriber,
            &options.stop,
            &mut |delivery| match delivery {
                Delivery::Frame(frame) => sender.send(frame).is_ok(),
                Delivery::Rejected(_) => true, // counted by the subscriber
            },
        );
        drop(sender);
        let written = writing.join().expect("the writer thread does not panic")?;
        let mut counts = received.counts;
        for (camera, count) in counts.iter_mut().enumerate() {
            count.written = written[camera];
            count.received = subscriber.counts()[camera].clone();
        }
        Ok(LiveRecordReport {
            cameras: counts,
            stopped_by: received.stopped_by,
            seconds: received.seconds,
            pixel_bytes: received.pixel_bytes,
            unavailable: subscriber.unavailable(),
        })
    })
}

/// Triggers skipped between one camera's consecutive frames: frames lost
/// before or in transport.
#[derive(Debug, Clone, Copy, Default)]
pub struct TriggerGaps {
    last: Option<u64>,
    /// Triggers skipped so far.
    pub gaps: u64,
}

impl TriggerGaps {
    /// The next frame's trigger (none: untriggered, nothing to count).
    pub fn add(&mut self, trigger: Option<u64>) {
        if let (Some(trigger), Some(last)) = (trigger, self.last) {
            self.gaps += trigger.saturating_sub(last + 1);
        }
        self.last = trigger.or(self.last);
    }
}

/// What a receive loop saw.
pub struct Received {
    /// Why receiving stopped.
    pub stopped_by: StopReason,
    /// From the first frame to the last, seconds.
    pub seconds: f64,
    /// Bytes of raw pixels received.
    pub pixel_bytes: u64,
    /// Per camera: trigger gaps (`written` and `received` left to the caller).
    pub counts: Vec<LiveCameraCounts>,
}

/// Drains the rig's shared-memory queues into `on_delivery` until `stop`
/// says so, a signal arrives, or `on_delivery` returns false (its consumer
/// is gone).
pub(crate) fn receive_frames(
    subscriber: &mut LiveRig,
    stop: &StopWhen,
    on_delivery: &mut dyn FnMut(Delivery) -> bool,
) -> Received {
    let cameras = subscriber.counts().len();
    let mut counts = vec![LiveCameraCounts::default(); cameras];
    let mut received = vec![0u64; cameras];
    let mut gaps = vec![TriggerGaps::default(); cameras];
    let mut first_frame: Option<Instant> = None;
    let mut last_frame = Instant::now();
    let mut pixel_bytes = 0u64;
    let mut batch = Vec::new();
    let mut consumer_gone = false;
    let reason = loop {
        // Also the place where SIGINT / SIGTERM are noticed.
        if !subscriber.wait(Duration::from_millis(1)) {
            break StopReason::Signal;
        }
        if consumer_gone {
            break StopReason::ConsumerFailed;
        }
        // A refused frame is activity too: the idle timeout and the
        // duration run from it, so a rig whose every frame is refused ends.
        if subscriber.receive_into(&mut batch) > 0 {
            last_frame = Instant::now();
            first_frame.get_or_insert(last_frame);
        }
        for delivery in batch.drain(..) {
            if let Delivery::Frame(frame) = &delivery {
                let camera = frame.stamp.camera;
                received[camera] += 1;
                gaps[camera].add(frame.stamp.trigger);
                counts[camera].trigger_gaps = gaps[camera].gaps;
                if let crate::frame::ImageData::Raw { data, .. } = &frame.image {
                    pixel_bytes += data.len() as u64;
                }
            }
            if !consumer_gone && !on_delivery(delivery) {
                consumer_gone = true;
            }
        }
        let Some(first) = first_frame else { continue };
        if stop
            .frames_per_camera
            .is_some_and(|n| received.iter().all(|&r| r >= n))
        {
            break StopReason::FrameLimit;
        }
        if stop.duration.is_some_and(|d| first.elapsed() >= d) {
            break StopReason::Duration;
        }
        if stop.idle.is_some_and(|d| last_frame.elapsed() >= d) {
            break StopReason::Idle;
        }
    };
    Received {
        stopped_by: reason,
        seconds: first_frame.map_or(0.0, |f| (last_frame - f).as_secs_f64()),
        pixel_bytes,
        counts,
    }
}

/// Writes frames as they come. The file is created at the first frame, which
/// says whether frames carry trigger counters (else at the end, empty).
pub(crate) fn write_frames(
    path: &Path,
    rig: &Rig,
    format: ImageFormat,
    chunk_compression: ChunkCompression,
    frames: crossbeam_channel::Receiver<Frame>,
    metadata: Option<(&str, &BTreeMap<String, String>)>,
) -> Result<Vec<u64>, RecordingWriteError> {
    let mut written = vec![0u64; rig.cameras.len()];
    let first = frames.recv().ok();
    let now_ns = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let start_ns = first
        .as_ref()
        .map_or(now_ns, |f| f.stamp.exposure_ns.min(now_ns));
    let has_triggers = first.as_ref().is_some_and(|f| f.stamp.trigger.is_some());
    let options = RecordingOptions {
        image_format: format,
        chunk_compression,
        start_time_ns: start_ns,
        sequence_is_trigger: has_triggers,
    };
    let mut writer = RecordingWriter::create(path, rig, &options)?;
    if let Some((name, entries)) = metadata {
        writer.write_metadata(name, entries)?;
    }
    let mut failure = None;
    // How far behind the writer fell: the diagnosis of frames lost to it.
    let mut peak_backlog = 0;
    for frame in first.into_iter().chain(&frames) {
        peak_backlog = peak_backlog.max(frames.len());
        let camera = frame.stamp.camera;
        let stamp = frame.stamp;
        let result = encode_image(
            format,
            rig.cameras[camera].name.clone(),
            stamp.exposure_ns,
            &frame.image,
        )
        .map_err(|message| RecordingWriteError::Io {
            path: writer.path().to_string(),
            message: format!("camera `{}`: {message}", rig.cameras[camera].name),
        })
        .and_then(|encoded| {
            writer.write_image(
                camera,
                stamp.trigger.unwrap_or(0) as u32,
                stamp.exposure_ns,
                &encoded,
            )
        });
        match result {
            Ok(()) => written[camera] += 1,
            Err(e) => {
                failure = Some(e);
                break;
            }
        }
    }
    let rig_rate = rig.cameras.len() as f64 * rig.fps;
    tracing::info!(
        "recorder: {} frames written; its queue held at most {peak_backlog} of {} frames ({:.2} s of the rig's)",
        written.iter().sum::<u64>(),
        frames.capacity().unwrap_or(0),
        peak_backlog as f64 / rig_rate.max(1e-9)
    );
    // Close the file whatever happened, so what was written stays readable.
    let finished = writer.finish();
    match failure {
        Some(e) => Err(e),
        None => finished.map(|_| written),
    }
}
