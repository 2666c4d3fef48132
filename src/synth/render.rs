//! CPU renderer of the synthetic rig: rasterises the whole head (skin, eyes,
//! teeth, mouth socket, lashes, so occlusions are real) into each calibrated
//! camera with a z-buffer, perspective-correct attributes and soft, mostly
//! diffuse lighting. Views render in parallel.

use std::ops::Range;

use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use super::appearance::{Appearance, Rgb, SKIN_MATERIALS, is_hidden_material, material_colour};
use super::face_model::{EYES, FaceModel};
use crate::colour::srgb_u8;
use crate::mesh::raster::{ScreenVertex, rasterize};
use crate::mesh::vertex_normals;
use crate::rig::Camera;

/// The mouth socket (inside of the lips and cheeks): dark, unlit by the room.
const MOUTH_SOCKET: Range<usize> = 11248..13294;
const MOUTH_SOCKET_COLOUR: Rgb = [0.10, 0.025, 0.025];
const BACKGROUND: Rgb = [0.05, 0.05, 0.055];

/// The room: an ambient term plus a few broad directional lights, each
/// optionally casting shadows, a specular sheen on the skin and the
/// backdrop behind the head.
#[derive(Debug, Clone, PartialEq)]
pub struct Lighting {
    /// Ambient (sky) intensity.
    pub ambient: f32,
    /// Colour of the ambient light (multiplies its intensity per channel).
    pub ambient_colour: Rgb,
    /// Direction towards each light (world) and its intensity.
    pub lights: Vec<(Vector3<f32>, f32)>,
    /// Colour of each light, as `ambient_colour`.
    pub light_colours: Vec<Rgb>,
    /// Whether the lights cast (slightly soft) shadows.
    pub shadows: bool,
    /// Strength of a Blinn–Phong sheen on the skin (0 = matte).
    pub specular: f32,
    /// Backdrop radiance at the top and the bottom of every image (linear).
    pub backdrop: [Rgb; 2],
}

impl Lighting {
    /// Diffuse irradiance of a surface with unit `normal` (Lambert, no
    /// shadows, white lights).
    pub fn irradiance(&self, normal: &Vector3<f32>) -> f32 {
        self.ambient
            + self
                .lights
                .iter()
                .map(|(direction, intensity)| intensity * normal.dot(direction).max(0.0))
                .sum::<f32>()
    }
}

impl Default for Lighting {
    /// A key light above-left in front, a fill to the right, a weak top light.
    fn default() -> Self {
        Lighting {
            ambient: 0.35,
            lights: vec![
                (Vector3::new(-0.5, 0.6, 1.0).normalize(), 0.55),
                (Vector3::new(0.8, 0.1, 0.7).normalize(), 0.3),
                (Vector3::new(0.0, 1.0, 0.0), 0.15),
            ],
            light_colours: vec![[1.0; 3]; 3],
            ambient_colour: [1.0; 3],
            shadows: false,
            specular: 0.0,
            backdrop: [BACKGROUND; 2],
        }
    }
}

/// Per-camera image formation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    /// Multiplies the linear radiance (1 = nominal).
    pub gain: f32,
    /// Standard deviation of additive Gaussian noise, 8-bit units.
    pub noise_sigma: f32,
    /// Seed of the noise.
    pub noise_seed: u64,
    /// Per-channel gain of the camera's white balance.
    pub white_balance: Rgb,
    /// Exponent applied to the encoded 0…1 value (1 = plain sRGB response).
    pub response_gamma: f32,
    /// Defocus: σ of a Gaussian blur of the radiance, pixels (0 = sharp).
    pub blur_px: f32,
    /// Light lost at the image corners, 0…1 (falls off with radius²).
    pub vignetting: f32,
    /// JPEG round trip at this quality, if any.
    pub jpeg_quality: Option<u8>,
}

impl Default for Exposure {
    fn default() -> Self {
        Exposure {
            gain: 1.0,
            noise_sigma: 1.5,
            noise_seed: 0,
            white_balance: [1.0; 3],
            response_gamma: 1.0,
            blur_px: 0.0,
            vignetting: 0.0,
            jpeg_quality: None,
        }
    }
}

impl Exposure {
    /// Nominal gain and noise, the noise seeded per (seed, frame, camera) so
    /// that every image of a sequence has its own.
    pub fn for_frame(seed: u64, frame: u64, camera: u64) -> Exposure {
        Exposure {
            noise_seed: seed ^ (frame << 16) ^ camera,
            ..Exposure::default()
        }
    }
}

/// Evaluates the face model for `params` and renders it from every camera:
/// the world vertices (metres) and the views.
pub fn render_frame(
    model: &FaceModel,
    appearance: &Appearance,
    params: &super::FaceParams,
    cameras: &[Camera],
    lighting: &Lighting,
    exposures: &[Exposure],
) -> (Vec<Point3<f32>>, Vec<RenderedView>) {
    let vertices = model.evaluate(params);
    let scene = Scene {
        model,
        vertices: &vertices,
        appearance,
    };
    let views = render_views(&scene, cameras, lighting, exposures);
    (vertices, views)
}

/// A posed head to render: world vertices of the whole head and its subject.
pub struct Scene<'a> {
    /// The model (topology, materials).
    pub model: &'a FaceModel,
    /// All head vertices in the world, metres.
    pub vertices: &'a [Point3<f32>],
    /// The subject's appearance.
    pub appearance: &'a Appearance,
}

/// One rendered camera image with its depth buffer.
#[derive(Debug, Clone)]
pub struct RenderedView {
    /// 8-bit sRGB image of the camera's resolution.
    pub image: image::RgbImage,
    /// Camera-frame depth per pixel, metres (infinite where nothing was drawn).
    pub depth_m: Vec<f32>,
}

impl RenderedView {
    /// Depth at a pixel, metres.
    pub fn depth_at(&self, x: u32, y: u32) -> f32 {
        self.depth_m[(y * self.image.width() + x) as usize]
    }
}

/// Renders every camera in parallel; `exposures[i]` belongs to `cameras[i]`.
pub fn render_views(
    scene: &Scene,
    cameras: &[Camera],
    lighting: &Lighting,
    exposures: &[Exposure],
) -> Vec<RenderedView> {
    let normals = vertex_normals(scene.vertices, &scene.model.topology.triangles);
    let cornea = cornea_triangles(scene.model);
    let shadows: Vec<ShadowMap> = if lighting.shadows {
        lighting
            .lights
            .par_iter()
            .map(|(direction, _)| ShadowMap::new(scene, &cornea, direction))
            .collect()
    } else {
        Vec::new()
    };
    let room = Room {
        lighting,
        shadows: &shadows,
    };
    cameras
        .par_iter()
        .zip(exposures)
        .map(|(camera, exposure)| render_view(scene, &normals, &cornea, camera, &room, exposure))
        .collect()
}

/// The lighting of a frame with its shadow maps (one per light, when it
/// casts shadows).
struct Room<'a> {
    lighting: &'a Lighting,
    shadows: &'a [ShadowMap],
}

impl Room<'_> {
    /// Reflected radiance of a surface point: `albedo` under the ambient and
    /// every light that reaches `point` (facing `normal`), plus the sheen
    /// towards `to_eye` (unit) on skin.
    fn shade(
        &self,
        albedo: Rgb,
        point: &Point3<f32>,
        normal: &Vector3<f32>,
        to_eye: &Vector3<f32>,
        skin: bool,
    ) -> Rgb {
        let l = self.lighting;
        // Lights summed before the ambient is added: the studio's images
        // stay bit for bit what they were before lights had colours.
        let mut diffuse = [0.0f32; 3];
        let mut sheen = [0.0f32; 3];
        for (i, ((direction, intensity), colour)) in
            l.lights.iter().zip(&l.light_colours).enumerate()
        {
            let facing = normal.dot(direction);
            if facing <= 0.0 {
                continue;
            }
            let lit = self
                .shadows
                .get(i)
                .map_or(1.0, |map| map.light_reaching(point));
            let half = (direction + to_eye).try_normalize(1e-9).unwrap_or(*normal);
            let highlight = if skin && l.specular > 0.0 {
                l.specular * normal.dot(&half).max(0.0).powi(24)
            } else {
                0.0
            };
            for c in 0..3 {
                diffuse[c] += intensity * colour[c] * facing * lit;
                sheen[c] += intensity * colour[c] * highlight * lit;
            }
        }
        [0, 1, 2].map(|c| albedo[c] * (l.ambient * l.ambient_colour[c] + diffuse[c]) + sheen[c])
    }
}

/// Depth of the head along one light's direction on an orthographic grid:
/// how far towards the light the nearest surface is at each cell.
struct ShadowMap {
    /// Unit direction towards the light and two axes across it.
    towards: Vector3<f32>,
    across: [Vector3<f32>; 2],
    /// Grid origin across the light (metres) and cell size.
    origin: [f32; 2],
    cell_m: f32,
    side: u32,
    /// Per cell, the largest distance towards the light of any surface.
    nearest: Vec<f32>,
}

impl ShadowMap {
    const SIDE: u32 = 256;
    /// Depth tolerance, metres: a surface this close below the nearest one
    /// is lit (it is the nearest one, sampled on a coarser grid).
    const BIAS_M: f32 = 0.004;

    fn new(scene: &Scene, cornea: &[bool], towards: &Vector3<f32>) -> ShadowMap {
        let towards = towards.normalize();
        let helper = if towards.y.abs() < 0.9 {
            Vector3::y()
        } else {
            Vector3::x()
        };
        let a = towards.cross(&helper).normalize();
        let across = [a, towards.cross(&a)];
        let planar: Vec<[f32; 3]> = scene
            .vertices
            .iter()
            .map(|p| {
                [
                    p.coords.dot(&across[0]),
                    p.coords.dot(&across[1]),
                    p.coords.dot(&towards),
                ]
            })
            .collect();
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for p in &planar {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let side = Self::SIDE;
        let cell_m = ((hi[0] - lo[0]).max(hi[1] - lo[1]) / (side - 1) as f32).max(1e-6);
        let mut nearest = vec![f32::NEG_INFINITY; (side * side) as usize];
        let topology = &scene.model.topology;
        for (t, triangle) in topology.triangles.iter().enumerate() {
            let material = &topology.materials[topology.triangle_materials[t] as usize];
            if is_hidden_material(material) || cornea[t] {
                continue;
            }
            let corners = triangle.map(|v| {
                let p = planar[v as usize];
                ScreenVertex {
                    x: (p[0] - lo[0]) / cell_m,
                    y: (p[1] - lo[1]) / cell_m,
                    depth: 1.0,
                }
            });
            let heights = triangle.map(|v| planar[v as usize][2]);
            rasterize(corners, side, side, |f| {
                let w = f.weights;
                let height = heights[0] * w[0] + heights[1] * w[1] + heights[2] * w[2];
                let cell = &mut nearest[(f.y * side + f.x) as usize];
                *cell = cell.max(height);
            });
        }
        ShadowMap {
            towards,
            across,
            origin: lo,
            cell_m,
            side,
            nearest,
        }
    }

    /// Share of the light reaching `point`: 3×3 cells around it (percentage
    /// closer filtering, a soft edge of about two cells).
    fn light_reaching(&self, point: &Point3<f32>) -> f32 {
        let p = point.coords;
        let x = ((p.dot(&self.across[0]) - self.origin[0]) / self.cell_m).round() as i64;
        let y = ((p.dot(&self.across[1]) - self.origin[1]) / self.cell_m).round() as i64;
        let height = p.dot(&self.towards);
        let side = self.side as i64;
        let mut lit = 0;
        for dy in -1..=1 {
            for dx in -1..=1 {
                let (cx, cy) = ((x + dx).clamp(0, side - 1), (y + dy).clamp(0, side - 1));
                if height + Self::BIAS_M >= self.nearest[(cy * side + cx) as usize] {
                    lit += 1;
                }
            }
        }
        lit as f32 / 9.0
    }
}

/// The sclera triangles bulging over the iris (the cornea). The model's iris
/// sits inside the sclera sphere; its renderer draws the cornea transparent,
/// so here those triangles are not drawn. Found on the neutral head, whose
/// eyes look along +z: sclera triangles in front of the iris and within its
/// radius.
fn cornea_triangles(model: &FaceModel) -> Vec<bool> {
    let neutral = model.neutral();
    let mut cornea = vec![false; model.topology.triangles.len()];
    for (sclera, iris) in EYES {
        let iris_vertices = &neutral[iris];
        let centre = iris_vertices.iter().sum::<Vector3<f32>>() / iris_vertices.len() as f32;
        let radial =
            |v: &Vector3<f32>| ((v.x - centre.x).powi(2) + (v.y - centre.y).powi(2)).sqrt();
        let radius = iris_vertices.iter().map(radial).fold(0.0, f32::max);
        for (t, triangle) in model.topology.triangles.iter().enumerate() {
            cornea[t] |= triangle.iter().all(|&v| {
                let v = v as usize;
                sclera.contains(&v) && neutral[v].z > centre.z && radial(&neutral[v]) < radius
            });
        }
    }
    cornea
}

struct Pixel {
    depth: f32,
    colour: Rgb,
}

fn render_view(
    scene: &Scene,
    normals: &[Vector3<f32>],
    cornea: &[bool],
    camera: &Camera,
    room: &Room,
    exposure: &Exposure,
) -> RenderedView {
    let (width, height) = (camera.resolution.width, camera.resolution.height);
    let eye = camera.centre_in_world().cast::<f32>();
    let [top, bottom] = room.lighting.backdrop;
    let screen: Vec<ScreenVertex> = scene
        .vertices
        .iter()
        .map(|v| screen_vertex(camera, v))
        .collect();
    let mut frame: Vec<Pixel> = (0..width * height)
        .map(|i| {
            let along = (i / width) as f32 / height.max(2) as f32;
            Pixel {
                depth: f32::INFINITY,
                colour: [0, 1, 2].map(|c| top[c] + (bottom[c] - top[c]) * along),
            }
        })
        .collect();
    let topology = &scene.model.topology;
    let materials: Vec<MaterialShading> = topology
        .materials
        .iter()
        .map(|name| MaterialShading::of(name, scene.appearance))
        .collect();
    for (t, triangle) in topology.triangles.iter().enumerate() {
        let shading = &materials[topology.triangle_materials[t] as usize];
        if matches!(shading, MaterialShading::Hidden) || cornea[t] {
            continue;
        }
        let in_mouth = triangle
            .iter()
            .any(|&v| MOUTH_SOCKET.contains(&(v as usize)));
        let corners = triangle.map(|v| screen[v as usize]);
        let n = triangle.map(|v| normals[v as usize]);
        let p = triangle.map(|v| scene.vertices[v as usize]);
        let skin = matches!(shading, MaterialShading::Textured) && !in_mouth;
        let uv = topology.triangle_uvs[t].map(|i| topology.uvs[i as usize]);
        rasterize(corners, width, height, |f| {
            let pixel = &mut frame[(f.y * width + f.x) as usize];
            if f.depth >= pixel.depth {
                return;
            }
            let w = f.weights;
            let albedo = if in_mouth {
                MOUTH_SOCKET_COLOUR
            } else {
                match shading {
                    MaterialShading::Textured => scene.appearance.sample([
                        uv[0][0] * w[0] + uv[1][0] * w[1] + uv[2][0] * w[2],
                        uv[0][1] * w[0] + uv[1][1] * w[1] + uv[2][1] * w[2],
                    ]),
                    MaterialShading::Constant(c) => *c,
                    MaterialShading::Hidden => unreachable!("hidden materials are skipped"),
                }
            };
            let normal = (n[0] * w[0] + n[1] * w[1] + n[2] * w[2])
                .try_normalize(1e-12)
                .unwrap_or_else(Vector3::z);
            let point = Point3::from(p[0].coords * w[0] + p[1].coords * w[1] + p[2].coords * w[2]);
            let to_eye = (eye - point).try_normalize(1e-9).unwrap_or_else(Vector3::z);
            *pixel = Pixel {
                depth: f.depth,
                colour: room.shade(albedo, &point, &normal, &to_eye, skin),
            };
        });
    }
    finish(frame, camera, exposure)
}

enum MaterialShading {
    Textured,
    Constant(Rgb),
    Hidden,
}

impl MaterialShading {
    fn of(name: &str, appearance: &Appearance) -> MaterialShading {
        if is_hidden_material(name) {
            MaterialShading::Hidden
        } else if SKIN_MATERIALS.contains(&name) {
            MaterialShading::Textured
        } else {
            // Unknown materials render as neutral grey rather than vanish.
            MaterialShading::Constant(material_colour(name, appearance).unwrap_or([0.5; 3]))
        }
    }
}

fn screen_vertex(camera: &Camera, vertex: &Point3<f32>) -> ScreenVertex {
    let point = vertex.cast::<f64>();
    let depth = (camera.camera_from_world * point).z;
    match camera.project(&point) {
        Some(pixel) => ScreenVertex {
            x: pixel.x as f32,
            y: pixel.y as f32,
            depth: depth as f32,
        },
        // Behind the camera: the rasteriser skips triangles touching it.
        None => ScreenVertex {
            x: 0.0,
            y: 0.0,
            depth: -1.0,
        },
    }
}

fn finish(frame: Vec<Pixel>, camera: &Camera, exposure: &Exposure) -> RenderedView {
    let (width, height) = (camera.resolution.width, camera.resolution.height);
    let mut radiance: Vec<Rgb> = frame.iter().map(|p| p.colour).collect();
    if exposure.blur_px > 0.0 {
        gaussian_blur(
            &mut radiance,
            width as usize,
            height as usize,
            exposure.blur_px,
        );
    }
    let k = &camera.intrinsics;
    let corner =
        (k.cx.max(width as f64 - k.cx).powi(2) + k.cy.max(height as f64 - k.cy).powi(2)) as f32;
    let mut rng = ChaCha8Rng::seed_from_u64(exposure.noise_seed);
    let noise = Normal::new(0.0f32, exposure.noise_sigma.max(0.0))
        .expect("sigma is finite and non-negative");
    let mut image = image::RgbImage::new(width, height);
    for (i, (colour, out)) in radiance.iter().zip(image.pixels_mut()).enumerate() {
        let (x, y) = ((i as u32 % width) as f64, (i as u32 / width) as f64);
        let r2 = ((x - k.cx).powi(2) + (y - k.cy).powi(2)) as f32 / corner;
        let falloff = exposure.gain * (1.0 - exposure.vignetting * r2);
        for c in 0..3 {
            let encoded = srgb_u8(colour[c] * falloff * exposure.white_balance[c]) as f32;
            let responded = if exposure.response_gamma == 1.0 {
                encoded
            } else {
                255.0 * (encoded / 255.0).powf(exposure.response_gamma)
            };
            let value = responded + noise.sample(&mut rng);
            out.0[c] = value.round().clamp(0.0, 255.0) as u8;
        }
    }
    if let Some(quality) = exposure.jpeg_quality {
        image = jpeg_round_trip(image, quality);
    }
    RenderedView {
        image,
        depth_m: frame.iter().map(|p| p.depth).collect(),
    }
}

/// Separable Gaussian blur of σ `sigma_px`, edges clamped.
fn gaussian_blur(pixels: &mut [Rgb], width: usize, height: usize, sigma_px: f32) {
    let radius = (3.0 * sigma_px).ceil() as isize;
    let weights: Vec<f32> = (-radius..=radius)
        .map(|d| (-(d * d) as f32 / (2.0 * sigma_px * sigma_px)).exp())
        .collect();
    let total: f32 = weights.iter().sum();
    let pass = |pixels: &mut [Rgb], step: usize, along: usize, lines: usize, stride: usize| {
        let mut line = vec![[0.0f32; 3]; along];
        for l in 0..lines {
            let at = |i: usize| l * stride + i * step;
            for (i, out) in line.iter_mut().enumerate() {
                let mut sum = [0.0f32; 3];
                for (w, d) in weights.iter().zip(-radius..=radius) {
                    let j = (i as isize + d).clamp(0, along as isize - 1) as usize;
                    let p = pixels[at(j)];
                    for c in 0..3 {
                        sum[c] += w * p[c];
                    }
                }
                *out = sum.map(|s| s / total);
            }
            for (i, value) in line.iter().enumerate() {
                pixels[at(i)] = *value;
            }
        }
    };
    pass(pixels, 1, width, height, width);
    pass(pixels, width, height, width, 1);
}

/// `image` encoded as a JPEG of `quality` and decoded again.
fn jpeg_round_trip(image: image::RgbImage, quality: u8) -> image::RgbImage {
    let mut bytes = Vec::new();
    let encoded = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality)
        .encode_image(&image)
        .is_ok();
    let decoded = encoded
        .then(|| image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg).ok())
        .flatten();
    decoded.map_or(image, |d| d.to_rgb8())
}

/// Which of `vertices[range]` each camera sees: in front, inside the image and
/// not hidden behind other surfaces (depth within `tolerance_m` of the
/// z-buffer at its pixel).
pub fn vertex_visibility(
    view: &RenderedView,
    camera: &Camera,
    vertices: &[Point3<f32>],
    range: Range<usize>,
    tolerance_m: f32,
) -> Vec<bool> {
    vertices[range]
        .iter()
        .map(|vertex| {
            let s = screen_vertex(camera, vertex);
            let (x, y) = (s.x.round(), s.y.round());
            s.depth > 0.0
                && x >= 0.0
                && y >= 0.0
                && x < camera.resolution.width as f32
                && y < camera.resolution.height as f32
                && s.depth <= view.depth_at(x as u32, y as u32) + tolerance_m
        })
        .collect()
}
