//! Wall time of one frame set through a model's networks, stage by stage as
//! `Tofu::reconstruct` runs them, on any device: the feature net(s), the
//! global stage (one grid: sampling, V2V, soft-argmax), each refined level
//! (upsampling, then the local stage), the final upsampling. Each stage's
//! clock stops once the device has finished its queue (a GPU runs
//! asynchronously). `cargo bench --bench model` and `tofu bench-model`
//! (which runs where no build tree is, such as a GPU machine) print these.

use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Result, Tensor};

use crate::model::bundle::ModelBundle;
use crate::model::preprocess::network_views;
use crate::model::tofu::Tofu;
use crate::reference::parity::ParityFixture;
use crate::rig::Rig;

/// Multiply-adds of an architecture's stages, GMAC.
#[derive(Debug, Clone, Copy)]
pub struct Work {
    /// 2 when each stage has its own feature net.
    pub feature_nets: usize,
    /// One feature net on one view.
    pub feature_net_per_view: f64,
    /// The global V2V on one grid.
    pub global_v2v: f64,
    /// The local V2V on one vertex's grid.
    pub local_per_vertex: f64,
}

impl Work {
    /// The reference architecture on 512×376 views (spec §5–6).
    pub const REFERENCE: Work = Work {
        feature_nets: 2,
        feature_net_per_view: 14.22,
        global_v2v: 15.98,
        local_per_vertex: 0.24933,
    };
    /// The shipped lite model (docs/training.md).
    pub const LITE: Work = Work {
        feature_nets: 1,
        feature_net_per_view: 0.069,
        global_v2v: 1.03,
        local_per_vertex: 0.0017,
    };
}

/// One stage's time.
#[derive(Debug, Clone)]
pub struct StageTime {
    /// What ran.
    pub stage: String,
    /// Wall time, s.
    pub seconds: f64,
    /// Its multiply-adds, GMAC, where they are the work.
    pub gmac: Option<f64>,
}

impl std::fmt::Display for StageTime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {:.3} s", self.stage, self.seconds)?;
        match self.gmac {
            Some(gmac) => write!(f, " ({:.1} GMAC/s)", gmac / self.seconds),
            None => Ok(()),
        }
    }
}

/// Runs `f` and times it until `device` has finished.
fn timed<T>(
    times: &mut Vec<StageTime>,
    stage: String,
    gmac: Option<f64>,
    device: &Device,
    f: impl FnOnce() -> Result<T>,
) -> Result<T> {
    device.synchronize()?;
    let started = Instant::now();
    let out = f()?;
    device.synchronize()?;
    times.push(StageTime {
        stage,
        seconds: started.elapsed().as_secs_f64(),
        gmac,
    });
    Ok(out)
}

/// Every network stage of one reconstruction of `inputs` (V, 3, H, W) and
/// `projections` (V, 3, 4), then the whole set.
pub fn stage_times(
    model: &Tofu,
    inputs: &Tensor,
    projections: &Tensor,
    work: &Work,
) -> Result<Vec<StageTime>> {
    let views = inputs.dim(0)?;
    let device = inputs.device();
    let mut times = Vec::new();
    device.synchronize()?;
    let started = Instant::now();
    let (features, dense_features) = timed(
        &mut times,
        format!("{} feature net(s), {views} views", work.feature_nets),
        Some(work.feature_net_per_view * (views * work.feature_nets) as f64),
        device,
        || model.features(inputs),
    )?;
    let mut points = timed(
        &mut times,
        "global stage (sampling, V2V, soft-argmax), one grid".into(),
        Some(work.global_v2v),
        device,
        || model.global().predict(&features, projections),
    )?;
    for level in (1..model.levels() - 1).rev() {
        let up = timed(
            &mut times,
            format!("upsampling to level {level}"),
            None,
            device,
            || model.upsampler().upsample(&points, level),
        )?;
        let n = up.dim(0)?;
        points = timed(
            &mut times,
            format!("local stage, level {level}, {n} vertices"),
            Some(work.local_per_vertex * n as f64),
            device,
            || {
                model
                    .local()
                    .refine(&dense_features, projections, &up, level)
                    .map(|refinement| refinement.points)
            },
        )?;
    }
    timed(&mut times, "final upsampling".into(), None, device, || {
        model.upsampler().upsample(&points, 0)
    })?;
    device.synchronize()?;
    times.push(StageTime {
        stage: "one frame set, all stages".into(),
        seconds: started.elapsed().as_secs_f64(),
        gmac: None,
    });
    Ok(times)
}

/// The reference architecture with the parity fixture's recipe weights and
/// hierarchy on `device`, and 15 views of 512×376 (the fixture's 4 views
/// repeated: content does not change the work).
pub fn reference_set(fixture: &Path, device: &Device) -> anyhow::Result<(Tofu, Tensor, Tensor)> {
    let fixture = ParityFixture::open(fixture, device)?;
    let model = Tofu::new(&fixture.bundle()?, device)?;
    let (inputs, projections) = (fixture.inputs()?, fixture.projections()?);
    let views = inputs.dim(0)?;
    let picks: Vec<u32> = (0..15).map(|i| (i % views) as u32).collect();
    let picks = Tensor::new(picks.as_slice(), device)?;
    Ok((
        model,
        inputs.index_select(&picks, 0)?,
        projections.index_select(&picks, 0)?,
    ))
}

/// The network inputs of one frame set of blank views from every camera of
/// `rig`, as `bundle` frames them (content does not change the work).
pub fn blank_set(bundle: &ModelBundle, rig: &Rig, device: &Device) -> Result<(Tensor, Tensor)> {
    let images: Vec<image::RgbImage> = rig
        .cameras
        .iter()
        .map(|c| image::RgbImage::new(c.resolution.width, c.resolution.height))
        .collect();
    let images: Vec<_> = images.iter().collect();
    let cameras: Vec<_> = rig.cameras.iter().collect();
    network_views(
        &images,
        &cameras,
        &bundle.config,
        &rig.capture_volume.centre_in_world(),
        device,
    )
}
