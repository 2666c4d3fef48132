//! Live frames over iceoryx2 shared memory: one publish-subscribe service per
//! camera, a `#[repr(C)]` header and the pixel bytes as a dynamic slice.
//!
//! Service contract (docs/transport.md states it for other languages; both
//! sides open or create the service with these settings, so either may start
//! first):
//! - name `tofu/<rig>/<camera>/frames` ([`service_name`]): the service alone
//!   says which camera a frame is from;
//! - payload `[u8]` (pixel rows, `stride · height` bytes) with user header
//!   [`FrameHeader`] (type name [`HEADER_TYPE_NAME`], versioned: a header of
//!   another layout is another type, refused when the service is opened);
//! - 1 publisher, up to [`MAX_SUBSCRIBERS`] subscribers, no history;
//! - each subscriber queues [`SUBSCRIBER_BUFFER`] frames; when full, the
//!   oldest is overwritten (safe overflow): a slow consumer sees the newest
//!   frames, and what it missed shows as a gap in the trigger counter;
//! - the publisher's slices start at the camera's `width · height · 3` bytes
//!   and grow (power of two) for larger frames.
//!
//! A frame whose header disagrees with its payload or its camera is not
//! handed on; it is counted per camera with a [`HeaderProblem`].
//!
//! iceoryx2 `ipc::Service` ports are not `Send`: run the receive loop on its
//! own thread and hand frames on.

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory;

pub use super::contract::{
    Delivery, FrameHeader, HAS_TRIGGER, HEADER_TYPE_NAME, HeaderProblem, MAX_CLOCK_DIFFERENCE_NS,
    RawPixels, ReceiveCounts, RejectedFrames, Rejection,
};
use super::contract::{frame_key, frame_of, unix_now_ns};
use crate::rig::Rig;

/// Subscribers per camera service (processor, recorder, viewers).
pub const MAX_SUBSCRIBERS: usize = 4;
/// Frames queued per subscriber before the oldest is overwritten.
pub const SUBSCRIBER_BUFFER: usize = 8;

/// The iceoryx2 service name of a camera's frames.
pub fn service_name(rig: &str, camera: &str) -> String {
    frame_key(rig, camera)
}

/// Why a transport endpoint could not be set up.
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2 service `{service}`: {problem}")]
pub struct TransportOpenError {
    /// Service name (or node, before one exists).
    pub service: String,
    /// What failed.
    pub problem: String,
}

/// Why a frame could not be sent.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    /// The pixel buffer does not match the header.
    #[error("camera {camera}: {problem}")]
    Malformed {
        /// Camera index.
        camera: usize,
        /// What does not match.
        problem: String,
    },
    /// Shared memory could not be loaned or the sample not delivered.
    #[error("camera {camera}: {problem}")]
    Transport {
        /// Camera index.
        camera: usize,
        /// What failed.
        problem: String,
    },
}

/// Creates the iceoryx2 node of this process.
pub fn create_node(name: &str) -> Result<Node<ipc::Service>, TransportOpenError> {
    let error = |problem: String| TransportOpenError {
        service: name.to_string(),
        problem,
    };
    let node_name = NodeName::new(name).map_err(|e| error(format!("invalid node name: {e:?}")))?;
    NodeBuilder::new()
        .name(&node_name)
        .create::<ipc::Service>()
        .map_err(|e| error(format!("cannot create node: {e:?}")))
}

type FramePortFactory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<
    ipc::Service,
    [u8],
    FrameHeader,
>;

fn openservice(
    node: &Node<ipc::Service>,
    rig: &str,
    camera: &str,
) -> Result<FramePortFactory, TransportOpenError> {
    let service = service_name(rig, camera);
    let error = |problem: String| TransportOpenError {
        service: service.clone(),
        problem,
    };
    let name =
        ServiceName::new(&service).map_err(|e| error(format!("invalid service name: {e:?}")))?;
    node.service_builder(&name)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .max_publishers(1)
        .max_subscribers(MAX_SUBSCRIBERS)
        .history_size(0)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| {
            error(format!(
                "cannot open or create ({e:?}): {SERVICE_SETTINGS} (docs/transport.md); a service created by another process with other settings must be recreated with these"
            ))
        })
}

/// The settings every camera service has, as an error message states them.
const SERVICE_SETTINGS: &str = "tofu needs publish-subscribe with payload `[u8]` (type name `u8`) and user header `tofu_rig::FrameHeader.v1` (40 bytes, alignment 8), room for at least 1 publisher and 4 subscribers, history 0, a subscriber buffer of at least 8 frames, safe overflow on";

/// The sending side for one camera: what a grabber process uses.
pub struct CameraPublisher {
    camera_index: usize,
    publisher: Publisher<ipc::Service, [u8], FrameHeader>,
    service: FramePortFactory,
}

impl CameraPublisher {
    /// Opens (or creates) camera `camera_index`'s service of `rig`.
    pub fn create(
        node: &Node<ipc::Service>,
        rig: &Rig,
        camera_index: usize,
    ) -> Result<CameraPublisher, TransportOpenError> {
        let Some(camera) = rig.cameras.get(camera_index) else {
            return Err(TransportOpenError {
                service: rig.name.clone(),
                problem: format!(
                    "no camera {camera_index} in rig `{}` ({} cameras)",
                    rig.name,
                    rig.cameras.len()
                ),
            });
        };
        let service = openservice(node, &rig.name, &camera.name)?;
        let frame_bytes = camera.resolution.width as usize * camera.resolution.height as usize * 3;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(frame_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| TransportOpenError {
                service: service_name(&rig.name, &camera.name),
                problem: format!("cannot create publisher: {e:?}"),
            })?;
        Ok(CameraPublisher {
            camera_index,
            publisher,
            service,
        })
    }

    /// Subscribers currently attached to this camera's service.
    pub fn subscriber_count(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// Connects to subscribers that attached since the last send, so that the
    /// next frames reach them.
    pub fn connect(&self) -> Result<(), PublishError> {
        self.publisher
            .update_connections()
            .map_err(|e| PublishError::Transport {
                camera: self.camera_index,
                problem: format!("cannot connect to subscribers: {e:?}"),
            })
    }

    /// Sends one frame (copied once, into shared memory). Returns how many
    /// subscribers it reached.
    pub fn publish(
        &self,
        trigger: Option<u64>,
        exposure_ns: u64,
        image: &RawPixels,
    ) -> Result<usize, PublishError> {
        let RawPixels {
            width,
            height,
            stride,
            format,
            pixels,
        } = *image;
        let camera = self.camera_index;
        let needed = stride as usize * height as usize;
        if (stride as usize) < width as usize * format.bytes_per_pixel() || pixels.len() != needed {
            return Err(PublishError::Malformed {
                camera,
                problem: format!(
                    "{width}×{height} {} with stride {stride} needs {needed} bytes, got {}",
                    format.encoding(),
                    pixels.len()
                ),
            });
        }
        let transport = |problem: String| PublishError::Transport { camera, problem };
        let mut sample = self
            .publisher
            .loan_slice_uninit(pixels.len())
            .map_err(|e| transport(format!("cannot loan {} bytes: {e:?}", pixels.len())))?;
        *sample.user_header_mut() = FrameHeader {
            pixel_format: format as u32,
            width,
            height,
            stride,
            flags: if trigger.is_some() { HAS_TRIGGER } else { 0 },
            reserved: 0,
            trigger: trigger.unwrap_or(0),
            exposure_ns,
        };
        let sample = sample.write_from_slice(pixels);
        sample
            .send()
            .map_err(|e| transport(format!("cannot send: {e:?}")))
    }
}

type FrameSubscriber = Subscriber<ipc::Service, [u8], FrameHeader>;

/// The receiving side: one subscriber per camera of a rig.
pub struct RigSubscriber {
    /// Per camera (rig order); `None` when its service could not be opened.
    subscribers: Vec<Option<(FrameSubscriber, FramePortFactory)>>,
    /// Per camera, why its service could not be opened.
    unavailable: Vec<Option<String>>,
    /// Service names, rig order.
    services: Vec<String>,
    /// Calibrated (width, height), rig order.
    resolutions: Vec<(u32, u32)>,
    counts: Vec<ReceiveCounts>,
}

impl RigSubscriber {
    /// Subscribes to every camera of `rig` (creating services not yet
    /// there). A camera whose service cannot be opened (created by another
    /// process with other settings) is left out with its reason, logged and
    /// in [`RigSubscriber::unavailable`]; the rig fails only when fewer than
    /// its minimum views remain.
    pub fn open(node: &Node<ipc::Service>, rig: &Rig) -> Result<RigSubscriber, TransportOpenError> {
        let mut subscribers = Vec::with_capacity(rig.cameras.len());
        let mut unavailable = Vec::with_capacity(rig.cameras.len());
        for camera in &rig.cameras {
            let opened = openservice(node, &rig.name, &camera.name).and_then(|service| {
                let subscriber = service
                    .subscriber_builder()
                    .buffer_size(SUBSCRIBER_BUFFER)
                    .create()
                    .map_err(|e| TransportOpenError {
                        service: service_name(&rig.name, &camera.name),
                        problem: format!("cannot create subscriber: {e:?}"),
                    })?;
                Ok((subscriber, service))
            });
            match opened {
                Ok(ports) => {
                    subscribers.push(Some(ports));
                    unavailable.push(None);
                }
                Err(e) => {
                    tracing::warn!("camera `{}` left out: {e}", camera.name);
                    subscribers.push(None);
                    unavailable.push(Some(e.to_string()));
                }
            }
        }
        let open = subscribers.iter().filter(|s| s.is_some()).count();
        if open < rig.min_views.max(1) {
            let (camera, reason) = rig
                .cameras
                .iter()
                .zip(&unavailable)
                .find_map(|(c, r)| r.as_ref().map(|r| (c, r)))
                .expect("a camera failed");
            return Err(TransportOpenError {
                service: service_name(&rig.name, &camera.name),
                problem: format!(
                    "only {open} of {} camera services open (the rig needs {}); the first that failed: {reason}",
                    rig.cameras.len(),
                    rig.min_views
                ),
            });
        }
        Ok(RigSubscriber {
            unavailable,
            counts: vec![ReceiveCounts::default(); subscribers.len()],
            services: rig
                .cameras
                .iter()
                .map(|c| service_name(&rig.name, &c.name))
                .collect(),
            resolutions: rig
                .cameras
                .iter()
                .map(|c| (c.resolution.width, c.resolution.height))
                .collect(),
            subscribers,
        })
    }

    /// Per camera, what was received.
    pub fn counts(&self) -> &[ReceiveCounts] {
        &self.counts
    }

    /// Per camera (rig order), why its service could not be opened.
    pub fn unavailable(&self) -> &[Option<String>] {
        &self.unavailable
    }

    /// Moves every queued frame of every camera into `out` (pixels copied
    /// out of shared memory), one frame of each camera in turn: a backlog of
    /// several triggers comes out in time order, not one camera's queue
    /// after another's. Frames refused for their header come out as
    /// [`Delivery::Rejected`] (and are counted). Returns how many were added.
    pub fn receive_into(&mut self, out: &mut Vec<Delivery>) -> usize {
        let before = out.len();
        let now_ns = unix_now_ns();
        let mut draining = vec![true; self.subscribers.len()];
        while draining.iter().any(|&d| d) {
            for (camera, ports) in self.subscribers.iter().enumerate() {
                let Some((subscriber, _)) = ports else {
                    draining[camera] = false;
                    continue;
                };
                if !draining[camera] {
                    continue;
                }
                let counts = &mut self.counts[camera];
                match subscriber.receive() {
                    Ok(Some(sample)) => {
                        let expected = self.resolutions[camera];
                        match frame_of(
                            camera,
                            expected,
                            now_ns,
                            sample.user_header(),
                            sample.payload(),
                        ) {
                            Ok(frame) => {
                                counts.frames += 1;
                                out.push(Delivery::Frame(frame));
                            }
                            Err((problem, detail)) => {
                                if counts.rejected_frames() == 0 {
                                    tracing::warn!(
                                        "{}: frame refused, {problem}: {detail}",
                                        self.services[camera]
                                    );
                                }
                                counts.reject(problem, &detail);
                                out.push(Delivery::Rejected(Rejection {
                                    camera,
                                    problem,
                                    detail,
                                }));
                            }
                        }
                    }
                    Ok(None) => draining[camera] = false,
                    // A receive error (publisher gone mid-read) ends this
                    // camera's drain for now; the next call tries again.
                    Err(e) => {
                        if counts.receive_errors == 0 {
                            tracing::warn!("{}: receive failed: {e:?}", self.services[camera]);
                        }
                        counts.receive_errors += 1;
                        draining[camera] = false;
                    }
                }
            }
        }
        out.len() - before
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_type_name_is_the_versioned_one() {
        use iceoryx2::prelude::ZeroCopySend;
        assert_eq!(unsafe { FrameHeader::type_name() }, HEADER_TYPE_NAME);
    }
}
