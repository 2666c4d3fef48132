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
//! - the CPU inference kernels of the V2V networks (`model/kernels.rs`)
//!   against candle's path on the lite model's layers, and both as a
//!   fraction of a large matrix product on this machine (the roofline).
//!
//! The model stages run twice: on the packed kernels (what `tofu` runs on
//! the CPU) and on candle's path.
//!
//! `cargo bench --bench model` (`-- lite`: the lite model only,
//! `-- finest`: its sweep and fit only, each the fastest of 5 runs,
//! `-- reference`: the reference architecture only, `-- kernels`: the
//! kernels only; `-- --device cuda` runs the model stages on a GPU in a
//! build with `--features cuda`, docs/gpu.md; `tofu bench-model` runs the
//! same stages where there is no build tree).

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{Device, Tensor};
use tofu_rig::eval::speed::{Work, blank_set, reference_set, stage_times};
use tofu_rig::model::device::ComputeDevice;
use tofu_rig::model::tofu::Tofu;

/// The repository.
fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs `f` on the CPU `runs` times and prints the fastest and slowest
/// (this VM's timings drift by ±20 % between runs; the fastest is the
/// work, the spread the noise).
fn timed<T>(
    what: &str,
    runs: usize,
    f: impl Fn() -> candle_core::Result<T>,
) -> candle_core::Result<T> {
    let mut times = Vec::with_capacity(runs);
    let mut out = None;
    for _ in 0..runs.max(1) {
        let started = Instant::now();
        out = Some(f()?);
        times.push(started.elapsed().as_secs_f64());
    }
    let fastest = times.iter().copied().fold(f64::INFINITY, f64::min);
    let slowest = times.iter().copied().fold(0.0, f64::max);
    match times.len() {
        1 => println!("{what}: {fastest:.3} s"),
        n => println!("{what}: {fastest:.3} s (fastest of {n}; slowest {slowest:.3} s)"),
    }
    Ok(out.expect("at least one run"))
}

/// Runs of each classical step of [`finest_steps`].
const FINEST_RUNS: usize = 5;

/// Prints every stage of one reconstruction (`tofu_rig::eval::speed`).
fn stages(
    label: &str,
    model: &Tofu,
    inputs: &Tensor,
    projections: &Tensor,
    work: &Work,
) -> anyhow::Result<()> {
    for time in stage_times(model, inputs, projections, work)? {
        println!("{label}: {time}");
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let device = match args.iter().position(|a| a == "--device") {
        Some(i) => args
            .get(i + 1)
            .map(String::as_str)
            .unwrap_or_default()
            .parse::<ComputeDevice>()?
            .open()?,
        None => Device::Cpu,
    };
    println!(
        "model benchmark: {device:?}, {} CPU threads",
        candle_core::utils::get_num_threads()
    );
    let only: Vec<&String> = args
        .iter()
        .filter(|a| ["lite", "finest", "reference", "kernels"].contains(&a.as_str()))
        .collect();
    let runs = |name: &str| only.is_empty() || only.iter().any(|a| *a == name);
    if runs("kernels") && device.is_cpu() {
        kernels::run()?;
    }
    if runs("reference") {
        reference(&device)?;
    }
    if runs("lite") {
        lite(&device)?;
    } else if runs("finest") && device.is_cpu() {
        let bundle = tofu_rig::model::bundle::ModelBundle::load(
            &root().join("models/tofu-lite.safetensors"),
            &device,
        )?;
        let rig = tofu_rig::rig::Rig::load(&root().join("rig-config/synthetic-8cam.toml"))?;
        finest_steps(&bundle, &rig, &device)?;
    }
    Ok(())
}

/// The reference architecture on 15 views, on the packed kernels and on
/// candle's path.
fn reference(device: &Device) -> anyhow::Result<()> {
    let fixture = root().join("../shared/fixtures/tofu-reference-parity");
    let (model, inputs, projections) = reference_set(&fixture, device)?;
    stages("reference", &model, &inputs, &projections, &Work::REFERENCE)?;
    if device.is_cpu() {
        let candle_path = model.with_packed_networks(false)?;
        stages(
            "reference, candle path",
            &candle_path,
            &inputs,
            &projections,
            &Work::REFERENCE,
        )?;
    }
    Ok(())
}

/// The lite model's stages on one 8-view frame set (image content does not
/// change the work), then its sweep and fit.
fn lite(device: &Device) -> anyhow::Result<()> {
    use tofu_rig::model::bundle::ModelBundle;
    let root = root();
    let bundle = ModelBundle::load(&root.join("models/tofu-lite.safetensors"), device)?;
    let rig = tofu_rig::rig::Rig::load(&root.join("rig-config/synthetic-8cam.toml"))?;
    let model = Tofu::new(&bundle, device)?;
    let started = Instant::now();
    let (inputs, projections) = blank_set(&bundle, &rig, device)?;
    println!(
        "lite: decode-free input preparation, 8 views: {:.3} s",
        started.elapsed().as_secs_f64()
    );
    stages("lite", &model, &inputs, &projections, &Work::LITE)?;
    if !device.is_cpu() {
        return Ok(()); // the sweep and fit run on the CPU: measured there
    }
    let candle_path = model.with_packed_networks(false)?;
    stages(
        "lite, candle path",
        &candle_path,
        &inputs,
        &projections,
        &Work::LITE,
    )?;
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
    let face_model =
        tofu_rig::synth::FaceModel::load(&root().join("../shared/facemodel/ict-facekit"))?;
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
    let finest =
        tofu_rig::model::tensor_points(&model.reconstruct(&inputs, &projections)?.levels[0])?;
    let faces = &bundle.hierarchy.levels[0].faces;
    let swept = timed(
        &format!(
            "lite: surface sweep, {} rounds, with its minimum depths (rendered views)",
            sweep.rounds
        ),
        FINEST_RUNS,
        || sweep.sweep(&inputs, &projections, &finest, faces),
    )?;
    let (Some(settings), Some(prior)) = (bundle.config.surface_fit, &bundle.surface_prior) else {
        println!("lite: no surface fit in the bundle");
        return Ok(());
    };
    let fit =
        FinestFit::new(settings, prior.clone(), &bundle.hierarchy).map_err(anyhow::Error::msg)?;
    let (swept_points, depths) = (&swept.points, &swept.depths);
    let fitted = timed(
        &format!(
            "lite: surface fit, level {}, {} components, up to {} iterations",
            settings.level,
            prior.variances.len(),
            settings.iterations
        ),
        FINEST_RUNS,
        || fit.fit(swept_points, depths, 0, model.upsampler(), device),
    )?;
    let tracked_iterations = tofu_rig::model::config::TrackingSettings::default().fit_iterations;
    timed(
        &format!("lite: surface fit of a tracked set, up to {tracked_iterations} iterations"),
        FINEST_RUNS,
        || {
            fit.fit(
                swept_points,
                depths,
                tracked_iterations,
                model.upsampler(),
                device,
            )
        },
    )?;
    if let Some(resweep) = fit.resweep(&sweep) {
        timed(
            &format!("lite: resweep, {} rounds", resweep.rounds),
            FINEST_RUNS,
            || resweep.refine(&inputs, &projections, &fitted, faces),
        )?;
    }
    Ok(())
}

/// The V2V kernels layer by layer and as whole networks, against candle's
/// path and the machine's large-gemm rate.
mod kernels {
    use std::time::Instant;

    use candle_core::{DType, Device, Module, Tensor};
    use candle_nn::{VarBuilder, VarMap};
    use tofu_rig::model::kernels::{Epilogue, PackedConv, ROW_PAD, Volumes};
    use tofu_rig::model::layers::{Conv2d, Norm};
    use tofu_rig::model::v2v::{V2v, V2vConfig};
    use tofu_rig::model::volume::Conv3d;

    /// Best of `repeats` timings of `f`, seconds.
    fn best(repeats: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
        let mut best = f64::INFINITY;
        for _ in 0..repeats {
            let started = Instant::now();
            f()?;
            best = best.min(started.elapsed().as_secs_f64());
        }
        Ok(best)
    }

    fn random(shape: &[usize]) -> anyhow::Result<Tensor> {
        Ok(Tensor::randn(0f32, 1.0, shape, &Device::Cpu)?)
    }

    /// GMAC/s of a 2048³ f32 matrix product through candle (the gemm crate).
    fn roofline() -> anyhow::Result<f64> {
        let n = 2048;
        let (a, b) = (random(&[n, n])?, random(&[n, n])?);
        let seconds = best(3, || {
            a.matmul(&b)?;
            Ok(())
        })?;
        Ok((n * n * n) as f64 / seconds / 1e9)
    }

    pub fn run() -> anyhow::Result<()> {
        let peak = roofline()?;
        println!("kernels: large gemm (2048³ f32, candle/gemm): {peak:.1} GMAC/s");
        let report = |what: &str, gmac: f64, fast: f64, candle: f64| {
            println!(
                "kernels: {what}: {gmac:.3} GMAC; packed {:.4} s ({:.1} GMAC/s, {:.0} % of gemm), candle {:.4} s ({:.1} GMAC/s), {:.1}× faster",
                fast,
                gmac / fast,
                100.0 * gmac / fast / peak,
                candle,
                gmac / candle,
                candle / fast
            );
        };
        // One layer, packed against candle's path on the same input.
        let layer = |what: &str,
                     packed: &PackedConv,
                     input: &Volumes,
                     repeats,
                     candle: &dyn Fn() -> candle_core::Result<Tensor>|
         -> anyhow::Result<()> {
            let fast = best(repeats, || {
                packed.forward(input, Epilogue::Relu, ROW_PAD)?;
                Ok(())
            })?;
            let slow = best(repeats.min(3), || {
                candle()?.relu()?;
                Ok(())
            })?;
            report(what, packed.macs(input) as f64 / 1e9, fast, slow);
            Ok(())
        };
        let weights = |shape: &[usize], biased: bool| -> anyhow::Result<VarBuilder<'static>> {
            let mut tensors = std::collections::HashMap::new();
            tensors.insert("weight".to_string(), random(shape)?);
            if biased {
                tensors.insert("bias".to_string(), random(&shape[..1])?);
            }
            Ok(VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu))
        };
        // Single layers of the lite networks: (what, batch, dim, in, out, kernel).
        for (what, batch, dim, cin, cout, k) in [
            ("global 3³ conv 8→8 on 32³", 1, 32, 8, 8, 3),
            ("global 3³ conv 16→16 on 16³", 1, 16, 16, 16, 3),
            ("global 1³ conv 8→341 on 32³", 1, 32, 8, 341, 1),
            ("local 3³ conv 24→8 on 256 × 4³", 256, 4, 24, 8, 3),
            ("local 3³ conv 8→8 on 256 × 4³", 256, 4, 8, 8, 3),
            ("local 3³ conv 16→16 on 256 × 2³", 256, 2, 16, 16, 3),
        ] {
            let conv = Conv3d::new(cin, cout, k, weights(&[cout, cin, k, k, k], true)?)?;
            let xs = random(&[batch, cin, dim, dim, dim])?;
            let input = Volumes::from_tensor(&xs, ROW_PAD)?;
            layer(what, &conv.packed(&Norm::none())?, &input, 5, &|| {
                conv.forward(&xs)
            })?;
        }
        // Layers of the reference trunk (ResNet-34) on 15 views of 512×376:
        // (what, height, width, in, out, kernel, stride).
        for (what, h, w, cin, cout, k, stride) in [
            (
                "trunk stem 7×7 3→64 /2 on 15 × 376×512",
                376,
                512,
                3,
                64,
                7,
                2,
            ),
            ("trunk 3×3 64→64 on 15 × 94×128", 94, 128, 64, 64, 3, 1),
            ("trunk 3×3 128→128 on 15 × 47×64", 47, 64, 128, 128, 3, 1),
            ("trunk 3×3 256→256 on 15 × 24×32", 24, 32, 256, 256, 3, 1),
            ("trunk 3×3 512→512 on 15 × 12×16", 12, 16, 512, 512, 3, 1),
        ] {
            let vb = weights(&[cout, cin, k, k], false)?;
            let conv = Conv2d::new(cin, cout, k, stride, k / 2, false, vb)?;
            let xs = random(&[15, cin, h, w])?;
            let input = Volumes::from_tensor(&xs.unsqueeze(2)?, ROW_PAD.max(k / 2))?;
            layer(what, &conv.packed(&Norm::none())?, &input, 3, &|| {
                conv.forward(&xs)
            })?;
        }
        // Whole networks (layout changes in and out included).
        for (what, config, batch, dim, gmac) in [
            (
                "lite global V2V, 32³",
                V2vConfig::lite_global(341),
                1,
                32,
                1.03,
            ),
            (
                "lite local V2V, 256 × 4³",
                V2vConfig::lite_local(),
                256,
                4,
                0.0017 * 256.0,
            ),
        ] {
            let varmap = VarMap::new();
            let net = V2v::new(
                &config,
                VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
            )?;
            let packed = net.packed_for_cpu()?;
            let xs = random(&[batch, config.in_channels, dim, dim, dim])?;
            let fast = best(3, || {
                packed.forward(&xs)?;
                Ok(())
            })?;
            let candle = best(3, || {
                net.forward(&xs)?;
                Ok(())
            })?;
            report(what, gmac, fast, candle);
        }
        Ok(())
    }
}
