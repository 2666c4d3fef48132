//! Texture baking on the synthetic rig, where the true mesh and albedo are
//! known: baked from rendered views onto the true mesh, with the rig's
//! lighting divided out, the texture must match the true albedo closely;
//! without dividing it out, less well. Bad input is refused with the camera
//! named.

mod common;

use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::rig::Rig;
use tofu_rig::synth::Lighting;
use tofu_rig::texture::{TextureError, TextureSettings, View, bake, score};
use tofu_rig::train::data::SampleSource;

#[test]
fn baked_albedo_matches_the_true_albedo_on_the_true_mesh() {
    let model = common::face_model();
    let rig = Rig::load(&common::rig_config("synthetic-8cam.toml")).expect("rig");
    let bundle = ModelBundle::load(
        &common::repo_root().join("models/tofu-lite.safetensors"),
        &candle_core::Device::Cpu,
    )
    .expect("model");
    let level0 = &bundle.hierarchy.levels[0];
    let ids = level0.template_ids.as_ref().expect("template ids");
    let source = SampleSource::new(model, &rig, [3], 1.0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let sample = source.sample(8, &mut rng);
    let truth: Vec<Point3<f32>> = ids
        .iter()
        .map(|&t| sample.face_vertices[t as usize])
        .collect();
    let views: Vec<View> = sample
        .cameras
        .iter()
        .zip(&sample.images)
        .map(|(&c, image)| View {
            camera: &rig.cameras[c],
            image,
        })
        .collect();
    let settings = TextureSettings {
        size: 256,
        ..TextureSettings::default()
    };
    let lighting = Lighting::default();
    let irradiance = |n: &Vector3<f32>| lighting.irradiance(n);
    let delit = bake(
        &truth,
        &level0.faces,
        &level0.uvs,
        &views,
        Some(&irradiance),
        &settings,
    )
    .expect("bake");
    let lit = bake(&truth, &level0.faces, &level0.uvs, &views, None, &settings).expect("bake");
    assert!(
        delit.seen_fraction() > 0.8,
        "seen {}",
        delit.seen_fraction()
    );

    let size = settings.size as usize;
    let appearance = &source.subject(sample.subject).appearance;
    let reference: Vec<[f32; 3]> = (0..size * size)
        .map(|i| {
            let (x, y) = ((i % size) as f32 + 0.5, (i / size) as f32 + 0.5);
            appearance.sample([x / size as f32, 1.0 - y / size as f32])
        })
        .collect();
    let mask: Vec<bool> = delit
        .on_surface
        .iter()
        .zip(&delit.weight)
        .map(|(&s, &w)| s && w > 0.0)
        .collect();
    let delit_score = score(&delit.albedo, &reference, &mask, size);
    let lit_score = score(&lit.albedo, &reference, &mask, size);
    // Camera gains vary by ±20 % and images are noisy: not exact, but close.
    assert!(delit_score.psnr_db > 22.0, "{delit_score:?}");
    assert!(delit_score.ssim > 0.8, "{delit_score:?}");
    assert!(
        lit_score.psnr_db < delit_score.psnr_db,
        "{lit_score:?} vs {delit_score:?}"
    );
    // The geometry map holds the mesh: every seen texel lies within the
    // mesh's bounding box.
    let (lo, hi) = truth
        .iter()
        .fold(([f32::MAX; 3], [f32::MIN; 3]), |(lo, hi), p| {
            (
                std::array::from_fn(|k| lo[k].min(p[k])),
                std::array::from_fn(|k| hi[k].max(p[k])),
            )
        });
    for (i, p) in delit.position.iter().enumerate().filter(|&(i, _)| mask[i]) {
        assert!(
            (0..3).all(|k| p[k] >= lo[k] - 1e-4 && p[k] <= hi[k] + 1e-4),
            "texel {i}: {p:?}"
        );
    }

    // An image of the wrong size is refused, naming the camera.
    let small = image::RgbImage::new(8, 8);
    let bad = [View {
        camera: &rig.cameras[0],
        image: &small,
    }];
    match bake(&truth, &level0.faces, &level0.uvs, &bad, None, &settings) {
        Err(TextureError::ImageSize { camera, .. }) => assert_eq!(camera, rig.cameras[0].name),
        other => panic!("expected an image-size error, got {other:?}"),
    }
}
