//! Synthetic-rig rendering throughput: views per second for the shipped rigs,
//! with the face model evaluation and normals included per frame.
//!
//! `cargo bench --bench render` (prints machine threads and figures).

use std::path::PathBuf;
use std::time::Instant;

use rand::SeedableRng;
use tofu_rig::rig::Rig;
use tofu_rig::synth::{self, Exposure, FaceModel, Lighting, Subject};

fn main() -> anyhow::Result<()> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let model = FaceModel::load(
        &synth::face_model::face_model_dir(None)
            .canonicalize()
            .unwrap_or_else(|_| root.join("../shared/facemodel/ict-facekit")),
    )?;
    let threads = rayon::current_num_threads();
    println!("render benchmark: {threads} rayon threads");
    let started = Instant::now();
    let subject = Subject::sample(&model, 1);
    println!(
        "subject (identity + 2048×1024 albedo bake): {:.3} s",
        started.elapsed().as_secs_f64()
    );
    for rig_file in ["synthetic-8cam.toml", "synthetic-15cam.toml"] {
        let rig = Rig::load(&root.join("rig-config").join(rig_file))?;
        let exposures = vec![Exposure::default(); rig.cameras.len()];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let frames = 20;
        let started = Instant::now();
        for _ in 0..frames {
            let params = synth::sample_still(&model, &subject, &mut rng);
            std::hint::black_box(synth::render_frame(
                &model,
                &subject.appearance,
                &params,
                &rig.cameras,
                &Lighting::default(),
                &exposures,
            ));
        }
        let seconds = started.elapsed().as_secs_f64();
        let views = frames * rig.cameras.len();
        println!(
            "{rig_file}: {frames} frames × {} views in {seconds:.3} s: {:.1} views/s, {:.1} ms per frame set",
            rig.cameras.len(),
            views as f64 / seconds,
            1000.0 * seconds / frames as f64
        );
    }
    Ok(())
}
