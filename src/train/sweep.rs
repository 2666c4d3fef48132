//! Choosing the surface sweep of a trained model: every candidate setting
//! applied to the finest level of rendered validation frame sets (the
//! shape prior's validation subjects, which neither the networks nor the
//! evaluation ever see), scored by the surface distance s2m.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::Device;
use nalgebra::Point3;

use super::validation::{
    FinestScores, FinestSelection, FinestTrial, ValidationFrame, ValidationSet,
};
use crate::model::bundle::ModelBundle;
use crate::model::config::SurfaceSweep;
use crate::model::tensor_points;
use crate::model::tofu::Tofu;
use crate::report::RunInfo;
use crate::rig::Rig;
use crate::synth::FaceModel;

/// How much a chosen sweep may raise the median v2v of the finest level
/// (the same 5 % the tracking settings are held to).
pub const V2V_TOLERANCE: f64 = 0.05;

/// What the search tries and on what.
#[derive(Debug, Clone)]
pub struct SweepSettings {
    /// First-round half ranges to try, model world units.
    pub half_ranges: Vec<f32>,
    /// Offsets per side of every candidate.
    pub steps_per_side: usize,
    /// Round counts to try.
    pub rounds: Vec<usize>,
    /// Cost pooling pass counts to try.
    pub pooling_passes: Vec<usize>,
    /// Facing thresholds (cosines) to try.
    pub min_facings: Vec<f32>,
    /// Patch spacings to try, model world units.
    pub patch_spacings: Vec<f32>,
    /// Where the trials are measured.
    pub validation: ValidationSet,
}

/// One tried sweep (`None` = no sweep) and its errors.
pub type SweepTrial = FinestTrial<SurfaceSweep>;

/// The search's outcome; the chosen trial has the lowest median s2m within
/// the v2v tolerance (0, no sweep, when none is).
pub type SweepSelection = FinestSelection<SurfaceSweep>;

/// Tries every combination of `settings` on `bundle` and returns the best.
pub fn select_surface_sweep(
    model: &FaceModel,
    rig: &Rig,
    bundle: &ModelBundle,
    settings: &SweepSettings,
    mut progress: impl FnMut(&str),
) -> Result<SweepSelection> {
    let device = Device::Cpu;
    let config = &bundle.config;
    let finest = &bundle.hierarchy.levels[0];
    let ids = finest
        .template_ids
        .as_ref()
        .context("the bundle's finest level has no template indices")?;
    let mut plain = bundle.clone();
    plain.config.surface_sweep = None;
    // A surface fit was chosen for the sweep it followed: run
    // `tofu surface-fit` again after this.
    plain.config.surface_fit = None;
    plain.surface_prior = None;
    let tofu = Tofu::for_rig(&plain, rig, &device)?;
    let candidates = candidates(settings);
    for sweep in candidates.iter().flatten() {
        sweep
            .check()
            .map_err(|e| anyhow::anyhow!("surface sweep settings: {e}"))?;
    }
    let longest_sweeps = longest_sweeps(&candidates);
    let mut scores = FinestScores::new(finest, candidates.len(), config.metres_per_unit * 1000.0);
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
        let unswept = tofu
            .reconstruct(&inputs, &projections)?
            .levels
            .swap_remove(0);
        let truth: Vec<Point3<f32>> = ids
            .iter()
            .map(|&i| sample.face_vertices[i as usize])
            .collect();
        scores.score(0, &truth, &tensor_points(&unswept)?);
        // Candidates differing only in their round count share their sweep:
        // each is read off the longest one after its round.
        for (longest, rounds) in &longest_sweeps {
            let mut by_round = longest.rounds(&inputs, &projections, &unswept, &finest.faces)?;
            for (r, points) in (1..).zip(&mut by_round) {
                if let Some(&c) = rounds.get(&r) {
                    scores.score(c, &truth, &points);
                }
            }
        }
    }
    let trials = scores.into_trials(candidates);
    // The sweep moves vertices along their normals onto the surface; where
    // it finds the wrong one it costs correspondence, so a setting may not
    // raise the median v2v by more than `V2V_TOLERANCE`.
    let v2v_bound = trials[0].v2v_mm.0 * (1.0 + V2V_TOLERANCE);
    let chosen = (0..trials.len())
        .filter(|&t| trials[t].v2v_mm.0 <= v2v_bound)
        .min_by(|&a, &b| trials[a].s2m_mm.0.total_cmp(&trials[b].s2m_mm.0))
        .context("no trials")?;
    let mut chosen_bundle = plain;
    chosen_bundle.config.surface_sweep = trials[chosen].setting;
    Ok(SweepSelection {
        trials,
        chosen,
        bundle: chosen_bundle,
    })
}

/// No sweep, then every combination of the settings' lists.
fn candidates(settings: &SweepSettings) -> Vec<Option<SurfaceSweep>> {
    let mut out = vec![None];
    for &half_range in &settings.half_ranges {
        for &rounds in &settings.rounds {
            for &pooling_passes in &settings.pooling_passes {
                for &min_facing in &settings.min_facings {
                    for &patch_spacing in &settings.patch_spacings {
                        out.push(Some(SurfaceSweep {
                            half_range,
                            steps_per_side: settings.steps_per_side,
                            rounds,
                            pooling_passes,
                            min_facing,
                            patch_spacing,
                        }));
                    }
                }
            }
        }
    }
    out
}

/// Per candidate setting but its round count, the one with the most rounds
/// and the candidate index of every round count of it.
fn longest_sweeps(
    candidates: &[Option<SurfaceSweep>],
) -> Vec<(SurfaceSweep, std::collections::HashMap<usize, usize>)> {
    let mut out: Vec<(SurfaceSweep, std::collections::HashMap<usize, usize>)> = Vec::new();
    for (c, sweep) in candidates.iter().enumerate() {
        let Some(sweep) = sweep else { continue };
        let key = SurfaceSweep {
            rounds: 0,
            ..*sweep
        };
        match out
            .iter_mut()
            .find(|(s, _)| SurfaceSweep { rounds: 0, ..*s } == key)
        {
            Some((longest, rounds)) => {
                longest.rounds = longest.rounds.max(sweep.rounds);
                rounds.insert(sweep.rounds, c);
            }
            None => out.push((*sweep, std::collections::HashMap::from([(sweep.rounds, c)]))),
        }
    }
    out
}

/// The trials as a markdown table, the chosen one in bold.
pub fn markdown(selection: &SweepSelection, mm_per_unit: f64) -> String {
    let mut out = String::from(
        "| half range (mm) | rounds | pooling passes | min facing (cos) | patch spacing (mm) | s2m median | s2m mean | v2v median | v2v mean |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for (i, t) in selection.trials.iter().enumerate() {
        let mut cells: Vec<String> = match t.setting {
            Some(s) => vec![
                format!("{:.1}", s.half_range as f64 * mm_per_unit),
                s.rounds.to_string(),
                s.pooling_passes.to_string(),
                s.min_facing.to_string(),
                format!("{:.1}", s.patch_spacing as f64 * mm_per_unit),
            ],
            None => {
                let mut cells = vec![String::new(); 5];
                cells[0] = "no sweep".into();
                cells
            }
        };
        cells.push(format!("{:.2} mm", t.s2m_mm.0));
        if i == selection.chosen {
            for cell in cells.iter_mut().filter(|c| !c.is_empty()) {
                *cell = format!("**{cell}**");
            }
        }
        cells.extend([
            format!("{:.2} mm", t.s2m_mm.1),
            format!("{:.2} mm", t.v2v_mm.0),
            format!("{:.2} mm", t.v2v_mm.1),
        ]);
        out.push_str(&format!("| {} |\n", cells.join(" | ")));
    }
    out
}

/// The search's markdown report: how it ran (`run`), the rule of the
/// choice, where the bundle went (`out`) and every trial.
pub fn report(
    selection: &SweepSelection,
    settings: &SweepSettings,
    run: &RunInfo,
    out: &Path,
    mm_per_unit: f64,
) -> String {
    format!(
        "# Surface sweep of {}\n\nCommand: `{}`\n\nValidation: {}; errors over every finest-level vertex (s2m: ground-truth vertex to the predicted surface). {} offsets per side. Chosen: lowest median s2m among the settings that raise the median v2v by at most {:.0} %. Written to {}. {:.1} s on this machine (CPU).\n\n{}",
        run.model,
        run.command,
        settings.validation.describe(&run.rig),
        settings.steps_per_side,
        V2V_TOLERANCE * 100.0,
        out.display(),
        run.seconds,
        markdown(selection, mm_per_unit)
    )
}
