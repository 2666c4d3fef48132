//! The model bundle loader and the network's check of it.
#![no_main]

use candle_core::Device;
use libfuzzer_sys::fuzz_target;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::tofu::Tofu;

fuzz_target!(|data: &[u8]| {
    if let Ok(bundle) = ModelBundle::from_bytes(data, "fuzz.safetensors", &Device::Cpu) {
        let _ = Tofu::new(&bundle, &Device::Cpu);
    }
});
