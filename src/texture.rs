//! Appearance of a reconstructed frame in the mesh's fixed UV layout: an
//! albedo texture baked from the frame set's views, and the geometry map
//! (world position per texel).
//!
//! Per texel of the UV square (u, v ∈ [0, 1], row 0 at v = 1): its point and
//! normal on the mesh; every view that sees the point contributes its colour
//! (linear light), weighted by the cosine of the viewing angle (to a power)
//! and by the distance to the view's silhouette and depth edges (where
//! calibration or mesh errors sample the wrong surface). Visibility is a
//! z-buffer of the mesh per view. Because colours are blended per 3-D point,
//! a seam's two sides get the same colour; texels no view sees are filled
//! from their neighbours (push-pull), and a gutter of a few texels around
//! every UV island keeps filtering at seams from reading the background.
//! Shading can be divided out with a known lighting model (the synthetic
//! rig's), otherwise the texture is the captured (lit) appearance.

use image::RgbImage;
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use crate::colour::{linear_from_srgb, srgb_u8};
use crate::mesh::raster::{ScreenVertex, rasterize};
use crate::mesh::vertex_normals;
use crate::rig::Camera;

/// How a texture is baked.
#[derive(Debug, Clone, PartialEq)]
pub struct TextureSettings {
    /// Texels per side.
    pub size: u32,
    /// A view's weight is cos(viewing angle) to this power.
    pub angle_exponent: f32,
    /// Views more grazing than this cosine do not contribute.
    pub min_cosine: f32,
    /// Pixels over which a view's weight ramps up from a silhouette or depth edge.
    pub edge_falloff_px: f32,
    /// A point is visible when it lies at most this far behind the z-buffer, metres.
    pub depth_tolerance_m: f32,
    /// Depth step between neighbouring pixels that counts as an edge, metres.
    pub depth_edge_m: f32,
    /// Texels of gutter dilated around every UV island.
    pub gutter_texels: u32,
}

impl Default for TextureSettings {
    fn default() -> Self {
        TextureSettings {
            size: 1024,
            angle_exponent: 2.0,
            min_cosine: 0.15,
            edge_falloff_px: 6.0,
            depth_tolerance_m: 0.002,
            depth_edge_m: 0.01,
            gutter_texels: 4,
        }
    }
}

/// One view of the frame set: its calibrated camera and its image (8-bit
/// sRGB, the camera's resolution).
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    /// Calibration (distortion is applied when projecting).
    pub camera: &'a Camera,
    /// The image.
    pub image: &'a RgbImage,
}

/// Why a texture cannot be baked.
#[derive(Debug, thiserror::Error)]
pub enum TextureError {
    /// An image does not have its camera's resolution.
    #[error("camera `{camera}`: image is {got:?}, calibration says {expected:?}")]
    ImageSize {
        /// Camera name.
        camera: String,
        /// Image size.
        got: (u32, u32),
        /// Calibrated size.
        expected: (u32, u32),
    },
    /// Mesh arrays disagree.
    #[error("mesh: {0}")]
    Mesh(String),
    /// Settings out of range.
    #[error("texture settings: {0}")]
    Settings(String),
    /// An output file could not be written.
    #[error("{path}: {problem}")]
    Write {
        /// File path.
        path: String,
        /// What went wrong.
        problem: String,
    },
}

/// A baked frame.
#[derive(Debug, Clone)]
pub struct BakedTexture {
    /// Texels per side.
    pub size: u32,
    /// Linear RGB per texel, row-major, row 0 at v = 1.
    pub albedo: Vec<[f32; 3]>,
    /// Total view weight per texel (0: not seen, filled from neighbours).
    pub weight: Vec<f32>,
    /// Whether the texel lies on the mesh (inside a UV triangle).
    pub on_surface: Vec<bool>,
    /// World position per texel on the mesh, metres (zero off the surface).
    pub position: Vec<[f32; 3]>,
}

impl BakedTexture {
    /// The albedo as 8-bit sRGB.
    pub fn albedo_image(&self) -> RgbImage {
        RgbImage::from_fn(self.size, self.size, |x, y| {
            image::Rgb(self.albedo[(y * self.size + x) as usize].map(srgb_u8))
        })
    }

    /// Writes the geometry map as OpenEXR: world position per texel,
    /// metres, channels R, G, B = x, y, z (float32; zero off the surface).
    pub fn write_geometry_exr(&self, path: &std::path::Path) -> Result<(), TextureError> {
        let size = self.size as usize;
        exr::prelude::write_rgb_file(path, size, size, |x, y| {
            let [px, py, pz] = self.position[y * size + x];
            (px, py, pz)
        })
        .map_err(|e| TextureError::Write {
            path: path.display().to_string(),
            problem: e.to_string(),
        })
    }

    /// Fraction of on-surface texels that some view saw.
    pub fn seen_fraction(&self) -> f64 {
        let surface = self.on_surface.iter().filter(|&&s| s).count();
        let seen = self
            .on_surface
            .iter()
            .zip(&self.weight)
            .filter(|&(&s, &w)| s && w > 0.0)
            .count();
        seen as f64 / surface.max(1) as f64
    }
}

/// Light arriving at a surface point as a function of its unit normal.
pub type Irradiance<'a> = &'a (dyn Fn(&Vector3<f32>) -> f32 + Sync);

/// Bakes the albedo and geometry maps of a mesh (`positions` in metres,
/// world frame; one UV per vertex) from `views`. `irradiance`, when given,
/// is divided out of the colours (a known lighting model, as a function of
/// the unit normal).
pub fn bake(
    positions: &[Point3<f32>],
    triangles: &[[u32; 3]],
    uvs: &[[f32; 2]],
    views: &[View],
    irradiance: Option<Irradiance>,
    settings: &TextureSettings,
) -> Result<BakedTexture, TextureError> {
    check_inputs(positions, triangles, uvs, views, settings)?;
    let normals = vertex_normals(positions, triangles);
    let surface = SurfaceMap::rasterize(positions, &normals, triangles, uvs, settings.size);
    let buffers: Vec<DepthBuffer> = views
        .par_iter()
        .map(|view| DepthBuffer::render(view.camera, positions, triangles, settings))
        .collect();
    let size = settings.size as usize;
    let mut albedo = vec![[0.0f32; 3]; size * size];
    let mut weight = vec![0.0f32; size * size];
    albedo
        .par_chunks_mut(size)
        .zip(weight.par_chunks_mut(size))
        .enumerate()
        .for_each(|(row, (colours, weights))| {
            for column in 0..size {
                let texel = row * size + column;
                let Some((point, normal)) = surface.at(texel) else {
                    continue;
                };
                let mut sum = [0.0f32; 3];
                let mut total = 0.0f32;
                for (view, buffer) in views.iter().zip(&buffers) {
                    if let Some((w, colour)) = observe(view, buffer, &point, &normal, settings) {
                        for c in 0..3 {
                            sum[c] += w * colour[c];
                        }
                        total += w;
                    }
                }
                if total > 0.0 {
                    let shading = irradiance.map_or(1.0, |e| e(&normal).max(1e-3));
                    colours[column] = sum.map(|s| s / total / shading);
                    weights[column] = total;
                }
            }
        });
    let on_surface = surface.covered();
    let seen: Vec<bool> = weight.iter().map(|&w| w > 0.0).collect();
    fill_holes(&mut albedo, &seen, &on_surface, size);
    dilate(&mut albedo, &on_surface, size, settings.gutter_texels);
    Ok(BakedTexture {
        size: settings.size,
        albedo,
        weight,
        position: surface
            .points
            .iter()
            .map(|p| p.map_or([0.0; 3], |(p, _)| [p.x, p.y, p.z]))
            .collect(),
        on_surface,
    })
}

fn check_inputs(
    positions: &[Point3<f32>],
    triangles: &[[u32; 3]],
    uvs: &[[f32; 2]],
    views: &[View],
    settings: &TextureSettings,
) -> Result<(), TextureError> {
    if uvs.len() != positions.len() {
        return Err(TextureError::Mesh(format!(
            "{} UVs for {} vertices",
            uvs.len(),
            positions.len()
        )));
    }
    if let Some(t) = triangles
        .iter()
        .flatten()
        .find(|&&v| v as usize >= positions.len())
    {
        return Err(TextureError::Mesh(format!(
            "triangle index {t} beyond {} vertices",
            positions.len()
        )));
    }
    if positions
        .iter()
        .any(|p| !p.coords.iter().all(|c| c.is_finite()))
    {
        return Err(TextureError::Mesh("a vertex position is not finite".into()));
    }
    if !(16..=8192).contains(&settings.size) {
        return Err(TextureError::Settings(format!(
            "size {} outside 16…8192 texels",
            settings.size
        )));
    }
    for view in views {
        let r = view.camera.resolution;
        if view.image.dimensions() != (r.width, r.height) {
            return Err(TextureError::ImageSize {
                camera: view.camera.name.clone(),
                got: view.image.dimensions(),
                expected: (r.width, r.height),
            });
        }
    }
    Ok(())
}

/// The weight and linear colour one view gives a surface point, if it sees it.
fn observe(
    view: &View,
    buffer: &DepthBuffer,
    point: &Point3<f32>,
    normal: &Vector3<f32>,
    settings: &TextureSettings,
) -> Option<(f32, [f32; 3])> {
    let camera = view.camera;
    let p = point.cast::<f64>();
    let depth = (camera.camera_from_world * p).z as f32;
    let towards_camera = (camera.centre_in_world() - p).cast::<f32>().normalize();
    let cosine = normal.dot(&towards_camera);
    if cosine < settings.min_cosine {
        return None;
    }
    let pixel = camera.project(&p)?;
    let (x, y) = (pixel.x as f32, pixel.y as f32);
    let (px, py) = (x.round(), y.round());
    if px < 0.0 || py < 0.0 || px >= buffer.width as f32 || py >= buffer.height as f32 {
        return None;
    }
    let at = py as usize * buffer.width + px as usize;
    if depth > buffer.depth[at] + settings.depth_tolerance_m {
        return None;
    }
    let edge = (buffer.edge_distance[at] / settings.edge_falloff_px).min(1.0);
    let weight = cosine.powf(settings.angle_exponent) * edge;
    (weight > 0.0).then(|| (weight, bilinear_linear(view.image, x, y)))
}

/// Bilinear read of an sRGB image in linear light (edge pixels clamped).
fn bilinear_linear(image: &RgbImage, x: f32, y: f32) -> [f32; 3] {
    let (w, h) = (image.width() as f32, image.height() as f32);
    let x = x.clamp(0.0, w - 1.0);
    let y = y.clamp(0.0, h - 1.0);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (x0, y0) = (x0 as u32, y0 as u32);
    let (x1, y1) = ((x0 + 1).min(w as u32 - 1), (y0 + 1).min(h as u32 - 1));
    let texel = |x: u32, y: u32| image.get_pixel(x, y).0.map(linear_from_srgb);
    let (a, b, c, d) = (texel(x0, y0), texel(x1, y0), texel(x0, y1), texel(x1, y1));
    std::array::from_fn(|i| {
        (a[i] * (1.0 - fx) + b[i] * fx) * (1.0 - fy) + (c[i] * (1.0 - fx) + d[i] * fx) * fy
    })
}

/// Point and normal of the mesh per texel.
struct SurfaceMap {
    points: Vec<Option<(Point3<f32>, Vector3<f32>)>>,
}

impl SurfaceMap {
    fn rasterize(
        positions: &[Point3<f32>],
        normals: &[Vector3<f32>],
        triangles: &[[u32; 3]],
        uvs: &[[f32; 2]],
        size: u32,
    ) -> SurfaceMap {
        let n = size as f32;
        let mut points = vec![None; (size * size) as usize];
        for triangle in triangles {
            let corners = triangle.map(|v| {
                let [u, v] = uvs[v as usize];
                ScreenVertex {
                    x: u * n - 0.5,
                    y: (1.0 - v) * n - 0.5,
                    depth: 1.0,
                }
            });
            let p = triangle.map(|v| positions[v as usize].coords);
            let q = triangle.map(|v| normals[v as usize]);
            rasterize(corners, size, size, |f| {
                let w = f.weights;
                let point = Point3::from(p[0] * w[0] + p[1] * w[1] + p[2] * w[2]);
                let normal = (q[0] * w[0] + q[1] * w[1] + q[2] * w[2])
                    .try_normalize(1e-12)
                    .unwrap_or_else(Vector3::zeros);
                points[(f.y * size + f.x) as usize] = Some((point, normal));
            });
        }
        SurfaceMap { points }
    }

    fn at(&self, texel: usize) -> Option<(Point3<f32>, Vector3<f32>)> {
        self.points[texel]
    }

    fn covered(&self) -> Vec<bool> {
        self.points.iter().map(Option::is_some).collect()
    }
}

/// A view's z-buffer of the mesh and each pixel's distance to the nearest
/// silhouette or depth edge.
struct DepthBuffer {
    width: usize,
    height: usize,
    /// Camera depth per pixel, metres (∞ where the mesh is absent).
    depth: Vec<f32>,
    /// Pixels to the nearest edge (0 outside the mesh).
    edge_distance: Vec<f32>,
}

impl DepthBuffer {
    fn render(
        camera: &Camera,
        positions: &[Point3<f32>],
        triangles: &[[u32; 3]],
        settings: &TextureSettings,
    ) -> DepthBuffer {
        let (width, height) = (camera.resolution.width, camera.resolution.height);
        let screen: Vec<ScreenVertex> = positions
            .iter()
            .map(|v| {
                let p = v.cast::<f64>();
                let depth = (camera.camera_from_world * p).z as f32;
                match camera.project(&p) {
                    Some(pixel) => ScreenVertex {
                        x: pixel.x as f32,
                        y: pixel.y as f32,
                        depth,
                    },
                    None => ScreenVertex {
                        x: 0.0,
                        y: 0.0,
                        depth: -1.0,
                    },
                }
            })
            .collect();
        let mut depth = vec![f32::INFINITY; (width * height) as usize];
        for triangle in triangles {
            rasterize(triangle.map(|v| screen[v as usize]), width, height, |f| {
                let d = &mut depth[(f.y * width + f.x) as usize];
                *d = d.min(f.depth);
            });
        }
        let (width, height) = (width as usize, height as usize);
        let edge_distance = edge_distance(&depth, width, height, settings.depth_edge_m);
        DepthBuffer {
            width,
            height,
            depth,
            edge_distance,
        }
    }
}

/// Chamfer distance (3-4 metric, in pixels) from every pixel to the nearest
/// edge pixel: off the mesh, or next to a depth step larger than `step_m`.
fn edge_distance(depth: &[f32], width: usize, height: usize, step_m: f32) -> Vec<f32> {
    let is_edge = |x: usize, y: usize| {
        let d = depth[y * width + x];
        if !d.is_finite() {
            return true;
        }
        let neighbours = [
            (x.wrapping_sub(1), y),
            (x + 1, y),
            (x, y.wrapping_sub(1)),
            (x, y + 1),
        ];
        neighbours.iter().any(|&(nx, ny)| {
            nx >= width || ny >= height || (depth[ny * width + nx] - d).abs() > step_m
        })
    };
    let far = (width + height) as f32 * 3.0;
    let mut distance: Vec<f32> = (0..width * height)
        .map(|i| {
            if is_edge(i % width, i / width) {
                0.0
            } else {
                far
            }
        })
        .collect();
    let relax = |distance: &mut Vec<f32>, x: usize, y: usize, dx: isize, dy: isize, cost: f32| {
        let (nx, ny) = (x as isize + dx, y as isize + dy);
        if nx >= 0 && ny >= 0 && (nx as usize) < width && (ny as usize) < height {
            let candidate = distance[ny as usize * width + nx as usize] + cost;
            let here = &mut distance[y * width + x];
            *here = here.min(candidate);
        }
    };
    for y in 0..height {
        for x in 0..width {
            for (dx, dy, cost) in [(-1, 0, 3.0), (0, -1, 3.0), (-1, -1, 4.0), (1, -1, 4.0)] {
                relax(&mut distance, x, y, dx, dy, cost);
            }
        }
    }
    for y in (0..height).rev() {
        for x in (0..width).rev() {
            for (dx, dy, cost) in [(1, 0, 3.0), (0, 1, 3.0), (1, 1, 4.0), (-1, 1, 4.0)] {
                relax(&mut distance, x, y, dx, dy, cost);
            }
        }
    }
    distance.into_iter().map(|d| d / 3.0).collect()
}

/// Fills on-surface texels no view saw from the seen ones (push-pull: a
/// pyramid of averages of known texels, read back down where unknown).
fn fill_holes(albedo: &mut [[f32; 3]], seen: &[bool], on_surface: &[bool], size: usize) {
    if !on_surface.iter().zip(seen).any(|(&s, &k)| s && !k) || !seen.iter().any(|&k| k) {
        return;
    }
    let level0: Vec<Option<[f32; 3]>> = albedo
        .iter()
        .zip(seen)
        .map(|(&c, &k)| k.then_some(c))
        .collect();
    let mut pyramid = vec![(level0, size)];
    while pyramid.last().is_some_and(|(_, n)| *n > 1) {
        let (fine, n) = pyramid.last().expect("non-empty pyramid");
        let half = n.div_ceil(2);
        let coarse: Vec<Option<[f32; 3]>> = (0..half * half)
            .map(|i| {
                let (x, y) = (i % half, i / half);
                let mut sum = [0.0; 3];
                let mut count = 0.0;
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let (fx, fy) = (2 * x + dx, 2 * y + dy);
                    if fx < *n
                        && fy < *n
                        && let Some(c) = fine[fy * n + fx]
                    {
                        (0..3).for_each(|k| sum[k] += c[k]);
                        count += 1.0;
                    }
                }
                (count > 0.0).then(|| sum.map(|s| s / count))
            })
            .collect();
        pyramid.push((coarse, half));
    }
    // Pull: every unknown texel takes its parent's value, coarse to fine.
    for level in (0..pyramid.len() - 1).rev() {
        let (upper, _) = pyramid[level + 1].clone();
        let (texels, n) = &mut pyramid[level];
        let half = n.div_ceil(2);
        for (i, texel) in texels.iter_mut().enumerate() {
            if texel.is_none() {
                *texel = upper[(i / *n / 2) * half + (i % *n) / 2];
            }
        }
    }
    for (i, colour) in albedo.iter_mut().enumerate() {
        if on_surface[i] && !seen[i] {
            *colour = pyramid[0].0[i].unwrap_or(*colour);
        }
    }
}

/// Grows every UV island by `passes` texels: an off-surface texel next to
/// filled ones takes their mean.
fn dilate(albedo: &mut [[f32; 3]], on_surface: &[bool], size: usize, passes: u32) {
    let mut filled = on_surface.to_vec();
    for _ in 0..passes {
        let before = filled.clone();
        for y in 0..size {
            for x in 0..size {
                let i = y * size + x;
                if before[i] {
                    continue;
                }
                let mut sum = [0.0; 3];
                let mut count = 0.0;
                for (dx, dy) in [(-1isize, 0isize), (1, 0), (0, -1), (0, 1)] {
                    let (nx, ny) = (x as isize + dx, y as isize + dy);
                    if nx >= 0 && ny >= 0 && (nx as usize) < size && (ny as usize) < size {
                        let j = ny as usize * size + nx as usize;
                        if before[j] {
                            (0..3).for_each(|k| sum[k] += albedo[j][k]);
                            count += 1.0;
                        }
                    }
                }
                if count > 0.0 {
                    albedo[i] = sum.map(|s| s / count);
                    filled[i] = true;
                }
            }
        }
    }
}

/// Image-quality scores of a baked texture against a reference texture (both
/// linear RGB, same size) over the texels of `mask`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TextureScore {
    /// Peak signal-to-noise ratio of the 8-bit sRGB values, dB.
    pub psnr_db: f64,
    /// Mean structural similarity (SSIM, 8-bit sRGB luma, 7×7 windows
    /// centred on masked texels).
    pub ssim: f64,
    /// Texels compared.
    pub texels: usize,
}

/// PSNR and SSIM of `baked` against `reference` over `mask`.
pub fn score(
    baked: &[[f32; 3]],
    reference: &[[f32; 3]],
    mask: &[bool],
    size: usize,
) -> TextureScore {
    let srgb = |c: &[f32; 3]| c.map(|v| srgb_u8(v) as f64);
    let mut squared = 0.0;
    let mut count = 0usize;
    for i in (0..size * size).filter(|&i| mask[i]) {
        let (a, b) = (srgb(&baked[i]), srgb(&reference[i]));
        squared += (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>();
        count += 3;
    }
    let mse = squared / count.max(1) as f64;
    let psnr_db = 10.0 * (255.0f64.powi(2) / mse.max(1e-12)).log10();
    let luma = |c: &[f32; 3]| {
        let s = srgb(c);
        0.299 * s[0] + 0.587 * s[1] + 0.114 * s[2]
    };
    let a: Vec<f64> = baked.iter().map(luma).collect();
    let b: Vec<f64> = reference.iter().map(luma).collect();
    let ssim = mean_ssim(&a, &b, mask, size);
    TextureScore {
        psnr_db,
        ssim,
        texels: count / 3,
    }
}

/// Mean SSIM over windows (7×7, uniform) centred on masked texels, using
/// only masked texels inside each window.
fn mean_ssim(a: &[f64], b: &[f64], mask: &[bool], size: usize) -> f64 {
    const RADIUS: isize = 3;
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let centres: Vec<usize> = (0..size * size).filter(|&i| mask[i]).collect();
    let total: f64 = centres
        .par_iter()
        .map(|&i| {
            let (x, y) = ((i % size) as isize, (i / size) as isize);
            let (mut n, mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
            for dy in -RADIUS..=RADIUS {
                for dx in -RADIUS..=RADIUS {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= size as isize || ny >= size as isize {
                        continue;
                    }
                    let j = ny as usize * size + nx as usize;
                    if !mask[j] {
                        continue;
                    }
                    n += 1.0;
                    sa += a[j];
                    sb += b[j];
                    saa += a[j] * a[j];
                    sbb += b[j] * b[j];
                    sab += a[j] * b[j];
                }
            }
            let (ma, mb) = (sa / n, sb / n);
            let (va, vb, cov) = (saa / n - ma * ma, sbb / n - mb * mb, sab / n - ma * mb);
            ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2))
        })
        .sum();
    total / centres.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_pull_fills_holes_from_seen_texels_only() {
        let size = 8;
        let mut albedo = vec![[0.0f32; 3]; size * size];
        let mut seen = vec![false; size * size];
        let on_surface = vec![true; size * size];
        for i in 0..size * size / 2 {
            albedo[i] = [0.5, 0.25, 1.0];
            seen[i] = true;
        }
        fill_holes(&mut albedo, &seen, &on_surface, size);
        assert!(albedo.iter().all(|c| *c == [0.5, 0.25, 1.0]));
    }

    #[test]
    fn gutter_grows_islands_by_the_pass_count() {
        let size = 9;
        let mut albedo = vec![[0.0f32; 3]; size * size];
        let mut on_surface = vec![false; size * size];
        albedo[4 * size + 4] = [1.0; 3];
        on_surface[4 * size + 4] = true;
        dilate(&mut albedo, &on_surface, size, 2);
        let grown = albedo.iter().filter(|c| c[0] > 0.0).count();
        // A diamond of radius 2: 1 + 4 + 8.
        assert_eq!(grown, 13);
    }

    #[test]
    fn identical_textures_score_perfectly() {
        let size = 16;
        let texture: Vec<[f32; 3]> = (0..size * size)
            .map(|i| [(i % 7) as f32 / 7.0, (i % 5) as f32 / 5.0, 0.5])
            .collect();
        let mask = vec![true; size * size];
        let s = score(&texture, &texture, &mask, size);
        assert!(s.psnr_db > 100.0);
        assert!((s.ssim - 1.0).abs() < 1e-9);
        let mut noisy = texture.clone();
        noisy[17] = [1.0, 0.0, 0.0];
        let s = score(&noisy, &texture, &mask, size);
        assert!(s.psnr_db < 60.0 && s.ssim < 1.0);
    }

    #[test]
    fn edges_are_zero_and_distance_grows_inward() {
        let (w, h) = (9, 9);
        let depth: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if (1..8).contains(&x) && (1..8).contains(&y) {
                    1.0
                } else {
                    f32::INFINITY
                }
            })
            .collect();
        let d = edge_distance(&depth, w, h, 0.01);
        assert_eq!(d[0], 0.0);
        assert_eq!(d[w + 1], 0.0); // next to the background
        assert_eq!(d[4 * w + 4], 3.0); // centre: 3 pixels from the border ring
    }
}
