//! A network input view as the classical steps around the networks read it:
//! its RGB in 0…1 at the network's image scale, its projection and camera
//! centre, and a bilinear colour lookup at world points. The surface sweep
//! and the multi-view consistency check of a set both read views this way.

use candle_core::{Result, Tensor};
use nalgebra::{Matrix3, Matrix3x4, Point3, Vector3, Vector4};

use super::kernels::has_avx2;
use super::preprocess::unnormalized_rgb;

/// One view of a set, read at world points.
pub struct ViewImage {
    /// RGB in 0…1 per pixel and a zero, row-major (H, W): a bilinear read
    /// touches two cache lines, not twelve as planes would, and blends a
    /// pixel's channels in one vector operation.
    rgb: Vec<[f32; 4]>,
    width: usize,
    height: usize,
    /// W / (W − 1) and H / (H − 1): corner-aligned pixel positions to
    /// `align_corners` false ones.
    scale_x: f32,
    scale_y: f32,
    /// `K·[R|t]`, model world units, at the network input's scale.
    projection: Matrix3x4<f32>,
    /// Camera centre, world.
    pub centre: Point3<f32>,
}

impl ViewImage {
    /// The views of network inputs (V, 3, H, W) and projections (V, 3, 4).
    pub fn all(inputs: &Tensor, projections: &Tensor) -> Result<Vec<ViewImage>> {
        let (views, _, height, width) = inputs.dims4()?;
        let rgb = unnormalized_rgb(inputs)?;
        let matrices = projections.to_vec3::<f32>()?;
        (0..views)
            .map(|v| {
                let rows = &matrices[v];
                let rgb = rgb.get(v)?.flatten_all()?.to_vec1::<f32>()?;
                ViewImage::new(rgb, width, height, Matrix3x4::from_fn(|r, c| rows[r][c]))
                    .ok_or_else(|| {
                        candle_core::Error::Msg(format!(
                            "view {v}: singular projection, or an image under 2×2 pixels \
                             or over 2³¹ ({width}×{height})"
                        ))
                    })
            })
            .collect()
    }

    /// A view of RGB planes `rgb` (3, `height`, `width`) in 0…1 seen
    /// through `projection`; `None` for a singular projection, planes of
    /// another size, an image narrower or lower than 2 pixels or one of
    /// more pixels than a 32-bit index reaches.
    pub fn new(
        rgb: Vec<f32>,
        width: usize,
        height: usize,
        projection: Matrix3x4<f32>,
    ) -> Option<ViewImage> {
        let m: Matrix3<f32> = projection.fixed_columns::<3>(0).into_owned();
        let centre = Point3::from(-(m.try_inverse()? * projection.column(3)));
        let plane = width * height;
        if rgb.len() != 3 * plane || width < 2 || height < 2 || plane > i32::MAX as usize {
            return None;
        }
        let rgb = (0..plane)
            .map(|i| [rgb[i], rgb[plane + i], rgb[2 * plane + i], 0.0])
            .collect();
        Some(ViewImage {
            rgb,
            width,
            height,
            scale_x: width as f32 / (width as f32 - 1.0),
            scale_y: height as f32 / (height as f32 - 1.0),
            projection,
            centre,
        })
    }

    /// Whether a surface at `point` with unit `normal` faces the camera at
    /// least by the cosine `min_facing`.
    pub fn faces(&self, point: &Point3<f32>, normal: &Vector3<f32>, min_facing: f32) -> bool {
        (self.centre - point)
            .try_normalize(1e-12)
            .is_some_and(|to_camera| normal.dot(&to_camera) >= min_facing)
    }

    /// Bilinear RGB at world point `p`, `None` outside the image or behind
    /// the camera. Pixel positions are read as the local stage reads them
    /// (grid_sample, `align_corners` false, of corner-aligned coordinates).
    pub fn colour(&self, p: &Point3<f32>) -> Option<[f32; 3]> {
        self.colour_at(&self.project(p))
    }

    /// `p` in homogeneous image coordinates (`K·[R|t]·[p; 1]`).
    pub fn project(&self, p: &Point3<f32>) -> Vector3<f32> {
        self.projection * Vector4::new(p.x, p.y, p.z, 1.0)
    }

    /// How homogeneous image coordinates change per unit of world
    /// direction `d` (the projection is affine in the point).
    pub fn project_direction(&self, d: &Vector3<f32>) -> Vector3<f32> {
        self.projection.fixed_columns::<3>(0) * d
    }

    /// [`ViewImage::colour`] of a point already projected ([`ViewImage::project`]):
    /// a sweep steps many points along a line in one view at the cost of an
    /// addition each.
    pub fn colour_at(&self, h: &Vector3<f32>) -> Option<[f32; 3]> {
        let (x, y) = self.pixel(h.x, h.y, h.z);
        self.inside(h.z, x, y).then(|| {
            let [r, g, b, _] = self.bilinear(x, y);
            [r, g, b]
        })
    }

    /// The colours (RGB and a zero) of the points `at + Σᵢ step[i]·directions[i]`
    /// over the steps of `lattice` (homogeneous image coordinates, as
    /// [`ViewImage::project`] and [`ViewImage::project_direction`] give
    /// them), one [`ViewImage::colour_at`] each to the bit, appended to `out`
    /// in the lattice's order; `false`, and `out` as it was, where any point
    /// is outside the image or behind the camera. A sweep reads a whole
    /// profile this way: every point's texel first, then the reads, without
    /// a branch per point; eight points at a time where the CPU has AVX2.
    pub fn colours_on_lattice(
        &self,
        at: &Vector3<f32>,
        directions: &[Vector3<f32>; 3],
        lattice: &Lattice,
        texels: &mut Texels,
        out: &mut Vec<[f32; 4]>,
    ) -> bool {
        self.read_lattice(
            &Placement { at, directions },
            lattice,
            texels,
            out,
            has_avx2(),
        )
    }

    /// [`ViewImage::colours_on_lattice`] with AVX2 (`simd`, which the
    /// caller has checked the CPU for) or portable loops.
    fn read_lattice(
        &self,
        placement: &Placement,
        lattice: &Lattice,
        texels: &mut Texels,
        out: &mut Vec<[f32; 4]>,
        simd: bool,
    ) -> bool {
        texels.fit(lattice);
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `simd` only where the CPU has AVX2, which is all the
        // functions enable.
        let inside = match simd {
            true => unsafe { self.texels_avx2(placement, lattice, texels) },
            false => self.texels(placement, lattice, texels),
        };
        #[cfg(not(target_arch = "x86_64"))]
        let inside = self.texels(placement, lattice, texels);
        if !inside {
            return false;
        }
        let first = out.len();
        out.resize(first + lattice.len(), [0.0; 4]);
        let reads = &mut out[first..];
        #[cfg(target_arch = "x86_64")]
        if simd {
            // SAFETY: as above; every texel is inside (checked above).
            unsafe { self.blend_texels_avx2(texels, reads) };
            return true;
        }
        let fractions = texels.fx.iter().zip(&texels.fy);
        for ((read, &texel), (&fx, &fy)) in reads.iter_mut().zip(&texels.first).zip(fractions) {
            *read = self.blend(texel, [fx, fy]);
        }
        true
    }

    /// [`ViewImage::texels`] eight points at a time: the same operations
    /// in the same order as [`ViewImage::pixel`] and [`ViewImage::texel`],
    /// so the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn texels_avx2(
        &self,
        placement: &Placement,
        lattice: &Lattice,
        texels: &mut Texels,
    ) -> bool {
        use std::arch::x86_64::*;
        let n = lattice.len();
        let (at, [d0, d1, d2]) = (placement.at, placement.directions);
        let [s0, s1, s2] = &lattice.steps;
        let splat = _mm256_set1_ps;
        let (last_x, last_y) = (self.width as f32 - 1.0, self.height as f32 - 1.0);
        let (corner_x, corner_y) = (
            _mm256_set1_epi32(self.width as i32 - 2),
            _mm256_set1_epi32(self.height as i32 - 2),
        );
        let width = _mm256_set1_epi32(self.width as i32);
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mut inside = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
        for k in (0..n).step_by(8) {
            // SAFETY: k + 8 is at most the padded length of every step
            // array and texel array ([`Texels::fit`]).
            let (t0, t1, t2) = unsafe {
                (
                    _mm256_loadu_ps(s0.as_ptr().add(k)),
                    _mm256_loadu_ps(s1.as_ptr().add(k)),
                    _mm256_loadu_ps(s2.as_ptr().add(k)),
                )
            };
            let along = |origin: f32, a: f32, b: f32, c: f32| {
                let sum = _mm256_add_ps(splat(origin), _mm256_mul_ps(splat(a), t0));
                let sum = _mm256_add_ps(sum, _mm256_mul_ps(splat(b), t1));
                _mm256_add_ps(sum, _mm256_mul_ps(splat(c), t2))
            };
            let hx = along(at.x, d0.x, d1.x, d2.x);
            let hy = along(at.y, d0.y, d1.y, d2.y);
            let hz = along(at.z, d0.z, d1.z, d2.z);
            let depth = _mm256_div_ps(splat(1.0), hz);
            let x = _mm256_sub_ps(
                _mm256_mul_ps(_mm256_mul_ps(hx, depth), splat(self.scale_x)),
                splat(0.5),
            );
            let y = _mm256_sub_ps(
                _mm256_mul_ps(_mm256_mul_ps(hy, depth), splat(self.scale_y)),
                splat(0.5),
            );
            let seen = _mm256_and_ps(
                _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_GT_OQ>(hz, _mm256_setzero_ps()),
                    _mm256_cmp_ps::<_CMP_GE_OQ>(x, _mm256_setzero_ps()),
                ),
                _mm256_and_ps(
                    _mm256_and_ps(
                        _mm256_cmp_ps::<_CMP_LE_OQ>(x, splat(last_x)),
                        _mm256_cmp_ps::<_CMP_GE_OQ>(y, _mm256_setzero_ps()),
                    ),
                    _mm256_cmp_ps::<_CMP_LE_OQ>(y, splat(last_y)),
                ),
            );
            // The padding's lanes count as seen.
            let padding = _mm256_cmpgt_epi32(lanes, _mm256_set1_epi32((n - k) as i32 - 1));
            inside = _mm256_and_ps(inside, _mm256_or_ps(seen, _mm256_castsi256_ps(padding)));
            // Truncation is the floor where the point is inside (x, y ≥ 0);
            // elsewhere the texel is never read.
            let x0 = _mm256_min_epi32(_mm256_cvttps_epi32(x), corner_x);
            let y0 = _mm256_min_epi32(_mm256_cvttps_epi32(y), corner_y);
            let fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(x0));
            let fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(y0));
            let first = _mm256_add_epi32(_mm256_mullo_epi32(y0, width), x0);
            // SAFETY: as the loads above.
            unsafe {
                _mm256_storeu_si256(texels.first.as_mut_ptr().add(k).cast(), first);
                _mm256_storeu_ps(texels.fx.as_mut_ptr().add(k), fx);
                _mm256_storeu_ps(texels.fy.as_mut_ptr().add(k), fy);
            }
        }
        _mm256_movemask_ps(inside) == 0xff
    }

    /// The reads of inside `texels` into `reads` (one per lattice point),
    /// each as two 256-bit loads of a pixel pair blended with the same
    /// multiplies and adds as [`ViewImage::blend`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn blend_texels_avx2(&self, texels: &Texels, reads: &mut [[f32; 4]]) {
        use std::arch::x86_64::*;
        let rgb = self.rgb.as_ptr().cast::<f32>();
        let fractions = texels.fx.iter().zip(&texels.fy);
        for ((read, &texel), (&fx, &fy)) in reads.iter_mut().zip(&texels.first).zip(fractions) {
            let texel = texel as usize;
            // SAFETY: an inside point's block starts at a pixel from (0, 0)
            // to (W − 2, H − 2) ([`ViewImage::texel`]): its two runs of two
            // pixels (eight floats each) lie within the image.
            unsafe {
                let weights = _mm256_set_m128(_mm_set1_ps(fx), _mm_set1_ps(1.0 - fx));
                let top = _mm256_mul_ps(_mm256_loadu_ps(rgb.add(4 * texel)), weights);
                let bottom =
                    _mm256_mul_ps(_mm256_loadu_ps(rgb.add(4 * (texel + self.width))), weights);
                let top = _mm_add_ps(_mm256_castps256_ps128(top), _mm256_extractf128_ps::<1>(top));
                let bottom = _mm_add_ps(
                    _mm256_castps256_ps128(bottom),
                    _mm256_extractf128_ps::<1>(bottom),
                );
                let blended = _mm_add_ps(
                    _mm_mul_ps(top, _mm_set1_ps(1.0 - fy)),
                    _mm_mul_ps(bottom, _mm_set1_ps(fy)),
                );
                _mm_storeu_ps(read.as_mut_ptr(), blended);
            }
        }
    }

    /// The texels of the lattice's points placed at `placement` into
    /// `texels` (fitted to the lattice); whether all of them are inside.
    fn texels(&self, placement: &Placement, lattice: &Lattice, texels: &mut Texels) -> bool {
        let (at, [d0, d1, d2]) = (placement.at, placement.directions);
        let mut inside = true;
        for k in 0..lattice.len() {
            let [s0, s1, s2] = [0, 1, 2].map(|i| lattice.steps[i][k]);
            // The sum in the order `at + d0·s0 + d1·s1 + d2·s2` of vectors
            // takes: the same bits as the point read on its own.
            let hx = at.x + d0.x * s0 + d1.x * s1 + d2.x * s2;
            let hy = at.y + d0.y * s0 + d1.y * s1 + d2.y * s2;
            let hz = at.z + d0.z * s0 + d1.z * s1 + d2.z * s2;
            let (x, y) = self.pixel(hx, hy, hz);
            inside &= self.inside(hz, x, y);
            let (first, [fx, fy]) = self.texel(x, y);
            (texels.first[k], texels.fx[k], texels.fy[k]) = (first, fx, fy);
        }
        inside
    }

    /// Pixel position (x, y) of homogeneous image coordinates, as the local
    /// stage's grid_sample (`align_corners` false) reads corner-aligned ones.
    #[inline(always)]
    fn pixel(&self, hx: f32, hy: f32, hz: f32) -> (f32, f32) {
        // One division per read: a sweep reads hundreds per vertex.
        let depth = 1.0 / hz;
        (
            hx * depth * self.scale_x - 0.5,
            hy * depth * self.scale_y - 0.5,
        )
    }

    /// Whether a pixel position of depth `hz` can be read: in front of the
    /// camera, within the image (false for NaN).
    #[inline(always)]
    fn inside(&self, hz: f32, x: f32, y: f32) -> bool {
        let (w, h) = (self.width as f32, self.height as f32);
        (hz > 0.0) & (x >= 0.0) & (x <= w - 1.0) & (y >= 0.0) & (y <= h - 1.0)
    }

    /// Bilinear RGB and a zero at a pixel position that
    /// [`ViewImage::inside`] accepts.
    #[inline(always)]
    fn bilinear(&self, x: f32, y: f32) -> [f32; 4] {
        let (first, fraction) = self.texel(x, y);
        self.blend(first, fraction)
    }

    /// The first pixel (row-major index) of the 2×2 block a bilinear read
    /// at (x, y) blends, and the weights of its far column and row.
    #[inline(always)]
    fn texel(&self, x: f32, y: f32) -> (i32, [f32; 2]) {
        // Both are ≥ 0 where the point is inside: truncation is the floor,
        // without a libm call. The block's corner stays one short of the
        // last column and row, so that it is two pairs of neighbouring
        // pixels: on the last column (row) the far pixel's weight is then
        // exactly 1, the same colour.
        let x0 = (x as i32).clamp(0, self.width as i32 - 2);
        let y0 = (y as i32).clamp(0, self.height as i32 - 2);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        (y0 * self.width as i32 + x0, [fx, fy])
    }

    /// The bilinear blend of the block at `first` ([`ViewImage::texel`]).
    #[inline(always)]
    fn blend(&self, first: i32, [fx, fy]: [f32; 2]) -> [f32; 4] {
        let first = first as usize;
        let block = &self.rgb[first..first + self.width + 2];
        let (a, b) = (&block[0], &block[1]);
        let (c, d) = (&block[self.width], &block[self.width + 1]);
        std::array::from_fn(|k| {
            (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
        })
    }
}

/// Where a lattice's points lie in a view: the point of zero steps and the
/// three step directions, homogeneous image coordinates.
struct Placement<'a> {
    at: &'a Vector3<f32>,
    directions: &'a [Vector3<f32>; 3],
}

/// The steps of a lattice of points along three directions
/// ([`ViewImage::colours_on_lattice`]), one array per direction, padded
/// with zero steps to a multiple of eight points: the layout its texel loop
/// reads eight points at a time.
#[derive(Debug, Clone, Default)]
pub struct Lattice {
    steps: [Vec<f32>; 3],
    len: usize,
}

impl Lattice {
    /// The lattice of `steps` (per point, its step along each direction).
    pub fn new(steps: &[[f32; 3]]) -> Lattice {
        let padded = steps.len().next_multiple_of(8);
        Lattice {
            steps: std::array::from_fn(|i| {
                let mut along: Vec<f32> = steps.iter().map(|s| s[i]).collect();
                along.resize(padded, 0.0);
                along
            }),
            len: steps.len(),
        }
    }

    /// Points in the lattice.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the lattice has no points.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Where a lattice's points are read (per point, its block's first pixel
/// and bilinear weights, one array each as the texel loop writes them):
/// scratch kept from one lattice to the next.
#[derive(Debug, Clone, Default)]
pub struct Texels {
    first: Vec<i32>,
    fx: Vec<f32>,
    fy: Vec<f32>,
}

impl Texels {
    /// Room for `lattice`'s points, padding included.
    fn fit(&mut self, lattice: &Lattice) {
        let padded = lattice.steps[0].len();
        self.first.resize(padded, 0);
        self.fx.resize(padded, 0.0);
        self.fy.resize(padded, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3 × 2 view whose projection is `[I | 0]`: a point (X, Y, 1) is read
    /// at pixel ((X·w/(w − 1)) − 0.5, (Y·h/(h − 1)) − 0.5).
    fn view() -> ViewImage {
        let (w, h) = (3usize, 2usize);
        let planes: Vec<f32> = (0..3 * w * h).map(|i| i as f32 / 20.0).collect();
        ViewImage::new(planes, w, h, Matrix3x4::identity()).expect("a regular view")
    }

    fn at_pixel(x: f32, y: f32) -> Point3<f32> {
        let (w, h) = (3.0f32, 2.0f32);
        Point3::new((x + 0.5) * (w - 1.0) / w, (y + 0.5) * (h - 1.0) / h, 1.0)
    }

    #[test]
    fn bilinear_reads_blend_the_four_pixels_and_stop_at_the_edges() {
        let view = view();
        let red = |x: usize, y: usize| (y * 3 + x) as f32 / 20.0;
        let mid = view.colour(&at_pixel(0.25, 0.5)).unwrap();
        let expected = (red(0, 0) * 0.75 + red(1, 0) * 0.25) * 0.5
            + (red(0, 1) * 0.75 + red(1, 1) * 0.25) * 0.5;
        assert!((mid[0] - expected).abs() < 1e-5, "{mid:?} vs {expected}");
        // The last pixel exactly, and the green plane behind it.
        let corner = view.colour(&at_pixel(2.0, 1.0)).unwrap();
        assert!((corner[0] - red(2, 1)).abs() < 1e-5, "{corner:?}");
        assert!((corner[1] - (6.0 + 5.0) / 20.0).abs() < 1e-5, "{corner:?}");
        assert!(
            view.colour(&at_pixel(2.1, 0.0)).is_none(),
            "beyond the right edge"
        );
        assert!(view.colour(&at_pixel(0.0, -0.1)).is_none(), "above the top");
        assert!(
            view.colour(&Point3::new(0.5, 0.5, -1.0)).is_none(),
            "behind the camera"
        );
    }

    #[test]
    fn a_lattice_reads_as_its_points_one_by_one_or_not_at_all() {
        let view = view();
        let at = view.project(&at_pixel(0.6, 0.4));
        let directions = [
            Vector3::new(0.05, 0.02, 0.01),
            Vector3::new(0.1, 0.0, 0.0),
            Vector3::new(0.0, 0.1, 0.0),
        ];
        let steps: Vec<[f32; 3]> = (-2..=2)
            .flat_map(|t| [[t as f32, 1.0, 0.0], [t as f32, 0.0, -1.0]])
            .collect();
        let lattice = Lattice::new(&steps);
        let (mut texels, mut out) = (Texels::default(), vec![[9.0f32; 4]]);
        assert!(view.colours_on_lattice(&at, &directions, &lattice, &mut texels, &mut out));
        assert_eq!(out.len(), 1 + steps.len(), "appended after what was there");
        for (s, read) in steps.iter().zip(&out[1..]) {
            let h = at + directions[0] * s[0] + directions[1] * s[1] + directions[2] * s[2];
            assert_eq!(
                Some([read[0], read[1], read[2]]),
                view.colour_at(&h),
                "step {s:?}"
            );
            assert_eq!(read[3], 0.0);
        }
        let far = [directions[0] * 40.0, directions[1], directions[2]];
        assert!(!view.colours_on_lattice(&at, &far, &lattice, &mut texels, &mut out));
        assert_eq!(out.len(), 1 + steps.len(), "nothing appended");
    }

    #[test]
    fn both_lattice_loops_read_every_point_as_it_reads_alone() {
        // A 23 × 17 view of varied colours, lattices of 1 to 40 points (whole
        // and partial groups of eight) in and partly out of the image.
        let (w, h) = (23usize, 17usize);
        let planes: Vec<f32> = (0..3 * w * h)
            .map(|i| ((i * 37) % 101) as f32 / 100.0)
            .collect();
        let projection = Matrix3x4::new(
            10.0, 0.0, 0.0, 22.0, 0.0, 10.0, 0.0, 16.0, 0.0, 0.0, 0.05, 2.0,
        );
        let view = ViewImage::new(planes, w, h, projection).expect("a regular view");
        let directions = [
            Vector3::new(0.6, -0.4, 0.02),
            Vector3::new(2.2, 0.2, 0.0),
            Vector3::new(-0.2, 1.8, 0.04),
        ];
        let cases = [
            (1, 0.0f32, true),
            (8, 0.0, true),
            (13, 0.5, true),
            (40, -0.4, true),
        ];
        for (len, centre, inside) in cases.into_iter().chain([(40, 30.0, false)]) {
            let steps: Vec<[f32; 3]> = (0..len)
                .map(|k| {
                    let k = k as f32;
                    [
                        k * 0.37 - 3.0 + centre,
                        (k * 0.61).sin() * 2.0,
                        (k * 0.23).cos() * 2.0,
                    ]
                })
                .collect();
            let at = view.project(&Point3::origin());
            let alone: Option<Vec<[f32; 3]>> = steps
                .iter()
                .map(|s| {
                    let p = at + directions[0] * s[0] + directions[1] * s[1] + directions[2] * s[2];
                    view.colour_at(&p)
                })
                .collect();
            assert_eq!(alone.is_some(), inside, "{len} points from {centre}");
            let lattice = Lattice::new(&steps);
            let mut texels = Texels::default();
            let mut reads = |portable: bool| {
                let mut out = vec![[7.0f32; 4]];
                let inside = match portable {
                    true => {
                        let placement = Placement {
                            at: &at,
                            directions: &directions,
                        };
                        view.read_lattice(&placement, &lattice, &mut texels, &mut out, false)
                    }
                    false => {
                        view.colours_on_lattice(&at, &directions, &lattice, &mut texels, &mut out)
                    }
                };
                inside.then(|| {
                    out[1..]
                        .iter()
                        .map(|r| [r[0], r[1], r[2]])
                        .collect::<Vec<_>>()
                })
            };
            assert_eq!(reads(true), alone, "portable, {len} points from {centre}");
            assert_eq!(
                reads(false),
                alone,
                "dispatched, {len} points from {centre}"
            );
        }
    }
}
