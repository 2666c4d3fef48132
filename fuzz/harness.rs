#![allow(dead_code)] // each target uses one of these
//! What each fuzz target does with one input, shared by the targets
//! (`fuzz_targets/`) and the regression test that replays the seeds and every
//! reproducer found (`tests/fuzz_regressions.rs`). Bad input must give an
//! error, never a panic, an abort or unbounded memory.

use candle_core::Device;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::tofu::Tofu;
use tofu_rig::recording::{RecordedMessage, Recording, TimeRange};
use tofu_rig::rig::Rig;
use tofu_rig::rig::import::{
    LengthUnit, RigSettings, assemble_rig, camera_from_camera_info_yaml_str,
    cameras_from_reference_json_str,
};
use tofu_rig::sync::{SyncConfig, Synchronizer};

/// Images larger than this are not decoded (the pipeline refuses an image
/// whose header disagrees with its calibration before decoding it).
const MAX_DECODED_PIXELS: u64 = 1 << 22;

/// The recording ingest path: open (summary or rebuilt index, rig from the
/// attachment or from the calibration), every message, each frame's image
/// header and (small) pixels, and the synchronizer.
pub fn mcap_ingest(data: &[u8]) {
    let Ok(recording) = Recording::from_bytes(data, "fuzz.mcap", None) else {
        return;
    };
    let mut sync = Synchronizer::new(SyncConfig::for_rig(recording.rig()));
    let Ok(messages) = recording.messages(TimeRange::default()) else {
        return;
    };
    for message in messages.take(10_000) {
        let Ok(RecordedMessage::Frame(frame)) = message else {
            continue;
        };
        if let Ok((w, h)) = frame.image.dimensions()
            && u64::from(w) * u64::from(h) <= MAX_DECODED_PIXELS
        {
            let _ = frame.image.to_rgb();
        }
        let _ = sync.push(frame.stamp, ());
    }
    let _ = sync.finish();
}

/// The rig description and calibration importers; the first byte picks the
/// format (rig TOML, reference JSON, CameraInfo / OpenCV YAML).
pub fn rig_files(data: &[u8]) {
    let Some((&kind, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let settings = RigSettings::default();
    match kind % 3 {
        0 => {
            if let Ok(rig) = Rig::from_toml(text, "fuzz.toml") {
                // What was accepted writes back and reads again.
                if let Err(e) = Rig::from_toml(&rig.to_toml(), "fuzz-again.toml") {
                    panic!("an accepted rig does not read back: {e}");
                }
            }
        }
        1 => {
            let unit = LengthUnit::Centimetre;
            if let Ok(cameras) = cameras_from_reference_json_str(text, "fuzz.json", unit) {
                let _ = assemble_rig(cameras, &settings, "fuzz.json");
            }
        }
        _ => {
            let unit = LengthUnit::Metre;
            if let Ok(camera) = camera_from_camera_info_yaml_str(text, "fuzz.yaml", unit) {
                let _ = assemble_rig(vec![camera], &settings, "fuzz.yaml");
            }
        }
    }
}

/// The model bundle loader and the network's check of the bundle.
pub fn model_bundle(data: &[u8]) {
    if let Ok(bundle) = ModelBundle::from_bytes(data, "fuzz.safetensors", &Device::Cpu) {
        let _ = Tofu::new(&bundle, &Device::Cpu);
    }
}
