//! Undistortion of images: the image an ideal pinhole camera with the same
//! intrinsics and pose would have taken, so that everything downstream (the
//! network's projections, texture baking, rerun's Pinhole) can treat the
//! camera as a pinhole.

use nalgebra::Point2;

use super::{Camera, Distortion, Rig};

/// Per output pixel, where to sample the distorted image; computed once per
/// camera, applied to every frame.
#[derive(Debug, Clone)]
pub struct UndistortMap {
    width: u32,
    height: u32,
    /// Source pixel position (x, y) per output pixel, row-major.
    source: Vec<[f32; 2]>,
}

impl UndistortMap {
    /// The map of a camera; `None` for a camera without distortion.
    pub fn for_camera(camera: &Camera) -> Option<UndistortMap> {
        if matches!(camera.distortion, Distortion::None) {
            return None;
        }
        let (width, height) = (camera.resolution.width, camera.resolution.height);
        let k = &camera.intrinsics;
        let source = (0..height)
            .flat_map(|v| (0..width).map(move |u| (u, v)))
            .map(|(u, v)| {
                let ideal = k.normalized_from_pixel(Point2::new(u as f64, v as f64));
                let seen = k.pixel_from_normalized(camera.distortion.distort(ideal));
                [seen.x as f32, seen.y as f32]
            })
            .collect();
        Some(UndistortMap {
            width,
            height,
            source,
        })
    }

    /// The undistorted image (bilinear; black where the lens saw nothing).
    /// `image` must be the camera's size.
    pub fn apply(&self, image: &image::RgbImage) -> image::RgbImage {
        let mut out = image::RgbImage::new(self.width, self.height);
        for (pixel, &[x, y]) in out.pixels_mut().zip(&self.source) {
            *pixel = bilinear(image, x, y);
        }
        out
    }
}

fn bilinear(image: &image::RgbImage, x: f32, y: f32) -> image::Rgb<u8> {
    let (w, h) = (image.width() as i64, image.height() as i64);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (x0, y0) = (x0 as i64, y0 as i64);
    if x0 < -1 || y0 < -1 || x0 >= w || y0 >= h {
        return image::Rgb([0, 0, 0]);
    }
    // Neighbours off the image count as black, fading the border.
    let at = |xi: i64, yi: i64| -> [f32; 3] {
        if (0..w).contains(&xi) && (0..h).contains(&yi) {
            image.get_pixel(xi as u32, yi as u32).0.map(f32::from)
        } else {
            [0.0; 3]
        }
    };
    let (a, b, c, d) = (
        at(x0, y0),
        at(x0 + 1, y0),
        at(x0, y0 + 1),
        at(x0 + 1, y0 + 1),
    );
    let mut rgb = [0u8; 3];
    for (i, value) in rgb.iter_mut().enumerate() {
        let top = a[i] + (b[i] - a[i]) * fx;
        let bottom = c[i] + (d[i] - c[i]) * fx;
        *value = (top + (bottom - top) * fy).round().clamp(0.0, 255.0) as u8;
    }
    image::Rgb(rgb)
}

impl Rig {
    /// The rig as ideal pinhole cameras (same intrinsics and poses): what its
    /// images are after [`UndistortMap::apply`].
    pub fn undistorted(&self) -> Rig {
        let mut rig = self.clone();
        for camera in &mut rig.cameras {
            camera.distortion = Distortion::None;
        }
        rig
    }

    /// Per camera, its undistortion map (`None` where there is no distortion).
    pub fn undistort_maps(&self) -> Vec<Option<UndistortMap>> {
        self.cameras.iter().map(UndistortMap::for_camera).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A point seen through the lens lands, after undistortion, where the
    /// ideal pinhole projects it.
    #[test]
    fn undistorted_image_puts_points_where_the_pinhole_projects_them() {
        let rig = Rig::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/sparse-4cam.toml"
        )))
        .expect("sample rig");
        let camera = &rig.cameras[0];
        let map = UndistortMap::for_camera(camera).expect("the sample rig has distortion");
        let (w, h) = (camera.resolution.width, camera.resolution.height);
        // Near a corner, where the lens moves points most.
        let ideal = Point2::new(0.1 * w as f64, 0.12 * h as f64);
        let k = &camera.intrinsics;
        let seen =
            k.pixel_from_normalized(camera.distortion.distort(k.normalized_from_pixel(ideal)));
        // A bright 5×5 spot where the real lens images it.
        let mut image = image::RgbImage::new(w, h);
        for dy in -2..=2 {
            for dx in -2..=2 {
                let (x, y) = (seen.x.round() as i64 + dx, seen.y.round() as i64 + dy);
                image.put_pixel(x as u32, y as u32, image::Rgb([255, 255, 255]));
            }
        }
        let undistorted = map.apply(&image);
        // Brightness-weighted centre of the spot in the undistorted image.
        let (mut sx, mut sy, mut s) = (0.0, 0.0, 0.0);
        for (x, y, p) in undistorted.enumerate_pixels() {
            let weight = p.0[0] as f64;
            sx += weight * x as f64;
            sy += weight * y as f64;
            s += weight;
        }
        let rounding = Point2::new(seen.x.round() - seen.x, seen.y.round() - seen.y);
        assert!(
            (seen - ideal).norm() > 3.0,
            "the test point moves under the lens"
        );
        let centre = Point2::new(sx / s, sy / s);
        let expected = camera
            .undistort_pixel(Point2::new(seen.x + rounding.x, seen.y + rounding.y))
            .expect("undistortable");
        assert!(
            (centre - expected).norm() < 0.3,
            "spot at {centre}, pinhole at {expected}"
        );
    }
}
