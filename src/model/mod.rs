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
pub mod surface_fit;
pub mod surface_sweep;

/// The rows of an (N, 3) tensor as points.
pub fn tensor_points(
    points: &candle_core::Tensor,
) -> candle_core::Result<Vec<nalgebra::Point3<f32>>> {
    Ok(points
        .to_vec2::<f32>()?
        .into_iter()
        .map(|p| nalgebra::Point3::new(p[0], p[1], p[2]))
        .collect())
}
