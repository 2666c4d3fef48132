//! Per-stage time and GMAC/s of the reference architecture on this CPU, with
//! the reference-parity fixture's recipe weights (4 views of 512×376):
//! feature net, global V2V (15.98 GMAC), local V2V (249.33 MMAC per vertex).
//!
//! Then the shipped lite model (`models/tofu-lite.safetensors`) on 8 views of
//! the synthetic rig, stage by stage (MAC counts in docs/training.md).
//!
//! `cargo bench --bench model` (`-- lite`: the lite model only)

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor};
use tofu_rig::model::feature_net::{FeatureNet, FeatureNetConfig};
use tofu_rig::model::parity::ParityFixture;
use tofu_rig::model::v2v::{V2v, V2vConfig};

fn timed<T>(
    what: &str,
    gmac: f64,
    f: impl FnOnce() -> candle_core::Result<T>,
) -> candle_core::Result<T> {
    let started = Instant::now();
    let out = f()?;
    let seconds = started.elapsed().as_secs_f64();
    println!("{what}: {seconds:.3} s ({:.1} GMAC/s)", gmac / seconds);
    Ok(out)
}

fn main() -> anyhow::Result<()> {
    let device = Device::Cpu;
    if std::env::args().any(|a| a == "lite") {
        return lite(&device);
    }
    let dir =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/tofu-reference-parity");
    let fixture = ParityFixture::open(&dir, &device)?;
    println!(
        "model benchmark: {} threads (candle CPU)",
        candle_core::utils::get_num_threads()
    );
    let sparse = fixture.weights("sparse")?;
    let inputs = fixture.inputs()?;
    let views = inputs.dim(0)?;
    let net = FeatureNet::new(
        &FeatureNetConfig::reference(),
        sparse.pp("feature_net.model"),
    )?;
    // ResNet-34 trunk + heads at 376×512: 14.22 GMAC per view (spec §9).
    timed(
        &format!("feature net, {views} views of 512×376"),
        14.22 * views as f64,
        || net.forward(&inputs),
    )?;
    let global = V2v::new(
        &V2vConfig::reference_global(),
        sparse.pp("sparse_point_net.global_net"),
    )?;
    let volume = fixture.output("vol_global")?.clone();
    timed("global V2V, 32³ × 16 → 341", 15.98, || {
        global.forward(&volume)
    })?;
    let dense = fixture.weights("dense")?;
    let local = V2v::new(
        &V2vConfig::reference_local(),
        dense.pp("densify_net.local_net"),
    )?;
    let vertices = 128;
    let batch = Tensor::randn(0f32, 1.0, (vertices, 18, 8, 8, 8), &device)?.to_dtype(DType::F32)?;
    timed(
        &format!("local V2V, {vertices} vertices × 8³ × 18 → 1"),
        0.24933 * vertices as f64,
        || local.forward(&batch),
    )?;
    // The whole reconstruction of the fixture's frame set through a bundle.
    let bundle = fixture.bundle()?;
    let model = tofu_rig::model::tofu::Tofu::new(&bundle, &device)?;
    let projections = fixture.projections()?;
    let vertices: usize = bundle.hierarchy.levels[1..bundle.hierarchy.levels.len() - 1]
        .iter()
        .map(|l| l.vertex_count)
        .sum();
    let gmac = 2.0 * 14.22 * views as f64 + 15.98 + 0.24933 * vertices as f64;
    timed(
        &format!("Tofu::reconstruct, {views} views, {vertices} refined vertices"),
        gmac,
        || model.reconstruct(&inputs, &projections),
    )?;
    lite(&device)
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
    let model = tofu_rig::model::tofu::Tofu::new(&bundle, device)?;
    let (inputs, projections) = timed("lite: decode-free input preparation, 8 views", 0.0, || {
        network_views(&image_refs, &cameras, &bundle.config, device)
    })?;
    let (features, _) = timed("lite: feature net, 8 views", 8.0 * 0.069, || {
        model.features(&inputs)
    })?;
    let global = model.global();
    let volume = timed("lite: global sampling, 32³", 0.0, || {
        global.volume(&features, &projections)
    })?;
    let logits = timed("lite: global V2V", 1.03, || global.logits(&volume))?;
    let mut points = timed("lite: global soft-argmax", 0.0, || global.points(&logits))?;
    for level in (1..model.levels() - 1).rev() {
        let up = model.upsampler().upsample(&points, level)?;
        let n = up.dim(0)?;
        points = timed(
            &format!("lite: local stage, level {level}, {n} vertices"),
            0.0017 * n as f64,
            || model.local().refine(&features, &projections, &up, level),
        )?;
    }
    timed("lite: whole reconstruction, 8 views", 9.4, || {
        model.reconstruct(&inputs, &projections)
    })?;
    Ok(())
}
