//! tofu-rig: a capture-rig streaming processor that turns synchronized
//! multi-camera video of a face into a mesh in one fixed artist topology
//! (ToFu, Li et al., ICCV 2021).
//!
//! Modules, each importing only those above it (the table in
//! ARCHITECTURE.md, checked by `tests/architecture.rs`):
//! - [`colour`], [`frame`], [`rig`], [`mesh`], [`report`]: colour
//!   conversion, frames, cameras and rigs, meshes and rigid poses, the
//!   provenance of a report.
//! - [`sync`]: the sans-io frame-set synchronizer.
//! - [`recording`]: MCAP recordings with Foxglove protobuf schemas.
//! - [`transport`]: live frames over iceoryx2 shared memory.
//! - [`synth`]: the synthetic capture rig (face model, rendering, sequences,
//!   recordings with ground truth).
//! - [`model`]: the ToFu network in candle and the refinement around it.
//! - [`reference`]: the reference implementation's files and parity.
//! - [`temporal`], [`tracking`]: temporal filters of mesh sequences and the
//!   tracking mode (local stages only, from the previous frame).
//! - [`texture`], [`export`], [`viz`]: textures, OBJ/USD exports, rerun.
//! - [`train`], [`eval`]: training and searches, evaluation.
//! - [`pipeline`]: the programs: one stage graph fed by a recording or a
//!   live rig; live recording.
#![deny(missing_docs)]

pub mod colour;
pub mod eval;
pub mod export;
pub mod files;
pub mod frame;
pub mod mesh;
pub mod model;
pub mod pipeline;
pub mod recording;
pub mod reference;
pub mod report;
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
