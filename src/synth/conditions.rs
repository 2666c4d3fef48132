//! Randomised capture conditions: what real rigs vary and the studio look
//! does not. Training draws one per sample so the networks learn the face,
//! not the project's renderer: the backdrop, light directions, colours and
//! shadows, skin sheen and tint; per camera white balance, exposure,
//! response curve, defocus, vignetting, noise and JPEG; and the cameras
//! themselves (focal length, principal point, roll).

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;

use super::appearance::Rgb;
use super::render::{Exposure, Lighting};
use crate::rig::Camera;

/// Randomised lighting: 1–3 lights from the front half-space above the
/// horizon or a little below, coloured within ±15 % per channel, shadows on
/// most samples, some sheen, ambient 0.1–0.5 and a backdrop from near black
/// to near white with a vertical gradient.
pub fn random_lighting(rng: &mut impl Rng) -> Lighting {
    let light_count = rng.random_range(1..=3);
    let mut lights = Vec::with_capacity(light_count);
    let mut colours = Vec::with_capacity(light_count);
    let mut budget: f32 = rng.random_range(0.6..1.2);
    for i in 0..light_count {
        let azimuth = rng.random_range(-1.3f32..1.3);
        let elevation = rng.random_range(-0.3f32..1.1);
        let direction = Vector3::new(
            azimuth.sin() * elevation.cos(),
            elevation.sin(),
            azimuth.cos() * elevation.cos(),
        );
        let share = if i + 1 == light_count {
            budget
        } else {
            budget * rng.random_range(0.3..0.8)
        };
        budget -= share;
        lights.push((direction, share));
        colours.push(tint(rng, 0.15));
    }
    let ambient = rng.random_range(0.1..0.5);
    let top: f32 = rng.random_range(0.005f32..0.85);
    let bottom = (top * rng.random_range(0.5..1.5)).min(0.9);
    let backdrop_tint = tint(rng, 0.1);
    Lighting {
        ambient,
        ambient_colour: tint(rng, 0.1),
        lights,
        light_colours: colours,
        shadows: rng.random_bool(0.8),
        specular: if rng.random_bool(0.7) {
            rng.random_range(0.0..0.25)
        } else {
            0.0
        },
        backdrop: [
            backdrop_tint.map(|c| c * top),
            backdrop_tint.map(|c| c * bottom),
        ],
    }
}

/// Image formation of one randomised camera: gain 0.6–1.4, white balance
/// within ±12 %, response exponent 0.8–1.25, defocus σ up to 1.2 px,
/// vignetting up to 40 % at the corners, noise σ 0.5–4, JPEG quality
/// 60–98 on most views.
pub fn random_exposure(rng: &mut impl Rng) -> Exposure {
    Exposure {
        gain: rng.random_range(0.6..1.4),
        noise_sigma: rng.random_range(0.5..4.0),
        noise_seed: rng.random(),
        white_balance: tint(rng, 0.12),
        response_gamma: rng.random_range(0.8..1.25),
        blur_px: if rng.random_bool(0.6) {
            rng.random_range(0.0..1.2)
        } else {
            0.0
        },
        vignetting: rng.random_range(0.0..0.4),
        jpeg_quality: rng.random_bool(0.8).then(|| rng.random_range(60..=98)),
    }
}

/// `camera` as another rig might place it: focal length ×0.85–1.3 (the
/// image stays the same size), principal point within ±16 px, rolled about
/// its optical axis by up to ±8°.
pub fn perturbed_camera(camera: &Camera, rng: &mut impl Rng) -> Camera {
    let mut camera = camera.clone();
    let zoom = rng.random_range(0.85..1.3);
    let k = &mut camera.intrinsics;
    k.fx *= zoom;
    k.fy *= zoom;
    k.cx += rng.random_range(-16.0..16.0);
    k.cy += rng.random_range(-16.0..16.0);
    let roll = Rotation3::from_axis_angle(&Vector3::z_axis(), rng.random_range(-0.14..0.14));
    let pose = camera.camera_from_world;
    let rotation = roll * pose.rotation.to_rotation_matrix();
    camera.camera_from_world = Isometry3::from_parts(
        Translation3::from(roll * pose.translation.vector),
        UnitQuaternion::from_rotation_matrix(&rotation),
    );
    camera
}

/// A colour multiplier within ±`spread` per channel.
fn tint(rng: &mut impl Rng, spread: f32) -> Rgb {
    [(); 3].map(|_| 1.0 + rng.random_range(-spread..spread))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn a_rolled_camera_keeps_its_centre_and_turns_about_its_axis() {
        let rig = crate::rig::Rig::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/synthetic-8cam.toml"
        )))
        .unwrap();
        let camera = &rig.cameras[3];
        let moved = perturbed_camera(camera, &mut ChaCha8Rng::seed_from_u64(4));
        let (a, b) = (camera.centre_in_world(), moved.centre_in_world());
        assert!((a - b).norm() < 1e-9, "centre moved by {}", (a - b).norm());
        let axis = |c: &Camera| c.camera_from_world.rotation.inverse() * Vector3::z();
        assert!((axis(camera) - axis(&moved)).norm() < 1e-9);
        assert_ne!(camera.camera_from_world, moved.camera_from_world);
    }

    #[test]
    fn light_budgets_stay_positive() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..200 {
            let lighting = random_lighting(&mut rng);
            assert_eq!(lighting.lights.len(), lighting.light_colours.len());
            assert!(
                lighting
                    .lights
                    .iter()
                    .all(|(d, i)| *i > 0.0 && (d.norm() - 1.0).abs() < 1e-5)
            );
        }
    }
}
