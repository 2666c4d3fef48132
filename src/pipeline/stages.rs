//! The stages every reconstruction program shares, whatever the source:
//! prepare (decode, check, undistort and resize a frame set's views into
//! network inputs),
//! reconstruct (the model), and the sinks (temporal filter, rerun, OBJ, USD,
//! textures), with the accounting of what each set became.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use nalgebra::Point3;
use serde::Serialize;

use crate::export::{ExportTopology, UsdPointCache, write_obj_frame};
use crate::frame::ImageData;
use crate::mesh::vertex_normals;
use crate::model::bundle::ModelBundle;
use crate::model::preprocess::network_views;
use crate::model::tofu::Tofu;
use crate::rig::{Camera, Rig, UndistortMap};
use crate::sync::FrameSet;
use crate::temporal::{OneEuroMeshFilter, StreamingSmoother, TemporalFilter};
use crate::texture::{TextureSettings, View, bake};
use crate::tracking::{FrameMode, Tracker, TrackingCounts, TrackingSettings};
use crate::viz::{LoggedSet, RerunLog, RerunTarget};

/// Where reconstructed meshes go.
#[derive(Debug, Clone, Default)]
pub struct SinkSettings {
    /// rerun output, if any.
    pub rerun: Option<RerunTarget>,
    /// Log the camera images to rerun (JPEG).
    pub log_images: bool,
    /// Log the coarser levels to rerun.
    pub log_levels: bool,
    /// Template vertex indices of landmarks to log to rerun (the face
    /// model's 68), if any.
    pub landmarks: Option<Vec<u32>>,
    /// Folder for an OBJ per frame set.
    pub obj_dir: Option<PathBuf>,
    /// USD ASCII point cache to write.
    pub usd: Option<PathBuf>,
    /// Per-frame textures, if any.
    pub texture: Option<TextureOutput>,
    /// Temporal filter of the finest mesh before every sink, if any.
    pub filter: Option<TemporalFilter>,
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
    /// Percentiles of `ms`; none for no samples.
    pub fn of(mut ms: Vec<f64>) -> Option<Latency> {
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

/// Per-stage latencies over the reconstructed sets.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct StageLatencies {
    /// Decode and network-input preparation per set.
    pub prepare: Option<Latency>,
    /// The model per set.
    pub reconstruct: Option<Latency>,
    /// The model per tracked set, when tracking.
    pub reconstruct_tracked: Option<Latency>,
    /// The model per set reconstructed in full, when tracking.
    pub reconstruct_full: Option<Latency>,
    /// rerun and exports per set.
    pub sinks: Option<Latency>,
    /// From the set's emission by the synchronizer to its sinks being done.
    pub end_to_end: Option<Latency>,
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

const MAX_LEFT_OUT_REASONS: usize = 64;
const OTHER_REASONS: &str = "other reasons";

/// Views of reconstructed sets that were left out for one reason.
#[derive(Debug, Clone, Serialize)]
pub struct LeftOutViews {
    /// Why (names the camera).
    pub reason: String,
    /// Sets it happened in.
    pub sets: u64,
    /// The first of them.
    pub first_set: u64,
}

/// A set ready for the model.
pub(crate) struct Prepared {
    pub index: u64,
    pub reference_ns: u64,
    /// When the synchronizer emitted it.
    pub emitted: Instant,
    pub cameras: Vec<usize>,
    pub jpegs: Vec<(usize, Vec<u8>)>,
    /// Decoded images of `cameras`, kept when textures are baked.
    pub images: Vec<image::RgbImage>,
    pub inputs: Tensor,
    pub projections: Tensor,
    pub ground_truth: Option<Vec<Point3<f32>>>,
    /// Views that could not be used, with reasons.
    pub left_out: Vec<String>,
    pub prepare_ms: f64,
}

/// A reconstructed set on its way to the sinks.
pub(crate) struct Reconstructed {
    pub prepared: Prepared,
    /// Per level, metres (0 finest).
    pub levels: Vec<Vec<Point3<f32>>>,
    pub reconstruct_ms: f64,
    /// How, when tracking.
    pub mode: Option<FrameMode>,
}

/// What a prepared set keeps for the sinks besides the network inputs.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Keep {
    /// JPEG bytes of every view (rerun images).
    pub jpegs: bool,
    /// Decoded images (texture baking).
    pub images: bool,
}

impl Keep {
    /// What `settings` need.
    pub fn for_sinks(settings: &SinkSettings) -> Keep {
        Keep {
            jpegs: settings.log_images && settings.rerun.is_some(),
            images: settings.texture.is_some(),
        }
    }
}

/// How a run turns frame sets into network inputs: the rig seen as ideal
/// pinhole cameras (what the model, the texture baker and rerun are given)
/// and the undistortion maps of the cameras with lens distortion.
pub(crate) struct Preparation<'a> {
    /// The rig with every camera as a pinhole (same intrinsics and poses).
    pub rig: Rig,
    cameras: &'a [Camera],
    maps: Vec<Option<UndistortMap>>,
    bundle: &'a ModelBundle,
    keep: Keep,
}

impl<'a> Preparation<'a> {
    /// For frames of `rig`'s cameras, for `bundle`, keeping what `keep` says.
    pub fn new(rig: &'a Rig, bundle: &'a ModelBundle, keep: Keep) -> Preparation<'a> {
        Preparation {
            rig: rig.undistorted(),
            cameras: &rig.cameras,
            maps: rig.undistort_maps(),
            bundle,
            keep,
        }
    }

    /// The model placed on the rig, tracking when `tracking` says how.
    pub fn reconstructor(&self, tracking: Option<TrackingSettings>) -> Result<Reconstructor> {
        Ok(Reconstructor {
            tofu: Tofu::for_rig(self.bundle, &self.rig, &Device::Cpu)?,
            tracker: tracking.map(Tracker::new),
            metres_per_unit: self.bundle.config.metres_per_unit as f32,
        })
    }

    /// Decodes (and undistorts) the views of a set in parallel into network
    /// inputs; views that cannot be used are named, in the failure when too
    /// few are left.
    pub fn prepare(
        &self,
        set: FrameSet<ImageData>,
        emitted: Instant,
        ground_truth: Option<Vec<Point3<f32>>>,
    ) -> Result<Prepared, FailedSet> {
        use rayon::prelude::*;
        let started = Instant::now();
        let views: Vec<(usize, ImageData)> = set
            .views
            .into_iter()
            .enumerate()
            .filter_map(|(camera, view)| view.map(|(_, image)| (camera, image)))
            .collect();
        let decoded: Vec<_> = views
            .par_iter()
            .map(|(camera, data)| {
                decode_view(
                    &self.cameras[*camera],
                    self.maps[*camera].as_ref(),
                    data,
                    self.keep.jpegs,
                )
            })
            .collect();
        let fail = |reason: String| FailedSet {
            index: set.index,
            reference_ns: set.reference_ns,
            reason,
        };
        let mut good = Vec::new();
        let mut problems = Vec::new();
        for ((camera, _), result) in views.iter().zip(decoded) {
            match result {
                Ok((rgb, jpeg)) => good.push((*camera, rgb, jpeg)),
                Err(problem) => problems.push(problem),
            }
        }
        let needed = self.rig.min_views.max(2);
        if good.len() < needed {
            let detail = if problems.is_empty() {
                String::new()
            } else {
                format!(" ({})", problems.join("; "))
            };
            return Err(fail(format!(
                "{} usable views, the rig needs {needed}{detail}",
                good.len()
            )));
        }
        let images: Vec<_> = good.iter().map(|(_, rgb, _)| rgb).collect();
        let cameras: Vec<_> = good.iter().map(|(c, _, _)| &self.rig.cameras[*c]).collect();
        let (inputs, projections) =
            network_views(&images, &cameras, &self.bundle.config, &Device::Cpu)
                .map_err(|e| fail(format!("network input: {e}")))?;
        Ok(Prepared {
            index: set.index,
            reference_ns: set.reference_ns,
            emitted,
            cameras: good.iter().map(|(c, _, _)| *c).collect(),
            jpegs: good
                .iter_mut()
                .filter_map(|(c, _, jpeg)| jpeg.take().map(|j| (*c, j)))
                .collect(),
            images: if self.keep.images {
                good.into_iter().map(|(_, rgb, _)| rgb).collect()
            } else {
                Vec::new()
            },
            inputs,
            projections,
            ground_truth,
            left_out: problems,
            prepare_ms: started.elapsed().as_secs_f64() * 1e3,
        })
    }
}

/// One view decoded, checked against its calibration and undistorted (and
/// its JPEG for rerun when asked); the error names the camera.
fn decode_view(
    camera: &Camera,
    undistort: Option<&UndistortMap>,
    data: &ImageData,
    keep_jpeg: bool,
) -> Result<(image::RgbImage, Option<Vec<u8>>), String> {
    let named = |e: &dyn std::fmt::Display| format!("camera `{}`: {e}", camera.name);
    // The size is checked from the header before anything is decoded.
    let (width, height) = data.dimensions().map_err(|e| named(&e))?;
    let size = (camera.resolution.width, camera.resolution.height);
    if (width, height) != size {
        return Err(named(&format!(
            "image is {width}×{height}, its calibration {}×{}",
            size.0, size.1
        )));
    }
    let mut rgb = data.to_rgb().map_err(|e| named(&e))?;
    if let Some(map) = undistort {
        rgb = map.apply(&rgb);
    }
    let jpeg = match (keep_jpeg, data) {
        (false, _) => None,
        (true, ImageData::Jpeg(bytes)) if undistort.is_none() => Some(bytes.clone()),
        (true, _) => {
            let mut bytes = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 85)
                .encode_image(&rgb)
                .map_err(|e| named(&e))?;
            Some(bytes)
        }
    };
    Ok((rgb, jpeg))
}

/// The model, and the tracker when tracking: turns prepared sets into
/// meshes, one after the other.
pub(crate) struct Reconstructor {
    tofu: Tofu,
    tracker: Option<Tracker>,
    metres_per_unit: f32,
}

impl Reconstructor {
    /// Reconstructs one prepared set: every level in metres.
    pub fn reconstruct(&mut self, prepared: Prepared) -> Result<Reconstructed, FailedSet> {
        let started = Instant::now();
        let (inputs, projections) = (&prepared.inputs, &prepared.projections);
        let result = match self.tracker.as_mut() {
            Some(tracker) => {
                let capture_s = prepared.reference_ns as f64 * 1e-9;
                tracker
                    .reconstruct(&self.tofu, inputs, projections, capture_s)
                    .map(|(r, mode)| (r, Some(mode)))
            }
            None => self
                .tofu
                .reconstruct(inputs, projections)
                .map(|r| (r, None)),
        };
        let metres = self.metres_per_unit;
        let levels = result.map_err(anyhow::Error::from).and_then(|(r, mode)| {
            let levels = r
                .levels
                .iter()
                .map(|level| {
                    Ok(level
                        .to_vec2::<f32>()?
                        .into_iter()
                        .map(|p| Point3::new(p[0], p[1], p[2]) * metres)
                        .collect())
                })
                .collect::<Result<Vec<Vec<Point3<f32>>>>>()?;
            Ok((levels, mode))
        });
        match levels {
            Ok((levels, mode)) => Ok(Reconstructed {
                reconstruct_ms: started.elapsed().as_secs_f64() * 1e3,
                prepared,
                levels,
                mode,
            }),
            Err(e) => Err(FailedSet {
                index: prepared.index,
                reference_ns: prepared.reference_ns,
                reason: format!("reconstruction: {e}"),
            }),
        }
    }
}

/// Sets over which the logged rate (`metrics/fps`) is measured.
const RATE_WINDOW: usize = 10;

/// A set the smoother holds, with its metrics.
type HeldSet = (Reconstructed, Vec<(&'static str, f64)>);

/// What the sinks saw.
#[derive(Default)]
pub(crate) struct SinkTotals {
    pub reconstructed: u64,
    pub failed: Vec<FailedSet>,
    pub prepare_ms: Vec<f64>,
    pub reconstruct_ms: Vec<f64>,
    pub sink_ms: Vec<f64>,
    pub end_to_end_ms: Vec<f64>,
    pub v2v_medians: Vec<f64>,
    /// Reconstructed sets by the number of views they used.
    pub views_used: std::collections::BTreeMap<usize, u64>,
    /// Views left out of reconstructed sets, by reason.
    pub left_out: Vec<LeftOutViews>,
    /// Sets per mode, when tracking.
    pub tracking: Option<TrackingCounts>,
    /// Model time of tracked sets, when tracking.
    pub tracked_ms: Vec<f64>,
    /// Model time of sets reconstructed in full, when tracking.
    pub full_ms: Vec<f64>,
}

impl SinkTotals {
    /// Percentiles of every stage.
    pub fn latencies(&self) -> StageLatencies {
        StageLatencies {
            prepare: Latency::of(self.prepare_ms.clone()),
            reconstruct: Latency::of(self.reconstruct_ms.clone()),
            reconstruct_tracked: Latency::of(self.tracked_ms.clone()),
            reconstruct_full: Latency::of(self.full_ms.clone()),
            sinks: Latency::of(self.sink_ms.clone()),
            end_to_end: Latency::of(self.end_to_end_ms.clone()),
        }
    }

    /// Median over sets with ground truth of their median v2v, mm.
    pub fn median_v2v_mm(&self) -> Option<f64> {
        Latency::of(self.v2v_medians.clone()).map(|l| l.p50_ms)
    }
}

/// The sinks of one run, in the order a mesh visits them.
pub(crate) struct Sinks<'a> {
    settings: &'a SinkSettings,
    rig: &'a Rig,
    topology: ExportTopology,
    template_ids: Option<Vec<u32>>,
    /// Rows of the finest level logged as landmarks.
    landmark_rows: Option<Vec<usize>>,
    rerun: Option<RerunLog>,
    usd: Option<UsdPointCache>,
    one_euro: Option<OneEuroMeshFilter>,
    /// Sets held by the smoother, with their metrics.
    smoother: Option<StreamingSmoother<HeldSet>>,
    previous_ns: Option<u64>,
    /// When the last sets reached the sinks (the rate over them is logged).
    recent: std::collections::VecDeque<Instant>,
    pub totals: SinkTotals,
}

impl<'a> Sinks<'a> {
    /// Opens every sink `settings` ask for (folders created, rerun connected,
    /// static scene logged).
    pub fn open(settings: &'a SinkSettings, rig: &'a Rig, bundle: &ModelBundle) -> Result<Self> {
        let level0 = &bundle.hierarchy.levels[0];
        let topology = ExportTopology {
            triangles: level0.faces.clone(),
            uvs: level0.uvs.clone(),
        };
        let landmark_rows = settings
            .landmarks
            .as_deref()
            .map(|landmarks| landmark_rows(landmarks, level0.template_ids.as_deref()))
            .transpose()?;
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
        Ok(Sinks {
            settings,
            rig,
            usd: settings
                .usd
                .as_ref()
                .map(|_| UsdPointCache::new(topology.clone(), rig.fps)),
            topology,
            template_ids: level0.template_ids.clone(),
            landmark_rows,
            rerun,
            one_euro: match settings.filter {
                Some(TemporalFilter::OneEuro(s)) => Some(OneEuroMeshFilter::new(s)),
                _ => None,
            },
            smoother: match settings.filter {
                Some(TemporalFilter::Smoother {
                    radius,
                    sigma_frames,
                }) => Some(StreamingSmoother::new(radius, sigma_frames)),
                _ => None,
            },
            previous_ns: None,
            recent: std::collections::VecDeque::with_capacity(RATE_WINDOW + 1),
            totals: SinkTotals::default(),
        })
    }

    /// Records a set that was not reconstructed.
    pub fn fail(&mut self, failed: FailedSet) {
        self.totals.failed.push(failed);
    }

    /// Filters a reconstructed set and hands it to every sink; `metrics` are
    /// logged to rerun beside the per-set ones.
    pub fn push(&mut self, mut done: Reconstructed, metrics: &[(&'static str, f64)]) -> Result<()> {
        let capture_ns = done.prepared.reference_ns;
        let dt_s = self
            .previous_ns
            .map(|p| capture_ns.saturating_sub(p) as f32 * 1e-9)
            .filter(|&dt| dt > 0.0)
            .unwrap_or(1.0 / self.rig.fps as f32);
        self.previous_ns = Some(capture_ns);
        if let Some(filter) = self.one_euro.as_mut() {
            done.levels[0] = filter.filter(&done.levels[0], dt_s);
        }
        let Some(smoother) = self.smoother.as_mut() else {
            return self.sink(done, metrics);
        };
        let finest = std::mem::take(&mut done.levels[0]);
        for (smoothed, (mut done, metrics)) in smoother.push(finest, (done, metrics.to_vec())) {
            done.levels[0] = smoothed;
            self.sink(done, &metrics)?;
        }
        Ok(())
    }

    /// Sets per second over the last [`RATE_WINDOW`] that reached the sinks,
    /// this one included.
    fn rate(&mut self) -> Option<f64> {
        self.recent.push_back(Instant::now());
        if self.recent.len() > RATE_WINDOW {
            self.recent.pop_front();
        }
        let (first, last) = (self.recent.front()?, self.recent.back()?);
        let seconds = last.duration_since(*first).as_secs_f64();
        (self.recent.len() > 1 && seconds > 0.0).then(|| (self.recent.len() - 1) as f64 / seconds)
    }

    /// Hands a filtered set to every sink.
    fn sink(&mut self, done: Reconstructed, metrics: &[(&'static str, f64)]) -> Result<()> {
        let started = Instant::now();
        let fps = self.rate();
        let capture_ns = done.prepared.reference_ns;
        let finest = &done.levels[0];
        let truth = done
            .prepared
            .ground_truth
            .as_deref()
            .and_then(|gt| match_truth(gt, self.template_ids.as_deref(), finest.len()));
        let median_mm = truth.as_ref().map(|t| median_distance_mm(finest, t));
        let texture = match &self.settings.texture {
            Some(output) => Some(write_texture(output, &done, self.rig, &self.topology)?),
            None => None,
        };
        if let Some(log) = &self.rerun {
            let normals = vertex_normals(finest, &self.topology.triangles);
            let mut all_metrics = vec![
                ("latency/prepare_ms", done.prepared.prepare_ms),
                ("latency/reconstruct_ms", done.reconstruct_ms),
                ("views", done.prepared.cameras.len() as f64),
                (
                    "end_to_end_ms",
                    done.prepared.emitted.elapsed().as_secs_f64() * 1e3,
                ),
            ];
            if let Some(fps) = fps {
                all_metrics.push(("fps", fps));
            }
            all_metrics.extend_from_slice(metrics);
            if let Some(mode) = done.mode {
                let tracked = if mode == FrameMode::Tracked { 1.0 } else { 0.0 };
                all_metrics.push(("tracking/tracked", tracked));
            }
            if let Some(m) = median_mm {
                all_metrics.push(("error/median_v2v_mm", m));
            }
            let landmarks: Vec<Point3<f32>> = self
                .landmark_rows
                .iter()
                .flatten()
                .map(|&row| finest[row])
                .collect();
            let levels = if self.settings.log_levels {
                &done.levels[1..]
            } else {
                &[]
            };
            log.log(&LoggedSet {
                index: done.prepared.index,
                capture_ns,
                images: &done.prepared.jpegs,
                vertices: finest,
                normals: &normals,
                levels,
                landmarks: &landmarks,
                ground_truth: truth.as_deref(),
                texture: texture.as_ref(),
                metrics: &all_metrics,
            })?;
        }
        if let Some(dir) = &self.settings.obj_dir {
            write_obj_frame(dir, done.prepared.index, &self.topology, finest)?;
        }
        if let Some(cache) = self.usd.as_mut() {
            cache.push(done.prepared.index, finest);
        }
        let totals = &mut self.totals;
        if let Some(m) = median_mm {
            totals.v2v_medians.push(m);
        }
        totals.prepare_ms.push(done.prepared.prepare_ms);
        totals.reconstruct_ms.push(done.reconstruct_ms);
        if let Some(mode) = done.mode {
            totals.tracking.get_or_insert_default().count(mode);
            match mode {
                FrameMode::Tracked => totals.tracked_ms.push(done.reconstruct_ms),
                FrameMode::Full(_) => totals.full_ms.push(done.reconstruct_ms),
            }
        }
        totals.sink_ms.push(started.elapsed().as_secs_f64() * 1e3);
        totals
            .end_to_end_ms
            .push(done.prepared.emitted.elapsed().as_secs_f64() * 1e3);
        for reason in &done.prepared.left_out {
            // Distinct reasons are kept up to a bound (a live run may go on
            // for days); the rest are counted together.
            let reason = if totals.left_out.len() < MAX_LEFT_OUT_REASONS
                || totals.left_out.iter().any(|l| &l.reason == reason)
            {
                reason.as_str()
            } else {
                OTHER_REASONS
            };
            match totals.left_out.iter_mut().find(|l| l.reason == reason) {
                Some(known) => known.sets += 1,
                None => totals.left_out.push(LeftOutViews {
                    reason: reason.to_string(),
                    sets: 1,
                    first_set: done.prepared.index,
                }),
            }
        }
        *totals
            .views_used
            .entry(done.prepared.cameras.len())
            .or_default() += 1;
        totals.reconstructed += 1;
        Ok(())
    }

    /// Writes what is written at the end (USD) and flushes rerun.
    pub fn finish(mut self) -> Result<SinkTotals> {
        if let Some(smoother) = self.smoother.take() {
            for (smoothed, (mut done, metrics)) in smoother.finish() {
                done.levels[0] = smoothed;
                self.sink(done, &metrics)?;
            }
        }
        if let (Some(cache), Some(path)) = (&self.usd, &self.settings.usd) {
            cache.write(path)?;
        }
        if let Some(log) = &self.rerun {
            log.flush()?;
        }
        let mut totals = self.totals;
        totals.failed.sort_by_key(|f| f.index);
        Ok(totals)
    }
}

/// Rows of the finest level that are the `landmarks` (template indices).
fn landmark_rows(landmarks: &[u32], template_ids: Option<&[u32]>) -> Result<Vec<usize>> {
    let ids = template_ids.context(
        "the model's finest level has no template indices: its landmarks cannot be found",
    )?;
    landmarks
        .iter()
        .map(|&t| {
            ids.iter()
                .position(|&id| id == t)
                .with_context(|| format!("landmark vertex {t} is not in the model's output mesh"))
        })
        .collect()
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
