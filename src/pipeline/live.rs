//! `tofu live`: a running rig over iceoryx2 through the synchronizer, the
//! model and the sinks, as fast as the machine allows.
//!
//! The rig is a [`FrameSource`] drained on this thread (iceoryx2 ports stay
//! on the thread that made them) into [`drive`]'s stage graph with the
//! newest-wins hand-over, so a model slower than the rig skips sets
//! (counted) instead of falling behind or growing memory. With `record`, every received frame is also
//! written to an MCAP file by a third thread, so the session's raw data is
//! kept whatever the reconstruction does. A camera that stops publishing
//! leaves incomplete sets (reconstructed while at least the rig's minimum
//! views remain) and is used again as soon as its frames return.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use serde::Serialize;

use super::accounting::{FailedSet, LeftOutViews, StageLatencies};
use super::control::{ControlServer, ControlSettings, SessionState, TakeStatus};
use super::driver::{DriveSettings, FrameSource, Handover, RunSample, SourceEvent, drive};
use super::live_rig::{LiveRig, Transport};
use super::record::{Received, StopReason, StopWhen, receive_frames, record_queue_frames};
use super::sinks::SinkSettings;
use crate::model::bundle::ModelBundle;
use crate::model::config::TrackingSettings;
use crate::model::device::ComputeDevice;
use crate::rig::Rig;
use crate::sync::{SyncConfig, SyncReport};
use crate::temporal::TemporalFilter;
use crate::tracking::TrackingCounts;
use crate::transport::contract::{Delivery, ReceiveCounts};
use crate::transport::network::NetworkCamera;

/// What to run and where the results go.
#[derive(Debug, Clone)]
pub struct LiveSettings {
    /// What the rig's frames come over.
    pub transport: Transport,
    /// When to stop (SIGINT/SIGTERM always).
    pub stop: StopWhen,
    /// Reconstruct only complete sets (else sets with the rig's minimum views).
    pub complete_only: bool,
    /// Where the meshes go.
    pub sinks: SinkSettings,
    /// Track from the previous reconstructed set when possible
    /// (`crate::tracking`; a set too long after it is a cut).
    pub tracking: Option<TrackingSettings>,
    /// Also record every received frame (raw, LZ4 chunks) into this MCAP file.
    pub record: Option<PathBuf>,
    /// Frames buffered for the recorder [default: 2 s of the rig's frames,
    /// `record::record_queue_frames`].
    pub record_queue: Option<usize>,
    /// How often counters and memory are sampled.
    pub sample_every: Duration,
    /// Session control over HTTP (status, takes, metrics).
    pub control: Option<ControlSettings>,
    /// Where the model runs.
    pub device: ComputeDevice,
    /// Frame sets reconstructed at once, each on one compute thread: more
    /// sets reconstructed, each later (0: one per core;
    /// [`DriveSettings::parallel_sets`]).
    pub parallel_sets: usize,
}

impl Default for LiveSettings {
    fn default() -> Self {
        LiveSettings {
            transport: Transport::default(),
            stop: StopWhen::default(),
            complete_only: false,
            sinks: SinkSettings::default(),
            tracking: None,
            record: None,
            record_queue: None,
            sample_every: Duration::from_secs(10),
            control: None,
            device: ComputeDevice::Cpu,
            parallel_sets: 0,
        }
    }
}

/// Counters and memory at one moment of a live run.
pub type LiveSample = RunSample;

/// Per camera, what happened to its frames.
#[derive(Debug, Clone, Serialize)]
pub struct LiveCamera {
    /// Camera name.
    pub name: String,
    /// Triggers skipped between consecutive frames (lost before or in transport).
    pub trigger_gaps: u64,
    /// What its service delivered: frames, frames refused for their header
    /// (by reason, with the first one's values), failed receives.
    #[serde(flatten)]
    pub transport: ReceiveCounts,
    /// Why its service could not be opened (the run went on without it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unavailable: Option<String>,
    /// Frames written to the recording.
    pub recorded: u64,
    /// Over the network: the hosts its frames came from, its clock against
    /// this host's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub network: Option<NetworkCamera>,
}

/// Everything a live run did, machine-readable. Every emitted set is
/// reconstructed, replaced by a newer one (the live policy) or failed:
/// `sets_emitted = sets_reconstructed + sets_replaced + failed.len()`.
#[derive(Debug, Clone, Serialize)]
pub struct LiveSummary {
    /// Rig name.
    pub rig: String,
    /// Why it stopped.
    pub stopped_by: StopReason,
    /// From the first frame to the last, s.
    pub seconds: f64,
    /// Per camera, rig order.
    pub cameras: Vec<LiveCamera>,
    /// The synchronizer's accounting (per camera: received, in sets, missing…).
    pub sync: SyncReport,
    /// Frame sets emitted by the synchronizer.
    pub sets_emitted: u64,
    /// Sets replaced by a newer one before the model was free.
    pub sets_replaced: u64,
    /// Sets reconstructed.
    pub sets_reconstructed: u64,
    /// Emitted sets that could not be reconstructed, with reasons.
    pub failed: Vec<FailedSet>,
    /// Views left out of reconstructed sets (bad image, wrong size…), by reason.
    pub views_left_out: Vec<LeftOutViews>,
    /// Reconstructed sets by the number of views they used.
    pub views_used: std::collections::BTreeMap<usize, u64>,
    /// Reconstructed sets per second.
    pub fps: f64,
    /// Per-stage latencies.
    #[serde(flatten)]
    pub latency: StageLatencies,
    /// Sets per reconstruction mode, when tracking.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracking: Option<TrackingCounts>,
    /// The MCAP file the frames went to, if any.
    pub recording: Option<String>,
    /// The sink that failed, naming its path; the run stopped there.
    pub sink_failure: Option<String>,
    /// Counters and memory over time.
    pub samples: Vec<LiveSample>,
    /// The most memory the process had resident, MiB (Linux).
    pub peak_resident_mib: Option<f64>,
    /// Takes recorded through the control server, in order.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub takes: Vec<TakeStatus>,
}

/// A live rig as a frame source: its transport's queues drained until the
/// stop conditions say so or a signal arrives.
pub struct RigSource<'a> {
    subscriber: LiveRig,
    stop: &'a StopWhen,
}

impl<'a> RigSource<'a> {
    /// Subscribes to every camera of `rig` over `transport`.
    pub fn open(rig: &Rig, transport: &Transport, stop: &'a StopWhen) -> Result<RigSource<'a>> {
        let subscriber = LiveRig::open(rig, transport, "tofu-live")?;
        Ok(RigSource { subscriber, stop })
    }
}

impl FrameSource for RigSource<'_> {
    type End = Received;

    fn has_ground_truth(&self) -> bool {
        false
    }

    fn run(&mut self, each: &mut dyn FnMut(SourceEvent) -> bool) -> Result<Received> {
        Ok(receive_frames(
            &mut self.subscriber,
            self.stop,
            &mut |delivery| {
                each(match delivery {
                    Delivery::Frame(frame) => SourceEvent::Frame(frame),
                    Delivery::Rejected(rejection) => SourceEvent::Rejected(rejection),
                })
            },
        ))
    }
}

/// Runs the live pipeline on `rig` until `settings.stop` says so.
pub fn run_live(rig: &Rig, bundle: &ModelBundle, settings: &LiveSettings) -> Result<LiveSummary> {
    if matches!(settings.sinks.filter, Some(TemporalFilter::Smoother { .. })) {
        anyhow::bail!(
            "the smoother needs later frame sets; a live run filters with one-euro (causal)"
        );
    }
    let mut sync = SyncConfig::for_rig(rig);
    sync.emit_incomplete = !settings.complete_only;
    let mut drive_settings = DriveSettings {
        sync,
        handover: Handover::NewestWins,
        capture_first: true,
        queue: 1,
        max_sets: None,
        sinks: settings.sinks.clone(),
        tracking: settings.tracking,
        record: settings.record.clone().map(|path| {
            let queue = settings.record_queue;
            (path, queue.unwrap_or_else(|| record_queue_frames(rig)))
        }),
        sample_every: settings.sample_every,
        observer: None,
        device: settings.device,
        probe: Default::default(),
        parallel_sets: settings.parallel_sets,
    };
    let mut source = RigSource::open(rig, &settings.transport, &settings.stop)?;
    let control = match &settings.control {
        Some(control) => {
            let session = settings.record.as_ref().map(|p| p.display().to_string());
            let state = std::sync::Arc::new(SessionState::new(rig, session));
            drive_settings.observer = Some(state.clone());
            Some((ControlServer::start(control, state.clone())?, state))
        }
        None => None,
    };
    let driven = drive(&mut source, rig, bundle, &drive_settings, &|_| {});
    // A take still running when the session ends is closed, whatever happened.
    let takes = control.map_or_else(Vec::new, |(server, state)| {
        drop(server);
        state.finish()
    });
    let driven = driven?;
    let received = driven.end;
    let totals = driven.totals;
    let received_counts = source.subscriber.counts();
    let unavailable = source.subscriber.unavailable();
    let mut network = source.subscriber.network_cameras().map(Vec::into_iter);
    Ok(LiveSummary {
        rig: rig.name.clone(),
        stopped_by: received.stopped_by,
        seconds: received.seconds,
        cameras: rig
            .cameras
            .iter()
            .enumerate()
            .map(|(c, camera)| LiveCamera {
                name: camera.name.clone(),
                trigger_gaps: received.counts[c].trigger_gaps,
                transport: received_counts[c].clone(),
                unavailable: unavailable[c].clone(),
                recorded: driven.recorded.as_ref().map_or(0, |r| r[c]),
                network: network.as_mut().and_then(Iterator::next),
            })
            .collect(),
        sync: driven.sync,
        sets_emitted: driven.emitted,
        sets_replaced: driven.replaced,
        sets_reconstructed: totals.reconstructed,
        views_used: totals.views_used.clone(),
        fps: totals.reconstructed as f64 / driven.seconds.max(1e-9),
        latency: totals.latencies(),
        tracking: totals.tracking,
        recording: settings.record.as_ref().map(|p| p.display().to_string()),
        samples: driven.samples,
        sink_failure: driven.sink_failure,
        views_left_out: totals.left_out,
        failed: totals.failed,
        peak_resident_mib: super::driver::peak_resident_mib(),
        takes,
    })
}
