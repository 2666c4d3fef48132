//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The repository root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A file under `tests/data/`.
pub fn test_data(relative: &str) -> PathBuf {
    repo_root().join("tests/data").join(relative)
}

/// A file under `rig-config/`.
pub fn rig_config(name: &str) -> PathBuf {
    repo_root().join("rig-config").join(name)
}
