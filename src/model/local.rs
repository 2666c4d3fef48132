//! The local refinement stage: around every vertex of an upsampled level, an
//! axis-aligned 8³ grid (offsets (i − 4)·spacing, so index 4 is the vertex
//! and the cube is off-centre, as in the reference) is sampled from all views
//! into [mean, variance] features, the vertex's UV is appended as two
//! constant channels, the local V2V scores the grid, and the vertex moves by
//! the soft-argmax of the offsets. A model sampling colour as contrast
//! ([`DenseColour::Contrast`]) divides each view's colour by its mean over
//! the vertex's grid before the views are fused.

use candle_core::{DType, Device, IndexOp, Module, Result, Tensor};

use super::config::{DenseColour, GridConfig};
use super::kernels::{GroupContrast, ROW_PAD, ViewMaps};
use super::sampler::{grid_offsets, sample_and_fuse_with, soft_argmax, soft_argmax_with_spread};
use super::v2v::V2v;
use crate::mesh::hierarchy::MeshHierarchy;

/// Vertices processed together (bounds the memory of sampling and V2V).
const VERTEX_CHUNK: usize = 256;

/// Added to a grid's mean colour before dividing by it (RGB in 0…1), so a
/// grid no view sees reads a constant, not a division by zero.
pub(crate) const CONTRAST_EPSILON: f64 = 1e-2;

/// Contrast is scaled by this: a 10 % brightness step reads 1, the
/// magnitude of the other input channels (skin contrast is a few per cent:
/// unscaled, its variance over views would be ~100× smaller than theirs).
pub(crate) const CONTRAST_SCALE: f64 = 10.0;

/// One level refined.
#[derive(Debug, Clone)]
pub struct Refinement {
    /// (N, 3) refined points, world units.
    pub points: Tensor,
    /// Mean over vertices of the soft-argmax spread (the root mean square
    /// distance of the offset distribution from its mean), world units: how
    /// unsure the stage was; a confidence for tracking.
    pub spread: f32,
    /// Mean distance the vertices moved, world units.
    pub shift: f32,
}

/// The local stage of one model.
#[derive(Debug, Clone)]
pub struct LocalStage {
    net: V2v,
    /// (dim³, 3) grid offsets, world units.
    offsets: Tensor,
    dim: usize,
    /// The largest offset along an axis, world units: how far one
    /// refinement can move a vertex.
    reach: f32,
    /// Per hierarchy level, (N_l, 2) vertex UVs.
    uvs: Vec<Tensor>,
    /// The trailing feature channels (RGB in 0…1) that become contrast
    /// over each vertex's grid; 0 for none.
    contrast_channels: usize,
}

impl LocalStage {
    /// A stage with `grid` (world units) over `hierarchy`'s UVs, sampling
    /// `colour` after the dense features.
    pub fn new(
        net: V2v,
        hierarchy: &MeshHierarchy,
        grid: &GridConfig,
        colour: DenseColour,
        device: &Device,
    ) -> Result<LocalStage> {
        let dim = grid.dim;
        let offsets: Vec<f32> = grid_offsets(dim, grid.spacing)
            .into_iter()
            .flatten()
            .collect();
        let reach = offsets.iter().fold(0f32, |reach, o| reach.max(o.abs()));
        let uvs = hierarchy
            .levels
            .iter()
            .map(|level| {
                let flat: Vec<f32> = level.uvs.iter().flatten().copied().collect();
                Tensor::from_vec(flat, (level.vertex_count, 2), device)
            })
            .collect::<Result<_>>()?;
        Ok(LocalStage {
            net,
            offsets: Tensor::from_vec(offsets, (dim * dim * dim, 3), device)?,
            dim,
            reach,
            uvs,
            contrast_channels: match colour {
                DenseColour::Contrast => colour.channels(),
                DenseColour::None | DenseColour::Raw => 0,
            },
        })
    }

    /// The same stage with its network packed for the CPU inference kernels
    /// ([`V2v::packed_for_cpu`]), or unpacked (`packed` false).
    pub fn with_packed_net(&self, packed: bool) -> Result<LocalStage> {
        Ok(LocalStage {
            net: self.net.with_packing(packed)?,
            ..self.clone()
        })
    }

    /// The same stage with its grid offsets rotated by `rotation` (3, 3)
    /// (training augmentation).
    pub fn rotated(&self, rotation: &Tensor) -> Result<LocalStage> {
        Ok(LocalStage {
            offsets: self.offsets.matmul(&rotation.t()?)?,
            ..self.clone()
        })
    }

    /// The largest offset of the grid along an axis, world units.
    pub fn reach(&self) -> f32 {
        self.reach
    }

    /// (N_l, 2) UVs of level `level`'s vertices.
    pub fn uvs(&self, level: usize) -> &Tensor {
        &self.uvs[level]
    }

    /// The V2V input of `vertices` (n, 3) of level `level` starting at vertex
    /// `first`: (n, 2F + 2, dim, dim, dim), channels [mean, variance, u, v].
    pub fn volumes(
        &self,
        features: &Tensor,
        projections: &Tensor,
        vertices: &Tensor,
        level: usize,
        first: usize,
    ) -> Result<Tensor> {
        let uv = self.uvs[level].narrow(0, first, vertices.dim(0)?)?;
        self.volumes_with_uv(features, projections, vertices, &uv)
    }

    /// The V2V input of `vertices` (n, 3) with their UVs `uv` (n, 2).
    pub fn volumes_with_uv(
        &self,
        features: &Tensor,
        projections: &Tensor,
        vertices: &Tensor,
        uv: &Tensor,
    ) -> Result<Tensor> {
        let n = vertices.dim(0)?;
        let cells = self.dim * self.dim * self.dim;
        let points = vertices
            .unsqueeze(1)?
            .broadcast_add(&self.offsets.unsqueeze(0)?)?
            .reshape((n * cells, 3))?;
        let fused = sample_and_fuse_with(features, projections, &points, |samples| {
            self.with_contrast(samples, n)
        })?; // (n·cells, 2F)
        let channels = fused.dim(1)?;
        let fused = fused.reshape((n, cells, channels))?.permute((0, 2, 1))?;
        let uv = uv.unsqueeze(2)?.broadcast_as((n, 2, cells))?;
        Tensor::cat(&[fused, uv.contiguous()?], 1)?.reshape((
            n,
            channels + 2,
            self.dim,
            self.dim,
            self.dim,
        ))
    }

    /// One view's samples (F, n·cells) of `n` vertex grids with the
    /// trailing colour channels as contrast over each grid.
    fn with_contrast(&self, samples: Tensor, n: usize) -> Result<Tensor> {
        if self.contrast_channels == 0 {
            return Ok(samples);
        }
        let plain = samples.dim(0)? - self.contrast_channels;
        let colour = samples.narrow(0, plain, self.contrast_channels)?;
        Tensor::cat(
            &[samples.narrow(0, 0, plain)?, grid_contrast(&colour, n)?],
            0,
        )
    }

    /// The views' maps this stage's CPU kernels sample (`None` on candle's
    /// path), to build once for every level of a set ([`Self::refine_with`]).
    pub fn cpu_maps(&self, features: &Tensor, projections: &Tensor) -> Result<Option<ViewMaps>> {
        ViewMaps::for_packed(self.net.packed_input_pad(), features, projections)
    }

    /// Local V2V logits of `vertices` (n, 3) with UVs `uv` (n, 2) through
    /// the CPU kernels: the same input as [`Self::volumes_with_uv`], sampled
    /// straight into the packed network's volumes.
    fn packed_logits(&self, maps: &ViewMaps, vertices: &Tensor, uv: &Tensor) -> Result<Tensor> {
        let offsets = self.offsets.to_vec2::<f32>()?;
        let points: Vec<[f32; 3]> = vertices
            .to_vec2::<f32>()?
            .iter()
            .flat_map(|v| {
                offsets
                    .iter()
                    .map(move |o| [v[0] + o[0], v[1] + o[1], v[2] + o[2]])
            })
            .collect();
        let uv = uv.flatten_all()?.to_vec1::<f32>()?;
        let contrast = (self.contrast_channels > 0).then_some(GroupContrast {
            channels: self.contrast_channels,
            epsilon: CONTRAST_EPSILON as f32,
            scale: CONTRAST_SCALE as f32,
        });
        let pad = self.net.packed_input_pad().unwrap_or(ROW_PAD);
        let volumes = maps.fuse_volumes(&points, [self.dim; 3], pad, contrast, &uv, 2)?;
        self.net.forward_volumes(&volumes)
    }

    /// Local V2V logits of input volumes: (n, C, d, d, d) → (n, 1, d, d, d).
    pub fn logits(&self, volumes: &Tensor) -> Result<Tensor> {
        self.net.forward(volumes)
    }

    /// Refines the points `up` (N, 3) of level `level`: the refined points,
    /// the mean soft-argmax spread and the mean shift over vertices.
    pub fn refine(
        &self,
        features: &Tensor,
        projections: &Tensor,
        up: &Tensor,
        level: usize,
    ) -> Result<Refinement> {
        let maps = self.cpu_maps(features, projections)?;
        self.refine_with(features, projections, maps.as_ref(), up, level)
    }

    /// [`Self::refine`] with the maps of [`Self::cpu_maps`] of the same
    /// `features` and `projections` already built.
    pub fn refine_with(
        &self,
        features: &Tensor,
        projections: &Tensor,
        maps: Option<&ViewMaps>,
        up: &Tensor,
        level: usize,
    ) -> Result<Refinement> {
        let total = up.dim(0)?;
        let mut refined = Vec::with_capacity(total.div_ceil(VERTEX_CHUNK));
        let (mut spread_sum, mut shift_sum) = (0f64, 0f64);
        for first in (0..total).step_by(VERTEX_CHUNK) {
            let n = VERTEX_CHUNK.min(total - first);
            let vertices = up.narrow(0, first, n)?;
            let uv = self.uvs[level].narrow(0, first, n)?;
            let logits = match maps {
                Some(maps) => self.packed_logits(maps, &vertices, &uv)?,
                None => {
                    self.logits(&self.volumes_with_uv(features, projections, &vertices, &uv)?)?
                }
            };
            let (flow, spread) = soft_argmax_with_spread(&logits, &self.offsets)?;
            let flow = flow.i((.., 0))?;
            let sum = |t: &Tensor| t.to_dtype(DType::F64)?.sum_all()?.to_scalar::<f64>();
            spread_sum += sum(&spread)?;
            shift_sum += sum(&flow.sqr()?.sum(1)?.sqrt()?)?;
            refined.push((vertices + flow)?);
        }
        Ok(Refinement {
            points: Tensor::cat(&refined, 0)?.to_dtype(DType::F32)?,
            spread: (spread_sum / total.max(1) as f64) as f32,
            shift: (shift_sum / total.max(1) as f64) as f32,
        })
    }

    /// Refines `vertices` (n, 3) with UVs `uv` (n, 2) in one batch.
    pub fn refine_vertices(
        &self,
        features: &Tensor,
        projections: &Tensor,
        vertices: &Tensor,
        uv: &Tensor,
    ) -> Result<Tensor> {
        let logits = match self.cpu_maps(features, projections)? {
            Some(maps) => self.packed_logits(&maps, vertices, uv)?,
            None => self.logits(&self.volumes_with_uv(features, projections, vertices, uv)?)?,
        };
        let flow = soft_argmax(&logits, &self.offsets)?.i((.., 0))?; // (n, 3)
        vertices + flow
    }
}

/// Colour samples (C, n·cells) of `n` grids as contrast over each grid:
/// divided by the grid's mean per channel, minus one, scaled.
pub fn grid_contrast(colour: &Tensor, n: usize) -> Result<Tensor> {
    let (channels, points) = colour.dims2()?;
    let grids = colour.reshape((channels, n, points / n))?;
    let mean = (grids.mean_keepdim(2)? + CONTRAST_EPSILON)?;
    ((grids.broadcast_div(&mean)? - 1.0)? * CONTRAST_SCALE)?.reshape((channels, points))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contrast_cancels_a_cameras_gain() -> Result<()> {
        // Two grids of 4 cells; one view 30 % brighter reads (nearly) the
        // same contrast, the grids stay apart, a flat grid reads 0.
        let device = Device::Cpu;
        let colour = Tensor::new(&[[0.2f32, 0.4, 0.6, 0.8, 0.5, 0.5, 0.5, 0.5]], &device)?;
        let dim = grid_contrast(&colour, 2)?.to_vec2::<f32>()?;
        let bright = grid_contrast(&(&colour * 1.3)?, 2)?.to_vec2::<f32>()?;
        for (a, b) in dim[0].iter().zip(&bright[0]) {
            assert!((a - b).abs() < 0.1, "{dim:?} vs {bright:?}");
        }
        let expected = (0.2 / 0.51 - 1.0) * CONTRAST_SCALE as f32;
        assert!((dim[0][0] - expected).abs() < 1e-4, "{dim:?}");
        assert!(dim[0][4..].iter().all(|c| c.abs() < 0.2), "{dim:?}");
        Ok(())
    }
}
