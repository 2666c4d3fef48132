//! MCAP recordings of a rig with Foxglove protobuf schemas: what `tofu synth
//! record` writes and what replay reads.

pub mod schemas;
mod writer;

pub use writer::{
    EncodedImage, GROUND_TRUTH_TOPIC, ImageFormat, RIG_ATTACHMENT, RecordingStats,
    RecordingWriteError, RecordingWriter, TF_TOPIC, WORLD_FRAME, calibration_topic, encode_image,
    image_topic,
};
