//! Network input of one view, exactly as the reference loader makes it:
//! `x = f32(p) / 255` in f32, then `(f64(x) − mean_c) / std_c` in f64 with the
//! f32 ImageNet constants, rounded to f32; layout (3, H, W).

use candle_core::{Device, Result, Tensor};

use nalgebra::Point3;

use super::config::{ModelConfig, ViewScale};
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
/// (model world units) of undistorted views for a model: each image
/// resampled to the model's view scale around `focus_m` (the capture
/// volume's centre, world metres) when it has one
/// ([`ModelConfig::view_scale`]), else resized by its input scale
/// (triangle filter), with its camera.
pub fn network_views(
    images: &[&image::RgbImage],
    cameras: &[&Camera],
    config: &ModelConfig,
    focus_m: &Point3<f64>,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let mut inputs = Vec::with_capacity(images.len());
    let mut projections = Vec::with_capacity(images.len());
    for (image, camera) in images.iter().zip(cameras) {
        let (view, camera) = match &config.view_scale {
            Some(scale) => scaled_at_focus(image, camera, scale, focus_m)?,
            None => {
                let width = ((image.width() as f64 * config.input_scale).round() as u32).max(1);
                let height = ((image.height() as f64 * config.input_scale).round() as u32).max(1);
                (resized(image, width, height), camera.resized(width, height))
            }
        };
        inputs.push(normalized_input(&view, device)?);
        projections.push(projection(&camera, config.metres_per_unit, device)?);
    }
    Ok((Tensor::stack(&inputs, 0)?, Tensor::stack(&projections, 0)?))
}

/// `image` resized to `width × height` (triangle filter; itself when the
/// size is already right).
fn resized(
    image: &image::RgbImage,
    width: u32,
    height: u32,
) -> std::borrow::Cow<'_, image::RgbImage> {
    if (width, height) == image.dimensions() {
        std::borrow::Cow::Borrowed(image)
    } else {
        std::borrow::Cow::Owned(image::imageops::resize(
            image,
            width,
            height,
            image::imageops::FilterType::Triangle,
        ))
    }
}

/// The view of `camera` zoomed so that a metre at `focus_m` spans `scale`'s
/// pixels, then cropped or edge-padded to its size with `focus_m`'s image
/// at the centre (to the nearest pixel, so no second resampling), and the
/// camera of that view.
fn scaled_at_focus<'a>(
    image: &'a image::RgbImage,
    camera: &Camera,
    scale: &ViewScale,
    focus_m: &Point3<f64>,
) -> Result<(std::borrow::Cow<'a, image::RgbImage>, Camera)> {
    let depth_m = (camera.camera_from_world * focus_m).z;
    if !(depth_m > 0.0) {
        candle_core::bail!(
            "camera `{}`: the capture volume's centre is not in front of it",
            camera.name
        );
    }
    let zoom = (scale.pixels_per_metre * depth_m / camera.intrinsics.fx).clamp(1.0 / 64.0, 8.0);
    let width = ((image.width() as f64 * zoom).round() as u32).max(1);
    let height = ((image.height() as f64 * zoom).round() as u32).max(1);
    let zoomed = resized(image, width, height);
    let zoomed_camera = camera.resized(width, height);
    let centre = zoomed_camera
        .intrinsics
        .pixel_from_normalized((camera.camera_from_world * focus_m).coords.xy() / depth_m);
    let left = (centre.x - (scale.width as f64 - 1.0) / 2.0).round() as i64;
    let top = (centre.y - (scale.height as f64 - 1.0) / 2.0).round() as i64;
    let (max_x, max_y) = (width as i64 - 1, height as i64 - 1);
    let view = image::RgbImage::from_fn(scale.width, scale.height, |x, y| {
        let sx = (x as i64 + left).clamp(0, max_x) as u32;
        let sy = (y as i64 + top).clamp(0, max_y) as u32;
        *zoomed.get_pixel(sx, sy)
    });
    Ok((
        std::borrow::Cow::Owned(view),
        zoomed_camera.cropped(left, top, scale.width, scale.height),
    ))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::{Distortion, PinholeIntrinsics, Resolution};
    use nalgebra::{Isometry3, Vector3};

    /// A camera on the z axis at `distance_m`, looking at the origin.
    fn camera(distance_m: f64, focal_px: f64) -> Camera {
        Camera {
            name: "cam".into(),
            resolution: Resolution {
                width: 640,
                height: 480,
            },
            intrinsics: PinholeIntrinsics {
                fx: focal_px,
                fy: focal_px,
                cx: 300.0,
                cy: 250.0,
            },
            distortion: Distortion::None,
            camera_from_world: Isometry3::translation(0.0, 0.0, distance_m),
        }
    }

    /// A black image with white dots where `camera` sees `points`.
    fn dots(camera: &Camera, points: &[Point3<f64>]) -> image::RgbImage {
        let mut image = image::RgbImage::new(camera.resolution.width, camera.resolution.height);
        for p in points {
            let px = camera.project(p).unwrap();
            for dy in -3..=3 {
                for dx in -3..=3 {
                    let (x, y) = (
                        (px.x.round() as i64 + dx) as u32,
                        (px.y.round() as i64 + dy) as u32,
                    );
                    image.put_pixel(x, y, image::Rgb([255; 3]));
                }
            }
        }
        image
    }

    /// Column and row of the brightest pixel of `input` (3, H, W).
    fn brightest(input: &Tensor) -> (f64, f64) {
        let (_, _, width) = input.dims3().unwrap();
        let red: Vec<f32> = input
            .get(0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let (i, _) = red
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        ((i % width) as f64, (i / width) as f64)
    }

    #[test]
    fn views_at_a_fixed_scale_see_the_volume_alike_whatever_the_camera() {
        let mut config = ModelConfig::lite(341);
        config.view_scale = Some(ViewScale {
            pixels_per_metre: 400.0,
            width: 256,
            height: 188,
        });
        let focus = Point3::new(0.0, 0.0, 0.0);
        let point = Point3::new(0.05, -0.03, 0.0);
        let device = Device::Cpu;
        // 800 px at 1 m, 1600 px at 2 m and 1200 px at 0.75 m (a face twice
        // and 1.6 times as large): the same image scale at the volume.
        for (distance, focal) in [(1.0, 800.0), (2.0, 1600.0), (0.75, 1200.0)] {
            let camera = camera(distance, focal);
            let image = dots(&camera, &[point]);
            let (inputs, projections) =
                network_views(&[&image], &[&camera], &config, &focus, &device).unwrap();
            assert_eq!(inputs.dims(), &[1, 3, 188, 256]);
            let p: Vec<Vec<f32>> = projections.get(0).unwrap().to_vec2().unwrap();
            let project = |w: &Point3<f64>| {
                let u = Vector3::new(w.x, w.y, w.z) / config.metres_per_unit;
                let row =
                    |r: usize| (0..3).map(|c| p[r][c] as f64 * u[c]).sum::<f64>() + p[r][3] as f64;
                (row(0) / row(2), row(1) / row(2))
            };
            let centre = project(&focus);
            assert!(
                (centre.0 - 127.5).abs() <= 0.5 && (centre.1 - 93.5).abs() <= 0.5,
                "{centre:?}"
            );
            let seen = project(&point);
            // 5 cm right and 3 cm up at 400 px per metre.
            assert!((seen.0 - centre.0 - 20.0).abs() < 0.5, "{seen:?}");
            assert!((seen.1 - centre.1 + 12.0).abs() < 0.5, "{seen:?}");
            // The image moved with its camera: the dot is where it projects.
            let dot = brightest(&inputs.get(0).unwrap());
            assert!(
                (dot.0 - seen.0).abs() <= 1.5 && (dot.1 - seen.1).abs() <= 1.5,
                "{dot:?} vs {seen:?}"
            );
        }
    }
}
