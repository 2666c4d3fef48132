//! Volumetric feature sampling with the reference semantics: project world
//! points into every view (`K·[R|t]`, formed first), normalise with W−1 / H−1,
//! read bilinearly as `grid_sample(align_corners=False, padding='zeros')`
//! does (the position read is `u·W/(W−1) − 0.5`), and fuse over views into
//! [mean, population variance] per channel. Views where a point falls outside
//! the image contribute zeros and still count; there is no visibility test.

use candle_core::{D, DType, IndexOp, Result, Tensor};

/// Fused features of world points.
///
/// - `features`: (V, F, H, W) per-view feature maps;
/// - `projections`: (V, 3, 4) `K·[R|t]` per view, world units of the points;
/// - `points`: (N, 3) world points.
///
/// Returns (N, 2F): channels [mean over views (F), variance over views (F)].
pub fn sample_and_fuse(features: &Tensor, projections: &Tensor, points: &Tensor) -> Result<Tensor> {
    sample_and_fuse_with(features, projections, points, Ok)
}

/// [`sample_and_fuse`] with every view's samples (F, N) passed through
/// `per_view` before they are fused (a per-view normalisation).
pub fn sample_and_fuse_with(
    features: &Tensor,
    projections: &Tensor,
    points: &Tensor,
    per_view: impl Fn(Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let (views, channels, height, width) = features.dims4()?;
    let n = points.dim(0)?;
    let device = points.device();
    let homogeneous = Tensor::cat(
        &[points.clone(), Tensor::ones((n, 1), DType::F32, device)?],
        1,
    )?;
    let mut sum = Tensor::zeros((channels, n), DType::F32, device)?;
    let mut sum_sq = Tensor::zeros((channels, n), DType::F32, device)?;
    for view in 0..views {
        let projected = homogeneous.matmul(&projections.i(view)?.t()?)?; // (N, 3)
        let w = projected.i((.., 2))?;
        let u = projected.i((.., 0))?.div(&w)?;
        let v = projected.i((.., 1))?.div(&w)?;
        let sampled = per_view(bilinear_zero_padded(
            &features.i(view)?,
            &u,
            &v,
            width,
            height,
        )?)?; // (F, N)
        sum = (sum + &sampled)?;
        sum_sq = (sum_sq + sampled.sqr()?)?;
    }
    let mean = (sum / views as f64)?;
    let variance = ((sum_sq / views as f64)? - mean.sqr()?)?;
    Tensor::cat(&[mean, variance], 0)?.t()?.contiguous()
}

/// How much the views disagree at `points` (N, 3): the share of the fused
/// feature energy that is variance over views, Σ var / Σ (mean² + var) over
/// channels, averaged over points; 0 when every view sees the same
/// features there. A point on the surface every view sees scores low.
pub fn view_disagreement(features: &Tensor, projections: &Tensor, points: &Tensor) -> Result<f32> {
    let fused = sample_and_fuse(features, projections, points)?;
    let channels = fused.dim(1)? / 2;
    let mean = fused.narrow(1, 0, channels)?;
    let variance = fused.narrow(1, channels, channels)?.relu()?;
    let spread = variance.sum(1)?;
    let energy = (mean.sqr()?.sum(1)? + &spread)?;
    let share = (spread / (energy + 1e-12)?)?;
    share.mean_all()?.to_scalar::<f32>()
}

/// Bilinear read of `map` (F, H, W) at pixels (u, v) (N each, pixel-centre
/// coordinates of the caller's convention), through the reference's
/// normalise-then-`align_corners=False` round trip; taps off the map read 0.
fn bilinear_zero_padded(
    map: &Tensor,
    u: &Tensor,
    v: &Tensor,
    width: usize,
    height: usize,
) -> Result<Tensor> {
    let (channels, _, _) = map.dims3()?;
    let flat = map.reshape((channels, height * width))?;
    // gx = 2u/(W−1) − 1, then grid_sample's unnormalisation ((gx + 1)·W − 1)/2.
    let read_position = |coordinate: &Tensor, size: usize| -> Result<Tensor> {
        let normalised = ((coordinate * (2.0 / (size as f64 - 1.0)))? - 1.0)?;
        (((normalised + 1.0)? * size as f64)? - 1.0)? / 2.0
    };
    let x = read_position(u, width)?;
    let y = read_position(v, height)?;
    let (x0, y0) = (x.floor()?, y.floor()?);
    let (fx, fy) = ((&x - &x0)?, (&y - &y0)?);
    let mut out = Tensor::zeros((channels, u.dim(0)?), DType::F32, u.device())?;
    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
        let xi = (&x0 + dx)?;
        let yi = (&y0 + dy)?;
        let wx = if dx == 0.0 { (1.0 - &fx)? } else { fx.clone() };
        let wy = if dy == 0.0 { (1.0 - &fy)? } else { fy.clone() };
        let inside = xi
            .ge(0.0)?
            .mul(&xi.le(width as f64 - 1.0)?)?
            .mul(&yi.ge(0.0)?)?
            .mul(&yi.le(height as f64 - 1.0)?)?
            .to_dtype(DType::F32)?;
        let weight = wx.mul(&wy)?.mul(&inside)?;
        let index = (yi.clamp(0.0, height as f64 - 1.0)? * width as f64)?
            .add(&xi.clamp(0.0, width as f64 - 1.0)?)?
            .to_dtype(DType::U32)?;
        let taps = flat.index_select(&index, 1)?; // (F, N)
        out = (out + taps.broadcast_mul(&weight.unsqueeze(0)?)?)?;
    }
    Ok(out)
}

/// Points of a cubic grid: `dim³` points at `centre + (i − dim/2)·spacing`
/// per axis, index (i, j, k) ↔ (x, y, z), flattened i-major. For even `dim`
/// the grid is not centred (offsets −dim/2 … dim/2 − 1), as in the reference.
pub fn grid_offsets(dim: usize, spacing: f32) -> Vec<[f32; 3]> {
    let offset = |i: usize| (i as f32 - (dim / 2) as f32) * spacing;
    let mut points = Vec::with_capacity(dim * dim * dim);
    for i in 0..dim {
        for j in 0..dim {
            for k in 0..dim {
                points.push([offset(i), offset(j), offset(k)]);
            }
        }
    }
    points
}

/// Softmax over all voxels of each channel, then the expectation of
/// `positions`: `logits` (B, C, voxels…) and `positions` (voxels, 3) →
/// (B, C, 3).
pub fn soft_argmax(logits: &Tensor, positions: &Tensor) -> Result<Tensor> {
    let (batch, channels) = (logits.dim(0)?, logits.dim(1)?);
    voxel_probabilities(logits)?
        .matmul(positions)?
        .reshape((batch, channels, 3))
}

/// [`soft_argmax`] and the spread of each distribution about its mean,
/// √(E|x|² − |E x|²): (B, C) in the units of `positions`.
pub fn soft_argmax_with_spread(logits: &Tensor, positions: &Tensor) -> Result<(Tensor, Tensor)> {
    let (batch, channels) = (logits.dim(0)?, logits.dim(1)?);
    let probabilities = voxel_probabilities(logits)?;
    let mean = probabilities.matmul(positions)?;
    let squared_norms = positions.sqr()?.sum_keepdim(1)?; // (voxels, 1)
    let spread = (probabilities.matmul(&squared_norms)?.squeeze(1)? - mean.sqr()?.sum(1)?)?
        .relu()?
        .sqrt()?
        .reshape((batch, channels))?;
    Ok((mean.reshape((batch, channels, 3))?, spread))
}

/// (B·C, voxels) softmax over the voxels of each channel of `logits`.
fn voxel_probabilities(logits: &Tensor) -> Result<Tensor> {
    let (batch, channels) = (logits.dim(0)?, logits.dim(1)?);
    candle_nn::ops::softmax(&logits.reshape((batch * channels, ()))?, D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn spread_is_the_distance_from_the_mean() -> Result<()> {
        // Two voxels 2 apart with equal logits: mean in between, spread 1;
        // one voxel far more likely: spread near 0.
        let device = Device::Cpu;
        let positions = Tensor::new(&[[0f32, 0.0, 0.0], [2.0, 0.0, 0.0]], &device)?;
        let logits = Tensor::new(&[[0f32, 0.0], [30.0, 0.0]], &device)?.reshape((2, 1, 2))?;
        let (mean, spread) = soft_argmax_with_spread(&logits, &positions)?;
        let mean = mean.to_vec3::<f32>()?;
        let spread = spread.to_vec2::<f32>()?;
        assert!((mean[0][0][0] - 1.0).abs() < 1e-6 && (spread[0][0] - 1.0).abs() < 1e-5);
        assert!(mean[1][0][0].abs() < 1e-6 && spread[1][0] < 1e-5);
        Ok(())
    }

    #[test]
    fn variance_is_population_variance_over_views() -> Result<()> {
        // Three 1×1 "views" with values 1, 2, 6 everywhere: mean 3, variance 14/3.
        let device = Device::Cpu;
        let features = Tensor::new(&[1f32, 2.0, 6.0], &device)?
            .reshape((3, 1, 1, 1))?
            .repeat((1, 1, 4, 4))?;
        // Identity intrinsics looking down +z: the point projects to pixel (1.5, 1.5).
        let projection = Tensor::new(
            &[
                [1f32, 0.0, 1.5, 0.0],
                [0.0, 1.0, 1.5, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ],
            &device,
        )?;
        let projections = Tensor::stack(&[&projection, &projection, &projection], 0)?;
        let points = Tensor::new(&[[0f32, 0.0, 1.0]], &device)?;
        let fused = sample_and_fuse(&features, &projections, &points)?.to_vec2::<f32>()?;
        assert!((fused[0][0] - 3.0).abs() < 1e-6);
        assert!((fused[0][1] - 14.0 / 3.0).abs() < 1e-5);
        Ok(())
    }

    #[test]
    fn reads_half_a_pixel_off_like_align_corners_false() -> Result<()> {
        // A horizontal ramp f(x) = x on a 5-wide map: projecting to u = 2 reads
        // position 2·5/4 − 0.5 = 2, u = 4 reads 4.5 (half outside → 4·0.5).
        let device = Device::Cpu;
        let ramp = Tensor::arange(0f32, 5.0, &device)?
            .reshape((1, 1, 5))?
            .repeat((1, 3, 1))?;
        let u = Tensor::new(&[2f32, 4.0], &device)?;
        let v = Tensor::new(&[1f32, 1.0], &device)?;
        let read = bilinear_zero_padded(&ramp, &u, &v, 5, 3)?.to_vec2::<f32>()?;
        assert!((read[0][0] - 2.0).abs() < 1e-6, "{read:?}");
        assert!((read[0][1] - 2.0).abs() < 1e-6, "{read:?}");
        Ok(())
    }
}
