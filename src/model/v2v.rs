//! The V2V encoder–decoder (reference `V2VModel`, `v2v_alternative*.py`):
//! a 7³ basic block and three residual blocks at full resolution, `levels`
//! pooling levels each with a residual skip branch taken before pooling, a
//! bottleneck, a decoder of residual blocks and 2×2×2 up-convolutions whose
//! outputs add to the skips, three back layers and a 1³ output layer.
//! All convolutions have bias; batch norm is eval-mode. (B, C_in, D, D, D) →
//! (B, C_out, D, D, D); D must be divisible by 2^levels.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::kernels::{self, Epilogue, PackedConv, ROW_PAD, Volumes};
use super::layers::Norm;
use super::volume::{Conv3d, UpConv3d, max_pool_2};

/// Shape of a V2V network.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct V2vConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels (logit volumes).
    pub out_channels: usize,
    /// Channels of the first (7³) block.
    pub stem_width: usize,
    /// Channels at full resolution and after each pooling level
    /// (`levels + 1` entries).
    pub widths: Vec<usize>,
    /// Kernel of the first block (7 in the reference).
    #[serde(default = "reference_stem_kernel")]
    pub stem_kernel: usize,
    /// Batch norm after every convolution.
    #[serde(default = "super::yes")]
    pub batch_norm: bool,
}

fn reference_stem_kernel() -> usize {
    7
}

impl V2vConfig {
    /// The reference global network: 16 → 341 channels, 5 levels.
    pub fn reference_global() -> V2vConfig {
        V2vConfig {
            in_channels: 16,
            out_channels: 341,
            stem_width: 16,
            widths: vec![32, 64, 128, 128, 128, 128],
            stem_kernel: 7,
            batch_norm: true,
        }
    }

    /// The reference local network: 18 → 1 channel, 3 levels.
    pub fn reference_local() -> V2vConfig {
        V2vConfig {
            in_channels: 18,
            out_channels: 1,
            stem_width: 16,
            widths: vec![32, 64, 128, 128],
            stem_kernel: 7,
            batch_norm: true,
        }
    }

    /// The lite global network: 3³ stem, 8 → 32 channels over 3 levels.
    pub fn lite_global(out_channels: usize) -> V2vConfig {
        V2vConfig {
            in_channels: 16,
            out_channels,
            stem_width: 8,
            widths: vec![8, 16, 32, 32],
            stem_kernel: 3,
            batch_norm: false,
        }
    }

    /// The lite local network on 4³ grids: 2 levels, 8 → 16 channels.
    pub fn lite_local() -> V2vConfig {
        V2vConfig {
            in_channels: 18,
            out_channels: 1,
            stem_width: 8,
            widths: vec![8, 16, 16],
            stem_kernel: 3,
            batch_norm: false,
        }
    }

    /// Pooling levels.
    pub fn levels(&self) -> usize {
        self.widths.len() - 1
    }
}

/// k³ convolution → BN → ReLU (`block.0`, `block.1`).
#[derive(Debug, Clone)]
struct Basic {
    conv: Conv3d,
    bn: Norm,
}

impl Basic {
    fn new(a: usize, b: usize, kernel: usize, norm: bool, vb: VarBuilder) -> Result<Basic> {
        Ok(Basic {
            conv: Conv3d::new(a, b, kernel, vb.pp("block.0"))?,
            bn: Norm::new(norm, b, 3, vb.pp("block.1"))?,
        })
    }
}

impl Module for Basic {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.bn.forward(&self.conv.forward(xs)?)?.relu()
    }
}

/// [3³ conv → BN → ReLU → 3³ conv → BN] + skip → ReLU; the skip is a 1³
/// conv → BN when the width changes (`res_branch.{0,1,3,4}`, `skip_con.{0,1}`).
#[derive(Debug, Clone)]
struct Res {
    conv1: Conv3d,
    bn1: Norm,
    conv2: Conv3d,
    bn2: Norm,
    skip: Option<(Conv3d, Norm)>,
}

impl Res {
    fn new(a: usize, b: usize, norm: bool, vb: VarBuilder) -> Result<Res> {
        let skip = if a != b {
            Some((
                Conv3d::new(a, b, 1, vb.pp("skip_con.0"))?,
                Norm::new(norm, b, 3, vb.pp("skip_con.1"))?,
            ))
        } else {
            None
        };
        Ok(Res {
            conv1: Conv3d::new(a, b, 3, vb.pp("res_branch.0"))?,
            bn1: Norm::new(norm, b, 3, vb.pp("res_branch.1"))?,
            conv2: Conv3d::new(b, b, 3, vb.pp("res_branch.3"))?,
            bn2: Norm::new(norm, b, 3, vb.pp("res_branch.4"))?,
            skip,
        })
    }
}

impl Module for Res {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let ys = self.bn1.forward(&self.conv1.forward(xs)?)?.relu()?;
        let ys = self.bn2.forward(&self.conv2.forward(&ys)?)?;
        let skip = match &self.skip {
            Some((conv, bn)) => bn.forward(&conv.forward(xs)?)?,
            None => xs.clone(),
        };
        (ys + skip)?.relu()
    }
}

/// 2×2×2 up-convolution → BN → ReLU (`block.0`, `block.1`).
#[derive(Debug, Clone)]
struct Up {
    conv: UpConv3d,
    bn: Norm,
}

impl Up {
    fn new(a: usize, b: usize, norm: bool, vb: VarBuilder) -> Result<Up> {
        Ok(Up {
            conv: UpConv3d::new(a, b, vb.pp("block.0"))?,
            bn: Norm::new(norm, b, 3, vb.pp("block.1"))?,
        })
    }
}

impl Module for Up {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.bn.forward(&self.conv.forward(xs)?)?.relu()
    }
}

/// One pooling level: skip branch, encoder block, decoder block, up-conv.
#[derive(Debug, Clone)]
struct Level {
    skip: Res,
    encoder: Res,
    decoder: Res,
    upsample: Up,
}

/// The V2V network.
#[derive(Debug, Clone)]
pub struct V2v {
    front: (Basic, Res, Res, Res),
    levels: Vec<Level>,
    mid: Res,
    back: (Res, Basic, Basic),
    output: Conv3d,
    /// The same weights packed for the CPU inference kernels, once packed.
    packed: Option<std::sync::Arc<PackedV2v>>,
}

impl V2v {
    /// Loads from checkpoint names under `vb` (e.g. `sparse_point_net.global_net`).
    pub fn new(config: &V2vConfig, vb: VarBuilder) -> Result<V2v> {
        let w = &config.widths;
        let n = config.batch_norm;
        let front_vb = vb.pp("front_layers");
        let front = (
            Basic::new(
                config.in_channels,
                config.stem_width,
                config.stem_kernel,
                n,
                front_vb.pp("0"),
            )?,
            Res::new(config.stem_width, w[0], n, front_vb.pp("1"))?,
            Res::new(w[0], w[0], n, front_vb.pp("2"))?,
            Res::new(w[0], w[0], n, front_vb.pp("3"))?,
        );
        let ed = vb.pp("encoder_decoder");
        let levels = (1..=config.levels())
            .map(|i| {
                Ok(Level {
                    skip: Res::new(w[i - 1], w[i - 1], n, ed.pp(format!("skip_res{i}")))?,
                    encoder: Res::new(w[i - 1], w[i], n, ed.pp(format!("encoder_res{i}")))?,
                    decoder: Res::new(w[i], w[i], n, ed.pp(format!("decoder_res{i}")))?,
                    upsample: Up::new(w[i], w[i - 1], n, ed.pp(format!("decoder_upsample{i}")))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let back_vb = vb.pp("back_layers");
        Ok(V2v {
            front,
            levels,
            mid: Res::new(w[config.levels()], w[config.levels()], n, ed.pp("mid_res"))?,
            back: (
                Res::new(w[0], w[0], n, back_vb.pp("0"))?,
                Basic::new(w[0], w[0], 1, n, back_vb.pp("1"))?,
                Basic::new(w[0], w[0], 1, n, back_vb.pp("2"))?,
            ),
            output: Conv3d::new(w[0], config.out_channels, 1, vb.pp("output_layer"))?,
            packed: None,
        })
    }

    /// The network with its weights packed for the CPU inference kernels
    /// (`kernels.rs`), which its forward pass then uses for CPU inputs:
    /// for inference only, as the packed weights do not follow training.
    pub fn packed_for_cpu(&self) -> Result<V2v> {
        Ok(V2v {
            packed: Some(std::sync::Arc::new(PackedV2v::new(self)?)),
            ..self.clone()
        })
    }

    /// Row padding that [`V2v::forward_volumes`] needs of its input, if the
    /// network is packed for the CPU kernels.
    pub fn packed_input_pad(&self) -> Option<usize> {
        self.packed.as_ref().map(|packed| packed.stem_pad)
    }

    /// The packed network on volumes built by the CPU kernels (rows padded
    /// by [`V2v::packed_input_pad`]): (B, C_out, D, D, D) on the CPU.
    pub fn forward_volumes(&self, input: &Volumes) -> Result<Tensor> {
        match &self.packed {
            Some(packed) => packed.forward_volumes(input),
            None => candle_core::bail!("forward_volumes needs a network packed for the CPU"),
        }
    }

    /// The packed network's output on `input` (as for
    /// [`V2v::forward_volumes`]) soft-argmaxed over the voxels at
    /// `positions`, per output channel, its logits never stored.
    pub fn soft_argmax_volumes(
        &self,
        input: &Volumes,
        positions: &[[f32; 3]],
    ) -> Result<Vec<[f32; 3]>> {
        match &self.packed {
            Some(packed) => packed.soft_argmax(input, positions),
            None => candle_core::bail!("soft_argmax_volumes needs a network packed for the CPU"),
        }
    }

    /// The network packed for the CPU kernels ([`V2v::packed_for_cpu`]) or
    /// not (`packed` false: candle's path everywhere).
    pub fn with_packing(&self, packed: bool) -> Result<V2v> {
        if packed {
            return self.packed_for_cpu();
        }
        Ok(V2v {
            packed: None,
            ..self.clone()
        })
    }
}

impl Module for V2v {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        if let Some(packed) = &self.packed
            && xs.device().is_cpu()
        {
            return packed.forward(xs);
        }
        let (f0, f1, f2, f3) = &self.front;
        let mut x = f3.forward(&f2.forward(&f1.forward(&f0.forward(xs)?)?)?)?;
        let mut skips = Vec::with_capacity(self.levels.len());
        for level in &self.levels {
            skips.push(level.skip.forward(&x)?);
            x = level.encoder.forward(&max_pool_2(&x)?)?;
        }
        x = self.mid.forward(&x)?;
        for (level, skip) in self.levels.iter().zip(skips).rev() {
            x = (level.upsample.forward(&level.decoder.forward(&x)?)? + skip)?;
        }
        let (b0, b1, b2) = &self.back;
        self.output
            .forward(&b2.forward(&b1.forward(&b0.forward(&x)?)?)?)
    }
}

/// A residual block's convolutions, batch norm folded in.
#[derive(Debug)]
struct PackedRes {
    conv1: PackedConv,
    conv2: PackedConv,
    skip: Option<PackedConv>,
}

impl PackedRes {
    fn new(res: &Res) -> Result<PackedRes> {
        Ok(PackedRes {
            conv1: res.conv1.packed(&res.bn1)?,
            conv2: res.conv2.packed(&res.bn2)?,
            skip: match &res.skip {
                Some((conv, bn)) => Some(conv.packed(bn)?),
                None => None,
            },
        })
    }

    fn forward(&self, xs: &Volumes) -> Result<Volumes> {
        let ys = self.conv1.forward(xs, Epilogue::Relu, ROW_PAD)?;
        match &self.skip {
            Some(skip) => {
                let skip = skip.forward(xs, Epilogue::Linear, ROW_PAD)?;
                self.conv2.forward(&ys, Epilogue::AddRelu(&skip), ROW_PAD)
            }
            None => self.conv2.forward(&ys, Epilogue::AddRelu(xs), ROW_PAD),
        }
    }
}

/// One pooling level packed.
#[derive(Debug)]
struct PackedLevel {
    skip: PackedRes,
    encoder: PackedRes,
    decoder: PackedRes,
    upsample: PackedConv,
}

/// [`V2v`] packed for the CPU inference kernels: the same layers in the
/// same order as its candle forward pass.
#[derive(Debug)]
struct PackedV2v {
    stem: PackedConv,
    /// Row padding of the stem's input ((k − 1) / 2 of its kernel).
    stem_pad: usize,
    front: [PackedRes; 3],
    levels: Vec<PackedLevel>,
    mid: PackedRes,
    back: (PackedRes, PackedConv, PackedConv),
    output: PackedConv,
}

impl PackedV2v {
    fn new(net: &V2v) -> Result<PackedV2v> {
        let (f0, f1, f2, f3) = &net.front;
        let (b0, b1, b2) = &net.back;
        Ok(PackedV2v {
            stem: f0.conv.packed(&f0.bn)?,
            stem_pad: (f0.conv.kernel() - 1) / 2,
            front: [
                PackedRes::new(f1)?,
                PackedRes::new(f2)?,
                PackedRes::new(f3)?,
            ],
            levels: net
                .levels
                .iter()
                .map(|level| {
                    Ok(PackedLevel {
                        skip: PackedRes::new(&level.skip)?,
                        encoder: PackedRes::new(&level.encoder)?,
                        decoder: PackedRes::new(&level.decoder)?,
                        upsample: level.upsample.conv.packed(&level.upsample.bn)?,
                    })
                })
                .collect::<Result<_>>()?,
            mid: PackedRes::new(&net.mid)?,
            back: (
                PackedRes::new(b0)?,
                b1.conv.packed(&b1.bn)?,
                b2.conv.packed(&b2.bn)?,
            ),
            output: net.output.packed(&Norm::none())?,
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let input = Volumes::from_tensor(&xs.to_dtype(candle_core::DType::F32)?, self.stem_pad)?;
        self.forward_volumes(&input)
    }

    fn forward_volumes(&self, input: &Volumes) -> Result<Tensor> {
        self.forward_to_volumes(input)?
            .to_tensor(&candle_core::Device::Cpu)
    }

    fn forward_to_volumes(&self, input: &Volumes) -> Result<Volumes> {
        self.output
            .forward(&self.before_output(input)?, Epilogue::Linear, 0)
    }

    /// The soft-argmax of the output layer's channels over the voxels at
    /// `positions`, the logits never stored.
    fn soft_argmax(&self, input: &Volumes, positions: &[[f32; 3]]) -> Result<Vec<[f32; 3]>> {
        self.output
            .soft_argmax(&self.before_output(input)?, positions)
    }

    /// Every layer but the output layer.
    fn before_output(&self, input: &Volumes) -> Result<Volumes> {
        let mut x = self.stem.forward(input, Epilogue::Relu, ROW_PAD)?;
        for res in &self.front {
            x = res.forward(&x)?;
        }
        let mut skips = Vec::with_capacity(self.levels.len());
        for level in &self.levels {
            skips.push(level.skip.forward(&x)?);
            x = level.encoder.forward(&kernels::max_pool_2(&x, ROW_PAD))?;
        }
        x = self.mid.forward(&x)?;
        for (level, skip) in self.levels.iter().zip(skips).rev() {
            let decoded = level.decoder.forward(&x)?;
            x = level
                .upsample
                .forward(&decoded, Epilogue::ReluAdd(&skip), ROW_PAD)?;
        }
        x = self.back.0.forward(&x)?;
        x = self.back.1.forward(&x, Epilogue::Relu, 0)?;
        self.back.2.forward(&x, Epilogue::Relu, 0)
    }
}

/// A V2V network of `config` with every weight random (batch-norm
/// variances positive), for tests of the CPU kernels.
#[cfg(test)]
pub(crate) fn random_v2v(config: &V2vConfig, rng: &mut impl rand::RngCore) -> Result<V2v> {
    use candle_nn::VarMap;
    use rand::Rng;
    let varmap = VarMap::new();
    let device = candle_core::Device::Cpu;
    let net = V2v::new(
        config,
        VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &device),
    )?;
    for (name, var) in varmap.data().lock().expect("variables").iter() {
        let values: Vec<f32> = (0..var.elem_count())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let values = Tensor::from_vec(values, var.dims(), &device)?;
        let values = if name.ends_with("running_var") {
            (values.abs()? + 0.5)?
        } else {
            values
        };
        var.set(&values)?;
    }
    Ok(net)
}
