//! The global stage: fused multi-view features on a fixed grid over the
//! capture volume, the global V2V, and a soft-argmax per output channel that
//! gives the coarsest mesh level (one channel per vertex).

use candle_core::{Device, Module, Result, Tensor};
use nalgebra::{Quaternion, UnitQuaternion, Vector4};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use super::kernels::ViewMaps;
use super::sampler::{grid_offsets, sample_and_fuse, soft_argmax};
use super::v2v::V2v;

/// The global stage of one model.
#[derive(Debug, Clone)]
pub struct GlobalStage {
    net: V2v,
    /// (dim³, 3) world positions of the grid points, i-major, (i, j, k) ↔ (x, y, z).
    grid: Tensor,
    dim: usize,
    spacing: f32,
}

impl GlobalStage {
    /// A stage with a `dim`³ grid of `spacing` around `centre` (world units;
    /// offsets −dim/2 … dim/2 − 1, as the reference).
    pub fn new(
        net: V2v,
        centre: [f32; 3],
        dim: usize,
        spacing: f32,
        device: &candle_core::Device,
    ) -> Result<GlobalStage> {
        let points: Vec<f32> = grid_offsets(dim, spacing)
            .into_iter()
            .flat_map(|[x, y, z]| [x + centre[0], y + centre[1], z + centre[2]])
            .collect();
        Ok(GlobalStage {
            net,
            grid: Tensor::from_vec(points, (dim * dim * dim, 3), device)?,
            dim,
            spacing,
        })
    }

    /// The same stage with its network packed for the CPU inference kernels
    /// ([`V2v::packed_for_cpu`]), or unpacked (`packed` false).
    pub fn with_packed_net(&self, packed: bool) -> Result<GlobalStage> {
        Ok(GlobalStage {
            net: self.net.with_packing(packed)?,
            ..self.clone()
        })
    }

    /// The same stage with its grid centred on `centre` (world units).
    pub fn recentred(&self, centre: [f32; 3]) -> Result<GlobalStage> {
        GlobalStage::new(
            self.net.clone(),
            centre,
            self.dim,
            self.spacing,
            self.grid.device(),
        )
    }

    /// The same stage with its grid rotated by `rotation` (3, 3) about its
    /// centre (training augmentation: the net must not learn one axis frame).
    pub fn rotated(&self, rotation: &Tensor) -> Result<GlobalStage> {
        let centre = self.grid.mean_keepdim(0)?;
        let grid = self
            .grid
            .broadcast_sub(&centre)?
            .matmul(&rotation.t()?)?
            .broadcast_add(&centre)?;
        Ok(GlobalStage {
            grid,
            ..self.clone()
        })
    }

    /// The reference grid: 32³ points 1 cm apart around (0, 0, 0.5) cm.
    pub fn reference(net: V2v, device: &candle_core::Device) -> Result<GlobalStage> {
        GlobalStage::new(net, [0.0, 0.0, 0.5], 32, 1.0, device)
    }

    /// Fused features (V, F, H, W) of all views on the grid: (1, 2F, d, d, d).
    pub fn volume(&self, features: &Tensor, projections: &Tensor) -> Result<Tensor> {
        let fused = sample_and_fuse(features, projections, &self.grid)?; // (d³, 2F)
        let channels = fused.dim(1)?;
        fused
            .t()?
            .reshape((1, channels, self.dim, self.dim, self.dim))
    }

    /// V2V logits of a volume: (1, C, d, d, d).
    pub fn logits(&self, volume: &Tensor) -> Result<Tensor> {
        self.net.forward(volume)
    }

    /// The coarsest points from per-view features (V, F, H, W): (C, 3), world units.
    pub fn predict(&self, features: &Tensor, projections: &Tensor) -> Result<Tensor> {
        let maps = self.cpu_maps(features, projections)?;
        self.predict_with(features, projections, maps.as_ref())
    }

    /// The views' maps this stage's CPU kernels sample (`None` on candle's
    /// path), to build once for every grid of a set ([`Self::predict_with`]).
    pub fn cpu_maps(&self, features: &Tensor, projections: &Tensor) -> Result<Option<ViewMaps>> {
        ViewMaps::for_packed(self.net.packed_input_pad(), features, projections)
    }

    /// [`Self::predict`] with the maps of [`Self::cpu_maps`] of the same
    /// `features` and `projections` already built.
    pub fn predict_with(
        &self,
        features: &Tensor,
        projections: &Tensor,
        maps: Option<&ViewMaps>,
    ) -> Result<Tensor> {
        match (self.net.packed_input_pad(), maps) {
            // The CPU kernels: sampled straight into the packed network's
            // volume, its logits soft-argmaxed as its output layer makes
            // them.
            (Some(pad), Some(maps)) => {
                let grid: Vec<[f32; 3]> = self
                    .grid
                    .to_vec2::<f32>()?
                    .into_iter()
                    .map(|p| [p[0], p[1], p[2]])
                    .collect();
                let volume = tracing::debug_span!("global_sampling")
                    .in_scope(|| maps.fuse_volumes(&grid, [self.dim; 3], pad, None, &[], 0))?;
                let points = tracing::debug_span!("global_v2v")
                    .in_scope(|| self.net.soft_argmax_volumes(&volume, &grid))?;
                let flat: Vec<f32> = points.into_iter().flatten().collect();
                let channels = flat.len() / 3;
                Tensor::from_vec(flat, (channels, 3), features.device())
            }
            _ => self.points(&self.logits(&self.volume(features, projections)?)?),
        }
    }

    /// (dim³, 3) world positions of the grid points.
    pub fn grid(&self) -> &Tensor {
        &self.grid
    }

    /// Soft-argmax positions of every channel: (C, 3), world units.
    pub fn points(&self, logits: &Tensor) -> Result<Tensor> {
        soft_argmax(logits, &self.grid)?.squeeze(0)
    }
}

/// A uniformly random rotation (3, 3): a normalised Gaussian quaternion.
pub fn random_rotation(rng: &mut impl Rng, device: &Device) -> Result<Tensor> {
    let mut gaussian = || -> f64 { StandardNormal.sample(rng) };
    let q = UnitQuaternion::from_quaternion(Quaternion::from_vector(Vector4::new(
        gaussian(),
        gaussian(),
        gaussian(),
        gaussian(),
    )));
    let m = q.to_rotation_matrix();
    let values: Vec<f32> = (0..3)
        .flat_map(|r| (0..3).map(move |c| (r, c)))
        .map(|(r, c)| m[(r, c)] as f32)
        .collect();
    Tensor::from_vec(values, (3, 3), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::v2v::{V2vConfig, random_v2v};
    use rand::SeedableRng;

    #[test]
    fn the_cpu_kernels_predict_what_candle_predicts() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let device = Device::Cpu;
        let mut config = V2vConfig::lite_global(12);
        config.in_channels = 6;
        let stage = GlobalStage::new(
            random_v2v(&config, &mut rng)?,
            [0.0, 0.0, 5.0],
            8,
            0.5,
            &device,
        )?;
        // Two views of 3 channels looking down +z at the grid.
        let features = Tensor::rand(0f32, 1.0, (2, 3, 12, 16), &device)?;
        let projections = Tensor::new(
            &[
                [
                    [4f32, 0.0, 8.0, 0.0],
                    [0.0, 4.0, 6.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                ],
                [
                    [4.0, 0.0, 7.5, 1.0],
                    [0.0, 4.0, 6.5, 0.0],
                    [0.0, 0.0, 1.0, 0.5],
                ],
            ],
            &device,
        )?;
        let candle = stage
            .with_packed_net(false)?
            .predict(&features, &projections)?;
        let packed = stage
            .with_packed_net(true)?
            .predict(&features, &projections)?;
        let error = (packed - &candle)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(error < 1e-4, "max difference {error} (grid spacing 0.5)");
        Ok(())
    }
}
