//! Sinks: where a reconstructed set goes, in order: the temporal filter,
//! then rerun, OBJ, USD and textures; and the accounting of each set.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use nalgebra::Point3;

use super::accounting::{FailedSet, SinkTotals};
use super::prepare::Keep;
use super::reconstruct::{Reconstructed, StageMesh};
use super::truth::match_truth;
use crate::export::{ExportTopology, UsdPointCache, write_obj_frame};
use crate::files::{check_writable_dir, check_writable_file, write_atomically};
use crate::mesh::vertex_normals;
use crate::model::bundle::ModelBundle;
use crate::rig::Rig;
use crate::temporal::{OneEuroMeshFilter, StreamingSmoother, TemporalFilter};
use crate::texture::{TextureSettings, View, bake};
use crate::tracking::FrameMode;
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
    /// Every finished mesh sent here too, with its truth (for evaluation).
    pub meshes: Option<crossbeam_channel::Sender<OutputMesh>>,
}

/// A finished set's finest mesh, as the other sinks got it.
#[derive(Debug, Clone)]
pub struct OutputMesh {
    /// Frame-set index.
    pub index: u64,
    /// Exposure time of its first frame, ns.
    pub reference_ns: u64,
    /// Finest level, metres, world frame.
    pub vertices: Vec<Point3<f32>>,
    /// The true vertices in the same order, when the source had them.
    pub truth: Option<Vec<Point3<f32>>>,
    /// Cameras of the views used, rig order.
    pub cameras: Vec<usize>,
    /// The finest level after each earlier stage of the model.
    pub stages: Vec<StageMesh>,
}

impl SinkSettings {
    /// What a prepared set must keep for these sinks.
    pub fn keep(&self) -> Keep {
        Keep {
            jpegs: self.log_images && self.rerun.is_some(),
            images: self.texture.is_some(),
        }
    }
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

/// Sets over which the logged rate (`metrics/fps`) is measured.
const RATE_WINDOW: usize = 10;

/// A set the smoother holds, with its metrics.
type HeldSet = (Reconstructed, Vec<(&'static str, f64)>);

/// The sinks of one run, in the order a mesh visits them.
pub struct Sinks<'a> {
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
    /// What the sinks saw so far.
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
        // Every output checked before the first set, not after it.
        for dir in settings
            .obj_dir
            .iter()
            .chain(settings.texture.as_ref().map(|t| &t.dir))
        {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            check_writable_dir(dir)?;
        }
        if let Some(path) = &settings.usd {
            check_writable_file(path)?;
        }
        if let Some(RerunTarget::Save { path, .. }) = &settings.rerun {
            check_writable_file(path)?;
        }
        let rerun = settings
            .rerun
            .as_ref()
            .map(|target| RerunLog::open(target, rig, &topology.triangles, &topology.uvs))
            .transpose()?;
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

    /// The rerun log's handle for notes from the receiving side, if logging.
    pub fn notes(&self) -> Option<crate::viz::RerunNotes> {
        self.rerun.as_ref().map(RerunLog::notes)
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
    fn sink(&mut self, mut done: Reconstructed, metrics: &[(&'static str, f64)]) -> Result<()> {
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
        if let Some(meshes) = &self.settings.meshes {
            // A receiver that went away wants no more meshes.
            let _ = meshes.send(OutputMesh {
                index: done.prepared.index,
                reference_ns: capture_ns,
                vertices: finest.clone(),
                truth: truth.clone(),
                cameras: done.prepared.cameras.clone(),
                stages: std::mem::take(&mut done.stages),
            });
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
        totals.count_left_out(&done.prepared.left_out, done.prepared.index);
        *totals
            .views_used
            .entry(done.prepared.cameras.len())
            .or_default() += 1;
        totals.reconstructed += 1;
        Ok(())
    }

    /// Writes what is written at the end (the smoother's last sets, USD)
    /// and closes rerun; the totals whatever happened, with the first
    /// failure (`failure`: one from before, if any). Each sink is finished
    /// even when another failed.
    pub fn finish(mut self, failure: Option<anyhow::Error>) -> (SinkTotals, Option<anyhow::Error>) {
        let mut failure = failure;
        let mut note = |result: Result<()>| {
            if let Err(e) = result {
                failure.get_or_insert(e);
            }
        };
        if let Some(smoother) = self.smoother.take() {
            for (smoothed, (mut done, metrics)) in smoother.finish() {
                done.levels[0] = smoothed;
                note(self.sink(done, &metrics));
            }
        }
        if let (Some(cache), Some(path)) = (&self.usd, &self.settings.usd) {
            note(cache.write(path));
        }
        if let Some(log) = self.rerun.take() {
            note(log.close());
        }
        let mut totals = self.totals;
        totals.failed.sort_by_key(|f| f.index);
        (totals, failure)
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
    write_atomically(&png, |temporary| {
        Ok(albedo.save_with_format(temporary, image::ImageFormat::Png)?)
    })?;
    if output.geometry_map {
        let exr = output.dir.join(format!("frame_{index:06}_geometry.exr"));
        write_atomically(&exr, |temporary| Ok(baked.write_geometry_exr(temporary)?))?;
    }
    Ok(albedo)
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
