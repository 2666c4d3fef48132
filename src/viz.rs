//! Logging to rerun (the only module that knows it): the rig as static
//! cameras, per frame set the camera images, the reconstructed mesh, optional
//! coarse levels, the ground truth with a per-vertex error colouring, and
//! metrics. Entity tree:
//!
//! - `world` (static view coordinates: the rig's world, y up);
//! - `world/rig/<camera>`: Transform3D (camera → world) + Pinhole (OpenCV
//!   camera frame: x right, y down, z forward), static;
//!   `world/rig/<camera>/image`: EncodedImage (JPEG) per frame set;
//! - `world/face`: Mesh3D, triangles and UVs static, positions and normals per
//!   frame set (vertex colours = error against ground truth when known);
//! - `world/levels/<l>`: Points3D of coarser levels (option);
//! - `world/ground_truth`: Points3D of the true vertices (when known);
//! - `metrics/…`: Scalars (latency per stage in ms, views, error in mm);
//!   `metrics/transport/<camera>/refused`: frames refused for their header;
//! - `transport/<camera>`: TextLog (warning) of the first refused frame of
//!   each reason, with its header's values.
//!
//! Timelines: `frame` (frame-set index) and `capture_time` (exposure time of
//! the set's first frame).

use std::path::PathBuf;

use anyhow::{Context, Result};
use nalgebra::{Point3, UnitQuaternion, Vector3};

use crate::rig::Rig;

/// Where the log goes.
#[derive(Debug, Clone)]
pub enum RerunTarget {
    /// An .rrd file; `manifest`: with rerun's footer (a manifest of every
    /// chunk, for random access), which rerun keeps in memory until the file
    /// is closed, so it grows with the recording. Without it (long live
    /// runs) memory stays flat; `rerun rrd optimize` adds it afterwards.
    Save {
        /// File path.
        path: PathBuf,
        /// Write the footer manifest.
        manifest: bool,
    },
    /// A viewer process started here.
    Spawn,
    /// A running viewer or server (gRPC URL, e.g. `rerun+http://127.0.0.1:9876/proxy`).
    Connect(String),
}

/// The default layout: the 3-D scene beside a grid of the camera views, and
/// the metrics below.
fn default_blueprint(rig: &Rig) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        Blueprint, ContainerLike, Grid, Horizontal, Spatial2DView, Spatial3DView, TimeSeriesView,
        Vertical,
    };
    let cameras: Vec<ContainerLike> = rig
        .cameras
        .iter()
        .map(|c| {
            Spatial2DView::new(c.name.as_str())
                .with_origin(format!("world/rig/{}", c.name))
                .into()
        })
        .collect();
    let top = Horizontal::new([
        ContainerLike::from(Spatial3DView::new("face").with_origin("world")),
        Grid::new(cameras).into(),
    ])
    .with_column_shares([2.0, 1.0]);
    Blueprint::new(
        Vertical::new([
            ContainerLike::from(top),
            TimeSeriesView::new("metrics").with_origin("metrics").into(),
        ])
        .with_row_shares([3.0, 1.0]),
    )
}

/// Errors above this (mm) are drawn fully red.
const ERROR_SCALE_MM: f32 = 5.0;

/// One frame set's content for the log.
pub struct LoggedSet<'a> {
    /// Frame-set index.
    pub index: u64,
    /// Exposure time of its first frame, ns since the epoch.
    pub capture_ns: u64,
    /// JPEG bytes per camera (rig index), when images are logged.
    pub images: &'a [(usize, Vec<u8>)],
    /// Finest-level vertices, metres.
    pub vertices: &'a [Point3<f32>],
    /// Their unit normals.
    pub normals: &'a [Vector3<f32>],
    /// Coarser levels (level 1 first), metres, when logged.
    pub levels: &'a [Vec<Point3<f32>>],
    /// Landmark positions, metres (empty when not logged).
    pub landmarks: &'a [Point3<f32>],
    /// True vertices, metres, when the recording has them.
    pub ground_truth: Option<&'a [Point3<f32>]>,
    /// Albedo texture in the mesh's UV layout, when baked.
    pub texture: Option<&'a image::RgbImage>,
    /// Named scalars under `metrics/`.
    pub metrics: &'a [(&'static str, f64)],
}

/// A rerun recording stream with the static scene logged.
pub struct RerunLog {
    stream: rerun::RecordingStream,
    cameras: Vec<String>,
    /// An .rrd being written (beside it) and where it goes when closed.
    file: Option<(PathBuf, PathBuf)>,
}

impl RerunLog {
    /// Opens `target` and logs the rig and the mesh topology (triangles, UVs).
    pub fn open(
        target: &RerunTarget,
        rig: &Rig,
        triangles: &[[u32; 3]],
        uvs: &[[f32; 2]],
    ) -> Result<RerunLog> {
        let builder = rerun::RecordingStreamBuilder::new("tofu-rig");
        let mut file = None;
        let stream = match target {
            RerunTarget::Save { path, manifest } => {
                let options = rerun::sink::FileSinkOptions {
                    write_footer: *manifest,
                };
                // Written beside the destination and renamed over it when
                // closed: a run that fails keeps the previous .rrd, and its
                // own log stays in the partial file.
                let name = path.file_name().unwrap_or_default().to_string_lossy();
                let partial = path.with_file_name(format!(".{name}.partial"));
                let sink = rerun::sink::FileSink::with_options(&partial, options)
                    .with_context(|| format!("creating {}", partial.display()))?;
                file = Some((partial, path.clone()));
                let stream = builder.buffered()?;
                stream.set_sink(Box::new(sink));
                stream
            }
            RerunTarget::Spawn => builder.spawn().context("starting the rerun viewer")?,
            RerunTarget::Connect(url) => builder
                .connect_grpc_opts(url.clone())
                .with_context(|| format!("connecting to {url}"))?,
        };
        default_blueprint(rig).send(&stream, rerun::blueprint::BlueprintActivation::default())?;
        stream.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Y_UP())?;
        for camera in &rig.cameras {
            let entity = format!("world/rig/{}", camera.name);
            let world_from_camera = camera.camera_from_world.inverse();
            let t = world_from_camera.translation.vector.cast::<f32>();
            let q: UnitQuaternion<f32> = world_from_camera.rotation.cast();
            stream.log_static(
                entity.as_str(),
                &rerun::Transform3D::from_translation_rotation(
                    [t.x, t.y, t.z],
                    rerun::Quaternion::from_xyzw([q.i, q.j, q.k, q.w]),
                ),
            )?;
            let k = &camera.intrinsics;
            // rerun's pixel coordinates start at the first pixel's corner,
            // OpenCV's at its centre.
            stream.log_static(
                entity.as_str(),
                &rerun::Pinhole::from_focal_length_and_resolution(
                    [k.fx as f32, k.fy as f32],
                    [
                        camera.resolution.width as f32,
                        camera.resolution.height as f32,
                    ],
                )
                .with_principal_point([k.cx as f32 + 0.5, k.cy as f32 + 0.5])
                .with_image_plane_distance(0.1),
            )?;
        }
        stream.log_static(
            "world/face",
            &rerun::Mesh3D::update_fields()
                .with_triangle_indices(triangles.iter().map(|&[a, b, c]| [a, b, c]))
                .with_vertex_texcoords(uvs.iter().map(|&[u, v]| [u, 1.0 - v])),
        )?;
        Ok(RerunLog {
            stream,
            cameras: rig.cameras.iter().map(|c| c.name.clone()).collect(),
            file,
        })
    }

    /// Logs one reconstructed frame set.
    pub fn log(&self, set: &LoggedSet) -> Result<()> {
        let s = &self.stream;
        s.set_time_sequence("frame", set.index as i64);
        s.set_time(
            "capture_time",
            rerun::TimeCell::from_timestamp_nanos_since_epoch(set.capture_ns as i64),
        );
        for (camera, jpeg) in set.images {
            s.log(
                format!("world/rig/{}/image", self.cameras[*camera]),
                &rerun::EncodedImage::from_file_contents(jpeg.clone()),
            )?;
        }
        let mut mesh = rerun::Mesh3D::update_fields()
            .with_vertex_positions(set.vertices.iter().map(|p| [p.x, p.y, p.z]))
            .with_vertex_normals(set.normals.iter().map(|n| [n.x, n.y, n.z]));
        if let Some(truth) = set.ground_truth {
            let colours = set.vertices.iter().zip(truth).map(|(p, t)| {
                let e = ((p - t).norm() * 1000.0 / ERROR_SCALE_MM).clamp(0.0, 1.0);
                rerun::Color::from_rgb((255.0 * e) as u8, (255.0 * (1.0 - e)) as u8, 80)
            });
            mesh = mesh.with_vertex_colors(colours);
            s.log(
                "world/ground_truth",
                &rerun::Points3D::new(truth.iter().map(|p| [p.x, p.y, p.z]))
                    .with_radii([0.0004f32]),
            )?;
        }
        if let Some(texture) = set.texture {
            mesh = mesh.with_albedo_texture(
                rerun::components::ImageFormat::rgb8([texture.width(), texture.height()]),
                texture.as_raw().clone(),
            );
        }
        s.log("world/face", &mesh)?;
        if !set.landmarks.is_empty() {
            s.log(
                "world/face/landmarks",
                &rerun::Points3D::new(set.landmarks.iter().map(|p| [p.x, p.y, p.z]))
                    .with_radii([0.0015f32])
                    .with_colors([rerun::Color::from_rgb(255, 200, 0)]),
            )?;
        }
        for (l, level) in set.levels.iter().enumerate() {
            s.log(
                format!("world/levels/{}", l + 1),
                &rerun::Points3D::new(level.iter().map(|p| [p.x, p.y, p.z])).with_radii([0.001f32]),
            )?;
        }
        for (name, value) in set.metrics {
            s.log(format!("metrics/{name}"), &rerun::Scalars::single(*value))?;
        }
        Ok(())
    }

    /// A handle for the receiving side's notes, logged beside the sets.
    pub fn notes(&self) -> RerunNotes {
        RerunNotes {
            stream: self.stream.clone(),
            cameras: self.cameras.clone(),
        }
    }

    /// Writes everything out and closes the log; an .rrd gets its end
    /// (and footer) and takes its place.
    pub fn close(self) -> Result<()> {
        self.stream
            .flush_blocking()
            .context("flushing the rerun log")?;
        // Dropping the file sink ends the stream and waits for its writer.
        self.stream.disconnect();
        if let Some((partial, path)) = &self.file {
            std::fs::rename(partial, path)
                .with_context(|| format!("renaming {} to {}", partial.display(), path.display()))?;
        }
        Ok(())
    }
}

/// Transport events of a live run, logged from the receiving thread
/// (timeline `capture_time`: this host's clock when it was received).
#[derive(Clone)]
pub struct RerunNotes {
    stream: rerun::RecordingStream,
    cameras: Vec<String>,
}

impl RerunNotes {
    /// A frame of `camera` refused: the running count, and the reason with
    /// the header's values when `first` of its reason.
    pub fn frame_refused(
        &self,
        camera: usize,
        refused: u64,
        first: Option<(&str, &str)>,
    ) -> Result<()> {
        let s = &self.stream;
        let now_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i64);
        s.set_time(
            "capture_time",
            rerun::TimeCell::from_timestamp_nanos_since_epoch(now_ns),
        );
        let name = &self.cameras[camera];
        s.log(
            format!("metrics/transport/{name}/refused"),
            &rerun::Scalars::single(refused as f64),
        )?;
        if let Some((reason, detail)) = first {
            s.log(
                format!("transport/{name}"),
                &rerun::TextLog::new(format!(
                    "camera `{name}`: frame refused, {reason}: {detail}"
                ))
                .with_level(rerun::TextLogLevel::WARN),
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refused_frame_is_logged_under_its_camera() {
        let (stream, storage) = rerun::RecordingStreamBuilder::new("notes-test")
            .memory()
            .expect("memory stream");
        let notes = RerunNotes {
            stream: stream.clone(),
            cameras: vec!["cam00".into(), "cam01".into()],
        };
        notes
            .frame_refused(
                1,
                1,
                Some(("exposure clock is not Unix time", "exposure_ns 5")),
            )
            .expect("logged");
        notes.frame_refused(1, 2, None).expect("logged");
        stream.flush_blocking().expect("flushed");
        let mut entities = Vec::new();
        for message in storage.take() {
            if let rerun::log::LogMsg::ArrowMsg(_, arrow) = message {
                let chunk = rerun::log::Chunk::from_arrow_msg(&arrow).expect("chunk");
                for _ in 0..chunk.num_rows() {
                    entities.push(chunk.entity_path().to_string());
                }
            }
        }
        let count = |path: &str| entities.iter().filter(|e| e.as_str() == path).count();
        assert_eq!(count("/transport/cam01"), 1, "{entities:?}");
        assert_eq!(count("/metrics/transport/cam01/refused"), 2, "{entities:?}");
    }
}
