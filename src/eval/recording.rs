//! Accuracy on recordings with true meshes, made by anyone: each recording
//! is replayed as `tofu replay` replays it (the same pipeline, views left
//! out, model) and every reconstructed set is scored against its truth,
//! the recording's `/ground_truth/face` or a [`TruthFile`] beside it: v2v
//! and s2m over the face region, per region of the face and per frame, in
//! millimetres, world frame (no alignment).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, bail};
use image::RgbImage;
use nalgebra::Point3;

use super::truth_file::TruthFile;
use super::{FACE_REGIONS, FACE_REGIONS_RULE, Stats, face_regions, plot::draw_line};
use crate::frame::ImageData;
use crate::mesh::closest::NearSurface;
use crate::model::bundle::ModelBundle;
use crate::model::config::TrackingSettings;
use crate::pipeline::accounting::Latency;
use crate::pipeline::reconstruct::{PERTURBATION, Probe};
use crate::pipeline::replay::{ReplaySettings, ReplaySummary, replay};
use crate::pipeline::sinks::{OutputMesh, SinkSettings};
use crate::pipeline::truth::match_truth;
use crate::recording::{RecordedMessage, Recording, TimeRange};
use crate::synth::FaceModel;

/// One frame set's figures.
#[derive(Debug, Clone)]
pub struct FrameScore {
    /// Frame-set index.
    pub index: u64,
    /// Views used.
    pub views: usize,
    /// Over the face region.
    pub v2v: Stats,
    /// Over the face region.
    pub s2m: Stats,
    /// Median v2v per region ([`FACE_REGIONS`]), mm.
    pub region_v2v_mm: Vec<f64>,
    /// How far the true mouth is open (inner lip centres, landmarks 62 and
    /// 66), mm; `None` where the finest level lacks them.
    pub mouth_opening_mm: Option<f64>,
    /// Median distance of the output's lower jaw-line landmarks (4–12, the
    /// chin at 8) from the true ones, mm.
    pub jaw_landmarks_mm: Option<f64>,
}

/// The lower jaw line and chin (68-point landmarks 4–12): where a wide
/// open jaw shows whether the output followed it.
const JAW_LANDMARKS: std::ops::RangeInclusive<usize> = 4..=12;
/// The inner lip centres, upper and lower (landmarks 62, 66).
const INNER_LIP_CENTRES: (usize, usize) = (62, 66);

/// One region's figures over every frame.
#[derive(Debug, Clone)]
pub struct RegionScore {
    /// Region name.
    pub region: &'static str,
    /// Output vertices in it.
    pub vertices: usize,
    /// v2v over its vertices in every frame.
    pub v2v: Stats,
    /// s2m over its vertices in every frame.
    pub s2m: Stats,
}

/// The finest level after one stage of the model, over every frame.
#[derive(Debug, Clone)]
pub struct StageScore {
    /// The stage (`global stage`, `local stages`, `surface sweep`, `output`).
    pub stage: &'static str,
    /// Over the face region.
    pub v2v: Stats,
    /// Over the face region.
    pub s2m: Stats,
    /// Median v2v per region ([`FACE_REGIONS`]), mm.
    pub region_v2v_mm: Vec<f64>,
}

/// Everything measured on one recording.
#[derive(Debug, Clone)]
pub struct RecordingScore {
    /// The recording's path.
    pub recording: String,
    /// Where the truth came from.
    pub truth_source: String,
    /// Cameras of the rig.
    pub cameras: usize,
    /// Median, lowest and highest focal length over the cameras, px.
    pub focal_px: (f64, f64, f64),
    /// Over every vertex of every scored frame.
    pub v2v: Stats,
    /// Over every vertex of every scored frame.
    pub s2m: Stats,
    /// Per region.
    pub regions: Vec<RegionScore>,
    /// Per scored frame, in order.
    pub frames: Vec<FrameScore>,
    /// After each stage of the model, the output last.
    pub stages: Vec<StageScore>,
    /// The replay's own summary (views left out, failures…).
    pub summary: ReplaySummary,
    /// The scored meshes, in order (for pictures).
    pub meshes: Vec<(OutputMesh, Vec<Point3<f32>>)>,
    /// What the evaluation changed about each set's reconstruction.
    pub probe: Probe,
}

/// Replays `recording` with `bundle` (at most `max_sets` sets, tracking
/// when `tracking` says how, each set's reconstruction changed as `probe`
/// says: the sweep, fit and detail started at the recording's true
/// meshes, the inputs perturbed) and scores every set
/// against its truth: the recording's own, else `truth_file`'s frame at the
/// set's exposure (within half a frame period).
pub fn evaluate_recording(
    recording: &Recording,
    bundle: &ModelBundle,
    model: &FaceModel,
    truth_file: Option<(&Path, &TruthFile)>,
    max_sets: Option<u64>,
    tracking: Option<TrackingSettings>,
    probe: Probe,
) -> Result<RecordingScore> {
    if let (true, Some((file, _))) = (probe.start_at_truth, truth_file) {
        bail!(
            "{}: a start at the truth starts from the recording's own /ground_truth/face, and this one is scored against {}",
            recording.path(),
            file.display()
        );
    }
    let (sender, receiver) = crossbeam_channel::unbounded();
    let settings = ReplaySettings {
        max_sets,
        tracking,
        probe,
        sinks: SinkSettings {
            meshes: Some(sender),
            ..SinkSettings::default()
        },
        ..ReplaySettings::default()
    };
    let summary = replay(recording, bundle, &settings, &|_| {})?;
    drop(settings);
    let level0 = &bundle.hierarchy.levels[0];
    let ids = level0
        .template_ids
        .as_deref()
        .context("the bundle's finest level has no template indices: it cannot be compared with template ground truth")?;
    let rig = recording.rig();
    let half_period_ns = (0.5e9 / rig.fps) as u64;
    let meshes: Vec<(OutputMesh, Vec<Point3<f32>>)> = receiver
        .iter()
        .filter_map(|mesh| {
            let truth = mesh.truth.clone().or_else(|| {
                let (_, file) = truth_file?;
                match_truth(
                    file.at(mesh.reference_ns, half_period_ns)?,
                    Some(ids),
                    mesh.vertices.len(),
                )
            })?;
            Some((mesh, truth))
        })
        .collect();
    if meshes.is_empty() {
        bail!(
            "{}: no reconstructed frame set has ground truth ({} sets reconstructed; truth comes from /ground_truth/face or a .npz given with --truth)",
            recording.path(),
            summary.sets_reconstructed
        );
    }
    let regions = face_regions(model, ids);
    let landmarks = landmark_rows(model, ids);
    let surface = NearSurface::new(level0.vertex_count, &level0.faces);
    let score = |vertices: &[Point3<f32>], truth: &[Point3<f32>]| {
        let mut scored = Scored::new();
        for (i, (p, t)) in vertices.iter().zip(truth).enumerate() {
            let v2v = (p - t).norm() as f64 * 1e3;
            let s2m = surface.distance(t, i, vertices) as f64 * 1e3;
            scored.push(regions[i], v2v, s2m);
        }
        scored
    };
    let mut all = Scored::new();
    let mut stages: Vec<(&'static str, Scored)> = Vec::new();
    let mut frames = Vec::new();
    for (mesh, truth) in &meshes {
        for stage in &mesh.stages {
            let scored = score(&stage.vertices, truth);
            match stages.iter_mut().find(|(name, _)| *name == stage.stage) {
                Some((_, pooled)) => pooled.extend(scored),
                None => stages.push((stage.stage, scored)),
            }
        }
        let frame = score(&mesh.vertices, truth);
        frames.push(FrameScore {
            index: mesh.index,
            views: mesh.cameras.len(),
            v2v: Stats::of(frame.v2v.clone()),
            s2m: Stats::of(frame.s2m.clone()),
            region_v2v_mm: frame
                .regions
                .iter()
                .map(|(v2v, _)| Stats::of(v2v.clone()).median_mm)
                .collect(),
            mouth_opening_mm: mouth_opening_mm(&landmarks, truth),
            jaw_landmarks_mm: jaw_landmarks_mm(&landmarks, &mesh.vertices, truth),
        });
        all.extend(frame);
    }
    stages.push(("output", all.clone()));
    let mut focal: Vec<f64> = rig.cameras.iter().map(|c| c.intrinsics.fx).collect();
    focal.sort_by(f64::total_cmp);
    Ok(RecordingScore {
        recording: recording.path().to_string(),
        truth_source: match (meshes[0].0.truth.is_some(), truth_file) {
            (false, Some((path, _))) => path.display().to_string(),
            _ => "/ground_truth/face".into(),
        },
        cameras: rig.cameras.len(),
        focal_px: (focal[focal.len() / 2], focal[0], focal[focal.len() - 1]),
        regions: FACE_REGIONS
            .iter()
            .zip(&all.regions)
            .map(|(region, (v2v, s2m))| RegionScore {
                region,
                vertices: regions
                    .iter()
                    .filter(|&&r| FACE_REGIONS[r] == *region)
                    .count(),
                v2v: Stats::of(v2v.clone()),
                s2m: Stats::of(s2m.clone()),
            })
            .collect(),
        stages: stages
            .into_iter()
            .map(|(stage, scored)| scored.stage_score(stage))
            .collect(),
        v2v: Stats::of(all.v2v),
        s2m: Stats::of(all.s2m),
        frames,
        summary,
        meshes,
        probe,
    })
}

/// The true mouth opening, mm (see [`FrameScore::mouth_opening_mm`]).
fn mouth_opening_mm(landmarks: &[Option<usize>], truth: &[Point3<f32>]) -> Option<f64> {
    let (upper, lower) = INNER_LIP_CENTRES;
    let (upper, lower) = (
        landmarks.get(upper).copied()??,
        landmarks.get(lower).copied()??,
    );
    Some((truth[upper] - truth[lower]).norm() as f64 * 1e3)
}

/// The median distance of the output's jaw landmarks from the true ones, mm.
fn jaw_landmarks_mm(
    landmarks: &[Option<usize>],
    vertices: &[Point3<f32>],
    truth: &[Point3<f32>],
) -> Option<f64> {
    let distances: Vec<f64> = JAW_LANDMARKS
        .filter_map(|l| landmarks.get(l).copied().flatten())
        .map(|r| (vertices[r] - truth[r]).norm() as f64 * 1e3)
        .collect();
    (!distances.is_empty()).then(|| Stats::of(distances).median_mm)
}

impl RecordingScore {
    /// The scored frame whose true mouth is open widest.
    pub fn widest_mouth(&self) -> Option<&FrameScore> {
        self.frames
            .iter()
            .filter_map(|f| Some((f.mouth_opening_mm?, f)))
            .max_by(|(a, _), (b, _)| a.total_cmp(b))
            .map(|(_, f)| f)
    }
}

/// Distances pooled over vertices (and frames), mm: all and per region.
#[derive(Debug, Clone)]
struct Scored {
    v2v: Vec<f64>,
    s2m: Vec<f64>,
    /// Per region ([`FACE_REGIONS`]): v2v, s2m.
    regions: Vec<(Vec<f64>, Vec<f64>)>,
}

impl Scored {
    fn new() -> Scored {
        Scored {
            v2v: Vec::new(),
            s2m: Vec::new(),
            regions: vec![(Vec::new(), Vec::new()); FACE_REGIONS.len()],
        }
    }

    fn push(&mut self, region: usize, v2v: f64, s2m: f64) {
        self.v2v.push(v2v);
        self.s2m.push(s2m);
        self.regions[region].0.push(v2v);
        self.regions[region].1.push(s2m);
    }

    fn extend(&mut self, other: Scored) {
        self.v2v.extend(other.v2v);
        self.s2m.extend(other.s2m);
        for (mine, theirs) in self.regions.iter_mut().zip(other.regions) {
            mine.0.extend(theirs.0);
            mine.1.extend(theirs.1);
        }
    }

    fn stage_score(self, stage: &'static str) -> StageScore {
        StageScore {
            stage,
            region_v2v_mm: self
                .regions
                .into_iter()
                .map(|(v2v, _)| Stats::of(v2v).median_mm)
                .collect(),
            v2v: Stats::of(self.v2v),
            s2m: Stats::of(self.s2m),
        }
    }
}

/// The report of `scores` (one row per recording, then per recording its
/// regions and frames); `command` and `model` say how it was made.
pub fn report(
    scores: &[RecordingScore],
    command: &str,
    model: &str,
    seconds: f64,
    pictures: &str,
) -> String {
    let mut out = format!(
        "# Evaluation on recordings\n\nCommand: `{command}`\n\nModel: `{model}`. Every recording replayed as `tofu replay` replays it; every reconstructed set scored against its truth over the face region, world frame, no alignment (v2v: distance between corresponding vertices; s2m: from each true vertex to the output surface near its corresponding vertex and that vertex's two-ring). Medians and shares pool every vertex of every scored set; the per-set column is the median over sets of each set's median v2v, as `tofu replay` reports it. {seconds:.0} s in all.\n\n| recording | cameras | focal length | sets scored | median v2v | per-set median v2v | median s2m | s2m < 1 mm | jaw landmarks, widest-open mouth |\n|---|---|---|---|---|---|---|---|---|\n"
    );
    for s in scores {
        let name = Path::new(&s.recording)
            .file_name()
            .map_or(s.recording.clone(), |n| n.to_string_lossy().into_owned());
        let per_set = Stats::of(s.frames.iter().map(|f| f.v2v.median_mm).collect());
        let _ = writeln!(
            out,
            "| {name} | {} | {:.0} px ({:.0}–{:.0}) | {} | {:.2} mm | {:.2} mm | {:.2} mm | {:.0} % | {} |",
            s.cameras,
            s.focal_px.0,
            s.focal_px.1,
            s.focal_px.2,
            s.frames.len(),
            s.v2v.median_mm,
            per_set.median_mm,
            s.s2m.median_mm,
            s.s2m.under_1mm_percent,
            widest_mouth_cell(s)
        );
    }
    out += &format!(
        "\nRegions: {FACE_REGIONS_RULE}. Jaw landmarks: the median distance of the output's lower jaw-line landmarks (4–12, the chin at 8) from the true ones in the set whose true mouth is open widest (inner lip centres 62–66 apart by the opening given).\n\n{pictures}"
    );
    for s in scores {
        let _ = write!(
            out,
            "## {}\n\nTruth: `{}`. Sets: {} emitted, {} reconstructed, {} failed; views left out: {}.\n\n",
            s.recording,
            s.truth_source,
            s.summary.sets_emitted,
            s.summary.sets_reconstructed,
            s.summary.failed.len(),
            if s.summary.views_left_out.is_empty() {
                "none".to_string()
            } else {
                s.summary
                    .views_left_out
                    .iter()
                    .map(|l| format!("{} ({} sets)", l.reason, l.sets))
                    .collect::<Vec<_>>()
                    .join("; ")
            }
        );
        if s.probe.start_at_truth {
            out += "Started at the truth: the surface sweep, fit and detail of every set ran from its true finest mesh, not from the networks' (whose own results are the global and local rows below).\n\n";
        }
        if let Some(seed) = s.probe.perturb_seed {
            let _ = writeln!(
                out,
                "Perturbed: every network input plus uniform noise of ±{PERTURBATION:e} (seed {seed}), a thousandth of an 8-bit step: the figures' spread under a last-bit change.\n"
            );
        }
        out += &model_time(&s.summary);
        out += "| region | vertices | median v2v | mean v2v | median s2m | s2m < 1 mm |\n|---|---|---|---|---|---|\n";
        for r in &s.regions {
            let _ = writeln!(
                out,
                "| {} | {} | {:.2} mm | {:.2} mm | {:.2} mm | {:.0} % |",
                r.region,
                r.vertices,
                r.v2v.median_mm,
                r.v2v.mean_mm,
                r.s2m.median_mm,
                r.s2m.under_1mm_percent
            );
        }
        out += "\nAfter each stage (the finest level as the stage left it; the global stage's coarsest level upsampled without refinement):\n\n";
        out += &region_table_header(&["stage", "median v2v", "median s2m", "s2m < 1 mm"]);
        for stage in &s.stages {
            let _ = write!(
                out,
                "| {} | {:.2} mm | {:.2} mm | {:.0} % |",
                stage.stage, stage.v2v.median_mm, stage.s2m.median_mm, stage.s2m.under_1mm_percent
            );
            for m in &stage.region_v2v_mm {
                let _ = write!(out, " {m:.2} mm |");
            }
            out += "\n";
        }
        out += "\n";
        out += &region_table_header(&[
            "set",
            "views",
            "median v2v",
            "median s2m",
            "s2m < 1 mm",
            "mouth open",
            "jaw landmarks",
        ]);
        for f in &s.frames {
            let _ = write!(
                out,
                "| {} | {} | {:.2} mm | {:.2} mm | {:.0} % | {} | {} |",
                f.index,
                f.views,
                f.v2v.median_mm,
                f.s2m.median_mm,
                f.s2m.under_1mm_percent,
                millimetres(f.mouth_opening_mm, 1),
                millimetres(f.jaw_landmarks_mm, 2)
            );
            for m in &f.region_v2v_mm {
                let _ = write!(out, " {m:.2} mm |");
            }
            out += "\n";
        }
        out += "\n";
    }
    out
}

/// How long the model took per set, and how each set ran when tracking;
/// ends with the blank line before the next table.
fn model_time(summary: &ReplaySummary) -> String {
    let p50 = |l: Option<Latency>| l.map_or("—".into(), |l| format!("{:.0} ms", l.p50_ms));
    let latency = &summary.latency;
    let mut text = format!("Model time per set: p50 {}", p50(latency.reconstruct));
    if let Some(counts) = summary.tracking {
        let _ = write!(
            text,
            " (tracked {}, whole network {}); tracking: {counts}",
            p50(latency.reconstruct_tracked),
            p50(latency.reconstruct_full),
        );
    }
    text + ".\n\n"
}

/// The summary cell of the jaw landmarks at the widest-open mouth.
fn widest_mouth_cell(score: &RecordingScore) -> String {
    match score.widest_mouth() {
        Some(f) => format!(
            "{} (set {}, open {})",
            millimetres(f.jaw_landmarks_mm, 2),
            f.index,
            millimetres(f.mouth_opening_mm, 1)
        ),
        None => "—".into(),
    }
}

/// `mm` with `decimals`, or a dash.
fn millimetres(mm: Option<f64>, decimals: usize) -> String {
    mm.map_or("—".into(), |mm| format!("{mm:.decimals$} mm"))
}

/// The header of a markdown table: `columns`, then one v2v column per
/// region ([`FACE_REGIONS`]).
fn region_table_header(columns: &[&str]) -> String {
    let names: Vec<String> = columns
        .iter()
        .map(|c| c.to_string())
        .chain(FACE_REGIONS.iter().map(|r| format!("{r} v2v")))
        .collect();
    format!(
        "| {} |\n|{}\n",
        names.join(" | "),
        "---|".repeat(names.len())
    )
}

/// Landmark rows of the output: for each of the face model's 68 landmark
/// vertices, its position among the finest level's template `ids`.
fn landmark_rows(model: &FaceModel, ids: &[u32]) -> Vec<Option<usize>> {
    model
        .landmarks
        .iter()
        .map(|l| ids.iter().position(|t| t == l))
        .collect()
}

/// The frame of `score` whose jaw/chin is worst, or set `index` when given.
pub fn overlay_frame(score: &RecordingScore, index: Option<u64>) -> Option<usize> {
    let jaw = FACE_REGIONS.iter().position(|r| *r == "jaw/chin")?;
    match index {
        Some(index) => score.frames.iter().position(|f| f.index == index),
        None => (0..score.frames.len()).max_by(|&a, &b| {
            score.frames[a].region_v2v_mm[jaw].total_cmp(&score.frames[b].region_v2v_mm[jaw])
        }),
    }
}

/// Output (red) against true (green) landmarks, joined by yellow lines, on
/// three views of frame `frame` of `score` (cropped to the face, 2×).
pub fn landmark_overlay(
    recording: &Recording,
    score: &RecordingScore,
    frame: usize,
    model: &FaceModel,
    bundle: &ModelBundle,
) -> Result<RgbImage> {
    let ids = bundle.hierarchy.levels[0]
        .template_ids
        .as_deref()
        .context("the bundle's finest level has no template indices")?;
    let rows: Vec<usize> = landmark_rows(model, ids).into_iter().flatten().collect();
    let (mesh, truth) = &score.meshes[frame];
    let used = &mesh.cameras;
    let cameras: Vec<usize> = match used.len() {
        0 => Vec::new(),
        1 | 2 => used.clone(),
        n => vec![used[0], used[n / 2], used[n - 1]],
    };
    let rig = recording.rig();
    let tolerance_ns = (0.5e9 / rig.fps) as u64;
    let range = TimeRange {
        start_ns: Some(mesh.reference_ns.saturating_sub(tolerance_ns)),
        end_ns: Some(mesh.reference_ns.saturating_add(tolerance_ns)),
    };
    let mut images: Vec<Option<ImageData>> = vec![None; rig.cameras.len()];
    for message in recording.messages(range)? {
        if let RecordedMessage::Frame(frame) = message? {
            let slot = &mut images[frame.stamp.camera];
            if slot.is_none() {
                *slot = Some(frame.image);
            }
        }
    }
    let mut panels = Vec::new();
    for &c in &cameras {
        let camera = &rig.cameras[c];
        let Some(data) = &images[c] else { continue };
        let image = data
            .to_rgb()
            .with_context(|| format!("camera `{}`", camera.name))?;
        let project = |p: &Point3<f32>| {
            camera
                .project(&p.cast::<f64>())
                .map(|q| (q.x as f32, q.y as f32))
        };
        let pairs: Vec<((f32, f32), (f32, f32))> = rows
            .iter()
            .filter_map(|&r| Some((project(&truth[r])?, project(&mesh.vertices[r])?)))
            .collect();
        if pairs.is_empty() {
            continue;
        }
        let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        for ((tx, ty), (ox, oy)) in &pairs {
            x0 = x0.min(*tx).min(*ox);
            y0 = y0.min(*ty).min(*oy);
            x1 = x1.max(*tx).max(*ox);
            y1 = y1.max(*ty).max(*oy);
        }
        let margin = 0.15 * (x1 - x0).max(y1 - y0);
        let (w, h) = image.dimensions();
        let left = (x0 - margin).clamp(0.0, w as f32 - 1.0) as u32;
        let top = (y0 - margin).clamp(0.0, h as f32 - 1.0) as u32;
        let right = ((x1 + margin).ceil() as u32).clamp(left + 1, w);
        let bottom = ((y1 + margin).ceil() as u32).clamp(top + 1, h);
        let crop =
            image::imageops::crop_imm(&image, left, top, right - left, bottom - top).to_image();
        const SCALE: f32 = 2.0;
        let mut panel = image::imageops::resize(
            &crop,
            crop.width() * SCALE as u32,
            crop.height() * SCALE as u32,
            image::imageops::FilterType::Triangle,
        );
        let at = |(x, y): (f32, f32)| ((x - left as f32) * SCALE, (y - top as f32) * SCALE);
        for (t, o) in &pairs {
            draw_line(&mut panel, at(*t), at(*o), [255, 220, 0]);
        }
        for (t, o) in &pairs {
            dot(&mut panel, at(*t), [0, 200, 0]);
            dot(&mut panel, at(*o), [230, 0, 0]);
        }
        panels.push(panel);
    }
    if panels.is_empty() {
        bail!(
            "{}: set {} has no view to draw on",
            recording.path(),
            mesh.index
        );
    }
    let height = panels.iter().map(|p| p.height()).max().unwrap_or(1);
    let width = panels.iter().map(|p| p.width()).sum();
    let mut sheet = RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    let mut x = 0;
    for panel in &panels {
        image::imageops::replace(&mut sheet, panel, x, 0);
        x += panel.width() as i64;
    }
    Ok(sheet)
}

/// A 5×5 dot.
fn dot(image: &mut RgbImage, (x, y): (f32, f32), colour: [u8; 3]) {
    let (w, h) = image.dimensions();
    for dy in -2..=2 {
        for dx in -2..=2 {
            let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
            if px >= 0 && py >= 0 && (px as u32) < w && (py as u32) < h {
                image.put_pixel(px as u32, py as u32, image::Rgb(colour));
            }
        }
    }
}
