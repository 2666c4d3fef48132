//! The ToFu network in candle: per-view 2-D features, volumetric sampling,
//! the global V2V stage and the local refinement stages. One code path serves
//! inference and training; nothing here assumes the CPU device.

pub mod bundle;
pub mod feature_net;
pub mod fixture;
pub mod global;
pub mod layers;
pub mod local;
pub mod parity;
pub mod pickle;
pub mod preprocess;
pub mod reference;
pub mod sampler;
pub mod tofu;
pub mod upsample;
pub mod v2v;
pub mod volume;

/// Serde default `true` (fields added after the first bundles).
fn yes() -> bool {
    true
}
pub mod shape_prior;
