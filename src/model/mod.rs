//! The ToFu network in candle: per-view 2-D features, volumetric sampling,
//! the global V2V stage and the local refinement stages, and the whole
//! reconstruction of a frame set (`tofu`); the classical refinement around
//! the networks (`refine`); every part's settings in `config`, stored in
//! the bundle. One code path serves inference and training on any device
//! (`device`: the CPU or candle's CUDA backend); on the CPU, inference runs
//! the V2V networks on packed weights with kernels of their own
//! (`kernels`), held to that path by tests.

pub mod bundle;
pub mod config;
pub mod device;
pub mod feature_net;
pub mod global;
pub mod kernels;
pub mod layers;
pub mod local;
pub mod preprocess;
pub mod refine;
pub mod sampler;
pub mod tofu;
pub mod upsample;
pub mod v2v;
pub mod view_image;
pub mod volume;

/// Serde default `true` (fields added after the first bundles).
fn yes() -> bool {
    true
}

/// Points as the rows of an (N, 3) tensor on `device`.
pub fn points_tensor(
    points: &[nalgebra::Point3<f32>],
    device: &candle_core::Device,
) -> candle_core::Result<candle_core::Tensor> {
    let flat: Vec<f32> = points.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
    candle_core::Tensor::from_vec(flat, (points.len(), 3), device)
}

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

/// The upper median of `values` (reordered), `None` when there are none.
pub fn median(values: &mut [f32]) -> Option<f32> {
    let middle = values.len() / 2;
    (!values.is_empty()).then(|| *values.select_nth_unstable_by(middle, f32::total_cmp).1)
}
