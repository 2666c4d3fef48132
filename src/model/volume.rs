//! 3-D layers for the V2V networks, composed from candle operations (candle
//! has no conv3d): a k³ convolution gathers its k³ shifted copies of the
//! input (im2col) and does one matrix product, in chunks that bound the
//! column buffer; the 2×2×2 stride-2 transposed convolution is one matrix
//! product per voxel; 2×2×2 max pooling is a reshape and three maxima.
//! Layout (B, C, D, H, W) throughout; the same code runs forward and backward
//! on any candle device.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::kernels::PackedConv;
use super::layers::Norm;

/// Largest im2col buffer of one chunk, in elements (64 Mi floats = 256 MiB).
const COLUMN_BUDGET: usize = 64 << 20;

/// A k×k×k convolution, stride 1, padding (k−1)/2, with bias.
#[derive(Debug, Clone)]
pub struct Conv3d {
    /// (out, in, k, k, k), as stored (and trained).
    weight: Tensor,
    bias: Tensor,
    kernel: usize,
}

impl Conv3d {
    /// Loads `weight` (out, in, k, k, k) and `bias` (out).
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        vb: VarBuilder,
    ) -> Result<Conv3d> {
        Ok(Conv3d {
            weight: vb.get(
                (out_channels, in_channels, kernel, kernel, kernel),
                "weight",
            )?,
            bias: vb.get(out_channels, "bias")?,
            kernel,
        })
    }

    /// Kernel size per axis.
    pub fn kernel(&self) -> usize {
        self.kernel
    }

    /// The weights packed for the CPU inference kernels, `norm` folded in.
    pub fn packed(&self, norm: &Norm) -> Result<PackedConv> {
        PackedConv::conv(&self.weight, &self.bias, norm.scale_shift())
    }

    /// (k³·C, O): the kernel as a matrix, rows ordered (kd, kh, kw, channel).
    /// Formed per call so that a trained weight is always current.
    fn matrix(&self) -> Result<Tensor> {
        let (out_channels, in_channels, k, _, _) = self.weight.dims5()?;
        self.weight
            .permute((0, 2, 3, 4, 1))?
            .reshape((out_channels, in_channels * k * k * k))?
            .t()?
            .contiguous()
    }

    /// Output depth slices `[d0, d0 + depth)` of batch items `[b0, b0 + batch)`
    /// from the channels-last input (B, D, H, W, C), as (batch, depth, H, W, O).
    fn chunk(
        &self,
        input: &Tensor,
        weight: &Tensor,
        b0: usize,
        batch: usize,
        d0: usize,
        depth: usize,
    ) -> Result<Tensor> {
        let (_, full_depth, height, width, channels) = input.dims5()?;
        let k = self.kernel;
        let rows = batch * depth * height * width;
        let columns = if k == 1 {
            input
                .narrow(0, b0, batch)?
                .narrow(1, d0, depth)?
                .reshape((rows, channels))?
        } else if input.device().is_cpu() {
            // CPU: a parallel gather, differentiable through its scatter twin.
            let block = input.narrow(0, b0, batch)?.contiguous()?;
            block
                .apply_op1(Im2col {
                    depth: full_depth,
                    height,
                    width,
                    channels,
                    kernel: k,
                    d0,
                    out_depth: depth,
                })?
                .reshape((rows, k * k * k * channels))?
        } else {
            // Other devices: the same columns from tensor operations.
            tensor_columns(&input.narrow(0, b0, batch)?, k, d0, depth)?
        };
        columns
            .matmul(weight)?
            .reshape((batch, depth, height, width, ()))
    }
}

impl Conv3d {
    /// The convolution of a whole (C, D, H, W) volume as one (C·V, O·V)
    /// matrix (V = D·H·W voxels), rows (channel, input voxel), columns
    /// (output channel, output voxel): entry = the kernel tap joining the two
    /// voxels, zero where none does. Built from the weight by one gather, so
    /// it trains like the weight itself.
    fn unrolled(&self, depth: usize, height: usize, width: usize) -> Result<Tensor> {
        let (out_channels, in_channels, k, _, _) = self.weight.dims5()?;
        let taps = k * k * k;
        let voxels = depth * height * width;
        let pad = (k - 1) / 2;
        let coords = |v: usize| (v / (height * width), (v / width) % height, v % width);
        // Tap index for every (input voxel, output voxel); `taps` = none.
        let mut index = Vec::with_capacity(voxels * voxels);
        for input in 0..voxels {
            let (zi, yi, xi) = coords(input);
            for output in 0..voxels {
                let (zo, yo, xo) = coords(output);
                // Input = output + tap − pad, per axis.
                let tap = |i: usize, o: usize| (i + pad).checked_sub(o).filter(|&t| t < k);
                let flat = match (tap(zi, zo), tap(yi, yo), tap(xi, xo)) {
                    (Some(a), Some(b), Some(c)) => (a * k + b) * k + c,
                    _ => taps,
                };
                index.push(flat as u32);
            }
        }
        let index = Tensor::from_vec(index, voxels * voxels, self.weight.device())?;
        let weight = self.weight.reshape((out_channels, in_channels, taps))?;
        let zero = weight.narrow(2, 0, 1)?.zeros_like()?;
        Tensor::cat(&[&weight, &zero], 2)?
            .index_select(&index, 2)? // (O, C, Vin·Vout)
            .reshape((out_channels, in_channels, voxels, voxels))?
            .permute((1, 2, 0, 3))?
            .reshape((in_channels * voxels, out_channels * voxels))
    }

    /// Whether the whole-volume matrix is the cheaper form: many small
    /// volumes (the local grids of a batch of vertices) with few channels,
    /// where im2col copies would cost more than the dense matrix's zeros and
    /// building the matrix is shared by the batch.
    fn unrolls(&self, batch: usize, voxels: usize) -> bool {
        let (out_channels, in_channels, _, _, _) = self.weight.dims5().unwrap_or_default();
        self.kernel > 1
            && voxels <= 64
            && batch >= UNROLL_MIN_BATCH
            && voxels * voxels * in_channels * out_channels <= UNROLL_BUDGET
    }
}

/// Largest whole-volume convolution matrix, in elements (4 Mi floats = 16 MiB).
const UNROLL_BUDGET: usize = 4 << 20;

/// Fewest volumes in a batch for the whole-volume matrix form.
const UNROLL_MIN_BATCH: usize = 16;

impl Module for Conv3d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (batch, _, depth, height, width) = xs.dims5()?;
        if self.unrolls(batch, depth * height * width) {
            self.forward_unrolled(xs)
        } else {
            self.forward_columns(xs)
        }
    }
}

impl Conv3d {
    /// One matrix product of the flattened volumes with [`Self::unrolled`]:
    /// no layout changes at all.
    fn forward_unrolled(&self, xs: &Tensor) -> Result<Tensor> {
        let (batch, channels, depth, height, width) = xs.dims5()?;
        let out_channels = self.weight.dim(0)?;
        xs.contiguous()?
            .reshape((batch, channels * depth * height * width))?
            .matmul(&self.unrolled(depth, height, width)?)?
            .reshape((batch, out_channels, depth, height, width))?
            .broadcast_add(&self.bias.reshape((1, out_channels, 1, 1, 1))?)
    }

    /// im2col over channels-last volumes, in chunks, and matrix products.
    fn forward_columns(&self, xs: &Tensor) -> Result<Tensor> {
        let (batch, channels, depth, height, width) = xs.dims5()?;
        let k = self.kernel;
        let input = xs.permute((0, 2, 3, 4, 1))?.contiguous()?;
        // Chunk over batch items, or over depth within one item, so that the
        // column buffer stays within budget.
        let per_slice = channels * k * k * k * height * width;
        let slices = (COLUMN_BUDGET / per_slice.max(1)).max(1);
        let weight = self.matrix()?;
        let mut chunks = Vec::new();
        if slices >= depth {
            let items = (slices / depth).max(1);
            for b0 in (0..batch).step_by(items) {
                chunks.push(self.chunk(&input, &weight, b0, items.min(batch - b0), 0, depth)?);
            }
        } else {
            for b0 in 0..batch {
                let item: Vec<Tensor> = (0..depth)
                    .step_by(slices)
                    .map(|d0| self.chunk(&input, &weight, b0, 1, d0, slices.min(depth - d0)))
                    .collect::<Result<_>>()?;
                chunks.push(Tensor::cat(&item, 1)?);
            }
        }
        let ys = Tensor::cat(&chunks, 0)?; // (B, D, H, W, O)
        let out_channels = ys.dim(4)?;
        ys.permute((0, 4, 1, 2, 3))?
            .broadcast_add(&self.bias.reshape((1, out_channels, 1, 1, 1))?)
    }
}

/// The columns of [`Im2col`] from tensor operations (any device): the
/// padded volume's k³ shifted windows, concatenated along channels.
fn tensor_columns(block: &Tensor, k: usize, d0: usize, depth: usize) -> Result<Tensor> {
    let (batch, _, height, width, channels) = block.dims5()?;
    let pad = (k - 1) / 2;
    let padded = block
        .pad_with_zeros(1, pad, pad)?
        .pad_with_zeros(2, pad, pad)?
        .pad_with_zeros(3, pad, pad)?
        .narrow(1, d0, depth + k - 1)?;
    let mut taps = Vec::with_capacity(k * k * k);
    for a in 0..k {
        for b in 0..k {
            for c in 0..k {
                taps.push(
                    padded
                        .narrow(1, a, depth)?
                        .narrow(2, b, height)?
                        .narrow(3, c, width)?,
                );
            }
        }
    }
    Tensor::cat(&taps, 4)?.reshape((batch * depth * height * width, k * k * k * channels))
}

/// The column matrix of a k³ "same" convolution on CPU memory, as a candle
/// operation: input (batch, depth, height, width, channels) contiguous →
/// (batch · out_depth · height · width, k³ · channels), for output depths
/// `[d0, d0 + out_depth)`; each row holds k³ runs of C values (zeros outside
/// the volume), ordered (kd, kh, kw, channel). Rows fill in parallel. Its
/// gradient is [`Col2im`].
#[derive(Debug, Clone, Copy)]
struct Im2col {
    depth: usize,
    height: usize,
    width: usize,
    channels: usize,
    kernel: usize,
    d0: usize,
    out_depth: usize,
}

impl Im2col {
    fn row_len(&self) -> usize {
        self.kernel.pow(3) * self.channels
    }

    /// Calls `visit(row, offset in row, input offset)` for every tap of
    /// every output voxel of row range that lies inside the volume.
    fn source(&self, row: usize, batch_rows: usize) -> impl Iterator<Item = (usize, usize)> {
        let (dd, hh, ww, c, k) = (
            self.depth,
            self.height,
            self.width,
            self.channels,
            self.kernel,
        );
        let pad = (k - 1) / 2;
        let w = row % ww;
        let h = (row / ww) % hh;
        let d = self.d0 + (row / (ww * hh)) % self.out_depth;
        let b = row / batch_rows;
        (0..k * k * k).filter_map(move |tap| {
            let (a, bb, cc) = (tap / (k * k), (tap / k) % k, tap % k);
            let (z, y, x) = (d + a, h + bb, w + cc);
            let inside =
                z >= pad && z - pad < dd && y >= pad && y - pad < hh && x >= pad && x - pad < ww;
            inside.then(|| {
                (
                    tap * c,
                    (((b * dd + z - pad) * hh + y - pad) * ww + x - pad) * c,
                )
            })
        })
    }

    fn columns(&self, data: &[f32], batch: usize) -> Vec<f32> {
        use rayon::prelude::*;
        let c = self.channels;
        let batch_rows = self.out_depth * self.height * self.width;
        let mut columns = vec![0f32; batch * batch_rows * self.row_len()];
        columns
            .par_chunks_mut(self.row_len())
            .enumerate()
            .for_each(|(row, out)| {
                for (at, src) in self.source(row, batch_rows) {
                    out[at..at + c].copy_from_slice(&data[src..src + c]);
                }
            });
        columns
    }
}

fn cpu_f32<'a>(
    storage: &'a candle_core::CpuStorage,
    layout: &candle_core::Layout,
) -> Result<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("3-D convolution columns need a contiguous f32 input"),
    }
}

impl candle_core::CustomOp1 for Im2col {
    fn name(&self) -> &'static str {
        "im2col3d"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let data = cpu_f32(storage, layout)?;
        let batch = layout.dims()[0];
        let rows = batch * self.out_depth * self.height * self.width;
        Ok((
            candle_core::CpuStorage::F32(self.columns(data, batch)),
            (rows, self.row_len()).into(),
        ))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let grad = grad_res.contiguous()?.apply_op1_no_bwd(&Col2im {
            forward: *self,
            batch: arg.dim(0)?,
        })?;
        Ok(Some(grad.reshape(arg.shape())?))
    }
}

/// The gradient of [`Im2col`]: every input value sums the column entries
/// that copied it. Parallel over input voxels, each gathering its taps.
struct Col2im {
    forward: Im2col,
    batch: usize,
}

impl candle_core::CustomOp1 for Col2im {
    fn name(&self) -> &'static str {
        "col2im3d"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let columns = cpu_f32(storage, layout)?;
        let f = &self.forward;
        let (dd, hh, ww, c, k) = (f.depth, f.height, f.width, f.channels, f.kernel);
        let pad = (k - 1) / 2;
        let row_len = f.row_len();
        let mut grad = vec![0f32; self.batch * dd * hh * ww * c];
        grad.par_chunks_mut(c).enumerate().for_each(|(voxel, out)| {
            let x = voxel % ww;
            let y = (voxel / ww) % hh;
            let z = (voxel / (ww * hh)) % dd;
            let b = voxel / (ww * hh * dd);
            for tap in 0..k * k * k {
                let (a, bb, cc) = (tap / (k * k), (tap / k) % k, tap % k);
                // Output voxel (d, h, w) read this input at (d + a − pad, …).
                let (Some(d), Some(h), Some(w)) = (
                    (z + pad).checked_sub(a),
                    (y + pad).checked_sub(bb),
                    (x + pad).checked_sub(cc),
                ) else {
                    continue;
                };
                if d < f.d0 || d >= f.d0 + f.out_depth || h >= hh || w >= ww {
                    continue;
                }
                let row = ((b * f.out_depth + d - f.d0) * hh + h) * ww + w;
                let src = row * row_len + tap * c;
                for (o, v) in out.iter_mut().zip(&columns[src..src + c]) {
                    *o += v;
                }
            }
        });
        Ok((
            candle_core::CpuStorage::F32(grad),
            (self.batch, dd, hh, ww, c).into(),
        ))
    }
}

/// Transposed convolution with kernel 2 and stride 2 (doubles each axis),
/// with bias: every input voxel spreads to its 2×2×2 output block.
#[derive(Debug, Clone)]
pub struct UpConv3d {
    /// (in, out·8): weight (in, out, 2, 2, 2) flattened.
    weight: Tensor,
    bias: Tensor,
    out_channels: usize,
}

impl UpConv3d {
    /// Loads `weight` (in, out, 2, 2, 2) and `bias` (out).
    pub fn new(in_channels: usize, out_channels: usize, vb: VarBuilder) -> Result<UpConv3d> {
        let weight = vb
            .get((in_channels, out_channels, 2, 2, 2), "weight")?
            .reshape((in_channels, out_channels * 8))?;
        Ok(UpConv3d {
            weight,
            bias: vb.get(out_channels, "bias")?,
            out_channels,
        })
    }
}

impl UpConv3d {
    /// The weights packed for the CPU inference kernels, `norm` folded in.
    pub fn packed(&self, norm: &Norm) -> Result<PackedConv> {
        let in_channels = self.weight.dim(0)?;
        let weight = self
            .weight
            .reshape((in_channels, self.out_channels, 2, 2, 2))?;
        PackedConv::up(&weight, &self.bias, norm.scale_shift())
    }
}

impl Module for UpConv3d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (batch, channels, depth, height, width) = xs.dims5()?;
        let o = self.out_channels;
        let voxels = xs
            .permute((0, 2, 3, 4, 1))?
            .reshape((batch * depth * height * width, channels))?;
        let blocks = voxels.matmul(&self.weight)?; // (voxels, O·2·2·2)
        blocks
            .reshape(vec![batch, depth, height, width, o, 2, 2, 2])?
            .permute(vec![0, 4, 1, 5, 2, 6, 3, 7])?
            .reshape((batch, o, depth * 2, height * 2, width * 2))?
            .broadcast_add(&self.bias.reshape((1, o, 1, 1, 1))?)
    }
}

/// 2×2×2 max pooling with stride 2.
pub fn max_pool_2(xs: &Tensor) -> Result<Tensor> {
    let (batch, channels, depth, height, width) = xs.dims5()?;
    xs.reshape((batch * channels * depth / 2, 2, height / 2, 2, width / 2, 2))?
        .max(5)?
        .max(3)?
        .max(1)?
        .reshape((batch, channels, depth / 2, height / 2, width / 2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    /// Direct (quadruple loop) 3-D convolution for the check.
    fn direct(x: &[f32], w: &[f32], b: f32, size: usize, k: usize) -> Vec<f32> {
        let p = (k - 1) / 2;
        let at = |d: isize, h: isize, ww: isize| -> f32 {
            let s = size as isize;
            if d < 0 || h < 0 || ww < 0 || d >= s || h >= s || ww >= s {
                0.0
            } else {
                x[(d * s * s + h * s + ww) as usize]
            }
        };
        let mut out = vec![0.0; size * size * size];
        for d in 0..size {
            for h in 0..size {
                for ww in 0..size {
                    let mut acc = b;
                    for a in 0..k {
                        for bb in 0..k {
                            for c in 0..k {
                                let weight = w[a * k * k + bb * k + c];
                                acc += weight
                                    * at(
                                        (d + a) as isize - p as isize,
                                        (h + bb) as isize - p as isize,
                                        (ww + c) as isize - p as isize,
                                    );
                            }
                        }
                    }
                    out[d * size * size + h * size + ww] = acc;
                }
            }
        }
        out
    }

    #[test]
    fn conv3d_matches_a_direct_convolution() -> Result<()> {
        let device = Device::Cpu;
        let (size, k) = (5, 3);
        let x: Vec<f32> = (0..size * size * size)
            .map(|i| ((i * 37) % 11) as f32 - 5.0)
            .collect();
        let w: Vec<f32> = (0..k * k * k)
            .map(|i| ((i * 13) % 7) as f32 * 0.1 - 0.3)
            .collect();
        let weights = HashMap::from([
            (
                "weight".to_string(),
                Tensor::from_vec(w.clone(), (1, 1, k, k, k), &device)?,
            ),
            ("bias".to_string(), Tensor::new(&[0.25f32], &device)?),
        ]);
        let conv = Conv3d::new(
            1,
            1,
            k,
            VarBuilder::from_tensors(weights, DType::F32, &device),
        )?;
        let ys = conv.forward(&Tensor::from_vec(
            x.clone(),
            (1, 1, size, size, size),
            &device,
        )?)?;
        let expected = direct(&x, &w, 0.25, size, k);
        for (a, b) in ys.flatten_all()?.to_vec1::<f32>()?.iter().zip(&expected) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        Ok(())
    }

    #[test]
    fn up_conv_spreads_each_voxel_to_its_block() -> Result<()> {
        let device = Device::Cpu;
        // One input channel, one output channel, kernel values 1..8.
        let weights = HashMap::from([
            (
                "weight".to_string(),
                Tensor::arange(1f32, 9.0, &device)?.reshape((1, 1, 2, 2, 2))?,
            ),
            ("bias".to_string(), Tensor::new(&[0.5f32], &device)?),
        ]);
        let up = UpConv3d::new(1, 1, VarBuilder::from_tensors(weights, DType::F32, &device))?;
        let xs = Tensor::new(&[1f32, 10.0], &device)?.reshape((1, 1, 1, 1, 2))?;
        let ys = up.forward(&xs)?;
        assert_eq!(ys.dims(), &[1, 1, 2, 2, 4]);
        // out[0,0,i,j,2w+k] = x[w]·kernel[i,j,k] + 0.5
        let v = ys.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(v[0], 1.5); // i=j=k=0, w=0
        assert_eq!(v[1], 2.5); // k=1
        assert_eq!(v[2], 10.5); // w=1, k=0
        assert_eq!(v[15], 80.5); // i=j=k=1, w=1
        Ok(())
    }

    #[test]
    fn max_pool_takes_each_block_maximum() -> Result<()> {
        let device = Device::Cpu;
        let xs = Tensor::arange(0f32, 64.0, &device)?.reshape((1, 1, 4, 4, 4))?;
        let ys = max_pool_2(&xs)?;
        assert_eq!(
            ys.flatten_all()?.to_vec1::<f32>()?,
            vec![21.0, 23.0, 29.0, 31.0, 53.0, 55.0, 61.0, 63.0]
        );
        Ok(())
    }
}

#[cfg(test)]
mod column_tests {
    use super::*;
    use candle_core::{Device, Var};

    fn max_diff(x: &Tensor, y: &Tensor) -> f32 {
        (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    /// The whole-volume matrix form and the im2col form give the same
    /// outputs and the same gradients for input and weight.
    #[test]
    fn unrolled_and_column_convolutions_agree() {
        let device = Device::Cpu;
        for (shape, in_channels, out_channels) in [((4, 4, 4), 5, 3), ((2, 3, 2), 2, 4)] {
            let (depth, height, width) = shape;
            let input =
                Var::randn(0f32, 1f32, (3, in_channels, depth, height, width), &device).unwrap();
            let weight =
                Var::randn(0f32, 1f32, (out_channels, in_channels, 3, 3, 3), &device).unwrap();
            let conv = Conv3d {
                weight: weight.as_tensor().clone(),
                bias: Tensor::randn(0f32, 1f32, out_channels, &device).unwrap(),
                kernel: 3,
            };
            assert!(conv.unrolls(UNROLL_MIN_BATCH, depth * height * width));
            let unrolled = conv.forward_unrolled(input.as_tensor()).unwrap();
            let columns = conv.forward_columns(input.as_tensor()).unwrap();
            assert!(max_diff(&unrolled, &columns) < 1e-4);
            let probe = Tensor::randn(0f32, 1f32, unrolled.dims(), &device).unwrap();
            let grads = |ys: Tensor| {
                (ys * &probe)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap()
            };
            let (ga, gb) = (grads(unrolled), grads(columns));
            for var in [&input, &weight] {
                let (a, b) = (
                    ga.get(var.as_tensor()).unwrap(),
                    gb.get(var.as_tensor()).unwrap(),
                );
                assert!(
                    max_diff(a, b) < 1e-3,
                    "gradients differ by {}",
                    max_diff(a, b)
                );
            }
        }
    }

    /// The CPU gather and the tensor-operation columns agree, values and
    /// gradients, including a depth window.
    #[test]
    fn cpu_columns_and_their_gradient_match_tensor_operations() {
        let device = Device::Cpu;
        let (batch, depth, height, width, channels, k) = (2, 5, 4, 3, 2, 3);
        let input =
            Tensor::randn(0f32, 1f32, (batch, depth, height, width, channels), &device).unwrap();
        for (d0, out_depth) in [(0, depth), (1, 3)] {
            let op = Im2col {
                depth,
                height,
                width,
                channels,
                kernel: k,
                d0,
                out_depth,
            };
            let a = Var::from_tensor(&input).unwrap();
            let b = Var::from_tensor(&input).unwrap();
            let ours = a.as_tensor().apply_op1(op).unwrap();
            let theirs = tensor_columns(b.as_tensor(), k, d0, out_depth).unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            assert_eq!(max_diff(&ours, &theirs), 0.0);
            let weights = Tensor::randn(0f32, 1f32, ours.dims(), &device).unwrap();
            let ga = (ours * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gb = (theirs * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let (ga, gb) = (
                ga.get(a.as_tensor()).unwrap(),
                gb.get(b.as_tensor()).unwrap(),
            );
            assert!(
                max_diff(ga, gb) < 1e-5,
                "gradients differ by {}",
                max_diff(ga, gb)
            );
        }
    }
}
