//! How sharply photo-consistency locates the face surface along its normal,
//! at the lite model's input scale (0.5) and at full resolution: held-out
//! synthetic frame sets (8 views), true finest-level vertices moved along
//! their normals by −6 … +6 mm, the input colour sampled and fused over
//! views as the local stage does, and the colour variance over views (summed
//! over RGB) per offset, relative to its value at 0 mm. A sharp minimum at
//! 0 mm is what the local stage can learn from. RGB is in 0…1; contrast is
//! the local stage's (`grid_contrast`) over each profile instead of a grid:
//! each view's RGB divided by its mean along the profile, minus one, ×10 (a
//! camera's gain cancels).
//!
//! `cargo run --release --example photo_consistency [FRAMES]`

use std::path::Path;

use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tofu_rig::mesh::vertex_normals;
use tofu_rig::model::config::ModelConfig;
use tofu_rig::model::local::grid_contrast;
use tofu_rig::model::preprocess::{network_views, unnormalized_rgb};
use tofu_rig::model::sampler::sample_and_fuse_with;
use tofu_rig::rig::Rig;
use tofu_rig::synth::FaceModel;
use tofu_rig::train::data::SampleSource;
use tofu_rig::train::{FACE_LEVEL_COUNTS, face_hierarchy};

const OFFSETS_MM: [f32; 13] = [
    -6.0, -5.0, -4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0,
];
/// Every this many finest-level vertices is measured.
const VERTEX_STRIDE: usize = 4;

fn main() -> Result<()> {
    let frames: usize = std::env::args().nth(1).map_or(Ok(4), |a| a.parse())?;
    let model = FaceModel::load(Path::new("../shared/facemodel/ict-facekit"))?;
    let rig = Rig::load(Path::new("rig-config/synthetic-8cam.toml"))?;
    let mut config = ModelConfig::lite(FACE_LEVEL_COUNTS[FACE_LEVEL_COUNTS.len() - 1]);
    let hierarchy = face_hierarchy(&model, config.metres_per_unit)?;
    let finest = &hierarchy.levels[0];
    let template_ids = finest
        .template_ids
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("the face hierarchy has no template indices"))?;
    let source = SampleSource::new(&model, &rig, 1..=8, config.metres_per_unit);
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    // (input scale, colour divided per view by its mean along each profile)
    let scales = [(0.5, false), (1.0, false), (0.5, true), (1.0, true)];
    // [scale][offset] variance sums, [scale] argmin-within-1-mm counts.
    let mut profiles = vec![[0f64; OFFSETS_MM.len()]; scales.len()];
    let mut located = vec![0usize; scales.len()];
    let mut measured = 0usize;
    for _ in 0..frames {
        let sample = source.sample(rig.cameras.len(), &mut rng);
        let images: Vec<_> = sample.images.iter().collect();
        let cameras: Vec<_> = sample.views.iter().collect();
        let focus = rig.capture_volume.centre_in_world();
        let points: Vec<_> = template_ids
            .iter()
            .map(|&t| sample.face_vertices[t as usize])
            .collect();
        let normals = vertex_normals(&points, &finest.faces);
        let mut probes = Vec::new();
        for (point, normal) in points.iter().zip(&normals).step_by(VERTEX_STRIDE) {
            for offset_mm in OFFSETS_MM {
                let p = point + normal * (offset_mm / 10.0);
                probes.extend([p.x, p.y, p.z]);
            }
        }
        let vertices = probes.len() / (3 * OFFSETS_MM.len());
        measured += vertices;
        let probes = Tensor::from_vec(probes, (vertices * OFFSETS_MM.len(), 3), &Device::Cpu)?;
        for (s, &(scale, contrast)) in scales.iter().enumerate() {
            config.input_scale = scale;
            let (inputs, projections) =
                network_views(&images, &cameras, &config, &focus, &Device::Cpu)?;
            let colour = unnormalized_rgb(&inputs)?;
            let fused = sample_and_fuse_with(&colour, &projections, &probes, |samples| {
                if contrast {
                    grid_contrast(&samples, vertices)
                } else {
                    Ok(samples)
                }
            })?;
            let variance = fused
                .narrow(1, 3, 3)?
                .sum(1)?
                .reshape((vertices, OFFSETS_MM.len()))?
                .to_vec2::<f32>()?;
            for profile in &variance {
                for (sum, v) in profiles[s].iter_mut().zip(profile) {
                    *sum += *v as f64;
                }
                let best = (0..profile.len())
                    .min_by(|&a, &b| profile[a].total_cmp(&profile[b]))
                    .unwrap_or(0);
                if OFFSETS_MM[best].abs() <= 1.0 {
                    located[s] += 1;
                }
            }
        }
    }
    println!(
        "{frames} held-out frame sets, 8 views, {measured} vertex profiles (every {VERTEX_STRIDE}th finest vertex)\n"
    );
    println!(
        "| input scale, colour | variance at 0 mm | {} | minimum within ±1 mm |",
        OFFSETS_MM.map(|o| format!("{o:+} mm")).join(" | ")
    );
    println!("|---|---|{}---|", "---|".repeat(OFFSETS_MM.len()));
    for (s, (scale, contrast)) in scales.iter().enumerate() {
        let at_zero = profiles[s][OFFSETS_MM.len() / 2];
        let relative: Vec<String> = profiles[s]
            .iter()
            .map(|v| format!("{:.2}", v / at_zero))
            .collect();
        println!(
            "| {scale}, {} | {:.2e} | {} | {:.1} % |",
            if *contrast { "contrast" } else { "RGB" },
            at_zero / measured.max(1) as f64,
            relative.join(" | "),
            100.0 * located[s] as f64 / measured.max(1) as f64
        );
    }
    Ok(())
}
