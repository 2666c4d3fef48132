//! Writes MCAP recordings of a rig: per camera images on `/<camera>/image`
//! and calibration on `/<camera>/calibration`, the camera poses on `/tf`, the
//! rig TOML as the attachment `rig.toml`, and (synthetic recordings) ground
//! truth on `/ground_truth/face`.
//!
//! Message times (log and publish) are exposure times in ns since the Unix
//! epoch; the MCAP `sequence` of an image is its trigger counter, shared by
//! all cameras of one trigger.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Cursor};
use std::path::Path;

use prost::Message;

use super::schemas::{
    self, CameraCalibration, CompressedImage, FaceGroundTruth, FrameTransform, FrameTransforms,
    RawImage, Schema, Timestamp,
};
use crate::frame::ImageData;
use crate::rig::{Camera, Rig};

/// Topic of a camera's images.
pub fn image_topic(camera: &str) -> String {
    format!("/{camera}/image")
}

/// Topic of a camera's calibration.
pub fn calibration_topic(camera: &str) -> String {
    format!("/{camera}/calibration")
}

/// Topic of the camera poses.
pub const TF_TOPIC: &str = "/tf";
/// Topic of synthetic ground truth.
pub const GROUND_TRUTH_TOPIC: &str = "/ground_truth/face";
/// Name of the rig attachment.
pub const RIG_ATTACHMENT: &str = "rig.toml";
/// The world frame's name in transforms.
pub const WORLD_FRAME: &str = "world";
/// Name of the metadata record describing tofu-rig conventions of the file;
/// its key `sequence` = `trigger` says image sequence numbers are trigger
/// counters.
pub const TOFU_METADATA: &str = "tofu-rig";

/// How images are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// `foxglove.CompressedImage` JPEG at a quality (1–100).
    Jpeg {
        /// JPEG quality.
        quality: u8,
    },
    /// `foxglove.CompressedImage` PNG (lossless).
    Png,
    /// `foxglove.RawImage` rgb8 (lossless, large).
    Raw,
}

/// How MCAP chunks are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkCompression {
    /// Smallest files; for compressed images and offline writing.
    Zstd,
    /// Several times faster: for raw frames written live.
    Lz4,
    /// No compression.
    None,
}

/// How a recording is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordingOptions {
    /// How images are stored.
    pub image_format: ImageFormat,
    /// How chunks are compressed.
    pub chunk_compression: ChunkCompression,
    /// Time the calibration and poses are valid from, ns since the Unix epoch.
    pub start_time_ns: u64,
    /// Declares (in the file's metadata) that image sequence numbers are
    /// trigger counters.
    pub sequence_is_trigger: bool,
}

/// An image encoded for its channel (the message body).
pub struct EncodedImage(Vec<u8>);

/// Why a recording cannot be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordingWriteError {
    /// Creating or writing the file failed.
    #[error("{path}: {message}")]
    Io {
        /// File path.
        path: String,
        /// What failed.
        message: String,
    },
    /// The camera index is not in the rig.
    #[error("{path}: no camera {index} in rig `{rig}` ({count} cameras)")]
    UnknownCamera {
        /// File path.
        path: String,
        /// Requested index.
        index: usize,
        /// Rig name.
        rig: String,
        /// Cameras in the rig.
        count: usize,
    },
}

/// What was written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecordingStats {
    /// Image messages.
    pub images: u64,
    /// Ground-truth messages.
    pub ground_truth: u64,
}

/// An open recording; call [`RecordingWriter::finish`] to complete the file.
pub struct RecordingWriter {
    path: String,
    rig_name: String,
    writer: mcap::Writer<BufWriter<File>>,
    image_format: ImageFormat,
    image_channels: Vec<u16>,
    ground_truth_channel: u16,
    frame_ids: Vec<String>,
    stats: RecordingStats,
}

impl RecordingWriter {
    /// Creates the file and writes the rig: its TOML attachment, each camera's
    /// calibration and the camera poses, valid from `options.start_time_ns`.
    pub fn create(
        path: &Path,
        rig: &Rig,
        options: &RecordingOptions,
    ) -> Result<RecordingWriter, RecordingWriteError> {
        let RecordingOptions {
            image_format,
            chunk_compression,
            start_time_ns,
            sequence_is_trigger,
        } = *options;
        let origin = path.display().to_string();
        let io = |e: &dyn std::fmt::Display| RecordingWriteError::Io {
            path: origin.clone(),
            message: e.to_string(),
        };
        let file = File::create(path).map_err(|e| io(&e))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(match chunk_compression {
                ChunkCompression::Zstd => Some(mcap::Compression::Zstd),
                ChunkCompression::Lz4 => Some(mcap::Compression::Lz4),
                ChunkCompression::None => None,
            })
            // Single-threaded zstd: the same bytes on every machine.
            .compression_threads(0)
            .create(BufWriter::new(file))
            .map_err(|e| io(&e))?;
        let mut add = |schema: Schema, topic: &str| -> Result<u16, mcap::McapError> {
            let schema_id = writer.add_schema(schema.name, "protobuf", &schema.data)?;
            writer.add_channel(schema_id, topic, "protobuf", &BTreeMap::new())
        };
        let image_schema = || match image_format {
            ImageFormat::Raw => schemas::raw_image_schema(),
            _ => schemas::compressed_image_schema(),
        };
        let mut image_channels = Vec::with_capacity(rig.cameras.len());
        let mut calibration_channels = Vec::with_capacity(rig.cameras.len());
        for camera in &rig.cameras {
            image_channels
                .push(add(image_schema(), &image_topic(&camera.name)).map_err(|e| io(&e))?);
            calibration_channels.push(
                add(
                    schemas::camera_calibration_schema(),
                    &calibration_topic(&camera.name),
                )
                .map_err(|e| io(&e))?,
            );
        }
        let tf_channel = add(schemas::frame_transforms_schema(), TF_TOPIC).map_err(|e| io(&e))?;
        let ground_truth_channel =
            add(schemas::face_ground_truth_schema(), GROUND_TRUTH_TOPIC).map_err(|e| io(&e))?;

        writer
            .attach(&mcap::Attachment {
                log_time: start_time_ns,
                create_time: start_time_ns,
                name: RIG_ATTACHMENT.into(),
                media_type: "application/toml".into(),
                data: rig.to_toml().into_bytes().into(),
            })
            .map_err(|e| io(&e))?;
        let sequence = if sequence_is_trigger {
            "trigger"
        } else {
            "counter"
        };
        writer
            .write_metadata(&mcap::records::Metadata {
                name: TOFU_METADATA.into(),
                metadata: BTreeMap::from([("sequence".to_string(), sequence.to_string())]),
            })
            .map_err(|e| io(&e))?;
        let stamp = Some(Timestamp::from_nanos(start_time_ns));
        for (camera, &channel) in rig.cameras.iter().zip(&calibration_channels) {
            let message = calibration_message(camera, stamp);
            write(
                &mut writer,
                channel,
                0,
                start_time_ns,
                &message.encode_to_vec(),
            )
            .map_err(|e| io(&e))?;
        }
        let transforms = FrameTransforms {
            transforms: rig
                .cameras
                .iter()
                .map(|c| camera_transform(c, stamp))
                .collect(),
        };
        write(
            &mut writer,
            tf_channel,
            0,
            start_time_ns,
            &transforms.encode_to_vec(),
        )
        .map_err(|e| io(&e))?;
        Ok(RecordingWriter {
            path: origin,
            rig_name: rig.name.clone(),
            writer,
            image_format,
            image_channels,
            ground_truth_channel,
            frame_ids: rig.cameras.iter().map(|c| c.name.clone()).collect(),
            stats: RecordingStats::default(),
        })
    }

    /// The file path.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// How this recording stores images (for [`encode_image`]).
    pub fn image_format(&self) -> ImageFormat {
        self.image_format
    }

    /// Writes an encoded image of `camera_index` for trigger `frame_counter`.
    pub fn write_image(
        &mut self,
        camera_index: usize,
        frame_counter: u32,
        timestamp_ns: u64,
        image: &EncodedImage,
    ) -> Result<(), RecordingWriteError> {
        self.frame_id(camera_index)?;
        let channel = self.image_channels[camera_index];
        write(
            &mut self.writer,
            channel,
            frame_counter,
            timestamp_ns,
            &image.0,
        )
        .map_err(|e| self.io(&e))?;
        self.stats.images += 1;
        Ok(())
    }

    /// Writes a metadata record `name` (e.g. a take's name, slate and notes).
    pub fn write_metadata(
        &mut self,
        name: &str,
        entries: &BTreeMap<String, String>,
    ) -> Result<(), RecordingWriteError> {
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: name.to_string(),
                metadata: entries.clone(),
            })
            .map_err(|e| self.io(&e))
    }

    /// Writes the ground truth of trigger `frame_counter`.
    pub fn write_ground_truth(
        &mut self,
        frame_counter: u32,
        timestamp_ns: u64,
        truth: &FaceGroundTruth,
    ) -> Result<(), RecordingWriteError> {
        let channel = self.ground_truth_channel;
        write(
            &mut self.writer,
            channel,
            frame_counter,
            timestamp_ns,
            &truth.encode_to_vec(),
        )
        .map_err(|e| self.io(&e))?;
        self.stats.ground_truth += 1;
        Ok(())
    }

    /// Completes the file (summary, indexes) and returns what was written.
    pub fn finish(mut self) -> Result<RecordingStats, RecordingWriteError> {
        self.writer.finish().map_err(|e| self.io(&e))?;
        Ok(self.stats)
    }

    fn frame_id(&self, camera_index: usize) -> Result<&str, RecordingWriteError> {
        self.frame_ids
            .get(camera_index)
            .map(String::as_str)
            .ok_or_else(|| RecordingWriteError::UnknownCamera {
                path: self.path.clone(),
                index: camera_index,
                rig: self.rig_name.clone(),
                count: self.frame_ids.len(),
            })
    }

    fn io(&self, error: &dyn std::fmt::Display) -> RecordingWriteError {
        RecordingWriteError::Io {
            path: self.path.clone(),
            message: error.to_string(),
        }
    }
}

fn write(
    writer: &mut mcap::Writer<BufWriter<File>>,
    channel_id: u16,
    sequence: u32,
    time_ns: u64,
    data: &[u8],
) -> Result<(), mcap::McapError> {
    let header = mcap::records::MessageHeader {
        channel_id,
        sequence,
        log_time: time_ns,
        publish_time: time_ns,
    };
    writer.write_to_known_channel(&header, data)
}

/// Encodes an image of camera `frame_id` as its channel's message body in
/// `format`: raw frames pass through as `RawImage` (their own encoding) or are
/// compressed; JPEG/PNG pass through when the format matches, else are
/// decoded first. CPU-heavy when compressing, and independent of the writer,
/// so views can be encoded in parallel before they are written.
pub fn encode_image(
    format: ImageFormat,
    frame_id: String,
    timestamp_ns: u64,
    image: &ImageData,
) -> Result<EncodedImage, String> {
    let timestamp = Some(Timestamp::from_nanos(timestamp_ns));
    let compressed = |data: Vec<u8>, format: &str| {
        CompressedImage {
            timestamp,
            frame_id: frame_id.clone(),
            data,
            format: format.into(),
        }
        .encode_to_vec()
    };
    let rgb = || image.to_rgb().map_err(|e| e.to_string());
    let message = match (format, image) {
        (ImageFormat::Jpeg { .. }, ImageData::Jpeg(bytes)) => compressed(bytes.clone(), "jpeg"),
        (ImageFormat::Png, ImageData::Png(bytes)) => compressed(bytes.clone(), "png"),
        (ImageFormat::Jpeg { quality }, _) => {
            let mut data = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut data, quality.clamp(1, 100))
                .encode_image(&rgb()?)
                .map_err(|e| format!("JPEG encoding failed: {e}"))?;
            compressed(data, "jpeg")
        }
        (ImageFormat::Png, _) => {
            let mut data = Cursor::new(Vec::new());
            rgb()?
                .write_to(&mut data, image::ImageFormat::Png)
                .map_err(|e| format!("PNG encoding failed: {e}"))?;
            compressed(data.into_inner(), "png")
        }
        (
            ImageFormat::Raw,
            ImageData::Raw {
                width,
                height,
                stride,
                format,
                data,
            },
        ) => RawImage {
            timestamp,
            frame_id,
            width: *width,
            height: *height,
            encoding: format.encoding().into(),
            step: *stride,
            data: data.clone(),
        }
        .encode_to_vec(),
        (ImageFormat::Raw, _) => {
            let rgb = rgb()?;
            RawImage {
                timestamp,
                frame_id,
                width: rgb.width(),
                height: rgb.height(),
                encoding: "rgb8".into(),
                step: rgb.width() * 3,
                data: rgb.into_raw(),
            }
            .encode_to_vec()
        }
    };
    Ok(EncodedImage(message))
}

/// ROS CameraInfo semantics: K, D (OpenCV order), identity R, P = [K | 0].
fn calibration_message(camera: &Camera, timestamp: Option<Timestamp>) -> CameraCalibration {
    let k = camera.intrinsics;
    let (model, d) = match camera.distortion.model_name() {
        // CameraInfo has no "none": an ideal lens is plumb_bob with zeros.
        "none" => ("plumb_bob".to_string(), vec![0.0; 5]),
        name => (name.to_string(), camera.distortion.coefficients()),
    };
    CameraCalibration {
        timestamp,
        frame_id: camera.name.clone(),
        width: camera.resolution.width,
        height: camera.resolution.height,
        distortion_model: model,
        d,
        k: vec![k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    }
}

/// The camera's pose in the world (`world_from_camera`), as Foxglove expects.
fn camera_transform(camera: &Camera, timestamp: Option<Timestamp>) -> FrameTransform {
    let world_from_camera = camera.camera_from_world.inverse();
    let t = world_from_camera.translation.vector;
    let q = world_from_camera.rotation;
    FrameTransform {
        timestamp,
        parent_frame_id: WORLD_FRAME.into(),
        child_frame_id: camera.name.clone(),
        translation: Some(schemas::Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        rotation: Some(schemas::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}
