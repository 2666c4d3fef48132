//! tofu-rig: a capture-rig streaming processor that turns synchronized
//! multi-camera video of a face into a mesh in one fixed artist topology
//! (ToFu, Li et al., ICCV 2021).
//!
//! Modules, each depending only on those above it:
//! - [`rig`]: cameras, intrinsics, distortion, poses, capture volume; rig TOML
//!   and calibration import.
//! - [`frame`]: frames (camera, trigger, exposure time, pixels).
//! - [`sync`]: the sans-io frame-set synchronizer.
//! - [`transport`]: live frames over iceoryx2 shared memory.
//! - [`pipeline`]: the programs: live recording, replay, live reconstruction.
//! - [`mesh`]: topology, normals, OBJ reading.
//! - [`model`]: the ToFu network in candle.
//! - [`recording`]: MCAP recordings with Foxglove protobuf schemas.
//! - [`synth`]: the synthetic capture rig (face model, rendering, sequences,
//!   recordings with ground truth).
//! - [`temporal`], [`tracking`]: temporal filters of mesh sequences and the
//!   tracking mode (local stages only, from the previous frame).
#![deny(missing_docs)]

pub mod colour;
pub mod eval;
pub mod export;
pub mod frame;
pub mod mesh;
pub mod model;
pub mod pipeline;
pub mod recording;
pub mod rig;
pub mod sync;
pub mod synth;
pub mod temporal;
pub mod texture;
pub mod tracking;
pub mod train;
pub mod transport;
pub mod viz;

/// An error and its causes on one line, each cause once: a message that
/// already quotes its cause (`{path}: cannot read: {source}`) is not
/// followed by it again.
pub fn error_report(error: &anyhow::Error) -> String {
    let mut report = error.to_string();
    for cause in error.chain().skip(1) {
        let cause = cause.to_string();
        if !report.contains(&cause) {
            report.push_str(": ");
            report.push_str(&cause);
        }
    }
    report
}
