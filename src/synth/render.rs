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

/// Soft studio lighting: an ambient term plus a few broad directional lights.
#[derive(Debug, Clone, PartialEq)]
pub struct Lighting {
    /// Ambient (sky) intensity.
    pub ambient: f32,
    /// Direction towards each light (world) and its intensity.
    pub lights: Vec<(Vector3<f32>, f32)>,
}

impl Lighting {
    /// Diffuse irradiance of a surface with unit `normal` (Lambert, no shadows).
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
}

impl Default for Exposure {
    fn default() -> Self {
        Exposure {
            gain: 1.0,
            noise_sigma: 1.5,
            noise_seed: 0,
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
    cameras
        .par_iter()
        .zip(exposures)
        .map(|(camera, exposure)| render_view(scene, &normals, &cornea, camera, lighting, exposure))
        .collect()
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
    lighting: &Lighting,
    exposure: &Exposure,
) -> RenderedView {
    let (width, height) = (camera.resolution.width, camera.resolution.height);
    let screen: Vec<ScreenVertex> = scene
        .vertices
        .iter()
        .map(|v| screen_vertex(camera, v))
        .collect();
    let mut frame: Vec<Pixel> = (0..width * height)
        .map(|_| Pixel {
            depth: f32::INFINITY,
            colour: BACKGROUND,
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
            let irradiance = lighting.irradiance(&normal);
            *pixel = Pixel {
                depth: f.depth,
                colour: albedo.map(|a| a * irradiance),
            };
        });
    }
    finish(frame, width, height, exposure)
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

fn finish(frame: Vec<Pixel>, width: u32, height: u32, exposure: &Exposure) -> RenderedView {
    let mut rng = ChaCha8Rng::seed_from_u64(exposure.noise_seed);
    let noise = Normal::new(0.0f32, exposure.noise_sigma.max(0.0))
        .expect("sigma is finite and non-negative");
    let mut image = image::RgbImage::new(width, height);
    for (pixel, out) in frame.iter().zip(image.pixels_mut()) {
        for c in 0..3 {
            let value = srgb_u8(pixel.colour[c] * exposure.gain) as f32 + noise.sample(&mut rng);
            out.0[c] = value.round().clamp(0.0, 255.0) as u8;
        }
    }
    RenderedView {
        image,
        depth_m: frame.iter().map(|p| p.depth).collect(),
    }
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
