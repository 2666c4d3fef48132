//! Live frames over iceoryx2 shared memory: one publish-subscribe service per
//! camera, a `#[repr(C)]` header and the pixel bytes as a dynamic slice.
//!
//! Service contract (both sides open or create the service with these
//! settings, so either may start first):
//! - name `tofu/<rig>/<camera>/frames` ([`service_name`]);
//! - payload `[u8]` (pixel rows, `stride · height` bytes) with user header
//!   [`FrameHeader`] (type name `tofu_rig::FrameHeader`);
//! - 1 publisher, up to [`MAX_SUBSCRIBERS`] subscribers, no history;
//! - each subscriber queues [`SUBSCRIBER_BUFFER`] frames; when full, the
//!   oldest is overwritten (safe overflow): a slow consumer sees the newest
//!   frames, and what it missed shows as a gap in the trigger counter;
//! - the publisher's slices start at the camera's `width · height · 3` bytes
//!   and grow (power of two) for larger frames.
//!
//! iceoryx2 `ipc::Service` ports are not `Send`: run the receive loop on its
//! own thread and hand frames on.

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory;

use crate::frame::{Frame, FrameStamp, ImageData, PixelFormat};
use crate::rig::Rig;

/// Subscribers per camera service (processor, recorder, viewers).
pub const MAX_SUBSCRIBERS: usize = 4;
/// Frames queued per subscriber before the oldest is overwritten.
pub const SUBSCRIBER_BUFFER: usize = 8;

const HAS_TRIGGER: u32 = 1;

/// The fixed-size header in front of every frame's pixels.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("tofu_rig::FrameHeader")]
pub struct FrameHeader {
    /// Camera index in the rig.
    pub camera_index: u32,
    /// [`PixelFormat`] as u32.
    pub pixel_format: u32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    /// Bit 0: `trigger` is valid.
    pub flags: u32,
    /// Hardware trigger / frame counter.
    pub trigger: u64,
    /// Exposure time, ns since the Unix epoch (the camera's clock).
    pub exposure_ns: u64,
}

/// The iceoryx2 service name of a camera's frames.
pub fn service_name(rig: &str, camera: &str) -> String {
    format!("tofu/{rig}/{camera}/frames")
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
const SERVICE_SETTINGS: &str = "tofu needs publish-subscribe with payload `[u8]` and user header `tofu_rig::FrameHeader` (40 bytes, alignment 8), room for at least 1 publisher and 4 subscribers, history 0, a subscriber buffer of at least 8 frames, safe overflow on";

/// Raw pixel rows to publish, borrowed from the grabber's buffer.
#[derive(Debug, Clone, Copy)]
pub struct RawPixels<'a> {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    /// Layout.
    pub format: PixelFormat,
    /// `stride · height` bytes.
    pub pixels: &'a [u8],
}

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
            camera_index: camera as u32,
            pixel_format: format as u32,
            width,
            height,
            stride,
            flags: if trigger.is_some() { HAS_TRIGGER } else { 0 },
            trigger: trigger.unwrap_or(0),
            exposure_ns,
        };
        let sample = sample.write_from_slice(pixels);
        sample
            .send()
            .map_err(|e| transport(format!("cannot send: {e:?}")))
    }
}

/// What one camera's service delivered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReceiveCounts {
    /// Frames received and handed on.
    pub frames: u64,
    /// Frames whose header disagrees with their service or payload (dropped).
    pub malformed: u64,
    /// Receives that failed (a publisher gone mid-read…); the first of each
    /// camera is logged as a warning naming the camera and the error.
    pub receive_errors: u64,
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

    /// Moves every queued frame of every camera into `out` (pixels copied out
    /// of shared memory), one frame of each camera in turn: a backlog of
    /// several triggers comes out in time order, not one camera's queue
    /// after another's. Returns how many were added.
    pub fn receive_into(&mut self, out: &mut Vec<Frame>) -> usize {
        let before = out.len();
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
                        match frame_of(camera, sample.user_header(), sample.payload()) {
                            Some(frame) => {
                                counts.frames += 1;
                                out.push(frame);
                            }
                            None => counts.malformed += 1,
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

/// A frame from a header and payload, if they agree with each other and with
/// the service's camera.
fn frame_of(camera: usize, header: &FrameHeader, payload: &[u8]) -> Option<Frame> {
    let format = PixelFormat::from_u32(header.pixel_format)?;
    let row = header.width as usize * format.bytes_per_pixel();
    let consistent = header.camera_index as usize == camera
        && header.width > 0
        && header.height > 0
        && header.stride as usize >= row
        && payload.len() == header.stride as usize * header.height as usize;
    consistent.then(|| Frame {
        stamp: FrameStamp {
            camera,
            trigger: (header.flags & HAS_TRIGGER != 0).then_some(header.trigger),
            exposure_ns: header.exposure_ns,
        },
        image: ImageData::Raw {
            width: header.width,
            height: header.height,
            stride: header.stride,
            format,
            data: payload.to_vec(),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_layout_is_fixed() {
        // 6 × u32 + 2 × u64, no padding: the wire layout other processes read.
        assert_eq!(std::mem::size_of::<FrameHeader>(), 40);
        assert_eq!(std::mem::align_of::<FrameHeader>(), 8);
    }

    #[test]
    fn inconsistent_headers_are_rejected() {
        let header = FrameHeader {
            camera_index: 1,
            pixel_format: PixelFormat::Rgb8 as u32,
            width: 2,
            height: 2,
            stride: 6,
            flags: HAS_TRIGGER,
            trigger: 7,
            exposure_ns: 100,
        };
        let frame = frame_of(1, &header, &[0; 12]).expect("consistent");
        assert_eq!(frame.stamp.trigger, Some(7));
        assert!(frame_of(0, &header, &[0; 12]).is_none(), "wrong camera");
        assert!(frame_of(1, &header, &[0; 11]).is_none(), "short payload");
        assert!(
            frame_of(
                1,
                &FrameHeader {
                    pixel_format: 9,
                    ..header
                },
                &[0; 12]
            )
            .is_none(),
            "unknown format"
        );
    }
}
