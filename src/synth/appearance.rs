//! Procedural appearance of a synthetic subject: an albedo texture in the face
//! model's UV layout (the ground-truth albedo), plus constant colours for eyes,
//! teeth, mouth and lashes.
//!
//! The skin is generated on the 3D surface (noise of the texel's position on
//! the neutral-expression head) and baked into UV space, so it is seamless
//! across UV islands and gives multi-view matching real texture: pores and
//! freckles (1–2 mm), mottling (1 cm), tone variation (4 cm), eyebrows and lips
//! placed from the 68 landmarks.

use nalgebra::{Point2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::face_model::FaceModel;
use crate::colour::srgb_u8;
use crate::mesh::raster::{ScreenVertex, rasterize};

/// Linear RGB in [0, 1].
pub type Rgb = [f32; 3];

/// Skin materials of the face model, textured by the albedo map. The model's
/// UVs are UDIM tiles: the face in u ∈ [0, 1], the back of the head in [1, 2].
pub const SKIN_MATERIALS: [&str; 2] = ["M_Face", "M_BackHead"];
/// UDIM tiles the albedo map spans along u.
pub const ALBEDO_TILES: u32 = 2;

/// The appearance of one subject.
#[derive(Debug, Clone)]
pub struct Appearance {
    /// Albedo tile side, texels; the map is `ALBEDO_TILES · size` wide.
    pub size: u32,
    /// Row-major albedo, row 0 at v = 1 (image convention), linear RGB.
    pub albedo: Vec<Rgb>,
    /// Iris colour.
    pub iris: Rgb,
    /// Seed it was generated from.
    pub seed: u64,
}

/// Colours of the untextured materials.
pub fn material_colour(material: &str, appearance: &Appearance) -> Option<Rgb> {
    Some(match material {
        "M_ScleraLeft" | "M_ScleraRight" => [0.78, 0.74, 0.70],
        "M_IrisLeft" | "M_IrisRight" => appearance.iris,
        "M_Teeth" => [0.80, 0.76, 0.66],
        "M_GumsTongue" => [0.45, 0.12, 0.14],
        "M_EyeLashes" => [0.04, 0.03, 0.03],
        _ => return None,
    })
}

/// Materials that are transparent overlays in the original model and are not
/// drawn (they would hide the eyes).
pub fn is_hidden_material(material: &str) -> bool {
    matches!(
        material,
        "M_LacrimalFluid" | "M_EyeBlend" | "M_EyeOcclusion"
    )
}

impl Appearance {
    /// Generates a subject's appearance from a seed, on the neutral-expression
    /// head of `identity` (metres, head frame).
    pub fn generate(model: &FaceModel, head: &[Vector3<f32>], seed: u64, size: u32) -> Appearance {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let darkness: f32 = rng.random_range(0.0..1.0);
        let light = Vector3::new(0.80, 0.60, 0.50);
        let dark = Vector3::new(0.33, 0.21, 0.15);
        let skin = light.lerp(&dark, darkness);
        let iris_palette = [
            [0.25, 0.15, 0.08],
            [0.15, 0.25, 0.35],
            [0.2, 0.3, 0.15],
            [0.1, 0.07, 0.05],
        ];
        let iris = iris_palette[rng.random_range(0..iris_palette.len())];
        let features = Features::new(model, head, &mut rng, skin);
        let width = size * ALBEDO_TILES;
        let mut albedo = vec![[0.0f32; 3]; (width * size) as usize];
        let mut covered = vec![false; albedo.len()];
        let topology = &model.topology;
        let skin_ids: Vec<u16> = SKIN_MATERIALS
            .iter()
            .filter_map(|m| topology.material(m))
            .collect();
        for (t, triangle) in topology.triangles.iter().enumerate() {
            if !skin_ids.contains(&topology.triangle_materials[t]) {
                continue;
            }
            let uv = topology.triangle_uvs[t].map(|i| topology.uvs[i as usize]);
            let corners = uv.map(|[u, v]| ScreenVertex {
                x: u * size as f32 - 0.5,
                y: (1.0 - v) * size as f32 - 0.5,
                depth: 1.0,
            });
            let p = triangle.map(|v| head[v as usize]);
            rasterize(corners, width, size, |f| {
                let point = p[0] * f.weights[0] + p[1] * f.weights[1] + p[2] * f.weights[2];
                let index = (f.y * width + f.x) as usize;
                albedo[index] = features.colour(&point);
                covered[index] = true;
            });
        }
        dilate(&mut albedo, &mut covered, width, size, 4);
        Appearance {
            size,
            albedo,
            iris,
            seed,
        }
    }

    /// Width of the albedo map, texels.
    pub fn width(&self) -> u32 {
        self.size * ALBEDO_TILES
    }

    /// Bilinear albedo at a texture coordinate (u right across the UDIM
    /// tiles, v up).
    pub fn sample(&self, uv: [f32; 2]) -> Rgb {
        let (width, n) = (self.width(), self.size as f32);
        let x = (uv[0] * n - 0.5).clamp(0.0, width as f32 - 1.0);
        let y = ((1.0 - uv[1]) * n - 0.5).clamp(0.0, n - 1.0);
        let (x0, y0) = (x.floor() as u32, y.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(self.size - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let at = |x: u32, y: u32| self.albedo[(y * width + x) as usize];
        let mut out = [0.0; 3];
        for (c, value) in out.iter_mut().enumerate() {
            let top = at(x0, y0)[c] * (1.0 - fx) + at(x1, y0)[c] * fx;
            let bottom = at(x0, y1)[c] * (1.0 - fx) + at(x1, y1)[c] * fx;
            *value = top * (1.0 - fy) + bottom * fy;
        }
        out
    }

    /// The albedo (all tiles) as an 8-bit sRGB image.
    pub fn to_image(&self) -> image::RgbImage {
        let width = self.width();
        image::RgbImage::from_fn(width, self.size, |x, y| {
            image::Rgb(self.albedo[(y * width + x) as usize].map(srgb_u8))
        })
    }
}

/// Where the facial features are on this subject's head.
struct Features {
    skin: Vector3<f32>,
    lip_colour: Vector3<f32>,
    brow_colour: Vector3<f32>,
    /// Outer lip contour, x-y of the head frame (the face looks along +z).
    lips: Vec<Point2<f32>>,
    /// Eyebrow polylines, x-y.
    brows: [Vec<Point2<f32>>; 2],
    /// Points behind this depth (z, metres) are never lips or brows.
    front_z: f32,
    noise_seed: u32,
    freckle_density: f32,
}

impl Features {
    fn new(
        model: &FaceModel,
        head: &[Vector3<f32>],
        rng: &mut ChaCha8Rng,
        skin: Vector3<f32>,
    ) -> Features {
        let landmark = |i: usize| head[model.landmarks[i] as usize];
        let xy = |i: usize| Point2::new(landmark(i).x, landmark(i).y);
        let lip_tint = Vector3::new(rng.random_range(0.55..0.7), 0.28, 0.3);
        Features {
            skin,
            lip_colour: skin.component_mul(&lip_tint) * 1.1,
            brow_colour: skin * rng.random_range(0.18..0.45),
            lips: (48..=59).map(xy).collect(),
            brows: [(17..=21).map(xy).collect(), (22..=26).map(xy).collect()],
            front_z: landmark(30).z - 0.05,
            noise_seed: rng.random(),
            freckle_density: rng.random_range(0.0..0.08),
        }
    }

    fn colour(&self, p: &Vector3<f32>) -> Rgb {
        let s = self.noise_seed;
        let tone = 1.0 + 0.10 * (value_noise(&(p / 0.04), s) - 0.5);
        let mottle = 1.0 + 0.16 * (value_noise(&(p / 0.008), s ^ 0x9e37) - 0.5);
        let pores = 1.0 + 0.20 * (value_noise(&(p / 0.0015), s ^ 0x51ed) - 0.5);
        let redness = 0.06 * value_noise(&(p / 0.03), s ^ 0x2545);
        let mut colour = self.skin * (tone * mottle * pores);
        colour.x += redness * self.skin.x;
        if value_noise(&(p / 0.0025), s ^ 0x7f4a) > 1.0 - self.freckle_density {
            colour *= 0.7;
        }
        if p.z > self.front_z {
            let point = Point2::new(p.x, p.y);
            let lip = smoothstep(
                0.0015,
                -0.0015,
                signed_distance_to_polygon(&point, &self.lips),
            );
            colour = colour.lerp(&self.lip_colour, lip);
            let brow_distance = self
                .brows
                .iter()
                .map(|line| distance_to_polyline(&point, line))
                .fold(f32::INFINITY, f32::min);
            // Hair strands: streaky noise stretched along x.
            let strands = value_noise(
                &Vector3::new(p.x / 0.004, p.y / 0.0006, p.z / 0.004),
                s ^ 0x1234,
            );
            let brow = smoothstep(0.0055, 0.003, brow_distance) * (0.55 + 0.45 * strands);
            colour = colour.lerp(&self.brow_colour, brow);
        }
        [colour.x, colour.y, colour.z]
    }
}

fn smoothstep(edge0: f32, edge1: f32, x: f32) -> f32 {
    let t = ((x - edge0) / (edge1 - edge0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn distance_to_segment(p: &Point2<f32>, a: &Point2<f32>, b: &Point2<f32>) -> f32 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-12)).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

fn distance_to_polyline(p: &Point2<f32>, line: &[Point2<f32>]) -> f32 {
    line.windows(2)
        .map(|w| distance_to_segment(p, &w[0], &w[1]))
        .fold(f32::INFINITY, f32::min)
}

/// Negative inside the closed polygon.
fn signed_distance_to_polygon(p: &Point2<f32>, polygon: &[Point2<f32>]) -> f32 {
    let n = polygon.len();
    let mut inside = false;
    let mut distance = f32::INFINITY;
    for i in 0..n {
        let (a, b) = (&polygon[i], &polygon[(i + 1) % n]);
        distance = distance.min(distance_to_segment(p, a, b));
        if (a.y > p.y) != (b.y > p.y) && p.x < (b.x - a.x) * (p.y - a.y) / (b.y - a.y) + a.x {
            inside = !inside;
        }
    }
    if inside { -distance } else { distance }
}

/// Smooth lattice value noise in [0, 1], deterministic in the seed.
fn value_noise(p: &Vector3<f32>, seed: u32) -> f32 {
    let cell = p.map(f32::floor);
    let f = p - cell;
    let fade = f.map(|t| t * t * (3.0 - 2.0 * t));
    let base = cell.map(|c| c as i32);
    let corner = |dx: i32, dy: i32, dz: i32| lattice(base.x + dx, base.y + dy, base.z + dz, seed);
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let x00 = lerp(corner(0, 0, 0), corner(1, 0, 0), fade.x);
    let x10 = lerp(corner(0, 1, 0), corner(1, 1, 0), fade.x);
    let x01 = lerp(corner(0, 0, 1), corner(1, 0, 1), fade.x);
    let x11 = lerp(corner(0, 1, 1), corner(1, 1, 1), fade.x);
    lerp(lerp(x00, x10, fade.y), lerp(x01, x11, fade.y), fade.z)
}

fn lattice(x: i32, y: i32, z: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ (z as u32).wrapping_mul(0xcb1a_b31f)
        ^ seed.wrapping_mul(0x1656_67b1);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    (h >> 8) as f32 / (1u32 << 24) as f32
}

/// Grows covered texels into their uncovered neighbours, so bilinear lookups
/// at UV-island borders never read the background.
fn dilate(albedo: &mut [Rgb], covered: &mut [bool], width: u32, height: u32, passes: usize) {
    let (n, rows) = (width as i64, height as i64);
    for _ in 0..passes {
        let before = covered.to_vec();
        for y in 0..rows {
            for x in 0..n {
                let i = (y * n + x) as usize;
                if before[i] {
                    continue;
                }
                let mut sum = [0.0f32; 3];
                let mut count = 0.0;
                for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx >= 0 && ny >= 0 && nx < n && ny < rows && before[(ny * n + nx) as usize] {
                        let c = albedo[(ny * n + nx) as usize];
                        sum = [sum[0] + c[0], sum[1] + c[1], sum[2] + c[2]];
                        count += 1.0;
                    }
                }
                if count > 0.0 {
                    albedo[i] = sum.map(|s| s / count);
                    covered[i] = true;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_deterministic_and_bounded() {
        let p = Vector3::new(0.3, -1.7, 2.2);
        assert_eq!(value_noise(&p, 7), value_noise(&p, 7));
        assert_ne!(value_noise(&p, 7), value_noise(&p, 8));
        for i in 0..1000 {
            let v = value_noise(&(Vector3::new(0.37, 0.11, 0.73) * i as f32), 3);
            assert!((0.0..=1.0).contains(&v));
        }
    }

    #[test]
    fn polygon_distance_sign() {
        let square = [
            Point2::new(0.0, 0.0),
            Point2::new(1.0, 0.0),
            Point2::new(1.0, 1.0),
            Point2::new(0.0, 1.0),
        ];
        approx::assert_abs_diff_eq!(
            signed_distance_to_polygon(&Point2::new(0.5, 0.25), &square),
            -0.25
        );
        approx::assert_abs_diff_eq!(
            signed_distance_to_polygon(&Point2::new(2.0, 0.5), &square),
            1.0
        );
    }
}
