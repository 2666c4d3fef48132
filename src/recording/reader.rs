//! Reads MCAP recordings of a rig through their index: frames of every camera
//! and ground truth, in log-time order, optionally within a time range, with
//! bounded memory (one chunk at a time). The rig comes from the recording's
//! `rig.toml` attachment, or is given, and is then checked against the
//! recording's calibration.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};
use prost::Message;

use super::schemas::{CameraCalibration, CompressedImage, FaceGroundTruth, RawImage};
use super::writer::{
    GROUND_TRUTH_TOPIC, RIG_ATTACHMENT, TOFU_METADATA, calibration_topic, image_topic,
};
use crate::frame::{Frame, FrameStamp, ImageData, PixelFormat};
use crate::rig::Rig;

/// Why a recording cannot be opened.
#[derive(Debug, thiserror::Error)]
pub enum RecordingOpenError {
    /// The file could not be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        /// File path.
        path: String,
        /// I/O failure.
        source: std::io::Error,
    },
    /// The file is not a readable MCAP file or has no index.
    #[error("{path}: {problem}")]
    Format {
        /// File path.
        path: String,
        /// What is wrong.
        problem: String,
    },
    /// No rig was given and the recording carries none.
    #[error(
        "{path}: the recording has no `{RIG_ATTACHMENT}` attachment; give the rig TOML (--rig)"
    )]
    NoRig {
        /// File path.
        path: String,
    },
    /// The given rig and the recording disagree.
    #[error("{path}: camera `{camera}`: {problem} (rig `{rig}`)")]
    RigMismatch {
        /// File path.
        path: String,
        /// Rig name.
        rig: String,
        /// Camera name.
        camera: String,
        /// The disagreement.
        problem: String,
    },
}

/// A message that could not be decoded; reading can go on after it.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{path}: topic `{topic}` at {log_time_ns} ns: {problem}")]
pub struct RecordingReadError {
    /// File path.
    pub path: String,
    /// Channel topic.
    pub topic: String,
    /// Message log time, ns.
    pub log_time_ns: u64,
    /// What is wrong.
    pub problem: String,
}

/// One item of a recording.
#[derive(Debug, Clone, PartialEq)]
pub enum RecordedMessage {
    /// A camera image.
    Frame(Frame),
    /// Ground truth of one trigger.
    GroundTruth {
        /// Trigger counter (MCAP sequence).
        trigger: u32,
        /// Exposure time, ns.
        exposure_ns: u64,
        /// The truth.
        truth: Box<FaceGroundTruth>,
    },
}

/// Time range of a read, ns since the Unix epoch (start inclusive, end exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TimeRange {
    /// First log time read.
    pub start_ns: Option<u64>,
    /// Log times from here on are not read.
    pub end_ns: Option<u64>,
}

enum ChannelRole {
    Image { camera: usize, raw: bool },
    GroundTruth,
}

/// An open recording.
pub struct Recording {
    path: String,
    summary: mcap::Summary,
    rig: Rig,
    roles: HashMap<u16, ChannelRole>,
    sequence_is_trigger: bool,
}

impl Recording {
    /// Opens a recording. With `rig`, the recording's calibration must match
    /// it; without, the recording's `rig.toml` attachment is used.
    pub fn open(path: &Path, rig: Option<&Rig>) -> Result<Recording, RecordingOpenError> {
        let origin = path.display().to_string();
        let mut file = File::open(path).map_err(|source| RecordingOpenError::Read {
            path: origin.clone(),
            source,
        })?;
        let format = |problem: String| RecordingOpenError::Format {
            path: origin.clone(),
            problem,
        };
        let summary = read_summary(&mut file)
            .map_err(|e| format(format!("not a readable MCAP file: {e}")))?
            .ok_or_else(|| format("no summary section: the file is truncated or was not closed; recover it with `mcap recover`".into()))?;
        let attached = read_rig_attachment(&mut file, &summary, &origin)?;
        let rig = match (rig, attached) {
            (Some(given), _) => given.clone(),
            (None, Some(attached)) => attached,
            (None, None) => return Err(RecordingOpenError::NoRig { path: origin }),
        };
        let sequence_is_trigger = read_metadata_flag(&mut file, &summary, "sequence", "trigger");

        let mut roles = HashMap::new();
        for (&id, channel) in &summary.channels {
            if channel.topic == GROUND_TRUTH_TOPIC {
                roles.insert(id, ChannelRole::GroundTruth);
            } else if let Some(camera) = rig
                .cameras
                .iter()
                .position(|c| image_topic(&c.name) == channel.topic)
            {
                let schema = channel
                    .schema
                    .as_ref()
                    .map(|s| s.name.as_str())
                    .unwrap_or("");
                let raw = match schema {
                    "foxglove.CompressedImage" => false,
                    "foxglove.RawImage" => true,
                    other => {
                        return Err(format(format!(
                            "topic `{}` has schema `{other}`, expected foxglove.CompressedImage or foxglove.RawImage",
                            channel.topic
                        )));
                    }
                };
                if channel.message_encoding != "protobuf" {
                    return Err(format(format!(
                        "topic `{}` has message encoding `{}`, expected protobuf",
                        channel.topic, channel.message_encoding
                    )));
                }
                roles.insert(id, ChannelRole::Image { camera, raw });
            }
        }
        let recording = Recording {
            path: origin,
            summary,
            rig,
            roles,
            sequence_is_trigger,
        };
        recording.check_rig(&mut file)?;
        Ok(recording)
    }

    /// The rig the recording is read with.
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// The file path.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Image messages per camera (rig order), from the index.
    pub fn image_counts(&self) -> Vec<u64> {
        let mut counts = vec![0; self.rig.cameras.len()];
        if let Some(stats) = &self.summary.stats {
            for (id, role) in &self.roles {
                if let ChannelRole::Image { camera, .. } = role {
                    counts[*camera] += stats.channel_message_counts.get(id).copied().unwrap_or(0);
                }
            }
        }
        counts
    }

    /// Log-time span of all messages, ns.
    pub fn time_span_ns(&self) -> Option<(u64, u64)> {
        self.summary
            .stats
            .as_ref()
            .map(|s| (s.message_start_time, s.message_end_time))
    }

    /// Frames and ground truth in log-time order, within `range`.
    pub fn messages(&self, range: TimeRange) -> Result<RecordedMessages<'_>, RecordingOpenError> {
        let file = File::open(&self.path).map_err(|source| RecordingOpenError::Read {
            path: self.path.clone(),
            source,
        })?;
        let mut options = IndexedReaderOptions::new();
        if let Some(start) = range.start_ns {
            options = options.starting_at(start);
        }
        if let Some(end) = range.end_ns {
            options = options.ending_before(end);
        }
        let topics: Vec<String> = self
            .summary
            .channels
            .iter()
            .filter(|(id, _)| self.roles.contains_key(id))
            .map(|(_, c)| c.topic.clone())
            .collect();
        let reader = IndexedReader::new_with_options(&self.summary, options.include_topics(topics))
            .map_err(|e| RecordingOpenError::Format {
                path: self.path.clone(),
                problem: format!("unusable index: {e}"),
            })?;
        Ok(RecordedMessages {
            recording: self,
            reader,
            file,
            buffer: Vec::new(),
            failed: false,
        })
    }

    /// Every rig camera has an image channel, and each calibration in the
    /// recording matches the rig's camera.
    fn check_rig(&self, file: &mut File) -> Result<(), RecordingOpenError> {
        let mismatch = |camera: &str, problem: String| RecordingOpenError::RigMismatch {
            path: self.path.clone(),
            rig: self.rig.name.clone(),
            camera: camera.to_string(),
            problem,
        };
        let calibrations = self.read_calibrations(file)?;
        for (index, camera) in self.rig.cameras.iter().enumerate() {
            let has_images = self
                .roles
                .values()
                .any(|r| matches!(r, ChannelRole::Image { camera: c, .. } if *c == index));
            if !has_images {
                return Err(mismatch(
                    &camera.name,
                    format!(
                        "no image channel `{}` in the recording",
                        image_topic(&camera.name)
                    ),
                ));
            }
            let Some(calibration) = calibrations.get(&camera.name) else {
                continue;
            };
            let k = camera.intrinsics;
            let expected = [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0];
            if (calibration.width, calibration.height)
                != (camera.resolution.width, camera.resolution.height)
            {
                return Err(mismatch(
                    &camera.name,
                    format!(
                        "recorded resolution {}×{} differs from the rig's {}×{}",
                        calibration.width,
                        calibration.height,
                        camera.resolution.width,
                        camera.resolution.height
                    ),
                ));
            }
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1.0);
            if calibration.k.len() != 9
                || !calibration
                    .k
                    .iter()
                    .zip(&expected)
                    .all(|(a, b)| close(*a, *b))
            {
                return Err(mismatch(
                    &camera.name,
                    format!(
                        "recorded K {:?} differs from the rig's {expected:?}",
                        calibration.k
                    ),
                ));
            }
            let rig_d = camera.distortion.coefficients();
            let padded = |d: &[f64]| -> Vec<f64> {
                (0..8).map(|i| d.get(i).copied().unwrap_or(0.0)).collect()
            };
            if !padded(&calibration.d)
                .iter()
                .zip(padded(&rig_d))
                .all(|(a, b)| close(*a, b))
            {
                return Err(mismatch(
                    &camera.name,
                    format!(
                        "recorded distortion {:?} differs from the rig's {rig_d:?}",
                        calibration.d
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The first calibration message of each camera topic.
    fn read_calibrations(
        &self,
        file: &mut File,
    ) -> Result<HashMap<String, CameraCalibration>, RecordingOpenError> {
        let topics: Vec<String> = self
            .rig
            .cameras
            .iter()
            .map(|c| calibration_topic(&c.name))
            .collect();
        let wanted: Vec<String> = self
            .summary
            .channels
            .values()
            .map(|c| c.topic.clone())
            .filter(|t| topics.contains(t))
            .collect();
        let mut found = HashMap::new();
        if wanted.is_empty() {
            return Ok(found);
        }
        let format = |problem: String| RecordingOpenError::Format {
            path: self.path.clone(),
            problem,
        };
        let mut reader = IndexedReader::new_with_options(
            &self.summary,
            IndexedReaderOptions::new().include_topics(wanted.clone()),
        )
        .map_err(|e| format(format!("unusable index: {e}")))?;
        let mut buffer = Vec::new();
        while let Some(event) = reader.next_event() {
            match event.map_err(|e| format(e.to_string()))? {
                IndexedReadEvent::ReadChunkRequest { offset, length } => {
                    read_at(file, offset, length, &mut buffer)
                        .map_err(|e| format(e.to_string()))?;
                    reader
                        .insert_chunk_record_data(offset, &buffer)
                        .map_err(|e| format(e.to_string()))?;
                }
                IndexedReadEvent::Message { header, data } => {
                    let Some(channel) = self.summary.channels.get(&header.channel_id) else {
                        continue;
                    };
                    let camera = channel
                        .topic
                        .trim_start_matches('/')
                        .trim_end_matches("/calibration")
                        .to_string();
                    if found.contains_key(&camera) {
                        continue;
                    }
                    let calibration = CameraCalibration::decode(data)
                        .map_err(|e| format(format!("topic `{}`: {e}", channel.topic)))?;
                    found.insert(camera, calibration);
                    if found.len() == wanted.len() {
                        break;
                    }
                }
            }
        }
        Ok(found)
    }

    fn decode(
        &self,
        channel_id: u16,
        sequence: u32,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<Option<RecordedMessage>, RecordingReadError> {
        let Some(role) = self.roles.get(&channel_id) else {
            return Ok(None);
        };
        let topic = || {
            self.summary
                .channels
                .get(&channel_id)
                .map(|c| c.topic.clone())
                .unwrap_or_default()
        };
        let fail = |problem: String| RecordingReadError {
            path: self.path.clone(),
            topic: topic(),
            log_time_ns,
            problem,
        };
        let trigger = self.sequence_is_trigger.then_some(sequence as u64);
        match role {
            ChannelRole::GroundTruth => {
                let truth = FaceGroundTruth::decode(data).map_err(|e| fail(e.to_string()))?;
                if truth.vertices_f32le.len() != truth.vertex_count as usize * 12 {
                    return Err(fail(format!(
                        "{} vertex bytes for {} vertices",
                        truth.vertices_f32le.len(),
                        truth.vertex_count
                    )));
                }
                Ok(Some(RecordedMessage::GroundTruth {
                    trigger: sequence,
                    exposure_ns: log_time_ns,
                    truth: Box::new(truth),
                }))
            }
            ChannelRole::Image { camera, raw } => {
                let image = if *raw {
                    let raw = RawImage::decode(data).map_err(|e| fail(e.to_string()))?;
                    raw_image(raw).map_err(fail)?
                } else {
                    let compressed =
                        CompressedImage::decode(data).map_err(|e| fail(e.to_string()))?;
                    match compressed.format.to_ascii_lowercase().as_str() {
                        "jpeg" | "jpg" => ImageData::Jpeg(compressed.data),
                        "png" => ImageData::Png(compressed.data),
                        other => {
                            return Err(fail(format!(
                                "image format `{other}` is not supported (jpeg, png)"
                            )));
                        }
                    }
                };
                Ok(Some(RecordedMessage::Frame(Frame {
                    stamp: FrameStamp {
                        camera: *camera,
                        trigger,
                        exposure_ns: log_time_ns,
                    },
                    image,
                })))
            }
        }
    }
}

fn raw_image(raw: RawImage) -> Result<ImageData, String> {
    let format = PixelFormat::from_encoding(&raw.encoding).ok_or_else(|| {
        format!(
            "raw encoding `{}` is not supported (rgb8, bgr8, mono8)",
            raw.encoding
        )
    })?;
    let row = raw.width as usize * format.bytes_per_pixel();
    if (raw.step as usize) < row || raw.data.len() < raw.step as usize * raw.height as usize {
        return Err(format!(
            "raw image {}×{} {} with step {} needs {} bytes, has {}",
            raw.width,
            raw.height,
            raw.encoding,
            raw.step,
            raw.step as usize * raw.height as usize,
            raw.data.len()
        ));
    }
    Ok(ImageData::Raw {
        width: raw.width,
        height: raw.height,
        stride: raw.step,
        format,
        data: raw.data,
    })
}

/// Iterator over a recording's frames and ground truth; see [`Recording::messages`].
pub struct RecordedMessages<'r> {
    recording: &'r Recording,
    reader: IndexedReader,
    file: File,
    buffer: Vec<u8>,
    failed: bool,
}

impl Iterator for RecordedMessages<'_> {
    type Item = Result<RecordedMessage, RecordingReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let recording = self.recording;
        let fail = |problem: String| RecordingReadError {
            path: recording.path.clone(),
            topic: String::new(),
            log_time_ns: 0,
            problem,
        };
        loop {
            let event = match self.reader.next_event()? {
                Ok(event) => event,
                Err(e) => {
                    // A broken chunk ends the read: the index can no longer be trusted.
                    self.failed = true;
                    return Some(Err(fail(format!("corrupt data: {e}"))));
                }
            };
            match event {
                IndexedReadEvent::ReadChunkRequest { offset, length } => {
                    let inserted = read_at(&mut self.file, offset, length, &mut self.buffer)
                        .map_err(|e| e.to_string())
                        .and_then(|()| {
                            self.reader
                                .insert_chunk_record_data(offset, &self.buffer)
                                .map_err(|e| e.to_string())
                        });
                    if let Err(problem) = inserted {
                        self.failed = true;
                        return Some(Err(fail(format!("chunk at byte {offset}: {problem}"))));
                    }
                }
                IndexedReadEvent::Message { header, data } => {
                    match recording.decode(
                        header.channel_id,
                        header.sequence,
                        header.log_time,
                        data,
                    ) {
                        Ok(Some(message)) => return Some(Ok(message)),
                        Ok(None) => continue,
                        Err(e) => return Some(Err(e)),
                    }
                }
            }
        }
    }
}

fn read_at(
    file: &mut File,
    offset: u64,
    length: usize,
    buffer: &mut Vec<u8>,
) -> std::io::Result<()> {
    file.seek(SeekFrom::Start(offset))?;
    buffer.resize(length, 0);
    file.read_exact(buffer)
}

fn read_summary(file: &mut File) -> mcap::McapResult<Option<mcap::Summary>> {
    let mut reader = SummaryReader::new();
    while let Some(event) = reader.next_event() {
        match event? {
            SummaryReadEvent::ReadRequest(need) => {
                let read = file.read(reader.insert(need))?;
                reader.notify_read(read);
            }
            SummaryReadEvent::SeekRequest(to) => reader.notify_seeked(file.seek(to)?),
        }
    }
    Ok(reader.finish())
}

fn read_rig_attachment(
    file: &mut File,
    summary: &mcap::Summary,
    origin: &str,
) -> Result<Option<Rig>, RecordingOpenError> {
    let Some(index) = summary
        .attachment_indexes
        .iter()
        .find(|a| a.name == RIG_ATTACHMENT)
    else {
        return Ok(None);
    };
    let format = |problem: String| RecordingOpenError::Format {
        path: origin.to_string(),
        problem,
    };
    let mut buffer = Vec::new();
    read_at(file, index.offset, index.length as usize, &mut buffer)
        .map_err(|e| format(format!("attachment `{RIG_ATTACHMENT}`: {e}")))?;
    let local = mcap::records::AttachmentIndex {
        offset: 0,
        ..index.clone()
    };
    let attachment = mcap::read::attachment(&buffer, &local)
        .map_err(|e| format(format!("attachment `{RIG_ATTACHMENT}`: {e}")))?;
    let text = std::str::from_utf8(&attachment.data)
        .map_err(|e| format(format!("attachment `{RIG_ATTACHMENT}`: {e}")))?;
    let rig = Rig::from_toml(text, &format!("{origin} attachment {RIG_ATTACHMENT}"))
        .map_err(|e| format(e.to_string()))?;
    Ok(Some(rig))
}

/// Whether the recording's tofu-rig metadata sets `key` to `value`.
fn read_metadata_flag(file: &mut File, summary: &mcap::Summary, key: &str, value: &str) -> bool {
    let Some(index) = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == TOFU_METADATA)
    else {
        return false;
    };
    let mut buffer = Vec::new();
    if read_at(file, index.offset, index.length as usize, &mut buffer).is_err() {
        return false;
    }
    let local = mcap::records::MetadataIndex {
        offset: 0,
        ..index.clone()
    };
    mcap::read::metadata(&buffer, &local)
        .is_ok_and(|m| m.metadata.get(key).map(String::as_str) == Some(value))
}
