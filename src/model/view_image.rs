//! A network input view as the classical steps around the networks read it:
//! its RGB in 0…1 at the network's image scale, its projection and camera
//! centre, and a bilinear colour lookup at world points. The surface sweep
//! and the multi-view consistency check of a set both read views this way.

use candle_core::{Result, Tensor};
use nalgebra::{Matrix3, Matrix3x4, Point3, Vector3, Vector4};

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
                            "view {v}: singular projection or an image under 2×2 pixels \
                             ({width}×{height})"
                        ))
                    })
            })
            .collect()
    }

    /// A view of RGB planes `rgb` (3, `height`, `width`) in 0…1 seen
    /// through `projection`; `None` for a singular projection, planes of
    /// another size or an image narrower or lower than 2 pixels.
    pub fn new(
        rgb: Vec<f32>,
        width: usize,
        height: usize,
        projection: Matrix3x4<f32>,
    ) -> Option<ViewImage> {
        let m: Matrix3<f32> = projection.fixed_columns::<3>(0).into_owned();
        let centre = Point3::from(-(m.try_inverse()? * projection.column(3)));
        let plane = width * height;
        if rgb.len() != 3 * plane || width < 2 || height < 2 {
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

    /// The colours (RGB and a zero) of the points `at + Σᵢ steps[k][i]·directions[i]`
    /// (homogeneous image coordinates, as [`ViewImage::project`] and
    /// [`ViewImage::project_direction`] give them), one [`ViewImage::colour_at`]
    /// each, appended to `out` in the order of `steps`; `false`, and `out`
    /// as it was, where any point is outside the image or behind the camera.
    /// A sweep reads a whole profile this way: positions first (a loop that
    /// vectorises), then the reads, without a branch per point.
    pub fn colours_on_lattice(
        &self,
        at: &Vector3<f32>,
        directions: &[Vector3<f32>; 3],
        steps: &[[f32; 3]],
        positions: &mut Vec<[f32; 2]>,
        out: &mut Vec<[f32; 4]>,
    ) -> bool {
        let [d0, d1, d2] = directions;
        positions.clear();
        positions.resize(steps.len(), [0.0; 2]);
        let mut inside = true;
        for (&[s0, s1, s2], position) in steps.iter().zip(positions.iter_mut()) {
            // The sum in the order `at + d0·s0 + d1·s1 + d2·s2` of vectors
            // takes: the same bits as the point read on its own.
            let hx = at.x + d0.x * s0 + d1.x * s1 + d2.x * s2;
            let hy = at.y + d0.y * s0 + d1.y * s1 + d2.y * s2;
            let hz = at.z + d0.z * s0 + d1.z * s1 + d2.z * s2;
            let (x, y) = self.pixel(hx, hy, hz);
            inside &= self.inside(hz, x, y);
            *position = [x, y];
        }
        if inside {
            let first = out.len();
            out.resize(first + steps.len(), [0.0; 4]);
            for (read, &[x, y]) in out[first..].iter_mut().zip(positions.iter()) {
                *read = self.bilinear(x, y);
            }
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
        // Both are ≥ 0 here: truncation is the floor, without a libm call.
        // The block's corner stays one short of the last column and row, so
        // that it is two pairs of neighbouring pixels: on the last column
        // (row) the far pixel's weight is then exactly 1, the same colour.
        let x0 = (x as i32 as usize).min(self.width - 2);
        let y0 = (y as i32 as usize).min(self.height - 2);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let first = y0 * self.width + x0;
        let block = &self.rgb[first..first + self.width + 2];
        let (a, b) = (&block[0], &block[1]);
        let (c, d) = (&block[self.width], &block[self.width + 1]);
        std::array::from_fn(|k| {
            (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
        })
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
        let (mut positions, mut out) = (Vec::new(), vec![[9.0f32; 4]]);
        assert!(view.colours_on_lattice(&at, &directions, &steps, &mut positions, &mut out));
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
        assert!(!view.colours_on_lattice(&at, &far, &steps, &mut positions, &mut out));
        assert_eq!(out.len(), 1 + steps.len(), "nothing appended");
    }
}
