//! One calibrated camera: pinhole intrinsics, lens distortion and its pose.
//!
//! Conventions (written down once, used everywhere):
//! - camera frame is OpenCV's: x right, y down, z forward (rerun calls it RDF);
//! - `camera_from_world` maps a point in world coordinates (metres) to camera
//!   coordinates (metres): `p_cam = R · p_world + t`;
//! - pixel coordinates have the centre of the top-left pixel at (0, 0), u along
//!   columns, v along rows (OpenCV).

use nalgebra::{Isometry3, Matrix2, Matrix3, Point2, Point3, Vector2};

use super::distortion::Distortion;

/// Pinhole intrinsics in pixels of an image of a given resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeIntrinsics {
    /// Focal length along u, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point column, pixels.
    pub cx: f64,
    /// Principal point row, pixels.
    pub cy: f64,
}

impl PinholeIntrinsics {
    /// The 3×3 matrix K (`image_from_camera` for normalised coordinates).
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Pixel of a point on the normalised image plane (z = 1).
    pub fn pixel_from_normalized(&self, normalized: Vector2<f64>) -> Point2<f64> {
        Point2::new(
            self.fx * normalized.x + self.cx,
            self.fy * normalized.y + self.cy,
        )
    }

    /// Normalised image-plane point (z = 1) of a pixel.
    pub fn normalized_from_pixel(&self, pixel: Point2<f64>) -> Vector2<f64> {
        Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy)
    }
}

/// Image size in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resolution {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

impl Resolution {
    /// Whether a pixel position lies on the image (pixel centres span
    /// [0, width−1]; the image area spans [−0.5, width−0.5]).
    pub fn contains(&self, pixel: Point2<f64>) -> bool {
        pixel.x >= -0.5
            && pixel.y >= -0.5
            && pixel.x <= self.width as f64 - 0.5
            && pixel.y <= self.height as f64 - 0.5
    }
}

/// Reasons a pixel cannot be undistorted.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum UndistortError {
    /// The iterative inversion did not converge (the pixel lies outside the
    /// region where the distortion model is invertible).
    #[error("undistortion did not converge (residual {residual_px:.3e} px)")]
    NotConverged {
        /// Remaining reprojection residual, pixels.
        residual_px: f64,
    },
}

/// A calibrated camera of the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Unique name within the rig (also the transport and recording channel name).
    pub name: String,
    /// Size of the images the intrinsics refer to.
    pub resolution: Resolution,
    /// Pinhole intrinsics, pixels.
    pub intrinsics: PinholeIntrinsics,
    /// Lens distortion (OpenCV models).
    pub distortion: Distortion,
    /// World → camera rigid transform, metres.
    pub camera_from_world: Isometry3<f64>,
}

impl Camera {
    /// The optical centre in world coordinates, metres.
    pub fn centre_in_world(&self) -> Point3<f64> {
        self.camera_from_world
            .inverse_transform_point(&Point3::origin())
    }

    /// Unit viewing direction (camera +z) in world coordinates.
    pub fn optical_axis_in_world(&self) -> nalgebra::Vector3<f64> {
        self.camera_from_world
            .rotation
            .inverse_transform_vector(&nalgebra::Vector3::z())
    }

    /// Pixel of a world point through the lens (distortion applied), or `None`
    /// when the point is not in front of the camera.
    pub fn project(&self, point_in_world: &Point3<f64>) -> Option<Point2<f64>> {
        let normalized = self.normalized_from_world(point_in_world)?;
        Some(
            self.intrinsics
                .pixel_from_normalized(self.distortion.distort(normalized)),
        )
    }

    /// Pixel of a world point for an ideal pinhole (distortion ignored), or
    /// `None` when the point is not in front of the camera.
    pub fn project_undistorted(&self, point_in_world: &Point3<f64>) -> Option<Point2<f64>> {
        let normalized = self.normalized_from_world(point_in_world)?;
        Some(self.intrinsics.pixel_from_normalized(normalized))
    }

    fn normalized_from_world(&self, point_in_world: &Point3<f64>) -> Option<Vector2<f64>> {
        let point_in_camera = self.camera_from_world * point_in_world;
        (point_in_camera.z > 0.0)
            .then(|| Vector2::new(point_in_camera.x, point_in_camera.y) / point_in_camera.z)
    }

    /// Maps a distorted (observed) pixel to the pixel an ideal pinhole camera
    /// with the same intrinsics would have seen.
    pub fn undistort_pixel(&self, pixel: Point2<f64>) -> Result<Point2<f64>, UndistortError> {
        let distorted = self.intrinsics.normalized_from_pixel(pixel);
        let normalized = undistort_normalized(&self.distortion, distorted, &self.intrinsics)?;
        Ok(self.intrinsics.pixel_from_normalized(normalized))
    }

    /// The same camera for the image resized to `width × height` (e.g. by
    /// `cv::resize`): pixel centres map as `u' = (u + 0.5)·s − 0.5`.
    pub fn resized(&self, width: u32, height: u32) -> Camera {
        let sx = width as f64 / self.resolution.width as f64;
        let sy = height as f64 / self.resolution.height as f64;
        let k = &self.intrinsics;
        Camera {
            resolution: Resolution { width, height },
            intrinsics: PinholeIntrinsics {
                fx: k.fx * sx,
                fy: k.fy * sy,
                cx: (k.cx + 0.5) * sx - 0.5,
                cy: (k.cy + 0.5) * sy - 0.5,
            },
            ..self.clone()
        }
    }

    /// The same camera for the crop whose top-left pixel is `(left, top)` of
    /// this image and whose size is `width × height`. A crop reaching past the
    /// image is a pad: the principal point simply shifts.
    pub fn cropped(&self, left: i64, top: i64, width: u32, height: u32) -> Camera {
        let k = &self.intrinsics;
        Camera {
            resolution: Resolution { width, height },
            intrinsics: PinholeIntrinsics {
                cx: k.cx - left as f64,
                cy: k.cy - top as f64,
                ..*k
            },
            ..self.clone()
        }
    }
}

/// Inverts the distortion on the normalised image plane by Newton's method.
///
/// Newton (rather than OpenCV's fixed-point iteration) converges for strong
/// barrel distortion near the image corners too. The residual is checked in
/// pixels so the tolerance means the same for every camera.
fn undistort_normalized(
    distortion: &Distortion,
    distorted: Vector2<f64>,
    intrinsics: &PinholeIntrinsics,
) -> Result<Vector2<f64>, UndistortError> {
    const MAX_ITERATIONS: usize = 50;
    const TOLERANCE_PX: f64 = 1e-9;
    let pixel_scale = intrinsics.fx.abs().max(intrinsics.fy.abs());
    let mut point = distorted;
    let mut residual_px = f64::INFINITY;
    for _ in 0..MAX_ITERATIONS {
        let (value, jacobian) = distortion.distort_with_jacobian(point);
        let error = value - distorted;
        residual_px = error.norm() * pixel_scale;
        if residual_px < TOLERANCE_PX {
            return Ok(point);
        }
        let Some(step) = solve2(&jacobian, &error) else {
            break;
        };
        point -= step;
    }
    if residual_px < 1e-6 {
        Ok(point)
    } else {
        Err(UndistortError::NotConverged { residual_px })
    }
}

fn solve2(matrix: &Matrix2<f64>, rhs: &Vector2<f64>) -> Option<Vector2<f64>> {
    matrix.try_inverse().map(|inverse| inverse * rhs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn camera(distortion: Distortion) -> Camera {
        Camera {
            name: "cam".into(),
            resolution: Resolution {
                width: 640,
                height: 480,
            },
            intrinsics: PinholeIntrinsics {
                fx: 500.0,
                fy: 400.0,
                cx: 320.0,
                cy: 240.0,
            },
            distortion,
            camera_from_world: Isometry3::from_parts(
                Translation3::new(0.0, 0.0, 2.0),
                UnitQuaternion::identity(),
            ),
        }
    }

    #[test]
    fn projects_hand_computed_pixel() {
        let cam = camera(Distortion::None);
        // p_cam = (0.2, -0.1, 2.0) → normalised (0.1, -0.05) → (370, 220).
        let pixel = cam.project(&Point3::new(0.2, -0.1, 0.0)).unwrap();
        approx::assert_abs_diff_eq!(pixel.x, 370.0, epsilon = 1e-12);
        approx::assert_abs_diff_eq!(pixel.y, 220.0, epsilon = 1e-12);
    }

    #[test]
    fn projects_with_plumb_bob_hand_computed() {
        let cam = camera(Distortion::PlumbBob {
            k1: 0.1,
            k2: 0.01,
            p1: 0.001,
            p2: 0.002,
            k3: 0.0,
        });
        // normalised (0.1, -0.05): r² = 0.0125, radial = 1 + 0.1·0.0125 + 0.01·0.0125²
        // = 1.0012515625; x·radial = 0.10012515625, y·radial = −0.050062578125;
        // tangential x: 2·p1·x·y + p2·(r² + 2x²) = −0.00001 + 0.002·0.0325 = 0.000055
        // tangential y: p1·(r² + 2y²) + 2·p2·x·y = 0.001·0.0175 − 0.00002 = −0.0000025
        let pixel = cam.project(&Point3::new(0.2, -0.1, 0.0)).unwrap();
        approx::assert_abs_diff_eq!(pixel.x, 320.0 + 500.0 * 0.10018015625, epsilon = 1e-9);
        approx::assert_abs_diff_eq!(pixel.y, 240.0 + 400.0 * -0.050065078125, epsilon = 1e-9);
    }

    #[test]
    fn point_behind_camera_does_not_project() {
        let cam = camera(Distortion::None);
        assert!(cam.project(&Point3::new(0.0, 0.0, -3.0)).is_none());
    }

    #[test]
    fn undistortion_inverts_distortion() {
        let models = [
            Distortion::PlumbBob {
                k1: -0.3,
                k2: 0.1,
                p1: 0.001,
                p2: -0.0015,
                k3: -0.02,
            },
            Distortion::RationalPolynomial {
                k1: 0.8,
                k2: -0.2,
                p1: 0.0005,
                p2: 0.001,
                k3: 0.01,
                k4: 1.1,
                k5: -0.1,
                k6: 0.02,
            },
        ];
        for distortion in models {
            let cam = camera(distortion);
            for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4), (0.6, 0.45)] {
                let point = Point3::new(x * 2.0, y * 2.0, 0.0);
                let observed = cam.project(&point).unwrap();
                let ideal = cam.project_undistorted(&point).unwrap();
                let undistorted = cam.undistort_pixel(observed).unwrap();
                approx::assert_abs_diff_eq!(undistorted, ideal, epsilon = 1e-6);
            }
        }
    }

    #[test]
    fn resize_keeps_projection_consistent() {
        let cam = camera(Distortion::None);
        let half = cam.resized(320, 240);
        let point = Point3::new(0.3, 0.2, 0.5);
        let full = cam.project(&point).unwrap();
        let small = half.project(&point).unwrap();
        // Pixel centre mapping of cv::resize: u' = (u + 0.5)/2 − 0.5.
        approx::assert_abs_diff_eq!(small.x, (full.x + 0.5) / 2.0 - 0.5, epsilon = 1e-9);
        approx::assert_abs_diff_eq!(small.y, (full.y + 0.5) / 2.0 - 0.5, epsilon = 1e-9);
        assert_eq!(half.intrinsics.fx, 250.0);
        assert_eq!(half.intrinsics.cx, 159.75);
    }

    #[test]
    fn crop_shifts_principal_point() {
        let cam = camera(Distortion::None);
        let crop = cam.cropped(64, -4, 512, 376);
        let point = Point3::new(0.1, 0.1, 0.0);
        let full = cam.project(&point).unwrap();
        let cropped = crop.project(&point).unwrap();
        approx::assert_abs_diff_eq!(cropped.x, full.x - 64.0, epsilon = 1e-12);
        approx::assert_abs_diff_eq!(cropped.y, full.y + 4.0, epsilon = 1e-12);
        assert_eq!(crop.resolution.width, 512);
    }

    #[test]
    fn centre_in_world_inverts_pose() {
        let mut cam = camera(Distortion::None);
        cam.camera_from_world = Isometry3::from_parts(
            Translation3::new(0.1, -0.2, 1.0),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.5),
        );
        let centre = cam.centre_in_world();
        let back = cam.camera_from_world * centre;
        approx::assert_abs_diff_eq!(back.coords.norm(), 0.0, epsilon = 1e-12);
    }
}
