//! The human-readable summary printed by `tofu rig check`.

use std::fmt::Write;

use super::{Rig, coverage};

/// A table of the rig: per camera its resolution, focal length, distortion,
/// distance to the capture-volume centre, image scale there and how much of the
/// volume it sees.
pub fn check_report(rig: &Rig) -> String {
    let volume = &rig.capture_volume;
    let centre = volume.centre_in_world();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "rig `{}`: {} cameras, {} fps, sync tolerance {} ms, min views {}",
        rig.name,
        rig.cameras.len(),
        rig.fps,
        rig.sync_tolerance_ms,
        rig.min_views
    );
    let _ = writeln!(
        out,
        "capture volume: centre ({:.3}, {:.3}, {:.3}) m, size {:.3} × {:.3} × {:.3} m",
        centre.x, centre.y, centre.z, volume.size_m.x, volume.size_m.y, volume.size_m.z
    );
    let _ = writeln!(out);
    let _ = writeln!(
        out,
        "{:<12} {:>10} {:>9} {:>9} {:<20} {:>11} {:>8}  sees volume",
        "camera", "resolution", "fx px", "fy px", "distortion", "to centre m", "px/mm",
    );
    let mut fully = 0;
    for camera in &rig.cameras {
        let distance_m = (camera.centre_in_world() - centre).norm();
        let depth_m = (camera.camera_from_world * centre).z;
        let px_per_mm = camera.intrinsics.fx / depth_m / 1000.0;
        let seen = coverage(camera, volume);
        let verdict = if seen.sees_fully() {
            fully += 1;
            "fully".to_string()
        } else {
            format!("partly ({}/8 corners)", seen.corners_visible)
        };
        let _ = writeln!(
            out,
            "{:<12} {:>10} {:>9.2} {:>9.2} {:<20} {:>11.3} {:>8.3}  {}",
            camera.name,
            format!("{}×{}", camera.resolution.width, camera.resolution.height),
            camera.intrinsics.fx,
            camera.intrinsics.fy,
            camera.distortion.model_name(),
            distance_m,
            px_per_mm,
            verdict
        );
    }
    let _ = writeln!(out);
    let _ = writeln!(
        out,
        "{fully} of {} cameras see the capture volume fully",
        rig.cameras.len()
    );
    out
}
