//! The per-view 2-D feature network: a ResNet-34 trunk with an FCN-8s skip
//! head (reference `Resnet34_8s_skip(num_classes=8)`): bias-free convolutions
//! with eval-mode batch norm, 1×1 score heads on layer2/3/4, coarse-to-fine
//! fusion by corner-aligned bilinear upsampling, and a final upsampling to the
//! input size. Input (B, 3, H, W) ImageNet-normalised RGB → (B, 8, H, W).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::kernels::{Epilogue, PackedConv, ROW_PAD, Volumes, max_pool_3x3_2};
use super::layers::{Conv2d, Norm};

/// Trunk shape: blocks per stage and their widths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FeatureNetConfig {
    /// Basic blocks in layer1..layer4.
    pub blocks: [usize; 4],
    /// Channels of layer1..layer4.
    pub widths: [usize; 4],
    /// Output descriptor channels.
    pub out_channels: usize,
    /// Channels of the 7×7 stem (64 in ResNet-34).
    #[serde(default = "resnet_stem_width")]
    pub stem_width: usize,
    /// Batch norm after every trunk convolution (bias-free convolutions);
    /// without it the convolutions carry biases.
    #[serde(default = "super::yes")]
    pub batch_norm: bool,
    /// The input is zero-padded (bottom, right) to a multiple of this and
    /// the output cropped back: every strided convolution then halves both
    /// axes exactly (candle's convolution gradient needs that).
    #[serde(default = "unpadded")]
    pub pad_to_multiple: usize,
}

fn unpadded() -> usize {
    1
}

fn resnet_stem_width() -> usize {
    64
}

impl FeatureNetConfig {
    /// The reference ResNet-34 with 8 output channels.
    pub fn reference() -> FeatureNetConfig {
        FeatureNetConfig {
            blocks: [3, 4, 6, 3],
            widths: [64, 128, 256, 512],
            out_channels: 8,
            stem_width: 64,
            batch_norm: true,
            pad_to_multiple: 1,
        }
    }

    /// The lite trunk: one block per stage, narrow, no batch norm.
    pub fn lite() -> FeatureNetConfig {
        FeatureNetConfig {
            blocks: [1, 1, 1, 1],
            widths: [16, 32, 64, 64],
            out_channels: 8,
            stem_width: 16,
            batch_norm: false,
            pad_to_multiple: 32,
        }
    }
}

/// ResNet basic block: conv3×3(stride) → BN → ReLU → conv3×3 → BN, plus the
/// identity or a 1×1 strided projection, then ReLU.
#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: Norm,
    conv2: Conv2d,
    bn2: Norm,
    downsample: Option<(Conv2d, Norm)>,
}

impl BasicBlock {
    fn new(
        in_channels: usize,
        out_channels: usize,
        stride: usize,
        batch_norm: bool,
        vb: VarBuilder,
    ) -> Result<BasicBlock> {
        let bias = !batch_norm;
        let downsample = if stride != 1 || in_channels != out_channels {
            Some((
                Conv2d::new(
                    in_channels,
                    out_channels,
                    1,
                    stride,
                    0,
                    bias,
                    vb.pp("downsample.0"),
                )?,
                Norm::new(batch_norm, out_channels, 2, vb.pp("downsample.1"))?,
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
                bias,
                vb.pp("conv1"),
            )?,
            bn1: Norm::new(batch_norm, out_channels, 2, vb.pp("bn1"))?,
            conv2: Conv2d::new(out_channels, out_channels, 3, 1, 1, bias, vb.pp("conv2"))?,
            bn2: Norm::new(batch_norm, out_channels, 2, vb.pp("bn2"))?,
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
    bn1: Norm,
    layers: [Vec<BasicBlock>; 4],
    score_8s: Conv2d,
    score_16s: Conv2d,
    score_32s: Conv2d,
    pad_to_multiple: usize,
    /// The same weights packed for the CPU inference kernels, once packed.
    packed: Option<std::sync::Arc<PackedFeatureNet>>,
}

/// A basic block's convolutions, batch norm folded in.
#[derive(Debug)]
struct PackedBlock {
    conv1: PackedConv,
    conv2: PackedConv,
    downsample: Option<PackedConv>,
}

/// The trunk and score heads on packed weights (`model::kernels`): images
/// channels-last, bias, batch norm, ReLU and the residual fused into each
/// convolution's write.
#[derive(Debug)]
struct PackedFeatureNet {
    conv1: PackedConv,
    layers: [Vec<PackedBlock>; 4],
    scores: [PackedConv; 3],
}

impl PackedFeatureNet {
    fn new(net: &FeatureNet) -> Result<PackedFeatureNet> {
        let block = |b: &BasicBlock| -> Result<PackedBlock> {
            Ok(PackedBlock {
                conv1: b.conv1.packed(&b.bn1)?,
                conv2: b.conv2.packed(&b.bn2)?,
                downsample: match &b.downsample {
                    Some((conv, bn)) => Some(conv.packed(bn)?),
                    None => None,
                },
            })
        };
        let mut layers: [Vec<PackedBlock>; 4] = Default::default();
        for (packed, layer) in layers.iter_mut().zip(&net.layers) {
            *packed = layer.iter().map(block).collect::<Result<_>>()?;
        }
        Ok(PackedFeatureNet {
            conv1: net.conv1.packed(&net.bn1)?,
            layers,
            scores: [
                net.score_8s.packed(&Norm::none())?,
                net.score_16s.packed(&Norm::none())?,
                net.score_32s.packed(&Norm::none())?,
            ],
        })
    }

    /// (B, 3, H, W) on the CPU → (B, out, H, W), the input zero-extended
    /// at the bottom and right to multiples of `multiple` as on candle's
    /// path (and the output cropped back).
    fn forward(&self, xs: &Tensor, multiple: usize) -> Result<Tensor> {
        let (_, _, height, width) = xs.dims4()?;
        let padded = [
            1,
            height.next_multiple_of(multiple),
            width.next_multiple_of(multiple),
        ];
        let input = Volumes::from_tensor_extended(&xs.unsqueeze(2)?, STEM_PAD, padded)?;
        let [s8, s16, s32] = self.scores(&input, xs.device())?;
        let up = |t: &Tensor, like: &Tensor| -> Result<Tensor> {
            let (_, _, h, w) = like.dims4()?;
            resize_aligned_on_cpu(t, (h, w), (h, w))
        };
        let s16 = (s16.clone() + up(&s32, &s16)?)?;
        let s8 = (s8.clone() + up(&s16, &s8)?)?;
        resize_aligned_on_cpu(&s8, (padded[1], padded[2]), (height, width))
    }

    /// The score heads' maps of `input` (images as depth-1 volumes) at 1/8,
    /// 1/16 and 1/32 of its size, (B, out, h, w) each.
    fn scores(&self, input: &Volumes, device: &candle_core::Device) -> Result<[Tensor; 3]> {
        let stem = self.conv1.forward(&input, Epilogue::Relu, ROW_PAD)?;
        let mut x = max_pool_3x3_2(&stem, ROW_PAD)?;
        let mut outputs = Vec::with_capacity(3);
        for (stage, layer) in self.layers.iter().enumerate() {
            for block in layer {
                let y = block.conv1.forward(&x, Epilogue::Relu, ROW_PAD)?;
                x = match &block.downsample {
                    Some(downsample) => {
                        let skip = downsample.forward(&x, Epilogue::Linear, ROW_PAD)?;
                        block.conv2.forward(&y, Epilogue::AddRelu(&skip), ROW_PAD)?
                    }
                    None => block.conv2.forward(&y, Epilogue::AddRelu(&x), ROW_PAD)?,
                };
            }
            if stage >= 1 {
                let score = self.scores[stage - 1].forward(&x, Epilogue::Linear, 0)?;
                outputs.push(score.to_tensor(device)?.squeeze(2)?);
            }
        }
        let [s8, s16, s32]: [Tensor; 3] = outputs
            .try_into()
            .map_err(|_| candle_core::Error::Msg("three score heads".into()))?;
        Ok([s8, s16, s32])
    }
}

/// Zero columns beside each input row: the 7×7 stem pads by 3.
const STEM_PAD: usize = 3;

impl FeatureNet {
    /// Loads from checkpoint names under `vb` (reference: `feature_net.model`).
    pub fn new(config: &FeatureNetConfig, vb: VarBuilder) -> Result<FeatureNet> {
        let trunk = vb.pp("resnet34_32s");
        let mut in_channels = config.stem_width;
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
                    config.batch_norm,
                    stage_vb.pp(block.to_string()),
                )?);
                in_channels = width;
            }
        }
        let out = config.out_channels;
        Ok(FeatureNet {
            conv1: Conv2d::new(
                3,
                config.stem_width,
                7,
                2,
                3,
                !config.batch_norm,
                trunk.pp("conv1"),
            )?,
            bn1: Norm::new(config.batch_norm, config.stem_width, 2, trunk.pp("bn1"))?,
            layers,
            score_8s: Conv2d::new(config.widths[1], out, 1, 1, 0, true, vb.pp("score_8s"))?,
            score_16s: Conv2d::new(config.widths[2], out, 1, 1, 0, true, vb.pp("score_16s"))?,
            score_32s: Conv2d::new(config.widths[3], out, 1, 1, 0, true, vb.pp("score_32s"))?,
            pad_to_multiple: config.pad_to_multiple.max(1),
            packed: None,
        })
    }

    /// The network on weights packed for the CPU inference kernels, which
    /// its forward pass then uses for CPU inputs (inference only: the
    /// packed weights do not follow training), or on candle's path
    /// (`packed` false).
    pub fn with_packing(&self, packed: bool) -> Result<FeatureNet> {
        Ok(FeatureNet {
            packed: if packed {
                Some(std::sync::Arc::new(PackedFeatureNet::new(self)?))
            } else {
                None
            },
            ..self.clone()
        })
    }

    /// The score heads' maps at 1/8, 1/16 and 1/32 of the input's size.
    fn scores(&self, xs: &Tensor) -> Result<[Tensor; 3]> {
        let stem = self.bn1.forward(&self.conv1.forward(xs)?)?.relu()?;
        let pooled = max_pool_3x3_stride_2(&stem)?;
        let x1 = self.stage(0, &pooled)?;
        let x2 = self.stage(1, &x1)?;
        let x3 = self.stage(2, &x2)?;
        let x4 = self.stage(3, &x3)?;
        Ok([
            self.score_8s.forward(&x2)?,
            self.score_16s.forward(&x3)?,
            self.score_32s.forward(&x4)?,
        ])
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
        if let Some(packed) = &self.packed
            && xs.device().is_cpu()
        {
            return packed.forward(xs, self.pad_to_multiple);
        }
        let (_, _, height, width) = xs.dims4()?;
        let m = self.pad_to_multiple;
        if m > 1 && (height % m != 0 || width % m != 0) {
            let padded = xs
                .pad_with_zeros(2, 0, height.next_multiple_of(m) - height)?
                .pad_with_zeros(3, 0, width.next_multiple_of(m) - width)?;
            return self
                .forward(&padded)?
                .narrow(2, 0, height)?
                .narrow(3, 0, width)?
                .contiguous();
        }
        let [s8, s16, s32] = self.scores(xs)?;
        let up = |t: &Tensor, like: &Tensor| -> Result<Tensor> {
            let (_, _, h, w) = like.dims4()?;
            upsample_bilinear_aligned(t, h, w)
        };
        let s16 = (s16.clone() + up(&s32, &s16)?)?;
        let s8 = (s8.clone() + up(&s16, &s8)?)?;
        upsample_bilinear_aligned(&s8, height, width)
    }
}

/// 3×3 max pooling, stride 2, padding 1, of a ReLU output (≥ 0, so zero
/// padding equals PyTorch's −∞ padding): the maximum of nine shifted copies,
/// then every second row and column. Differentiable (candle's pooling
/// backward needs kernel = stride).
pub(crate) fn max_pool_3x3_stride_2(xs: &Tensor) -> Result<Tensor> {
    let (batch, channels, height, width) = xs.dims4()?;
    let padded = xs.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    let mut pooled: Option<Tensor> = None;
    for dy in 0..3 {
        for dx in 0..3 {
            let tap = padded.narrow(2, dy, height)?.narrow(3, dx, width)?;
            pooled = Some(match pooled {
                Some(m) => m.maximum(&tap)?,
                None => tap,
            });
        }
    }
    let pooled = pooled.expect("nine taps");
    // Pad to even sizes, then keep the even rows and columns.
    let pooled = pooled
        .pad_with_zeros(2, 0, height % 2)?
        .pad_with_zeros(3, 0, width % 2)?;
    let (h2, w2) = (height.div_ceil(2), width.div_ceil(2));
    pooled
        .reshape((batch, channels, h2, 2, w2, 2))?
        .narrow(3, 0, 1)?
        .narrow(5, 0, 1)?
        .reshape((batch, channels, h2, w2))
}

/// Bilinear resize with `align_corners=True` (corner pixels map to corner
/// pixels) as two products with interpolation matrices: differentiable
/// (candle's `upsample_bilinear2d` has no backward).
fn upsample_bilinear_aligned(xs: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let (_, _, h, w) = xs.dims4()?;
    let rows = interpolation_matrix(h, height, xs.device())?; // (height, h)
    let columns = interpolation_matrix(w, width, xs.device())?; // (width, w)
    xs.broadcast_matmul(&columns.t()?)?
        .transpose(2, 3)?
        .broadcast_matmul(&rows.t()?)?
        .transpose(2, 3)?
        .contiguous()
}

/// (out, in) weights of corner-aligned linear interpolation from `input`
/// samples to `output` samples (source position `o·(in − 1)/(out − 1)`).
fn interpolation_matrix(
    input: usize,
    output: usize,
    device: &candle_core::Device,
) -> Result<Tensor> {
    let mut weights = vec![0f32; output * input];
    for (o, (i0, i1, f)) in aligned_taps(input, output).into_iter().enumerate() {
        weights[o * input + i0] += 1.0 - f;
        weights[o * input + i1] += f;
    }
    Tensor::from_vec(weights, (output, input), device)
}

/// Per output index of a corner-aligned resize from `input` to `output`
/// samples: the two input indices it reads and the second one's weight
/// (source positions in f32, as PyTorch forms them).
fn aligned_taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = if output > 1 {
        (input as f32 - 1.0) / (output as f32 - 1.0)
    } else {
        0.0
    };
    (0..output)
        .map(|o| {
            let source = o as f32 * scale;
            let i0 = (source.floor() as usize).min(input - 1);
            (i0, (i0 + 1).min(input - 1), source - i0 as f32)
        })
        .collect()
}

/// [`upsample_bilinear_aligned`] to `size` (height, width) for inference on
/// the CPU, keeping only its top-left `kept` part: each plane read at four
/// taps per output pixel, planes in parallel (the two matrix products and
/// their transposes cost as much as the packed trunk).
fn resize_aligned_on_cpu(
    xs: &Tensor,
    size: (usize, usize),
    (height, width): (usize, usize),
) -> Result<Tensor> {
    use rayon::prelude::*;
    let (batch, channels, h, w) = xs.dims4()?;
    let data = xs.flatten_all()?.to_vec1::<f32>()?;
    let mut rows = aligned_taps(h, size.0);
    let mut columns = aligned_taps(w, size.1);
    rows.truncate(height);
    columns.truncate(width);
    let mut out = vec![0f32; batch * channels * height * width];
    out.par_chunks_mut(height * width)
        .zip(data.par_chunks(h * w))
        .for_each(|(plane, source)| {
            for (line, &(y0, y1, fy)) in plane.chunks_exact_mut(width).zip(&rows) {
                let (r0, r1) = (&source[y0 * w..][..w], &source[y1 * w..][..w]);
                for (value, &(x0, x1, fx)) in line.iter_mut().zip(&columns) {
                    let top = r0[x0] * (1.0 - fx) + r0[x1] * fx;
                    let bottom = r1[x0] * (1.0 - fx) + r1[x1] * fx;
                    *value = top * (1.0 - fy) + bottom * fy;
                }
            }
        });
    Tensor::from_vec(out, (batch, channels, height, width), xs.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    /// A feature net of `config` with random weights (running variances
    /// positive), scaled so that activations stay of order one.
    fn random_net(config: &FeatureNetConfig, rng: &mut impl rand::Rng) -> Result<FeatureNet> {
        let varmap = candle_nn::VarMap::new();
        let device = Device::Cpu;
        let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &device);
        let net = FeatureNet::new(config, vb.pp("feature_net.model"))?;
        for (name, var) in varmap.data().lock().expect("variables").iter() {
            let fan_in = var.dims().iter().skip(1).product::<usize>().max(1) as f32;
            let scale = if var.dims().len() == 4 {
                (3.0 / fan_in).sqrt()
            } else {
                0.5
            };
            let values: Vec<f32> = (0..var.elem_count())
                .map(|_| rng.random_range(-scale..scale))
                .collect();
            let values = Tensor::from_vec(values, var.dims(), &device)?;
            let values = if name.ends_with("running_var") || name.ends_with("bn1.weight") {
                (values.abs()? + 0.5)?
            } else {
                values
            };
            var.set(&values)?;
        }
        Ok(net)
    }

    #[test]
    fn the_packed_feature_net_matches_candle() -> Result<()> {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let with_norm = FeatureNetConfig {
            blocks: [1, 2, 1, 1],
            widths: [8, 16, 24, 16],
            out_channels: 8,
            stem_width: 8,
            batch_norm: true,
            pad_to_multiple: 1,
        };
        for config in [FeatureNetConfig::lite(), with_norm] {
            let net = random_net(&config, &mut rng)?;
            let packed = net.with_packing(true)?;
            for (h, w) in [(37, 50), (64, 96), (9, 7)] {
                let xs = Tensor::randn(0f32, 1.0, (2, 3, h, w), &Device::Cpu)?;
                let theirs = net.forward(&xs)?;
                let ours = packed.forward(&xs)?;
                assert_eq!(ours.dims(), theirs.dims());
                let scale = theirs.abs()?.max_all()?.to_scalar::<f32>()?;
                let diff = (ours - &theirs)?.abs()?.max_all()?.to_scalar::<f32>()?;
                assert!(
                    diff <= 1e-5 * scale.max(1.0),
                    "{config:?} on {h}×{w}: max |Δ| {diff} of {scale}"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn pooling_and_resizing_match_candle_where_candle_has_them() {
        let device = Device::Cpu;
        for (h, w) in [(94, 128), (47, 63)] {
            let xs = Tensor::rand(0f32, 1f32, (2, 3, h, w), &device).unwrap();
            let ours = max_pool_3x3_stride_2(&xs).unwrap();
            let theirs = xs
                .pad_with_zeros(2, 1, 1)
                .unwrap()
                .pad_with_zeros(3, 1, 1)
                .unwrap()
                .max_pool2d_with_stride(3, 2)
                .unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            let diff = (ours - theirs).unwrap().abs().unwrap().max_all().unwrap();
            assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
            let up = upsample_bilinear_aligned(&xs, 2 * h + 1, 3 * w).unwrap();
            let reference = xs.upsample_bilinear2d(2 * h + 1, 3 * w, true).unwrap();
            let diff = (up - reference).unwrap().abs().unwrap().max_all().unwrap();
            // candle forms the source positions in f64, PyTorch (and this
            // resize) in f32: they differ in the last bits of the weights.
            let diff = diff.to_scalar::<f32>().unwrap();
            assert!(diff < 2e-5, "resize differs by {diff}");
            // Both are differentiable end to end.
            let var = candle_core::Var::from_tensor(&xs).unwrap();
            let loss = (max_pool_3x3_stride_2(var.as_tensor())
                .unwrap()
                .sum_all()
                .unwrap()
                + upsample_bilinear_aligned(var.as_tensor(), 2 * h + 1, 3 * w)
                    .unwrap()
                    .sum_all()
                    .unwrap())
            .unwrap();
            let grads = loss.backward().unwrap();
            assert_eq!(grads.get(var.as_tensor()).unwrap().dims(), xs.dims());
        }
    }
}
