//! Parity with the published reference implementation, along the fixture's
//! test ladder: each component on its stored input, against the stored
//! float32 outputs, within the fixture's own tolerances (never loosened).

mod common;

use anyhow::Result;
use candle_core::{Device, Tensor};
use tofu_rig::reference::parity::{ParityCheck, ParityFixture};

/// Every check within its fixture tolerance (the message names output and scope).
fn assert_all_within_tolerance(checks: &[ParityCheck]) {
    for check in checks {
        assert!(
            check.passed(),
            "{} ({}): max |Δ| {:.3e} > tolerance {:.1e}",
            check.output,
            check.scope,
            check.max_abs_error,
            check.tolerance
        );
    }
}

#[test]
fn preprocessing_and_feature_nets_match_the_reference() -> Result<()> {
    let fixture = ParityFixture::open(&common::parity_fixture_dir(), &Device::Cpu)?;
    let checks = fixture.check_inputs_and_features()?;
    assert_eq!(checks.len(), 3);
    assert_all_within_tolerance(&checks);
    Ok(())
}

#[test]
fn recipe_weights_cover_both_checkpoints() -> Result<()> {
    let manifest = common::parity_fixture_dir().join("weights_manifest.json");
    let sparse = tofu_rig::reference::fixture::fixture_weights(&manifest, "sparse", &Device::Cpu)?;
    let dense = tofu_rig::reference::fixture::fixture_weights(&manifest, "dense", &Device::Cpu)?;
    // Every float32 entry of the reference checkpoints' key lists, except the
    // dense model's mesh-resampler buffers (they come from the hierarchy).
    let float_keys = |file: &str| -> Result<usize> {
        let keys = std::fs::read_to_string(common::repo_root().join("../shared/spec").join(file))?;
        Ok(keys
            .lines()
            .filter(|l| l.ends_with("float32") && !l.contains(".mr."))
            .count())
    };
    assert_eq!(sparse.len(), float_keys("reference-keys-global.txt")?);
    assert_eq!(dense.len(), float_keys("reference-keys-dense.txt")?);
    Ok(())
}

#[test]
fn global_stage_matches_the_reference() -> Result<()> {
    let fixture = ParityFixture::open(&common::parity_fixture_dir(), &Device::Cpu)?;
    let (checks, _) = fixture.check_global_stage()?;
    let outputs: Vec<&str> = checks.iter().map(|c| c.output.as_str()).collect();
    assert_eq!(
        outputs,
        [
            "vol_global",
            "logits_global_ch0",
            "logits_global_ch340",
            "logits_global_ch0",
            "logits_global_ch340",
            "pts_global"
        ]
    );
    assert_all_within_tolerance(&checks);
    Ok(())
}

/// Steps 7–9: the dense stage from the stored global points, under its own
/// tighter tolerances: every refined level and the final mesh.
#[test]
fn dense_stage_matches_the_reference() -> Result<()> {
    use tofu_rig::reference::parity::DENSE_SCOPE;
    let fixture = ParityFixture::open(&common::parity_fixture_dir(), &Device::Cpu)?;
    let checks = fixture.check_dense_stage(&fixture.output("pts_global")?.clone(), DENSE_SCOPE)?;
    for level in ["up_l2", "pts_l2", "up_l1", "pts_l1", "pts_l0"] {
        assert!(checks.iter().any(|c| c.output == level), "{level} checked");
    }
    assert_all_within_tolerance(&checks);
    Ok(())
}

/// Step 10, through the product path: the fixture's weights and hierarchy
/// written as a model bundle, loaded back, and run end to end from the
/// images; the global points and every level match the reference.
#[test]
fn reference_bundle_reconstructs_the_reference_meshes() -> Result<()> {
    use tofu_rig::model::bundle::ModelBundle;
    use tofu_rig::model::tofu::Tofu;
    let fixture = ParityFixture::open(&common::parity_fixture_dir(), &Device::Cpu)?;
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("reference.safetensors");
    fixture.bundle()?.save(&path)?;
    let bundle = ModelBundle::load(&path, &Device::Cpu)?;
    // On the CPU's packed kernels, and on the device-generic path that
    // candle's CUDA backend runs (tensor operations throughout; its one
    // gather, the convolution columns, has its own parity test in
    // `model::volume`).
    for model in [
        Tofu::new(&bundle, &Device::Cpu)?,
        Tofu::new(&bundle, &Device::Cpu)?.with_packed_networks(false)?,
    ] {
        assert_reference_levels(
            &fixture,
            &model
                .reconstruct(&fixture.inputs()?, &fixture.projections()?)?
                .levels,
        )?;
    }
    Ok(())
}

fn assert_reference_levels(fixture: &ParityFixture, levels: &[Tensor]) -> Result<()> {
    assert_eq!(levels.len(), 4);
    for (level, name) in [
        (3, "pts_global"),
        (2, "pts_l2"),
        (1, "pts_l1"),
        (0, "pts_l0"),
    ] {
        let check = fixture.check(name, "end_to_end", &levels[level])?;
        assert!(
            check.passed(),
            "{name}: max |Δ| {:.3e} > tolerance {:.1e}",
            check.max_abs_error,
            check.tolerance
        );
    }
    Ok(())
}
