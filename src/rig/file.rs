//! The rig TOML format (`rig-config/*.toml`): a "low" serde layer that only
//! mirrors the file, and its conversion to and from the validated [`Rig`].
//!
//! ```toml
//! name = "synthetic-8cam"
//! fps = 30.0
//! sync_tolerance_ms = 1.0
//! min_views = 4
//!
//! [capture_volume]           # where the head is expected
//! centre_m = [0.0, 0.0, 0.0]
//! rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]   # world_from_volume
//! size_m = [0.3, 0.3, 0.3]
//!
//! [[camera]]
//! name = "cam00"
//! width = 512
//! height = 376
//! fx = 1060.0
//! fy = 1060.0
//! cx = 255.5
//! cy = 187.5
//! distortion = { model = "plumb_bob", coefficients = [-0.1, 0.02, 0.0, 0.0, 0.0] }
//! [camera.camera_from_world]  # world → camera, OpenCV camera frame
//! rotation = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
//! translation_m = [0.0, 0.0, 1.0]
//! ```

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::Rig;
use super::camera::{Camera, PinholeIntrinsics, Resolution};
use super::distortion::Distortion;
use super::error::{Location, Result, RigError};
use super::volume::CaptureVolume;

/// Largest deviation of RᵀR from I (and of det R from 1) accepted as a rotation;
/// loose enough for calibrations stored in f32.
const ROTATION_TOLERANCE: f64 = 1e-5;

/// The file as written; cameras stay generic tables until each is parsed on its
/// own, so that an error can name the camera it is in.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RigFile<C> {
    name: String,
    fps: f64,
    sync_tolerance_ms: f64,
    min_views: usize,
    capture_volume: VolumeEntry,
    camera: Vec<C>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct VolumeEntry {
    centre_m: [f64; 3],
    rotation: [[f64; 3]; 3],
    size_m: [f64; 3],
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraEntry {
    name: String,
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    #[serde(default)]
    distortion: DistortionEntry,
    camera_from_world: PoseEntry,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct DistortionEntry {
    model: String,
    #[serde(default)]
    coefficients: Vec<f64>,
}

impl Default for DistortionEntry {
    fn default() -> Self {
        DistortionEntry {
            model: "none".into(),
            coefficients: vec![],
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseEntry {
    rotation: [[f64; 3]; 3],
    translation_m: [f64; 3],
}

/// Parses and validates a rig TOML. `origin` names the text in errors (a path).
pub fn rig_from_toml(text: &str, origin: &str) -> Result<Rig> {
    let syntax = |location: Location, message: String| RigError::Syntax {
        origin: origin.to_string(),
        location,
        message,
    };
    let file: RigFile<toml::Table> =
        toml::from_str(text).map_err(|e| syntax(Location::Rig, e.to_string()))?;
    let mut cameras = Vec::with_capacity(file.camera.len());
    for (index, table) in file.camera.into_iter().enumerate() {
        let location = camera_location(&table, index);
        let entry = CameraEntry::deserialize(toml::Value::Table(table))
            .map_err(|e| syntax(location.clone(), e.message().to_string()))?;
        cameras.push(entry);
    }
    let file = RigFile {
        name: file.name,
        fps: file.fps,
        sync_tolerance_ms: file.sync_tolerance_ms,
        min_views: file.min_views,
        capture_volume: file.capture_volume,
        camera: cameras,
    };
    build_rig(file, origin)
}

/// Serialises a rig to the TOML format (it reads back to an equal rig).
pub fn rig_to_toml(rig: &Rig) -> String {
    toml::to_string(&rig_file(rig)).expect("a rig of plain numbers and strings always serialises")
}

/// Checks a rig built in code by the same rules as a file.
pub fn validate(rig: &Rig, origin: &str) -> Result<Rig> {
    build_rig(rig_file(rig), origin)
}

fn rig_file(rig: &Rig) -> RigFile<CameraEntry> {
    RigFile {
        name: rig.name.clone(),
        fps: rig.fps,
        sync_tolerance_ms: rig.sync_tolerance_ms,
        min_views: rig.min_views,
        capture_volume: VolumeEntry {
            centre_m: rig.capture_volume.centre_in_world().coords.into(),
            rotation: rows(
                &rig.capture_volume
                    .world_from_volume
                    .rotation
                    .to_rotation_matrix()
                    .into_inner(),
            ),
            size_m: rig.capture_volume.size_m.into(),
        },
        camera: rig.cameras.iter().map(camera_entry).collect(),
    }
}

fn camera_entry(camera: &Camera) -> CameraEntry {
    let k = camera.intrinsics;
    CameraEntry {
        name: camera.name.clone(),
        width: camera.resolution.width,
        height: camera.resolution.height,
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        distortion: DistortionEntry {
            model: camera.distortion.model_name().into(),
            coefficients: camera.distortion.coefficients(),
        },
        camera_from_world: PoseEntry {
            rotation: rows(
                &camera
                    .camera_from_world
                    .rotation
                    .to_rotation_matrix()
                    .into_inner(),
            ),
            translation_m: camera.camera_from_world.translation.vector.into(),
        },
    }
}

fn camera_location(table: &toml::Table, index: usize) -> Location {
    match table.get("name").and_then(toml::Value::as_str) {
        Some(name) => Location::Camera(name.to_string()),
        None => Location::Camera(format!("#{}", index + 1)),
    }
}

fn rows(matrix: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|r| std::array::from_fn(|c| matrix[(r, c)]))
}

/// The fastest frame rate a rig may declare (high-speed cameras included).
const MAX_FPS: f64 = 10_000.0;
/// The most cameras a rig may have.
pub const MAX_CAMERAS: usize = 512;

fn build_rig(file: RigFile<CameraEntry>, origin: &str) -> Result<Rig> {
    let field = |location: &Location, field: &str, problem: String| RigError::Field {
        origin: origin.to_string(),
        location: location.clone(),
        field: field.to_string(),
        problem,
    };
    let rig_at = Location::Rig;
    if !(file.fps.is_finite() && file.fps > 0.0 && file.fps <= MAX_FPS) {
        return Err(field(
            &rig_at,
            "fps",
            format!(
                "must be a frame rate in (0, {MAX_FPS}] frames per second, got {}",
                file.fps
            ),
        ));
    }
    if file.camera.len() > MAX_CAMERAS {
        return Err(field(
            &rig_at,
            "camera",
            format!(
                "{} cameras; a rig has at most {MAX_CAMERAS}",
                file.camera.len()
            ),
        ));
    }
    let half_period_ms = 500.0 / file.fps;
    if !(file.sync_tolerance_ms.is_finite()
        && file.sync_tolerance_ms >= 0.0
        && file.sync_tolerance_ms < half_period_ms)
    {
        return Err(field(
            &rig_at,
            "sync_tolerance_ms",
            format!(
                "must be in [0, {half_period_ms:.2}) ms (half the frame period, else two triggers merge), got {}",
                file.sync_tolerance_ms
            ),
        ));
    }
    if file.camera.is_empty() {
        return Err(field(&rig_at, "camera", "the rig has no cameras".into()));
    }
    if file.min_views == 0 || file.min_views > file.camera.len() {
        return Err(field(
            &rig_at,
            "min_views",
            format!(
                "must be in [1, {}] (the number of cameras), got {}",
                file.camera.len(),
                file.min_views
            ),
        ));
    }

    let volume_at = Location::CaptureVolume;
    let v = &file.capture_volume;
    let centre = finite_vector(v.centre_m)
        .ok_or_else(|| field(&volume_at, "centre_m", not_finite(&v.centre_m)))?;
    let rotation =
        rotation(&v.rotation).map_err(|problem| field(&volume_at, "rotation", problem))?;
    let size_m = finite_vector(v.size_m)
        .filter(|s| s.iter().all(|&x| x > 0.0))
        .ok_or_else(|| {
            field(
                &volume_at,
                "size_m",
                format!(
                    "must be three positive lengths in metres, got {:?}",
                    v.size_m
                ),
            )
        })?;
    let capture_volume = CaptureVolume {
        world_from_volume: Isometry3::from_parts(Translation3::from(centre), rotation),
        size_m,
    };

    let mut cameras: Vec<Camera> = Vec::with_capacity(file.camera.len());
    for (index, entry) in file.camera.into_iter().enumerate() {
        let at = Location::Camera(entry.name.clone());
        if let Some(first) = cameras.iter().position(|c| c.name == entry.name) {
            return Err(RigError::DuplicateCamera {
                origin: origin.to_string(),
                name: entry.name,
                first: first + 1,
                second: index + 1,
            });
        }
        let camera = build_camera(entry).map_err(|(name, problem)| field(&at, name, problem))?;
        if !super::coverage(&camera, &capture_volume).sees_any() {
            return Err(RigError::VolumeNotVisible {
                origin: origin.to_string(),
                camera: camera.name,
            });
        }
        cameras.push(camera);
    }
    Ok(Rig {
        name: file.name,
        fps: file.fps,
        sync_tolerance_ms: file.sync_tolerance_ms,
        min_views: file.min_views,
        capture_volume,
        cameras,
    })
}

/// Validates one camera entry; on failure returns the field and the problem.
fn build_camera(entry: CameraEntry) -> std::result::Result<Camera, (&'static str, String)> {
    if !is_channel_name(&entry.name) {
        return Err((
            "name",
            format!(
                "`{}` must be non-empty ASCII letters, digits, `_` or `-` (it names transport services and recording topics)",
                entry.name
            ),
        ));
    }
    for (name, value) in [("width", entry.width), ("height", entry.height)] {
        if value == 0 {
            return Err((name, "must be at least 1 pixel".into()));
        }
    }
    for (name, value) in [("fx", entry.fx), ("fy", entry.fy)] {
        if !(value.is_finite() && value > 0.0) {
            return Err((
                name,
                format!("focal length must be positive and finite (pixels), got {value}"),
            ));
        }
    }
    for (name, value) in [("cx", entry.cx), ("cy", entry.cy)] {
        if !value.is_finite() {
            return Err((
                name,
                format!("principal point must be finite (pixels), got {value}"),
            ));
        }
    }
    let coefficients = &entry.distortion.coefficients;
    if coefficients.iter().any(|c| !c.is_finite()) {
        return Err(("distortion.coefficients", not_finite(coefficients)));
    }
    let distortion = Distortion::from_coefficients(&entry.distortion.model, coefficients)
        .map_err(|e| ("distortion", e.to_string()))?;
    let pose = &entry.camera_from_world;
    let rotation =
        rotation(&pose.rotation).map_err(|problem| ("camera_from_world.rotation", problem))?;
    let translation = finite_vector(pose.translation_m).ok_or_else(|| {
        (
            "camera_from_world.translation_m",
            not_finite(&pose.translation_m),
        )
    })?;
    Ok(Camera {
        name: entry.name,
        resolution: Resolution {
            width: entry.width,
            height: entry.height,
        },
        intrinsics: PinholeIntrinsics {
            fx: entry.fx,
            fy: entry.fy,
            cx: entry.cx,
            cy: entry.cy,
        },
        distortion,
        camera_from_world: Isometry3::from_parts(Translation3::from(translation), rotation),
    })
}

/// Names usable as iceoryx2 service and MCAP topic components.
pub(crate) fn is_channel_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

fn finite_vector(values: [f64; 3]) -> Option<Vector3<f64>> {
    values
        .iter()
        .all(|v| v.is_finite())
        .then(|| Vector3::from(values))
}

fn not_finite(values: &[f64]) -> String {
    format!("must be finite numbers, got {values:?}")
}

/// Checks that rows form a proper rotation matrix.
pub(crate) fn rotation(rows: &[[f64; 3]; 3]) -> std::result::Result<UnitQuaternion<f64>, String> {
    if rows.iter().flatten().any(|v| !v.is_finite()) {
        return Err(not_finite(rows.as_flattened()));
    }
    let matrix = Matrix3::from_fn(|r, c| rows[r][c]);
    let orthogonality_error = (matrix.transpose() * matrix - Matrix3::identity())
        .abs()
        .max();
    let determinant = matrix.determinant();
    if orthogonality_error > ROTATION_TOLERANCE || (determinant - 1.0).abs() > ROTATION_TOLERANCE {
        return Err(format!(
            "not a rotation matrix (max |RᵀR − I| = {orthogonality_error:.3e}, det = {determinant:.6}); rows are world→camera (OpenCV), a det of −1 means a mirrored axis"
        ));
    }
    Ok(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(matrix),
    ))
}
