//! Reconstruct: the model turning prepared sets into meshes in metres, set
//! by set, or through a tracker that carries each set into the next. The
//! view that disagrees most with the others on the reconstructed surface is
//! left out and the set reconstructed again without it, until none
//! disagrees.

use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use nalgebra::Point3;

use super::accounting::{FailedSet, SetFailure};
use super::prepare::Prepared;
use super::truth::match_truth;
use super::view_check::ViewAgreement;
use crate::model::bundle::ModelBundle;
use crate::model::config::TrackingSettings;
use crate::model::tofu::{Reconstruction, Tofu};
use crate::model::view_image::ViewImage;
use crate::model::{points_tensor, tensor_points};
use crate::rig::Rig;
use crate::tracking::{FrameMode, Tracker};

/// A reconstructed set on its way to the sinks.
pub struct Reconstructed {
    /// The set as prepared.
    pub prepared: Prepared,
    /// Per level, metres (0 finest).
    pub levels: Vec<Vec<Point3<f32>>>,
    /// Model time, ms.
    pub reconstruct_ms: f64,
    /// How, when tracking.
    pub mode: Option<FrameMode>,
    /// The finest level after each stage before the last, when asked for
    /// ([`Reconstructor::keep_stages`]).
    pub stages: Vec<StageMesh>,
}

/// The finest level as one stage of the model left it, metres.
#[derive(Debug, Clone)]
pub struct StageMesh {
    /// The stage: `global stage`, `local stages`, `surface sweep`.
    pub stage: &'static str,
    /// Finest-level vertices, metres, world frame.
    pub vertices: Vec<Point3<f32>>,
}

/// What an evaluation changes about every set's reconstruction to measure
/// it; the default changes nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Probe {
    /// Start the sweep, fit and detail at each set's true mesh (the
    /// recording's `/ground_truth/face`): what those steps do on their own.
    pub start_at_truth: bool,
    /// Add seeded noise of a thousandth of an 8-bit step to every network
    /// input: how far the figures move with a last-bit change, the spread
    /// a choice between settings has to beat (`docs/outside-data.md`).
    pub perturb_seed: Option<u64>,
}

/// Noise added to a network input by [`Probe::perturb_seed`]: ± this, in
/// input units (an 8-bit step is about 0.017 of them after normalisation).
pub const PERTURBATION: f32 = 1.5e-5;

/// The model: turns prepared sets into meshes. Frame by frame it holds no
/// state between sets, so several threads may share it; tracking, the
/// sets go through one [`Tracker`] ([`Reconstructor::tracker`]), in order.
pub struct Reconstructor {
    tofu: Tofu,
    /// Where the model runs; each set's inputs are uploaded there once.
    device: Device,
    /// How to track, when tracking.
    tracking: Option<TrackingSettings>,
    metres_per_unit: f32,
    /// Rig camera names, for the views left out.
    camera_names: Vec<String>,
    /// Views a set needs.
    min_views: usize,
    /// Keep the finest level after each stage (for evaluation).
    keep_stages: bool,
    /// Start the sweep, fit and detail at each set's true finest mesh
    /// (template rows of the finest level), for evaluation.
    truth_start: Option<Vec<u32>>,
    /// Seed of the inputs' perturbation ([`Probe::perturb_seed`]).
    perturb_seed: Option<u64>,
}

impl Reconstructor {
    /// The model of `bundle` on `device`, placed on `rig` (its pinhole
    /// cameras), tracking when `tracking` says how.
    pub fn new(
        bundle: &ModelBundle,
        rig: &Rig,
        tracking: Option<TrackingSettings>,
        device: &Device,
    ) -> Result<Reconstructor> {
        Ok(Reconstructor {
            tofu: Tofu::for_rig(bundle, rig, device)?,
            device: device.clone(),
            tracking,
            metres_per_unit: bundle.config.metres_per_unit as f32,
            camera_names: rig.cameras.iter().map(|c| c.name.clone()).collect(),
            min_views: rig.min_views.max(2),
            keep_stages: false,
            truth_start: None,
            perturb_seed: None,
        })
    }

    /// The reconstructor changed as `probe` says (evaluation).
    pub fn probed(self, probe: Probe, bundle: &ModelBundle) -> Result<Reconstructor> {
        let mut probed = if probe.start_at_truth {
            self.start_at_truth(bundle)?
        } else {
            self
        };
        probed.perturb_seed = probe.perturb_seed;
        Ok(probed)
    }

    /// Start the sweep, fit and detail of every set at its true finest
    /// mesh (evaluation: what they do on their own, from the answer); a
    /// set without ground truth fails. Needs the finest level's template
    /// indices (`bundle`'s hierarchy) and no tracking.
    pub fn start_at_truth(mut self, bundle: &ModelBundle) -> Result<Reconstructor> {
        if self.tracking.is_some() {
            anyhow::bail!(
                "a start at the true mesh replaces the networks' start of every set: it cannot track"
            );
        }
        let ids = bundle.hierarchy.levels[0].template_ids.clone().context(
            "the bundle's finest level has no template indices: the true mesh cannot start it",
        )?;
        self.truth_start = Some(ids);
        Ok(self)
    }

    /// Also hand on the finest level as each stage left it.
    pub fn keep_stages(mut self, keep: bool) -> Reconstructor {
        self.keep_stages = keep;
        self
    }

    /// The state a tracking run carries from set to set (none frame by
    /// frame).
    pub fn tracker(&self) -> Option<Tracker> {
        self.tracking.map(Tracker::new)
    }

    /// Reconstructs one prepared set: every level in metres; through
    /// `tracker` when tracking (sets in capture order).
    pub fn reconstruct(
        &self,
        mut prepared: Prepared,
        mut tracker: Option<&mut Tracker>,
    ) -> Result<Reconstructed, FailedSet> {
        let started = Instant::now();
        let fail = |prepared: &Prepared, reason| FailedSet {
            index: prepared.index,
            reference_ns: prepared.reference_ns,
            reason,
        };
        prepared
            .upload(&self.device)
            .map_err(|e| fail(&prepared, SetFailure::NetworkInput(e.to_string())))?;
        if let Some(seed) = self.perturb_seed {
            prepared.inputs = perturbed(&prepared.inputs, seed ^ prepared.index)
                .map_err(|e| fail(&prepared, SetFailure::NetworkInput(e.to_string())))?;
        }
        let (mut reconstruction, mut mode) = self
            .run(&prepared, tracker.as_deref_mut())
            .map_err(|e| fail(&prepared, SetFailure::Reconstruction(e.to_string())))?;
        while let Some(worst) = self
            .most_disagreeing_view(&prepared, &reconstruction)
            .map_err(|e| fail(&prepared, SetFailure::Reconstruction(e.to_string())))?
        {
            self.leave_out(&mut prepared, worst)
                .map_err(|reason| fail(&prepared, reason))?;
            reconstruction = self
                .full(&prepared)
                .map_err(|e| fail(&prepared, SetFailure::Reconstruction(e.to_string())))?;
            if let (Some(tracker), Some(was)) = (tracker.as_deref_mut(), mode) {
                mode = Some(tracker.replace_last(&reconstruction, was));
            }
        }
        let levels = self
            .in_metres(&reconstruction)
            .map_err(|e| fail(&prepared, SetFailure::Reconstruction(e.to_string())))?;
        if let Some(level) = levels
            .iter()
            .position(|l| l.iter().any(|p| !p.coords.iter().all(|c| c.is_finite())))
        {
            return Err(fail(&prepared, SetFailure::NonFinite { level }));
        }
        let stages = if self.keep_stages {
            self.stage_meshes(&reconstruction)
                .map_err(|e| fail(&prepared, SetFailure::Reconstruction(e.to_string())))?
        } else {
            Vec::new()
        };
        Ok(Reconstructed {
            reconstruct_ms: started.elapsed().as_secs_f64() * 1e3,
            prepared,
            levels,
            mode,
            stages,
        })
    }

    /// The model's reconstruction of a set, through the tracker when
    /// tracking.
    fn run(
        &self,
        prepared: &Prepared,
        tracker: Option<&mut Tracker>,
    ) -> Result<(Reconstruction, Option<FrameMode>)> {
        let (inputs, projections) = (&prepared.inputs, &prepared.projections);
        Ok(match tracker {
            Some(tracker) => {
                let capture_s = prepared.reference_ns as f64 * 1e-9;
                let (r, mode) = tracker.reconstruct(&self.tofu, inputs, projections, capture_s)?;
                (r, Some(mode))
            }
            None => (self.full(prepared)?, None),
        })
    }

    /// The model's full reconstruction of a set (no tracking), from its
    /// true mesh when [`Reconstructor::start_at_truth`] says so; every
    /// local level refined when tracking (the tracker judges the next sets
    /// against it).
    fn full(&self, prepared: &Prepared) -> Result<Reconstruction> {
        let (inputs, projections) = (&prepared.inputs, &prepared.projections);
        let Some(ids) = &self.truth_start else {
            return Ok(match self.tracking {
                Some(_) => self.tofu.reconstruct_every_level(inputs, projections)?,
                None => self.tofu.reconstruct(inputs, projections)?,
            });
        };
        let truth = prepared
            .ground_truth
            .as_deref()
            .and_then(|truth| match_truth(truth, Some(ids), ids.len()))
            .context(
                "no ground truth for the finest level in this set: the true mesh cannot start it",
            )?;
        let start: Vec<Point3<f32>> = truth.iter().map(|p| p / self.metres_per_unit).collect();
        let start = points_tensor(&start, inputs.device())?;
        Ok(self
            .tofu
            .reconstruct_from_finest(inputs, projections, &start)?)
    }

    /// The view of `prepared` (index into its views) that disagrees most
    /// with the others on the finest level of `reconstruction`, with the
    /// reason. Left out one at a time, each followed by a reconstruction
    /// and a new check, a damaged view does not take its good neighbours
    /// with it; the check needs four views, so the rounds end.
    fn most_disagreeing_view(
        &self,
        prepared: &Prepared,
        reconstruction: &Reconstruction,
    ) -> Result<Option<(usize, String)>> {
        let _span = tracing::debug_span!("view_agreement").entered();
        let finest = tensor_points(&reconstruction.levels[0])?;
        if !finest
            .iter()
            .all(|p| p.coords.iter().all(|c| c.is_finite()))
        {
            return Ok(None);
        }
        let views = ViewImage::all(&prepared.inputs, &prepared.projections)?;
        let agreement = ViewAgreement::of(&views, &finest, self.tofu.finest_faces());
        tracing::debug!(set = prepared.index, shares = ?agreement.disagreeing_share, "view agreement");
        Ok(agreement.most_disagreeing())
    }

    /// `prepared` without the `disagreeing` view (its reason added to its
    /// views left out); too few views left fails the set.
    fn leave_out(
        &self,
        prepared: &mut Prepared,
        (disagreeing, why): (usize, String),
    ) -> Result<(), SetFailure> {
        let reason = format!(
            "camera `{}`: {why}",
            self.camera_names[prepared.cameras[disagreeing]]
        );
        let keep: Vec<usize> = (0..prepared.cameras.len())
            .filter(|&v| v != disagreeing)
            .collect();
        if keep.len() < self.min_views {
            let mut problems = prepared.left_out.clone();
            problems.push(reason);
            return Err(SetFailure::TooFewViews {
                usable: keep.len(),
                needed: self.min_views,
                problems,
            });
        }
        prepared
            .keep_views(&keep)
            .map_err(|e| SetFailure::NetworkInput(e.to_string()))?;
        prepared.left_out.push(reason);
        Ok(())
    }

    /// The finest level after each stage but the last, metres: the coarsest
    /// level upsampled to the finest unrefined (`global stage`), the
    /// finest before the sweep (`local stages`), before the fit
    /// (`surface sweep`) and before the detail (`surface fit`), those the
    /// model ran.
    fn stage_meshes(&self, reconstruction: &Reconstruction) -> Result<Vec<StageMesh>> {
        let coarsest = reconstruction.levels.len() - 1;
        let global = self
            .tofu
            .upsampler()
            .upsample_to_finest(&reconstruction.levels[coarsest], coarsest)?;
        let stages = [
            ("global stage", Some(&global)),
            ("local stages", reconstruction.finest_before_sweep.as_ref()),
            ("surface sweep", reconstruction.finest_before_fit.as_ref()),
            ("surface fit", reconstruction.finest_before_detail.as_ref()),
        ];
        stages
            .into_iter()
            .filter_map(|(stage, points)| Some((stage, points?)))
            .map(|(stage, points)| {
                Ok(StageMesh {
                    stage,
                    vertices: self.metres(points)?,
                })
            })
            .collect()
    }

    fn metres(&self, points: &candle_core::Tensor) -> Result<Vec<Point3<f32>>> {
        Ok(tensor_points(points)?
            .into_iter()
            .map(|p| p * self.metres_per_unit)
            .collect())
    }

    /// Every level of `reconstruction` in metres.
    fn in_metres(&self, reconstruction: &Reconstruction) -> Result<Vec<Vec<Point3<f32>>>> {
        reconstruction
            .levels
            .iter()
            .map(|level| self.metres(level))
            .collect()
    }
}

/// `inputs` plus uniform noise of ±[`PERTURBATION`] drawn from `seed`.
fn perturbed(inputs: &candle_core::Tensor, seed: u64) -> candle_core::Result<candle_core::Tensor> {
    use rand::{Rng, SeedableRng};
    let mut random = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let noise: Vec<f32> = (0..inputs.elem_count())
        .map(|_| random.random_range(-PERTURBATION..=PERTURBATION))
        .collect();
    let noise = candle_core::Tensor::from_vec(noise, inputs.shape(), inputs.device())?;
    inputs.to_dtype(candle_core::DType::F32)? + noise
}
