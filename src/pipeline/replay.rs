//! `tofu replay`: a recording through the synchronizer, the model and the
//! sinks. Three stages run concurrently over bounded channels: a reader
//! (messages → synchronizer → decoded, resized network inputs), inference
//! (the model, multi-threaded inside), and sinks (rerun, OBJ, USD). Decode
//! of set t+1 overlaps inference of t; a slow sink back-pressures inference.
//! Every frame set is accounted for: reconstructed, skipped by the
//! synchronizer, or failed, each with its reason.

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use crossbeam_channel::bounded;
use nalgebra::Point3;
use serde::Serialize;

use crate::export::{ExportTopology, UsdPointCache, write_obj_frame};
use crate::frame::ImageData;
use crate::mesh::vertex_normals;
use crate::model::bundle::ModelBundle;
use crate::model::preprocess::network_views;
use crate::model::tofu::Tofu;
use crate::recording::{RecordedMessage, Recording, RecordingReadError, TimeRange};
use crate::rig::{Distortion, Rig};
use crate::sync::{FrameSet, SkippedSet, SyncConfig, SyncEvent, SyncReport, Synchronizer};
use crate::temporal::{MeshFilterSettings, OneEuroMeshFilter};
use crate::texture::{TextureSettings, View, bake};
use crate::viz::{LoggedSet, RerunLog, RerunTarget};

/// What to replay and where the results go.
#[derive(Debug, Clone, Default)]
pub struct ReplaySettings {
    /// Part of the recording read.
    pub range: TimeRange,
    /// Stop after this many emitted frame sets.
    pub max_sets: Option<u64>,
    /// Reconstruct only complete sets (else sets with the rig's minimum views).
    pub complete_only: bool,
    /// rerun output, if any.
    pub rerun: Option<RerunTarget>,
    /// Log the camera images to rerun (JPEG).
    pub log_images: bool,
    /// Log the coarser levels to rerun.
    pub log_levels: bool,
    /// Folder for an OBJ per frame set.
    pub obj_dir: Option<PathBuf>,
    /// USD ASCII point cache to write.
    pub usd: Option<PathBuf>,
    /// Frame sets buffered between stages.
    pub queue: usize,
    /// Per-frame textures, if any.
    pub texture: Option<TextureOutput>,
    /// Causal temporal filter of the finest mesh before every sink, if any.
    pub filter: Option<MeshFilterSettings>,
}

/// Where and how per-frame textures are baked.
#[derive(Debug, Clone)]
pub struct TextureOutput {
    /// Folder of `frame_NNNNNN_albedo.png` (and `_geometry.exr`).
    pub dir: PathBuf,
    /// Bake settings.
    pub settings: TextureSettings,
    /// Also write the geometry map (world position per texel, OpenEXR).
    pub geometry_map: bool,
}

/// Latency percentiles of one stage, ms.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Latency {
    /// Median.
    pub p50_ms: f64,
    /// 95th percentile.
    pub p95_ms: f64,
}

impl Latency {
    fn of(mut ms: Vec<f64>) -> Option<Latency> {
        if ms.is_empty() {
            return None;
        }
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
        Some(Latency {
            p50_ms: at(0.5),
            p95_ms: at(0.95),
        })
    }
}

/// A frame set that was emitted but not reconstructed.
#[derive(Debug, Clone, Serialize)]
pub struct FailedSet {
    /// Frame-set index.
    pub index: u64,
    /// Exposure time of its first frame, ns.
    pub reference_ns: u64,
    /// Why.
    pub reason: String,
}

/// A set the synchronizer closed without emitting.
#[derive(Debug, Clone, Serialize)]
pub struct SkippedEntry {
    /// Exposure time of its first frame, ns.
    pub reference_ns: u64,
    /// Trigger, if any.
    pub trigger: Option<u64>,
    /// Cameras present.
    pub cameras: Vec<usize>,
    /// Why.
    pub reason: String,
}

/// Everything a replay did, machine-readable.
#[derive(Debug, Clone, Serialize)]
pub struct ReplaySummary {
    /// Recording path.
    pub recording: String,
    /// Frames read per camera (rig order).
    pub frames_per_camera: Vec<u64>,
    /// Frame sets emitted by the synchronizer.
    pub sets_emitted: u64,
    /// Frame sets reconstructed.
    pub sets_reconstructed: u64,
    /// Emitted sets not reconstructed.
    pub failed: Vec<FailedSet>,
    /// Sets the synchronizer skipped.
    pub skipped: Vec<SkippedEntry>,
    /// Messages that could not be decoded.
    pub unreadable_messages: Vec<String>,
    /// Reading stopped at `max_sets`.
    pub stopped_at_max_sets: bool,
    /// Wall time, s.
    pub seconds: f64,
    /// Reconstructed sets per second of wall time.
    pub fps: f64,
    /// Decode and network-input preparation per set.
    pub prepare: Option<Latency>,
    /// The model per set.
    pub reconstruct: Option<Latency>,
    /// rerun and exports per set.
    pub sinks: Option<Latency>,
    /// From the set's emission to its sinks being done.
    pub end_to_end: Option<Latency>,
    /// Median over sets with ground truth of the per-set median v2v, mm.
    pub median_v2v_mm: Option<f64>,
    /// Sets that had ground truth.
    pub sets_with_ground_truth: u64,
}

/// A set ready for the model.
struct Prepared {
    index: u64,
    reference_ns: u64,
    emitted: Instant,
    cameras: Vec<usize>,
    jpegs: Vec<(usize, Vec<u8>)>,
    /// Decoded images of `cameras`, kept when textures are baked.
    images: Vec<image::RgbImage>,
    inputs: Tensor,
    projections: Tensor,
    ground_truth: Option<Vec<Point3<f32>>>,
    prepare_ms: f64,
}

/// A reconstructed set on its way to the sinks.
struct Reconstructed {
    prepared: Prepared,
    /// Per level, metres (0 finest).
    levels: Vec<Vec<Point3<f32>>>,
    reconstruct_ms: f64,
}

enum Stage<T> {
    Item(T),
    Failed(FailedSet),
}

/// What the reader stage ends with.
struct ReadOutcome {
    report: SyncReport,
    skipped: Vec<SkippedSet>,
    read_errors: Vec<RecordingReadError>,
    emitted: u64,
    stopped: bool,
}

/// Replays `recording` through `bundle`; `progress` is called per finished set.
pub fn replay(
    recording: &Recording,
    bundle: &ModelBundle,
    settings: &ReplaySettings,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<ReplaySummary> {
    let rig = recording.rig();
    if let Some(camera) = rig
        .cameras
        .iter()
        .find(|c| !matches!(c.distortion, Distortion::None))
    {
        bail!(
            "{}: camera `{}` has lens distortion; replay needs undistorted images (undistortion is not implemented yet)",
            recording.path(),
            camera.name
        );
    }
    let device = Device::Cpu;
    let config = &bundle.config;
    let tofu = Tofu::for_rig(bundle, rig, &device)?;
    let level0 = &bundle.hierarchy.levels[0];
    let topology = ExportTopology {
        triangles: level0.faces.clone(),
        uvs: level0.uvs.clone(),
    };
    let rerun = settings
        .rerun
        .as_ref()
        .map(|target| RerunLog::open(target, rig, &topology.triangles, &topology.uvs))
        .transpose()?;
    for dir in settings
        .obj_dir
        .iter()
        .chain(settings.texture.as_ref().map(|t| &t.dir))
    {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut usd = settings
        .usd
        .as_ref()
        .map(|_| UsdPointCache::new(topology.clone(), rig.fps));
    let mut sync_config = SyncConfig::for_rig(rig);
    sync_config.emit_incomplete = !settings.complete_only;
    let queue = settings.queue.max(1);
    let (to_model, from_reader) = bounded::<Stage<Prepared>>(queue);
    let (to_sinks, from_model) = bounded::<Stage<Reconstructed>>(queue);
    let started = Instant::now();
    let metres_per_unit = config.metres_per_unit as f32;
    let template_ids = level0.template_ids.clone();

    let (outcome, sink_result) = std::thread::scope(|scope| {
        let reader = scope.spawn(|| {
            read_and_prepare(recording, bundle, sync_config, settings, &device, to_model)
        });
        let sinks = scope.spawn(|| -> Result<SinkTotals> {
            let mut totals = SinkTotals::default();
            let mut filter = settings.filter.map(OneEuroMeshFilter::new);
            let mut previous_ns: Option<u64> = None;
            for stage in from_model {
                let done = match stage {
                    Stage::Failed(failed) => {
                        totals.failed.push(failed);
                        continue;
                    }
                    Stage::Item(done) => done,
                };
                let sink_started = Instant::now();
                let capture_ns = done.prepared.reference_ns;
                let dt_s = previous_ns
                    .map(|p| capture_ns.saturating_sub(p) as f32 * 1e-9)
                    .filter(|&dt| dt > 0.0)
                    .unwrap_or(1.0 / rig.fps as f32);
                previous_ns = Some(capture_ns);
                let mut done = done;
                if let Some(filter) = filter.as_mut() {
                    done.levels[0] = filter.filter(&done.levels[0], dt_s);
                }
                let finest = &done.levels[0];
                let truth = done
                    .prepared
                    .ground_truth
                    .as_deref()
                    .and_then(|gt| match_truth(gt, template_ids.as_deref(), finest.len()));
                let median_mm = truth.as_ref().map(|t| median_distance_mm(finest, t));
                if let Some(m) = median_mm {
                    totals.v2v_medians.push(m);
                }
                let texture = match &settings.texture {
                    Some(output) => Some(write_texture(output, &done, rig, &topology)?),
                    None => None,
                };
                if let Some(log) = &rerun {
                    let normals = vertex_normals(finest, &topology.triangles);
                    let mut metrics = vec![
                        ("latency/prepare_ms", done.prepared.prepare_ms),
                        ("latency/reconstruct_ms", done.reconstruct_ms),
                        ("views", done.prepared.cameras.len() as f64),
                        (
                            "end_to_end_ms",
                            done.prepared.emitted.elapsed().as_secs_f64() * 1e3,
                        ),
                    ];
                    if let Some(m) = median_mm {
                        metrics.push(("error/median_v2v_mm", m));
                    }
                    let levels = if settings.log_levels {
                        &done.levels[1..]
                    } else {
                        &[]
                    };
                    log.log(&LoggedSet {
                        index: done.prepared.index,
                        capture_ns: done.prepared.reference_ns,
                        images: &done.prepared.jpegs,
                        vertices: finest,
                        normals: &normals,
                        levels,
                        ground_truth: truth.as_deref(),
                        texture: texture.as_ref(),
                        metrics: &metrics,
                    })?;
                }
                if let Some(dir) = &settings.obj_dir {
                    write_obj_frame(dir, done.prepared.index, &topology, finest)?;
                }
                if let Some(cache) = usd.as_mut() {
                    cache.push(done.prepared.index, finest);
                }
                totals.prepare_ms.push(done.prepared.prepare_ms);
                totals.reconstruct_ms.push(done.reconstruct_ms);
                totals
                    .sink_ms
                    .push(sink_started.elapsed().as_secs_f64() * 1e3);
                totals
                    .end_to_end_ms
                    .push(done.prepared.emitted.elapsed().as_secs_f64() * 1e3);
                totals.reconstructed += 1;
                progress(totals.reconstructed);
            }
            Ok(totals)
        });
        // Inference on this thread.
        for stage in from_reader {
            let out = match stage {
                Stage::Failed(failed) => Stage::Failed(failed),
                Stage::Item(prepared) => {
                    let t = Instant::now();
                    match reconstruct(&tofu, &prepared, metres_per_unit) {
                        Ok(levels) => Stage::Item(Reconstructed {
                            reconstruct_ms: t.elapsed().as_secs_f64() * 1e3,
                            prepared,
                            levels,
                        }),
                        Err(e) => Stage::Failed(FailedSet {
                            index: prepared.index,
                            reference_ns: prepared.reference_ns,
                            reason: format!("reconstruction: {e}"),
                        }),
                    }
                }
            };
            if to_sinks.send(out).is_err() {
                break; // the sinks failed; their error is reported below
            }
        }
        drop(to_sinks);
        (
            reader.join().expect("reader thread"),
            sinks.join().expect("sink thread"),
        )
    });
    let outcome = outcome?;
    let totals = sink_result?;
    if let (Some(cache), Some(path)) = (&usd, &settings.usd) {
        cache.write(path)?;
    }
    if let Some(log) = &rerun {
        log.flush()?;
    }
    let seconds = started.elapsed().as_secs_f64();
    let mut failed = totals.failed;
    failed.sort_by_key(|f| f.index);
    let sets_with_ground_truth = totals.v2v_medians.len() as u64;
    Ok(ReplaySummary {
        recording: recording.path().to_string(),
        frames_per_camera: outcome.report.cameras.iter().map(|c| c.received).collect(),
        sets_emitted: outcome.emitted,
        sets_reconstructed: totals.reconstructed,
        failed,
        skipped: outcome
            .skipped
            .iter()
            .map(|s| SkippedEntry {
                reference_ns: s.reference_ns,
                trigger: s.trigger,
                cameras: s.cameras.clone(),
                reason: format!("{:?}", s.reason),
            })
            .collect(),
        unreadable_messages: outcome.read_errors.iter().map(|e| e.to_string()).collect(),
        stopped_at_max_sets: outcome.stopped,
        seconds,
        fps: totals.reconstructed as f64 / seconds.max(1e-9),
        prepare: Latency::of(totals.prepare_ms),
        reconstruct: Latency::of(totals.reconstruct_ms),
        sinks: Latency::of(totals.sink_ms),
        end_to_end: Latency::of(totals.end_to_end_ms),
        median_v2v_mm: Latency::of(totals.v2v_medians).map(|l| l.p50_ms),
        sets_with_ground_truth,
    })
}

#[derive(Default)]
struct SinkTotals {
    reconstructed: u64,
    failed: Vec<FailedSet>,
    prepare_ms: Vec<f64>,
    reconstruct_ms: Vec<f64>,
    sink_ms: Vec<f64>,
    end_to_end_ms: Vec<f64>,
    v2v_medians: Vec<f64>,
}

/// The reader stage: messages → synchronizer → prepared sets. An emitted set
/// waits until a frame of a later set (or its ground truth) has been read,
/// because a recording logs a trigger's ground truth after its images.
fn read_and_prepare(
    recording: &Recording,
    bundle: &ModelBundle,
    sync_config: SyncConfig,
    settings: &ReplaySettings,
    device: &Device,
    out: crossbeam_channel::Sender<Stage<Prepared>>,
) -> Result<ReadOutcome> {
    let rig = recording.rig();
    let mut reader = Reader {
        rig,
        bundle,
        settings,
        device,
        out,
        tolerance_ns: (rig.sync_tolerance_ms * 1e6) as u64,
        limit: settings.max_sets.unwrap_or(u64::MAX),
        pending: VecDeque::new(),
        truths: HashMap::new(),
        outcome: ReadOutcome {
            report: SyncReport::default(),
            skipped: Vec::new(),
            read_errors: Vec::new(),
            emitted: 0,
            stopped: false,
        },
    };
    let mut sync = Synchronizer::<ImageData>::new(sync_config);
    let tolerance_ns = reader.tolerance_ns;
    let mut going = true;
    for message in recording.messages(settings.range)? {
        match message {
            Ok(RecordedMessage::Frame(frame)) => {
                let exposure_ns = frame.stamp.exposure_ns;
                reader.take(sync.push(frame.stamp, frame.image));
                going = reader
                    .release(|set| set.reference_ns.saturating_add(tolerance_ns) < exposure_ns);
            }
            Ok(RecordedMessage::GroundTruth {
                trigger,
                exposure_ns,
                truth,
            }) => {
                reader.truths.insert(
                    trigger as u64,
                    (exposure_ns, decode_vertices(&truth.vertices_f32le)),
                );
                going = reader.release(|set| set.trigger == Some(trigger as u64));
            }
            Err(e) => reader.outcome.read_errors.push(e),
        }
        if !going {
            break;
        }
    }
    if going && !reader.outcome.stopped {
        reader.take(sync.finish());
    }
    reader.release(|_| true);
    reader.outcome.report = sync.report().clone();
    Ok(reader.outcome)
}

/// State of the reader stage.
struct Reader<'a> {
    rig: &'a Rig,
    bundle: &'a ModelBundle,
    settings: &'a ReplaySettings,
    device: &'a Device,
    out: crossbeam_channel::Sender<Stage<Prepared>>,
    tolerance_ns: u64,
    limit: u64,
    pending: VecDeque<FrameSet<ImageData>>,
    truths: HashMap<u64, (u64, Vec<Point3<f32>>)>,
    outcome: ReadOutcome,
}

impl Reader<'_> {
    /// Queues emitted sets (up to the limit) and records skipped ones.
    fn take(&mut self, events: Vec<SyncEvent<ImageData>>) {
        for event in events {
            match event {
                SyncEvent::Skipped(s) => self.outcome.skipped.push(s),
                SyncEvent::Set(_) if self.outcome.emitted >= self.limit => {
                    self.outcome.stopped = true;
                }
                SyncEvent::Set(set) => {
                    self.outcome.emitted += 1;
                    self.pending.push_back(set);
                }
            }
        }
    }

    /// Prepares and sends the pending sets (in order) up to the last one
    /// `ready` accepts; false once the limit is reached or the model stage
    /// has gone.
    fn release(&mut self, ready: impl Fn(&FrameSet<ImageData>) -> bool) -> bool {
        let done = |reader: &Self| !(reader.outcome.stopped && reader.pending.is_empty());
        let Some(last) = self.pending.iter().rposition(|s| ready(s)) else {
            return done(self);
        };
        for set in self.pending.drain(..=last).collect::<Vec<_>>() {
            let truth = take_truth(&mut self.truths, &set, self.tolerance_ns);
            let stage = prepare(
                self.rig,
                self.bundle,
                set,
                truth,
                Keep {
                    jpegs: self.settings.log_images,
                    images: self.settings.texture.is_some(),
                },
                self.device,
            );
            if self.out.send(stage).is_err() {
                return false;
            }
        }
        done(self)
    }
}

fn decode_vertices(bytes: &[u8]) -> Vec<Point3<f32>> {
    bytes
        .chunks_exact(12)
        .map(|b| {
            let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
            Point3::new(f(0), f(4), f(8))
        })
        .collect()
}

/// The ground truth of a set: by trigger, else the nearest exposure within
/// the rig's tolerance.
fn take_truth(
    truths: &mut HashMap<u64, (u64, Vec<Point3<f32>>)>,
    set: &FrameSet<ImageData>,
    tolerance_ns: u64,
) -> Option<Vec<Point3<f32>>> {
    if let Some(trigger) = set.trigger {
        if let Some((_, v)) = truths.remove(&trigger) {
            return Some(v);
        }
    }
    let key = truths
        .iter()
        .map(|(k, (t, _))| (*k, t.abs_diff(set.reference_ns)))
        .filter(|&(_, d)| d <= tolerance_ns)
        .min_by_key(|&(_, d)| d)
        .map(|(k, _)| k)?;
    truths.remove(&key).map(|(_, v)| v)
}

/// Decodes the views of a set (in parallel) into network inputs.
fn prepare(
    rig: &Rig,
    bundle: &ModelBundle,
    set: FrameSet<ImageData>,
    ground_truth: Option<Vec<Point3<f32>>>,
    keep: Keep,
    device: &Device,
) -> Stage<Prepared> {
    use rayon::prelude::*;
    let started = Instant::now();
    let emitted = Instant::now();
    let views: Vec<(usize, ImageData)> = set
        .views
        .into_iter()
        .enumerate()
        .filter_map(|(camera, view)| view.map(|(_, image)| (camera, image)))
        .collect();
    let decoded: Vec<_> = views
        .par_iter()
        .map(|(camera, data)| {
            let camera_ref = &rig.cameras[*camera];
            let rgb = data
                .to_rgb()
                .map_err(|e| format!("camera `{}`: {e}", camera_ref.name))?;
            let size = (camera_ref.resolution.width, camera_ref.resolution.height);
            if rgb.dimensions() != size {
                return Err(format!(
                    "camera `{}`: image is {}×{}, its calibration {}×{}",
                    camera_ref.name,
                    rgb.width(),
                    rgb.height(),
                    size.0,
                    size.1
                ));
            }
            let jpeg = match (keep.jpegs, data) {
                (false, _) => None,
                (true, ImageData::Jpeg(bytes)) => Some(bytes.clone()),
                (true, _) => {
                    let mut bytes = Vec::new();
                    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 85)
                        .encode_image(&rgb)
                        .map_err(|e| format!("camera `{}`: {e}", camera_ref.name))?;
                    Some(bytes)
                }
            };
            Ok((*camera, rgb, jpeg))
        })
        .collect();
    let fail = |reason: String| {
        Stage::Failed(FailedSet {
            index: set.index,
            reference_ns: set.reference_ns,
            reason,
        })
    };
    let mut good = Vec::new();
    let mut problems = Vec::new();
    for result in decoded {
        match result {
            Ok(view) => good.push(view),
            Err(problem) => problems.push(problem),
        }
    }
    if good.len() < rig.min_views.max(2) {
        return fail(format!(
            "{} usable views, the rig needs {}{}",
            good.len(),
            rig.min_views.max(2),
            if problems.is_empty() {
                String::new()
            } else {
                format!(" ({})", problems.join("; "))
            }
        ));
    }
    let images: Vec<_> = good.iter().map(|(_, rgb, _)| rgb).collect();
    let cameras: Vec<_> = good.iter().map(|(c, _, _)| &rig.cameras[*c]).collect();
    let (inputs, projections) = match network_views(&images, &cameras, &bundle.config, device) {
        Ok(v) => v,
        Err(e) => return fail(format!("network input: {e}")),
    };
    Stage::Item(Prepared {
        index: set.index,
        reference_ns: set.reference_ns,
        emitted,
        cameras: good.iter().map(|(c, _, _)| *c).collect(),
        jpegs: good
            .iter_mut()
            .filter_map(|(c, _, jpeg)| jpeg.take().map(|j| (*c, j)))
            .collect(),
        images: if keep.images {
            good.into_iter().map(|(_, rgb, _)| rgb).collect()
        } else {
            Vec::new()
        },
        inputs,
        projections,
        ground_truth,
        prepare_ms: started.elapsed().as_secs_f64() * 1e3,
    })
}

/// Bakes a reconstructed set's texture from its views and writes it
/// (albedo PNG, optional geometry EXR); returns the albedo for rerun.
fn write_texture(
    output: &TextureOutput,
    done: &Reconstructed,
    rig: &Rig,
    topology: &ExportTopology,
) -> Result<image::RgbImage> {
    let views: Vec<View> = done
        .prepared
        .cameras
        .iter()
        .zip(&done.prepared.images)
        .map(|(&c, image)| View {
            camera: &rig.cameras[c],
            image,
        })
        .collect();
    let baked = bake(
        &done.levels[0],
        &topology.triangles,
        &topology.uvs,
        &views,
        None,
        &output.settings,
    )
    .with_context(|| format!("texture of frame set {}", done.prepared.index))?;
    let albedo = baked.albedo_image();
    let index = done.prepared.index;
    let png = output.dir.join(format!("frame_{index:06}_albedo.png"));
    albedo
        .save(&png)
        .with_context(|| format!("writing {}", png.display()))?;
    if output.geometry_map {
        let exr = output.dir.join(format!("frame_{index:06}_geometry.exr"));
        baked.write_geometry_exr(&exr)?;
    }
    Ok(albedo)
}

/// What a prepared set keeps for the sinks besides the network inputs.
#[derive(Debug, Clone, Copy)]
struct Keep {
    /// JPEG bytes of every view (rerun images).
    jpegs: bool,
    /// Decoded images (texture baking).
    images: bool,
}

/// The model on one set: every level in metres.
fn reconstruct(
    tofu: &Tofu,
    prepared: &Prepared,
    metres_per_unit: f32,
) -> Result<Vec<Vec<Point3<f32>>>> {
    tofu.reconstruct(&prepared.inputs, &prepared.projections)?
        .iter()
        .map(|level| {
            Ok(level
                .to_vec2::<f32>()?
                .into_iter()
                .map(|p| Point3::new(p[0], p[1], p[2]) * metres_per_unit)
                .collect())
        })
        .collect()
}

/// Ground truth per predicted vertex: through the level's template indices
/// when it has them, else directly when the counts agree.
fn match_truth(
    truth: &[Point3<f32>],
    template_ids: Option<&[u32]>,
    vertices: usize,
) -> Option<Vec<Point3<f32>>> {
    match template_ids {
        Some(ids) if ids.len() == vertices => ids
            .iter()
            .map(|&i| truth.get(i as usize).copied())
            .collect(),
        None if truth.len() == vertices => Some(truth.to_vec()),
        _ => None,
    }
}

fn median_distance_mm(a: &[Point3<f32>], b: &[Point3<f32>]) -> f64 {
    let mut d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(p, q)| (p - q).norm() as f64 * 1000.0)
        .collect();
    d.sort_by(f64::total_cmp);
    d.get(d.len() / 2).copied().unwrap_or(f64::NAN)
}
