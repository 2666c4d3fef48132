//! Calibration import: the reference implementation's per-subject calibration
//! JSON and OpenCV / ROS CameraInfo YAML, turned into a validated [`Rig`].
//!
//! - Reference JSON: `{camera_name: {K, resolution, rigid_mat, ...}}` with `K`
//!   3×3 in pixels of an image of `resolution` = [width, height] and
//!   `rigid_mat` = [R | t] world→camera, t in centimetres (the reference's unit).
//!   Other keys (R, T, KRT, width, height) are ignored, as the reference does.
//! - CameraInfo YAML, one camera per file: ROS `camera_calibration_parsers`
//!   layout (`image_width`, `image_height`, `camera_name`, `camera_matrix`,
//!   `distortion_model`, `distortion_coefficients`) or OpenCV FileStorage
//!   (`%YAML:1.0`, `!!opencv-matrix`). CameraInfo carries no pose, so the
//!   world→camera pose is read from the same file: `R` (3×3) or `rvec`
//!   (Rodrigues), and `T` or `tvec`, as OpenCV's calibration tools write them.

use std::path::Path;
use std::str::FromStr;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde_json::Value;

use super::camera::{Camera, PinholeIntrinsics, Resolution};
use super::distortion::Distortion;
use super::error::{Location, Result, RigError};
use super::file::rotation;
use super::volume::CaptureVolume;
use super::{Rig, axes_convergence_point};

/// Length unit of translations in an imported calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LengthUnit {
    /// Metres.
    Metre,
    /// Centimetres (the reference implementation's world unit).
    Centimetre,
    /// Millimetres.
    Millimetre,
}

impl LengthUnit {
    /// Metres in one unit.
    pub fn metres(self) -> f64 {
        match self {
            LengthUnit::Metre => 1.0,
            LengthUnit::Centimetre => 0.01,
            LengthUnit::Millimetre => 0.001,
        }
    }
}

impl FromStr for LengthUnit {
    type Err = String;

    fn from_str(text: &str) -> std::result::Result<Self, Self::Err> {
        match text {
            "m" => Ok(LengthUnit::Metre),
            "cm" => Ok(LengthUnit::Centimetre),
            "mm" => Ok(LengthUnit::Millimetre),
            other => Err(format!(
                "unknown length unit `{other}` (expected m, cm or mm)"
            )),
        }
    }
}

/// Rig-level settings that calibration files do not carry.
#[derive(Debug, Clone, PartialEq)]
pub struct RigSettings {
    /// Rig name.
    pub name: String,
    /// Nominal frame rate, frames per second.
    pub fps: f64,
    /// Largest timestamp spread of one frame set, milliseconds.
    pub sync_tolerance_ms: f64,
    /// Fewest views for a reconstruction; `None`: half the cameras, at least 2.
    pub min_views: Option<usize>,
    /// Capture volume centre in the world, metres; `None`: the point the
    /// cameras' optical axes converge on.
    pub volume_centre_m: Option<Point3<f64>>,
    /// Capture volume edge lengths, metres (axis-aligned with the world).
    pub volume_size_m: Vector3<f64>,
}

impl Default for RigSettings {
    fn default() -> Self {
        RigSettings {
            name: "imported".into(),
            fps: 30.0,
            sync_tolerance_ms: 1.0,
            min_views: None,
            volume_centre_m: None,
            volume_size_m: Vector3::repeat(0.3),
        }
    }
}

/// Builds and validates a rig from imported cameras. `origin` names the
/// inputs in errors.
pub fn assemble_rig(cameras: Vec<Camera>, settings: &RigSettings, origin: &str) -> Result<Rig> {
    let field = |location: Location, field: &str, problem: &str| RigError::Field {
        origin: origin.to_string(),
        location,
        field: field.to_string(),
        problem: problem.to_string(),
    };
    if cameras.is_empty() {
        return Err(field(Location::Rig, "camera", "no cameras were imported"));
    }
    // A non-finite pose is named on its camera, not found later as axes
    // that do not converge.
    for camera in &cameras {
        let pose = &camera.camera_from_world;
        let translation = pose.translation.vector;
        if !translation.iter().all(|v| v.is_finite()) {
            return Err(field(
                Location::Camera(camera.name.clone()),
                "camera_from_world.translation_m",
                &format!("must be finite, got {:?}", translation.as_slice()),
            ));
        }
        if !pose.rotation.coords.iter().all(|v| v.is_finite()) {
            return Err(field(
                Location::Camera(camera.name.clone()),
                "camera_from_world.rotation",
                "must be finite",
            ));
        }
    }
    let centre = match settings.volume_centre_m {
        Some(centre) => centre,
        None => axes_convergence_point(&cameras).ok_or_else(|| {
            field(
                Location::CaptureVolume,
                "centre_m",
                "the optical axes do not converge; give the capture volume centre",
            )
        })?,
    };
    let min_views = settings
        .min_views
        .unwrap_or_else(|| (cameras.len() / 2).max(2).min(cameras.len()));
    let rig = Rig {
        name: settings.name.clone(),
        fps: settings.fps,
        sync_tolerance_ms: settings.sync_tolerance_ms,
        min_views,
        capture_volume: CaptureVolume {
            world_from_volume: Isometry3::translation(centre.x, centre.y, centre.z),
            size_m: settings.volume_size_m,
        },
        cameras,
    };
    rig.validated(origin)
}

/// Reads the reference implementation's per-subject calibration JSON.
/// Cameras come out sorted by name; translations are converted from `unit`
/// (the reference uses centimetres) to metres.
pub fn cameras_from_reference_json(path: &Path, unit: LengthUnit) -> Result<Vec<Camera>> {
    cameras_from_reference_json_str(&read(path)?, &path.display().to_string(), unit)
}

/// [`cameras_from_reference_json`] on text already read; `origin` names it in errors.
pub fn cameras_from_reference_json_str(
    text: &str,
    origin: &str,
    unit: LengthUnit,
) -> Result<Vec<Camera>> {
    let origin = origin.to_string();
    check_nesting(text, &origin)?;
    let root: Value = serde_json::from_str(text).map_err(|e| RigError::Syntax {
        origin: origin.clone(),
        location: Location::Rig,
        message: e.to_string(),
    })?;
    let Value::Object(entries) = root else {
        return Err(RigError::Syntax {
            origin,
            location: Location::Rig,
            message: "expected an object of cameras keyed by name".into(),
        });
    };
    let mut names: Vec<&String> = entries.keys().collect();
    names.sort();
    names
        .into_iter()
        .map(|name| {
            let reader = Fields {
                origin: &origin,
                camera: name,
                value: &entries[name],
            };
            let k = reader.matrix(&["K"], 3, 3)?;
            let resolution = reader.matrix(&["resolution"], 1, 2)?;
            let rigid = reader.matrix(&["rigid_mat"], 3, 4)?;
            let rotation_rows = [
                [rigid[0], rigid[1], rigid[2]],
                [rigid[4], rigid[5], rigid[6]],
                [rigid[8], rigid[9], rigid[10]],
            ];
            let translation = Vector3::new(rigid[3], rigid[7], rigid[11]) * unit.metres();
            let rotation = rotation(&rotation_rows).map_err(|p| reader.invalid("rigid_mat", p))?;
            let resolution = reader.resolution("resolution", resolution[0], resolution[1])?;
            Ok(Camera {
                name: name.clone(),
                resolution,
                intrinsics: reader.intrinsics("K", &k)?,
                distortion: Distortion::None,
                camera_from_world: Isometry3::from_parts(Translation3::from(translation), rotation),
            })
        })
        .collect()
}

/// Reads one camera from an OpenCV or ROS CameraInfo YAML file (see the
/// module docs for the keys). Translations are converted from `unit` to metres.
pub fn camera_from_camera_info_yaml(path: &Path, unit: LengthUnit) -> Result<Camera> {
    camera_from_camera_info_yaml_str(&read(path)?, &path.display().to_string(), unit)
}

/// [`camera_from_camera_info_yaml`] on text already read; `origin` names it in errors.
pub fn camera_from_camera_info_yaml_str(
    text: &str,
    origin: &str,
    unit: LengthUnit,
) -> Result<Camera> {
    let origin = origin.to_string();
    check_nesting(text, &origin)?;
    let yaml: serde_yaml_ng::Value = serde_yaml_ng::from_str(&opencv_yaml_as_plain_yaml(text))
        .map_err(|e| RigError::Syntax {
            origin: origin.clone(),
            location: Location::Rig,
            message: e.to_string(),
        })?;
    let value = serde_json::to_value(&yaml).map_err(|e| RigError::Syntax {
        origin: origin.clone(),
        location: Location::Rig,
        message: format!("unsupported YAML structure: {e}"),
    })?;
    // Unnamed cameras are named after their file.
    let stem = Path::new(&origin)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = value
        .get("camera_name")
        .and_then(Value::as_str)
        .map(str::to_string)
        .unwrap_or(stem);
    let reader = Fields {
        origin: &origin,
        camera: &name,
        value: &value,
    };
    let width = reader.number(&["image_width", "width"])?;
    let height = reader.number(&["image_height", "height"])?;
    let resolution = reader.resolution("image_width", width, height)?;
    let k = reader.matrix(&["camera_matrix", "K"], 3, 3)?;
    let intrinsics = reader.intrinsics("camera_matrix", &k)?;
    let distortion = reader.distortion()?;
    let rotation = match reader.optional_matrix(&["R"], 3, 3)? {
        Some(r) => rotation(&[[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]])
            .map_err(|p| reader.invalid("R", p))?,
        None => {
            let rvec = reader.matrix(&["rvec"], 3, 1).map_err(|_| {
                reader.invalid(
                    "R",
                    "no world→camera rotation: give `R` (3×3) or `rvec` (Rodrigues); CameraInfo alone has no pose",
                )
            })?;
            UnitQuaternion::from_scaled_axis(Vector3::new(rvec[0], rvec[1], rvec[2]))
        }
    };
    let t = reader.matrix(&["T", "tvec"], 3, 1).map_err(|e| match e {
        RigError::Field { problem, .. } if problem.starts_with("missing") => reader.invalid(
            "T",
            "no world→camera translation: give `T` or `tvec`; CameraInfo alone has no pose",
        ),
        other => other,
    })?;
    let translation = Vector3::new(t[0], t[1], t[2]) * unit.metres();
    Ok(Camera {
        name,
        resolution,
        intrinsics,
        distortion,
        camera_from_world: Isometry3::from_parts(Translation3::from(translation), rotation),
    })
}

fn read(path: &Path) -> Result<String> {
    super::read_description(path)
}

/// Deeper nesting than this in a calibration file is refused before it is
/// parsed (camera calibrations nest three levels; a parser walks deep
/// nesting slowly).
const MAX_NESTING: usize = 32;

/// The deepest `[`/`{` nesting of a JSON or YAML text, outside strings
/// (roughly: quotes toggle), and the longest indentation.
fn nesting_depth(text: &str) -> usize {
    let (mut depth, mut deepest, mut quoted) = (0usize, 0usize, false);
    for c in text.chars() {
        match c {
            '"' => quoted = !quoted,
            '[' | '{' if !quoted => {
                depth += 1;
                deepest = deepest.max(depth);
            }
            ']' | '}' if !quoted => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    let indent = text
        .lines()
        .map(|l| l.len() - l.trim_start().len())
        .max()
        .unwrap_or(0);
    deepest.max(indent / 2)
}

fn check_nesting(text: &str, origin: &str) -> Result<()> {
    let depth = nesting_depth(text);
    if depth > MAX_NESTING {
        return Err(RigError::Syntax {
            origin: origin.to_string(),
            location: Location::Rig,
            message: format!(
                "nested {depth} levels deep; a calibration file nests at most {MAX_NESTING}"
            ),
        });
    }
    Ok(())
}

/// OpenCV FileStorage writes a `%YAML:1.0` directive and `!!opencv-matrix`
/// tags that YAML 1.2 parsers reject; without them it is plain YAML.
fn opencv_yaml_as_plain_yaml(text: &str) -> String {
    text.lines()
        .filter(|line| !line.starts_with("%YAML"))
        .map(|line| line.replace("!!opencv-matrix", ""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Reads typed fields of one camera's entry, with errors naming the file,
/// the camera and the field.
struct Fields<'a> {
    origin: &'a str,
    camera: &'a str,
    value: &'a Value,
}

impl Fields<'_> {
    fn invalid(&self, field: &str, problem: impl Into<String>) -> RigError {
        RigError::Field {
            origin: self.origin.to_string(),
            location: Location::Camera(self.camera.to_string()),
            field: field.to_string(),
            problem: problem.into(),
        }
    }

    fn lookup(&self, keys: &[&str]) -> Option<&Value> {
        keys.iter().find_map(|key| self.value.get(*key))
    }

    fn number(&self, keys: &[&str]) -> Result<f64> {
        let value = self
            .lookup(keys)
            .ok_or_else(|| self.invalid(keys[0], "missing"))?;
        value
            .as_f64()
            .ok_or_else(|| self.invalid(keys[0], format!("expected a number, got {value}")))
    }

    fn matrix(&self, keys: &[&str], rows: usize, cols: usize) -> Result<Vec<f64>> {
        self.optional_matrix(keys, rows, cols)?
            .ok_or_else(|| self.invalid(keys[0], "missing"))
    }

    /// A rows×cols matrix given as nested rows, a flat list, or an object with
    /// `data` (ROS and OpenCV); `None` when no key is present.
    fn optional_matrix(&self, keys: &[&str], rows: usize, cols: usize) -> Result<Option<Vec<f64>>> {
        let Some((key, value)) = keys
            .iter()
            .find_map(|key| self.value.get(*key).map(|v| (*key, v)))
        else {
            return Ok(None);
        };
        let data = match value {
            Value::Object(object) => object
                .get("data")
                .ok_or_else(|| self.invalid(key, "matrix object has no `data`"))?,
            other => other,
        };
        let numbers = flatten_numbers(data).ok_or_else(|| {
            self.invalid(key, format!("expected a {rows}×{cols} matrix of numbers"))
        })?;
        if numbers.len() != rows * cols {
            return Err(self.invalid(
                key,
                format!(
                    "expected a {rows}×{cols} matrix ({} numbers), got {}",
                    rows * cols,
                    numbers.len()
                ),
            ));
        }
        if numbers.iter().any(|v| !v.is_finite()) {
            return Err(self.invalid(key, format!("must be finite numbers, got {numbers:?}")));
        }
        Ok(Some(numbers))
    }

    fn resolution(&self, field: &str, width: f64, height: f64) -> Result<Resolution> {
        let whole = |v: f64| v >= 1.0 && v.fract() == 0.0 && v <= u32::MAX as f64;
        if !(whole(width) && whole(height)) {
            return Err(self.invalid(
                field,
                format!("image size must be whole pixels ≥ 1, got {width} × {height}"),
            ));
        }
        Ok(Resolution {
            width: width as u32,
            height: height as u32,
        })
    }

    fn intrinsics(&self, field: &str, k: &[f64]) -> Result<PinholeIntrinsics> {
        if k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err(self.invalid(
                field,
                format!("expected a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k:?}"),
            ));
        }
        Ok(PinholeIntrinsics {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
        })
    }

    fn distortion(&self) -> Result<Distortion> {
        let coefficients = match self.lookup(&["distortion_coefficients", "D", "dist_coeffs"]) {
            None => vec![],
            Some(value) => {
                let data = value.get("data").unwrap_or(value);
                flatten_numbers(data).ok_or_else(|| {
                    self.invalid("distortion_coefficients", "expected a list of numbers")
                })?
            }
        };
        let model = match self.value.get("distortion_model").and_then(Value::as_str) {
            Some(model) => model.to_string(),
            None => match coefficients.len() {
                0 => "none".into(),
                1..=5 => "plumb_bob".into(),
                8 => "rational_polynomial".into(),
                n => {
                    return Err(self.invalid(
                        "distortion_coefficients",
                        format!("{n} coefficients: only OpenCV's 5 (plumb_bob) and 8 (rational_polynomial) are supported"),
                    ));
                }
            },
        };
        if coefficients.iter().any(|v| !v.is_finite()) {
            return Err(self.invalid("distortion_coefficients", "must be finite numbers"));
        }
        // ROS writes `plumb_bob` with an empty list for an ideal lens.
        Distortion::from_coefficients(&model, &coefficients)
            .map_err(|e| self.invalid("distortion_model", e.to_string()))
    }
}

fn flatten_numbers(value: &Value) -> Option<Vec<f64>> {
    match value {
        Value::Number(n) => n.as_f64().map(|v| vec![v]),
        Value::Array(items) => {
            let mut out = Vec::new();
            for item in items {
                out.extend(flatten_numbers(item)?);
            }
            Some(out)
        }
        _ => None,
    }
}
