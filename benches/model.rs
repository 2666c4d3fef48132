//! Per-stage time and GMAC/s of one frame set on this CPU, stage by stage:
//!
//! - the reference architecture with the reference-parity fixture's recipe
//!   weights and hierarchy (1193 + 3415 refined vertices) on **15 views** of
//!   512×376 (fixture A's 4 views repeated; content does not change the
//!   work): feature net 14.22 GMAC per view, global V2V 15.98 GMAC, local V2V
//!   249.33 MMAC per vertex (spec §5–6);
//! - the shipped lite model (`models/tofu-lite.safetensors`) on 8 views of the
//!   synthetic rig (MAC counts in docs/training.md), then its surface sweep
//!   and surface fit on one rendered held-out frame set (their work depends
//!   on the images: a blank view has nothing to sweep).
//!
//! `cargo bench --bench model` (`-- lite`: the lite model only,
//! `-- reference`: the reference architecture only)

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{Device, Tensor};
use tofu_rig::model::tofu::Tofu;
use tofu_rig::reference::parity::ParityFixture;

fn timed<T>(
    what: &str,
    gmac: f64,
    f: impl FnOnce() -> candle_core::Result<T>,
) -> candle_core::Result<T> {
    let started = Instant::now();
    let out = f()?;
    let seconds = started.elapsed().as_secs_f64();
    if gmac > 0.0 {
        println!("{what}: {seconds:.3} s ({:.1} GMAC/s)", gmac / seconds);
    } else {
        println!("{what}: {seconds:.3} s");
    }
    Ok(out)
}

/// GMAC of an architecture's stages.
struct Work {
    /// 2 when each stage has its own feature net.
    feature_nets: usize,
    feature_net_per_view: f64,
    global_v2v: f64,
    local_per_vertex: f64,
}

/// Times every stage of one reconstruction, as `Tofu::reconstruct` runs them.
fn stages(
    label: &str,
    model: &Tofu,
    inputs: &Tensor,
    projections: &Tensor,
    work: &Work,
) -> candle_core::Result<()> {
    let views = inputs.dim(0)?;
    let started = Instant::now();
    let (features, dense_features) = timed(
        &format!(
            "{label}: {} feature net(s), {views} views",
            work.feature_nets
        ),
        work.feature_net_per_view * (views * work.feature_nets) as f64,
        || model.features(inputs),
    )?;
    let global = model.global();
    let volume = timed(&format!("{label}: global sampling, 32³"), 0.0, || {
        global.volume(&features, projections)
    })?;
    let logits = timed(&format!("{label}: global V2V"), work.global_v2v, || {
        global.logits(&volume)
    })?;
    let mut points = timed(&format!("{label}: global soft-argmax"), 0.0, || {
        global.points(&logits)
    })?;
    for level in (1..model.levels() - 1).rev() {
        let up = model.upsampler().upsample(&points, level)?;
        let n = up.dim(0)?;
        points = timed(
            &format!("{label}: local stage, level {level}, {n} vertices"),
            work.local_per_vertex * n as f64,
            || {
                model
                    .local()
                    .refine(&dense_features, projections, &up, level)
                    .map(|refinement| refinement.points)
            },
        )?;
    }
    timed(&format!("{label}: final upsampling"), 0.0, || {
        model.upsampler().upsample(&points, 0)
    })?;
    println!(
        "{label}: one frame set, all stages: {:.3} s",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let device = Device::Cpu;
    println!(
        "model benchmark: {} threads (candle CPU)",
        candle_core::utils::get_num_threads()
    );
    let only = |name: &str| std::env::args().any(|a| a == name);
    if !only("lite") {
        reference(&device)?;
    }
    if !only("reference") {
        lite(&device)?;
    }
    Ok(())
}

/// The reference architecture on 15 views.
fn reference(device: &Device) -> anyhow::Result<()> {
    let dir =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/tofu-reference-parity");
    let fixture = ParityFixture::open(&dir, device)?;
    let bundle = fixture.bundle()?;
    let model = Tofu::new(&bundle, device)?;
    let (inputs, projections) = (fixture.inputs()?, fixture.projections()?);
    let repeat = |t: &Tensor| -> candle_core::Result<Tensor> {
        let views = t.dim(0)?;
        let picks: Vec<u32> = (0..15).map(|i| (i % views) as u32).collect();
        t.index_select(&Tensor::new(picks.as_slice(), device)?, 0)
    };
    let work = Work {
        feature_nets: 2,
        feature_net_per_view: 14.22,
        global_v2v: 15.98,
        local_per_vertex: 0.24933,
    };
    stages(
        "reference",
        &model,
        &repeat(&inputs)?,
        &repeat(&projections)?,
        &work,
    )?;
    Ok(())
}

/// The lite model's stages on one 8-view frame set (image content does not
/// change the work).
fn lite(device: &Device) -> anyhow::Result<()> {
    use tofu_rig::model::bundle::ModelBundle;
    use tofu_rig::model::preprocess::network_views;
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let bundle = ModelBundle::load(&root.join("models/tofu-lite.safetensors"), device)?;
    let rig = tofu_rig::rig::Rig::load(&root.join("rig-config/synthetic-8cam.toml"))?;
    let images: Vec<image::RgbImage> = rig
        .cameras
        .iter()
        .map(|c| image::RgbImage::new(c.resolution.width, c.resolution.height))
        .collect();
    let image_refs: Vec<_> = images.iter().collect();
    let cameras: Vec<_> = rig.cameras.iter().collect();
    let model = Tofu::new(&bundle, device)?;
    let (inputs, projections) = timed("lite: decode-free input preparation, 8 views", 0.0, || {
        network_views(
            &image_refs,
            &cameras,
            &bundle.config,
            &rig.capture_volume.centre_in_world(),
            device,
        )
    })?;
    let work = Work {
        feature_nets: 1,
        feature_net_per_view: 0.069,
        global_v2v: 1.03,
        local_per_vertex: 0.0017,
    };
    stages("lite", &model, &inputs, &projections, &work)?;
    finest_steps(&bundle, &rig, device)
}

/// The lite model's surface sweep, surface fit and resweep on one rendered
/// held-out frame set of 8 views.
fn finest_steps(
    bundle: &tofu_rig::model::bundle::ModelBundle,
    rig: &tofu_rig::rig::Rig,
    device: &Device,
) -> anyhow::Result<()> {
    use rand::SeedableRng;
    use tofu_rig::model::preprocess::network_views;
    use tofu_rig::model::refine::surface_fit::FinestFit;
    let Some(sweep) = bundle.config.surface_sweep else {
        println!("lite: no surface sweep in the bundle");
        return Ok(());
    };
    let face_model = tofu_rig::synth::FaceModel::load(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/facemodel/ict-facekit"),
    )?;
    let source = tofu_rig::train::data::SampleSource::new(
        &face_model,
        rig,
        1..=1,
        bundle.config.metres_per_unit,
    );
    let sample = source.sample(8, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
    let images: Vec<_> = sample.images.iter().collect();
    let cameras: Vec<_> = sample.views.iter().collect();
    let focus = rig.capture_volume.centre_in_world();
    let (inputs, projections) = network_views(&images, &cameras, &bundle.config, &focus, device)?;
    let mut plain = bundle.clone();
    plain.config.surface_sweep = None;
    plain.config.surface_fit = None;
    plain.surface_prior = None;
    let model = Tofu::new(&plain, device)?;
    let finest = model.reconstruct(&inputs, &projections)?.levels[0].clone();
    let faces = &bundle.hierarchy.levels[0].faces;
    let swept = timed(
        &format!(
            "lite: surface sweep, {} rounds (rendered views)",
            sweep.rounds
        ),
        0.0,
        || sweep.refine(&inputs, &projections, &finest, faces),
    )?;
    let (Some(settings), Some(prior)) = (bundle.config.surface_fit, &bundle.surface_prior) else {
        println!("lite: no surface fit in the bundle");
        return Ok(());
    };
    let fit =
        FinestFit::new(settings, prior.clone(), &bundle.hierarchy).map_err(anyhow::Error::msg)?;
    let swept_points = tofu_rig::model::tensor_points(&swept)?;
    let depths = if fit.weighs_depths() {
        timed("lite: sweep minimum depths (rendered views)", 0.0, || {
            sweep.minimum_depths(&inputs, &projections, &swept_points, faces)
        })?
    } else {
        Vec::new()
    };
    let fitted = timed(
        &format!(
            "lite: surface fit, level {}, {} components, up to {} iterations",
            settings.level,
            prior.variances.len(),
            settings.iterations
        ),
        0.0,
        || fit.fit(&swept_points, &depths, model.upsampler(), device),
    )?;
    if let Some(resweep) = fit.resweep(&sweep) {
        timed(
            &format!("lite: resweep, {} rounds", resweep.rounds),
            0.0,
            || resweep.refine(&inputs, &projections, &fitted, faces),
        )?;
    }
    Ok(())
}
