//! Model bundles: a round trip of configuration and hierarchy, and clear
//! errors for missing or mis-shaped parts.

mod common;

use std::collections::HashMap;

use anyhow::Result;
use candle_core::{Device, Tensor};
use tofu_rig::mesh::hierarchy::MeshHierarchy;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::config::{DenseColour, ModelConfig};
use tofu_rig::model::tofu::Tofu;

/// The shipped bundle's sweep settings.
fn shipped_sweep() -> tofu_rig::model::config::SurfaceSweep {
    tofu_rig::model::config::SurfaceSweep {
        half_range: 0.4,
        steps_per_side: 6,
        rounds: 6,
        pooling_passes: 1,
        min_facing: 0.7,
        patch_spacing: 0.3,
    }
}

fn hierarchy() -> Result<MeshHierarchy> {
    Ok(MeshHierarchy::load(
        &common::parity_fixture_dir().join("hierarchy.safetensors"),
    )?)
}

#[test]
fn config_and_hierarchy_round_trip() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("b.safetensors");
    let weight = Tensor::new(&[1f32, 2.0, 3.0], &Device::Cpu)?;
    let bundle = ModelBundle {
        config: ModelConfig::reference(),
        global: HashMap::from([("a.weight".to_string(), weight.clone())]),
        dense: HashMap::new(),
        hierarchy: hierarchy()?,
        shape_prior: None,
        surface_prior: None,
    };
    bundle.save(&path)?;
    let back = ModelBundle::load(&path, &Device::Cpu)?;
    assert_eq!(back.config, bundle.config);
    assert_eq!(back.hierarchy, bundle.hierarchy);
    assert_eq!(
        back.global["a.weight"].to_vec1::<f32>()?,
        vec![1.0, 2.0, 3.0]
    );
    Ok(())
}

#[test]
fn dense_colour_reads_names_and_the_first_colour_models_flag() -> Result<()> {
    // Bundles of the first colour models stored `"dense_colour": true`.
    let mut json = serde_json::to_value(ModelConfig::lite_with_dense_colour(
        341,
        DenseColour::Contrast,
    ))?;
    assert_eq!(json["dense_colour"], "contrast");
    for (stored, read) in [
        (serde_json::json!(true), DenseColour::Raw),
        (serde_json::json!(false), DenseColour::None),
        (serde_json::json!("raw"), DenseColour::Raw),
        (serde_json::json!("contrast"), DenseColour::Contrast),
    ] {
        json["dense_colour"] = stored;
        let config: ModelConfig = serde_json::from_value(json.clone())?;
        assert_eq!(config.dense_colour, read);
    }
    json["dense_colour"] = serde_json::json!("sepia");
    assert!(serde_json::from_value::<ModelConfig>(json).is_err());
    Ok(())
}

#[test]
fn missing_weights_name_the_tensor() -> Result<()> {
    let bundle = ModelBundle {
        config: ModelConfig::reference(),
        global: HashMap::new(),
        dense: HashMap::new(),
        hierarchy: hierarchy()?,
        shape_prior: None,
        surface_prior: None,
    };
    let message = Tofu::new(&bundle, &Device::Cpu)
        .err()
        .expect("no weights")
        .to_string();
    assert!(
        message.contains(
            "cannot find tensor sparse_point_net.global_net.front_layers.0.block.0.weight"
        ),
        "{message}"
    );
    Ok(())
}

#[test]
fn mis_shaped_weight_names_the_tensor_and_shapes() -> Result<()> {
    let mut global = HashMap::new();
    let name = "sparse_point_net.global_net.front_layers.0.block.0.weight";
    global.insert(
        name.to_string(),
        Tensor::zeros((16, 16, 5, 5, 5), candle_core::DType::F32, &Device::Cpu)?,
    );
    let bundle = ModelBundle {
        config: ModelConfig::reference(),
        global,
        dense: HashMap::new(),
        hierarchy: hierarchy()?,
        shape_prior: None,
        surface_prior: None,
    };
    let message = Tofu::new(&bundle, &Device::Cpu)
        .err()
        .expect("wrong shape")
        .to_string();
    assert!(
        message.contains(name) && message.contains("shape"),
        "{message}"
    );
    Ok(())
}

#[test]
fn a_file_that_is_not_a_bundle_is_a_clear_error() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("plain.safetensors");
    // A valid safetensors file without the bundle's configuration.
    candle_core::safetensors::save(
        &HashMap::from([("x".to_string(), Tensor::new(&[0f32], &Device::Cpu)?)]),
        &path,
    )?;
    let message = ModelBundle::load(&path, &Device::Cpu)
        .expect_err("not a bundle")
        .to_string();
    assert!(
        message.contains("plain.safetensors") && message.contains("no `tofu_rig.config` metadata"),
        "{message}"
    );
    let missing = ModelBundle::load(&dir.path().join("absent.safetensors"), &Device::Cpu)
        .expect_err("absent")
        .to_string();
    assert!(
        missing.contains("absent.safetensors: cannot read"),
        "{missing}"
    );
    Ok(())
}

#[test]
fn a_hierarchy_that_does_not_fit_the_global_net_is_refused() -> Result<()> {
    let mut config = ModelConfig::reference();
    config.global_v2v.out_channels = 100;
    let bundle = ModelBundle {
        config,
        global: HashMap::new(),
        dense: HashMap::new(),
        hierarchy: hierarchy()?,
        shape_prior: None,
        surface_prior: None,
    };
    let message = Tofu::new(&bundle, &Device::Cpu)
        .err()
        .expect("mismatch")
        .to_string();
    assert!(
        message.contains("341 vertices") && message.contains("predicts 100 points"),
        "{message}"
    );
    Ok(())
}

#[test]
fn shape_prior_round_trips_and_must_match_the_coarsest_level() -> Result<()> {
    use nalgebra::Point3;
    use tofu_rig::model::config::SurfaceSweep;
    use tofu_rig::model::refine::shape_prior::ShapePrior;
    let dir = tempfile::tempdir()?;
    let hierarchy = hierarchy()?;
    let coarsest = hierarchy.levels.last().map_or(0, |l| l.vertex_count);
    let shapes = |n: usize| -> Vec<Vec<Point3<f32>>> {
        (0..6)
            .map(|s| {
                (0..n)
                    .map(|i| Point3::new(i as f32, (i * s) as f32 * 0.01, (s * s) as f32 * 0.1))
                    .collect()
            })
            .collect()
    };
    let mut bundle = ModelBundle {
        config: ModelConfig::reference(),
        global: HashMap::new(),
        dense: HashMap::new(),
        hierarchy,
        shape_prior: Some(ShapePrior::from_shapes(&shapes(coarsest), 3, 0.5)),
        surface_prior: None,
    };
    bundle.config.global_rotations = 4;
    bundle.config.surface_sweep = Some(shipped_sweep());
    let path = dir.path().join("prior.safetensors");
    bundle.save(&path)?;
    let back = ModelBundle::load(&path, &Device::Cpu)?;
    assert_eq!(back.shape_prior, bundle.shape_prior);
    assert_eq!(back.config.global_rotations, 4);
    assert_eq!(back.config.surface_sweep, bundle.config.surface_sweep);

    let mut unusable = bundle.clone();
    unusable.config.surface_sweep = Some(SurfaceSweep {
        steps_per_side: 0,
        ..bundle.config.surface_sweep.unwrap()
    });
    let zero_steps = dir.path().join("zero-steps.safetensors");
    unusable.save(&zero_steps)?;
    let error = ModelBundle::load(&zero_steps, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("zero-steps.safetensors") && error.contains("steps_per_side"),
        "{error}"
    );

    bundle.shape_prior = Some(ShapePrior::from_shapes(&shapes(coarsest + 1), 3, 0.5));
    let wrong = dir.path().join("wrong.safetensors");
    bundle.save(&wrong)?;
    let error = ModelBundle::load(&wrong, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("wrong.safetensors") && error.contains("shape_prior.mean"),
        "{error}"
    );
    Ok(())
}

#[test]
fn bundles_without_grid_rotations_or_a_sweep_use_one_grid_and_no_sweep() -> Result<()> {
    let mut json = serde_json::to_value(ModelConfig::lite(341))?;
    if let Some(fields) = json.as_object_mut() {
        fields.remove("global_rotations");
        fields.remove("surface_sweep");
        fields.remove("surface_fit");
    }
    let config: ModelConfig = serde_json::from_value(json)?;
    assert_eq!(config.global_rotations, 1);
    assert_eq!(config.surface_sweep, None);
    assert_eq!(config.surface_fit, None);
    Ok(())
}

#[test]
fn surface_fit_round_trips_and_needs_its_prior_level_and_sweep() -> Result<()> {
    use nalgebra::Point3;
    use tofu_rig::model::config::{DepthWeighting, SurfaceDetail, SurfaceFit};
    use tofu_rig::model::refine::shape_prior::ShapePrior;
    let dir = tempfile::tempdir()?;
    // The shipped hierarchy: its levels are nested (template indices).
    let hierarchy = ModelBundle::load(
        &common::repo_root().join("models/tofu-lite.safetensors"),
        &Device::Cpu,
    )?
    .hierarchy;
    let level_points = hierarchy.levels[1].vertex_count;
    let prior = |n: usize| {
        let shapes: Vec<Vec<Point3<f32>>> = (0..6)
            .map(|s| {
                (0..n)
                    .map(|i| Point3::new(i as f32, (i * s) as f32 * 0.01, (s * s) as f32 * 0.1))
                    .collect()
            })
            .collect();
        ShapePrior::from_shapes(&shapes, 3, 0.0025)
    };
    let mut bundle = ModelBundle {
        config: ModelConfig::reference(),
        global: HashMap::new(),
        dense: HashMap::new(),
        hierarchy,
        shape_prior: None,
        surface_prior: Some(prior(level_points)),
    };
    bundle.config.surface_sweep = Some(shipped_sweep());
    bundle.config.surface_fit = Some(SurfaceFit {
        level: 1,
        outlier_sigmas: Some(2.0),
        iterations: 20,
        refit_iterations: 8,
        depth_weighting: Some(DepthWeighting {
            zero_at: 0.5,
            full_at: 0.8,
        }),
        resweep_rounds: 1,
        point_weight: 1.0,
    });
    let refused = |bundle: &ModelBundle, name: &str| -> Result<String> {
        let path = dir.path().join(name);
        bundle.save(&path)?;
        let error = ModelBundle::load(&path, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(error.contains(name), "{error}");
        Ok(error)
    };
    let path = dir.path().join("fit.safetensors");
    bundle.save(&path)?;
    let back = ModelBundle::load(&path, &Device::Cpu)?;
    assert_eq!(back.config.surface_fit, bundle.config.surface_fit);
    assert_eq!(back.surface_prior, bundle.surface_prior);
    let bytes = std::fs::read(&path)?;
    let stored = safetensors::SafeTensors::deserialize(&bytes)?;
    assert_eq!(
        stored.tensor("surface_prior.basis")?.dtype(),
        safetensors::Dtype::F16,
        "the prior's basis is kept at half the size"
    );

    let mut no_sweep = bundle.clone();
    no_sweep.config.surface_sweep = None;
    let error = refused(&no_sweep, "no-sweep.safetensors")?;
    assert!(error.contains("surface_sweep"), "{error}");

    let mut no_prior = bundle.clone();
    no_prior.surface_prior = None;
    let error = refused(&no_prior, "no-prior.safetensors")?;
    assert!(error.contains("surface_prior"), "{error}");

    let mut wrong_level = bundle.clone();
    wrong_level.surface_prior = Some(prior(level_points + 1));
    let error = refused(&wrong_level, "wrong-level.safetensors")?;
    assert!(error.contains("surface_prior.mean"), "{error}");

    let mut finest = bundle.clone();
    finest.config.surface_fit = Some(SurfaceFit {
        level: 0,
        ..bundle.config.surface_fit.unwrap()
    });
    let error = refused(&finest, "finest.safetensors")?;
    assert!(
        error.contains("surface_fit") && error.contains("level"),
        "{error}"
    );

    let mut backwards = bundle.clone();
    backwards.config.surface_fit = Some(SurfaceFit {
        depth_weighting: Some(DepthWeighting {
            zero_at: 0.8,
            full_at: 0.5,
        }),
        ..bundle.config.surface_fit.unwrap()
    });
    let error = refused(&backwards, "backwards.safetensors")?;
    assert!(error.contains("depth_weighting"), "{error}");

    let mut backwards_offset = bundle.clone();
    backwards_offset.config.surface_detail = Some(SurfaceDetail {
        smoothness: 1.0,
        depth_weighting: DepthWeighting {
            zero_at: 0.5,
            full_at: 0.8,
        },
        max_offset: -1.0,
    });
    let error = refused(&backwards_offset, "negative-offset.safetensors")?;
    assert!(
        error.contains("surface_detail") && error.contains("max_offset"),
        "{error}"
    );
    Ok(())
}

#[test]
fn non_finite_weights_are_refused_on_load_naming_the_tensor() -> Result<()> {
    let shipped = common::repo_root().join("models/tofu-lite.safetensors");
    let mut bundle = ModelBundle::load(&shipped, &Device::Cpu)?;
    let name = bundle.global.keys().min().expect("weights").clone();
    let tensor = &bundle.global[&name];
    let mut values = tensor.flatten_all()?.to_vec1::<f32>()?;
    let middle = values.len() / 2;
    values[middle] = f32::NAN;
    let poisoned = Tensor::from_vec(values, tensor.dims(), &Device::Cpu)?;
    bundle.global.insert(name.clone(), poisoned);
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("nan.safetensors");
    bundle.save(&path)?;
    let message = ModelBundle::load(&path, &Device::Cpu)
        .err()
        .expect("NaN weights refused")
        .to_string();
    assert!(
        message.contains(&format!("`global.{name}`")) && message.contains("non-finite"),
        "{message}"
    );
    assert!(message.contains("nan.safetensors"), "{message}");
    Ok(())
}

#[test]
fn configure_sets_the_frame_by_frame_stages_and_refuses_levels_the_bundle_lacks() -> Result<()> {
    let shipped = common::repo_root().join("models/tofu-lite.safetensors");
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("configured.safetensors");
    let configure = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_tofu"))
            .arg("configure")
            .arg("--model")
            .arg(&shipped)
            .arg("--out")
            .arg(&out)
            .args(args)
            .output()
    };
    let done = configure(&[
        "--local-levels",
        "0",
        "--global-grids",
        "2",
        "--sweep-rounds",
        "3",
        "--surface-fit-point-weight",
        "0.5",
    ])?;
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let config = ModelBundle::load(&out, &Device::Cpu)?.config;
    assert_eq!(config.local_levels, Some(0));
    assert_eq!(config.global_rotations, 2);
    assert_eq!(config.surface_sweep.map(|s| s.rounds), Some(3));
    assert_eq!(config.surface_fit.map(|f| f.point_weight), Some(0.5));
    for refused in [
        ["--local-levels", "3"],
        ["--sweep-rounds", "0"],
        ["--surface-fit-point-weight", "0"],
    ] {
        let done = configure(&refused)?;
        let error = String::from_utf8_lossy(&done.stderr);
        assert!(!done.status.success(), "{refused:?} accepted");
        assert!(error.contains(refused[0]), "{refused:?}: {error}");
    }
    Ok(())
}
