//! `parity` and `convert-reference`: this port against the reference
//! implementation's fixtures and its released checkpoints.

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::device::ComputeDevice;

#[derive(Args)]
pub struct ParityArgs {
    /// Fixture folder (cameras.json, views, weights_manifest.json, outputs.safetensors, parity_report.json).
    dir: PathBuf,
    /// Check this reference-architecture bundle's weights and hierarchy
    /// (e.g. from `tofu convert-reference`) instead of the fixture's recipe.
    #[arg(long)]
    bundle: Option<PathBuf>,
    /// Where the port runs: cpu, or cuda / cuda:N in a build with `--features cuda`.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
}

#[derive(Args)]
pub struct ConvertReferenceArgs {
    /// Global model checkpoint (torch zip archive).
    #[arg(long, default_value = "sparse_model.pth.tar")]
    sparse: PathBuf,
    /// Dense model checkpoint (torch zip archive).
    #[arg(long, default_value = "dense_model.pth.tar")]
    dense: PathBuf,
    /// Mesh hierarchy pickle.
    #[arg(long, default_value = "resampling_matrices_with_normals.pkl")]
    resampling: PathBuf,
    /// Bundle to write.
    #[arg(long, default_value = "models/tofu-reference.safetensors")]
    out: PathBuf,
}

pub fn convert_reference(args: ConvertReferenceArgs) -> anyhow::Result<()> {
    use tofu_rig::reference::convert::{ReferenceFiles, convert};

    let conversion = convert(&ReferenceFiles {
        sparse_model: args.sparse.clone(),
        dense_model: args.dense.clone(),
        resampling: args.resampling.clone(),
    })?;
    for (path, state) in [
        (&args.sparse, &conversion.global),
        (&args.dense, &conversion.dense),
    ] {
        println!(
            "{}: {} tensors, {} sparse buffers, {} integer entries skipped",
            path.display(),
            state.tensors.len(),
            state.sparse.len(),
            state.skipped.len()
        );
    }
    let counts: Vec<String> = conversion
        .bundle
        .hierarchy
        .levels
        .iter()
        .map(|l| l.vertex_count.to_string())
        .collect();
    println!(
        "{}: levels of {} vertices; upsampling matrices from {}",
        args.resampling.display(),
        counts.join(", "),
        if conversion.upsampling_from_checkpoint {
            "the dense checkpoint's densify_net.mr.U_* buffers"
        } else {
            "the pickle"
        }
    );
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    conversion.bundle.save(&args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

pub fn parity(args: ParityArgs) -> anyhow::Result<()> {
    use tofu_rig::reference::parity::ParityFixture;

    let device = args.device.open()?;
    println!("device: {}", args.device);
    let mut fixture = ParityFixture::open(&args.dir, &device)?;
    if let Some(path) = &args.bundle {
        fixture = fixture.with_bundle(ModelBundle::load(path, &device)?);
    }
    let checks = fixture.check_all()?;
    println!(
        "{:<24} {:<36} {:>12} {:>10}  result",
        "output", "scope", "max |Δ|", "tolerance"
    );
    for check in &checks {
        let verdict = if check.passed() { "ok" } else { "OVER" };
        println!(
            "{:<24} {:<36} {:>12.3e} {:>10.1e}  {verdict}",
            check.output, check.scope, check.max_abs_error, check.tolerance
        );
    }
    let over = checks.iter().filter(|c| !c.passed()).count();
    println!("{} outputs checked, {over} over tolerance", checks.len());
    if over > 0 {
        bail!("{over} outputs over tolerance");
    }
    Ok(())
}
