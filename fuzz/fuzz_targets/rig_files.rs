//! The rig description and calibration importers: the first byte picks
//! the format (rig TOML, reference JSON, CameraInfo / OpenCV YAML).
#![no_main]

use libfuzzer_sys::fuzz_target;
use tofu_rig::rig::Rig;
use tofu_rig::rig::import::{
    LengthUnit, assemble_rig, camera_from_camera_info_yaml_str, cameras_from_reference_json_str,
};

fuzz_target!(|data: &[u8]| {
    let Some((&kind, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let settings = tofu_rig::rig::import::RigSettings::default();
    match kind % 3 {
        0 => {
            if let Ok(rig) = Rig::from_toml(text, "fuzz.toml") {
                // What was accepted writes back and reads again.
                Rig::from_toml(&rig.to_toml(), "fuzz-again.toml")
                    .expect("a rig this program accepted reads back");
            }
        }
        1 => {
            if let Ok(cameras) = cameras_from_reference_json_str(text, "fuzz.json", LengthUnit::Centimetre)
            {
                let _ = assemble_rig(cameras, &settings, "fuzz.json");
            }
        }
        _ => {
            if let Ok(camera) = camera_from_camera_info_yaml_str(text, "fuzz.yaml", LengthUnit::Metre)
            {
                let _ = assemble_rig(vec![camera], &settings, "fuzz.yaml");
            }
        }
    }
});
