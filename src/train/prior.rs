//! Building and choosing the coarsest level's shape prior for a trained
//! model: principal components of training-range shapes (no rendering), and
//! the number of components, noise variance and global grid rotations that
//! give the lowest coarsest-level error on rendered validation frame sets
//! whose subjects neither the networks nor the evaluation ever see.

use anyhow::{Context, Result, bail};
use candle_core::Device;
use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use std::path::Path;

use super::data::TRAINING_SEED_BASE;
use super::validation::ValidationSet;
use crate::model::bundle::ModelBundle;
use crate::model::refine::shape_prior::ShapePrior;
use crate::model::tensor_points;
use crate::model::tofu::{Tofu, fixed_rotations};
use crate::report::RunInfo;
use crate::rig::Rig;
use crate::synth::sample::{sample_expression, sample_identity};
use crate::synth::{FaceModel, FaceParams};

/// What the search builds and tries.
#[derive(Debug, Clone)]
pub struct PriorSettings {
    /// Training-range identities whose shapes build the prior.
    pub subjects: usize,
    /// Random expressions per identity.
    pub expressions: usize,
    /// Component counts to try.
    pub components: Vec<usize>,
    /// Noise variances to try, model units² per coordinate.
    pub noise_variances: Vec<f32>,
    /// Global grid counts to try (1 = unrotated only).
    pub rotations: Vec<usize>,
    /// Where the trials are measured.
    pub validation: ValidationSet,
}

/// One tried setting and its coarsest-level v2v error on the validation set.
#[derive(Debug, Clone)]
pub struct PriorTrial {
    /// Global grids averaged.
    pub rotations: usize,
    /// Components and noise variance; `None` = no prior.
    pub prior: Option<(usize, f32)>,
    /// Median, mm.
    pub median_mm: f64,
    /// Mean, mm.
    pub mean_mm: f64,
}

/// The search's outcome: every trial and the bundle with the best one.
pub struct PriorSelection {
    /// Every setting tried, in order.
    pub trials: Vec<PriorTrial>,
    /// Index of the chosen trial (lowest median).
    pub chosen: usize,
    /// The input bundle with the chosen rotations and prior.
    pub bundle: ModelBundle,
}

/// Coarsest-level shapes (head frame, model units) of `subjects` training
/// identities with `expressions` random expressions each.
pub fn training_shapes(
    model: &FaceModel,
    coarsest_ids: &[u32],
    subjects: usize,
    expressions: usize,
    metres_per_unit: f64,
) -> Vec<Vec<Point3<f32>>> {
    let unit = (1.0 / metres_per_unit) as f32;
    let mut shapes = Vec::with_capacity(subjects * expressions);
    for s in 0..subjects as u64 {
        // The subject's identity, as `Subject::sample` draws it.
        let mut rng = ChaCha8Rng::seed_from_u64(TRAINING_SEED_BASE + s);
        let identity = sample_identity(&mut rng);
        for _ in 0..expressions {
            let params = FaceParams {
                identity: identity.clone(),
                expression: sample_expression(model, &mut rng),
                ..FaceParams::neutral()
            };
            let head = model.shape(&params);
            shapes.push(
                coarsest_ids
                    .iter()
                    .map(|&i| Point3::from(head[i as usize] * unit))
                    .collect(),
            );
        }
    }
    shapes
}

/// Tries every combination of `settings` on `bundle` and returns the best.
pub fn select_shape_prior(
    model: &FaceModel,
    rig: &Rig,
    bundle: &ModelBundle,
    settings: &PriorSettings,
    mut progress: impl FnMut(&str),
) -> Result<PriorSelection> {
    let device = Device::Cpu;
    let coarsest = bundle.hierarchy.levels.len() - 1;
    let ids = bundle.hierarchy.levels[coarsest]
        .template_ids
        .as_ref()
        .context("the bundle's coarsest level has no template indices")?;
    let max_components = settings.components.iter().copied().max().unwrap_or(0);
    if max_components == 0 || settings.rotations.iter().any(|&r| r == 0) {
        bail!("at least one component and one grid per trial");
    }
    let config = &bundle.config;
    progress("building the prior from training shapes");
    let shapes = training_shapes(
        model,
        ids,
        settings.subjects,
        settings.expressions,
        config.metres_per_unit,
    );
    let full = ShapePrior::from_shapes(&shapes, max_components, 1.0);
    let mut plain = bundle.clone();
    plain.shape_prior = None;
    plain.config.global_rotations = 1;
    let tofu = Tofu::for_rig(&plain, rig, &device)?;
    let most_grids = settings.rotations.iter().copied().max().unwrap_or(1);
    let rotations = fixed_rotations(most_grids - 1, &device)?;
    let candidates: Vec<(usize, Option<(usize, f32)>)> = settings
        .rotations
        .iter()
        .flat_map(|&r| {
            std::iter::once((r, None)).chain(settings.components.iter().flat_map(move |&k| {
                settings
                    .noise_variances
                    .iter()
                    .map(move |&n| (r, Some((k, n))))
            }))
        })
        .collect();
    let priors: Vec<Option<ShapePrior>> = candidates
        .iter()
        .map(|(_, p)| p.map(|(k, n)| full.truncated(k, n)))
        .collect();
    let mut errors = vec![Vec::new(); candidates.len()];
    let validation = &settings.validation;
    for (frame, set) in validation.frames(model, rig, config, &device).enumerate() {
        progress(&format!(
            "validation frame set {}/{}",
            frame + 1,
            validation.frames
        ));
        let set = set?;
        let (sample, projections) = (&set.sample, &set.projections);
        let (features, _) = tofu.features(&set.inputs)?;
        let maps = tofu.global().cpu_maps(&features, projections)?;
        let mut runs = vec![tensor_points(&tofu.global().predict_with(
            &features,
            projections,
            maps.as_ref(),
        )?)?];
        for rotation in &rotations {
            let rotated = tofu.global().rotated(rotation)?;
            runs.push(tensor_points(&rotated.predict_with(
                &features,
                projections,
                maps.as_ref(),
            )?)?);
        }
        let truth: Vec<Point3<f32>> = ids
            .iter()
            .map(|&i| sample.face_vertices[i as usize])
            .collect();
        for (c, ((grids, _), prior)) in candidates.iter().zip(&priors).enumerate() {
            let mean = mean_points(&runs[..*grids]);
            let fitted = match prior {
                Some(prior) => prior.fit(&mean),
                None => mean,
            };
            let mm = config.metres_per_unit * 1000.0;
            errors[c].extend(
                fitted
                    .iter()
                    .zip(&truth)
                    .map(|(p, t)| (p - t).norm() as f64 * mm),
            );
        }
    }
    let trials: Vec<PriorTrial> = candidates
        .iter()
        .zip(errors)
        .map(|(&(rotations, prior), mut e)| {
            e.sort_by(f64::total_cmp);
            PriorTrial {
                rotations,
                prior,
                median_mm: e.get(e.len() / 2).copied().unwrap_or(f64::NAN),
                mean_mm: e.iter().sum::<f64>() / e.len().max(1) as f64,
            }
        })
        .collect();
    let chosen = (0..trials.len())
        .min_by(|&a, &b| trials[a].median_mm.total_cmp(&trials[b].median_mm))
        .context("no trials")?;
    let mut chosen_bundle = plain;
    chosen_bundle.config.global_rotations = trials[chosen].rotations;
    chosen_bundle.shape_prior = priors[chosen].clone();
    Ok(PriorSelection {
        trials,
        chosen,
        bundle: chosen_bundle,
    })
}

fn mean_points(runs: &[Vec<Point3<f32>>]) -> Vec<Point3<f32>> {
    let n = runs.len().max(1) as f32;
    (0..runs[0].len())
        .map(|i| {
            Point3::from(
                runs.iter()
                    .map(|r| r[i].coords)
                    .sum::<nalgebra::Vector3<f32>>()
                    / n,
            )
        })
        .collect()
}

/// The trials as a markdown table, the chosen one in bold.
pub fn markdown(selection: &PriorSelection) -> String {
    let mut out = String::from(
        "| global grids | shape prior (components, noise variance cm²) | median v2v, coarsest level | mean |\n|---|---|---|---|\n",
    );
    for (i, t) in selection.trials.iter().enumerate() {
        let prior = match t.prior {
            Some((k, n)) => format!("{k}, {n}"),
            None => "none".into(),
        };
        let (b, e) = if i == selection.chosen {
            ("**", "**")
        } else {
            ("", "")
        };
        out.push_str(&format!(
            "| {b}{}{e} | {b}{prior}{e} | {b}{:.2} mm{e} | {:.2} mm |\n",
            t.rotations, t.median_mm, t.mean_mm
        ));
    }
    out
}

/// The search's markdown report: how it ran (`run`), what it chose, where
/// the bundle went (`out`) and every trial.
pub fn report(
    selection: &PriorSelection,
    settings: &PriorSettings,
    run: &RunInfo,
    out: &Path,
) -> String {
    let chosen = &selection.trials[selection.chosen];
    format!(
        "# Shape prior and global grids of {}\n\nCommand: `{}`\n\nPrior: principal components of the coarsest level over {} training-range identities (seeds from {}) × {} random expressions, head frame, no rendering. Validation: {}; error = coarsest-level v2v over all its vertices. Chosen (lowest median): {} grid(s), {}. Written to {}. {:.1} s on this machine (CPU).\n\n{}",
        run.model,
        run.command,
        settings.subjects,
        TRAINING_SEED_BASE,
        settings.expressions,
        settings.validation.describe(&run.rig),
        chosen.rotations,
        match chosen.prior {
            Some((k, n)) => format!("a prior of {k} components with noise variance {n}"),
            None => "no prior".into(),
        },
        out.display(),
        run.seconds,
        markdown(selection)
    )
}
