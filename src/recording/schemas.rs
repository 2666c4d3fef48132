//! Protobuf messages of recordings: the Foxglove schemas a viewer understands
//! (`foxglove.CompressedImage`, `RawImage`, `CameraCalibration`,
//! `FrameTransforms`) and tofu-rig's ground truth (`tofu.FaceGroundTruth`),
//! with the `FileDescriptorSet` each MCAP schema record carries.
//!
//! Field numbers and types follow the published Foxglove `.proto` files; the
//! descriptors are built here so that no generated code is vendored.

use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

/// `google.protobuf.Timestamp`.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message)]
pub struct Timestamp {
    /// Seconds since the Unix epoch.
    #[prost(int64, tag = "1")]
    pub seconds: i64,
    /// Nanoseconds within the second.
    #[prost(int32, tag = "2")]
    pub nanos: i32,
}

impl Timestamp {
    /// From nanoseconds since the Unix epoch.
    pub fn from_nanos(ns: u64) -> Timestamp {
        Timestamp {
            seconds: (ns / 1_000_000_000) as i64,
            nanos: (ns % 1_000_000_000) as i32,
        }
    }

    /// Nanoseconds since the Unix epoch (negative times clamp to 0).
    pub fn to_nanos(&self) -> u64 {
        (self.seconds.max(0) as u64) * 1_000_000_000 + self.nanos.max(0) as u64
    }
}

/// `foxglove.CompressedImage`: an encoded image (`format` "jpeg" or "png").
#[derive(Clone, PartialEq, prost::Message)]
pub struct CompressedImage {
    /// Exposure time.
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    /// Camera frame (the camera name).
    #[prost(string, tag = "4")]
    pub frame_id: String,
    /// Encoded bytes.
    #[prost(bytes = "vec", tag = "2")]
    pub data: Vec<u8>,
    /// "jpeg" or "png".
    #[prost(string, tag = "3")]
    pub format: String,
}

/// `foxglove.RawImage`: uncompressed pixels (`encoding` rgb8, bgr8, mono8).
#[derive(Clone, PartialEq, prost::Message)]
pub struct RawImage {
    /// Exposure time.
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    /// Camera frame (the camera name).
    #[prost(string, tag = "7")]
    pub frame_id: String,
    /// Columns.
    #[prost(fixed32, tag = "2")]
    pub width: u32,
    /// Rows.
    #[prost(fixed32, tag = "3")]
    pub height: u32,
    /// Pixel encoding.
    #[prost(string, tag = "4")]
    pub encoding: String,
    /// Bytes per row.
    #[prost(fixed32, tag = "5")]
    pub step: u32,
    /// Pixels, row-major.
    #[prost(bytes = "vec", tag = "6")]
    pub data: Vec<u8>,
}

/// `foxglove.CameraCalibration` (ROS CameraInfo semantics).
#[derive(Clone, PartialEq, prost::Message)]
pub struct CameraCalibration {
    /// Validity time.
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    /// Camera frame (the camera name).
    #[prost(string, tag = "9")]
    pub frame_id: String,
    /// Image columns.
    #[prost(fixed32, tag = "2")]
    pub width: u32,
    /// Image rows.
    #[prost(fixed32, tag = "3")]
    pub height: u32,
    /// "plumb_bob" or "rational_polynomial".
    #[prost(string, tag = "4")]
    pub distortion_model: String,
    /// Distortion coefficients, OpenCV order.
    #[prost(double, repeated, tag = "5")]
    pub d: Vec<f64>,
    /// Intrinsics K, 3×3 row-major.
    #[prost(double, repeated, tag = "6")]
    pub k: Vec<f64>,
    /// Rectification R, 3×3 row-major.
    #[prost(double, repeated, tag = "7")]
    pub r: Vec<f64>,
    /// Projection P, 3×4 row-major.
    #[prost(double, repeated, tag = "8")]
    pub p: Vec<f64>,
}

/// `foxglove.Vector3`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Vector3 {
    /// x.
    #[prost(double, tag = "1")]
    pub x: f64,
    /// y.
    #[prost(double, tag = "2")]
    pub y: f64,
    /// z.
    #[prost(double, tag = "3")]
    pub z: f64,
}

/// `foxglove.Quaternion`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Quaternion {
    /// x.
    #[prost(double, tag = "1")]
    pub x: f64,
    /// y.
    #[prost(double, tag = "2")]
    pub y: f64,
    /// z.
    #[prost(double, tag = "3")]
    pub z: f64,
    /// w.
    #[prost(double, tag = "4")]
    pub w: f64,
}

/// `foxglove.FrameTransform`: the pose of `child_frame_id` in
/// `parent_frame_id` (for a camera: `world_from_camera`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct FrameTransform {
    /// Validity time.
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    /// Parent frame.
    #[prost(string, tag = "2")]
    pub parent_frame_id: String,
    /// Child frame.
    #[prost(string, tag = "3")]
    pub child_frame_id: String,
    /// Child origin in the parent, metres.
    #[prost(message, optional, tag = "4")]
    pub translation: Option<Vector3>,
    /// Child orientation in the parent.
    #[prost(message, optional, tag = "5")]
    pub rotation: Option<Quaternion>,
}

/// `foxglove.FrameTransforms`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct FrameTransforms {
    /// The transforms.
    #[prost(message, repeated, tag = "1")]
    pub transforms: Vec<FrameTransform>,
}

/// `tofu.FaceGroundTruth`: the exact face of one frame of a synthetic
/// recording.
#[derive(Clone, PartialEq, prost::Message)]
pub struct FaceGroundTruth {
    /// Exposure time of the frame.
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    /// Frame the vertices are in ("world").
    #[prost(string, tag = "2")]
    pub frame_id: String,
    /// Number of vertices (the face region of the model).
    #[prost(fixed32, tag = "3")]
    pub vertex_count: u32,
    /// Vertex positions, metres, x y z per vertex, f32 little-endian.
    #[prost(bytes = "vec", tag = "4")]
    pub vertices_f32le: Vec<u8>,
    /// Identity coefficients of the face model.
    #[prost(float, repeated, tag = "5")]
    pub identity: Vec<f32>,
    /// Expression blendshape weights.
    #[prost(float, repeated, tag = "6")]
    pub expression: Vec<f32>,
    /// Gaze (yaw, pitch), radians.
    #[prost(float, repeated, tag = "7")]
    pub gaze_rad: Vec<f32>,
    /// Head origin in the world (world_from_head), metres.
    #[prost(message, optional, tag = "8")]
    pub head_translation: Option<Vector3>,
    /// Head orientation in the world.
    #[prost(message, optional, tag = "9")]
    pub head_rotation: Option<Quaternion>,
    /// Per camera (rig order), a bit per vertex (LSB first): seen by it.
    #[prost(bytes = "vec", repeated, tag = "10")]
    pub visibility: Vec<Vec<u8>>,
}

impl FaceGroundTruth {
    /// Decoded vertex positions, metres.
    pub fn vertices(&self) -> Vec<[f32; 3]> {
        self.vertices_f32le
            .chunks_exact(12)
            .map(|b| {
                let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
                [f(0), f(4), f(8)]
            })
            .collect()
    }
}

/// A schema as MCAP stores it: name, encoding "protobuf", and a serialised
/// `FileDescriptorSet` holding the message's file and its dependencies.
pub struct Schema {
    /// Fully qualified message name.
    pub name: &'static str,
    /// Serialised `FileDescriptorSet`.
    pub data: Vec<u8>,
}

/// Schema of [`CompressedImage`].
pub fn compressed_image_schema() -> Schema {
    schema(
        "foxglove.CompressedImage",
        vec![
            timestamp_file(),
            foxglove_file(
                "CompressedImage",
                &[
                    message_field("timestamp", 1, ".google.protobuf.Timestamp"),
                    scalar("frame_id", 4, Type::String),
                    scalar("data", 2, Type::Bytes),
                    scalar("format", 3, Type::String),
                ],
                &["google/protobuf/timestamp.proto"],
            ),
        ],
    )
}

/// Schema of [`RawImage`].
pub fn raw_image_schema() -> Schema {
    schema(
        "foxglove.RawImage",
        vec![
            timestamp_file(),
            foxglove_file(
                "RawImage",
                &[
                    message_field("timestamp", 1, ".google.protobuf.Timestamp"),
                    scalar("frame_id", 7, Type::String),
                    scalar("width", 2, Type::Fixed32),
                    scalar("height", 3, Type::Fixed32),
                    scalar("encoding", 4, Type::String),
                    scalar("step", 5, Type::Fixed32),
                    scalar("data", 6, Type::Bytes),
                ],
                &["google/protobuf/timestamp.proto"],
            ),
        ],
    )
}

/// Schema of [`CameraCalibration`].
pub fn camera_calibration_schema() -> Schema {
    schema(
        "foxglove.CameraCalibration",
        vec![
            timestamp_file(),
            foxglove_file(
                "CameraCalibration",
                &[
                    message_field("timestamp", 1, ".google.protobuf.Timestamp"),
                    scalar("frame_id", 9, Type::String),
                    scalar("width", 2, Type::Fixed32),
                    scalar("height", 3, Type::Fixed32),
                    scalar("distortion_model", 4, Type::String),
                    repeated("D", 5, Type::Double),
                    repeated("K", 6, Type::Double),
                    repeated("R", 7, Type::Double),
                    repeated("P", 8, Type::Double),
                ],
                &["google/protobuf/timestamp.proto"],
            ),
        ],
    )
}

/// Schema of [`FrameTransforms`].
pub fn frame_transforms_schema() -> Schema {
    let mut files = geometry_files();
    files.push(frame_transform_file());
    files.push(foxglove_file(
        "FrameTransforms",
        &[repeated_message(
            "transforms",
            1,
            ".foxglove.FrameTransform",
        )],
        &["foxglove/FrameTransform.proto"],
    ));
    schema("foxglove.FrameTransforms", files)
}

/// Schema of [`FaceGroundTruth`].
pub fn face_ground_truth_schema() -> Schema {
    let mut files = geometry_files();
    files.push(FileDescriptorProto {
        name: Some("tofu/FaceGroundTruth.proto".into()),
        package: Some("tofu".into()),
        dependency: vec![
            "google/protobuf/timestamp.proto".into(),
            "foxglove/Vector3.proto".into(),
            "foxglove/Quaternion.proto".into(),
        ],
        message_type: vec![message(
            "FaceGroundTruth",
            &[
                message_field("timestamp", 1, ".google.protobuf.Timestamp"),
                scalar("frame_id", 2, Type::String),
                scalar("vertex_count", 3, Type::Fixed32),
                scalar("vertices_f32le", 4, Type::Bytes),
                repeated("identity", 5, Type::Float),
                repeated("expression", 6, Type::Float),
                repeated("gaze_rad", 7, Type::Float),
                message_field("head_translation", 8, ".foxglove.Vector3"),
                message_field("head_rotation", 9, ".foxglove.Quaternion"),
                repeated("visibility", 10, Type::Bytes),
            ],
        )],
        syntax: Some("proto3".into()),
        ..Default::default()
    });
    schema("tofu.FaceGroundTruth", files)
}

fn schema(name: &'static str, file: Vec<FileDescriptorProto>) -> Schema {
    Schema {
        name,
        data: FileDescriptorSet { file }.encode_to_vec(),
    }
}

fn timestamp_file() -> FileDescriptorProto {
    FileDescriptorProto {
        name: Some("google/protobuf/timestamp.proto".into()),
        package: Some("google.protobuf".into()),
        message_type: vec![message(
            "Timestamp",
            &[
                scalar("seconds", 1, Type::Int64),
                scalar("nanos", 2, Type::Int32),
            ],
        )],
        syntax: Some("proto3".into()),
        ..Default::default()
    }
}

/// Timestamp, Vector3 and Quaternion files.
fn geometry_files() -> Vec<FileDescriptorProto> {
    let xyz = [
        scalar("x", 1, Type::Double),
        scalar("y", 2, Type::Double),
        scalar("z", 3, Type::Double),
    ];
    let mut xyzw = xyz.to_vec();
    xyzw.push(scalar("w", 4, Type::Double));
    vec![
        timestamp_file(),
        foxglove_file("Vector3", &xyz, &[]),
        foxglove_file("Quaternion", &xyzw, &[]),
    ]
}

fn frame_transform_file() -> FileDescriptorProto {
    foxglove_file(
        "FrameTransform",
        &[
            message_field("timestamp", 1, ".google.protobuf.Timestamp"),
            scalar("parent_frame_id", 2, Type::String),
            scalar("child_frame_id", 3, Type::String),
            message_field("translation", 4, ".foxglove.Vector3"),
            message_field("rotation", 5, ".foxglove.Quaternion"),
        ],
        &[
            "google/protobuf/timestamp.proto",
            "foxglove/Vector3.proto",
            "foxglove/Quaternion.proto",
        ],
    )
}

/// `foxglove/<Name>.proto` holding one message `foxglove.<Name>`.
fn foxglove_file(
    name: &str,
    fields: &[FieldDescriptorProto],
    dependencies: &[&str],
) -> FileDescriptorProto {
    FileDescriptorProto {
        name: Some(format!("foxglove/{name}.proto")),
        package: Some("foxglove".into()),
        dependency: dependencies.iter().map(|d| d.to_string()).collect(),
        message_type: vec![message(name, fields)],
        syntax: Some("proto3".into()),
        ..Default::default()
    }
}

fn message(name: &str, fields: &[FieldDescriptorProto]) -> DescriptorProto {
    DescriptorProto {
        name: Some(name.into()),
        field: fields.to_vec(),
        ..Default::default()
    }
}

fn field(
    name: &str,
    number: i32,
    label: Label,
    kind: Type,
    type_name: Option<&str>,
) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.into()),
        number: Some(number),
        label: Some(label as i32),
        r#type: Some(kind as i32),
        type_name: type_name.map(str::to_string),
        json_name: Some(name.into()),
        ..Default::default()
    }
}

fn scalar(name: &str, number: i32, kind: Type) -> FieldDescriptorProto {
    field(name, number, Label::Optional, kind, None)
}

fn repeated(name: &str, number: i32, kind: Type) -> FieldDescriptorProto {
    field(name, number, Label::Repeated, kind, None)
}

fn message_field(name: &str, number: i32, type_name: &str) -> FieldDescriptorProto {
    field(
        name,
        number,
        Label::Optional,
        Type::Message,
        Some(type_name),
    )
}

fn repeated_message(name: &str, number: i32, type_name: &str) -> FieldDescriptorProto {
    field(
        name,
        number,
        Label::Repeated,
        Type::Message,
        Some(type_name),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptors_name_every_dependency_they_use() {
        for schema in [
            compressed_image_schema(),
            raw_image_schema(),
            camera_calibration_schema(),
            frame_transforms_schema(),
            face_ground_truth_schema(),
        ] {
            let set = FileDescriptorSet::decode(schema.data.as_slice()).unwrap();
            let names: Vec<&str> = set.file.iter().map(|f| f.name()).collect();
            for file in &set.file {
                for dependency in &file.dependency {
                    assert!(
                        names.contains(&dependency.as_str()),
                        "{}: {dependency} missing",
                        schema.name
                    );
                }
            }
            let (package, message) = schema.name.rsplit_once('.').unwrap();
            assert!(
                set.file.iter().any(|f| f.package() == package
                    && f.message_type.iter().any(|m| m.name() == message))
            );
        }
    }

    #[test]
    fn timestamp_round_trip() {
        let ns = 1_767_225_600_123_456_789;
        assert_eq!(Timestamp::from_nanos(ns).to_nanos(), ns);
    }
}
