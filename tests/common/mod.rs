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

/// The face model folder (beside the repository, or `$TOFU_FACE_MODEL`).
pub fn face_model_dir() -> PathBuf {
    std::env::var_os("TOFU_FACE_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("../shared/facemodel/ict-facekit"))
}

/// The face model, loaded once per test binary.
pub fn face_model() -> &'static tofu_rig::synth::FaceModel {
    static MODEL: std::sync::OnceLock<tofu_rig::synth::FaceModel> = std::sync::OnceLock::new();
    MODEL.get_or_init(|| {
        tofu_rig::synth::FaceModel::load(&face_model_dir()).expect("face model loads")
    })
}

/// The reference-parity fixture folder (beside the repository).
pub fn parity_fixture_dir() -> PathBuf {
    repo_root().join("../shared/fixtures/tofu-reference-parity")
}
