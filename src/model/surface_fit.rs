//! A shape prior fitted to the swept finest surface: the sweep places the
//! surface within about a millimetre but leaves every vertex wherever it
//! had slid along the skin. A prior of a nested level (its mean and
//! principal components over training faces), fitted with the swept points
//! trusted along their normals and hardly across them, puts the vertices
//! where a face with that surface has them; the fit is upsampled to the
//! finest level and swept again for the detail the prior does not span.
//!
//! Bundle tensors: `surface_prior.*`, a [`ShapePrior`] of the level whose
//! `noise_variance` is the swept surface's error variance along the normal.

use candle_core::{Device, Result, Tensor};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::shape_prior::ShapePrior;
use super::surface_sweep::SurfaceSweep;
use super::upsample::Upsampler;
use crate::mesh::vertex_normals;

/// How the finest surface is fitted. Distances in model units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SurfaceFit {
    /// The level the prior spans (its vertices a subset of the finest).
    pub level: usize,
    /// Error variance of the swept points across their normals, model
    /// units² (large: the sweep does not see sliding).
    pub tangent_variance: f32,
    /// Points further off the fitted surface than this many standard
    /// deviations along their normal pull no harder (Huber); `None` = plain
    /// least squares.
    pub outlier_sigmas: Option<f32>,
    /// Rounds of the bundle's sweep after the fit (0 = none).
    pub resweep_rounds: usize,
}

impl SurfaceFit {
    /// Why these settings cannot run, if they cannot.
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.level == 0 {
            return Err("level must be a coarser level than the finest (≥ 1)".into());
        }
        if !(self.tangent_variance.is_finite() && self.tangent_variance > 0.0) {
            return Err(format!(
                "tangent_variance must be positive, not {}",
                self.tangent_variance
            ));
        }
        if let Some(h) = self.outlier_sigmas
            && !(h.is_finite() && h > 0.0)
        {
            return Err(format!("outlier_sigmas must be positive, not {h}"));
        }
        Ok(())
    }
}

/// A configured fit with its prior and index maps, ready to run.
#[derive(Debug, Clone)]
pub struct FinestFit {
    /// Settings.
    pub settings: SurfaceFit,
    /// The prior of level `settings.level`.
    pub prior: ShapePrior,
    /// Rows of the finest level that are the prior's vertices.
    pub rows: Vec<u32>,
}

impl FinestFit {
    /// The finest level after the fit, before any resweep: `swept` (N₀)
    /// observed along the normals of `unswept` (the mesh the sweep moved
    /// along), the prior fitted to the prior level's rows and upsampled
    /// back to the finest level with `upsampler`.
    pub fn fit(
        &self,
        unswept: &[Point3<f32>],
        swept: &[Point3<f32>],
        finest_faces: &[[u32; 3]],
        upsampler: &Upsampler,
        device: &Device,
    ) -> Result<Tensor> {
        let normals = vertex_normals(unswept, finest_faces);
        let points: Vec<_> = self.rows.iter().map(|&r| swept[r as usize]).collect();
        let point_normals: Vec<_> = self.rows.iter().map(|&r| normals[r as usize]).collect();
        let fitted = self.prior.fit_to_surface(
            &points,
            &point_normals,
            self.settings.tangent_variance,
            self.settings.outlier_sigmas,
        );
        let flat: Vec<f32> = fitted.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
        let mut level = Tensor::from_vec(flat, (fitted.len(), 3), device)?;
        for l in (0..self.settings.level).rev() {
            level = upsampler.upsample(&level, l)?;
        }
        Ok(level)
    }

    /// The sweep run after the fit: the bundle's `sweep` with the fit's
    /// round count, `None` when that is 0.
    pub fn resweep(&self, sweep: &SurfaceSweep) -> Option<SurfaceSweep> {
        (self.settings.resweep_rounds > 0).then_some(SurfaceSweep {
            rounds: self.settings.resweep_rounds,
            ..*sweep
        })
    }
}
