//! The frame contract every transport shares: a camera's frames are named
//! by [`frame_key`], each is a [`FrameHeader`] and its payload (pixel rows or
//! a JPEG file); a frame whose header disagrees with its payload, its camera
//! or the receiving host's clock is refused with a [`HeaderProblem`] and
//! counted per camera ([`ReceiveCounts`]). docs/transport.md states it for
//! other languages.

use std::collections::BTreeMap;
use std::time::{SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;

use crate::frame::{Frame, FrameStamp, ImageData, PixelFormat};

/// The header's type name (iceoryx2's type name, Zenoh's encoding schema);
/// its suffix is the layout's version, changed with any change of the
/// layout or of a field's meaning.
pub const HEADER_TYPE_NAME: &str = "tofu_rig::FrameHeader.v1";

/// `pixel_format` of a payload that is a JPEG file (`stride` 0): cameras or
/// bridges that compress before the link.
pub const PIXEL_FORMAT_JPEG: u32 = 3;

/// `flags` bit 0: `trigger` is valid.
pub const HAS_TRIGGER: u32 = 1;

/// Exposure stamps further than this from the receiving host's clock are not
/// Unix-epoch time (a monotonic or free-running clock): refused, so that a
/// recording's times are never in 1970. A day leaves room for any offset a
/// real clock has (TAI vs UTC, an unsynchronized host).
pub const MAX_CLOCK_DIFFERENCE_NS: u64 = 86_400 * 1_000_000_000;

/// The fixed-size header in front of every frame's pixels (40 bytes,
/// alignment 8, no padding).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("tofu_rig::FrameHeader.v1")]
pub struct FrameHeader {
    /// [`PixelFormat`] as u32: 0 rgb8, 1 bgr8, 2 mono8; or 3
    /// ([`PIXEL_FORMAT_JPEG`]).
    pub pixel_format: u32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes per row (at least `width · bytes per pixel`; 0 for JPEG).
    pub stride: u32,
    /// Bit 0 ([`HAS_TRIGGER`]): `trigger` is valid; other bits are 0.
    pub flags: u32,
    /// 0 (room for a later field of this version).
    pub reserved: u32,
    /// Hardware trigger / frame counter: +1 per frame period.
    pub trigger: u64,
    /// Start of exposure, ns since the Unix epoch (UTC, the camera's clock).
    pub exposure_ns: u64,
}

/// Bytes of [`FrameHeader`] on the wire.
pub const HEADER_BYTES: usize = 40;

impl FrameHeader {
    /// The header as it lies in memory on a little-endian host: the bytes
    /// in front of the pixels in a network message.
    pub fn to_le_bytes(&self) -> [u8; HEADER_BYTES] {
        let mut bytes = [0u8; HEADER_BYTES];
        let words = [
            self.pixel_format,
            self.width,
            self.height,
            self.stride,
            self.flags,
            self.reserved,
        ];
        for (i, word) in words.iter().enumerate() {
            bytes[i * 4..i * 4 + 4].copy_from_slice(&word.to_le_bytes());
        }
        bytes[24..32].copy_from_slice(&self.trigger.to_le_bytes());
        bytes[32..40].copy_from_slice(&self.exposure_ns.to_le_bytes());
        bytes
    }

    /// The header in front of `message`'s payload, and the payload; `None`
    /// when the message is shorter than a header.
    pub fn split_le_bytes(message: &[u8]) -> Option<(FrameHeader, &[u8])> {
        let (head, payload) = message.split_at_checked(HEADER_BYTES)?;
        let u32_at = |i: usize| u32::from_le_bytes(head[i..i + 4].try_into().expect("4 bytes"));
        let u64_at = |i: usize| u64::from_le_bytes(head[i..i + 8].try_into().expect("8 bytes"));
        let header = FrameHeader {
            pixel_format: u32_at(0),
            width: u32_at(4),
            height: u32_at(8),
            stride: u32_at(12),
            flags: u32_at(16),
            reserved: u32_at(20),
            trigger: u64_at(24),
            exposure_ns: u64_at(32),
        };
        Some((header, payload))
    }
}

/// The name of a camera's frames: the iceoryx2 service name and the Zenoh
/// key expression, `tofu/<rig>/<camera>/frames`. The name alone says which
/// camera a frame is from.
pub fn frame_key(rig: &str, camera: &str) -> String {
    format!("tofu/{rig}/{camera}/frames")
}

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

/// Why a received frame was not handed on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HeaderProblem {
    /// `pixel_format` is not a known format.
    PixelFormat,
    /// Width, height, stride and payload length do not agree.
    Size,
    /// The image is not the camera's calibrated resolution.
    Resolution,
    /// `exposure_ns` is not Unix-epoch time (further than
    /// [`MAX_CLOCK_DIFFERENCE_NS`] from this host's clock).
    Clock,
    /// `flags` bits or `reserved` set that this version does not define.
    UnknownFields,
    /// Not a `tofu_rig::FrameHeader.v1` message: another encoding or
    /// version on the network, or shorter than the header.
    Contract,
}

impl std::fmt::Display for HeaderProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            HeaderProblem::PixelFormat => "unknown pixel format",
            HeaderProblem::Size => "size disagrees with the payload",
            HeaderProblem::Resolution => "not the calibrated resolution",
            HeaderProblem::Clock => "exposure clock is not Unix time",
            HeaderProblem::UnknownFields => "unknown flags or reserved fields",
            HeaderProblem::Contract => "not a tofu_rig::FrameHeader.v1 message",
        })
    }
}

/// A frame refused for its header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    /// Camera (rig index).
    pub camera: usize,
    /// Why.
    pub problem: HeaderProblem,
    /// The header's values that show it.
    pub detail: String,
}

/// What a receive gives: a frame, or a frame refused for its header.
#[derive(Debug, Clone, PartialEq)]
pub enum Delivery {
    /// A frame whose header agrees with its payload and camera.
    Frame(Frame),
    /// A refused frame.
    Rejected(Rejection),
}

/// Frames of one reason refused, and the first one's detail.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RejectedFrames {
    /// How many.
    pub frames: u64,
    /// The first one's header values.
    pub first: String,
}

/// What one camera's service delivered.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct ReceiveCounts {
    /// Frames received and handed on.
    pub frames: u64,
    /// Frames refused for their header, by reason.
    pub rejected: BTreeMap<HeaderProblem, RejectedFrames>,
    /// Receives that failed (a publisher gone mid-read…); the first of each
    /// camera is logged as a warning naming the camera and the error.
    pub receive_errors: u64,
}

impl ReceiveCounts {
    /// Frames refused for their header, all reasons.
    pub fn rejected_frames(&self) -> u64 {
        self.rejected.values().map(|r| r.frames).sum()
    }

    pub(crate) fn reject(&mut self, problem: HeaderProblem, detail: &str) {
        self.rejected
            .entry(problem)
            .and_modify(|r| r.frames += 1)
            .or_insert_with(|| RejectedFrames {
                frames: 1,
                first: detail.to_string(),
            });
    }
}

pub(crate) fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// A frame from a header and payload, if they agree with each other, with
/// the camera's calibrated resolution `expected` and with the receiving
/// host's clock; else the problem and the values that show it.
pub(crate) fn frame_of(
    camera: usize,
    expected: (u32, u32),
    now_ns: u64,
    header: &FrameHeader,
    payload: &[u8],
) -> Result<Frame, (HeaderProblem, String)> {
    let FrameHeader {
        pixel_format,
        width,
        height,
        stride,
        flags,
        reserved,
        trigger,
        exposure_ns,
    } = *header;
    let jpeg = pixel_format == PIXEL_FORMAT_JPEG;
    let format = PixelFormat::from_u32(pixel_format);
    if format.is_none() && !jpeg {
        return Err((
            HeaderProblem::PixelFormat,
            format!("pixel_format {pixel_format} (0 rgb8, 1 bgr8, 2 mono8, 3 jpeg)"),
        ));
    }
    if flags & !HAS_TRIGGER != 0 || reserved != 0 {
        return Err((
            HeaderProblem::UnknownFields,
            format!("flags {flags:#x} (only bit 0 is defined), reserved {reserved} (must be 0)"),
        ));
    }
    let image = match format {
        Some(format) => {
            let row = width as usize * format.bytes_per_pixel();
            let needed = stride as usize * height as usize;
            if width == 0 || height == 0 || (stride as usize) < row || payload.len() != needed {
                return Err((
                    HeaderProblem::Size,
                    format!(
                        "{width}×{height} {} with stride {stride} (rows of at least {row} bytes) needs {needed} payload bytes, got {}",
                        format.encoding(),
                        payload.len()
                    ),
                ));
            }
            ImageData::Raw {
                width,
                height,
                stride,
                format,
                data: payload.to_vec(),
            }
        }
        // The file's own size is checked when it is decoded (a view of
        // another size is left out then, with its reason).
        None => {
            if width == 0 || height == 0 || stride != 0 || payload.is_empty() {
                return Err((
                    HeaderProblem::Size,
                    format!(
                        "{width}×{height} jpeg with stride {stride} (must be 0) and {} payload bytes",
                        payload.len()
                    ),
                ));
            }
            ImageData::Jpeg(payload.to_vec())
        }
    };
    if (width, height) != expected {
        return Err((
            HeaderProblem::Resolution,
            format!(
                "{width}×{height}, the camera is calibrated at {}×{}",
                expected.0, expected.1
            ),
        ));
    }
    if now_ns.abs_diff(exposure_ns) > MAX_CLOCK_DIFFERENCE_NS {
        return Err((
            HeaderProblem::Clock,
            format!(
                "exposure_ns {exposure_ns} is {:.0} s from this host's Unix time {now_ns}",
                now_ns.abs_diff(exposure_ns) as f64 * 1e-9
            ),
        ));
    }
    Ok(Frame {
        stamp: FrameStamp {
            camera,
            trigger: (flags & HAS_TRIGGER != 0).then_some(trigger),
            exposure_ns,
        },
        image,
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
    fn headers_that_disagree_are_refused_with_their_reason() {
        let now = 1_800_000_000_000_000_000;
        let header = FrameHeader {
            pixel_format: PixelFormat::Rgb8 as u32,
            width: 2,
            height: 2,
            stride: 6,
            flags: HAS_TRIGGER,
            reserved: 0,
            trigger: 7,
            exposure_ns: now - 5_000_000,
        };
        let check = |header: FrameHeader, payload: usize| {
            frame_of(1, (2, 2), now, &header, &vec![0; payload]).map_err(|(problem, _)| problem)
        };
        let frame = frame_of(1, (2, 2), now, &header, &[0; 12]).expect("consistent");
        assert_eq!((frame.stamp.camera, frame.stamp.trigger), (1, Some(7)));
        let refused = [
            (header, 11, HeaderProblem::Size),
            (
                FrameHeader {
                    stride: 5,
                    ..header
                },
                10,
                HeaderProblem::Size,
            ),
            (FrameHeader { width: 0, ..header }, 12, HeaderProblem::Size),
            (
                FrameHeader {
                    pixel_format: 9,
                    ..header
                },
                12,
                HeaderProblem::PixelFormat,
            ),
            (
                FrameHeader { flags: 3, ..header },
                12,
                HeaderProblem::UnknownFields,
            ),
            (
                FrameHeader {
                    reserved: 1,
                    ..header
                },
                12,
                HeaderProblem::UnknownFields,
            ),
            (
                FrameHeader {
                    width: 1,
                    stride: 3,
                    ..header
                },
                6,
                HeaderProblem::Resolution,
            ),
            // A monotonic clock: seconds since boot.
            (
                FrameHeader {
                    exposure_ns: 3_600_000_000_000,
                    ..header
                },
                12,
                HeaderProblem::Clock,
            ),
        ];
        for (header, payload, problem) in refused {
            assert_eq!(check(header, payload).err(), Some(problem), "{header:?}");
        }
        let jpeg = FrameHeader {
            pixel_format: PIXEL_FORMAT_JPEG,
            stride: 0,
            ..header
        };
        let frame = frame_of(1, (2, 2), now, &jpeg, &[0xff, 0xd8]).expect("a JPEG payload");
        assert!(matches!(frame.image, ImageData::Jpeg(ref bytes) if bytes.len() == 2));
        assert_eq!(check(jpeg, 0).err(), Some(HeaderProblem::Size));
        assert_eq!(
            check(FrameHeader { stride: 6, ..jpeg }, 2).err(),
            Some(HeaderProblem::Size)
        );
    }

    #[test]
    fn the_wire_header_is_the_in_memory_layout() {
        let header = FrameHeader {
            pixel_format: 1,
            width: 512,
            height: 376,
            stride: 1536,
            flags: HAS_TRIGGER,
            reserved: 0,
            trigger: 0x0102_0304_0506_0708,
            exposure_ns: 1_800_000_000_123_456_789,
        };
        let bytes = header.to_le_bytes();
        #[cfg(target_endian = "little")]
        {
            // SAFETY: FrameHeader is repr(C) plain data of HEADER_BYTES bytes.
            let in_memory: [u8; HEADER_BYTES] = unsafe { std::mem::transmute(header) };
            assert_eq!(bytes, in_memory);
        }
        let mut message = bytes.to_vec();
        message.extend_from_slice(&[7, 8, 9]);
        let (read, payload) = FrameHeader::split_le_bytes(&message).expect("long enough");
        assert_eq!((read, payload), (header, &[7u8, 8, 9][..]));
        assert!(FrameHeader::split_le_bytes(&bytes[..39]).is_none());
    }
}
