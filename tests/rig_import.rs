//! Calibration import: the reference calibration JSON (centimetres) and
//! OpenCV / ROS CameraInfo YAML, checked against hand-computed values, and the
//! `tofu rig import` / `tofu rig check` commands end to end.

mod common;

use std::process::Command;

use anyhow::Result;
use nalgebra::{Matrix3x4, Point3, Vector4};
use tofu_rig::rig::import::{self, LengthUnit, RigSettings};
use tofu_rig::rig::{Distortion, Rig};

#[test]
fn reference_json_projects_like_the_reference() -> Result<()> {
    let path = common::test_data("calib/subject_001.json");
    let cameras = import::cameras_from_reference_json(&path, LengthUnit::Centimetre)?;
    let names: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["cam09", "cam10", "cam11", "cam12"]);

    // The reference projects X (cm) with K · rigid_mat · [X; 1].
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
    let point_cm = Vector4::new(3.0, -4.0, 8.0, 1.0);
    for camera in &cameras {
        let entry = &json[&camera.name];
        let k = nalgebra::Matrix3::from_fn(|r, c| entry["K"][r][c].as_f64().unwrap());
        let rt = Matrix3x4::from_fn(|r, c| entry["rigid_mat"][r][c].as_f64().unwrap());
        let homogeneous = k * rt * point_cm;
        let expected = (homogeneous.x / homogeneous.z, homogeneous.y / homogeneous.z);
        let point_m = Point3::new(0.03, -0.04, 0.08);
        let pixel = camera.project(&point_m).expect("in front");
        // The f32-stored rotation is orthonormal to ~1e-7 only; the rig keeps
        // a proper rotation, which moves pixels by ~1e-6.
        approx::assert_abs_diff_eq!(pixel.x, expected.0, epsilon = 1e-4);
        approx::assert_abs_diff_eq!(pixel.y, expected.1, epsilon = 1e-4);
        assert_eq!(
            (camera.resolution.width, camera.resolution.height),
            (512, 376)
        );
    }
    // Translations came in centimetres and are stored in metres.
    let centre = cameras[0].centre_in_world();
    approx::assert_abs_diff_eq!(centre.coords.norm(), 1.0112, epsilon = 1e-3);
    Ok(())
}

#[test]
fn reference_json_missing_key_names_camera_and_field() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("subject_002.json");
    std::fs::write(
        &path,
        r#"{"cam09": {"K": [[1000, 0, 256], [0, 1000, 188], [0, 0, 1]], "resolution": [512, 376]}}"#,
    )?;
    let message = import::cameras_from_reference_json(&path, LengthUnit::Centimetre)
        .unwrap_err()
        .to_string();
    assert!(message.contains("subject_002.json"), "{message}");
    assert!(
        message.contains("camera `cam09`: field `rigid_mat`: missing"),
        "{message}"
    );
    Ok(())
}

#[test]
fn ros_camera_info_yaml() -> Result<()> {
    let camera = import::camera_from_camera_info_yaml(
        &common::test_data("calib/cam_left_ros.yaml"),
        LengthUnit::Metre,
    )?;
    assert_eq!(camera.name, "cam_left");
    assert_eq!(
        (camera.resolution.width, camera.resolution.height),
        (640, 480)
    );
    assert_eq!(camera.intrinsics.fx, 812.5);
    assert_eq!(camera.intrinsics.cy, 238.75);
    assert_eq!(
        camera.distortion,
        Distortion::PlumbBob {
            k1: -0.115,
            k2: 0.032,
            p1: 0.0005,
            p2: -0.0002,
            k3: 0.0
        }
    );
    // Looks at the origin from 0.9 m: the origin projects to the principal point.
    let pixel = camera.project(&Point3::origin()).expect("in front");
    approx::assert_abs_diff_eq!(pixel.x, 321.25, epsilon = 1e-9);
    approx::assert_abs_diff_eq!(pixel.y, 238.75, epsilon = 1e-9);
    approx::assert_abs_diff_eq!(camera.centre_in_world().coords.norm(), 0.9, epsilon = 1e-12);
    Ok(())
}

#[test]
fn opencv_filestorage_yaml_with_rodrigues_and_millimetres() -> Result<()> {
    let camera = import::camera_from_camera_info_yaml(
        &common::test_data("calib/cam_right_opencv.yml"),
        LengthUnit::Millimetre,
    )?;
    assert_eq!(camera.name, "cam_right_opencv");
    assert_eq!(camera.distortion.model_name(), "rational_polynomial");
    assert_eq!(camera.distortion.coefficients()[5], 0.55);
    // rvec = 160° about y, tvec = 900 mm: the centre is 0.9 m from the origin,
    // at x = 0.9·sin 20°.
    let centre = camera.centre_in_world();
    approx::assert_abs_diff_eq!(centre.x, 0.9 * 20f64.to_radians().sin(), epsilon = 1e-9);
    approx::assert_abs_diff_eq!(centre.coords.norm(), 0.9, epsilon = 1e-12);
    Ok(())
}

#[test]
fn camera_info_without_pose_is_a_clear_error() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("intrinsics_only.yaml");
    let text = std::fs::read_to_string(common::test_data("calib/cam_left_ros.yaml"))?;
    let cut = text.find("# World").expect("fixture has a pose section");
    std::fs::write(&path, &text[..cut])?;
    let message = import::camera_from_camera_info_yaml(&path, LengthUnit::Metre)
        .unwrap_err()
        .to_string();
    assert!(
        message.contains("intrinsics_only.yaml: camera `cam_left`: field `R`"),
        "{message}"
    );
    assert!(
        message.contains("CameraInfo alone has no pose"),
        "{message}"
    );
    Ok(())
}

#[test]
fn imported_cameras_assemble_into_a_valid_rig() -> Result<()> {
    let cameras = vec![
        import::camera_from_camera_info_yaml(
            &common::test_data("calib/cam_left_ros.yaml"),
            LengthUnit::Metre,
        )?,
        import::camera_from_camera_info_yaml(
            &common::test_data("calib/cam_right_opencv.yml"),
            LengthUnit::Millimetre,
        )?,
    ];
    let rig = import::assemble_rig(cameras, &RigSettings::default(), "two yaml files")?;
    // Both cameras look at the origin: the volume is centred there.
    approx::assert_abs_diff_eq!(
        rig.capture_volume.centre_in_world().coords.norm(),
        0.0,
        epsilon = 1e-9
    );
    assert_eq!(rig.min_views, 2);
    Ok(())
}

fn tofu(args: &[&str]) -> Result<std::process::Output> {
    Ok(Command::new(env!("CARGO_BIN_EXE_tofu"))
        .args(args)
        .output()?)
}

#[test]
fn cli_import_writes_a_rig_that_checks() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("lightstage.toml");
    let input = common::test_data("calib/subject_001.json");
    let import = tofu(&[
        "rig",
        "import",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--volume-centre",
        "0,0,0.005",
        "--volume-size",
        "0.32,0.32,0.31",
    ])?;
    assert!(
        import.status.success(),
        "{}",
        String::from_utf8_lossy(&import.stderr)
    );
    let rig = Rig::load(&out)?;
    assert_eq!(rig.name, "lightstage");
    assert_eq!(rig.cameras.len(), 4);

    let check = tofu(&["rig", "check", out.to_str().unwrap()])?;
    let table = String::from_utf8(check.stdout)?;
    assert!(check.status.success());
    assert!(table.contains("rig `lightstage`: 4 cameras"), "{table}");
    assert!(table.contains("cam12"), "{table}");
    assert!(
        table.contains("cameras see the capture volume fully"),
        "{table}"
    );
    Ok(())
}

#[test]
fn cli_check_reports_bad_rig_and_fails() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("broken.toml");
    let text = std::fs::read_to_string(common::rig_config("synthetic-8cam.toml"))?;
    std::fs::write(&path, text.replacen("fx = 800.0", "fx = -1.0", 1))?;
    let check = tofu(&["rig", "check", path.to_str().unwrap()])?;
    assert!(!check.status.success());
    let stderr = String::from_utf8(check.stderr)?;
    assert!(
        stderr.contains("broken.toml: camera `cam00`: field `fx`"),
        "{stderr}"
    );
    Ok(())
}

#[test]
fn cli_check_prints_the_sample_table() -> Result<()> {
    let check = tofu(&[
        "rig",
        "check",
        common::rig_config("synthetic-8cam.toml").to_str().unwrap(),
    ])?;
    assert!(check.status.success());
    let table = String::from_utf8(check.stdout)?;
    for column in [
        "camera",
        "resolution",
        "fx px",
        "to centre m",
        "sees volume",
    ] {
        assert!(table.contains(column), "{table}");
    }
    assert!(
        table.contains("8 of 8 cameras see the capture volume fully"),
        "{table}"
    );
    Ok(())
}
