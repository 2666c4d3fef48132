//! `tofu bridge`: forwards the camera services of this host's shared memory
//! (iceoryx2) to Zenoh, so the camera processes stay as they are and the
//! processor may run on another host. Frames keep their header (trigger,
//! exposure stamp); each message names this host. Optionally JPEG-encodes
//! raw frames first, for links slower than raw pixels need.

use std::time::Instant;

use super::live_rig::{LiveRig, LiveRigError, Transport};
use super::record::{StopReason, StopWhen, receive_frames};
use crate::frame::{Frame, ImageData};
use crate::rig::Rig;
use crate::transport::contract::{Delivery, ReceiveCounts};
use crate::transport::network::{self, Endpoints, NetworkError, NetworkPublisher};

/// How long a starting bridge waits for the processor's subscriptions.
const FIRST_SUBSCRIBER_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// What a bridge forwards and where.
#[derive(Debug, Clone)]
pub struct BridgeSettings {
    /// Cameras of the rig that are on this host (all when empty).
    pub cameras: Vec<String>,
    /// Zenoh endpoints: the processor(s) to connect to, or where to listen.
    pub endpoints: Endpoints,
    /// This host's name in every message.
    pub host: String,
    /// JPEG-encode raw frames at this quality before sending.
    pub jpeg_quality: Option<u8>,
    /// When to stop (SIGINT/SIGTERM always).
    pub stop: StopWhen,
}

/// Per camera, what the bridge did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct BridgedCamera {
    /// Camera name.
    pub name: String,
    /// Frames sent on.
    pub forwarded: u64,
    /// Triggers skipped between consecutive frames received here.
    pub trigger_gaps: u64,
    /// Frames that could not be sent (the first error is logged).
    pub send_errors: u64,
    /// What its local service delivered.
    #[serde(flatten)]
    pub received: ReceiveCounts,
}

/// What a bridge run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BridgeReport {
    /// The cameras bridged.
    pub cameras: Vec<BridgedCamera>,
    /// Why it stopped.
    pub stopped_by: StopReason,
    /// From the first frame to the last, seconds.
    pub seconds: f64,
}

/// Why a bridge could not run.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// A camera named on the command line is not in the rig.
    #[error("camera `{camera}` is not in rig `{rig}` (its cameras: {known})")]
    UnknownCamera {
        /// The name given.
        camera: String,
        /// Rig name.
        rig: String,
        /// The rig's camera names.
        known: String,
    },
    /// The local services could not be opened.
    #[error(transparent)]
    Local(#[from] LiveRigError),
    /// Zenoh could not be set up.
    #[error(transparent)]
    Network(#[from] NetworkError),
}

/// The part of `rig` on this host: the cameras named (all when none are).
fn local_cameras(rig: &Rig, names: &[String]) -> Result<Rig, BridgeError> {
    if let Some(unknown) = names
        .iter()
        .find(|n| !rig.cameras.iter().any(|c| &c.name == *n))
    {
        return Err(BridgeError::UnknownCamera {
            camera: unknown.clone(),
            rig: rig.name.clone(),
            known: rig
                .cameras
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        });
    }
    let mut local = rig.clone();
    if !names.is_empty() {
        local.cameras.retain(|c| names.contains(&c.name));
    }
    local.min_views = 1;
    Ok(local)
}

/// Forwards this host's cameras of `rig` until `settings.stop` says so.
pub fn run_bridge(rig: &Rig, settings: &BridgeSettings) -> Result<BridgeReport, BridgeError> {
    let local = local_cameras(rig, &settings.cameras)?;
    let session = network::open_session(&settings.endpoints)?;
    let publishers = local
        .cameras
        .iter()
        .map(|c| NetworkPublisher::create(&session, &rig.name, &c.name, &settings.host))
        .collect::<Result<Vec<_>, _>>()?;
    // The first frames reach a processor that is already up: its
    // subscriptions are waited for briefly before the cameras are read.
    let waiting_since = Instant::now();
    while !publishers.iter().all(NetworkPublisher::has_subscribers)
        && waiting_since.elapsed() < FIRST_SUBSCRIBER_WAIT
    {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let mut services = LiveRig::open(&local, &Transport::SharedMemory, "tofu-bridge")?;
    let mut cameras: Vec<BridgedCamera> = local
        .cameras
        .iter()
        .map(|c| BridgedCamera {
            name: c.name.clone(),
            ..BridgedCamera::default()
        })
        .collect();
    let started = Instant::now();
    let received = receive_frames(&mut services, &settings.stop, &mut |delivery| {
        let Delivery::Frame(frame) = delivery else {
            return true; // counted by the subscriber
        };
        let camera = frame.stamp.camera;
        let sent = compressed(frame, settings.jpeg_quality)
            .and_then(|frame| publishers[camera].send(frame).map_err(|e| e.to_string()));
        match sent {
            Ok(()) => cameras[camera].forwarded += 1,
            Err(e) => {
                if cameras[camera].send_errors == 0 {
                    tracing::warn!("camera `{}`: not forwarded: {e}", cameras[camera].name);
                }
                cameras[camera].send_errors += 1;
            }
        }
        true
    });
    for (c, camera) in cameras.iter_mut().enumerate() {
        camera.trigger_gaps = received.counts[c].trigger_gaps;
        camera.received = services.counts()[c].clone();
    }
    tracing::debug!("bridge ran {:.1} s", started.elapsed().as_secs_f64());
    Ok(BridgeReport {
        cameras,
        stopped_by: received.stopped_by,
        seconds: received.seconds,
    })
}

/// `frame` with its raw pixels JPEG-encoded at `quality` (as it is without).
fn compressed(frame: Frame, quality: Option<u8>) -> Result<Frame, String> {
    let Some(quality) = quality else {
        return Ok(frame);
    };
    if !matches!(frame.image, ImageData::Raw { .. }) {
        return Ok(frame);
    }
    let rgb = frame.image.to_rgb().map_err(|e| e.to_string())?;
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality.clamp(1, 100))
        .encode_image(&rgb)
        .map_err(|e| format!("JPEG encoding failed: {e}"))?;
    Ok(Frame {
        stamp: frame.stamp,
        image: ImageData::Jpeg(jpeg),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_camera_not_in_the_rig_is_named() {
        let rig = Rig::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/sparse-4cam.toml"
        )))
        .expect("shipped rig");
        let only = local_cameras(&rig, &[rig.cameras[1].name.clone()]).expect("known");
        assert_eq!(only.cameras.len(), 1);
        assert_eq!(only.cameras[0].name, rig.cameras[1].name);
        let error = local_cameras(&rig, &["cam99".into()])
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("cam99") && error.contains(&rig.cameras[0].name),
            "{error}"
        );
    }
}
