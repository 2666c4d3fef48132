//! 3-D layers for the V2V networks, composed from candle operations (candle
//! has no conv3d): a k³ convolution is the sum over its k depth taps of 2-D
//! convolutions with depth folded into the batch; the 2×2×2 stride-2
//! transposed convolution is one matrix product per voxel; 2×2×2 max pooling
//! is a reshape and two maxima. Layout (B, C, D, H, W) throughout; the same
//! code runs forward and backward on any candle device.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// A k×k×k convolution, stride 1, padding (k−1)/2, with bias.
#[derive(Debug, Clone)]
pub struct Conv3d {
    /// Per depth tap t, the (out, in, k, k) 2-D kernel.
    taps: Vec<Tensor>,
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
        let weight = vb.get(
            (out_channels, in_channels, kernel, kernel, kernel),
            "weight",
        )?;
        let taps = (0..kernel)
            .map(|t| weight.narrow(2, t, 1)?.squeeze(2)?.contiguous())
            .collect::<Result<_>>()?;
        Ok(Conv3d {
            taps,
            bias: vb.get(out_channels, "bias")?,
            kernel,
        })
    }
}

impl Module for Conv3d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (batch, channels, depth, height, width) = xs.dims5()?;
        let pad = (self.kernel - 1) / 2;
        let padded = if pad > 0 {
            xs.pad_with_zeros(2, pad, pad)?
        } else {
            xs.clone()
        };
        let mut sum: Option<Tensor> = None;
        for (t, kernel) in self.taps.iter().enumerate() {
            // Depth slices t..t+D, depth folded into the batch: (B·D, C, H, W).
            let slices = padded
                .narrow(2, t, depth)?
                .permute((0, 2, 1, 3, 4))?
                .reshape((batch * depth, channels, height, width))?;
            let ys = slices.conv2d(kernel, pad, 1, 1, 1)?;
            sum = Some(match sum {
                Some(acc) => (acc + ys)?,
                None => ys,
            });
        }
        let ys = sum.expect("a kernel has at least one tap");
        let out_channels = ys.dim(1)?;
        ys.reshape((batch, depth, out_channels, height, width))?
            .permute((0, 2, 1, 3, 4))?
            .broadcast_add(&self.bias.reshape((1, out_channels, 1, 1, 1))?)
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
