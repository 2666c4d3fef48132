//! Frames between hosts over Zenoh (TCP): the same contract as the iceoryx2
//! services ([`super::contract`]), one key per camera
//! (`tofu/<rig>/<camera>/frames`), each message the 40-byte header
//! (little-endian) followed by the payload, encoding
//! `application/octet-stream;tofu_rig::FrameHeader.v1` (another schema is
//! another version: refused, never misread) and the sending host's name as
//! the attachment.
//!
//! Queues are bounded and the newest frame wins at both ends: publishers
//! drop a frame the link cannot take (congestion control `Drop`), each
//! subscriber keeps the newest [`SUBSCRIBER_BUFFER`] frames per camera; what
//! was dropped shows as a gap in the trigger counter, counted per camera.
//! Peers connect to the configured endpoints and retry every
//! [`RECONNECT_MAX`] at most, so a host that comes back resumes within a
//! second. Per camera, the receiver also tracks how the camera's exposure
//! clock stands against its own ([`ClockCheck`]).

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Serialize;
use zenoh::Wait;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Sample;

use super::contract::{
    Delivery, FrameHeader, HAS_TRIGGER, HEADER_TYPE_NAME, HeaderProblem, PIXEL_FORMAT_JPEG,
    RawPixels, ReceiveCounts, Rejection, frame_key, frame_of, unix_now_ns,
};
use crate::frame::{Frame, ImageData};
use crate::rig::Rig;

/// Frames kept per camera at the receiver before the oldest is dropped.
pub const SUBSCRIBER_BUFFER: usize = 8;

/// The longest wait between two attempts to reach a configured endpoint.
pub const RECONNECT_MAX: Duration = Duration::from_millis(500);

/// Where a Zenoh peer listens and what it connects to (Zenoh endpoints,
/// e.g. `tcp/0.0.0.0:7447`, `tcp/10.0.0.5:7447`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Endpoints {
    /// Endpoints to accept connections on.
    pub listen: Vec<String>,
    /// Endpoints to connect to (retried until they answer).
    pub connect: Vec<String>,
}

/// Why the network transport could not be used.
#[derive(Debug, thiserror::Error)]
#[error("zenoh {what}: {problem}")]
pub struct NetworkError {
    /// What was being set up (a session, a camera's key).
    pub what: String,
    /// What failed.
    pub problem: String,
}

fn network_error(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> NetworkError {
    let what = what.into();
    move |e| NetworkError {
        what,
        problem: e.to_string(),
    }
}

/// The encoding every frame message carries.
fn frame_encoding() -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(HEADER_TYPE_NAME)
}

/// Opens a Zenoh peer session on `endpoints`. Multicast scouting is off:
/// hosts find each other through the endpoints given, nothing else.
pub fn open_session(endpoints: &Endpoints) -> Result<zenoh::Session, NetworkError> {
    let mut config = zenoh::Config::default();
    let list = |endpoints: &[String]| serde_json::to_string(endpoints).expect("strings");
    let settings = [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("listen/endpoints", list(&endpoints.listen)),
        ("connect/endpoints", list(&endpoints.connect)),
        // Start without waiting for a host that is not up yet, keep trying.
        ("connect/timeout_ms", "1000".to_string()),
        ("connect/exit_on_failure", "false".to_string()),
        (
            "connect/retry",
            format!(
                "{{\"period_init_ms\": 100, \"period_max_ms\": {}, \"period_increase_factor\": 2}}",
                RECONNECT_MAX.as_millis()
            ),
        ),
        // Frames are hundreds of kB in 64 kB fragments, a frame set arrives
        // as a burst: the longest transmission queue Zenoh allows for their
        // priority, and a receive buffer for large messages.
        ("transport/link/tx/queue/size/data_high", "16".to_string()),
        // A frame's fragments may wait this long for room (a busy host's
        // sending thread) before the frame is dropped: µs.
        (
            "transport/link/tx/queue/congestion_control/drop/max_wait_before_drop_fragments",
            "250000".to_string(),
        ),
        (
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            "10000".to_string(),
        ),
        ("transport/link/rx/buffer_size", "16777216".to_string()),
    ];
    for (key, value) in settings {
        config
            .insert_json5(key, &value)
            .map_err(network_error(format!("configuration `{key}` = {value}")))?;
    }
    zenoh::open(config).wait().map_err(network_error(format!(
        "session (listen {:?}, connect {:?})",
        endpoints.listen, endpoints.connect
    )))
}

/// The sending side for one camera over the network.
pub struct NetworkPublisher {
    publisher: Publisher<'static>,
    host: String,
}

impl NetworkPublisher {
    /// Declares camera `camera`'s key of rig `rig`; `host` names the sending
    /// host in every message.
    pub fn create(
        session: &zenoh::Session,
        rig: &str,
        camera: &str,
        host: &str,
    ) -> Result<NetworkPublisher, NetworkError> {
        let key = frame_key(rig, camera);
        let publisher = session
            .declare_publisher(key.clone())
            .encoding(frame_encoding())
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::DataHigh)
            .wait()
            .map_err(network_error(format!("publisher `{key}`")))?;
        Ok(NetworkPublisher {
            publisher,
            host: host.to_string(),
        })
    }

    /// Sends a frame (raw rows or a JPEG file) with its stamp; its pixels
    /// go to Zenoh as they are, not copied. A frame the link cannot take
    /// now is dropped by Zenoh (the receiver sees the gap).
    pub fn send(&self, frame: Frame) -> Result<(), NetworkError> {
        let header = header_of(&frame);
        let payload = match frame.image {
            ImageData::Raw { data, .. } => data,
            ImageData::Jpeg(bytes) => bytes,
            ImageData::Png(_) => Vec::new(),
        };
        self.put(&header, ZBytes::from(payload))
    }

    /// Sends raw pixel rows from a grabber's buffer (as
    /// `ipc::CameraPublisher::publish` does over shared memory).
    pub fn publish(
        &self,
        trigger: Option<u64>,
        exposure_ns: u64,
        image: &RawPixels,
    ) -> Result<(), NetworkError> {
        let header = FrameHeader {
            pixel_format: image.format as u32,
            width: image.width,
            height: image.height,
            stride: image.stride,
            flags: if trigger.is_some() { HAS_TRIGGER } else { 0 },
            reserved: 0,
            trigger: trigger.unwrap_or(0),
            exposure_ns,
        };
        self.put(&header, ZBytes::from(image.pixels.to_vec()))
    }

    /// Whether a subscriber anywhere on the network matches this camera's key.
    pub fn has_subscribers(&self) -> bool {
        self.publisher
            .matching_status()
            .wait()
            .is_ok_and(|status| status.matching())
    }

    fn put(&self, header: &FrameHeader, payload: ZBytes) -> Result<(), NetworkError> {
        let mut message = ZBytes::writer();
        message.append(ZBytes::from(header.to_le_bytes().to_vec()));
        message.append(payload);
        self.publisher
            .put(message.finish())
            .attachment(self.host.as_str())
            .wait()
            .map_err(network_error(format!(
                "put on `{}`",
                self.publisher.key_expr()
            )))
    }
}

/// The contract's header for `frame`.
fn header_of(frame: &Frame) -> FrameHeader {
    let flags = if frame.stamp.trigger.is_some() {
        HAS_TRIGGER
    } else {
        0
    };
    let (pixel_format, width, height, stride) = match &frame.image {
        ImageData::Raw {
            width,
            height,
            stride,
            format,
            ..
        } => (*format as u32, *width, *height, *stride),
        // The size the header states is the file's own (0×0 for a file that
        // does not decode: refused at the receiver with its reason). PNG is
        // not part of the contract: sent as an empty JPEG, refused too.
        ImageData::Jpeg(_) => {
            let (width, height) = frame.image.dimensions().unwrap_or((0, 0));
            (PIXEL_FORMAT_JPEG, width, height, 0)
        }
        ImageData::Png(_) => (PIXEL_FORMAT_JPEG, 0, 0, 0),
    };
    FrameHeader {
        pixel_format,
        width,
        height,
        stride,
        flags,
        reserved: 0,
        trigger: frame.stamp.trigger.unwrap_or(0),
        exposure_ns: frame.stamp.exposure_ns,
    }
}

/// How one camera's exposure clock stands against the receiving host's:
/// arrival minus exposure per frame, which is the link's latency plus the
/// clock offset. Its low percentile over recent frames estimates the offset
/// (plus the shortest latency), its trend the drift.
#[derive(Debug, Clone, Default)]
pub struct ClockCheck {
    /// (arrival s since the first frame, arrival − exposure ms), recent frames.
    recent: std::collections::VecDeque<(f64, f64)>,
    first_arrival_ns: Option<u64>,
}

/// Frames a clock estimate looks back over (30 s at 30 fps).
const CLOCK_WINDOW: usize = 900;

/// A drift is estimated over at least this long of frames: over shorter
/// spans the senders' scheduling jitter reads as hundreds of ppm.
const DRIFT_SPAN_S: f64 = 10.0;

/// A camera clock more than this behind the receiver (or any amount ahead
/// of it beyond the tolerance) is named as off.
pub const CLOCK_BEHIND_LIMIT_MS: f64 = 100.0;
/// Exposure stamps may lead the receiver's clock by this much (two clocks
/// that are each disciplined to within a millisecond).
pub const CLOCK_AHEAD_LIMIT_MS: f64 = 2.0;

/// One camera's clock against the receiver's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClockEstimate {
    /// Arrival minus exposure, 5th percentile of recent frames, ms: the
    /// clock offset plus the shortest latency (negative: the camera's
    /// clock is ahead of the receiver's).
    pub offset_ms: f64,
    /// Arrival minus exposure, median, ms.
    pub median_ms: f64,
    /// How fast the offset changes, µs per s (ppm); none before
    /// [`DRIFT_SPAN_S`] of frames.
    pub drift_ppm: Option<f64>,
    /// The camera's clock is off: ahead of the receiver, or further behind
    /// than [`CLOCK_BEHIND_LIMIT_MS`] (or a link that slow).
    pub off: bool,
}

impl ClockCheck {
    fn add(&mut self, exposure_ns: u64, arrival_ns: u64) {
        let first = *self.first_arrival_ns.get_or_insert(arrival_ns);
        let since = arrival_ns.saturating_sub(first) as f64 * 1e-9;
        let lag_ms = (arrival_ns as i128 - exposure_ns as i128) as f64 * 1e-6;
        if self.recent.len() == CLOCK_WINDOW {
            self.recent.pop_front();
        }
        self.recent.push_back((since, lag_ms));
    }

    /// The estimate from recent frames (`None` before the first).
    pub fn estimate(&self) -> Option<ClockEstimate> {
        if self.recent.is_empty() {
            return None;
        }
        let mut lags: Vec<f64> = self.recent.iter().map(|&(_, lag)| lag).collect();
        lags.sort_by(f64::total_cmp);
        let at = |q: f64| lags[((lags.len() - 1) as f64 * q).round() as usize];
        let (offset_ms, median_ms) = (at(0.05), at(0.5));
        Some(ClockEstimate {
            offset_ms,
            median_ms,
            drift_ppm: self.drift_ppm(),
            off: offset_ms < -CLOCK_AHEAD_LIMIT_MS || offset_ms > CLOCK_BEHIND_LIMIT_MS,
        })
    }

    /// Least-squares slope of the lag over arrival time, ms/s = 1000 ppm.
    fn drift_ppm(&self) -> Option<f64> {
        let (first, last) = (self.recent.front()?, self.recent.back()?);
        if last.0 - first.0 < DRIFT_SPAN_S {
            return None;
        }
        let n = self.recent.len() as f64;
        let (sx, sy) = self
            .recent
            .iter()
            .fold((0.0, 0.0), |(sx, sy), &(x, y)| (sx + x, sy + y));
        let (mx, my) = (sx / n, sy / n);
        let (sxy, sxx) = self.recent.iter().fold((0.0, 0.0), |(sxy, sxx), &(x, y)| {
            (sxy + (x - mx) * (y - my), sxx + (x - mx) * (x - mx))
        });
        Some(sxy / sxx * 1e3)
    }
}

/// What the receiver knows of one camera on the network.
#[derive(Debug, Clone, Default, Serialize)]
pub struct NetworkCamera {
    /// The hosts its frames came from (attachment), with frame counts.
    pub hosts: BTreeMap<String, u64>,
    /// Its clock against the receiver's, once frames arrived.
    pub clock: Option<ClockEstimate>,
}

/// The receiving side over the network: one subscriber per camera of a rig.
pub struct NetworkSubscriber {
    subscribers: Vec<Subscriber<RingChannelHandler<Sample>>>,
    keys: Vec<String>,
    resolutions: Vec<(u32, u32)>,
    encoding: String,
    counts: Vec<ReceiveCounts>,
    clocks: Vec<ClockCheck>,
    hosts: Vec<BTreeMap<String, u64>>,
}

impl NetworkSubscriber {
    /// Subscribes to every camera of `rig` on `session`.
    pub fn open(session: &zenoh::Session, rig: &Rig) -> Result<NetworkSubscriber, NetworkError> {
        let keys: Vec<String> = rig
            .cameras
            .iter()
            .map(|c| frame_key(&rig.name, &c.name))
            .collect();
        let subscribers = keys
            .iter()
            .map(|key| {
                session
                    .declare_subscriber(key.clone())
                    .with(RingChannel::new(SUBSCRIBER_BUFFER))
                    .wait()
                    .map_err(network_error(format!("subscriber `{key}`")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let cameras = rig.cameras.len();
        Ok(NetworkSubscriber {
            subscribers,
            keys,
            resolutions: rig
                .cameras
                .iter()
                .map(|c| (c.resolution.width, c.resolution.height))
                .collect(),
            encoding: frame_encoding().to_string(),
            counts: vec![ReceiveCounts::default(); cameras],
            clocks: vec![ClockCheck::default(); cameras],
            hosts: vec![BTreeMap::new(); cameras],
        })
    }

    /// Per camera, what was received.
    pub fn counts(&self) -> &[ReceiveCounts] {
        &self.counts
    }

    /// Per camera, the hosts its frames came from and its clock.
    pub fn cameras(&self) -> Vec<NetworkCamera> {
        self.hosts
            .iter()
            .zip(&self.clocks)
            .map(|(hosts, clock)| NetworkCamera {
                hosts: hosts.clone(),
                clock: clock.estimate(),
            })
            .collect()
    }

    /// Moves every queued frame of every camera into `out`, one frame of
    /// each camera in turn (a backlog comes out in time order). Returns how
    /// many were added.
    pub fn receive_into(&mut self, out: &mut Vec<Delivery>) -> usize {
        let before = out.len();
        let mut draining = vec![true; self.subscribers.len()];
        while draining.iter().any(|&d| d) {
            for camera in 0..self.subscribers.len() {
                if !draining[camera] {
                    continue;
                }
                match self.subscribers[camera].try_recv() {
                    Ok(Some(sample)) => out.push(self.delivery(camera, &sample)),
                    Ok(None) => draining[camera] = false,
                    Err(e) => {
                        if self.counts[camera].receive_errors == 0 {
                            tracing::warn!("{}: receive failed: {e}", self.keys[camera]);
                        }
                        self.counts[camera].receive_errors += 1;
                        draining[camera] = false;
                    }
                }
            }
        }
        out.len() - before
    }

    fn delivery(&mut self, camera: usize, sample: &Sample) -> Delivery {
        let now_ns = unix_now_ns();
        let message = sample.payload().to_bytes();
        let host = sample
            .attachment()
            .and_then(|a| a.try_to_string().ok().map(|s| s.into_owned()))
            .unwrap_or_else(|| "(unnamed host)".to_string());
        *self.hosts[camera].entry(host).or_default() += 1;
        let encoding = sample.encoding().to_string();
        let framed = if encoding != self.encoding {
            Err((
                HeaderProblem::Contract,
                format!("encoding `{encoding}`, expected `{}`", self.encoding),
            ))
        } else {
            FrameHeader::split_le_bytes(&message)
                .ok_or_else(|| {
                    (
                        HeaderProblem::Contract,
                        format!("{} bytes, shorter than the 40-byte header", message.len()),
                    )
                })
                .and_then(|(header, payload)| {
                    frame_of(camera, self.resolutions[camera], now_ns, &header, payload)
                })
        };
        let counts = &mut self.counts[camera];
        match framed {
            Ok(frame) => {
                counts.frames += 1;
                self.clocks[camera].add(frame.stamp.exposure_ns, now_ns);
                Delivery::Frame(frame)
            }
            Err((problem, detail)) => {
                if counts.rejected_frames() == 0 {
                    tracing::warn!("{}: frame refused, {problem}: {detail}", self.keys[camera]);
                }
                counts.reject(problem, &detail);
                Delivery::Rejected(Rejection {
                    camera,
                    problem,
                    detail,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clock_ahead_or_far_behind_is_named_and_drift_is_measured() {
        let base = 1_800_000_000_000_000_000u64;
        let estimate = |lead_ms: f64, drift_ppm: f64| {
            let mut check = ClockCheck::default();
            for i in 0..600u64 {
                let arrival = base + i * 33_333_333;
                let lag_ms = 1.5 - lead_ms + drift_ppm * 1e-3 * (i as f64 / 30.0);
                let exposure = (arrival as f64 - lag_ms * 1e6) as u64;
                check.add(exposure, arrival);
            }
            check.estimate().expect("frames")
        };
        let good = estimate(0.0, 0.0);
        assert!((good.offset_ms - 1.5).abs() < 0.01 && !good.off, "{good:?}");
        let ahead = estimate(40.0, 0.0);
        assert!(ahead.off && ahead.offset_ms < -38.0, "{ahead:?}");
        let behind = estimate(-500.0, 0.0);
        assert!(behind.off, "{behind:?}");
        let drifting = estimate(0.0, 50.0);
        assert!(
            drifting.drift_ppm.is_some_and(|d| (d - 50.0).abs() < 1.0),
            "{drifting:?}"
        );
        // Under ten seconds of frames, no drift is claimed.
        let mut short = ClockCheck::default();
        for i in 0..200u64 {
            short.add(base + i * 33_333_333, base + i * 33_333_333 + 1_500_000);
        }
        assert_eq!(short.estimate().expect("frames").drift_ppm, None);
    }
}
