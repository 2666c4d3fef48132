//! Small building blocks shared by the networks: eval-mode batch norm and
//! biased convolutions, loaded from checkpoint names with a `VarBuilder`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// PyTorch's BatchNorm epsilon.
pub const BATCH_NORM_EPS: f64 = 1e-5;

/// Eval-mode batch norm over channel dimension 1 (running statistics),
/// folded into a per-channel scale and shift.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    scale: Tensor,
    shift: Tensor,
    spatial_dims: usize,
}

impl BatchNorm {
    /// Loads `weight`, `bias`, `running_mean`, `running_var` of `channels`
    /// channels, for inputs with `spatial_dims` dimensions after the channel.
    pub fn new(channels: usize, spatial_dims: usize, vb: VarBuilder) -> Result<BatchNorm> {
        let weight = vb.get(channels, "weight")?;
        let bias = vb.get(channels, "bias")?;
        let mean = vb.get(channels, "running_mean")?;
        let var = vb.get(channels, "running_var")?;
        let scale = weight.div(&(var + BATCH_NORM_EPS)?.sqrt()?)?;
        let shift = bias.sub(&mean.mul(&scale)?)?;
        Ok(BatchNorm {
            scale,
            shift,
            spatial_dims,
        })
    }

    fn broadcastable(&self, t: &Tensor) -> Result<Tensor> {
        let mut shape = vec![1, t.dim(0)?];
        shape.extend(std::iter::repeat_n(1, self.spatial_dims));
        t.reshape(shape)
    }
}

impl Module for BatchNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        xs.broadcast_mul(&self.broadcastable(&self.scale)?)?
            .broadcast_add(&self.broadcastable(&self.shift)?)
    }
}

/// Batch norm where the architecture has it, identity where it does not
/// (the lite networks train without normalisation).
#[derive(Debug, Clone)]
pub struct Norm(Option<BatchNorm>);

impl Norm {
    /// No normalisation.
    pub fn none() -> Norm {
        Norm(None)
    }

    /// The folded per-channel (scale, shift), if there is a batch norm.
    pub fn scale_shift(&self) -> Option<(&Tensor, &Tensor)> {
        self.0.as_ref().map(|bn| (&bn.scale, &bn.shift))
    }

    /// Loads a [`BatchNorm`] if `enabled`.
    pub fn new(
        enabled: bool,
        channels: usize,
        spatial_dims: usize,
        vb: VarBuilder,
    ) -> Result<Norm> {
        Ok(Norm(if enabled {
            Some(BatchNorm::new(channels, spatial_dims, vb)?)
        } else {
            None
        }))
    }
}

impl Module for Norm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match &self.0 {
            Some(bn) => bn.forward(xs),
            None => Ok(xs.clone()),
        }
    }
}

/// A 2-D convolution, optionally biased.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    /// Loads `weight` (out, in, k, k) and, if `bias`, `bias` (out).
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        bias: bool,
        vb: VarBuilder,
    ) -> Result<Conv2d> {
        let weight = vb.get((out_channels, in_channels, kernel, kernel), "weight")?;
        let bias = if bias {
            Some(vb.get(out_channels, "bias")?)
        } else {
            None
        };
        Ok(Conv2d {
            weight,
            bias,
            stride,
            padding,
        })
    }
}

impl Conv2d {
    /// The weights packed for the CPU inference kernels, `norm` folded in.
    pub fn packed(&self, norm: &Norm) -> Result<crate::model::kernels::PackedConv> {
        crate::model::kernels::PackedConv::conv2d(
            &self.weight,
            self.bias.as_ref(),
            norm.scale_shift(),
            self.stride,
            self.padding,
        )
    }
}

impl Module for Conv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let ys = xs.conv2d(&self.weight, self.padding, self.stride, 1, 1)?;
        match &self.bias {
            Some(bias) => ys.broadcast_add(&bias.reshape((1, bias.dim(0)?, 1, 1))?),
            None => Ok(ys),
        }
    }
}
