//! The local refinement stage: around every vertex of an upsampled level, an
//! axis-aligned 8³ grid (offsets (i − 4)·spacing, so index 4 is the vertex
//! and the cube is off-centre, as in the reference) is sampled from all views
//! into [mean, variance] features, the vertex's UV is appended as two
//! constant channels, the local V2V scores the grid, and the vertex moves by
//! the soft-argmax of the offsets.

use candle_core::{DType, Device, IndexOp, Module, Result, Tensor};

use super::sampler::{grid_offsets, sample_and_fuse, soft_argmax, soft_argmax_with_spread};
use super::v2v::V2v;
use crate::mesh::hierarchy::MeshHierarchy;

/// Vertices processed together (bounds the memory of sampling and V2V).
const VERTEX_CHUNK: usize = 256;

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
}

impl LocalStage {
    /// A stage with grid `dim`³ at `spacing` (world units) over `hierarchy`'s UVs.
    pub fn new(
        net: V2v,
        hierarchy: &MeshHierarchy,
        dim: usize,
        spacing: f32,
        device: &Device,
    ) -> Result<LocalStage> {
        let offsets: Vec<f32> = grid_offsets(dim, spacing).into_iter().flatten().collect();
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
            reach: (dim / 2) as f32 * spacing,
            uvs,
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
        let fused = sample_and_fuse(features, projections, &points)?; // (n·cells, 2F)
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
        let total = up.dim(0)?;
        let mut refined = Vec::with_capacity(total.div_ceil(VERTEX_CHUNK));
        let (mut spread_sum, mut shift_sum) = (0f64, 0f64);
        for first in (0..total).step_by(VERTEX_CHUNK) {
            let n = VERTEX_CHUNK.min(total - first);
            let vertices = up.narrow(0, first, n)?;
            let uv = self.uvs[level].narrow(0, first, n)?;
            let logits =
                self.logits(&self.volumes_with_uv(features, projections, &vertices, &uv)?)?;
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
        let logits = self.logits(&self.volumes_with_uv(features, projections, vertices, uv)?)?;
        let flow = soft_argmax(&logits, &self.offsets)?.i((.., 0))?; // (n, 3)
        vertices + flow
    }
}
