//! Mesh upsampling between hierarchy levels, as tensors (any device):
//! reference vertex normals (area-weighted, right-hand rule) and the sparse
//! product `U_l · [P; normals(P)]`.

use candle_core::{D, DType, Device, Result, Tensor};

use crate::mesh::hierarchy::MeshHierarchy;

/// The hierarchy's faces and upsampling matrices on a device.
pub struct Upsampler {
    /// Per level: faces (F, 3) u32.
    faces: Vec<Tensor>,
    /// Per level l: U_l as (rows u32, cols u32, values (nnz, 1) f32, rows of the result).
    matrices: Vec<(Tensor, Tensor, Tensor, usize)>,
}

impl Upsampler {
    /// Moves a hierarchy's topology and matrices to `device`.
    pub fn new(hierarchy: &MeshHierarchy, device: &Device) -> Result<Upsampler> {
        let faces = hierarchy
            .levels
            .iter()
            .map(|level| {
                let flat: Vec<u32> = level.faces.iter().flatten().copied().collect();
                Tensor::from_vec(flat, (level.faces.len(), 3), device)
            })
            .collect::<Result<_>>()?;
        let matrices = hierarchy
            .upsampling
            .iter()
            .map(|u| {
                Ok((
                    Tensor::new(u.rows.as_slice(), device)?,
                    Tensor::new(u.cols.as_slice(), device)?,
                    Tensor::new(u.values.as_slice(), device)?.unsqueeze(1)?,
                    u.shape.0,
                ))
            })
            .collect::<Result<_>>()?;
        Ok(Upsampler { faces, matrices })
    }

    /// Unit vertex normals of `points` (N, 3) on level `level`'s faces, as the
    /// reference computes them: each face adds its corner cross products
    /// (2·area·unit normal) to its vertices, then each sum is divided by
    /// max(|sum|, 1e-6).
    pub fn vertex_normals(&self, points: &Tensor, level: usize) -> Result<Tensor> {
        let faces = &self.faces[level];
        let corner = |c: usize| -> Result<(Tensor, Tensor)> {
            let index = faces.narrow(1, c, 1)?.squeeze(1)?.contiguous()?;
            Ok((points.index_select(&index, 0)?, index))
        };
        let ((p0, i0), (p1, i1), (p2, i2)) = (corner(0)?, corner(1)?, corner(2)?);
        let zeros = points.zeros_like()?;
        // The reference accumulates every face's corner-1 terms, then corner 2, then corner 0.
        let sum = zeros
            .index_add(&i1, &cross(&(&p2 - &p1)?, &(&p0 - &p1)?)?, 0)?
            .index_add(&i2, &cross(&(&p0 - &p2)?, &(&p1 - &p2)?)?, 0)?
            .index_add(&i0, &cross(&(&p1 - &p0)?, &(&p2 - &p0)?)?, 0)?;
        let length = sum
            .sqr()?
            .sum_keepdim(D::Minus1)?
            .sqrt()?
            .clamp(1e-6, f64::MAX)?;
        sum.broadcast_div(&length)
    }

    /// Level `level` points from level `level + 1` points: `U · [P; normals(P)]`.
    pub fn upsample(&self, coarse: &Tensor, level: usize) -> Result<Tensor> {
        let normals = self.vertex_normals(coarse, level + 1)?;
        let stacked = Tensor::cat(&[coarse, &normals], 0)?;
        let (rows, cols, values, fine) = &self.matrices[level];
        let terms = stacked.index_select(cols, 0)?.broadcast_mul(values)?;
        Tensor::zeros((*fine, 3), DType::F32, coarse.device())?.index_add(rows, &terms, 0)
    }

    /// Level `level` points upsampled level by level to the finest (level 0).
    pub fn upsample_to_finest(&self, points: &Tensor, level: usize) -> Result<Tensor> {
        (0..level)
            .rev()
            .try_fold(points.clone(), |current, l| self.upsample(&current, l))
    }
}

/// Row-wise cross product of (N, 3) tensors.
fn cross(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let c = |t: &Tensor, i: usize| t.narrow(1, i, 1);
    let (ax, ay, az) = (c(a, 0)?, c(a, 1)?, c(a, 2)?);
    let (bx, by, bz) = (c(b, 0)?, c(b, 1)?, c(b, 2)?);
    Tensor::cat(
        &[
            ((&ay * &bz)? - (&az * &by)?)?,
            ((&az * &bx)? - (&ax * &bz)?)?,
            ((&ax * &by)? - (&ay * &bx)?)?,
        ],
        1,
    )
}
