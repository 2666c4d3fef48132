//! MCAP recordings of a rig with Foxglove protobuf schemas: what `tofu synth
//! record` writes and what replay reads.

mod chunks;
mod reader;
pub mod schemas;
mod writer;

pub use chunks::{TimeRange, Truncation};
pub use reader::{
    RecordedMessage, RecordedMessages, Recording, RecordingOpenError, RecordingReadError,
};
pub use writer::{
    ChunkCompression, EncodedImage, GROUND_TRUTH_TOPIC, ImageFormat, RIG_ATTACHMENT,
    RecordingOptions, RecordingStats, RecordingWriteError, RecordingWriter, TF_TOPIC,
    TOFU_METADATA, WORLD_FRAME, calibration_topic, encode_image, image_topic,
};
