//! Volumetric sampling for inference, with the semantics of `sampler.rs`
//! (projection `K·[R|t]`, `grid_sample(align_corners=False)` read
//! positions, zero padding, [mean, population variance] over views) but
//! channels-last feature maps, so that each bilinear tap reads one run of
//! channels, and the fused features written straight into the V2V input
//! volumes. Parallel over output rows; no tensor per step.

use candle_core::{DType, Result, Tensor};
use rayon::prelude::*;

use super::Volumes;

/// ⌊x⌋ of a finite `x` without a libm call (the baseline x86-64 target has
/// no rounding instruction); other values come back unchanged.
#[inline]
fn floor(x: f32) -> f32 {
    if x.abs() >= 8_388_608.0 || !x.is_finite() {
        return x; // 2²³ and beyond: already integral (or not a number)
    }
    let truncated = x as i32 as f32;
    if truncated > x {
        truncated - 1.0
    } else {
        truncated
    }
}

/// (V, F, H·W) planes as (V, H·W, F): each pixel's channels one run.
/// Parallel over blocks of pixels of each view; a block reads a stretch of
/// every plane of its view.
fn channels_last(planes: &[f32], channels: usize, pixels: usize) -> Vec<f32> {
    const BLOCK: usize = 256;
    let mut data = vec![0f32; planes.len()];
    if channels == 0 || pixels == 0 {
        return data;
    }
    let view_len = channels * pixels;
    data.par_chunks_mut(view_len)
        .zip(planes.par_chunks(view_len))
        .for_each(|(view_out, view_planes)| {
            view_out
                .par_chunks_mut(BLOCK * channels)
                .enumerate()
                .for_each(|(block, out)| {
                    let first = block * BLOCK;
                    for (c, plane) in view_planes.chunks_exact(pixels).enumerate() {
                        let stretch = &plane[first..][..out.len() / channels];
                        for (pixel, &value) in out.chunks_exact_mut(channels).zip(stretch) {
                            pixel[c] = value;
                        }
                    }
                });
        });
    data
}

/// Every view's feature map channels-last, with its projection.
#[derive(Debug, Clone)]
pub struct ViewMaps {
    height: usize,
    width: usize,
    channels: usize,
    /// (V, H, W, F).
    data: Vec<f32>,
    /// Per view, `K·[R|t]` row-major (world units of the points).
    projections: Vec<[f32; 12]>,
    /// 2/(W − 1) and 2/(H − 1): pixel positions to grid_sample's −1…1.
    read_scale: [f32; 2],
}

/// A fusing worker's scratch: a unit's taps, and 3F values (a sample, the
/// sums and the sums of squares over views).
type UnitScratch = (Vec<[(usize, f32); 4]>, Vec<f32>);

/// What [`ViewMaps::fuse_volumes`] fuses, unit by unit.
struct UnitLayout<'a> {
    points: &'a [[f32; 3]],
    /// Rows of the volume per unit, and points per row.
    rows_per_unit: usize,
    row: usize,
    /// Points per volume.
    voxels: usize,
    pad: usize,
    contrast: Option<GroupContrast>,
    extra: &'a [f32],
    extra_channels: usize,
}

/// Colour channels read as contrast over each group of points (a vertex's
/// local grid): divided by their mean over the group in that view, minus
/// one, times `scale`.
#[derive(Debug, Clone, Copy)]
pub struct GroupContrast {
    /// The trailing channels of the maps that are colour.
    pub channels: usize,
    /// Added to the mean before dividing.
    pub epsilon: f32,
    /// Factor after subtracting one.
    pub scale: f32,
}

impl ViewMaps {
    /// From (V, F, H, W) feature maps and (V, 3, 4) projections.
    pub fn new(features: &Tensor, projections: &Tensor) -> Result<ViewMaps> {
        let (views, channels, height, width) = features.dims4()?;
        let data = super::with_f32_values(features, |planes| {
            channels_last(planes, channels, height * width)
        })?;
        let flat = projections
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        if flat.len() != views * 12 {
            candle_core::bail!(
                "{} projection values for {views} views (3×4 each)",
                flat.len()
            );
        }
        let scale = |size: usize| (2.0 / (size as f64 - 1.0)) as f32;
        Ok(ViewMaps {
            height,
            width,
            channels,
            data,
            read_scale: [scale(width), scale(height)],
            projections: flat
                .chunks_exact(12)
                .map(|p| p.try_into().expect("12 values"))
                .collect(),
        })
    }

    /// The maps a network packed for the CPU kernels samples
    /// (`packed_input_pad` of [`crate::model::v2v::V2v`] is `Some`), or
    /// `None` when it runs on candle's path (unpacked, or features not on
    /// the CPU). Built once per frame set: every grid and level of that
    /// set reads the same maps.
    pub fn for_packed(
        packed_input_pad: Option<usize>,
        features: &Tensor,
        projections: &Tensor,
    ) -> Result<Option<ViewMaps>> {
        if packed_input_pad.is_none() || !features.device().is_cpu() {
            return Ok(None);
        }
        ViewMaps::new(features, projections).map(Some)
    }

    /// Channels of a map (F); the fused features have 2F.
    pub fn channels(&self) -> usize {
        self.channels
    }

    fn views(&self) -> usize {
        self.projections.len()
    }

    /// The four bilinear taps of `point` in `view`: (offset of the pixel's
    /// channels in `data`, weight), weight 0 for a tap outside the map (and
    /// for all four where the camera cannot image the point), so that a
    /// read is four fixed runs without a branch per channel.
    #[inline]
    fn taps(&self, view: usize, point: [f32; 3]) -> [(usize, f32); 4] {
        let p = &self.projections[view];
        let row = |r: usize| {
            p[4 * r] * point[0] + p[4 * r + 1] * point[1] + p[4 * r + 2] * point[2] + p[4 * r + 3]
        };
        let depth = row(2);
        let (u, v) = (row(0) / depth, row(1) / depth);
        // gx = 2u/(W−1) − 1, then grid_sample's ((gx + 1)·W − 1)/2, as the
        // candle path rounds it.
        let read = |coordinate: f32, scale: f32, size: usize| {
            let normalised = coordinate * scale - 1.0;
            ((normalised + 1.0) * size as f32 - 1.0) * 0.5
        };
        let x = read(u, self.read_scale[0], self.width);
        let y = read(v, self.read_scale[1], self.height);
        let base = view * self.height * self.width;
        let nowhere = [(base * self.channels, 0.0); 4];
        // A point the camera cannot image (at its centre, or read off any
        // finite position) has no taps.
        if !(x.is_finite() && y.is_finite()) {
            return nowhere;
        }
        let (x0, y0) = (floor(x), floor(y));
        let (fx, fy) = (x - x0, y - y0);
        let (width, height) = (self.width as f32, self.height as f32);
        let mut taps = nowhere;
        for (tap, (dx, dy)) in taps
            .iter_mut()
            .zip([(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)])
        {
            let (xi, yi) = (x0 + dx, y0 + dy);
            if xi >= 0.0 && xi <= width - 1.0 && yi >= 0.0 && yi <= height - 1.0 {
                let weight =
                    if dx == 0.0 { 1.0 - fx } else { fx } * if dy == 0.0 { 1.0 - fy } else { fy };
                let pixel = base + yi as usize * self.width + xi as usize;
                *tap = (pixel * self.channels, weight);
            }
        }
        taps
    }

    /// The taps ([`ViewMaps::taps`]) of every point of `points` in every
    /// view into `taps`, point-major, view-minor; eight points at a time
    /// where the CPU has AVX2 (the same operations in the same order, so
    /// the same taps to the bit).
    fn taps_of(&self, points: &[[f32; 3]], taps: &mut Vec<[(usize, f32); 4]>) {
        let views = self.views();
        taps.clear();
        taps.resize(points.len() * views, [(0, 0.0); 4]);
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            for (chunk, out) in points.chunks_exact(8).zip(taps.chunks_exact_mut(8 * views)) {
                for view in 0..views {
                    // SAFETY: the CPU has AVX2, which is all the function
                    // enables.
                    unsafe { self.eight_taps_avx2(view, chunk, out) };
                }
            }
            done = points.len() / 8 * 8;
        }
        for (point, out) in points[done..]
            .iter()
            .zip(taps[done * views..].chunks_exact_mut(views))
        {
            for (view, tap) in out.iter_mut().enumerate() {
                *tap = self.taps(view, *point);
            }
        }
    }

    /// [`ViewMaps::taps`] of eight `points` in `view`, into `out` (their
    /// taps in every view, point-major).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn eight_taps_avx2(
        &self,
        view: usize,
        points: &[[f32; 3]],
        out: &mut [[(usize, f32); 4]],
    ) {
        use std::arch::x86_64::*;
        let views = self.views();
        let p = &self.projections[view];
        let coordinate = |axis: usize| {
            let lanes: [f32; 8] = std::array::from_fn(|k| points[k][axis]);
            // SAFETY: eight lanes.
            unsafe { _mm256_loadu_ps(lanes.as_ptr()) }
        };
        let (px, py, pz) = (coordinate(0), coordinate(1), coordinate(2));
        let splat = _mm256_set1_ps;
        let row = |r: usize| {
            let sum = _mm256_add_ps(
                _mm256_mul_ps(splat(p[4 * r]), px),
                _mm256_mul_ps(splat(p[4 * r + 1]), py),
            );
            let sum = _mm256_add_ps(sum, _mm256_mul_ps(splat(p[4 * r + 2]), pz));
            _mm256_add_ps(sum, splat(p[4 * r + 3]))
        };
        let depth = row(2);
        let (u, v) = (_mm256_div_ps(row(0), depth), _mm256_div_ps(row(1), depth));
        let read = |coordinate: __m256, scale: f32, size: usize| {
            let normalised = _mm256_sub_ps(_mm256_mul_ps(coordinate, splat(scale)), splat(1.0));
            let scaled = _mm256_mul_ps(_mm256_add_ps(normalised, splat(1.0)), splat(size as f32));
            _mm256_mul_ps(_mm256_sub_ps(scaled, splat(1.0)), splat(0.5))
        };
        let x = read(u, self.read_scale[0], self.width);
        let y = read(v, self.read_scale[1], self.height);
        let magnitude = |a: __m256| _mm256_andnot_ps(splat(-0.0), a);
        let finite = _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_LT_OQ>(magnitude(x), splat(f32::INFINITY)),
            _mm256_cmp_ps::<_CMP_LT_OQ>(magnitude(y), splat(f32::INFINITY)),
        );
        let floor = |a: __m256| _mm256_round_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(a);
        let (x0, y0) = (floor(x), floor(y));
        let (fx, fy) = (_mm256_sub_ps(x, x0), _mm256_sub_ps(y, y0));
        let (last_x, last_y) = (self.width as f32 - 1.0, self.height as f32 - 1.0);
        let base = view * self.height * self.width;
        let mut corners = [([0i32; 8], [0f32; 8]); 4];
        for ((dx, dy), (pixels, weights)) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)]
            .into_iter()
            .zip(corners.iter_mut())
        {
            let (xi, yi) = (_mm256_add_ps(x0, splat(dx)), _mm256_add_ps(y0, splat(dy)));
            let on_map = _mm256_and_ps(
                _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_GE_OQ>(xi, _mm256_setzero_ps()),
                    _mm256_cmp_ps::<_CMP_LE_OQ>(xi, splat(last_x)),
                ),
                _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_GE_OQ>(yi, _mm256_setzero_ps()),
                    _mm256_cmp_ps::<_CMP_LE_OQ>(yi, splat(last_y)),
                ),
            );
            let wx = if dx == 0.0 {
                _mm256_sub_ps(splat(1.0), fx)
            } else {
                fx
            };
            let wy = if dy == 0.0 {
                _mm256_sub_ps(splat(1.0), fy)
            } else {
                fy
            };
            let weight = _mm256_and_ps(_mm256_mul_ps(wx, wy), _mm256_and_ps(on_map, finite));
            // Pixels off the map are never read (their weight is 0 and
            // their offset replaced below).
            let pixel = _mm256_add_epi32(
                _mm256_mullo_epi32(
                    _mm256_cvttps_epi32(yi),
                    _mm256_set1_epi32(self.width as i32),
                ),
                _mm256_cvttps_epi32(xi),
            );
            let pixel = _mm256_and_si256(pixel, _mm256_castps_si256(_mm256_and_ps(on_map, finite)));
            // SAFETY: eight lanes each.
            unsafe {
                _mm256_storeu_si256(pixels.as_mut_ptr().cast(), pixel);
                _mm256_storeu_ps(weights.as_mut_ptr(), weight);
            }
        }
        for k in 0..8 {
            // A tap off the map reads the view's first pixel with weight 0,
            // as the scalar taps do.
            out[k * views + view] = std::array::from_fn(|corner| {
                let (pixels, weights) = &corners[corner];
                ((base + pixels[k] as usize) * self.channels, weights[k])
            });
        }
    }

    /// The bilinear sample of `taps` ([`ViewMaps::taps`]) of the channels
    /// from `first` on, into `out` (one value per channel).
    #[inline(always)]
    fn sample(&self, taps: &[(usize, f32); 4], first: usize, out: &mut [f32]) {
        let [(a, wa), (b, wb), (c, wc), (d, wd)] = *taps;
        let len = out.len();
        let run = |at: usize| &self.data[at + first..][..len];
        let (pa, pb, pc, pd) = (run(a), run(b), run(c), run(d));
        for i in 0..len {
            out[i] = wa * pa[i] + wb * pb[i] + wc * pc[i] + wd * pd[i];
        }
    }

    /// Fused features of `points` as V2V input volumes of `dims`, one
    /// volume per group of dims' voxels (points ordered as the voxels, x
    /// fastest), rows padded by `pad`: channels [mean (F), variance (F)]
    /// over views, then each group's `extra` values (`extra_channels` per
    /// group, constant over its voxels); `contrast` turns the trailing
    /// colour channels into contrast over each group first.
    ///
    /// Parallel over rows, or over whole groups with `contrast` (its means
    /// need the group's samples first); each point's taps in every view
    /// are found once, before any read.
    pub fn fuse_volumes(
        &self,
        points: &[[f32; 3]],
        dims: [usize; 3],
        pad: usize,
        contrast: Option<GroupContrast>,
        extra: &[f32],
        extra_channels: usize,
    ) -> Result<Volumes> {
        let voxels = dims.iter().product::<usize>();
        let f = self.channels;
        if voxels == 0 || !points.len().is_multiple_of(voxels) {
            candle_core::bail!("{} points do not fill volumes of {dims:?}", points.len());
        }
        let groups = points.len() / voxels;
        if extra.len() != groups * extra_channels {
            candle_core::bail!(
                "{} extra values for {groups} volumes of {extra_channels} channels",
                extra.len()
            );
        }
        if contrast.is_some_and(|c| c.channels > f) {
            candle_core::bail!("contrast over more channels than the maps' {f}");
        }
        let channels = 2 * f + extra_channels;
        let mut volumes = Volumes::zeros(groups, dims, channels, pad);
        let [_, _, w] = dims;
        let rows_per_unit = match contrast {
            Some(_) => voxels / w,
            None => 1,
        };
        let unit_len = rows_per_unit * volumes.row_len() * channels;
        let layout = UnitLayout {
            points,
            rows_per_unit,
            row: w,
            voxels,
            pad,
            contrast,
            extra,
            extra_channels,
        };
        volumes
            .data
            .par_chunks_mut(unit_len)
            .enumerate()
            .for_each_init(
                || (Vec::new(), vec![0f32; 3 * f]),
                |scratch, (unit, out)| {
                    #[cfg(target_arch = "x86_64")]
                    if std::arch::is_x86_feature_detected!("avx2") {
                        // SAFETY: the CPU has AVX2, which is all the
                        // function enables.
                        unsafe { self.fuse_unit_avx2(&layout, unit, out, scratch) };
                        return;
                    }
                    self.fuse_unit(&layout, unit, out, scratch);
                },
            );
        Ok(volumes)
    }

    /// [`ViewMaps::fuse_unit`] compiled for AVX2 (the same operations: the
    /// same bits, in wider registers).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn fuse_unit_avx2(
        &self,
        layout: &UnitLayout,
        unit: usize,
        out: &mut [f32],
        scratch: &mut UnitScratch,
    ) {
        self.fuse_unit(layout, unit, out, scratch);
    }

    /// One unit of [`ViewMaps::fuse_volumes`] (a row, or a whole group
    /// with contrast) into its volume data `out`, with a worker's scratch.
    #[inline(always)]
    fn fuse_unit(
        &self,
        layout: &UnitLayout,
        unit: usize,
        out: &mut [f32],
        scratch: &mut UnitScratch,
    ) {
        let (taps, buffers) = scratch;
        let (rows_per_unit, w, contrast) = (layout.rows_per_unit, layout.row, layout.contrast);
        let (f, views) = (self.channels, self.views());
        let extra_channels = layout.extra_channels;
        let channels = 2 * f + extra_channels;
        let first_point = unit * rows_per_unit * w;
        let group = first_point / layout.voxels;
        let unit_points = &layout.points[first_point..][..rows_per_unit * w];
        self.taps_of(unit_points, taps);
        let means = contrast.map(|contrast| self.means(taps, views, contrast.channels));
        let (sample, rest) = buffers.split_at_mut(f);
        let (sum, sum_sq) = rest.split_at_mut(f);
        let extra = &layout.extra[group * extra_channels..][..extra_channels];
        for (row, out) in out.chunks_exact_mut(out.len() / rows_per_unit).enumerate() {
            for x in 0..w {
                let point = row * w + x;
                sum.fill(0.0);
                sum_sq.fill(0.0);
                for (view, tap) in taps[point * views..][..views].iter().enumerate() {
                    self.sample(tap, 0, sample);
                    if let (Some(contrast), Some(means)) = (contrast, &means) {
                        let mean = &means[view * contrast.channels..][..contrast.channels];
                        for (s, m) in sample[f - contrast.channels..].iter_mut().zip(mean) {
                            *s = (*s / (m + contrast.epsilon) - 1.0) * contrast.scale;
                        }
                    }
                    for ((s, q), &v) in sum.iter_mut().zip(sum_sq.iter_mut()).zip(sample.iter()) {
                        *s += v;
                        *q += v * v;
                    }
                }
                let voxel = &mut out[(layout.pad + x) * channels..][..channels];
                let inverse = 1.0 / views as f32;
                for c in 0..f {
                    let mean = sum[c] * inverse;
                    voxel[c] = mean;
                    voxel[f + c] = sum_sq[c] * inverse - mean * mean;
                }
                voxel[2 * f..].copy_from_slice(extra);
            }
        }
    }

    /// How much the views disagree at `points`, as
    /// [`crate::model::sampler::view_disagreement`] measures it (the share
    /// of the fused feature energy that is variance over views, averaged
    /// over points), from these maps.
    pub fn disagreement(&self, points: &[[f32; 3]]) -> f32 {
        let (views, f) = (self.views(), self.channels);
        if points.is_empty() || views == 0 {
            return f32::NAN;
        }
        let inverse = 1.0 / views as f32;
        let shares: f64 = points
            .par_iter()
            .map_init(
                || vec![0f32; 3 * f],
                |buffers, &point| {
                    let (sample, rest) = buffers.split_at_mut(f);
                    let (sum, sum_sq) = rest.split_at_mut(f);
                    sum.fill(0.0);
                    sum_sq.fill(0.0);
                    for view in 0..views {
                        self.sample(&self.taps(view, point), 0, sample);
                        for ((s, q), &v) in sum.iter_mut().zip(sum_sq.iter_mut()).zip(&*sample) {
                            *s += v;
                            *q += v * v;
                        }
                    }
                    let (mut spread, mut energy) = (0f32, 0f32);
                    for (&s, &q) in sum.iter().zip(&*sum_sq) {
                        let mean = s * inverse;
                        let variance = (q * inverse - mean * mean).max(0.0);
                        spread += variance;
                        energy += mean * mean + variance;
                    }
                    f64::from(spread / (energy + 1e-12))
                },
            )
            .sum();
        (shares / points.len() as f64) as f32
    }

    /// Per view, the mean of the trailing `channels` samples over a
    /// group's points, from their `taps` (point-major, view-minor):
    /// (views, channels).
    fn means(&self, taps: &[[(usize, f32); 4]], views: usize, channels: usize) -> Vec<f32> {
        let first = self.channels - channels;
        let points = taps.len() / views;
        let mut means = vec![0f32; views * channels];
        // Only the colour channels: the means need nothing else.
        let mut sample = vec![0f32; channels];
        for (view, mean) in means.chunks_exact_mut(channels).enumerate() {
            for point in 0..points {
                self.sample(&taps[point * views + view], first, &mut sample);
                for (m, s) in mean.iter_mut().zip(&sample) {
                    *m += s;
                }
            }
            mean.iter_mut().for_each(|m| *m /= points as f32);
        }
        means
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::local::{CONTRAST_EPSILON, CONTRAST_SCALE, grid_contrast};
    use crate::model::sampler::sample_and_fuse_with;
    use candle_core::Device;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_views_disagreement_is_that_of_the_candle_path() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (views, channels, height, width) = (3, 6, 20, 24);
        let values: Vec<f32> = (0..views * channels * height * width)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let features = Tensor::from_vec(values, (views, channels, height, width), &Device::Cpu)?;
        // Cameras 2 units in front of the origin, looking along +z, some
        // points off the maps.
        let projections: Vec<f32> = (0..views)
            .flat_map(|v| {
                let shift = v as f32 * 0.1;
                [
                    10.0,
                    0.0,
                    12.0,
                    24.0 + shift,
                    0.0,
                    10.0,
                    10.0,
                    20.0,
                    0.0,
                    0.0,
                    1.0,
                    2.0,
                ]
            })
            .collect();
        let projections = Tensor::from_vec(projections, (views, 3, 4), &Device::Cpu)?;
        let points: Vec<[f32; 3]> = (0..50)
            .map(|_| {
                let mut coordinate = || rng.random_range(-1.5f32..1.5);
                [coordinate(), coordinate(), coordinate() * 0.3]
            })
            .collect();
        let flat: Vec<f32> = points.iter().flatten().copied().collect();
        let tensor = Tensor::from_vec(flat, (points.len(), 3), &Device::Cpu)?;
        let expected = crate::model::sampler::view_disagreement(&features, &projections, &tensor)?;
        let fast = ViewMaps::new(&features, &projections)?.disagreement(&points);
        assert!(expected > 0.05, "a test that sees disagreement: {expected}");
        assert!(
            (fast - expected).abs() <= 1e-5 * expected.abs().max(1.0),
            "{fast} against {expected}"
        );
        Ok(())
    }

    #[test]
    fn taps_eight_at_a_time_are_the_taps_one_by_one() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let (views, channels, height, width) = (2, 3, 9, 11);
        let features = Tensor::zeros((views, channels, height, width), DType::F32, &Device::Cpu)?;
        let projections = Tensor::from_vec(
            [
                [
                    4.0f32, 0.0, 5.0, 10.0, 0.0, 4.0, 4.0, 8.0, 0.0, 0.0, 1.0, 2.0,
                ],
                [3.0, 0.5, 5.0, 10.0, 0.0, 3.5, 4.0, 8.0, 0.1, 0.0, 1.0, 2.0],
            ]
            .concat(),
            (views, 3, 4),
            &Device::Cpu,
        )?;
        let maps = ViewMaps::new(&features, &projections)?;
        // On and off the maps, one at the first camera's centre (no taps),
        // 8·4 + 3 points: whole groups of eight and a rest.
        let mut points: Vec<[f32; 3]> = (0..35)
            .map(|_| std::array::from_fn(|_| rng.random_range(-3.0f32..3.0)))
            .collect();
        points[5] = [0.0, 0.0, -2.0];
        let mut taps = Vec::new();
        maps.taps_of(&points, &mut taps);
        let one_by_one: Vec<[(usize, f32); 4]> = points
            .iter()
            .flat_map(|&point| (0..views).map(move |view| (view, point)))
            .map(|(view, point)| maps.taps(view, point))
            .collect();
        assert_eq!(taps, one_by_one);
        assert!(
            taps.iter().flatten().any(|&(_, weight)| weight == 0.0),
            "taps off the map"
        );
        assert!(
            taps.iter().flatten().any(|&(_, weight)| weight > 0.1),
            "taps on it"
        );
        Ok(())
    }

    #[test]
    fn channels_last_is_the_permuted_tensor() -> Result<()> {
        // Pixels per view not a multiple of the block, one view, one channel.
        for (views, channels, height, width) in [(3, 5, 17, 23), (1, 1, 2, 3), (2, 11, 16, 16)] {
            let n = views * channels * height * width;
            let values: Vec<f32> = (0..n).map(|i| i as f32).collect();
            let planes = Tensor::from_vec(
                values.clone(),
                (views, channels, height, width),
                &Device::Cpu,
            )?;
            let expected = planes
                .permute((0, 2, 3, 1))?
                .flatten_all()?
                .to_vec1::<f32>()?;
            assert_eq!(channels_last(&values, channels, height * width), expected);
        }
        Ok(())
    }

    #[test]
    fn floor_is_the_standard_floor() {
        for x in [
            -2.5f32, -1.0, -0.3, -0.0, 0.0, 0.7, 1.0, 3.999, 1e7, -1e7, 1e9,
        ] {
            assert_eq!(floor(x), x.floor(), "{x}");
        }
        assert!(floor(f32::NAN).is_nan());
        assert_eq!(floor(f32::INFINITY), f32::INFINITY);
    }

    #[test]
    fn fused_volumes_match_the_candle_sampler() -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let device = Device::Cpu;
        let (views, channels, height, width) = (3, 5, 7, 9);
        let values: Vec<f32> = (0..views * channels * height * width)
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        let features = Tensor::from_vec(values, (views, channels, height, width), &device)?;
        // Cameras 2 units down −z of the points, looking at them: most
        // points land on the map, some off it (zero padding).
        let projections: Vec<f32> = (0..views)
            .flat_map(|v| {
                let f = 3.0 + v as f32;
                [f, 0.0, 4.0, 8.0, 0.0, f, 3.0, 6.0, 0.0, 0.0, 1.0, 2.0]
            })
            .collect();
        let projections = Tensor::from_vec(projections, (views, 3, 4), &device)?;
        let (groups, dims) = (4, [2, 2, 2]);
        let points: Vec<[f32; 3]> = (0..groups * 8)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.5..1.5)))
            .collect();
        let extra: Vec<f32> = (0..groups * 2)
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        let flat: Vec<f32> = points.iter().flatten().copied().collect();
        let point_tensor = Tensor::from_vec(flat, (groups * 8, 3), &device)?;
        let maps = ViewMaps::new(&features, &projections)?;
        for contrast in [None, Some(2)] {
            let expected =
                sample_and_fuse_with(&features, &projections, &point_tensor, |samples| {
                    let Some(colour) = contrast else {
                        return Ok(samples);
                    };
                    let plain = channels - colour;
                    Tensor::cat(
                        &[
                            samples.narrow(0, 0, plain)?,
                            grid_contrast(&samples.narrow(0, plain, colour)?, groups)?,
                        ],
                        0,
                    )
                })?; // (N, 2F)
            let fused = maps.fuse_volumes(
                &points,
                dims,
                1,
                contrast.map(|channels| GroupContrast {
                    channels,
                    epsilon: CONTRAST_EPSILON as f32,
                    scale: CONTRAST_SCALE as f32,
                }),
                &extra,
                2,
            )?;
            let fast = fused
                .to_tensor(&device)? // (groups, 2F + 2, 2, 2, 2)
                .reshape((groups, 2 * channels + 2, 8))?
                .permute((0, 2, 1))?
                .reshape((groups * 8, 2 * channels + 2))?;
            let scale = expected.abs()?.max_all()?.to_scalar::<f32>()?;
            let error = (fast.narrow(1, 0, 2 * channels)? - &expected)?
                .abs()?
                .max_all()?
                .to_scalar::<f32>()?;
            assert!(
                error < 1e-5 * scale,
                "contrast {contrast:?}: max error {error} of {scale}"
            );
            let uv = fast.narrow(1, 2 * channels, 2)?.to_vec2::<f32>()?;
            for (i, row) in uv.iter().enumerate() {
                assert_eq!(row.as_slice(), &extra[i / 8 * 2..][..2]);
            }
        }
        Ok(())
    }
}
