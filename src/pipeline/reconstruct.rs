//! Reconstruct: the model (and the tracker when tracking) turning prepared
//! sets into meshes in metres, one after the other.

use std::time::Instant;

use anyhow::Result;
use candle_core::Device;
use nalgebra::Point3;

use super::accounting::{FailedSet, SetFailure};
use super::prepare::Prepared;
use crate::model::bundle::ModelBundle;
use crate::model::config::TrackingSettings;
use crate::model::tofu::Tofu;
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
}

/// The model, and the tracker when tracking: turns prepared sets into
/// meshes, one after the other.
pub struct Reconstructor {
    tofu: Tofu,
    tracker: Option<Tracker>,
    metres_per_unit: f32,
}

impl Reconstructor {
    /// The model of `bundle` placed on `rig` (its pinhole cameras),
    /// tracking when `tracking` says how.
    pub fn new(
        bundle: &ModelBundle,
        rig: &Rig,
        tracking: Option<TrackingSettings>,
    ) -> Result<Reconstructor> {
        Ok(Reconstructor {
            tofu: Tofu::for_rig(bundle, rig, &Device::Cpu)?,
            tracker: tracking.map(Tracker::new),
            metres_per_unit: bundle.config.metres_per_unit as f32,
        })
    }

    /// Reconstructs one prepared set: every level in metres.
    pub fn reconstruct(&mut self, prepared: Prepared) -> Result<Reconstructed, FailedSet> {
        let started = Instant::now();
        let (inputs, projections) = (&prepared.inputs, &prepared.projections);
        let result = match self.tracker.as_mut() {
            Some(tracker) => {
                let capture_s = prepared.reference_ns as f64 * 1e-9;
                tracker
                    .reconstruct(&self.tofu, inputs, projections, capture_s)
                    .map(|(r, mode)| (r, Some(mode)))
            }
            None => self
                .tofu
                .reconstruct(inputs, projections)
                .map(|r| (r, None)),
        };
        let metres = self.metres_per_unit;
        let levels = result.map_err(anyhow::Error::from).and_then(|(r, mode)| {
            let levels = r
                .levels
                .iter()
                .map(|level| {
                    Ok(level
                        .to_vec2::<f32>()?
                        .into_iter()
                        .map(|p| Point3::new(p[0], p[1], p[2]) * metres)
                        .collect())
                })
                .collect::<Result<Vec<Vec<Point3<f32>>>>>()?;
            Ok((levels, mode))
        });
        let fail = |reason| FailedSet {
            index: prepared.index,
            reference_ns: prepared.reference_ns,
            reason,
        };
        if let Ok((levels, _)) = &levels
            && let Some(level) = levels
                .iter()
                .position(|l| l.iter().any(|p| !p.coords.iter().all(|c| c.is_finite())))
        {
            return Err(fail(SetFailure::NonFinite { level }));
        }
        match levels {
            Ok((levels, mode)) => Ok(Reconstructed {
                reconstruct_ms: started.elapsed().as_secs_f64() * 1e3,
                prepared,
                levels,
                mode,
            }),
            Err(e) => Err(fail(SetFailure::Reconstruction(e.to_string()))),
        }
    }
}
