//! Reads MCAP recordings of a rig through their index: frames of every camera
//! and ground truth, in log-time order, optionally within a time range, with
//! bounded memory (one chunk at a time). The rig comes from the recording's
//! `rig.toml` attachment, or is given, and is then checked against the
//! recording's calibration.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};
use prost::Message;

use nalgebra::Isometry3;

use super::chunks::{
    ChunkMessages, ReadSeek, Source, TimeRange, Truncation, read_span, salvage_summary,
};
use super::schemas::{
    CameraCalibration, CompressedImage, FaceGroundTruth, FrameTransforms, RawImage,
};
use super::writer::{
    GROUND_TRUTH_TOPIC, RIG_ATTACHMENT, TF_TOPIC, TOFU_METADATA, calibration_topic, image_topic,
};
use crate::frame::{Frame, FrameStamp, ImageData, PixelFormat};
use crate::rig::import::{RigSettings, assemble_rig};
use crate::rig::{Camera, Distortion, PinholeIntrinsics, Resolution, Rig};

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
    /// No rig was given, the recording carries none, and none can be built
    /// from its calibration.
    #[error(
        "{path}: no `{RIG_ATTACHMENT}` attachment and no rig from its calibration ({detail}); give the rig TOML (--rig)"
    )]
    NoRig {
        /// File path.
        path: String,
        /// Why the calibration channels do not make a rig.
        detail: String,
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

/// A message (or a chunk of them) that could not be read; reading can go
/// on after it.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{path}: {}{problem}", if topic.is_empty() { String::new() } else { format!("topic `{topic}` at {log_time_ns} ns: ") })]
pub struct RecordingReadError {
    /// File path.
    pub path: String,
    /// Channel topic (empty for a damaged chunk, whose problem says where it is).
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

enum ChannelRole {
    Image { camera: usize, raw: bool },
    GroundTruth,
}

/// An open recording.
pub struct Recording {
    path: String,
    source: Source,
    summary: mcap::Summary,
    rig: Rig,
    roles: HashMap<u16, ChannelRole>,
    sequence_is_trigger: bool,
    truncation: Option<Truncation>,
    notes: Vec<String>,
}

impl Recording {
    /// Opens a recording. With `rig`, the recording's calibration must match
    /// it; without, the recording's `rig.toml` attachment is used.
    pub fn open(path: &Path, rig: Option<&Rig>) -> Result<Recording, RecordingOpenError> {
        if path.is_dir() {
            return Err(RecordingOpenError::Read {
                path: path.display().to_string(),
                source: std::io::Error::other("is a folder, not an MCAP file"),
            });
        }
        Recording::from_source(
            Source::File(path.to_path_buf()),
            path.display().to_string(),
            rig,
        )
    }

    /// A recording from its bytes in memory; `origin` names it in errors and
    /// its stem names a rig built from the calibration.
    pub fn from_bytes(
        bytes: impl Into<std::sync::Arc<[u8]>>,
        origin: &str,
        rig: Option<&Rig>,
    ) -> Result<Recording, RecordingOpenError> {
        Recording::from_source(Source::Bytes(bytes.into()), origin.to_string(), rig)
    }

    fn from_source(
        source: Source,
        origin: String,
        rig: Option<&Rig>,
    ) -> Result<Recording, RecordingOpenError> {
        let mut input = source.open().map_err(|source| RecordingOpenError::Read {
            path: origin.clone(),
            source,
        })?;
        let file = input.as_mut();
        let format = |problem: String| RecordingOpenError::Format {
            path: origin.clone(),
            problem,
        };
        // Without a usable summary (a recorder killed, a copy cut short) the
        // index is rebuilt from the records that are whole.
        let (summary, truncation) = match read_summary(file) {
            Ok(Some(summary)) => (summary, None),
            Ok(None) | Err(_) => {
                let (summary, truncation) = salvage_summary(file)
                    .map_err(|e| format(format!("not a readable MCAP file: {e}")))?;
                (summary, Some(truncation))
            }
        };
        // What could be read despite a problem, said once the file is open.
        let mut notes = Vec::new();
        let rig = match rig {
            // A given rig needs no attachment (a damaged one does not matter).
            Some(given) => given.clone(),
            None => match read_rig_attachment(file, &summary, &origin) {
                Ok(Some(attached)) => attached,
                Ok(None) => rig_from_calibration(file, &summary, &origin)?,
                Err(damaged) => {
                    let rig = rig_from_calibration(file, &summary, &origin).map_err(|e| {
                        format(format!(
                            "{damaged}; and the recorded calibration gives no rig either ({e})"
                        ))
                    })?;
                    notes.push(format!(
                        "{damaged}; the rig was built from the recorded calibration instead (or give --rig)"
                    ));
                    rig
                }
            },
        };
        let sequence_is_trigger = read_metadata_flag(file, &summary, "sequence", "trigger");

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
            source,
            summary,
            rig,
            roles,
            sequence_is_trigger,
            truncation,
            notes,
        };
        let mut recording = recording;
        let missing = recording.check_rig(file)?;
        recording.notes.extend(missing);
        Ok(recording)
    }

    /// The rig the recording is read with.
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// What was read despite a problem (a damaged attachment, a rig camera
    /// without images), one sentence each.
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// Where a file without a usable summary ends, and what could be read.
    pub fn truncation(&self) -> Option<&Truncation> {
        self.truncation.as_ref()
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
        let file = self
            .source
            .open()
            .map_err(|source| RecordingOpenError::Read {
                path: self.path.clone(),
                source,
            })?;
        let channels = self.roles.keys().copied().collect();
        Ok(RecordedMessages {
            recording: self,
            chunks: ChunkMessages::new(file, &self.summary, channels, range),
        })
    }

    /// Each calibration and pose in the recording matches the rig's camera;
    /// rig cameras without an image channel are returned as notes (their
    /// sets go on without them), unless fewer than the rig's minimum views
    /// have one.
    fn check_rig(&self, file: &mut dyn ReadSeek) -> Result<Vec<String>, RecordingOpenError> {
        let mismatch = |camera: &str, problem: String| RecordingOpenError::RigMismatch {
            path: self.path.clone(),
            rig: self.rig.name.clone(),
            camera: camera.to_string(),
            problem,
        };
        let names: Vec<String> = self.rig.cameras.iter().map(|c| c.name.clone()).collect();
        let recorded = recorded_cameras(file, &self.summary, &self.path, &names)?;
        let mut without_images = Vec::new();
        for (index, camera) in self.rig.cameras.iter().enumerate() {
            let has_images = self
                .roles
                .values()
                .any(|r| matches!(r, ChannelRole::Image { camera: c, .. } if *c == index));
            if !has_images {
                without_images.push(camera.name.as_str());
            }
            let Some(seen) = recorded.get(&camera.name) else {
                continue;
            };
            if let Some(calibration) = &seen.calibration {
                let from_recording =
                    camera_from_calibration(&camera.name, calibration, camera.camera_from_world)
                        .map_err(|problem| mismatch(&camera.name, problem))?;
                differences(camera, &from_recording, "recorded calibration")
                    .map_err(|problem| mismatch(&camera.name, problem))?;
            }
            if let Some(pose) = seen.camera_from_world {
                let posed = Camera {
                    camera_from_world: pose,
                    ..camera.clone()
                };
                differences(camera, &posed, "recorded pose (/tf)")
                    .map_err(|problem| mismatch(&camera.name, problem))?;
            }
        }
        let with_images = self.rig.cameras.len() - without_images.len();
        if let Some(first) = without_images.first()
            && with_images < self.rig.min_views.max(1)
        {
            return Err(mismatch(
                first,
                format!(
                    "no image channel `{}` in the recording, and only {with_images} of the rig's cameras have one (the rig needs {})",
                    image_topic(first),
                    self.rig.min_views
                ),
            ));
        }
        Ok(without_images
            .iter()
            .map(|name| {
                format!(
                    "rig camera `{name}` has no image channel `{}`: its views are missing from every set",
                    image_topic(name)
                )
            })
            .collect())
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
/// A damaged chunk is one error item; the chunks after it are still read.
pub struct RecordedMessages<'r> {
    recording: &'r Recording,
    chunks: ChunkMessages<Box<dyn ReadSeek>>,
}

impl Iterator for RecordedMessages<'_> {
    type Item = Result<RecordedMessage, RecordingReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        let recording = self.recording;
        loop {
            match self.chunks.next()? {
                Ok(m) => match recording.decode(m.channel_id, m.sequence, m.log_time, &m.data) {
                    Ok(Some(message)) => return Some(Ok(message)),
                    Ok(None) => continue,
                    Err(e) => return Some(Err(e)),
                },
                Err(failure) => {
                    return Some(Err(RecordingReadError {
                        path: recording.path.clone(),
                        topic: String::new(),
                        log_time_ns: failure.start_ns,
                        problem: failure.to_string(),
                    }));
                }
            }
        }
    }
}

fn read_summary(file: &mut dyn ReadSeek) -> mcap::McapResult<Option<mcap::Summary>> {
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

/// What a recording says about one camera.
#[derive(Default)]
struct RecordedCamera {
    calibration: Option<CameraCalibration>,
    camera_from_world: Option<Isometry3<f64>>,
}

/// The calibration of each named camera and its pose from `/tf`; a camera
/// recorded with two different calibrations or poses is an error naming
/// both (which one is right cannot be known).
fn recorded_cameras(
    file: &mut dyn ReadSeek,
    summary: &mcap::Summary,
    origin: &str,
    names: &[String],
) -> Result<HashMap<String, RecordedCamera>, RecordingOpenError> {
    let format = |problem: String| RecordingOpenError::Format {
        path: origin.to_string(),
        problem,
    };
    let mut topics: Vec<String> = names.iter().map(|n| calibration_topic(n)).collect();
    topics.push(TF_TOPIC.to_string());
    let messages = messages_on(file, summary, &topics).map_err(format)?;
    let mut cameras: HashMap<String, RecordedCamera> = HashMap::new();
    for name in names {
        let topic = calibration_topic(name);
        for (n, data) in messages.get(&topic).into_iter().flatten().enumerate() {
            let calibration = CameraCalibration::decode(data.as_slice())
                .map_err(|e| format(format!("topic `{topic}`: {e}")))?;
            let entry = cameras.entry(name.clone()).or_default();
            match &entry.calibration {
                Some(first) if *first != calibration => {
                    return Err(format(format!(
                        "topic `{topic}`: camera `{name}` has two different calibrations (message 1 and message {}): K {:?} and {:?}",
                        n + 1,
                        first.k,
                        calibration.k
                    )));
                }
                Some(_) => {}
                None => entry.calibration = Some(calibration),
            }
        }
    }
    for data in messages.get(TF_TOPIC).into_iter().flatten() {
        let transforms = FrameTransforms::decode(data.as_slice())
            .map_err(|e| format(format!("topic `{TF_TOPIC}`: {e}")))?;
        for transform in transforms.transforms {
            if !names.contains(&transform.child_frame_id) {
                continue;
            }
            let (t, q) = (
                transform.translation.unwrap_or_default(),
                transform.rotation.unwrap_or_default(),
            );
            let camera = &transform.child_frame_id;
            let values = [t.x, t.y, t.z, q.w, q.x, q.y, q.z];
            if !values.iter().all(|v| v.is_finite()) {
                return Err(format(format!(
                    "topic `{TF_TOPIC}`: camera `{camera}` has a non-finite pose (translation {:?}, rotation {:?})",
                    [t.x, t.y, t.z],
                    [q.w, q.x, q.y, q.z]
                )));
            }
            let rotation = nalgebra::Quaternion::new(q.w, q.x, q.y, q.z);
            let Some(rotation) = nalgebra::UnitQuaternion::try_new(rotation, 1e-9) else {
                return Err(format(format!(
                    "topic `{TF_TOPIC}`: camera `{camera}` has a zero rotation quaternion"
                )));
            };
            let world_from_camera =
                Isometry3::from_parts(nalgebra::Translation3::new(t.x, t.y, t.z), rotation);
            let entry = cameras.entry(camera.clone()).or_default();
            let pose = world_from_camera.inverse();
            let differs = |first: &Isometry3<f64>| {
                (first.translation.vector - pose.translation.vector).norm() > 1e-9
                    || first.rotation.angle_to(&pose.rotation) > 1e-9
            };
            if let Some(first) = entry.camera_from_world.filter(differs) {
                return Err(format(format!(
                    "topic `{TF_TOPIC}`: camera `{camera}` has two different poses: translation {:?} and {:?} m (camera from world)",
                    first.translation.vector.as_slice(),
                    pose.translation.vector.as_slice()
                )));
            }
            entry.camera_from_world = Some(pose);
        }
    }
    Ok(cameras)
}

/// The bodies of the messages on each of `topics` present in the file, in
/// log-time order (reading stops once the index's message counts are met).
fn messages_on(
    file: &mut dyn ReadSeek,
    summary: &mcap::Summary,
    topics: &[String],
) -> Result<HashMap<String, Vec<Vec<u8>>>, String> {
    let wanted: Vec<String> = summary
        .channels
        .values()
        .map(|c| c.topic.clone())
        .filter(|t| topics.contains(t))
        .collect();
    let mut found: HashMap<String, Vec<Vec<u8>>> = HashMap::new();
    if wanted.is_empty() {
        return Ok(found);
    }
    let channels: HashSet<u16> = summary
        .channels
        .iter()
        .filter(|(_, c)| wanted.contains(&c.topic))
        .map(|(&id, _)| id)
        .collect();
    // Without statistics (a salvaged index), every chunk is read.
    let expected: Option<u64> = summary.stats.as_ref().map(|s| {
        channels
            .iter()
            .map(|id| s.channel_message_counts.get(id).copied().unwrap_or(0))
            .sum()
    });
    let mut read = 0u64;
    // A damaged chunk here is reported when the messages are read.
    for message in ChunkMessages::new(file, summary, channels, TimeRange::default()).flatten() {
        let Some(channel) = summary.channels.get(&message.channel_id) else {
            continue;
        };
        found
            .entry(channel.topic.clone())
            .or_default()
            .push(message.data);
        read += 1;
        if expected.is_some_and(|e| read >= e) {
            break;
        }
    }
    Ok(found)
}

/// A camera from a CameraInfo-style calibration and a pose.
fn camera_from_calibration(
    name: &str,
    calibration: &CameraCalibration,
    camera_from_world: Isometry3<f64>,
) -> Result<Camera, String> {
    let k = &calibration.k;
    if k.len() != 9 || k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
        return Err(format!(
            "calibration K {k:?} is not a pinhole matrix without skew"
        ));
    }
    // CameraInfo's plumb_bob with all zeros is an ideal lens.
    let distortion = if calibration.d.iter().all(|&d| d == 0.0) {
        Distortion::None
    } else {
        Distortion::from_coefficients(&calibration.distortion_model, &calibration.d)
            .map_err(|e| format!("calibration: {e}"))?
    };
    Ok(Camera {
        name: name.to_string(),
        resolution: Resolution {
            width: calibration.width,
            height: calibration.height,
        },
        intrinsics: PinholeIntrinsics {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
        },
        distortion,
        camera_from_world,
    })
}

/// Where a recorded camera differs from the rig's beyond rounding.
fn differences(rig: &Camera, recorded: &Camera, what: &str) -> Result<(), String> {
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1.0);
    if rig.resolution != recorded.resolution {
        let (a, b) = (rig.resolution, recorded.resolution);
        return Err(format!(
            "{what}: resolution {}×{} differs from the rig's {}×{}",
            b.width, b.height, a.width, a.height
        ));
    }
    let (a, b) = (rig.intrinsics, recorded.intrinsics);
    if !(close(a.fx, b.fx) && close(a.fy, b.fy) && close(a.cx, b.cx) && close(a.cy, b.cy)) {
        return Err(format!(
            "{what}: intrinsics {b:?} differ from the rig's {a:?}"
        ));
    }
    let padded =
        |d: Vec<f64>| -> Vec<f64> { (0..8).map(|i| d.get(i).copied().unwrap_or(0.0)).collect() };
    let (da, db) = (
        padded(rig.distortion.coefficients()),
        padded(recorded.distortion.coefficients()),
    );
    if !da.iter().zip(&db).all(|(x, y)| close(*x, *y)) {
        return Err(format!(
            "{what}: distortion {:?} differs from the rig's {:?}",
            recorded.distortion, rig.distortion
        ));
    }
    let delta = rig.camera_from_world.inverse() * recorded.camera_from_world;
    let (metres, radians) = (delta.translation.vector.norm(), delta.rotation.angle());
    if metres > 1e-6 || radians > 1e-6 {
        return Err(format!(
            "{what}: pose differs from the rig's by {:.3} mm and {:.4}°",
            metres * 1e3,
            radians.to_degrees()
        ));
    }
    Ok(())
}

/// A rig for a recording that carries none: its cameras from the image,
/// calibration and `/tf` channels; frame rate from the image rate; the
/// remaining settings as for imported calibrations.
fn rig_from_calibration(
    file: &mut dyn ReadSeek,
    summary: &mcap::Summary,
    origin: &str,
) -> Result<Rig, RecordingOpenError> {
    let no_rig = |detail: String| RecordingOpenError::NoRig {
        path: origin.to_string(),
        detail,
    };
    let mut names: Vec<String> = summary
        .channels
        .values()
        .filter_map(|c| {
            c.topic
                .strip_prefix('/')?
                .strip_suffix("/image")
                .map(str::to_string)
        })
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(no_rig("no `/<camera>/image` channels".into()));
    }
    let recorded = recorded_cameras(file, summary, origin, &names)?;
    let mut cameras = Vec::with_capacity(names.len());
    for name in &names {
        let seen = recorded.get(name);
        let calibration = seen.and_then(|s| s.calibration.as_ref()).ok_or_else(|| {
            no_rig(format!(
                "camera `{name}` has no calibration on `{}`",
                calibration_topic(name)
            ))
        })?;
        let pose = seen
            .and_then(|s| s.camera_from_world)
            .ok_or_else(|| no_rig(format!("camera `{name}` has no pose on `{TF_TOPIC}`")))?;
        cameras.push(
            camera_from_calibration(name, calibration, pose)
                .map_err(|problem| no_rig(format!("camera `{name}`: {problem}")))?,
        );
    }
    let fps = summary
        .stats
        .as_ref()
        .and_then(|stats| {
            let channel = summary
                .channels
                .iter()
                .find(|(_, c)| c.topic == image_topic(&names[0]))?
                .0;
            let count = *stats.channel_message_counts.get(channel)?;
            let span_s = stats
                .message_end_time
                .saturating_sub(stats.message_start_time) as f64
                / 1e9;
            (count > 1 && span_s > 0.0)
                .then(|| ((count - 1) as f64 / span_s * 100.0).round() / 100.0)
        })
        .unwrap_or(30.0);
    let settings = RigSettings {
        name: Path::new(origin)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "recording".into()),
        fps,
        ..RigSettings::default()
    };
    assemble_rig(cameras, &settings, &origin).map_err(|e| no_rig(e.to_string()))
}

fn read_rig_attachment(
    file: &mut dyn ReadSeek,
    summary: &mcap::Summary,
    origin: &str,
) -> Result<Option<Rig>, RecordingOpenError> {
    let format = |problem: String| RecordingOpenError::Format {
        path: origin.to_string(),
        problem,
    };
    let mut texts: Vec<(u64, String)> = Vec::new();
    for index in summary
        .attachment_indexes
        .iter()
        .filter(|a| a.name == RIG_ATTACHMENT)
    {
        let buffer = read_span(file, index.offset, index.length)
            .map_err(|e| format(format!("attachment `{RIG_ATTACHMENT}`: {e}")))?;
        let local = mcap::records::AttachmentIndex {
            offset: 0,
            ..index.clone()
        };
        let attachment = mcap::read::attachment(&buffer, &local)
            .map_err(|e| format(format!("attachment `{RIG_ATTACHMENT}`: {e}")))?;
        let text = String::from_utf8(attachment.data.into_owned())
            .map_err(|e| format(format!("attachment `{RIG_ATTACHMENT}`: {e}")))?;
        texts.push((index.offset, text));
    }
    let Some((first_at, text)) = texts.first() else {
        return Ok(None);
    };
    if let Some((other_at, _)) = texts.iter().find(|(_, other)| other != text) {
        return Err(format(format!(
            "two different `{RIG_ATTACHMENT}` attachments (at bytes {first_at} and {other_at})"
        )));
    }
    let rig = Rig::from_toml(text, &format!("{origin} attachment {RIG_ATTACHMENT}"))
        .map_err(|e| format(e.to_string()))?;
    Ok(Some(rig))
}

/// Whether the recording's tofu-rig metadata sets `key` to `value`.
fn read_metadata_flag(
    file: &mut dyn ReadSeek,
    summary: &mcap::Summary,
    key: &str,
    value: &str,
) -> bool {
    let Some(index) = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == TOFU_METADATA)
    else {
        return false;
    };
    let Ok(buffer) = read_span(file, index.offset, index.length) else {
        return false;
    };
    let local = mcap::records::MetadataIndex {
        offset: 0,
        ..index.clone()
    };
    mcap::read::metadata(&buffer, &local)
        .is_ok_and(|m| m.metadata.get(key).map(String::as_str) == Some(value))
}
