//! Rig TOML loading: sample rigs, round trip, and every kind of bad input
//! giving an error that names the file, the camera and the field.

mod common;

use anyhow::Result;
use tofu_rig::rig::Rig;

const ORIGIN: &str = "rigs/bad.toml";

fn sample_text() -> Result<String> {
    Ok(std::fs::read_to_string(common::rig_config(
        "sparse-4cam.toml",
    ))?)
}

/// The sample text with the first occurrence of `from` in camera `cam01`'s
/// entry replaced by `to`.
fn with_camera1_edit(from: &str, to: &str) -> Result<String> {
    let text = sample_text()?;
    let start = text.find("name = \"cam01\"").expect("sample has cam01");
    let offset = text[start..].find(from).expect("field present in cam01");
    let at = start + offset;
    Ok(format!("{}{}{}", &text[..at], to, &text[at + from.len()..]))
}

fn error_of(text: &str) -> String {
    match Rig::from_toml(text, ORIGIN) {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

fn assert_mentions(message: &str, parts: &[&str]) {
    for part in parts {
        assert!(message.contains(part), "`{part}` missing from: {message}");
    }
}

#[test]
fn sample_rigs_load() -> Result<()> {
    for (file, cameras) in [
        ("synthetic-8cam.toml", 8),
        ("synthetic-15cam.toml", 15),
        ("sparse-4cam.toml", 4),
    ] {
        let rig = Rig::load(&common::rig_config(file))?;
        assert_eq!(rig.cameras.len(), cameras, "{file}");
    }
    Ok(())
}

#[test]
fn toml_round_trip_is_lossless() -> Result<()> {
    let rig = Rig::load(&common::rig_config("sparse-4cam.toml"))?;
    let again = Rig::from_toml(&rig.to_toml(), "round trip")?;
    assert_eq!(rig, again);
    Ok(())
}

#[test]
fn missing_field_names_camera_and_field() -> Result<()> {
    let text = with_camera1_edit("fx = 820.0\n", "")?;
    assert_mentions(
        &error_of(&text),
        &[ORIGIN, "camera `cam01`", "missing field `fx`"],
    );
    Ok(())
}

#[test]
fn missing_rig_field_is_named() -> Result<()> {
    let text = sample_text()?.replacen("fps = 30.0\n", "", 1);
    assert_mentions(&error_of(&text), &[ORIGIN, "missing field `fps`"]);
    Ok(())
}

#[test]
fn non_rotation_matrix_is_rejected() -> Result<()> {
    let text = with_camera1_edit(
        "rotation = [[",
        "rotation = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n#[[",
    )?;
    assert_mentions(
        &error_of(&text),
        &[
            ORIGIN,
            "camera `cam01`",
            "field `camera_from_world.rotation`",
            "not a rotation matrix",
        ],
    );
    Ok(())
}

#[test]
fn mirrored_rotation_is_rejected() -> Result<()> {
    let text = with_camera1_edit(
        "rotation = [[",
        "rotation = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n#[[",
    )?;
    assert_mentions(&error_of(&text), &["camera `cam01`", "det = -1.0"]);
    Ok(())
}

#[test]
fn nan_is_rejected() -> Result<()> {
    let text = with_camera1_edit("cy = ", "cy = nan\n#")?;
    assert_mentions(
        &error_of(&text),
        &[ORIGIN, "camera `cam01`", "field `cy`", "finite"],
    );
    let text = with_camera1_edit("translation_m = [", "translation_m = [inf, 0.0, 1.0]\n#")?;
    assert_mentions(
        &error_of(&text),
        &[
            "camera `cam01`",
            "field `camera_from_world.translation_m`",
            "finite",
        ],
    );
    Ok(())
}

#[test]
fn zero_focal_length_is_rejected() -> Result<()> {
    let text = with_camera1_edit("fy = 820.0", "fy = 0.0")?;
    assert_mentions(
        &error_of(&text),
        &[
            ORIGIN,
            "camera `cam01`",
            "field `fy`",
            "focal length must be positive",
        ],
    );
    Ok(())
}

#[test]
fn duplicate_camera_names_are_rejected() -> Result<()> {
    let text = with_camera1_edit("name = \"cam01\"", "name = \"cam00\"")?;
    assert_mentions(
        &error_of(&text),
        &[ORIGIN, "camera `cam00` is defined twice", "entries 1 and 2"],
    );
    Ok(())
}

#[test]
fn camera_that_cannot_see_the_volume_is_rejected() -> Result<()> {
    // Shift the principal point far off the image: the volume projects outside.
    let text = with_camera1_edit("cx = ", "cx = 5000.0\n#")?;
    assert_mentions(
        &error_of(&text),
        &[ORIGIN, "camera `cam01` cannot see the capture volume"],
    );
    Ok(())
}

#[test]
fn unknown_distortion_model_is_rejected() -> Result<()> {
    let text = with_camera1_edit("model = \"plumb_bob\"", "model = \"fisheye\"")?;
    assert_mentions(
        &error_of(&text),
        &[
            "camera `cam01`",
            "field `distortion`",
            "unknown distortion model `fisheye`",
        ],
    );
    Ok(())
}

#[test]
fn unknown_field_is_rejected() -> Result<()> {
    let text = with_camera1_edit("fx = ", "focal = 3.0\nfx = ")?;
    assert_mentions(
        &error_of(&text),
        &["camera `cam01`", "unknown field `focal`"],
    );
    Ok(())
}

#[test]
fn rig_level_values_are_checked() -> Result<()> {
    let text = sample_text()?.replacen("min_views = 2", "min_views = 9", 1);
    assert_mentions(
        &error_of(&text),
        &[ORIGIN, "rig: field `min_views`", "[1, 4]"],
    );
    let text = sample_text()?.replacen("sync_tolerance_ms = 4.0", "sync_tolerance_ms = 20.0", 1);
    assert_mentions(
        &error_of(&text),
        &["field `sync_tolerance_ms`", "half the frame period"],
    );
    let text = sample_text()?.replacen("size_m = [0.3, 0.3, 0.3]", "size_m = [0.3, 0.0, 0.3]", 1);
    assert_mentions(&error_of(&text), &["capture_volume: field `size_m`"]);
    Ok(())
}

#[test]
fn toml_syntax_error_names_the_file_and_line() {
    let message = error_of("name = \"x\"\nfps = = 3\n");
    assert_mentions(&message, &[ORIGIN, "line 2"]);
}

#[test]
fn unreadable_file_names_the_path() {
    let error = Rig::load(std::path::Path::new("/nonexistent/rig.toml")).unwrap_err();
    assert_mentions(
        &error.to_string(),
        &["/nonexistent/rig.toml", "cannot read"],
    );
}
