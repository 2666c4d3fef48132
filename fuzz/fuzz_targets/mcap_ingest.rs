//! The recording ingest path: open (summary or rebuilt index, rig from the
//! attachment or the calibration), every message, each frame's image header
//! checked and small images decoded, and the synchronizer.
#![no_main]

use libfuzzer_sys::fuzz_target;
use tofu_rig::recording::{RecordedMessage, Recording, TimeRange};
use tofu_rig::sync::{SyncConfig, Synchronizer};

/// Images larger than this are not decoded (the pipeline refuses any image
/// whose header disagrees with its calibration before decoding).
const MAX_DECODED_PIXELS: u64 = 1 << 22;

fuzz_target!(|data: &[u8]| {
    // The reader works on files; tmpfs keeps this fast.
    let path = std::env::temp_dir().join(format!("tofu-fuzz-{}.mcap", std::process::id()));
    if std::fs::write(&path, data).is_err() {
        return;
    }
    let Ok(recording) = Recording::open(&path, None) else {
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
        if let Ok((w, h)) = frame.image.dimensions() {
            if (w as u64) * (h as u64) <= MAX_DECODED_PIXELS {
                let _ = frame.image.to_rgb();
            }
        }
        let _ = sync.push(frame.stamp, ());
    }
    let _ = sync.finish();
});
