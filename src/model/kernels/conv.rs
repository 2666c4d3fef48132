//! The V2V layers, and the feature net's 2-D layers (images as volumes of
//! depth 1), on packed weights. Volumes have zero columns on both sides of
//! every row, so that a convolution reads its x-neighbours without bounds
//! checks; rows above and below the volume are skipped, not read. Every output voxel's channels accumulate in registers
//! over taps and input channels (a direct convolution, tiles of voxels × 8
//! or 16 output channels, AVX2 + FMA where the CPU has them), and bias,
//! residual and ReLU are applied as the tile is written. Weights are packed
//! once, batch norm folded in.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use super::Volumes;

/// What happens to a convolution's result as it is written.
#[derive(Debug, Clone, Copy)]
pub enum Epilogue<'a> {
    /// Bias only.
    Linear,
    /// ReLU.
    Relu,
    /// Added to the volumes (same shape), then ReLU (a residual block).
    AddRelu(&'a Volumes),
    /// ReLU, then added to the volumes (an up-convolution onto its skip).
    ReluAdd(&'a Volumes),
}

impl Epilogue<'_> {
    fn check(&self, dims: [usize; 3], channels: usize, pad: usize, batch: usize) -> Result<()> {
        if let Epilogue::AddRelu(other) | Epilogue::ReluAdd(other) = self
            && (other.dims != dims
                || other.channels != channels
                || other.pad != pad
                || other.batch != batch)
        {
            candle_core::bail!(
                "residual volumes {:?}×{} (pad {}) do not match the output {dims:?}×{channels} (pad {pad})",
                other.dims,
                other.channels,
                other.pad
            );
        }
        Ok(())
    }
}

/// A k³ stride-1 "same" convolution, the 2×2×2 stride-2 transposed one (as
/// 8 interleaved 1³ convolutions) or a k×k 2-D convolution with a stride
/// and zero padding, packed for [`Volumes`]: weights (output block, tap,
/// input channel, output channel in the block), so that a tile reads its
/// block's weights as one contiguous run (a stride of all the output
/// channels would cross a memory page every few input channels at 256–512
/// of them, and the prefetcher stops at pages).
#[derive(Debug, Clone)]
pub struct PackedConv {
    kernel: usize,
    shape: Shape,
    in_channels: usize,
    out_channels: usize,
    /// Output channels padded to a multiple of the block.
    padded_out: usize,
    /// Output channels in a register block (8 or 16).
    block: usize,
    weights: Vec<f32>,
    bias: Vec<f32>,
}

/// Which convolution a [`PackedConv`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shape {
    /// k³, stride 1, "same".
    Cube,
    /// 2×2×2 transposed, stride 2.
    Up,
    /// k×k over (height, width) of depth-1 volumes.
    Planar { stride: usize, padding: usize },
}

/// Output channels in a register block: 16 where they divide, else 8.
fn block_of(out_channels: usize) -> usize {
    if out_channels.is_multiple_of(16) {
        16
    } else {
        8
    }
}

impl PackedConv {
    /// From a k³ convolution's weight (O, C, k, k, k) and bias (O), with an
    /// eval-mode batch norm's per-channel `scale` and `shift` folded in.
    pub fn conv(weight: &Tensor, bias: &Tensor, norm: Option<(&Tensor, &Tensor)>) -> Result<Self> {
        let (out_channels, in_channels, k, _, _) = weight.dims5()?;
        if k.is_multiple_of(2) {
            candle_core::bail!("a \"same\" convolution needs an odd kernel, got {k}");
        }
        // (O, C, taps) → (taps, C, O)
        let w = weight
            .reshape((out_channels, in_channels, k * k * k))?
            .permute((2, 1, 0))?
            .flatten_all()?
            .to_vec1::<f32>()?;
        Self::pack(k, Shape::Cube, in_channels, out_channels, w, bias, norm)
    }

    /// From a k×k 2-D convolution's weight (O, C, k, k) and bias (O, none
    /// for zero) with `stride` and zero `padding`, batch norm folded in;
    /// for images as volumes of depth 1.
    pub fn conv2d(
        weight: &Tensor,
        bias: Option<&Tensor>,
        norm: Option<(&Tensor, &Tensor)>,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let (out_channels, in_channels, k, _) = weight.dims4()?;
        if stride == 0 || padding >= k {
            candle_core::bail!("a {k}×{k} convolution with stride {stride} and padding {padding}");
        }
        let w = weight
            .reshape((out_channels, in_channels, k * k))?
            .permute((2, 1, 0))?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let zero = Tensor::zeros(out_channels, candle_core::DType::F32, weight.device())?;
        let shape = Shape::Planar { stride, padding };
        Self::pack(
            k,
            shape,
            in_channels,
            out_channels,
            w,
            bias.unwrap_or(&zero),
            norm,
        )
    }

    /// From a 2×2×2 stride-2 transposed convolution's weight (C, O, 2, 2, 2)
    /// and bias (O), batch norm folded in; tap = output sub-voxel (i, j, k).
    pub fn up(weight: &Tensor, bias: &Tensor, norm: Option<(&Tensor, &Tensor)>) -> Result<Self> {
        let (in_channels, out_channels, _, _, _) = weight.dims5()?;
        // (C, O, 8) → (8, C, O)
        let w = weight
            .reshape((in_channels, out_channels, 8))?
            .permute((2, 0, 1))?
            .flatten_all()?
            .to_vec1::<f32>()?;
        Self::pack(2, Shape::Up, in_channels, out_channels, w, bias, norm)
    }

    fn pack(
        kernel: usize,
        shape: Shape,
        in_channels: usize,
        out_channels: usize,
        w: Vec<f32>,
        bias: &Tensor,
        norm: Option<(&Tensor, &Tensor)>,
    ) -> Result<PackedConv> {
        let bias = bias.to_vec1::<f32>()?;
        let (scale, shift) = match norm {
            Some((scale, shift)) => (scale.to_vec1::<f32>()?, shift.to_vec1::<f32>()?),
            None => (vec![1.0; out_channels], vec![0.0; out_channels]),
        };
        let block = block_of(out_channels);
        let padded_out = out_channels.next_multiple_of(block);
        // Rows of (tap, input channel), each `out_channels` weights.
        let rows = w.len() / out_channels.max(1);
        let mut weights = vec![0f32; rows * padded_out];
        for (r, row) in w.chunks_exact(out_channels).enumerate() {
            for (o, (&weight, &scale)) in row.iter().zip(&scale).enumerate() {
                weights[((o / block) * rows + r) * block + o % block] = weight * scale;
            }
        }
        let mut folded = vec![0f32; padded_out];
        for o in 0..out_channels {
            folded[o] = bias[o] * scale[o] + shift[o];
        }
        Ok(PackedConv {
            kernel,
            shape,
            in_channels,
            out_channels,
            padded_out,
            block,
            weights,
            bias: folded,
        })
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    fn is_up(&self) -> bool {
        self.shape == Shape::Up
    }

    /// (depth, height, width) of the output for input dimensions `dims`.
    fn output_dims(&self, dims: [usize; 3]) -> [usize; 3] {
        match self.shape {
            Shape::Cube => dims,
            Shape::Up => dims.map(|n| 2 * n),
            Shape::Planar { stride, padding } => {
                let out = |n: usize| (n + 2 * padding).saturating_sub(self.kernel) / stride + 1;
                [1, out(dims[1]), out(dims[2])]
            }
        }
    }

    /// Zero columns each row of the input needs.
    fn input_pad(&self) -> usize {
        match self.shape {
            Shape::Cube => (self.kernel - 1) / 2,
            Shape::Up => 0,
            // Reads run from column −padding to width − 1 + padding.
            Shape::Planar { padding, .. } => padding,
        }
    }

    /// Multiply-adds of one application to `input` (taps inside the volume).
    pub fn macs(&self, input: &Volumes) -> u64 {
        let voxels = (input.batch * input.dims.iter().product::<usize>()) as u64;
        let per_voxel = (self.in_channels * self.out_channels) as u64;
        if self.is_up() {
            return voxels * 8 * per_voxel;
        }
        if let Shape::Planar { stride, padding } = self.shape {
            let [_, out_h, out_w] = self.output_dims(input.dims);
            let inside = |outputs: usize, n: usize| -> u64 {
                (0..outputs)
                    .map(|o| {
                        (0..self.kernel)
                            .filter(|&t| {
                                (o * stride + t).checked_sub(padding).is_some_and(|s| s < n)
                            })
                            .count() as u64
                    })
                    .sum()
            };
            return input.batch as u64
                * inside(out_h, input.dims[1])
                * inside(out_w, input.dims[2])
                * per_voxel;
        }
        let pad = (self.kernel - 1) / 2;
        let taps_inside = |n: usize| -> u64 {
            (0..n)
                .map(|i| {
                    (0..self.kernel)
                        .filter(|&t| (i + t).checked_sub(pad).is_some_and(|s| s < n))
                        .count() as u64
                })
                .sum()
        };
        let [d, h, w] = input.dims;
        input.batch as u64 * taps_inside(d) * taps_inside(h) * taps_inside(w) * per_voxel
    }

    fn check_input(&self, input: &Volumes) -> Result<()> {
        let pad = self.input_pad();
        let planar = matches!(self.shape, Shape::Planar { .. });
        if input.channels != self.in_channels || input.pad < pad || (planar && input.dims[0] != 1) {
            candle_core::bail!(
                "a {} of {} channels got {} channels in {:?} with rows padded by {} (needs {pad})",
                match self.shape {
                    Shape::Cube => format!("{}³ convolution", self.kernel),
                    Shape::Up => "up-convolution".into(),
                    Shape::Planar { .. } => format!("{0}×{0} 2-D convolution", self.kernel),
                },
                self.in_channels,
                input.channels,
                input.dims,
                input.pad,
            );
        }
        Ok(())
    }

    /// The layer applied to `input`, written with rows padded by `out_pad`:
    /// a "same" convolution keeps the dimensions, an up-convolution doubles
    /// them, a 2-D one strides over height and width.
    pub fn forward(&self, input: &Volumes, epilogue: Epilogue, out_pad: usize) -> Result<Volumes> {
        self.forward_using(input, epilogue, out_pad, fma_available())
    }

    /// [`Self::forward`] with AVX2 + FMA tiles (`simd`, where the CPU has
    /// them) or the portable loops.
    fn forward_using(
        &self,
        input: &Volumes,
        epilogue: Epilogue,
        out_pad: usize,
        simd: bool,
    ) -> Result<Volumes> {
        let fma = simd && fma_available();
        self.check_input(input)?;
        let dims = self.output_dims(input.dims);
        epilogue.check(dims, self.out_channels, out_pad, input.batch)?;
        let mut output = Volumes::zeros(input.batch, dims, self.out_channels, out_pad);
        let row_len = output.row_len() * self.out_channels;
        let width = input.dims[2].max(dims[2]);
        let layout = (output.dims, output.pad);
        output
            .data
            .par_chunks_mut(row_len)
            .enumerate()
            .for_each_init(
                || (Vec::new(), vec![0f32; 2 * width * self.padded_out]),
                |(taps, scratch), (row, out)| match self.shape {
                    Shape::Up => {
                        self.up_row(input, row, layout, taps, scratch, out, &epilogue, fma)
                    }
                    Shape::Cube => {
                        self.conv_row(input, row, out_pad, taps, scratch, out, &epilogue, fma)
                    }
                    Shape::Planar { stride, padding } => self.planar_row(
                        input,
                        row,
                        layout,
                        (stride, padding),
                        taps,
                        scratch,
                        out,
                        &epilogue,
                        fma,
                    ),
                },
            );
        Ok(output)
    }

    /// [`Volumes::soft_argmax`] of this layer's linear output on `input`
    /// without storing it: each row of logits is computed where the
    /// soft-argmax reads it, once for the maxima and once for the
    /// exponentials (a 1³ output layer of hundreds of channels writes far
    /// more than it multiplies). The same values as `forward` then
    /// `soft_argmax`.
    pub fn soft_argmax(&self, input: &Volumes, positions: &[[f32; 3]]) -> Result<Vec<[f32; 3]>> {
        if !matches!(self.shape, Shape::Cube) {
            candle_core::bail!("a soft-argmax of a layer's output needs a \"same\" convolution");
        }
        self.check_input(input)?;
        let rows = OutputRows {
            layer: self,
            input,
            fma: fma_available(),
        };
        super::soft_argmax_rows(&rows, input.batch, input.dims, self.out_channels, positions)
    }

    /// One output row `row` of a "same" convolution.
    #[allow(clippy::too_many_arguments)]
    fn conv_row(
        &self,
        input: &Volumes,
        row: usize,
        out_pad: usize,
        taps: &mut Vec<(usize, usize)>,
        scratch: &mut [f32],
        out: &mut [f32],
        epilogue: &Epilogue,
        fma: bool,
    ) {
        let [d, h, w] = input.dims;
        let (k, pad, cin) = (self.kernel, (self.kernel - 1) / 2, input.channels);
        let (b, z, y) = (row / (d * h), (row / h) % d, row % h);
        // Taps whose source row lies inside the volume: (input offset of
        // output voxel 0, weight row); x-neighbours outside read the row's
        // zero padding. A row's k x-taps are one contiguous run of k · cin
        // values in the input and in the weights: one tap each.
        taps.clear();
        for a in 0..k {
            let Some(zs) = (z + a).checked_sub(pad).filter(|&s| s < d) else {
                continue;
            };
            for bb in 0..k {
                let Some(ys) = (y + bb).checked_sub(pad).filter(|&s| s < h) else {
                    continue;
                };
                let first = input.at((b * d + zs) * h + ys, 0) - pad * cin;
                taps.push((first, (a * k + bb) * k * cin));
            }
        }
        let scratch = &mut scratch[..w * self.padded_out];
        self.accumulate(&input.data, k * cin, cin, taps, w, scratch, fma);
        let residual_row = row * (w + 2 * out_pad) * self.out_channels;
        for x in 0..w {
            let at = (out_pad + x) * self.out_channels;
            let sums = &scratch[x * self.padded_out..];
            self.write(sums, &mut out[at..], epilogue, residual_row + at);
        }
    }

    /// One output row `row` of a 2-D convolution of depth-1 volumes: output
    /// pixel (y, x) reads input pixels (y·stride + i − padding, x·stride +
    /// j − padding), zero outside.
    #[allow(clippy::too_many_arguments)]
    fn planar_row(
        &self,
        input: &Volumes,
        row: usize,
        (dims, out_pad): ([usize; 3], usize),
        (stride, padding): (usize, usize),
        taps: &mut Vec<(usize, usize)>,
        scratch: &mut [f32],
        out: &mut [f32],
        epilogue: &Epilogue,
        fma: bool,
    ) {
        let [_, h_in, _] = input.dims;
        let [_, h, w] = dims;
        let (k, cin) = (self.kernel, input.channels);
        let (b, y) = (row / h, row % h);
        taps.clear();
        for i in 0..k {
            let Some(ys) = (y * stride + i).checked_sub(padding).filter(|&s| s < h_in) else {
                continue;
            };
            // Output pixel 0 reads input columns −padding.. (in the zero
            // pad when negative): the row's k taps as one run of k · cin.
            let first = input.at(b * h_in + ys, 0) - padding * cin;
            taps.push((first, i * k * cin));
        }
        let scratch = &mut scratch[..w * self.padded_out];
        self.accumulate(&input.data, k * cin, stride * cin, taps, w, scratch, fma);
        let residual_row = row * (w + 2 * out_pad) * self.out_channels;
        for x in 0..w {
            let at = (out_pad + x) * self.out_channels;
            let sums = &scratch[x * self.padded_out..];
            self.write(sums, &mut out[at..], epilogue, residual_row + at);
        }
    }

    /// One voxel's outputs: sums + bias through the epilogue (`residual` =
    /// the voxel's offset in the epilogue's volumes).
    #[inline]
    fn write(&self, sums: &[f32], out: &mut [f32], epilogue: &Epilogue, residual: usize) {
        let n = self.out_channels;
        let biased = sums[..n].iter().zip(&self.bias[..n]).map(|(s, b)| s + b);
        let out = &mut out[..n];
        match epilogue {
            Epilogue::Linear => out.iter_mut().zip(biased).for_each(|(o, v)| *o = v),
            Epilogue::Relu => out
                .iter_mut()
                .zip(biased)
                .for_each(|(o, v)| *o = v.max(0.0)),
            Epilogue::AddRelu(other) => {
                let add = &other.data[residual..][..n];
                for ((o, v), a) in out.iter_mut().zip(biased).zip(add) {
                    *o = (v + a).max(0.0);
                }
            }
            Epilogue::ReluAdd(other) => {
                let add = &other.data[residual..][..n];
                for ((o, v), a) in out.iter_mut().zip(biased).zip(add) {
                    *o = v.max(0.0) + a;
                }
            }
        }
    }

    /// One output row `row` of a 2×2×2 stride-2 up-convolution: input row
    /// (z/2, y/2), each input voxel writing output voxels 2x and 2x + 1.
    #[allow(clippy::too_many_arguments)]
    fn up_row(
        &self,
        input: &Volumes,
        row: usize,
        (dims, out_pad): ([usize; 3], usize),
        taps: &mut Vec<(usize, usize)>,
        scratch: &mut [f32],
        out: &mut [f32],
        epilogue: &Epilogue,
        fma: bool,
    ) {
        let [d, h, w] = dims;
        let (b, z, y) = (row / (d * h), (row / h) % d, row % h);
        let [din, hin, win] = input.dims;
        debug_assert_eq!((din, hin), (d / 2, h / 2));
        let source = input.at((b * din + z / 2) * hin + y / 2, 0);
        let cin = input.channels;
        let out_channels = self.out_channels;
        let residual_row = row * (w + 2 * out_pad) * out_channels;
        for kx in 0..2 {
            let tap = ((z % 2) * 2 + y % 2) * 2 + kx;
            taps.clear();
            taps.push((source, tap * cin));
            let part = &mut scratch[kx * win * self.padded_out..][..win * self.padded_out];
            self.accumulate(&input.data, cin, cin, taps, win, part, fma);
        }
        for x in 0..w {
            let sums = &scratch[((x % 2) * win + x / 2) * self.padded_out..];
            let at = (out_pad + x) * out_channels;
            self.write(sums, &mut out[at..], epilogue, residual_row + at);
        }
    }

    /// scratch[x, o] = Σ over taps (input offset of voxel 0, weight row r)
    /// and i < `run` of input[offset + x·step + i] · weight[r + i, o], for
    /// `count` voxels `step` values apart (the input's channels, or a
    /// stride's multiple of them).
    #[allow(clippy::too_many_arguments)]
    fn accumulate(
        &self,
        input: &[f32],
        run: usize,
        step: usize,
        taps: &[(usize, usize)],
        count: usize,
        scratch: &mut [f32],
        fma: bool,
    ) {
        let job = Accumulation {
            input,
            run,
            step,
            taps,
            count,
            weights: &self.weights,
            padded_out: self.padded_out,
            block: self.block,
        };
        #[cfg(target_arch = "x86_64")]
        if fma {
            // SAFETY: `fma` is true only where the CPU has AVX2 and FMA
            // (`fma_available`).
            unsafe { job.run_avx2_fma(scratch) };
            return;
        }
        let _ = fma;
        job.run_portable(scratch);
    }
}

/// A layer's output rows, computed on demand for the soft-argmax.
struct OutputRows<'a> {
    layer: &'a PackedConv,
    input: &'a Volumes,
    fma: bool,
}

impl super::SoftArgmaxRows for OutputRows<'_> {
    /// Taps, the accumulation's scratch and the row's values.
    type Scratch = (Vec<(usize, usize)>, Vec<f32>, Vec<f32>);

    fn scratch(&self) -> Self::Scratch {
        let width = self.input.dims[2];
        (
            Vec::new(),
            vec![0f32; 2 * width * self.layer.padded_out],
            vec![0f32; width * self.layer.out_channels],
        )
    }

    fn row<'s>(&'s self, row: usize, scratch: &'s mut Self::Scratch) -> &'s [f32] {
        let (taps, sums, out) = scratch;
        let linear = Epilogue::Linear;
        self.layer
            .conv_row(self.input, row, 0, taps, sums, out, &linear, self.fma);
        out
    }
}

/// Whether this CPU has AVX2 and FMA (checked once by the standard library).
fn fma_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One row's accumulation ([`PackedConv::accumulate`]).
struct Accumulation<'a> {
    input: &'a [f32],
    /// Contiguous values read per tap and voxel (channels of one or more
    /// neighbouring input voxels).
    run: usize,
    /// Values from one voxel of the row to the next one read.
    step: usize,
    /// (input offset of voxel 0, first weight row).
    taps: &'a [(usize, usize)],
    count: usize,
    weights: &'a [f32],
    padded_out: usize,
    block: usize,
}

impl Accumulation<'_> {
    /// Tiles of 12 voxels × 8 output channels or 6 voxels × 16 (then
    /// smaller tiles for the rest): twelve accumulators, as many
    /// independent sums as keep both FMA units busy through their latency,
    /// with the weights and a broadcast in the 16 AVX registers.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2_fma(&self, scratch: &mut [f32]) {
        let wide = self.block == 16;
        for block in 0..self.padded_out / self.block {
            let mut x = 0;
            while x < self.count {
                let left = self.count - x;
                // SAFETY: the caller checked AVX2 and FMA; every tile stays
                // within `count` voxels (its slices are bounds-checked).
                unsafe {
                    match (wide, left) {
                        (true, 6..) => self.tile_avx2::<6, 2>(x, block, scratch),
                        (true, 4..) => self.tile_avx2::<4, 2>(x, block, scratch),
                        (true, _) => self.tile_avx2::<1, 2>(x, block, scratch),
                        (false, 12..) => self.tile_avx2::<12, 1>(x, block, scratch),
                        (false, 8..) => self.tile_avx2::<8, 1>(x, block, scratch),
                        (false, 4..) => self.tile_avx2::<4, 1>(x, block, scratch),
                        (false, _) => self.tile_avx2::<1, 1>(x, block, scratch),
                    }
                }
                x += match (wide, left) {
                    (true, 6..) => 6,
                    (false, 12..) => 12,
                    (false, 8..) => 8,
                    (_, 4..) => 4,
                    _ => 1,
                };
            }
        }
    }

    /// Voxels `x0..x0 + TX` × the output channels of block `block` (8·NB).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile_avx2<const TX: usize, const NB: usize>(
        &self,
        x0: usize,
        block: usize,
        scratch: &mut [f32],
    ) {
        use std::arch::x86_64::*;
        let (run, step) = (self.run, self.step);
        let width = 8 * NB;
        let rows = self.weights.len() / self.padded_out;
        let block_weights = &self.weights[block * rows * width..][..rows * width];
        let mut acc = [[_mm256_setzero_ps(); NB]; TX];
        for &(source, row) in self.taps {
            let voxels = &self.input[source + x0 * step..][..(TX - 1) * step + run];
            let weights = &block_weights[row * width..][..run * width];
            for c in 0..run {
                // SAFETY: `weights` holds 8·NB values from c·width on and
                // `voxels` the TX voxels' runs (both sliced above).
                unsafe {
                    let w: [__m256; NB] = std::array::from_fn(|j| {
                        _mm256_loadu_ps(weights.as_ptr().add(c * width + 8 * j))
                    });
                    for (t, sums) in acc.iter_mut().enumerate() {
                        let v = _mm256_set1_ps(*voxels.get_unchecked(t * step + c));
                        for (sum, w) in sums.iter_mut().zip(w) {
                            *sum = _mm256_fmadd_ps(v, w, *sum);
                        }
                    }
                }
            }
        }
        for (t, sums) in acc.iter().enumerate() {
            let out = &mut scratch[(x0 + t) * self.padded_out + block * width..][..width];
            for (j, sum) in sums.iter().enumerate() {
                // SAFETY: `out` holds 8·NB values.
                unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(8 * j), *sum) };
            }
        }
    }

    /// The same sums without SIMD intrinsics (other CPUs).
    fn run_portable(&self, scratch: &mut [f32]) {
        let width = self.block;
        let rows = self.weights.len() / self.padded_out;
        for x in 0..self.count {
            let sums = &mut scratch[x * self.padded_out..][..self.padded_out];
            sums.fill(0.0);
            for (sums, block_weights) in sums
                .chunks_exact_mut(width)
                .zip(self.weights.chunks_exact(rows * width))
            {
                for &(source, row) in self.taps {
                    let voxel = &self.input[source + x * self.step..][..self.run];
                    let weights = block_weights[row * width..].chunks_exact(width);
                    for (&v, w) in voxel.iter().zip(weights) {
                        for (sum, &w) in sums.iter_mut().zip(w) {
                            *sum += v * w;
                        }
                    }
                }
            }
        }
    }
}

/// 2×2×2 max pooling with stride 2, rows padded by `out_pad`.
pub fn max_pool_2(input: &Volumes, out_pad: usize) -> Volumes {
    let dims = input.dims.map(|n| n / 2);
    let [d, h, w] = dims;
    let c = input.channels;
    let mut output = Volumes::zeros(input.batch, dims, c, out_pad);
    let row_len = output.row_len() * c;
    output
        .data
        .par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(row, out)| {
            let (b, z, y) = (row / (d * h), (row / h) % d, row % h);
            let source = |dz: usize, dy: usize, x: usize| {
                let source_row = (b * input.dims[0] + 2 * z + dz) * input.dims[1] + 2 * y + dy;
                &input.data[input.at(source_row, x)..][..c]
            };
            for x in 0..w {
                let max = &mut out[(out_pad + x) * c..][..c];
                max.fill(f32::NEG_INFINITY);
                for (dz, dy, dx) in (0..8).map(|i| (i / 4, (i / 2) % 2, i % 2)) {
                    for (m, &v) in max.iter_mut().zip(source(dz, dy, 2 * x + dx)) {
                        *m = m.max(v);
                    }
                }
            }
        });
    output
}

/// 3×3 max pooling with stride 2 and zero padding 1 of depth-1 volumes
/// (the feature net's stem; rows of the input padded by at least 1), rows
/// padded by `out_pad`.
pub fn max_pool_3x3_2(input: &Volumes, out_pad: usize) -> Result<Volumes> {
    let [depth, h_in, w_in] = input.dims;
    if depth != 1 || input.pad == 0 {
        candle_core::bail!(
            "3×3 pooling needs depth-1 volumes with padded rows, got {:?} padded by {}",
            input.dims,
            input.pad
        );
    }
    let dims = [1, (h_in + 1) / 2, (w_in + 1) / 2];
    let [_, h, w] = dims;
    let c = input.channels;
    let mut output = Volumes::zeros(input.batch, dims, c, out_pad);
    let row_len = output.row_len() * c;
    output
        .data
        .par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(row, out)| {
            let (b, y) = (row / h, row % h);
            let rows: Vec<usize> = (0..3)
                .filter_map(|i| (2 * y + i).checked_sub(1).filter(|&s| s < h_in))
                .map(|s| b * h_in + s)
                .collect();
            // A row in the zero padding counts as zeros.
            let floor = if rows.len() < 3 {
                0.0
            } else {
                f32::NEG_INFINITY
            };
            for x in 0..w {
                let max = &mut out[(out_pad + x) * c..][..c];
                max.fill(floor);
                for &source in &rows {
                    // Columns 2x − 1 … 2x + 1; −1 and w_in are zero padding.
                    let first = input.at(source, 0) + 2 * x * c - c;
                    for j in 0..3 {
                        let tap = &input.data[first + j * c..][..c];
                        for (m, &v) in max.iter_mut().zip(tap) {
                            *m = m.max(v);
                        }
                    }
                }
            }
        });
    Ok(output)
}

#[cfg(test)]
mod tests {
    //! Every kernel against candle's path (`volume.rs`, `v2v.rs`) on random
    //! shapes and weights: kernel sizes 1, 3, 7, odd and tiny volumes and
    //! images, strides 1 and 2, channel counts that fill 16-wide, 8-wide and
    //! partial output blocks.
    use super::*;
    use crate::model::kernels::ROW_PAD;
    use crate::model::layers::Norm;
    use crate::model::v2v::V2vConfig;
    use crate::model::volume::{Conv3d, UpConv3d};
    use candle_core::Device;
    use candle_core::{DType, Module};
    use candle_nn::VarBuilder;
    use rand::{Rng, SeedableRng};
    use std::collections::HashMap;

    fn random(shape: &[usize], rng: &mut impl Rng) -> Result<Tensor> {
        let n = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(values, shape, &Device::Cpu)
    }

    fn builder(tensors: Vec<(&str, Tensor)>) -> VarBuilder<'static> {
        let map: HashMap<String, Tensor> = tensors
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        VarBuilder::from_tensors(map, DType::F32, &Device::Cpu)
    }

    /// Largest difference relative to the reference's largest magnitude.
    fn relative_error(fast: &Tensor, reference: &Tensor) -> Result<f32> {
        let scale = reference.abs()?.max_all()?.to_scalar::<f32>()?.max(1e-6);
        let diff = (fast - reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
        Ok(diff / scale)
    }

    fn norm(channels: usize, rng: &mut impl Rng) -> Result<Norm> {
        norm_of(channels, 3, rng)
    }

    /// Batch norm over `spatial` dimensions with random statistics.
    fn norm_of(channels: usize, spatial: usize, rng: &mut impl Rng) -> Result<Norm> {
        let positive = |rng: &mut _| -> Result<Tensor> { random(&[channels], rng)?.abs()? + 0.5 };
        let vb = builder(vec![
            ("weight", random(&[channels], rng)?),
            ("bias", random(&[channels], rng)?),
            ("running_mean", random(&[channels], rng)?),
            ("running_var", positive(rng)?),
        ]);
        Norm::new(true, channels, spatial, vb)
    }

    /// A k³ convolution of random weights and bias.
    fn random_conv(cin: usize, cout: usize, k: usize, rng: &mut impl Rng) -> Result<Conv3d> {
        let weight = random(&[cout, cin, k, k, k], rng)?;
        let bias = random(&[cout], rng)?;
        Conv3d::new(
            cin,
            cout,
            k,
            builder(vec![("weight", weight), ("bias", bias)]),
        )
    }

    #[test]
    fn a_layers_soft_argmax_is_that_of_its_stored_output() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        // (batch, dims, in, out, kernel): the global output layer's shape,
        // a 3³ layer, one voxel.
        for (batch, [d, h, w], cin, cout, k) in [
            (1, [6, 5, 7], 8, 341, 1),
            (2, [4, 3, 5], 5, 9, 3),
            (1, [1, 1, 1], 3, 4, 1),
        ] {
            let conv = random_conv(cin, cout, k, &mut rng)?;
            let packed = conv.packed(&norm(cout, &mut rng)?)?;
            let input =
                Volumes::from_tensor(&random(&[batch, cin, d, h, w], &mut rng)?, (k - 1) / 2)?;
            let positions: Vec<[f32; 3]> = (0..d * h * w)
                .map(|_| std::array::from_fn(|_| rng.random_range(-2.0..2.0)))
                .collect();
            let stored = packed
                .forward(&input, Epilogue::Linear, 0)?
                .soft_argmax(&positions)?;
            let fused = packed.soft_argmax(&input, &positions)?;
            assert_eq!(fused.len(), batch * cout);
            for (a, b) in fused.iter().flatten().zip(stored.iter().flatten()) {
                assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "{a} vs {b}");
            }
        }
        let up = PackedConv::up(
            &random(&[4, 4, 2, 2, 2], &mut rng)?,
            &random(&[4], &mut rng)?,
            None,
        )?;
        let input = Volumes::from_tensor(&random(&[1, 4, 2, 2, 2], &mut rng)?, 0)?;
        assert!(
            up.soft_argmax(&input, &[[0.0; 3]; 8]).is_err(),
            "not a same convolution"
        );
        Ok(())
    }

    #[test]
    fn convolutions_match_candle_on_random_shapes() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let cases = [
            // (batch, dims, in, out, kernel)
            (1, [5, 3, 6], 3, 8, 3),
            (2, [4, 4, 4], 24, 8, 3),
            (3, [2, 2, 2], 8, 16, 3),
            (2, [1, 1, 1], 16, 16, 3),
            (1, [3, 7, 5], 5, 10, 3),
            (1, [8, 8, 8], 16, 32, 1),
            (2, [4, 4, 4], 8, 341, 1),
            (1, [6, 5, 9], 4, 16, 7),
            // Rows long enough for the widest tiles and their tails.
            (1, [2, 3, 13], 6, 8, 3),
            (1, [2, 2, 17], 5, 32, 3),
        ];
        for (batch, [d, h, w], cin, cout, k) in cases {
            let conv = random_conv(cin, cout, k, &mut rng)?;
            let bn = norm(cout, &mut rng)?;
            let xs = random(&[batch, cin, d, h, w], &mut rng)?;
            let residual = random(&[batch, cout, d, h, w], &mut rng)?;
            let packed = conv.packed(&bn)?;
            let input = Volumes::from_tensor(&xs, (k - 1) / 2)?;
            let linear = bn.forward(&conv.forward(&xs)?)?;
            let with_residual = Volumes::from_tensor(&residual, ROW_PAD)?;
            for (epilogue, expected) in [
                (Epilogue::Linear, linear.clone()),
                (Epilogue::Relu, linear.relu()?),
                (
                    Epilogue::AddRelu(&with_residual),
                    (&linear + &residual)?.relu()?,
                ),
                (
                    Epilogue::ReluAdd(&with_residual),
                    (linear.relu()? + &residual)?,
                ),
            ] {
                for simd in [true, false] {
                    let fast = packed
                        .forward_using(&input, epilogue, ROW_PAD, simd)?
                        .to_tensor(&Device::Cpu)?;
                    let error = relative_error(&fast, &expected)?;
                    assert!(
                        error < 1e-5,
                        "{k}³ conv {cin}→{cout} on {batch}×{d}×{h}×{w}, {epilogue:?}, simd {simd}: relative error {error}"
                    );
                }
            }
        }
        Ok(())
    }

    #[test]
    fn planar_convolutions_and_pooling_match_candle() -> Result<()> {
        use crate::model::layers::Conv2d;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let cases = [
            // (batch, height, width, in, out, kernel, stride, padding, bias)
            (2, 19, 26, 3, 8, 7, 2, 3, true),
            (1, 9, 7, 8, 16, 3, 1, 1, false),
            (3, 10, 13, 16, 24, 3, 2, 1, false),
            (1, 5, 6, 16, 24, 1, 2, 0, false),
            (2, 4, 5, 24, 8, 1, 1, 0, true),
            (1, 1, 1, 8, 8, 3, 1, 1, false),
        ];
        for (batch, h, w, cin, cout, k, stride, padding, biased) in cases {
            let mut tensors = vec![("weight", random(&[cout, cin, k, k], &mut rng)?)];
            if biased {
                tensors.push(("bias", random(&[cout], &mut rng)?));
            }
            let conv = Conv2d::new(cin, cout, k, stride, padding, biased, builder(tensors))?;
            let bn = norm_of(cout, 2, &mut rng)?;
            let xs = random(&[batch, cin, h, w], &mut rng)?;
            let expected = bn.forward(&conv.forward(&xs)?)?.relu()?;
            let input = Volumes::from_tensor(&xs.unsqueeze(2)?, padding.max(1))?;
            for simd in [true, false] {
                let fast = conv
                    .packed(&bn)?
                    .forward_using(&input, Epilogue::Relu, ROW_PAD, simd)?
                    .to_tensor(&Device::Cpu)?
                    .squeeze(2)?;
                let error = relative_error(&fast, &expected)?;
                assert!(
                    error < 1e-5,
                    "{k}×{k}/{stride} conv {cin}→{cout} on {batch}×{h}×{w}, simd {simd}: {error}"
                );
            }

            // The stem's pooling follows a ReLU: zero padding as candle's path.
            let activations = xs.relu()?;
            let expected = crate::model::feature_net::max_pool_3x3_stride_2(&activations)?;
            let pooled = max_pool_3x3_2(&Volumes::from_tensor(&activations.unsqueeze(2)?, 1)?, 0)?
                .to_tensor(&Device::Cpu)?
                .squeeze(2)?;
            assert_eq!(
                pooled.flatten_all()?.to_vec1::<f32>()?,
                expected.flatten_all()?.to_vec1::<f32>()?,
                "3×3/2 pooling on {batch}×{cin}×{h}×{w}"
            );
        }
        Ok(())
    }

    #[test]
    fn up_convolution_and_pooling_match_candle() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        for (batch, [d, h, w], cin, cout) in [
            (2, [2, 2, 2], 16, 8),
            (1, [4, 3, 5], 32, 32),
            (3, [1, 1, 1], 16, 16),
        ] {
            let up = UpConv3d::new(
                cin,
                cout,
                builder(vec![
                    ("weight", random(&[cin, cout, 2, 2, 2], &mut rng)?),
                    ("bias", random(&[cout], &mut rng)?),
                ]),
            )?;
            let bn = norm(cout, &mut rng)?;
            let xs = random(&[batch, cin, d, h, w], &mut rng)?;
            let expected = bn.forward(&up.forward(&xs)?)?.relu()?;
            for simd in [true, false] {
                let fast = up
                    .packed(&bn)?
                    .forward_using(
                        &Volumes::from_tensor(&xs, 0)?,
                        Epilogue::Relu,
                        ROW_PAD,
                        simd,
                    )?
                    .to_tensor(&Device::Cpu)?;
                let error = relative_error(&fast, &expected)?;
                assert!(
                    error < 1e-5,
                    "up {cin}→{cout} on {d}×{h}×{w}, simd {simd}: {error}"
                );
            }

            let pooled_input = random(&[batch, cin, 2 * d, 2 * h, 2 * w], &mut rng)?;
            let expected = crate::model::volume::max_pool_2(&pooled_input)?;
            let fast =
                max_pool_2(&Volumes::from_tensor(&pooled_input, 1)?, 0).to_tensor(&Device::Cpu)?;
            assert_eq!(
                fast.flatten_all()?.to_vec1::<f32>()?,
                expected.flatten_all()?.to_vec1::<f32>()?
            );
        }
        Ok(())
    }

    #[test]
    fn packed_networks_match_candle() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut with_norm = V2vConfig::lite_local();
        with_norm.batch_norm = true;
        let mut seven = V2vConfig::lite_global(20);
        seven.stem_kernel = 7;
        for (config, batch, dim) in [
            (V2vConfig::lite_local(), 5, 4),
            (with_norm, 3, 4),
            (V2vConfig::lite_global(341), 1, 16),
            (seven, 2, 8),
        ] {
            let net = crate::model::v2v::random_v2v(&config, &mut rng)?;
            let xs = random(&[batch, config.in_channels, dim, dim, dim], &mut rng)?;
            let expected = net.forward(&xs)?;
            let fast = net.packed_for_cpu()?.forward(&xs)?;
            assert_eq!(fast.dims(), expected.dims());
            let error = relative_error(&fast, &expected)?;
            assert!(
                error < 1e-4,
                "{config:?} on {batch}×{dim}³: relative error {error}"
            );
        }
        Ok(())
    }
}
