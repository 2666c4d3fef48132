//! Network input of one view, exactly as the reference loader makes it:
//! `x = f32(p) / 255` in f32, then `(f64(x) − mean_c) / std_c` in f64 with the
//! f32 ImageNet constants, rounded to f32; layout (3, H, W).

use candle_core::{Device, Result, Tensor};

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
