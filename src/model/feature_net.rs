//! The per-view 2-D feature network: a ResNet-34 trunk with an FCN-8s skip
//! head (reference `Resnet34_8s_skip(num_classes=8)`): bias-free convolutions
//! with eval-mode batch norm, 1×1 score heads on layer2/3/4, coarse-to-fine
//! fusion by corner-aligned bilinear upsampling, and a final upsampling to the
//! input size. Input (B, 3, H, W) ImageNet-normalised RGB → (B, 8, H, W).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::layers::{BatchNorm, Conv2d};

/// Trunk shape: blocks per stage and their widths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FeatureNetConfig {
    /// Basic blocks in layer1..layer4.
    pub blocks: [usize; 4],
    /// Channels of layer1..layer4.
    pub widths: [usize; 4],
    /// Output descriptor channels.
    pub out_channels: usize,
}

impl FeatureNetConfig {
    /// The reference ResNet-34 with 8 output channels.
    pub fn reference() -> FeatureNetConfig {
        FeatureNetConfig {
            blocks: [3, 4, 6, 3],
            widths: [64, 128, 256, 512],
            out_channels: 8,
        }
    }
}

/// ResNet basic block: conv3×3(stride) → BN → ReLU → conv3×3 → BN, plus the
/// identity or a 1×1 strided projection, then ReLU.
#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    downsample: Option<(Conv2d, BatchNorm)>,
}

impl BasicBlock {
    fn new(
        in_channels: usize,
        out_channels: usize,
        stride: usize,
        vb: VarBuilder,
    ) -> Result<BasicBlock> {
        let downsample = if stride != 1 || in_channels != out_channels {
            Some((
                Conv2d::new(
                    in_channels,
                    out_channels,
                    1,
                    stride,
                    0,
                    false,
                    vb.pp("downsample.0"),
                )?,
                BatchNorm::new(out_channels, 2, vb.pp("downsample.1"))?,
            ))
        } else {
            None
        };
        Ok(BasicBlock {
            conv1: Conv2d::new(
                in_channels,
                out_channels,
                3,
                stride,
                1,
                false,
                vb.pp("conv1"),
            )?,
            bn1: BatchNorm::new(out_channels, 2, vb.pp("bn1"))?,
            conv2: Conv2d::new(out_channels, out_channels, 3, 1, 1, false, vb.pp("conv2"))?,
            bn2: BatchNorm::new(out_channels, 2, vb.pp("bn2"))?,
            downsample,
        })
    }
}

impl Module for BasicBlock {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let ys = self.bn1.forward(&self.conv1.forward(xs)?)?.relu()?;
        let ys = self.bn2.forward(&self.conv2.forward(&ys)?)?;
        let skip = match &self.downsample {
            Some((conv, bn)) => bn.forward(&conv.forward(xs)?)?,
            None => xs.clone(),
        };
        (ys + skip)?.relu()
    }
}

/// The feature network.
#[derive(Debug, Clone)]
pub struct FeatureNet {
    conv1: Conv2d,
    bn1: BatchNorm,
    layers: [Vec<BasicBlock>; 4],
    score_8s: Conv2d,
    score_16s: Conv2d,
    score_32s: Conv2d,
}

impl FeatureNet {
    /// Loads from checkpoint names under `vb` (reference: `feature_net.model`).
    pub fn new(config: &FeatureNetConfig, vb: VarBuilder) -> Result<FeatureNet> {
        let trunk = vb.pp("resnet34_32s");
        let mut in_channels = 64;
        let mut layers: [Vec<BasicBlock>; 4] = Default::default();
        for (stage, layer) in layers.iter_mut().enumerate() {
            let width = config.widths[stage];
            let stage_vb = trunk.pp(format!("layer{}", stage + 1));
            for block in 0..config.blocks[stage] {
                let stride = if stage > 0 && block == 0 { 2 } else { 1 };
                layer.push(BasicBlock::new(
                    in_channels,
                    width,
                    stride,
                    stage_vb.pp(block.to_string()),
                )?);
                in_channels = width;
            }
        }
        let out = config.out_channels;
        Ok(FeatureNet {
            conv1: Conv2d::new(3, 64, 7, 2, 3, false, trunk.pp("conv1"))?,
            bn1: BatchNorm::new(64, 2, trunk.pp("bn1"))?,
            layers,
            score_8s: Conv2d::new(config.widths[1], out, 1, 1, 0, true, vb.pp("score_8s"))?,
            score_16s: Conv2d::new(config.widths[2], out, 1, 1, 0, true, vb.pp("score_16s"))?,
            score_32s: Conv2d::new(config.widths[3], out, 1, 1, 0, true, vb.pp("score_32s"))?,
        })
    }

    fn stage(&self, index: usize, xs: &Tensor) -> Result<Tensor> {
        self.layers[index]
            .iter()
            .try_fold(xs.clone(), |x, block| block.forward(&x))
    }
}

impl Module for FeatureNet {
    /// (B, 3, H, W) → (B, out_channels, H, W).
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (_, _, height, width) = xs.dims4()?;
        let stem = self.bn1.forward(&self.conv1.forward(xs)?)?.relu()?;
        // 3×3 stride-2 max pool with padding 1: zero padding equals PyTorch's
        // −∞ padding here because the input is a ReLU output (≥ 0).
        let pooled = stem
            .pad_with_zeros(2, 1, 1)?
            .pad_with_zeros(3, 1, 1)?
            .max_pool2d_with_stride(3, 2)?;
        let x1 = self.stage(0, &pooled)?;
        let x2 = self.stage(1, &x1)?;
        let x3 = self.stage(2, &x2)?;
        let x4 = self.stage(3, &x3)?;
        let s8 = self.score_8s.forward(&x2)?;
        let s16 = self.score_16s.forward(&x3)?;
        let s32 = self.score_32s.forward(&x4)?;
        let up = |t: &Tensor, like: &Tensor| -> Result<Tensor> {
            let (_, _, h, w) = like.dims4()?;
            t.upsample_bilinear2d(h, w, true)
        };
        let s16 = (s16.clone() + up(&s32, &s16)?)?;
        let s8 = (s8.clone() + up(&s16, &s8)?)?;
        s8.upsample_bilinear2d(height, width, true)
    }
}
