//! Prepare: a frame set's views decoded, checked against their
//! calibration, undistorted and resized into network inputs, in parallel.

use std::time::Instant;

use candle_core::{Device, Tensor};
use nalgebra::Point3;

use super::accounting::{FailedSet, SetFailure};
use super::view_check::{FrozenWatch, ViewStats, out_of_focus};
use crate::frame::ImageData;
use crate::model::bundle::ModelBundle;
use crate::model::preprocess::network_views;
use crate::rig::{Camera, Rig, UndistortMap};
use crate::sync::FrameSet;

/// A set ready for the model.
pub struct Prepared {
    /// Frame-set index.
    pub index: u64,
    /// Exposure time of its first frame, ns.
    pub reference_ns: u64,
    /// When the synchronizer emitted it.
    pub emitted: Instant,
    /// Cameras of the usable views, rig order.
    pub cameras: Vec<usize>,
    /// JPEG of each view per camera, when rerun logs images.
    pub jpegs: Vec<(usize, Vec<u8>)>,
    /// Decoded images of `cameras`, kept when textures are baked.
    pub images: Vec<image::RgbImage>,
    /// (V, 3, H, W) network inputs.
    pub inputs: Tensor,
    /// (V, 3, 4) projections, model world units.
    pub projections: Tensor,
    /// True template vertices, metres, when the source has them.
    pub ground_truth: Option<Vec<Point3<f32>>>,
    /// Views that could not be used, with reasons.
    pub left_out: Vec<String>,
    /// Time it took, ms.
    pub prepare_ms: f64,
}

impl Prepared {
    /// Moves the network inputs to `device` (one copy of all views; nothing
    /// when they are there already).
    pub fn upload(&mut self, device: &Device) -> candle_core::Result<()> {
        self.inputs = self.inputs.to_device(device)?;
        self.projections = self.projections.to_device(device)?;
        Ok(())
    }

    /// Keeps only the views at `keep` (indices into `cameras`, ascending).
    pub fn keep_views(&mut self, keep: &[usize]) -> candle_core::Result<()> {
        let rows = Tensor::new(
            keep.iter().map(|&v| v as u32).collect::<Vec<_>>(),
            self.inputs.device(),
        )?;
        self.inputs = self.inputs.index_select(&rows, 0)?;
        self.projections = self.projections.index_select(&rows, 0)?;
        let cameras: Vec<usize> = keep.iter().map(|&v| self.cameras[v]).collect();
        if !self.images.is_empty() {
            let mut images = std::mem::take(&mut self.images);
            self.images = keep
                .iter()
                .map(|&v| std::mem::take(&mut images[v]))
                .collect();
        }
        self.cameras = cameras;
        Ok(())
    }
}

/// What a prepared set keeps for the sinks besides the network inputs.
#[derive(Debug, Clone, Copy)]
pub struct Keep {
    /// JPEG bytes of every view (rerun images).
    pub jpegs: bool,
    /// Decoded images (texture baking).
    pub images: bool,
}

/// How a run turns frame sets into network inputs: the rig seen as ideal
/// pinhole cameras (what the model, the texture baker and rerun are given)
/// and the undistortion maps of the cameras with lens distortion.
pub struct Preparation<'a> {
    /// The rig with every camera as a pinhole (same intrinsics and poses).
    pub rig: Rig,
    cameras: &'a [Camera],
    maps: Vec<Option<UndistortMap>>,
    bundle: &'a ModelBundle,
    keep: Keep,
    frozen: FrozenWatch,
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
            frozen: FrozenWatch::default(),
        }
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
                let name = &self.cameras[*camera].name;
                let named = |problem: String| format!("camera `{name}`: {problem}");
                let (rgb, jpeg) = decode_view(
                    &self.cameras[*camera],
                    self.maps[*camera].as_ref(),
                    data,
                    self.keep.jpegs,
                )?;
                let stats = ViewStats::of(&rgb);
                let frozen = || self.frozen.check(*camera, data.content_hash(), set.index);
                match stats.own_problem().or_else(frozen) {
                    Some(problem) => Err(named(problem)),
                    None => Ok((rgb, jpeg, stats)),
                }
            })
            .collect();
        let fail = |reason: SetFailure| FailedSet {
            index: set.index,
            reference_ns: set.reference_ns,
            reason,
        };
        let mut good = Vec::new();
        let mut stats = Vec::new();
        let mut problems = Vec::new();
        for ((camera, _), result) in views.iter().zip(decoded) {
            match result {
                Ok((rgb, jpeg, view_stats)) => {
                    good.push((*camera, rgb, jpeg));
                    stats.push(view_stats);
                }
                Err(problem) => problems.push(problem),
            }
        }
        for (i, problem) in out_of_focus(&stats).into_iter().rev() {
            let (camera, _, _) = good.remove(i);
            problems.push(format!("camera `{}`: {problem}", self.cameras[camera].name));
        }
        let needed = self.rig.min_views.max(2);
        if good.len() < needed {
            return Err(fail(SetFailure::TooFewViews {
                usable: good.len(),
                needed,
                problems,
            }));
        }
        let images: Vec<_> = good.iter().map(|(_, rgb, _)| rgb).collect();
        let cameras: Vec<_> = good.iter().map(|(c, _, _)| &self.rig.cameras[*c]).collect();
        let (inputs, projections) = network_views(
            &images,
            &cameras,
            &self.bundle.config,
            &self.rig.capture_volume.centre_in_world(),
            &Device::Cpu,
        )
        .map_err(|e| fail(SetFailure::NetworkInput(e.to_string())))?;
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
