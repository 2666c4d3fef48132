//! The capture rig: calibrated cameras, timing and the capture volume.
//!
//! A rig is read from a TOML description (`rig-config/*.toml`, see [`file`]),
//! validated once at the edge, and from then on is a plain value of typed
//! parts: lengths in metres, poses as `camera_from_world` (OpenCV camera frame:
//! x right, y down, z forward), intrinsics in pixels.

mod camera;
mod distortion;
mod error;
mod file;
pub mod import;
mod report;
mod undistort;
mod volume;

use std::path::Path;

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

pub use camera::{Camera, PinholeIntrinsics, Resolution, UndistortError};
pub use distortion::{Distortion, DistortionError};
pub use error::{Location, Result, RigError};
pub use report::check_report;
pub use undistort::UndistortMap;
pub use volume::CaptureVolume;

/// A validated capture rig.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    /// Rig name (names transport services and recordings).
    pub name: String,
    /// Nominal frame rate of the trigger, frames per second.
    pub fps: f64,
    /// Largest timestamp spread of one frame set, milliseconds.
    pub sync_tolerance_ms: f64,
    /// Fewest views a frame set needs to be reconstructed.
    pub min_views: usize,
    /// Where the head is expected.
    pub capture_volume: CaptureVolume,
    /// Cameras, in file order; their index is the camera index on the wire.
    pub cameras: Vec<Camera>,
}

/// The largest rig or calibration file read, bytes: hundreds of cameras
/// fit in far less; a larger file is refused before it is parsed.
pub const MAX_DESCRIPTION_BYTES: u64 = 4 << 20;

fn check_description_size(bytes: u64, origin: &str) -> Result<()> {
    if bytes > MAX_DESCRIPTION_BYTES {
        return Err(RigError::Syntax {
            origin: origin.to_string(),
            location: error::Location::Rig,
            message: format!(
                "{bytes} bytes; a rig or calibration file is at most {MAX_DESCRIPTION_BYTES}"
            ),
        });
    }
    Ok(())
}

/// A rig or calibration file's text, refused unread when it is too large
/// or not a file.
pub(crate) fn read_description(path: &Path) -> Result<String> {
    let origin = path.display().to_string();
    let read_error = |source| RigError::Read {
        origin: origin.clone(),
        source,
    };
    let metadata = std::fs::metadata(path).map_err(read_error)?;
    if metadata.is_dir() {
        return Err(read_error(std::io::Error::other("is a folder, not a file")));
    }
    check_description_size(metadata.len(), &origin)?;
    std::fs::read_to_string(path).map_err(read_error)
}

impl Rig {
    /// Reads and validates a rig TOML file.
    pub fn load(path: &Path) -> Result<Rig> {
        Rig::from_toml(&read_description(path)?, &path.display().to_string())
    }

    /// Parses and validates a rig TOML text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Rig> {
        check_description_size(text.len() as u64, origin)?;
        file::rig_from_toml(text, origin)
    }

    /// The rig as TOML text (reads back to an equal rig).
    pub fn to_toml(&self) -> String {
        file::rig_to_toml(self)
    }

    /// Writes the rig as a TOML file.
    pub fn save(&self, path: &Path) -> Result<()> {
        std::fs::write(path, self.to_toml()).map_err(|e| RigError::Write {
            origin: path.display().to_string(),
            message: e.to_string(),
        })
    }

    /// Validates a rig built in code, by the same rules as a file.
    pub fn validated(&self, origin: &str) -> Result<Rig> {
        file::validate(self, origin)
    }

    /// The camera of a given name.
    pub fn camera(&self, name: &str) -> Option<&Camera> {
        self.cameras.iter().find(|c| c.name == name)
    }
}

/// How much of the capture volume one camera sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Coverage {
    /// Corners of the box in front of the camera and inside its image (of 8).
    pub corners_visible: usize,
    /// Whether the box centre is in front of the camera and inside its image.
    pub centre_visible: bool,
}

impl Coverage {
    /// All of the box is in view: the image is convex, so with every corner
    /// inside it the whole box projects inside (exact without distortion).
    pub fn sees_fully(&self) -> bool {
        self.corners_visible == 8
    }

    /// Some of the box is in view.
    pub fn sees_any(&self) -> bool {
        self.centre_visible || self.corners_visible > 0
    }
}

/// How much of `volume` `camera` sees.
pub fn coverage(camera: &Camera, volume: &CaptureVolume) -> Coverage {
    let in_view = |point: &Point3<f64>| {
        camera
            .project(point)
            .is_some_and(|pixel| camera.resolution.contains(pixel))
    };
    Coverage {
        corners_visible: volume
            .corners_in_world()
            .iter()
            .filter(|c| in_view(c))
            .count(),
        centre_visible: in_view(&volume.centre_in_world()),
    }
}

/// The pose of a camera at `eye` looking at `target`, with `up` (world) pointing
/// up in its image (OpenCV frame, so camera −y is along `up`).
///
/// Returns `None` when `up` is parallel to the viewing direction.
pub fn camera_from_world_looking_at(
    eye: &Point3<f64>,
    target: &Point3<f64>,
    up: &Vector3<f64>,
) -> Option<Isometry3<f64>> {
    let forward = (target - eye).try_normalize(1e-12)?;
    let right = forward.cross(up).try_normalize(1e-12)?;
    let down = forward.cross(&right);
    // Rows of R are the camera axes expressed in world coordinates.
    let rotation = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_rows(&[
        right.transpose(),
        down.transpose(),
        forward.transpose(),
    ]));
    let translation = -(rotation * eye.coords);
    Some(Isometry3::from_parts(
        Translation3::from(translation),
        UnitQuaternion::from_rotation_matrix(&rotation),
    ))
}

/// The point nearest (least squares) to all cameras' optical axes: where a rig
/// of cameras converges. `None` when the axes are all parallel.
pub fn axes_convergence_point(cameras: &[Camera]) -> Option<Point3<f64>> {
    let mut normal = nalgebra::Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for camera in cameras {
        let direction = camera.optical_axis_in_world();
        let projector = nalgebra::Matrix3::identity() - direction * direction.transpose();
        normal += projector;
        rhs += projector * camera.centre_in_world().coords;
    }
    let point = normal.try_inverse().map(|inverse| inverse * rhs)?;
    // Parallel axes leave the normal matrix (near) singular.
    (normal.determinant().abs() > 1e-9).then_some(Point3::from(point))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_points_the_optical_axis_at_the_target() {
        let eye = Point3::new(1.0, 0.2, 1.0);
        let target = Point3::new(0.0, 0.0, 0.0);
        let pose = camera_from_world_looking_at(&eye, &target, &Vector3::y()).unwrap();
        let target_in_camera = pose * target;
        approx::assert_abs_diff_eq!(target_in_camera.x, 0.0, epsilon = 1e-12);
        approx::assert_abs_diff_eq!(target_in_camera.y, 0.0, epsilon = 1e-12);
        approx::assert_abs_diff_eq!(target_in_camera.z, (eye - target).norm(), epsilon = 1e-12);
        // World up appears as image up (camera −y).
        let above = pose * Point3::new(0.0, 0.1, 0.0);
        assert!(above.y < 0.0);
    }

    #[test]
    fn convergence_point_of_cameras_looking_at_one_point() {
        let target = Point3::new(0.05, -0.02, 0.1);
        let cameras: Vec<Camera> = [(-1.0, 0.1), (0.0, -0.2), (1.0, 0.3)]
            .iter()
            .map(|&(x, y)| Camera {
                name: "c".into(),
                resolution: Resolution {
                    width: 100,
                    height: 100,
                },
                intrinsics: PinholeIntrinsics {
                    fx: 100.0,
                    fy: 100.0,
                    cx: 50.0,
                    cy: 50.0,
                },
                distortion: Distortion::None,
                camera_from_world: camera_from_world_looking_at(
                    &Point3::new(x, y, 1.0),
                    &target,
                    &Vector3::y(),
                )
                .unwrap(),
            })
            .collect();
        let point = axes_convergence_point(&cameras).unwrap();
        approx::assert_abs_diff_eq!(point, target, epsilon = 1e-9);
    }
}
