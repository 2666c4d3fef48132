//! Accuracy of a model against exact ground truth on a held-out synthetic
//! set: subjects and poses disjoint from training (seeds below
//! [`TRAINING_SEED_BASE`]), per view count, per hierarchy level and per
//! region, in millimetres.
//!
//! - v2v: distance between corresponding vertices (same topology);
//! - s2m: distance from every ground-truth vertex to the predicted surface,
//!   searched over the triangles around the corresponding predicted vertex
//!   and its two-ring (the topologies match, so the nearest surface point
//!   lies there unless the prediction folds far over itself);
//! - landmarks: v2v of the face model's 68 landmark vertices.
//!
//! Speed has its own module (`speed`): per-stage time of the networks.

pub mod plot;
pub mod recording;
pub mod speed;
pub mod temporal;
pub mod texture;
pub mod truth_file;

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use candle_core::Device;
use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::mesh::closest::NearSurface;
use crate::model::bundle::ModelBundle;
use crate::model::tensor_points;
use crate::model::tofu::Tofu;
use crate::report::RunInfo;
use crate::rig::Rig;
use crate::synth::FaceModel;
use crate::synth::face_model::NARROW_FACE_VERTICES;
use crate::train::data::{Conditions, SampleSource};

/// Held-out subjects: seeds 1 … this.
pub const EVAL_SUBJECTS: u64 = 8;

/// Regions of the face that figures are split by (index = region).
pub const FACE_REGIONS: [&str; 4] = ["lips", "jaw/chin", "eyes", "rest"];

/// How [`face_regions`] assigns them, for reports.
pub const FACE_REGIONS_RULE: &str = "lips = output vertices within 1.5 cm of a mouth landmark (48–67) on the neutral face, eyes = within 1.5 cm of an eye landmark (36–47), jaw/chin = within 2 cm of a lower jaw-line landmark (4–12), rest = the others, in that order";

/// The region (index into [`FACE_REGIONS`]) of each output vertex, given
/// by its template vertex `ids`: see [`FACE_REGIONS_RULE`].
pub fn face_regions(model: &FaceModel, ids: &[u32]) -> Vec<usize> {
    let neutral = model.evaluate(&crate::synth::FaceParams::neutral());
    let near = |t: u32, landmarks: std::ops::Range<usize>, radius_m: f32| {
        model.landmarks[landmarks]
            .iter()
            .any(|&l| (neutral[t as usize] - neutral[l as usize]).norm() < radius_m)
    };
    ids.iter()
        .map(|&t| {
            if near(t, 48..68, 0.015) {
                0
            } else if near(t, 36..48, 0.015) {
                2
            } else if near(t, 4..13, 0.02) {
                1
            } else {
                3
            }
        })
        .collect()
}

/// Error statistics of one set of distances, millimetres.
#[derive(Debug, Clone, Copy)]
pub struct Stats {
    /// Median.
    pub median_mm: f64,
    /// Mean.
    pub mean_mm: f64,
    /// Share of distances under 1 mm, percent.
    pub under_1mm_percent: f64,
}

impl Stats {
    /// The statistics of `distances_mm`.
    pub fn of(mut distances_mm: Vec<f64>) -> Stats {
        distances_mm.sort_by(f64::total_cmp);
        let n = distances_mm.len().max(1) as f64;
        Stats {
            median_mm: distances_mm
                .get(distances_mm.len() / 2)
                .copied()
                .unwrap_or(f64::NAN),
            mean_mm: distances_mm.iter().sum::<f64>() / n,
            under_1mm_percent: 100.0 * distances_mm.iter().filter(|&&d| d < 1.0).count() as f64 / n,
        }
    }
}

/// One row of the report.
#[derive(Debug, Clone)]
pub struct Row {
    /// Views per frame set.
    pub views: usize,
    /// What was measured ("level 0 v2v", "level 0 s2m", "landmarks" …).
    pub metric: String,
    /// Region ("narrow face", "full face").
    pub region: &'static str,
    /// Statistics over all vertices of all frames.
    pub stats: Stats,
}

/// Everything `evaluate` measured.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The report's rows.
    pub rows: Vec<Row>,
    /// Per view count, every level-0 full-face v2v distance (mm), sorted:
    /// the cumulative error curve.
    pub curves: Vec<(usize, Vec<f64>)>,
    /// Per view count, the mean v2v error of each output vertex (mm).
    pub per_vertex: Vec<(usize, Vec<f64>)>,
}

/// Settings of an evaluation.
#[derive(Debug, Clone)]
pub struct EvalSettings {
    /// Frame sets per view count.
    pub frames: usize,
    /// View counts to evaluate (each at most the rig's cameras).
    pub view_counts: Vec<usize>,
    /// Seed of poses and view choice.
    pub seed: u64,
    /// Capture conditions of the held-out sets (studio: the conditions the
    /// reports compare over time; randomised: shifted rigs and lighting).
    pub conditions: Conditions,
    /// Faces displaced off the face model's span by this root mean square
    /// over the face, metres (0: the model's own faces).
    pub off_span_m: f32,
}

/// Evaluates `bundle` on the held-out synthetic set rendered on `rig`.
pub fn evaluate(
    model: &FaceModel,
    rig: &Rig,
    bundle: &ModelBundle,
    settings: &EvalSettings,
) -> Result<Evaluation> {
    let device = Device::Cpu;
    let config = &bundle.config;
    let tofu = Tofu::for_rig(bundle, rig, &device)?;
    let source = SampleSource::new(model, rig, 1..=EVAL_SUBJECTS, config.metres_per_unit)
        .under(settings.conditions)
        .off_span(settings.off_span_m);
    let mm_per_unit = config.metres_per_unit * 1000.0;
    let hierarchy = &bundle.hierarchy;
    let template_ids: Vec<&Vec<u32>> = hierarchy
        .levels
        .iter()
        .enumerate()
        .map(|(l, level)| {
            level
                .template_ids
                .as_ref()
                .with_context(|| format!("the bundle's hierarchy level {l} has no template indices: it cannot be compared with template ground truth"))
        })
        .collect::<Result<_>>()?;
    let surface = NearSurface::new(hierarchy.levels[0].vertex_count, &hierarchy.levels[0].faces);
    let mut rows = Vec::new();
    let mut curves = Vec::new();
    let mut per_vertex = Vec::new();
    for &views in &settings.view_counts {
        let mut vertex_sums = vec![0f64; template_ids[0].len()];
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed ^ views as u64);
        // [level][region] distances; region 0 = narrow, 1 = full.
        let mut v2v = vec![[Vec::new(), Vec::new()]; hierarchy.levels.len()];
        // The same for refined levels before their refinement (upsampled only).
        let mut unrefined = vec![[Vec::new(), Vec::new()]; hierarchy.levels.len()];
        let mut s2m = [Vec::new(), Vec::new()];
        // Level 0 before the surface sweep, the surface fit and the
        // surface detail: [stage][v2v, s2m][region].
        let mut before_stage = vec![[[Vec::new(), Vec::new()], [Vec::new(), Vec::new()]]; 3];
        let mut landmarks = Vec::new();
        for _ in 0..settings.frames {
            let sample = source.sample(views, &mut rng);
            let (inputs, projections) = sample.network_views(config, rig, &device)?;
            let reconstruction = tofu.reconstruct(&inputs, &projections)?;
            let levels = &reconstruction.levels;
            let truth = &sample.face_vertices;
            for refined in &reconstruction.refined {
                let l = refined.level;
                let up = tofu.upsampler().upsample(&levels[l + 1], l)?;
                vertex_distances(&tensor_points(&up)?, template_ids[l], truth, mm_per_unit)
                    .for_each(|(_, narrow, d)| push_by_region(&mut unrefined[l], narrow, d));
            }
            let stages = [
                &reconstruction.finest_before_sweep,
                &reconstruction.finest_before_fit,
                &reconstruction.finest_before_detail,
            ];
            for (stage, before) in stages.into_iter().enumerate() {
                let Some(before) = before else { continue };
                let predicted = tensor_points(before)?;
                let [v2v_before, s2m_before] = &mut before_stage[stage];
                for (i, narrow, d) in
                    vertex_distances(&predicted, template_ids[0], truth, mm_per_unit)
                {
                    push_by_region(v2v_before, narrow, d);
                    let t = template_ids[0][i] as usize;
                    let s = surface.distance(&truth[t], i, &predicted) as f64 * mm_per_unit;
                    push_by_region(s2m_before, narrow, s);
                }
            }
            for (l, points) in levels.iter().enumerate() {
                let predicted = tensor_points(points)?;
                for (i, narrow, d) in
                    vertex_distances(&predicted, template_ids[l], truth, mm_per_unit)
                {
                    push_by_region(&mut v2v[l], narrow, d);
                    if l == 0 {
                        let t = template_ids[0][i] as usize;
                        vertex_sums[i] += d;
                        let d = surface.distance(&truth[t], i, &predicted) as f64 * mm_per_unit;
                        push_by_region(&mut s2m, narrow, d);
                    }
                }
                if l == 0 {
                    for &t in &model.landmarks {
                        if let Some(i) = template_ids[0].iter().position(|&x| x == t) {
                            let d = (predicted[i] - sample.face_vertices[t as usize]).norm();
                            landmarks.push(d as f64 * mm_per_unit);
                        }
                    }
                }
            }
        }
        let frames = settings.frames.max(1) as f64;
        per_vertex.push((views, vertex_sums.iter().map(|s| s / frames).collect()));
        let mut full_face = v2v[0][1].clone();
        full_face.sort_by(f64::total_cmp);
        curves.push((views, full_face));
        const REGIONS: [&str; 2] = ["narrow face", "full face"];
        for (r, region) in REGIONS.iter().enumerate() {
            rows.push(Row {
                views,
                metric: "level 0 s2m".into(),
                region,
                stats: Stats::of(std::mem::take(&mut s2m[r])),
            });
            for (stage, name) in ["surface sweep", "surface fit", "surface detail"]
                .iter()
                .enumerate()
            {
                for (m, metric) in ["level 0 v2v", "level 0 s2m"].iter().enumerate() {
                    let values = &mut before_stage[stage][m][r];
                    if !values.is_empty() {
                        rows.push(Row {
                            views,
                            metric: format!("{metric} before the {name}"),
                            region,
                            stats: Stats::of(std::mem::take(values)),
                        });
                    }
                }
            }
            for (l, per_region) in v2v.iter_mut().enumerate() {
                rows.push(Row {
                    views,
                    metric: format!("level {l} v2v"),
                    region,
                    stats: Stats::of(std::mem::take(&mut per_region[r])),
                });
                if !unrefined[l][r].is_empty() {
                    rows.push(Row {
                        views,
                        metric: format!("level {l} v2v upsampled only"),
                        region,
                        stats: Stats::of(std::mem::take(&mut unrefined[l][r])),
                    });
                }
            }
        }
        rows.push(Row {
            views,
            metric: "68 landmarks".into(),
            region: "landmarks",
            stats: Stats::of(landmarks),
        });
    }
    Ok(Evaluation {
        rows,
        curves,
        per_vertex,
    })
}

/// Per predicted vertex of one level: its index, whether it lies in the
/// narrow face, and its distance (mm) to the ground-truth vertex it stands
/// for (`template_ids`).
fn vertex_distances<'a>(
    predicted: &'a [Point3<f32>],
    template_ids: &'a [u32],
    truth: &'a [Point3<f32>],
    mm_per_unit: f64,
) -> impl Iterator<Item = (usize, bool, f64)> + 'a {
    template_ids.iter().enumerate().map(move |(i, &t)| {
        let t = t as usize;
        let d = (predicted[i] - truth[t]).norm() as f64 * mm_per_unit;
        (i, NARROW_FACE_VERTICES.contains(&t), d)
    })
}

/// Adds a distance to the full face (index 1) and, for narrow-face
/// vertices, to the narrow face (index 0).
fn push_by_region(regions: &mut [Vec<f64>; 2], narrow: bool, distance: f64) {
    if narrow {
        regions[0].push(distance);
    }
    regions[1].push(distance);
}

/// The report as markdown: one table, rows grouped by view count.
pub fn markdown(rows: &[Row]) -> String {
    let mut out = String::from(
        "| views | metric | region | median (mm) | mean (mm) | < 1 mm |\n|---|---|---|---|---|---|\n",
    );
    for row in rows {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {:.2} | {:.2} | {:.1} % |",
            row.views,
            row.metric,
            row.region,
            row.stats.median_mm,
            row.stats.mean_mm,
            row.stats.under_1mm_percent
        );
    }
    out
}

/// Right end of the cumulative error curves, mm.
pub const CDF_MAX_MM: f64 = 30.0;
/// Error shown red in the heat map, mm.
pub const HEAT_MAP_MAX_MM: f64 = 20.0;

/// Writes the pictures asked for (cumulative error curves to `cdf`, the
/// per-vertex heat map of the last view count to `heat_map`) and returns
/// the report's paragraphs about them.
pub fn write_pictures(
    evaluation: &Evaluation,
    model: &FaceModel,
    bundle: &ModelBundle,
    cdf: Option<&Path>,
    heat_map: Option<&Path>,
) -> Result<String> {
    let mut pictures = String::new();
    if let Some(path) = cdf {
        let curves: Vec<&[f64]> = evaluation
            .curves
            .iter()
            .map(|(_, d)| d.as_slice())
            .collect();
        plot::cumulative_curves(&curves, CDF_MAX_MM)
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
        let colours = ["red", "blue", "green", "orange"];
        let legend: Vec<String> = evaluation
            .curves
            .iter()
            .zip(colours.iter().cycle())
            .map(|((views, _), colour)| format!("{colour} {views} views"))
            .collect();
        pictures += &format!(
            "Cumulative level-0 v2v error, full face: `{}` (x 0–{CDF_MAX_MM} mm, grid every 5 mm; y 0–100 %, grid every 25 %; {}).\n\n",
            path.display(),
            legend.join(", ")
        );
    }
    if let (Some(path), Some((views, errors))) = (heat_map, evaluation.per_vertex.last()) {
        let neutral = model.evaluate(&crate::synth::FaceParams::neutral());
        let level0 = &bundle.hierarchy.levels[0];
        let ids = level0
            .template_ids
            .as_ref()
            .context("the bundle's finest level has no template indices")?;
        let vertices: Vec<Point3<f32>> = ids.iter().map(|&t| neutral[t as usize]).collect();
        plot::error_heat_map(&vertices, &level0.faces, errors, HEAT_MAP_MAX_MM, 600)
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
        pictures += &format!(
            "Mean per-vertex v2v error at {views} views on the neutral face, from the front: `{}` (blue 0 mm, cyan, green, yellow, red ≥ {HEAT_MAP_MAX_MM} mm).\n\n",
            path.display()
        );
    }
    Ok(pictures)
}

/// The evaluation's markdown report: how it ran (`run`), the set,
/// `pictures` ([`write_pictures`]) and the table.
pub fn report(
    evaluation: &Evaluation,
    settings: &EvalSettings,
    run: &RunInfo,
    pictures: &str,
) -> String {
    let frame_sets = settings.frames * settings.view_counts.len();
    format!(
        "# Evaluation of {}\n\nCommand: `{}`\n\nHeld-out synthetic set: {} frame sets per view count, rig {}, subjects 1–{} (training uses seeds ≥ {}){}, pose seed {}. {} frame sets reconstructed in {:.1} s ({:.2} s each, CPU).\n\n{}{}",
        run.model,
        run.command,
        settings.frames,
        run.rig,
        EVAL_SUBJECTS,
        crate::train::data::TRAINING_SEED_BASE,
        if settings.off_span_m > 0.0 {
            format!(
                ", every face displaced off the face model's span by {:.1} mm RMS",
                settings.off_span_m * 1000.0
            )
        } else {
            String::new()
        },
        settings.seed,
        frame_sets,
        run.seconds,
        run.seconds / frame_sets.max(1) as f64,
        pictures,
        markdown(&evaluation.rows)
    )
}
