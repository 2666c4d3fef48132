//! Baked textures against the synthetic rig's ground-truth albedo: held-out
//! frame sets (as in [`super::evaluate`]), each baked from its views onto the
//! ground-truth mesh and onto the reconstructed mesh, with the known studio
//! lighting divided out and without (captured appearance), scored by PSNR and
//! SSIM over the face texels that the views see on the ground-truth mesh.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::EVAL_SUBJECTS;
use crate::colour::srgb_u8;
use crate::mesh::raster::{ScreenVertex, rasterize};
use crate::model::bundle::ModelBundle;
use crate::model::tensor_points;
use crate::model::tofu::Tofu;
use crate::report::RunInfo;
use crate::rig::{Camera, Rig};
use crate::synth::{Appearance, FaceModel, Lighting};
use crate::texture::{BakedTexture, Irradiance, TextureScore, TextureSettings, View, bake, score};
use crate::train::data::SampleSource;

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct TextureEvalSettings {
    /// Frame sets.
    pub frames: usize,
    /// Views per frame set.
    pub views: usize,
    /// Bake settings (size included).
    pub bake: TextureSettings,
    /// Seed of poses and view choice.
    pub seed: u64,
}

/// Scores of one bake variant, averaged over the frames.
#[derive(Debug, Clone)]
pub struct TextureRow {
    /// "ground-truth mesh" or "reconstructed mesh".
    pub mesh: &'static str,
    /// Whether the known lighting was divided out.
    pub delit: bool,
    /// Mean PSNR, dB.
    pub psnr_db: f64,
    /// Mean SSIM.
    pub ssim: f64,
    /// Mean texels compared per frame.
    pub texels: usize,
    /// Mean bake time, seconds.
    pub bake_seconds: f64,
}

/// The result: rows, and the first frame's images for people to look at.
pub struct TextureEval {
    /// Averages per variant.
    pub rows: Vec<TextureRow>,
    /// Share of on-surface texels seen by some view (ground-truth mesh), mean.
    pub seen_fraction: f64,
    /// First frame, delit: [true albedo | baked on the true mesh | baked on the
    /// reconstruction | its error (green 0 … red ≥ 0.25 linear)], then the
    /// camera image that sees most of the face, the textured true mesh and the
    /// textured reconstruction seen by that camera.
    pub contact_sheet: image::RgbImage,
}

/// Runs the texture evaluation of `bundle` on `rig`.
pub fn evaluate_texture(
    model: &FaceModel,
    rig: &Rig,
    bundle: &ModelBundle,
    settings: &TextureEvalSettings,
) -> Result<TextureEval> {
    let device = Device::Cpu;
    let config = &bundle.config;
    let tofu = Tofu::for_rig(bundle, rig, &device)?;
    let level0 = &bundle.hierarchy.levels[0];
    let template_ids = level0
        .template_ids
        .as_ref()
        .context("the bundle's finest level has no template indices: no ground truth to compare")?;
    let source = SampleSource::new(model, rig, 1..=EVAL_SUBJECTS, config.metres_per_unit);
    let lighting = Lighting::default();
    let irradiance = |n: &Vector3<f32>| lighting.irradiance(n);
    let size = settings.bake.size as usize;
    let metres = config.metres_per_unit as f32;
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    // [variant] → (sum psnr, sum ssim, sum texels, sum seconds)
    let variants = [
        ("ground-truth mesh", true),
        ("ground-truth mesh", false),
        ("reconstructed mesh", true),
        ("reconstructed mesh", false),
    ];
    let mut sums = vec![(0.0, 0.0, 0usize, 0.0); variants.len()];
    let mut seen_sum = 0.0;
    let mut contact_sheet = None;
    for frame in 0..settings.frames {
        let sample = source.sample(settings.views, &mut rng);
        let cameras: Vec<&Camera> = sample.views.iter().collect();
        let (inputs, projections) = sample.network_views(config, rig, &device)?;
        let levels = tofu.reconstruct(&inputs, &projections)?.levels;
        let predicted: Vec<Point3<f32>> = tensor_points(&levels[0])?
            .into_iter()
            .map(|p| p * metres)
            .collect();
        let truth: Vec<Point3<f32>> = template_ids
            .iter()
            .map(|&t| sample.face_vertices[t as usize] * metres)
            .collect();
        let views: Vec<View> = cameras
            .iter()
            .zip(&sample.images)
            .map(|(&camera, image)| View { camera, image })
            .collect();
        let appearance = &source.subject(sample.subject).appearance;
        let reference = reference_texture(appearance, size);
        let mut bakes: Vec<BakedTexture> = Vec::new();
        let mut mask = Vec::new();
        for (v, &(mesh, delit)) in variants.iter().enumerate() {
            let positions = if mesh == "ground-truth mesh" {
                &truth
            } else {
                &predicted
            };
            let shading: Option<Irradiance> = if delit { Some(&irradiance) } else { None };
            let started = Instant::now();
            let baked = bake(
                positions,
                &level0.faces,
                &level0.uvs,
                &views,
                shading,
                &settings.bake,
            )?;
            let seconds = started.elapsed().as_secs_f64();
            if v == 0 {
                mask = baked
                    .on_surface
                    .iter()
                    .zip(&baked.weight)
                    .map(|(&s, &w)| s && w > 0.0)
                    .collect();
                seen_sum += baked.seen_fraction();
            }
            let TextureScore {
                psnr_db,
                ssim,
                texels,
            } = score(&baked.albedo, &reference, &mask, size);
            let sum = &mut sums[v];
            sum.0 += psnr_db;
            sum.1 += ssim;
            sum.2 += texels;
            sum.3 += seconds;
            bakes.push(baked);
        }
        if frame == 0 {
            let meshes = [(&truth, &bakes[0]), (&predicted, &bakes[2])];
            contact_sheet = Some(sheet(
                &reference,
                &meshes,
                &mask,
                size,
                &level0.faces,
                &level0.uvs,
                &views,
            ));
        }
    }
    let n = settings.frames.max(1) as f64;
    let rows = variants
        .iter()
        .zip(sums)
        .map(
            |(&(mesh, delit), (psnr, ssim, texels, seconds))| TextureRow {
                mesh,
                delit,
                psnr_db: psnr / n,
                ssim: ssim / n,
                texels: (texels as f64 / n) as usize,
                bake_seconds: seconds / n,
            },
        )
        .collect();
    Ok(TextureEval {
        rows,
        seen_fraction: seen_sum / n,
        contact_sheet: contact_sheet.context("no frames evaluated")?,
    })
}

/// The ground-truth albedo resampled at the texel centres of a `size`² map
/// of the face tile (u, v ∈ [0, 1]).
fn reference_texture(appearance: &Appearance, size: usize) -> Vec<[f32; 3]> {
    (0..size * size)
        .map(|i| {
            let (x, y) = ((i % size) as f32, (i / size) as f32);
            let n = size as f32;
            appearance.sample([(x + 0.5) / n, 1.0 - (y + 0.5) / n])
        })
        .collect()
}

/// Side of a contact-sheet tile, pixels.
const SHEET_TILE: u32 = 512;

/// The contact sheet of the first frame (see [`TextureEval::contact_sheet`]):
/// `meshes` = [(ground-truth mesh, its bake), (reconstruction, its bake)].
fn sheet(
    reference: &[[f32; 3]],
    meshes: &[(&Vec<Point3<f32>>, &BakedTexture); 2],
    mask: &[bool],
    size: usize,
    faces: &[[u32; 3]],
    uvs: &[[f32; 2]],
    views: &[View],
) -> image::RgbImage {
    use image::imageops::{FilterType, replace, resize};
    let tile = |texels: &dyn Fn(usize) -> [u8; 3]| {
        image::RgbImage::from_fn(size as u32, size as u32, |x, y| {
            image::Rgb(texels(y as usize * size + x as usize))
        })
    };
    let srgb = |c: [f32; 3]| c.map(srgb_u8);
    let predicted = meshes[1].1;
    let error = |i: usize| {
        if !mask[i] {
            return [0, 0, 0];
        }
        let e: f32 = (0..3)
            .map(|k| (predicted.albedo[i][k] - reference[i][k]).abs())
            .sum::<f32>()
            / 3.0;
        let e = (e * 4.0).clamp(0.0, 1.0);
        [(255.0 * e) as u8, (255.0 * (1.0 - e)) as u8, 60]
    };
    let tiles = [
        tile(&|i| srgb(reference[i])),
        tile(&|i| srgb(meshes[0].1.albedo[i])),
        tile(&|i| srgb(predicted.albedo[i])),
        tile(&error),
    ];
    // The view that sees most of the true face.
    let renders: Vec<Vec<image::RgbImage>> = views
        .iter()
        .map(|view| {
            meshes
                .iter()
                .map(|(positions, baked)| {
                    render_textured(positions, faces, uvs, baked, view.camera)
                })
                .collect()
        })
        .collect();
    let covered = |image: &image::RgbImage| image.pixels().filter(|p| p.0 != [0, 0, 0]).count();
    let best = (0..views.len())
        .max_by_key(|&v| covered(&renders[v][0]))
        .unwrap_or(0);
    let side = (size as u32).min(SHEET_TILE);
    let (vw, vh) = views[best].image.dimensions();
    let rw = ((vw as f32 * side as f32 / vh as f32) as u32).max(1);
    let mut out = image::RgbImage::new(4 * side + 3 * rw, side);
    for (k, t) in tiles.iter().enumerate() {
        replace(
            &mut out,
            &resize(t, side, side, FilterType::Triangle),
            (k as u32 * side) as i64,
            0,
        );
    }
    let pictures = [views[best].image, &renders[best][0], &renders[best][1]];
    for (k, picture) in pictures.iter().enumerate() {
        let x = 4 * side + k as u32 * rw;
        replace(
            &mut out,
            &resize(*picture, rw, side, FilterType::Triangle),
            x as i64,
            0,
        );
    }
    out
}

/// The textured mesh seen by `camera` (unlit texture lookup, z-buffered),
/// black elsewhere.
fn render_textured(
    positions: &[Point3<f32>],
    faces: &[[u32; 3]],
    uvs: &[[f32; 2]],
    texture: &BakedTexture,
    camera: &Camera,
) -> image::RgbImage {
    let (w, h) = (camera.resolution.width, camera.resolution.height);
    let mut depth = vec![f32::INFINITY; (w * h) as usize];
    let mut out = image::RgbImage::new(w, h);
    let n = texture.size as f32;
    for face in faces {
        let corners = face.map(|v| {
            let p = positions[v as usize].cast::<f64>();
            let z = (camera.camera_from_world * p).z as f32;
            match camera.project(&p) {
                Some(px) => ScreenVertex {
                    x: px.x as f32,
                    y: px.y as f32,
                    depth: z,
                },
                None => ScreenVertex {
                    x: 0.0,
                    y: 0.0,
                    depth: -1.0,
                },
            }
        });
        let uv = face.map(|v| uvs[v as usize]);
        rasterize(corners, w, h, |f| {
            let at = (f.y * w + f.x) as usize;
            if f.depth >= depth[at] {
                return;
            }
            depth[at] = f.depth;
            let u = uv[0][0] * f.weights[0] + uv[1][0] * f.weights[1] + uv[2][0] * f.weights[2];
            let v = uv[0][1] * f.weights[0] + uv[1][1] * f.weights[1] + uv[2][1] * f.weights[2];
            let x = ((u * n) as usize).min(texture.size as usize - 1);
            let y = (((1.0 - v) * n) as usize).min(texture.size as usize - 1);
            let c = texture.albedo[y * texture.size as usize + x];
            out.put_pixel(f.x, f.y, image::Rgb(c.map(srgb_u8)));
        });
    }
    out
}

/// The report table.
pub fn markdown(result: &TextureEval) -> String {
    let mut out = String::from(
        "| mesh | lighting | PSNR (dB) | SSIM | texels compared | bake time (s) |\n|---|---|---|---|---|---|\n",
    );
    for row in &result.rows {
        let _ = writeln!(
            out,
            "| {} | {} | {:.2} | {:.3} | {} | {:.2} |",
            row.mesh,
            if row.delit {
                "divided out (known)"
            } else {
                "captured (lit)"
            },
            row.psnr_db,
            row.ssim,
            row.texels,
            row.bake_seconds
        );
    }
    out
}

/// The evaluation's markdown report: how it ran (`run`), the set, the bake
/// settings and the table.
pub fn report(result: &TextureEval, settings: &TextureEvalSettings, run: &RunInfo) -> String {
    format!(
        "# Texture evaluation of {}\n\nCommand: `{}`\n\nHeld-out synthetic set: {} frame sets of {} views, rig {}, subjects 1–{}, pose seed {}; textures of {}² texels (face UV square). Bake settings: {:?}. On-surface texels seen by some view (ground-truth mesh): {:.1} %. Scores over those texels, 8-bit sRGB, against the subject's ground-truth albedo resampled at the texel centres; averages over the frame sets. Bake time: one bake from all the frame set's views. Whole run {:.1} s.\n\n{}",
        run.model,
        run.command,
        settings.frames,
        settings.views,
        run.rig,
        super::EVAL_SUBJECTS,
        settings.seed,
        settings.bake.size,
        settings.bake,
        100.0 * result.seen_fraction,
        run.seconds,
        markdown(result)
    )
}
