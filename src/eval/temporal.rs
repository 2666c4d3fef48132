//! Temporal stability on synthetic 30 fps sequences with ground truth: a
//! held-out subject performs (speech, blinks, gaze, head motion), and holds
//! a still pose under changing sensor noise; every frame is reconstructed,
//! then compared frame by frame, after the One-Euro filter and after the
//! non-causal smoother, per region (lips, jaw/chin, eyes, rest). Each predicted frame is
//! first rigidly aligned to its true frame (Kabsch), so the figures measure
//! shape, not pose.

use std::fmt::Write as _;

use anyhow::{Context, Result};
use candle_core::Device;
use nalgebra::Point3;

use crate::mesh::rigid::rigid_pose;
use crate::model::bundle::ModelBundle;
use crate::model::config::TrackingSettings;
use crate::model::preprocess::network_views;
use crate::model::tensor_points;
use crate::model::tofu::Reconstruction;
use crate::model::tofu::Tofu;
use crate::report::RunInfo;
use crate::rig::Rig;
use crate::synth::sequence::{PerformanceSpec, performance};
use crate::synth::{Exposure, FaceModel, FaceParams, Lighting, Subject, render_frame};
use crate::temporal::{MeshFilterSettings, OneEuroMeshFilter, OneEuroSettings, smooth_sequence};
use crate::tracking::{FrameMode, Tracker, TrackingCounts};

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct TemporalEvalSettings {
    /// Frames of the performance.
    pub frames: usize,
    /// Frames of the held pose.
    pub hold_frames: usize,
    /// Frames per second.
    pub fps: f64,
    /// Subject seed (held out: 1 … [`super::EVAL_SUBJECTS`]).
    pub subject_seed: u64,
    /// Seed of the performance and the noise.
    pub seed: u64,
    /// One-Euro settings to compare.
    pub one_euro: Vec<MeshFilterSettings>,
    /// Smoother (radius, σ) in frames to compare.
    pub smoothers: Vec<(usize, f32)>,
    /// Tracking settings to compare (each run on the same frames).
    pub tracking: Vec<TrackingSettings>,
}

/// Regions of the face the figures are split by.
use super::{FACE_REGIONS as REGIONS, face_regions};

/// Figures of one method in one region.
#[derive(Debug, Clone)]
pub struct TemporalRow {
    /// "frame by frame", "One-Euro …", "smoother …".
    pub method: String,
    /// Region.
    pub region: &'static str,
    /// Mean vertex distance after rigid alignment per frame, mm.
    pub v2v_mm: f64,
    /// Mean vertex distance in the world (no alignment: the head pose
    /// counts), mm.
    pub world_v2v_mm: f64,
    /// Mean |velocity − true velocity|, mm/frame.
    pub velocity_error: f64,
    /// Mean |acceleration − true acceleration|, mm/frame².
    pub acceleration_error: f64,
    /// RMS of the second difference of the output, mm/frame².
    pub rms_second_difference: f64,
    /// Mean over vertices of the standard deviation over the held pose, mm.
    pub jitter_mm: f64,
    /// A filter applied to the true sequence: its mean distance from the
    /// truth, mm (what the filter alone costs on real motion); `None` for
    /// tracking, which needs images.
    pub true_motion_error_mm: Option<f64>,
    /// A filter: the delay that best aligns it, applied to the true
    /// sequence, with the truth; tracking: the delay that best aligns its
    /// output with frame by frame, ms.
    pub lag_ms: f64,
}

/// The evaluated sequences, reconstructed once; methods are applied after.
pub struct Sequences {
    /// Performance: predicted and true frames, metres.
    pub performance: Sequence,
    /// Held pose: predicted and true frames, metres.
    pub hold: Sequence,
    /// Region of each output vertex (index into [`REGIONS`]).
    pub regions: Vec<usize>,
    /// Mean model time per frame reconstructed in full, s.
    pub full_seconds_per_frame: f64,
    /// Mean confidence of the first refined level over full frames.
    pub full_confidence: Confidence,
    /// The same frames tracked, one run per setting.
    pub tracked: Vec<TrackedRun>,
}

/// The performance and the held pose reconstructed in tracking mode.
pub struct TrackedRun {
    /// How.
    pub settings: TrackingSettings,
    /// Performance frames, metres.
    pub performance: Vec<Vec<Point3<f32>>>,
    /// Held-pose frames, metres.
    pub hold: Vec<Vec<Point3<f32>>>,
    /// Mean model time per frame (tracked or not), s.
    pub seconds_per_frame: f64,
    /// Frames per mode, both sequences.
    pub counts: TrackingCounts,
    /// Mean confidence of the first refined level over tracked frames.
    pub tracked_confidence: Confidence,
}

/// Mean soft-argmax spread and shift of a level over frames, mm, and the
/// finished surface's median sweep minimum depth.
#[derive(Debug, Clone, Copy, Default)]
pub struct Confidence {
    /// Spread, mm.
    pub spread_mm: f64,
    /// Shift, mm.
    pub shift_mm: f64,
    /// View disagreement at the refined points.
    pub disagreement: f64,
    /// Frames with a refined level.
    pub frames: usize,
    /// Median sweep minimum depth of the finished surface.
    pub median_depth: f64,
    /// Frames whose surface steps read the depths.
    pub surfaces: usize,
}

impl Confidence {
    fn add(&mut self, reconstruction: &Reconstruction, mm_per_unit: f64) {
        if let Some(first) = reconstruction.refined.first() {
            let n = self.frames as f64;
            self.spread_mm = (self.spread_mm * n + first.spread as f64 * mm_per_unit) / (n + 1.0);
            self.shift_mm = (self.shift_mm * n + first.shift as f64 * mm_per_unit) / (n + 1.0);
            self.disagreement = (self.disagreement * n + first.disagreement as f64) / (n + 1.0);
            self.frames += 1;
        }
        if let Some(surface) = reconstruction.surface {
            let n = self.surfaces as f64;
            self.median_depth = (self.median_depth * n + surface.median_depth as f64) / (n + 1.0);
            self.surfaces += 1;
        }
    }

    /// `spread / shift (mm), disagreement | median depth`, `—` for what no
    /// frame had.
    fn cells(&self) -> String {
        let level = match self.frames {
            0 => "—".to_owned(),
            _ => format!(
                "{:.2} / {:.2}, {:.4}",
                self.spread_mm, self.shift_mm, self.disagreement
            ),
        };
        let depth = match self.surfaces {
            0 => "—".to_owned(),
            _ => format!("{:.3}", self.median_depth),
        };
        format!("{level} | {depth}")
    }
}

/// Name of a tracking run in the report.
pub fn tracking_name(settings: &TrackingSettings) -> String {
    let keyframes = match settings.keyframe_every {
        0 => "no keyframes".to_string(),
        n => format!("keyframe every {n}"),
    };
    match settings.refined_levels {
        0 => format!("tracking (no refined level, {keyframes})"),
        1 => format!("tracking (1 refined level, {keyframes})"),
        n => format!("tracking ({n} refined levels, {keyframes})"),
    }
}

/// Renders and reconstructs the performance and the held pose, frame by
/// frame and with each tracking setting.
pub fn reconstruct_sequences(
    model: &FaceModel,
    rig: &Rig,
    bundle: &ModelBundle,
    settings: &TemporalEvalSettings,
) -> Result<Sequences> {
    let device = Device::Cpu;
    let config = &bundle.config;
    let tofu = Tofu::for_rig(bundle, rig, &device)?;
    let ids = bundle.hierarchy.levels[0]
        .template_ids
        .as_ref()
        .context("the bundle's finest level has no template indices: no ground truth to compare")?;
    let subject = Subject::sample(model, settings.subject_seed);
    let spec = PerformanceSpec {
        fps: settings.fps,
        frames: settings.frames,
        seed: settings.seed,
    };
    let acting = performance(model, &subject, &spec);
    let held = vec![acting[0].clone(); settings.hold_frames];
    let cameras = &rig.cameras;
    let metres = config.metres_per_unit as f32;
    let mm_per_unit = config.metres_per_unit * 1e3;
    let to_metres = |points: &candle_core::Tensor| -> Result<Vec<Point3<f32>>> {
        Ok(tensor_points(points)?
            .into_iter()
            .map(|q| q * metres)
            .collect())
    };
    let mut full_seconds = 0.0;
    let mut full_confidence = Confidence::default();
    let mut tracked: Vec<TrackedRun> = settings
        .tracking
        .iter()
        .map(|&s| TrackedRun {
            settings: s,
            performance: Vec::new(),
            hold: Vec::new(),
            seconds_per_frame: 0.0,
            counts: TrackingCounts::default(),
            tracked_confidence: Confidence::default(),
        })
        .collect();
    let mut run = |params: &[FaceParams], offset: u64, hold: bool| -> Result<Sequence> {
        let mut predicted = Vec::new();
        let mut truth = Vec::new();
        let mut trackers: Vec<Tracker> =
            settings.tracking.iter().map(|&s| Tracker::new(s)).collect();
        for (frame, p) in params.iter().enumerate() {
            let exposures: Vec<Exposure> = (0..cameras.len() as u64)
                .map(|c| Exposure::for_frame(settings.seed, offset + frame as u64, c))
                .collect();
            let (vertices, views) = render_frame(
                model,
                &subject.appearance,
                p,
                cameras,
                &Lighting::default(),
                &exposures,
            );
            let images: Vec<_> = views.iter().map(|v| &v.image).collect();
            let camera_refs: Vec<_> = cameras.iter().collect();
            let (inputs, projections) = network_views(
                &images,
                &camera_refs,
                config,
                &rig.capture_volume.centre_in_world(),
                &device,
            )?;
            let started = std::time::Instant::now();
            let full = tofu.reconstruct(&inputs, &projections)?;
            full_seconds += started.elapsed().as_secs_f64();
            full_confidence.add(&full, mm_per_unit);
            predicted.push(to_metres(&full.levels[0])?);
            truth.push(ids.iter().map(|&t| vertices[t as usize]).collect());
            let capture_s = frame as f64 / settings.fps;
            for (tracker, out) in trackers.iter_mut().zip(tracked.iter_mut()) {
                let started = std::time::Instant::now();
                let (result, mode) =
                    tracker.reconstruct(&tofu, &inputs, &projections, capture_s)?;
                out.seconds_per_frame += started.elapsed().as_secs_f64();
                if mode == FrameMode::Tracked {
                    out.tracked_confidence.add(&result, mm_per_unit);
                }
                let points = to_metres(&result.levels[0])?;
                if hold {
                    out.hold.push(points);
                } else {
                    out.performance.push(points);
                }
            }
        }
        for (tracker, out) in trackers.iter().zip(tracked.iter_mut()) {
            let c = tracker.counts();
            let total = &mut out.counts;
            total.tracked += c.tracked;
            total.first += c.first;
            total.cut += c.cut;
            total.keyframe += c.keyframe;
            total.low_confidence += c.low_confidence;
        }
        Ok((predicted, truth))
    };
    let performance = run(&acting, 0, false)?;
    let hold = run(&held, 1 << 20, true)?;
    let frames = (settings.frames + settings.hold_frames).max(1) as f64;
    for out in &mut tracked {
        out.seconds_per_frame /= frames;
    }
    Ok(Sequences {
        performance,
        hold,
        regions: face_regions(model, ids),
        full_seconds_per_frame: full_seconds / frames,
        full_confidence,
        tracked,
    })
}

/// Predicted and true frames, metres.
pub type Sequence = (Vec<Vec<Point3<f32>>>, Vec<Vec<Point3<f32>>>);

/// Each frame of `predicted` rigidly aligned to the same frame of `truth`.
fn aligned(predicted: &[Vec<Point3<f32>>], truth: &[Vec<Point3<f32>>]) -> Vec<Vec<Point3<f32>>> {
    predicted
        .iter()
        .zip(truth)
        .map(|(p, t)| {
            let pose = rigid_pose(p, t);
            p.iter()
                .map(|v| pose.rotation * v + pose.translation)
                .collect()
        })
        .collect()
}

/// The methods compared: name and what it does to a sequence.
type Method = (
    String,
    Box<dyn Fn(&[Vec<Point3<f32>>]) -> Vec<Vec<Point3<f32>>>>,
);

fn methods(settings: &TemporalEvalSettings) -> Vec<Method> {
    let dt = (1.0 / settings.fps) as f32;
    let mut out: Vec<Method> = vec![(
        "frame by frame".into(),
        Box::new(|f: &[Vec<Point3<f32>>]| f.to_vec()),
    )];
    for &s in &settings.one_euro {
        out.push((
            format!(
                "One-Euro (shape {} Hz, β {}; pose {} Hz, β {})",
                s.shape.min_cutoff_hz, s.shape.beta, s.pose.min_cutoff_hz, s.pose.beta
            ),
            Box::new(move |frames: &[Vec<Point3<f32>>]| {
                let mut filter = OneEuroMeshFilter::new(s);
                frames.iter().map(|f| filter.filter(f, dt)).collect()
            }),
        ));
    }
    for &(radius, sigma) in &settings.smoothers {
        out.push((
            format!("smoother (±{radius} frames, σ {sigma})"),
            Box::new(move |frames: &[Vec<Point3<f32>>]| smooth_sequence(frames, radius, sigma)),
        ));
    }
    out
}

/// Every method's figures per region: frame by frame and the filters, then
/// each tracking run, raw and through the default One-Euro filter.
pub fn evaluate_temporal(
    sequences: &Sequences,
    settings: &TemporalEvalSettings,
) -> Vec<TemporalRow> {
    let (predicted, truth) = &sequences.performance;
    let (held, held_truth) = &sequences.hold;
    let fps = settings.fps;
    let mut rows = Vec::new();
    for (name, apply) in methods(settings) {
        let on_truth = apply(truth);
        let output = apply(predicted);
        let measured = Measured {
            output: aligned(&output, truth),
            world: output,
            held: aligned(&apply(held), held_truth),
            on_truth: Some(&on_truth),
            lag_ms: lag_frames(&on_truth, truth) * 1000.0 / fps,
        };
        rows.extend(measured.rows(&name, truth, &sequences.regions));
    }
    let dt = (1.0 / fps) as f32;
    for run in &sequences.tracked {
        let filtered = |frames: &[Vec<Point3<f32>>]| -> Vec<Vec<Point3<f32>>> {
            let mut filter = OneEuroMeshFilter::new(MeshFilterSettings::default());
            frames.iter().map(|f| filter.filter(f, dt)).collect()
        };
        let name = tracking_name(&run.settings);
        for (name, performance, hold) in [
            (name.clone(), run.performance.clone(), run.hold.clone()),
            (
                format!("{name} + One-Euro (default)"),
                filtered(&run.performance),
                filtered(&run.hold),
            ),
        ] {
            let measured = Measured {
                lag_ms: lag_frames(&performance, predicted) * 1000.0 / fps,
                output: aligned(&performance, truth),
                world: performance,
                held: aligned(&hold, held_truth),
                on_truth: None,
            };
            rows.extend(measured.rows(&name, truth, &sequences.regions));
        }
    }
    rows
}

/// One method's outputs, aligned to the truth.
struct Measured<'a> {
    output: Vec<Vec<Point3<f32>>>,
    /// The output as it came, in the world.
    world: Vec<Vec<Point3<f32>>>,
    held: Vec<Vec<Point3<f32>>>,
    /// The method applied to the truth, for a filter.
    on_truth: Option<&'a Vec<Vec<Point3<f32>>>>,
    lag_ms: f64,
}

impl Measured<'_> {
    fn rows(
        &self,
        method: &str,
        truth: &[Vec<Point3<f32>>],
        regions: &[usize],
    ) -> Vec<TemporalRow> {
        let out = &self.output;
        REGIONS
            .iter()
            .enumerate()
            .map(|(r, region)| {
                let vertices: Vec<usize> =
                    (0..regions.len()).filter(|&v| regions[v] == r).collect();
                TemporalRow {
                    method: method.to_string(),
                    region,
                    v2v_mm: mean_over(&vertices, 0..out.len(), |v, t| {
                        (out[t][v] - truth[t][v]).norm()
                    }),
                    world_v2v_mm: mean_over(&vertices, 0..out.len(), |v, t| {
                        (self.world[t][v] - truth[t][v]).norm()
                    }),
                    velocity_error: mean_over(&vertices, 1..out.len(), |v, t| {
                        ((out[t][v] - out[t - 1][v]) - (truth[t][v] - truth[t - 1][v])).norm()
                    }),
                    acceleration_error: mean_over(
                        &vertices,
                        1..out.len().saturating_sub(1),
                        |v, t| (second(out, v, t) - second(truth, v, t)).norm(),
                    ),
                    rms_second_difference: mean_over(
                        &vertices,
                        1..out.len().saturating_sub(1),
                        |v, t| second(out, v, t).norm_squared(),
                    )
                    .sqrt()
                        * 1e3f64.sqrt(),
                    jitter_mm: jitter_mm(&self.held, &vertices),
                    true_motion_error_mm: self.on_truth.map(|on_truth| {
                        mean_over(&vertices, 0..on_truth.len(), |v, t| {
                            (on_truth[t][v] - truth[t][v]).norm()
                        })
                    }),
                    lag_ms: self.lag_ms,
                }
            })
            .collect()
    }
}

fn second(frames: &[Vec<Point3<f32>>], v: usize, t: usize) -> nalgebra::Vector3<f32> {
    frames[t + 1][v].coords - 2.0 * frames[t][v].coords + frames[t - 1][v].coords
}

/// Mean of `f(vertex, frame)` (metres) over vertices and frames, in mm.
fn mean_over(
    vertices: &[usize],
    frames: std::ops::Range<usize>,
    f: impl Fn(usize, usize) -> f32,
) -> f64 {
    let mut sum = 0.0;
    let mut n = 0usize;
    for t in frames {
        for &v in vertices {
            sum += f(v, t) as f64;
            n += 1;
        }
    }
    1000.0 * sum / n.max(1) as f64
}

/// Mean over vertices of the RMS distance to their mean position, mm.
fn jitter_mm(frames: &[Vec<Point3<f32>>], vertices: &[usize]) -> f64 {
    let n = frames.len().max(1) as f32;
    let total: f64 = vertices
        .iter()
        .map(|&v| {
            let mean = frames
                .iter()
                .fold(nalgebra::Vector3::zeros(), |s, f| s + f[v].coords)
                / n;
            let variance = frames
                .iter()
                .map(|f| (f[v].coords - mean).norm_squared())
                .sum::<f32>()
                / n;
            variance.sqrt() as f64
        })
        .sum();
    1000.0 * total / vertices.len().max(1) as f64
}

/// The delay (frames, sub-frame by a parabola through the best three) that
/// best aligns `output` with `reference`.
fn lag_frames(output: &[Vec<Point3<f32>>], reference: &[Vec<Point3<f32>>]) -> f64 {
    let cost = |d: usize| -> f64 {
        let mut sum = 0.0;
        let mut n = 0usize;
        for t in (d + 4)..output.len().saturating_sub(4) {
            for (a, b) in output[t].iter().zip(&reference[t - d]) {
                sum += (a - b).norm_squared() as f64;
                n += 1;
            }
        }
        sum / n.max(1) as f64
    };
    let costs: Vec<f64> = (0..6).map(cost).collect();
    let best = (0..costs.len())
        .min_by(|&a, &b| costs[a].total_cmp(&costs[b]))
        .unwrap_or(0);
    if best == 0 || best + 1 >= costs.len() {
        return best as f64;
    }
    let (l, c, r) = (costs[best - 1], costs[best], costs[best + 1]);
    let curvature = l - 2.0 * c + r;
    if curvature <= 0.0 {
        best as f64
    } else {
        best as f64 + 0.5 * (l - r) / curvature
    }
}

/// Model time per frame and frames per mode of each tracking run, against
/// reconstructing every frame in full.
pub fn speed_markdown(sequences: &Sequences) -> String {
    let full = sequences.full_seconds_per_frame;
    let c = sequences.full_confidence;
    let mut out = format!(
        "| mode | model time per frame (s) | speed-up | tracked frames | whole network: first / cut / keyframe / unsure | first refined level: spread / shift (mm), view disagreement | sweep median minimum depth |\n|---|---|---|---|---|---|---|\n| frame by frame | {full:.3} | 1.00× | — | all | {} |\n",
        c.cells()
    );
    for run in &sequences.tracked {
        let k = run.counts;
        let t = run.tracked_confidence;
        let _ = writeln!(
            out,
            "| {} | {:.3} | {:.2}× | {} | {} / {} / {} / {} | {} |",
            tracking_name(&run.settings),
            run.seconds_per_frame,
            full / run.seconds_per_frame.max(1e-9),
            k.tracked,
            k.first,
            k.cut,
            k.keyframe,
            k.low_confidence,
            t.cells()
        );
    }
    out
}

/// The report table.
pub fn markdown(rows: &[TemporalRow]) -> String {
    let mut out = String::from(
        "| method | region | v2v (mm) | world v2v (mm) | velocity error (mm/frame) | acceleration error (mm/frame²) | RMS 2nd difference (mm/frame²) | still jitter (mm) | on true motion: error (mm) | lag (ms) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let _ = writeln!(
            out,
            "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {} | {:.0} |",
            r.method,
            r.region,
            r.v2v_mm,
            r.world_v2v_mm,
            r.velocity_error,
            r.acceleration_error,
            r.rms_second_difference,
            r.jitter_mm,
            r.true_motion_error_mm
                .map_or("—".to_string(), |e| format!("{e:.2}")),
            r.lag_ms
        );
    }
    out
}

/// Trajectories of one vertex per region (the one whose true position moves
/// most, along its most-moving axis) over the performance, after rigid
/// alignment: truth in black, frame by frame in red, then the methods named
/// in `chosen` (blue, green). Panels stacked top to bottom as in [`REGIONS`].
pub fn plot_trajectories(
    sequences: &Sequences,
    settings: &TemporalEvalSettings,
    chosen: &[String],
) -> image::RgbImage {
    const W: u32 = 900;
    const H: u32 = 260;
    let (predicted, truth) = &sequences.performance;
    let mut curves: Vec<Vec<Vec<Point3<f32>>>> = vec![truth.clone()];
    for (name, apply) in methods(settings) {
        if name == "frame by frame" || chosen.contains(&name) {
            curves.push(aligned(&apply(predicted), truth));
        }
    }
    let colours = [[0u8, 0, 0], [220, 40, 40], [40, 80, 220], [30, 160, 60]];
    let mut image =
        image::RgbImage::from_pixel(W, H * REGIONS.len() as u32, image::Rgb([255, 255, 255]));
    for r in 0..REGIONS.len() {
        let range = |v: usize, k: usize| {
            let values = truth.iter().map(|f| f[v][k]);
            values.clone().fold(f32::MIN, f32::max) - values.fold(f32::MAX, f32::min)
        };
        let Some((vertex, axis)) = (0..sequences.regions.len())
            .filter(|&v| sequences.regions[v] == r)
            .flat_map(|v| (0..3).map(move |k| (v, k)))
            .max_by(|a, b| range(a.0, a.1).total_cmp(&range(b.0, b.1)))
        else {
            continue;
        };
        let series: Vec<Vec<f32>> = curves
            .iter()
            .map(|c| c.iter().map(|f| f[vertex][axis]).collect())
            .collect();
        let lo = series.iter().flatten().copied().fold(f32::MAX, f32::min);
        let hi = series.iter().flatten().copied().fold(f32::MIN, f32::max);
        let top = r as u32 * H;
        let to_pixel = |t: usize, value: f32| {
            let x = 10.0 + t as f32 / (truth.len().max(2) - 1) as f32 * (W - 20) as f32;
            let y = top as f32 + 10.0 + (hi - value) / (hi - lo).max(1e-6) * (H - 20) as f32;
            (x, y)
        };
        for x in 0..W {
            image.put_pixel(x, top, image::Rgb([160, 160, 160]));
        }
        for (s, values) in series.iter().enumerate() {
            for t in 1..values.len() {
                let (a, b) = (to_pixel(t - 1, values[t - 1]), to_pixel(t, values[t]));
                super::plot::draw_line(&mut image, a, b, colours[s.min(3)]);
            }
        }
    }
    image
}

impl TemporalEvalSettings {
    /// The comparison `tofu eval-temporal` makes on `rig`: One-Euro settings
    /// over a grid of cut-offs and β, three smoother widths, and the
    /// model's own tracking settings beside variants of them.
    pub fn standard(
        rig: &Rig,
        frames: usize,
        hold_frames: usize,
        subject_seed: u64,
        seed: u64,
        own_tracking: TrackingSettings,
        surface_tracking: bool,
    ) -> TemporalEvalSettings {
        let one = |min_cutoff_hz, beta| OneEuroSettings {
            min_cutoff_hz,
            beta,
            derivative_cutoff_hz: 1.0,
        };
        let mut one_euro = Vec::new();
        for pose in [one(4.0, 80.0), one(8.0, 80.0)] {
            for min_cutoff_hz in [0.5, 1.0, 2.0, 4.0] {
                for beta in [0.0, 5.0, 20.0] {
                    one_euro.push(MeshFilterSettings {
                        shape: one(min_cutoff_hz, beta),
                        pose,
                    });
                }
            }
        }
        TemporalEvalSettings {
            frames: frames.max(4),
            hold_frames: hold_frames.max(2),
            fps: rig.fps,
            subject_seed,
            seed,
            one_euro,
            smoothers: vec![(2, 1.0), (4, 2.0), (6, 3.0)],
            tracking: tracking_variants(own_tracking, surface_tracking),
        }
    }
}

/// The tracking settings compared: the model's own and variants of it
/// (refined levels, keyframe interval; no refined level where
/// `surface_tracking`, a model whose surface steps can judge a set), in one
/// order whatever the model's own are.
pub fn tracking_variants(own: TrackingSettings, surface_tracking: bool) -> Vec<TrackingSettings> {
    let mut variants = vec![own];
    let surface_only: &[(usize, u32)] = match surface_tracking {
        true => &[(0, 0), (0, 10)],
        false => &[],
    };
    let with_levels = [(1, 0), (1, 2), (1, 3), (1, 5), (1, 10), (2, 10)];
    for &(refined_levels, keyframe_every) in surface_only.iter().chain(&with_levels) {
        let variant = TrackingSettings {
            refined_levels,
            keyframe_every,
            ..own
        };
        if !variants.contains(&variant) {
            variants.push(variant);
        }
    }
    variants.sort_by_key(|v| (v.refined_levels, v.keyframe_every));
    variants
}

/// A filter may move the true motion by at most this much (mean, mm) to be
/// chosen: smoothing must not cost fast motion.
const MAX_TRUE_MOTION_ERROR_MM: f64 = 1.0;

/// A chosen method may be this much worse than frame by frame in v2v.
const V2V_TOLERANCE: f64 = 0.05;

/// Means over regions of one method's figures.
#[derive(Debug, Clone)]
struct MethodMeans {
    name: String,
    v2v: f64,
    world_v2v: f64,
    acceleration: f64,
    on_truth: f64,
    lag_ms: f64,
}

/// What the evaluation chose and its markdown report.
#[derive(Debug, Clone)]
pub struct TemporalReport {
    /// The best One-Euro and smoother settings, by name (those that exist).
    pub chosen_filters: Vec<String>,
    /// The markdown report.
    pub text: String,
}

/// Per method, the means over regions: `rows` come as one chunk of
/// [`REGIONS`] per method, frame by frame first.
fn method_means(rows: &[TemporalRow]) -> Vec<MethodMeans> {
    rows.chunks(REGIONS.len())
        .map(|chunk| {
            let n = chunk.len() as f64;
            let mean = |f: fn(&TemporalRow) -> f64| chunk.iter().map(f).sum::<f64>() / n;
            MethodMeans {
                name: chunk[0].method.clone(),
                v2v: mean(|r| r.v2v_mm),
                world_v2v: mean(|r| r.world_v2v_mm),
                acceleration: mean(|r| r.acceleration_error),
                on_truth: mean(|r| r.true_motion_error_mm.unwrap_or(0.0)),
                lag_ms: chunk[0].lag_ms,
            }
        })
        .collect()
}

/// Chooses per filter family the lowest acceleration error among the
/// settings within 5 % of frame-by-frame v2v and 1 mm of the true motion,
/// and the fastest tracking setting within 5 % of frame-by-frame v2v
/// (aligned and in the world); writes the report.
pub fn report(
    sequences: &Sequences,
    settings: &TemporalEvalSettings,
    rows: &[TemporalRow],
    rig: &Rig,
    run: &RunInfo,
) -> TemporalReport {
    let methods = method_means(rows);
    let Some(raw) = methods.first().cloned() else {
        return TemporalReport {
            chosen_filters: Vec::new(),
            text: "No methods were measured.\n".into(),
        };
    };
    let within = |m: &MethodMeans| m.v2v <= (1.0 + V2V_TOLERANCE) * raw.v2v;
    let best = |prefix: &str| {
        methods
            .iter()
            .filter(|m| {
                m.name.starts_with(prefix) && within(m) && m.on_truth <= MAX_TRUE_MOTION_ERROR_MM
            })
            .min_by(|a, b| a.acceleration.total_cmp(&b.acceleration))
    };
    let describe = |prefix: &str| match best(prefix) {
        Some(m) => format!(
            "{}: acceleration error {:.0} % of frame by frame, v2v {:+.1} %, {:.2} mm from the true motion when applied to it",
            m.name,
            100.0 * m.acceleration / raw.acceleration,
            100.0 * (m.v2v / raw.v2v - 1.0),
            m.on_truth
        ),
        None => format!(
            "no {prefix} setting within 5 % of frame-by-frame v2v and {MAX_TRUE_MOTION_ERROR_MM} mm of the true motion"
        ),
    };
    let chosen_filters = ["One-Euro", "smoother"]
        .iter()
        .filter_map(|p| best(p).map(|m| m.name.clone()))
        .collect();
    let tracking_runs: Vec<(String, &MethodMeans, f64)> = sequences
        .tracked
        .iter()
        .filter_map(|run| {
            let name = tracking_name(&run.settings);
            let m = methods.iter().find(|m| m.name == name)?;
            let speed_up = sequences.full_seconds_per_frame / run.seconds_per_frame.max(1e-9);
            Some((name, m, speed_up))
        })
        .collect();
    let mut tracking_summary: String = tracking_runs
        .iter()
        .map(|(name, m, speed_up)| {
            format!(
                "- {name}: v2v {:+.1} % and world v2v {:+.1} % against frame by frame, acceleration error {:.0} % of it, {:.0} ms behind it, {speed_up:.2}× faster\n",
                100.0 * (m.v2v / raw.v2v - 1.0),
                100.0 * (m.world_v2v / raw.world_v2v - 1.0),
                100.0 * m.acceleration / raw.acceleration,
                m.lag_ms
            )
        })
        .collect();
    let chosen = tracking_runs
        .iter()
        .filter(|(_, m, _)| within(m) && m.world_v2v <= (1.0 + V2V_TOLERANCE) * raw.world_v2v)
        .max_by(|a, b| a.2.total_cmp(&b.2));
    tracking_summary.push_str(&match chosen {
        Some((name, _, speed_up)) => format!(
            "\nChosen tracking setting (the fastest within 5 % of frame-by-frame v2v, aligned and in the world): {name}, {speed_up:.2}× faster.\n"
        ),
        None => "\nNo tracking setting stays within 5 % of frame-by-frame v2v (aligned and in the world).\n".to_string(),
    });
    let text = format!(
        "# Temporal evaluation of {}\n\nCommand: `{}`\n\nSynthetic sequence on rig {} ({} cameras, {} fps): held-out subject {}, a {}-frame performance (speech, blinks, gaze, head motion; seed {}) and a {}-frame still pose under fresh sensor noise per frame. Every frame reconstructed independently, then each method applied; every output frame rigidly aligned to its true frame before measuring. Regions: {}. On true motion: each method applied to the true sequence itself, its mean distance from the truth and the delay that best aligns it with the truth (what the filter alone costs on this motion). Means over regions, frame by frame: v2v {:.2} mm, acceleration error {:.2} mm/frame². Choice per family: the lowest acceleration error (mean over regions) among the settings within 5 % of frame-by-frame v2v and at most 1 mm (mean) from the true motion when applied to it.\n\nBest One-Euro: {}.\n\nBest smoother: {}.\n\nTracking (the same rendered frames; each run starts with the whole network; lag: against frame by frame; capture time and model time measured on this machine, rendering excluded):\n\n{}\n{}\n{}",
        run.model,
        run.command,
        run.rig,
        rig.cameras.len(),
        rig.fps,
        settings.subject_seed,
        settings.frames,
        settings.seed,
        settings.hold_frames,
        super::FACE_REGIONS_RULE,
        raw.v2v,
        raw.acceleration,
        describe("One-Euro"),
        describe("smoother"),
        tracking_summary,
        speed_markdown(sequences),
        markdown(rows)
    );
    TemporalReport {
        chosen_filters,
        text,
    }
}
