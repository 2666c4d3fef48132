//! Per-stage time and GMAC/s of the reference architecture on this CPU, with
//! the reference-parity fixture's recipe weights (4 views of 512×376):
//! feature net, global V2V (15.98 GMAC), local V2V (249.33 MMAC per vertex).
//!
//! `cargo bench --bench model`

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
    Ok(())
}
