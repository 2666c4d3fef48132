//! CPU inference kernels of the networks: channels-last volumes
//! ([`Volumes`]; an image is a volume of depth 1), the V2V and feature-net
//! layers on packed weights (`conv`), volumetric sampling straight into
//! those volumes (`sampling`), and the soft-argmax over rows of volumes
//! or of a layer's output as it is computed, with its exponentials
//! (`softmax`). Candle's path
//! (`volume.rs`, `sampler.rs`) stays the one for training and for other
//! devices; the tests hold every kernel to it.

use candle_core::{Device, Result, Tensor};
use rayon::prelude::*;

mod conv;
mod sampling;
mod softmax;

pub use conv::{Epilogue, PackedConv, max_pool_2, max_pool_3x3_2};
pub use sampling::{GroupContrast, ViewMaps};
use softmax::ChannelSums;

/// Whether this CPU has AVX2 (checked once by the standard library), for
/// code that picks its SIMD or portable loops at run time.
pub(crate) fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `f` of a tensor's values in order, read in place where they already
/// lie on the CPU as contiguous f32, else from a copy.
pub(crate) fn with_f32_values<R>(xs: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    if xs.dtype() == candle_core::DType::F32 {
        let (storage, layout) = xs.storage_and_layout();
        if let (candle_core::Storage::Cpu(cpu), Some((start, end))) =
            (&*storage, layout.contiguous_offsets())
        {
            return Ok(f(&cpu.as_slice::<f32>()?[start..end]));
        }
    }
    let values = xs
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    Ok(f(&values))
}

/// Zero columns on each side of a row: enough for 3³ kernels (the 7³ stem
/// of the reference gets an input of its own, see [`Volumes::from_tensor`]).
pub const ROW_PAD: usize = 1;

/// Channels-last volumes with `pad` zero voxels before and after every row.
#[derive(Debug, Clone, PartialEq)]
pub struct Volumes {
    /// Volumes in the batch.
    pub batch: usize,
    /// (depth, height, width) of each volume, voxels.
    pub dims: [usize; 3],
    /// Channels per voxel.
    pub channels: usize,
    /// Zero voxels before and after every row.
    pub pad: usize,
    /// (batch, depth, height, width + 2·pad, channels).
    pub data: Vec<f32>,
}

impl Volumes {
    /// Zero volumes.
    pub fn zeros(batch: usize, dims: [usize; 3], channels: usize, pad: usize) -> Volumes {
        let [d, h, w] = dims;
        Volumes {
            batch,
            dims,
            channels,
            pad,
            data: vec![0.0; batch * d * h * (w + 2 * pad) * channels],
        }
    }

    /// Voxels of one padded row.
    pub(crate) fn row_len(&self) -> usize {
        self.dims[2] + 2 * self.pad
    }

    /// Offset of voxel `x` (unpadded) of row `row`.
    pub(crate) fn at(&self, row: usize, x: usize) -> usize {
        (row * self.row_len() + self.pad + x) * self.channels
    }

    /// From a (B, C, D, H, W) tensor, rows padded by `pad`.
    pub fn from_tensor(xs: &Tensor, pad: usize) -> Result<Volumes> {
        let (_, _, d, h, w) = xs.dims5()?;
        Self::from_tensor_extended(xs, pad, [d, h, w])
    }

    /// [`Volumes::from_tensor`] of (B, C, D, H, W) extended with zeros after
    /// the end of each axis to `dims`: a transposition, parallel over rows.
    pub fn from_tensor_extended(xs: &Tensor, pad: usize, dims: [usize; 3]) -> Result<Volumes> {
        let (batch, channels, d, h, w) = xs.dims5()?;
        if dims[0] < d || dims[1] < h || dims[2] < w {
            candle_core::bail!("volumes of {:?} cannot hold {:?}", dims, [d, h, w]);
        }
        with_f32_values(xs, |source| {
            Self::from_values_extended(source, (batch, channels, [d, h, w]), pad, dims)
        })
    }

    /// [`Volumes::from_tensor_extended`] of the values of a (B, C, D, H, W)
    /// tensor, (B, C, [D, H, W]) its shape.
    fn from_values_extended(
        source: &[f32],
        (batch, channels, [d, h, w]): (usize, usize, [usize; 3]),
        pad: usize,
        dims: [usize; 3],
    ) -> Volumes {
        let mut volumes = Volumes::zeros(batch, dims, channels, pad);
        let row_values = volumes.row_len() * channels;
        let [dd, hh, _] = dims;
        let plane = d * h * w;
        volumes
            .data
            .par_chunks_mut(row_values)
            .enumerate()
            .for_each(|(row, out)| {
                let (b, z, y) = (row / (dd * hh), (row / hh) % dd, row % hh);
                if z >= d || y >= h {
                    return; // the zero extension
                }
                let first = b * channels * plane + (z * h + y) * w;
                for (x, voxel) in out[pad * channels..]
                    .chunks_exact_mut(channels)
                    .take(w)
                    .enumerate()
                {
                    for (c, value) in voxel.iter_mut().enumerate() {
                        *value = source[first + c * plane + x];
                    }
                }
            });
        volumes
    }

    /// As a (B, C, D, H, W) tensor: a transposition, planes (batch item,
    /// channel) in parallel blocks of 8 (that read the same cache lines).
    pub fn to_tensor(&self, device: &Device) -> Result<Tensor> {
        const PLANES: usize = 8;
        let [d, h, w] = self.dims;
        let voxels = d * h * w;
        let c = self.channels;
        let mut planes = vec![0f32; self.batch * c * voxels];
        planes
            .par_chunks_mut(PLANES * voxels)
            .enumerate()
            .for_each(|(block, out)| {
                // Per plane of the block: where its voxel (0, 0) is read.
                let sources: Vec<usize> = (block * PLANES..)
                    .take(out.len() / voxels)
                    .map(|plane| self.at(plane / c * d * h, 0) + plane % c)
                    .collect();
                let row_step = self.row_len() * c;
                for (i, &source) in sources.iter().enumerate() {
                    let plane = &mut out[i * voxels..][..voxels];
                    for (row, values) in plane.chunks_exact_mut(w).enumerate() {
                        let start = source + row * row_step;
                        for (x, value) in values.iter_mut().enumerate() {
                            *value = self.data[start + x * c];
                        }
                    }
                }
            });
        Tensor::from_vec(planes, (self.batch, c, d, h, w), device)
    }
}

/// Where the soft-argmax reads its values from, row by row: volumes in
/// memory, or a layer's output computed row by row and never stored
/// ([`PackedConv::soft_argmax`]).
pub(crate) trait SoftArgmaxRows: Sync {
    /// What one worker keeps from row to row.
    type Scratch: Send;
    /// A worker's scratch.
    fn scratch(&self) -> Self::Scratch;
    /// Row `row`'s values, channels-last (its `w` voxels, no padding).
    fn row<'s>(&'s self, row: usize, scratch: &'s mut Self::Scratch) -> &'s [f32];
}

impl SoftArgmaxRows for Volumes {
    type Scratch = ();
    fn scratch(&self) {}
    fn row<'s>(&'s self, row: usize, _: &'s mut ()) -> &'s [f32] {
        &self.data[self.at(row, 0)..][..self.dims[2] * self.channels]
    }
}

impl Volumes {
    /// Per volume and channel, the softmax of its values over the voxels and
    /// the expectation of `positions` (one per voxel, x fastest) under it:
    /// (batch · channels) points, channel fastest.
    pub fn soft_argmax(&self, positions: &[[f32; 3]]) -> Result<Vec<[f32; 3]>> {
        soft_argmax_rows(self, self.batch, self.dims, self.channels, positions)
    }
}

/// [`Volumes::soft_argmax`] of the `batch` volumes of `dims` and `channels`
/// that `rows` gives: two passes over the rows (maxima, then
/// exponentials), parallel over rows.
pub(crate) fn soft_argmax_rows<R: SoftArgmaxRows>(
    rows: &R,
    batch: usize,
    dims: [usize; 3],
    channels: usize,
    positions: &[[f32; 3]],
) -> Result<Vec<[f32; 3]>> {
    let [d, h, w] = dims;
    if positions.len() != d * h * w {
        candle_core::bail!("{} positions for volumes of {:?}", positions.len(), dims);
    }
    let c = channels;
    let rows_per_item = d * h;
    let mut points = Vec::with_capacity(batch * c);
    for b in 0..batch {
        let items = b * rows_per_item..(b + 1) * rows_per_item;
        let max = items
            .clone()
            .into_par_iter()
            .fold(
                || (vec![f32::NEG_INFINITY; c], rows.scratch()),
                |(mut max, mut scratch), row| {
                    for voxel in rows.row(row, &mut scratch).chunks_exact(c) {
                        for (m, &v) in max.iter_mut().zip(voxel) {
                            *m = m.max(v);
                        }
                    }
                    (max, scratch)
                },
            )
            .map(|(max, _)| max)
            .reduce(
                || vec![f32::NEG_INFINITY; c],
                |a, b| a.iter().zip(&b).map(|(x, y)| x.max(*y)).collect(),
            );
        // Per channel: Σ e, Σ e·x, Σ e·y, Σ e·z.
        let sums = items
            .into_par_iter()
            .fold(
                || (ChannelSums::new(c), rows.scratch()),
                |(mut sums, mut scratch), row| {
                    let first_voxel = (row % rows_per_item) * w;
                    let values = rows.row(row, &mut scratch);
                    sums.add_row(values, &positions[first_voxel..][..w], &max);
                    (sums, scratch)
                },
            )
            .map(|(sums, _)| sums)
            .reduce(|| ChannelSums::new(c), |a, b| a.merged(&b));
        let [s, sx, sy, sz] = &sums.totals;
        points.extend((0..c).map(|j| {
            [
                (sx[j] / s[j]) as f32,
                (sy[j] / s[j]) as f32,
                (sz[j] / s[j]) as f32,
            ]
        }));
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn soft_argmax_matches_the_candle_path() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (batch, channels, dims) = (2, 19, [3, 4, 5]);
        let voxels = 60;
        let values: Vec<f32> = (0..batch * channels * voxels)
            .map(|_| rng.random_range(-8.0..8.0))
            .collect();
        let logits = Tensor::from_vec(values, (batch, channels, 3, 4, 5), &Device::Cpu)?;
        let positions: Vec<[f32; 3]> = (0..voxels)
            .map(|_| std::array::from_fn(|_| rng.random_range(-2.0..2.0)))
            .collect();
        let flat: Vec<f32> = positions.iter().flatten().copied().collect();
        let expected = crate::model::sampler::soft_argmax(
            &logits,
            &Tensor::from_vec(flat, (voxels, 3), &Device::Cpu)?,
        )?
        .flatten_all()?
        .to_vec1::<f32>()?;
        let fast = Volumes::from_tensor(&logits, 1)?.soft_argmax(&positions)?;
        assert_eq!(fast.len(), batch * channels);
        assert_eq!(Volumes::from_tensor(&logits, 1)?.dims, dims);
        for (a, b) in fast.into_iter().flatten().zip(expected) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        Ok(())
    }
}
