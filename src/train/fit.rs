//! Choosing the surface fit of a trained model with a surface sweep: a
//! prior of a nested level built from training-range faces (no rendering),
//! every candidate fitted to the swept finest surface of rendered
//! validation frame sets (the other searches' validation subjects) and
//! swept again round by round, scored by v2v and s2m.

use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use nalgebra::Point3;

use super::prior::training_shapes;
use super::sweep::V2V_TOLERANCE;
use super::validation::{
    FinestScores, FinestSelection, FinestTrial, ValidationFrame, ValidationSet,
};
use crate::mesh::hierarchy::MeshHierarchy;
use crate::model::bundle::ModelBundle;
use crate::model::config::{DepthWeighting, SurfaceFit, SurfaceSweep};
use crate::model::refine::shape_prior::ShapePrior;
use crate::model::refine::surface_fit::FinestFit;
use crate::model::refine::surface_sweep::Swept;
use crate::model::tensor_points;
use crate::model::tofu::Tofu;
use crate::report::RunInfo;
use crate::rig::Rig;
use crate::synth::FaceModel;

/// What the search builds and tries. Distances in model units.
#[derive(Debug, Clone)]
pub struct FitSettings {
    /// The level the prior spans.
    pub level: usize,
    /// Training-range identities whose shapes build the prior.
    pub subjects: usize,
    /// Random expressions per identity.
    pub expressions: usize,
    /// Component counts to try.
    pub components: Vec<usize>,
    /// Standard deviations of the swept surface along its normals to try.
    pub normal_sigmas: Vec<f32>,
    /// Huber and trimming thresholds (standard deviations) to try; `None`
    /// = none.
    pub outlier_sigmas: Vec<Option<f32>>,
    /// Gauss–Newton iteration counts to try.
    pub iterations: Vec<usize>,
    /// Weightings of the swept points by their sweep minimum's depth to
    /// try; `None` = all alike.
    pub depth_weightings: Vec<Option<DepthWeighting>>,
    /// Resweep round counts up to this many are scored (0 included).
    pub max_resweep_rounds: usize,
    /// Where the trials are measured.
    pub validation: ValidationSet,
}

/// One tried fit: its settings, prior components and the swept surface's
/// standard deviation along the normals (model units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitSetting {
    /// Settings.
    pub fit: SurfaceFit,
    /// Prior components.
    pub components: usize,
    /// Standard deviation along the normals, model units.
    pub normal_sigma: f32,
}

/// One tried fit (`None` = the sweep alone) and its errors.
pub type FitTrial = FinestTrial<FitSetting>;

/// The search's outcome (`choose`; 0, no fit, when no fit keeps the
/// sweep's surface distance).
pub type FitSelection = FinestSelection<FitSetting>;

/// Tries every combination of `settings` on `bundle` and returns the best.
pub fn select_surface_fit(
    model: &FaceModel,
    rig: &Rig,
    bundle: &ModelBundle,
    settings: &FitSettings,
    mut progress: impl FnMut(&str),
) -> Result<FitSelection> {
    let device = Device::Cpu;
    let config = &bundle.config;
    let sweep = config
        .surface_sweep
        .context("the bundle has no surface sweep: the fit fits the swept surface (run `tofu surface-sweep` first)")?;
    let hierarchy = &bundle.hierarchy;
    let finest = &hierarchy.levels[0];
    let finest_ids = finest
        .template_ids
        .as_ref()
        .context("the bundle's finest level has no template indices")?;
    let level_ids = hierarchy
        .levels
        .get(settings.level)
        .and_then(|l| l.template_ids.as_ref())
        .with_context(|| {
            format!(
                "the bundle has no level {} with template indices",
                settings.level
            )
        })?;
    let max_components = settings.components.iter().copied().max().unwrap_or(0);
    if max_components == 0 {
        bail!("at least one component per trial");
    }
    progress("building the prior from training shapes");
    let shapes = training_shapes(
        model,
        level_ids,
        settings.subjects,
        settings.expressions,
        config.metres_per_unit,
    );
    let full = ShapePrior::from_shapes(&shapes, max_components, 1.0);
    let fits = candidates(settings, &full, hierarchy)?;
    let mut plain = bundle.clone();
    // The networks alone: each trial sweeps their mesh once, then fits.
    plain.config.surface_sweep = None;
    plain.config.surface_fit = None;
    plain.surface_prior = None;
    let tofu = Tofu::for_rig(&plain, rig, &device)?;
    let resweep = SurfaceSweep {
        rounds: settings.max_resweep_rounds,
        ..sweep
    };
    let per_fit = settings.max_resweep_rounds + 1;
    let trial_count = 1 + fits.len() * per_fit;
    let mut scores = FinestScores::new(finest, trial_count, config.metres_per_unit * 1000.0);
    let validation = &settings.validation;
    for (frame, set) in validation.frames(model, rig, config, &device).enumerate() {
        progress(&format!(
            "validation frame set {}/{}",
            frame + 1,
            validation.frames
        ));
        let ValidationFrame {
            sample,
            inputs,
            projections,
        } = set?;
        let reconstruction = tofu.reconstruct(&inputs, &projections)?;
        let networks = tensor_points(&reconstruction.levels[0])?;
        let Swept {
            points: swept,
            depths,
        } = sweep.sweep(&inputs, &projections, &networks, &finest.faces)?;
        let truth: Vec<Point3<f32>> = finest_ids
            .iter()
            .map(|&i| sample.face_vertices[i as usize])
            .collect();
        scores.score(0, &truth, &swept);
        for (f, fit) in fits.iter().enumerate() {
            let fitted = fit.fit(&swept, &depths, 0, tofu.upsampler(), &device)?;
            let first = 1 + f * per_fit;
            scores.score(first, &truth, &tensor_points(&fitted)?);
            let rounds = resweep.rounds(&inputs, &projections, &fitted, &finest.faces)?;
            for (r, points) in rounds.enumerate() {
                scores.score(first + 1 + r, &truth, &points);
            }
        }
    }
    let settings_tried = fits.iter().flat_map(|fit| {
        (0..per_fit).map(move |rounds| {
            Some(FitSetting {
                fit: SurfaceFit {
                    resweep_rounds: rounds,
                    ..fit.settings
                },
                components: fit.prior.variances.len(),
                normal_sigma: fit.prior.noise_variance.sqrt(),
            })
        })
    });
    let trials = scores.into_trials(std::iter::once(None).chain(settings_tried));
    let chosen = choose(&trials).context("no trials")?;
    let mut chosen_bundle = plain;
    if let Some(chosen) = trials[chosen].setting {
        let sigma = chosen.normal_sigma;
        chosen_bundle.config.surface_fit = Some(chosen.fit);
        chosen_bundle.surface_prior = Some(full.truncated(chosen.components, sigma * sigma));
    }
    Ok(FitSelection {
        trials,
        chosen,
        bundle: chosen_bundle,
    })
}

/// The fit is for correspondence and may not give up the sweep's surface
/// distance: among the trials whose median s2m is no higher than the
/// sweep's alone, those within [`V2V_TOLERANCE`] of the lowest median v2v
/// (the sweep's own rule), and of them the lowest median s2m.
fn choose(trials: &[FitTrial]) -> Option<usize> {
    let s2m_bound = trials.first()?.s2m_mm.0;
    let allowed: Vec<usize> = (0..trials.len())
        .filter(|&t| trials[t].s2m_mm.0 <= s2m_bound)
        .collect();
    let best_v2v = allowed
        .iter()
        .map(|&t| trials[t].v2v_mm.0)
        .fold(f64::INFINITY, f64::min);
    allowed
        .into_iter()
        .filter(|&t| trials[t].v2v_mm.0 <= best_v2v * (1.0 + V2V_TOLERANCE))
        .min_by(|&a, &b| trials[a].s2m_mm.0.total_cmp(&trials[b].s2m_mm.0))
}

/// Every combination of the settings' lists but the resweep rounds, each
/// with its truncated prior.
fn candidates(
    settings: &FitSettings,
    full: &ShapePrior,
    hierarchy: &MeshHierarchy,
) -> Result<Vec<FinestFit>> {
    let mut out = Vec::new();
    for &k in &settings.components {
        for &normal_sigma in &settings.normal_sigmas {
            if !(normal_sigma.is_finite() && normal_sigma > 0.0) {
                bail!("surface fit settings: normal sigma must be positive, not {normal_sigma}");
            }
            let prior = full.truncated(k, normal_sigma * normal_sigma);
            for &outlier_sigmas in &settings.outlier_sigmas {
                for &iterations in &settings.iterations {
                    for &depth_weighting in &settings.depth_weightings {
                        let fit = SurfaceFit {
                            level: settings.level,
                            outlier_sigmas,
                            iterations,
                            refit_iterations: SurfaceFit::REFIT_ITERATIONS,
                            depth_weighting,
                            resweep_rounds: 0,
                            point_weight: 1.0,
                        };
                        fit.check()
                            .map_err(|e| anyhow::anyhow!("surface fit settings: {e}"))?;
                        out.push(FinestFit::new(fit, prior.clone(), hierarchy)?);
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The trials as a markdown table, the chosen one in bold.
pub fn markdown(selection: &FitSelection, mm_per_unit: f64) -> String {
    let mut out = String::from(
        "| components | σ along normal (mm) | Huber, then trim (σ) | iterations | weight by minimum depth (0 → 1) | resweep rounds | v2v median | v2v mean | s2m median | s2m mean |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (i, t) in selection.trials.iter().enumerate() {
        let mut cells: Vec<String> = match t.setting {
            Some(FitSetting {
                fit,
                components,
                normal_sigma,
            }) => vec![
                components.to_string(),
                format!("{:.1}", normal_sigma as f64 * mm_per_unit),
                fit.outlier_sigmas.map_or("none".into(), |h| h.to_string()),
                fit.iterations.to_string(),
                fit.depth_weighting
                    .map_or("none".into(), |w| format!("{} → {}", w.zero_at, w.full_at)),
                fit.resweep_rounds.to_string(),
            ],
            None => {
                let mut cells = vec![String::new(); 6];
                cells[0] = "no fit (sweep only)".into();
                cells
            }
        };
        cells.push(format!("{:.2} mm", t.v2v_mm.0));
        if i == selection.chosen {
            for cell in cells.iter_mut().filter(|c| !c.is_empty()) {
                *cell = format!("**{cell}**");
            }
        }
        cells.extend([
            format!("{:.2} mm", t.v2v_mm.1),
            format!("{:.2} mm", t.s2m_mm.0),
            format!("{:.2} mm", t.s2m_mm.1),
        ]);
        out.push_str(&format!("| {} |\n", cells.join(" | ")));
    }
    out
}

/// The search's markdown report: how it ran (`run`), the rule of the
/// choice, where the bundle went (`out`) and every trial.
pub fn report(
    selection: &FitSelection,
    settings: &FitSettings,
    run: &RunInfo,
    out: &Path,
    mm_per_unit: f64,
) -> String {
    format!(
        "# Surface fit of {}\n\nCommand: `{}`\n\nPrior: level {} over {} training-range identities × {} random expressions (head frame, no rendering). Validation: {}; errors over every finest-level vertex (s2m: ground-truth vertex to the predicted surface). Chosen: among the settings whose median s2m is no higher than the sweep's alone and whose median v2v is within {:.0} % of the lowest of them, the lowest median s2m. Written to {}. {:.1} s on this machine (CPU).\n\n{}",
        run.model,
        run.command,
        settings.level,
        settings.subjects,
        settings.expressions,
        settings.validation.describe(&run.rig),
        V2V_TOLERANCE * 100.0,
        out.display(),
        run.seconds,
        markdown(selection, mm_per_unit)
    )
}
