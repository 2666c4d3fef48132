//! Errors of loading, validating and importing rig descriptions. Every variant
//! names the file (or other origin) and, where one is at fault, the camera and
//! the field.

use std::fmt;

/// Where in a rig description a problem is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// A rig-level field.
    Rig,
    /// The `[capture_volume]` table.
    CaptureVolume,
    /// A camera, by name (or by its 1-based position when it has no name).
    Camera(String),
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Rig => write!(f, "rig"),
            Location::CaptureVolume => write!(f, "capture_volume"),
            Location::Camera(name) => write!(f, "camera `{name}`"),
        }
    }
}

/// A rig description that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    /// The file could not be read.
    #[error("{origin}: cannot read: {source}")]
    Read {
        /// File path.
        origin: String,
        /// The I/O failure.
        source: std::io::Error,
    },
    /// The text is not valid TOML/YAML/JSON, or its structure does not match
    /// (missing or mistyped field); the message carries the line and field.
    #[error("{origin}: {location}: {message}")]
    Syntax {
        /// File path.
        origin: String,
        /// Where the problem is.
        location: Location,
        /// The parser's description, naming the field.
        message: String,
    },
    /// A field has a value the rig cannot work with.
    #[error("{origin}: {location}: field `{field}`: {problem}")]
    Field {
        /// File path.
        origin: String,
        /// Where the problem is.
        location: Location,
        /// Field name (dotted for nested fields).
        field: String,
        /// What is wrong with the value.
        problem: String,
    },
    /// Two cameras share a name.
    #[error("{origin}: camera `{name}` is defined twice (camera entries {first} and {second})")]
    DuplicateCamera {
        /// File path.
        origin: String,
        /// The repeated name.
        name: String,
        /// 1-based position of the first entry.
        first: usize,
        /// 1-based position of the second entry.
        second: usize,
    },
    /// A camera sees none of the capture volume.
    #[error(
        "{origin}: camera `{camera}` cannot see the capture volume (centre and all 8 corners are outside its image or behind it)"
    )]
    VolumeNotVisible {
        /// File path.
        origin: String,
        /// Camera name.
        camera: String,
    },
    /// Writing the rig out failed.
    #[error("{origin}: cannot write: {message}")]
    Write {
        /// File path.
        origin: String,
        /// What failed.
        message: String,
    },
}

/// Result alias of the rig module.
pub type Result<T> = std::result::Result<T, RigError>;
