//! Writes the sample rig descriptions shipped in `rig-config/`.
//!
//! World frame of the samples: metres, the face model's axes (y up, the face
//! looking along +z), the head near the origin. Cameras stand on arcs or rows
//! around the head and look at the capture-volume centre.
//!
//! `cargo run -p tofu-tools --bin make-sample-rigs -- rig-config`

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use tofu_rig::rig::{
    Camera, CaptureVolume, Distortion, PinholeIntrinsics, Resolution, Rig,
    camera_from_world_looking_at,
};

#[derive(Parser)]
#[command(about = "Write the sample rig TOMLs (synthetic-8cam, synthetic-15cam, sparse-4cam)")]
struct Args {
    /// Output folder.
    #[arg(default_value = "rig-config")]
    out_dir: PathBuf,
}

/// Where the head is expected: the face region of the model spans about
/// 0.18 × 0.29 × 0.16 m around (0, −0.02, 0.05).
fn head_volume() -> CaptureVolume {
    CaptureVolume {
        world_from_volume: Isometry3::from_parts(
            Translation3::new(0.0, -0.02, 0.02),
            Default::default(),
        ),
        size_m: Vector3::repeat(0.3),
    }
}

/// One camera description of a sample rig.
struct Placement {
    azimuth_deg: f64,
    elevation_deg: f64,
    distance_m: f64,
}

struct Lens {
    width: u32,
    height: u32,
    focal_px: f64,
    distortion: Distortion,
}

fn camera(name: String, placement: &Placement, lens: &Lens, target: &Point3<f64>) -> Camera {
    let azimuth = placement.azimuth_deg.to_radians();
    let elevation = placement.elevation_deg.to_radians();
    // Azimuth 0 is straight in front of the face (+z), positive towards +x.
    let offset = Vector3::new(
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
        elevation.cos() * azimuth.cos(),
    ) * placement.distance_m;
    let eye = target + offset;
    Camera {
        name,
        resolution: Resolution {
            width: lens.width,
            height: lens.height,
        },
        intrinsics: PinholeIntrinsics {
            fx: lens.focal_px,
            fy: lens.focal_px,
            cx: (lens.width as f64 - 1.0) / 2.0,
            cy: (lens.height as f64 - 1.0) / 2.0,
        },
        distortion: lens.distortion,
        camera_from_world: camera_from_world_looking_at(&eye, target, &Vector3::y())
            .expect("sample cameras never look straight up or down"),
    }
}

fn rig(
    name: &str,
    sync_tolerance_ms: f64,
    min_views: usize,
    lens: &Lens,
    placements: &[Placement],
) -> anyhow::Result<Rig> {
    let capture_volume = head_volume();
    let target = capture_volume.centre_in_world();
    let cameras = placements
        .iter()
        .enumerate()
        .map(|(i, p)| camera(format!("cam{i:02}"), p, lens, &target))
        .collect();
    let rig = Rig {
        name: name.into(),
        fps: 30.0,
        sync_tolerance_ms,
        min_views,
        capture_volume,
        cameras,
    };
    Ok(rig.validated(name)?)
}

/// All sample rigs with their file names.
fn sample_rigs() -> anyhow::Result<Vec<(&'static str, Rig)>> {
    let synthetic_lens = Lens {
        width: 512,
        height: 376,
        focal_px: 800.0,
        distortion: Distortion::None,
    };
    // 8 cameras on a 140° arc at 1 m, alternating slightly above and below eye level.
    let arc: Vec<Placement> = (0..8)
        .map(|i| Placement {
            azimuth_deg: -70.0 + 20.0 * i as f64,
            elevation_deg: if i % 2 == 0 { 8.0 } else { -8.0 },
            distance_m: 1.0,
        })
        .collect();
    // Light-Stage-like: 3 rows of 5 on a sphere cap at 1.1 m.
    let dome: Vec<Placement> = [-20.0, 0.0, 20.0]
        .iter()
        .flat_map(|&elevation_deg| {
            [-60.0, -30.0, 0.0, 30.0, 60.0].map(|azimuth_deg| Placement {
                azimuth_deg,
                elevation_deg,
                distance_m: 1.1,
            })
        })
        .collect();
    let dome_lens = Lens {
        focal_px: 800.0,
        ..synthetic_lens
    };
    // A sparse rig of machine-vision cameras with real lenses (barrel distortion).
    let sparse_lens = Lens {
        width: 640,
        height: 480,
        focal_px: 820.0,
        distortion: Distortion::PlumbBob {
            k1: -0.12,
            k2: 0.035,
            p1: 0.0004,
            p2: -0.0003,
            k3: 0.0,
        },
    };
    let sparse: Vec<Placement> = [-50.0, -18.0, 18.0, 50.0]
        .iter()
        .map(|&azimuth_deg| Placement {
            azimuth_deg,
            elevation_deg: 5.0,
            distance_m: 0.9,
        })
        .collect();
    Ok(vec![
        (
            "synthetic-8cam.toml",
            rig("synthetic-8cam", 1.0, 4, &synthetic_lens, &arc)?,
        ),
        (
            "synthetic-15cam.toml",
            rig("synthetic-15cam", 1.0, 4, &dome_lens, &dome)?,
        ),
        (
            "sparse-4cam.toml",
            rig("sparse-4cam", 4.0, 2, &sparse_lens, &sparse)?,
        ),
    ])
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("creating {}", args.out_dir.display()))?;
    for (file_name, rig) in sample_rigs()? {
        let path = args.out_dir.join(file_name);
        rig.save(&path)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The committed sample rigs are exactly what this program writes, and
    /// every camera of them sees the whole capture volume.
    #[test]
    fn committed_sample_rigs_are_current() -> anyhow::Result<()> {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../rig-config");
        for (file_name, rig) in sample_rigs()? {
            let path = dir.join(file_name);
            let committed = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            assert_eq!(
                committed,
                rig.to_toml(),
                "{file_name} is stale: rerun make-sample-rigs"
            );
            let loaded = Rig::load(&path)?;
            for camera in &loaded.cameras {
                let seen = tofu_rig::rig::coverage(camera, &loaded.capture_volume);
                assert!(
                    seen.sees_fully(),
                    "{file_name}: {} sees {seen:?}",
                    camera.name
                );
            }
        }
        Ok(())
    }
}
