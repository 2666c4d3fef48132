//! Network input of one view, exactly as the reference loader makes it:
//! `x = f32(p) / 255` in f32, then `(f64(x) − mean_c) / std_c` in f64 with the
//! f32 ImageNet constants, rounded to f32; layout (3, H, W).

use candle_core::{Device, Result, Tensor};

use super::config::ModelConfig;
use crate::rig::Camera;

/// ImageNet channel means (R, G, B), as the reference's f32 constants.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (R, G, B).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// (3, H, W) normalised f32 tensor of an RGB image.
pub fn normalized_input(image: &image::RgbImage, device: &Device) -> Result<Tensor> {
    let (width, height) = image.dimensions();
    let plane = (width * height) as usize;
    let mut values = vec![0f32; 3 * plane];
    for (i, pixel) in image.pixels().enumerate() {
        for c in 0..3 {
            let x = pixel.0[c] as f32 / 255f32;
            values[c * plane + i] =
                ((x as f64 - IMAGENET_MEAN[c] as f64) / IMAGENET_STD[c] as f64) as f32;
        }
    }
    Tensor::from_vec(values, (3, height as usize, width as usize), device)
}

/// Network inputs (…, 3, H, W) back to RGB in 0…1 (the ImageNet
/// normalisation undone).
pub fn unnormalized_rgb(inputs: &Tensor) -> Result<Tensor> {
    let per_channel = |values: [f32; 3]| Tensor::new(&values, inputs.device())?.reshape((3, 1, 1));
    inputs
        .broadcast_mul(&per_channel(IMAGENET_STD)?)?
        .broadcast_add(&per_channel(IMAGENET_MEAN)?)
}

/// The network inputs (V, 3, H', W') and projections (V, 3, 4) `K·[R|t]`
/// (model world units) of undistorted views for a model: each image resized
/// by the model's input scale (triangle filter) with its camera.
pub fn network_views(
    images: &[&image::RgbImage],
    cameras: &[&Camera],
    config: &ModelConfig,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let mut inputs = Vec::with_capacity(images.len());
    let mut projections = Vec::with_capacity(images.len());
    for (image, camera) in images.iter().zip(cameras) {
        let width = ((image.width() as f64 * config.input_scale).round() as u32).max(1);
        let height = ((image.height() as f64 * config.input_scale).round() as u32).max(1);
        let camera = camera.resized(width, height);
        if (width, height) == image.dimensions() {
            inputs.push(normalized_input(image, device)?);
        } else {
            let resized = image::imageops::resize(
                *image,
                width,
                height,
                image::imageops::FilterType::Triangle,
            );
            inputs.push(normalized_input(&resized, device)?);
        }
        projections.push(projection(&camera, config.metres_per_unit, device)?);
    }
    Ok((Tensor::stack(&inputs, 0)?, Tensor::stack(&projections, 0)?))
}

/// `K·[R|t]` (3, 4) of a camera, translation in model world units.
pub fn projection(camera: &Camera, metres_per_unit: f64, device: &Device) -> Result<Tensor> {
    let k = camera.intrinsics.matrix();
    let rotation = camera.camera_from_world.rotation.to_rotation_matrix();
    let translation = camera.camera_from_world.translation.vector / metres_per_unit;
    let mut rt = nalgebra::Matrix3x4::<f64>::zeros();
    rt.fixed_view_mut::<3, 3>(0, 0).copy_from(rotation.matrix());
    rt.fixed_view_mut::<3, 1>(0, 3).copy_from(&translation);
    let p = k * rt;
    let values: Vec<f32> = (0..3)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| p[(r, c)] as f32)
        .collect();
    Tensor::from_vec(values, (3, 4), device)
}
