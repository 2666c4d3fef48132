//! The one stage graph of every reconstruction program, whatever the
//! source: a [`FrameSource`] (a recording, a live rig) on this thread into
//! the synchronizer (and the ground-truth join when the source has truth),
//! then a hand-over to the prepare stage, the model and the sinks, each on
//! its own thread over bounded channels. Decode of set t+1 overlaps the
//! model on t; a slow sink back-pressures the model. Frame by frame, the
//! model may work on several sets at once, each on one compute thread (the
//! cores' work splits more evenly by sets than within one), and the sets
//! reach the sinks in order all the same.
//!
//! The hand-over is the program's policy: replay hands every set on in
//! order (the source waits for the model), live keeps only the newest set
//! ([`LatestSlot`]) so a model slower than the rig skips sets, counted,
//! instead of falling behind, and takes it only when a model thread is free
//! for it. Every emitted set ends reconstructed, failed
//! (with its reason) or replaced (live), and every frame is counted by the
//! synchronizer.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, bounded};
use nalgebra::Point3;
use serde::Serialize;

use super::accounting::{FailedSet, SetFailure, SinkTotals};
use super::control::{SessionState, SetProgress};
use super::interrupt;
use super::latest::{LatestSlot, Taken};
use super::prepare::{Preparation, Prepared};
use super::reconstruct::{Probe, Reconstructed, Reconstructor};
use super::record::write_frames;
use super::sinks::{SinkSettings, Sinks};
use super::truth::{GroundTruthJoin, JoinedSet};
use crate::frame::{Frame, ImageData};
use crate::model::bundle::ModelBundle;
use crate::model::config::TrackingSettings;
use crate::model::device::ComputeDevice;
use crate::recording::{ChunkCompression, ImageFormat};
use crate::rig::Rig;
use crate::sync::{SkippedSet, SyncConfig, SyncEvent, SyncReport, Synchronizer};
use crate::tracking::Tracker;
use crate::transport::ipc::{HeaderProblem, Rejection};
use crate::viz::RerunNotes;

/// What a frame source delivers.
#[derive(Debug)]
pub enum SourceEvent {
    /// A camera's frame.
    Frame(Frame),
    /// The true mesh of a trigger (finest template vertices, metres).
    GroundTruth {
        /// Trigger counter.
        trigger: u64,
        /// Exposure time, ns.
        exposure_ns: u64,
        /// Vertices.
        vertices: Vec<Point3<f32>>,
    },
    /// Something that could not be read; reading goes on.
    Unreadable(String),
    /// A live frame refused for its header (counted by the transport).
    Rejected(Rejection),
}

/// Where frames come from: a recording, a live rig, a network transport.
pub trait FrameSource {
    /// How the source ended (its own counts and reason).
    type End;

    /// Ground truth may follow a set's frames: sets are held for it.
    fn has_ground_truth(&self) -> bool;

    /// Delivers events to `each` until the source ends or `each` returns
    /// false (the consumer is gone or wants no more).
    fn run(&mut self, each: &mut dyn FnMut(SourceEvent) -> bool) -> Result<Self::End>;
}

/// How emitted sets reach the prepare stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Handover {
    /// Every set, in order; the source waits when the stages are busy.
    InOrder,
    /// Only the newest set; older ones waiting are replaced and counted.
    NewestWins,
}

/// How a run drives its stages.
#[derive(Debug, Clone)]
pub struct DriveSettings {
    /// Synchronizer settings.
    pub sync: SyncConfig,
    /// The hand-over policy.
    pub handover: Handover,
    /// Sets buffered between the stages after the hand-over.
    pub queue: usize,
    /// Stop after this many emitted sets.
    pub max_sets: Option<u64>,
    /// Where the meshes go.
    pub sinks: SinkSettings,
    /// Track from the previous set when possible (`crate::tracking`).
    pub tracking: Option<TrackingSettings>,
    /// Also record every frame (raw, LZ4 chunks) into this MCAP file, with
    /// this many frames buffered for the writer.
    pub record: Option<(std::path::PathBuf, usize)>,
    /// How often counters and memory are sampled.
    pub sample_every: Duration,
    /// Receiving and recording come first: prepare and reconstruct (and
    /// their compute threads) run at a lower CPU priority, so a busy model
    /// or machine delays meshes, never frames (live).
    pub capture_first: bool,
    /// Told of every frame and set (a live session's control server).
    pub observer: Option<Arc<SessionState>>,
    /// Where the model runs.
    pub device: ComputeDevice,
    /// What an evaluation changes about each set's reconstruction.
    pub probe: Probe,
    /// Frame sets reconstructed at once, each on one compute thread (0: one
    /// per core frame by frame on the CPU, else one; more than one cannot
    /// track, since a tracked set starts from the one before).
    pub parallel_sets: usize,
}

impl DriveSettings {
    /// How many sets the model works on at once ([`DriveSettings::parallel_sets`]).
    fn set_workers(&self) -> Result<usize> {
        let on_cpu = self.device == ComputeDevice::Cpu;
        match (self.parallel_sets, self.tracking.is_some()) {
            (0, false) if on_cpu => Ok(std::thread::available_parallelism().map_or(1, |n| n.get())),
            (0, _) => Ok(1),
            (n, true) if n > 1 => anyhow::bail!(
                "{n} parallel sets cannot track: a tracked set starts from the one before (give 1, or reconstruct frame by frame)"
            ),
            (n, _) => Ok(n),
        }
    }
}

/// Counters and memory at one moment of a run.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RunSample {
    /// Since the run started, s.
    pub seconds: f64,
    /// Frames received, all cameras.
    pub frames: u64,
    /// Frame sets emitted by the synchronizer.
    pub sets_emitted: u64,
    /// Sets replaced by a newer one before reconstruction.
    pub sets_replaced: u64,
    /// Sets reconstructed.
    pub sets_reconstructed: u64,
    /// Resident memory of this process, MiB (none where /proc is missing).
    pub rss_mib: Option<f64>,
    /// Heap memory in use (allocated and not freed), MiB (glibc only): flat
    /// while RSS grows means the allocator keeps freed memory, not a leak.
    pub heap_mib: Option<f64>,
}

/// Everything a driven run did.
#[derive(Debug)]
pub struct Driven<E> {
    /// How the source ended.
    pub end: E,
    /// The synchronizer's accounting.
    pub sync: SyncReport,
    /// Sets the synchronizer closed without emitting.
    pub skipped: Vec<SkippedSet>,
    /// What could not be read.
    pub unreadable: Vec<String>,
    /// Sets emitted by the synchronizer (up to the limit).
    pub emitted: u64,
    /// Sets replaced by newer ones before the prepare stage took them.
    pub replaced: u64,
    /// Reading stopped at `max_sets`.
    pub stopped_at_max_sets: bool,
    /// What the sinks saw.
    pub totals: SinkTotals,
    /// Counters and memory over time.
    pub samples: Vec<RunSample>,
    /// Frames recorded per camera, when recording.
    pub recorded: Option<Vec<u64>>,
    /// The first sink that failed (naming its path); the run stopped there
    /// and the sets after it are failed for it.
    pub sink_failure: Option<String>,
    /// Wall time from the start of the run, s.
    pub seconds: f64,
}

/// A set emitted by the synchronizer, when, and its ground truth.
type Emitted = (JoinedSet<ImageData>, Instant);

/// A stage's output: an item, or a set that failed on the way.
enum Stage<T> {
    Item(T),
    Failed(FailedSet),
}

/// The sending side of the hand-over.
enum Outbox<'a> {
    InOrder(Sender<Emitted>),
    Newest(&'a LatestSlot<Emitted>),
}

impl Outbox<'_> {
    /// False once the prepare stage has gone.
    fn put(&self, item: Emitted) -> bool {
        match self {
            Outbox::InOrder(sender) => sender.send(item).is_ok(),
            Outbox::Newest(slot) => {
                slot.put(item);
                true
            }
        }
    }
}

/// Counters shared by the stage threads.
#[derive(Default)]
struct Shared {
    frames: AtomicU64,
    emitted: AtomicU64,
    /// A stage after the source has stopped: the source stops too.
    downstream_gone: AtomicBool,
    /// A sink failed: the sets still on the way are not reconstructed.
    sinks_failed: AtomicBool,
}

/// Drives `source` through the synchronizer, the model of `bundle` and the
/// sinks; `progress` is called with the count of reconstructed sets.
pub fn drive<S: FrameSource>(
    source: &mut S,
    rig: &Rig,
    bundle: &ModelBundle,
    settings: &DriveSettings,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Driven<S::End>> {
    let preparation = Preparation::new(rig, bundle, settings.sinks.keep());
    let device = settings.device.open()?;
    let reconstructor = Reconstructor::new(bundle, &preparation.rig, settings.tracking, &device)?
        .keep_stages(settings.sinks.meshes.is_some())
        .probed(settings.probe, bundle)?;
    let workers = settings.set_workers()?;
    // One set at a time runs on every compute thread; several at once run
    // on one thread each.
    let worker_computes = match workers {
        1 => Vec::new(),
        n => (0..n)
            .map(|_| Compute::new(settings.capture_first, Some(1)))
            .collect::<Result<Vec<_>>>()?,
    };
    let tracker = reconstructor.tracker();
    let mut sinks = Sinks::open(&settings.sinks, &preparation.rig, bundle)?;
    let notes = sinks.notes();
    let queue = settings.queue.max(1);
    let slot = LatestSlot::<Emitted>::default();
    let (to_prepare, from_source) = bounded::<Emitted>(queue);
    let (to_model, from_prepare) = bounded::<(u64, Stage<Prepared>)>(queue.max(workers));
    let (to_order, from_workers) = bounded::<(u64, Stage<Reconstructed>)>(queue.max(workers));
    let (to_sinks, from_model) = bounded::<Stage<Reconstructed>>(queue);
    let (to_recorder, from_receiver) =
        bounded::<Frame>(settings.record.as_ref().map_or(1, |(_, q)| (*q).max(1)));
    let shared = Shared::default();
    let started = Instant::now();
    let compute = Compute::new(settings.capture_first, None)?;
    let (preparation, slot, shared, compute) = (&preparation, &slot, &shared, &compute);
    let reconstructor = &reconstructor;
    let observer = settings.observer.as_deref();

    // Newest wins: a set leaves the slot only when a model thread is free
    // for it (one token per free thread), so it is the newest set when its
    // reconstruction starts, not one that waited a reconstruction behind
    // another.
    let newest = settings.handover == Handover::NewestWins;
    let (to_free, free_threads) = bounded::<()>(workers);
    if newest {
        for _ in 0..workers {
            to_free.send(()).expect("room for every thread");
        }
    }
    // Each model thread's loop: every set it takes, in its own order.
    let reconstruct_each = |compute: &Compute,
                            mut tracker: Option<Tracker>,
                            inbox: Receiver<(u64, Stage<Prepared>)>,
                            outbox: Sender<(u64, Stage<Reconstructed>)>,
                            free: Option<Sender<()>>| {
        if settings.capture_first {
            lower_this_threads_priority();
        }
        let span = tracing::info_span!("reconstruct");
        for (place, stage) in inbox {
            let out = match stage {
                Stage::Failed(failed) => Stage::Failed(failed),
                Stage::Item(prepared) if shared.sinks_failed.load(Ordering::Relaxed) => {
                    Stage::Failed(FailedSet {
                        index: prepared.index,
                        reference_ns: prepared.reference_ns,
                        reason: SetFailure::Sink("a sink had failed before it".into()),
                    })
                }
                Stage::Item(prepared) if interrupt::requested() => Stage::Failed(FailedSet {
                    index: prepared.index,
                    reference_ns: prepared.reference_ns,
                    reason: SetFailure::Interrupted,
                }),
                Stage::Item(prepared) => {
                    let index = prepared.index;
                    let done = span.in_scope(|| {
                        tracing::debug_span!("set", index).in_scope(|| {
                            compute.run(|| reconstructor.reconstruct(prepared, tracker.as_mut()))
                        })
                    });
                    match done {
                        Ok(done) => Stage::Item(done),
                        Err(failed) => Stage::Failed(failed),
                    }
                }
            };
            if let Some(free) = &free {
                // Never full: one token per set taken.
                let _ = free.send(());
            }
            if outbox.send((place, out)).is_err() {
                break; // the sinks failed; their error is reported below
            }
        }
    };
    std::thread::scope(|scope| {
        let recording = settings.record.as_ref().map(|(path, _)| {
            scope.spawn(move || {
                write_frames(
                    path,
                    rig,
                    ImageFormat::Raw,
                    ChunkCompression::Lz4,
                    from_receiver,
                    None,
                )
            })
        });
        let inbox = (!newest).then_some(from_source);
        let preparing = scope.spawn(move || {
            if settings.capture_first {
                lower_this_threads_priority();
            }
            let span = tracing::info_span!("prepare");
            let next = || -> Option<Emitted> {
                match &inbox {
                    Some(receiver) => receiver.recv().ok(),
                    None => {
                        free_threads.recv().ok()?;
                        loop {
                            match slot.take(Duration::from_millis(100)) {
                                Taken::Item(item) => break Some(item),
                                Taken::Empty => continue,
                                Taken::Closed => break None,
                            }
                        }
                    }
                }
            };
            // The order sets leave in, restored after the model.
            let mut sequence = 0u64..;
            while let Some(((set, truth), emitted)) = next() {
                let place = sequence.next().expect("unbounded");
                if interrupt::requested() {
                    let stage = Stage::Failed(FailedSet {
                        index: set.index,
                        reference_ns: set.reference_ns,
                        reason: SetFailure::Interrupted,
                    });
                    if to_model.send((place, stage)).is_err() {
                        break;
                    }
                    continue;
                }
                let index = set.index;
                let prepared = span.in_scope(|| {
                    tracing::debug_span!("set", index)
                        .in_scope(|| compute.run(|| preparation.prepare(set, emitted, truth)))
                });
                let stage = match prepared {
                    Ok(prepared) => Stage::Item(prepared),
                    Err(failed) => Stage::Failed(failed),
                };
                if to_model.send((place, stage)).is_err() {
                    break;
                }
            }
            shared.downstream_gone.store(true, Ordering::Relaxed);
            slot.close();
        });
        let free = || newest.then(|| to_free.clone());
        let modelling: Vec<_> = if worker_computes.is_empty() {
            let (inbox, outbox, free) = (from_prepare.clone(), to_order.clone(), free());
            vec![scope.spawn(move || reconstruct_each(compute, tracker, inbox, outbox, free))]
        } else {
            worker_computes
                .iter()
                .map(|own| {
                    let (inbox, outbox, free) = (from_prepare.clone(), to_order.clone(), free());
                    scope.spawn(move || reconstruct_each(own, None, inbox, outbox, free))
                })
                .collect()
        };
        drop((from_prepare, to_order, to_free));
        let ordering = scope.spawn(move || {
            let mut waiting = BTreeMap::new();
            let mut next = 0u64;
            for (place, stage) in from_workers {
                waiting.insert(place, stage);
                while let Some(stage) = waiting.remove(&next) {
                    if to_sinks.send(stage).is_err() {
                        return;
                    }
                    next += 1;
                }
            }
        });
        let sinking = scope.spawn(|| {
            let span = tracing::info_span!("sinks");
            let mut samples = Vec::new();
            let mut next_sample = Instant::now();
            // After a sink fails, the source stops and the sets still on the
            // way are counted as failed for it: every set stays accounted for.
            let mut failure: Option<anyhow::Error> = None;
            loop {
                if Instant::now() >= next_sample {
                    samples.push(sample(started, shared, slot, &sinks.totals));
                    next_sample += settings.sample_every;
                }
                if let Some(observer) = observer {
                    observer.on_sets(progress_of(shared, slot, &sinks.totals), None);
                }
                let stage = match from_model.recv_timeout(Duration::from_millis(100)) {
                    Ok(stage) => stage,
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => break,
                };
                match stage {
                    Stage::Failed(failed) => {
                        tracing::debug!(set = failed.index, "failed: {}", failed.reason);
                        sinks.fail(failed)
                    }
                    Stage::Item(done) => {
                        let (index, reference_ns) =
                            (done.prepared.index, done.prepared.reference_ns);
                        let pushed = match &failure {
                            Some(e) => Err(anyhow::anyhow!("{}", crate::error_report(e))),
                            None => {
                                let metrics = [
                                    ("sets/replaced", slot.replaced() as f64),
                                    ("memory/rss_mib", resident_mib().unwrap_or(f64::NAN)),
                                    ("memory/heap_mib", heap_in_use_mib().unwrap_or(f64::NAN)),
                                ];
                                span.in_scope(|| {
                                    tracing::debug_span!("set", index)
                                        .in_scope(|| sinks.push(done, &metrics))
                                })
                            }
                        };
                        if let Some(observer) = observer {
                            let latencies = sinks.totals.latencies();
                            observer
                                .on_sets(progress_of(shared, slot, &sinks.totals), Some(latencies));
                        }
                        match pushed {
                            Ok(()) => progress(sinks.totals.reconstructed),
                            Err(e) => {
                                sinks.fail(FailedSet {
                                    index,
                                    reference_ns,
                                    reason: SetFailure::Sink(crate::error_report(&e)),
                                });
                                shared.downstream_gone.store(true, Ordering::Relaxed);
                                shared.sinks_failed.store(true, Ordering::Relaxed);
                                failure.get_or_insert(e);
                            }
                        }
                    }
                }
            }
            drop(from_model);
            shared.downstream_gone.store(true, Ordering::Relaxed);
            samples.push(sample(started, shared, slot, &sinks.totals));
            let (totals, failure) = sinks.finish(failure);
            (totals, samples, failure)
        });

        let outbox = if newest {
            drop(to_prepare);
            Outbox::Newest(slot)
        } else {
            Outbox::InOrder(to_prepare)
        };
        let recording_frames = recording.is_some();
        let mut reader = SourceStage {
            sync: Synchronizer::new(settings.sync.clone()),
            join: source
                .has_ground_truth()
                .then(|| GroundTruthJoin::new((rig.sync_tolerance_ms * 1e6) as u64)),
            outbox,
            limit: settings.max_sets.unwrap_or(u64::MAX),
            shared,
            skipped: Vec::new(),
            unreadable: Vec::new(),
            notes,
            refused: Default::default(),
            stopped: false,
            going: true,
        };
        let mut waited_for_recorder = Duration::ZERO;
        let end = {
            let _stage = tracing::info_span!("source").entered();
            source.run(&mut |event| {
                if let Some(observer) = observer {
                    match &event {
                        SourceEvent::Frame(frame) => observer.on_frame(frame),
                        SourceEvent::Rejected(rejection) => observer.on_refused(rejection.camera),
                        _ => {}
                    }
                }
                if let SourceEvent::Frame(frame) = &event {
                    shared.frames.fetch_add(1, Ordering::Relaxed);
                    if recording_frames {
                        let frame = frame.clone();
                        let asked = Instant::now();
                        if to_recorder.send(frame).is_err() {
                            return false; // the recorder failed; its error is reported below
                        }
                        waited_for_recorder += asked.elapsed();
                    }
                }
                reader.event(event);
                reader.going && !shared.downstream_gone.load(Ordering::Relaxed)
            })
        };
        reader.finish();
        if recording_frames {
            tracing::info!(
                "the source waited {:.3} s in all for the recorder's queue",
                waited_for_recorder.as_secs_f64()
            );
        }
        let SourceStage {
            sync,
            skipped,
            unreadable,
            stopped,
            outbox,
            ..
        } = reader;
        drop(outbox);
        slot.close();
        drop(to_recorder);
        let recorded = recording
            .map(|writer| writer.join().expect("the writer thread does not panic"))
            .transpose();
        preparing.join().expect("the prepare thread does not panic");
        for worker in modelling {
            worker.join().expect("the model threads do not panic");
        }
        ordering.join().expect("the ordering thread does not panic");
        let sunk = sinking.join().expect("the sink thread does not panic");
        let end = end?;
        let recorded = recorded?;
        let (totals, samples, sink_failure) = sunk;
        tracing::info!(
            "{} sets emitted, {} reconstructed, {} failed",
            shared.emitted.load(Ordering::Relaxed),
            totals.reconstructed,
            totals.failed.len()
        );
        Ok(Driven {
            end,
            sync: sync.report().clone(),
            skipped,
            unreadable,
            emitted: shared.emitted.load(Ordering::Relaxed),
            replaced: slot.replaced(),
            stopped_at_max_sets: stopped,
            totals,
            samples,
            recorded,
            sink_failure: sink_failure.map(|e| crate::error_report(&e)),
            seconds: started.elapsed().as_secs_f64(),
        })
    })
}

/// How much lower than the receiving threads the model's threads run when
/// capture comes first (Linux nice levels: about a tenth of the CPU share
/// against a thread at the normal level).
const COMPUTE_NICENESS: i32 = 10;

/// Where the parallel work of prepare and reconstruct runs: rayon's global
/// pool, or a pool of its own: of `threads` threads (as many as the global
/// one by default), at a lower priority with `capture_first`.
enum Compute {
    Global,
    Own(rayon::ThreadPool),
}

impl Compute {
    fn new(capture_first: bool, threads: Option<usize>) -> Result<Compute> {
        if !capture_first && threads.is_none() {
            return Ok(Compute::Global);
        }
        let mut pool = rayon::ThreadPoolBuilder::new()
            .thread_name(|i| format!("compute-{i}"))
            .num_threads(threads.unwrap_or(0));
        if capture_first {
            pool = pool.start_handler(|_| lower_this_threads_priority());
        }
        Ok(Compute::Own(pool.build()?))
    }

    fn run<T: Send>(&self, work: impl FnOnce() -> T + Send) -> T {
        match self {
            Compute::Global => work(),
            Compute::Own(pool) => pool.install(work),
        }
    }
}

/// Lowers the calling thread's CPU priority by [`COMPUTE_NICENESS`] (a
/// thread's own nice level on Linux; elsewhere, or without permission,
/// nothing changes and that is logged once).
fn lower_this_threads_priority() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain system calls on this thread's id, no memory shared.
        let failed = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            let current = libc::getpriority(libc::PRIO_PROCESS, tid);
            libc::setpriority(libc::PRIO_PROCESS, tid, current + COMPUTE_NICENESS) != 0
        };
        if failed {
            tracing::debug!(
                "cannot lower a compute thread's priority: {}",
                std::io::Error::last_os_error()
            );
        }
    }
}

/// The source's side: frames into the synchronizer, emitted sets through
/// the ground-truth join (when there is truth) to the hand-over, up to the
/// set limit.
struct SourceStage<'a> {
    sync: Synchronizer<ImageData>,
    join: Option<GroundTruthJoin<ImageData>>,
    outbox: Outbox<'a>,
    limit: u64,
    shared: &'a Shared,
    skipped: Vec<SkippedSet>,
    unreadable: Vec<String>,
    /// Where refused frames are noted, when logging to rerun.
    notes: Option<RerunNotes>,
    /// Frames refused so far, per camera and reason.
    refused: BTreeMap<(usize, HeaderProblem), u64>,
    /// The limit was reached.
    stopped: bool,
    /// False once nothing more is wanted from the source.
    going: bool,
}

impl SourceStage<'_> {
    fn event(&mut self, event: SourceEvent) {
        let released = match event {
            SourceEvent::Frame(frame) => {
                let exposure_ns = frame.stamp.exposure_ns;
                let events = self.sync.push(frame.stamp, frame.image);
                self.take(events);
                self.join.as_mut().map(|j| j.frame_read(exposure_ns))
            }
            SourceEvent::GroundTruth {
                trigger,
                exposure_ns,
                vertices,
            } => self
                .join
                .as_mut()
                .map(|j| j.truth_read(trigger, exposure_ns, vertices)),
            SourceEvent::Unreadable(problem) => {
                self.unreadable.push(problem);
                None
            }
            SourceEvent::Rejected(rejection) => {
                self.note_refused(&rejection);
                None
            }
        };
        self.hand_over(released.unwrap_or_default());
        let waiting = self.join.as_ref().map_or(0, |j| j.pending());
        if self.stopped && waiting == 0 {
            self.going = false;
        }
    }

    /// A refused frame in rerun: its camera's count, and its reason the
    /// first time. A failed note is logged, not fatal: the sets matter more.
    fn note_refused(&mut self, rejection: &Rejection) {
        let count = self
            .refused
            .entry((rejection.camera, rejection.problem))
            .or_default();
        *count += 1;
        let first = *count == 1;
        let Some(notes) = &self.notes else { return };
        let refused = self
            .refused
            .iter()
            .filter(|((camera, _), _)| *camera == rejection.camera)
            .map(|(_, n)| n)
            .sum();
        let reason = rejection.problem.to_string();
        let first = first.then_some((reason.as_str(), rejection.detail.as_str()));
        if let Err(e) = notes.frame_refused(rejection.camera, refused, first) {
            tracing::warn!("rerun: cannot log a refused frame: {e:#}");
        }
    }

    /// The source ended (or stopped): the synchronizer's open sets, unless
    /// the limit was reached, and every set still waiting for its truth.
    fn finish(&mut self) {
        if self.going && !self.stopped {
            let events = self.sync.finish();
            self.take(events);
        }
        let released = self.join.as_mut().map(|j| j.finish()).unwrap_or_default();
        self.hand_over(released);
    }

    /// Emitted sets (up to the limit) on to the join or the hand-over;
    /// skipped ones recorded.
    fn take(&mut self, events: Vec<SyncEvent<ImageData>>) {
        for event in events {
            match event {
                SyncEvent::Skipped(s) => self.skipped.push(s),
                SyncEvent::Set(_) if self.shared.emitted.load(Ordering::Relaxed) >= self.limit => {
                    self.stopped = true;
                }
                SyncEvent::Set(set) => {
                    self.shared.emitted.fetch_add(1, Ordering::Relaxed);
                    match self.join.as_mut() {
                        Some(join) => join.push_set(set),
                        None => self.hand_over(vec![(set, None)]),
                    }
                }
            }
        }
    }

    fn hand_over(&mut self, sets: Vec<JoinedSet<ImageData>>) {
        for set in sets {
            if !self.outbox.put((set, Instant::now())) {
                self.going = false;
                return;
            }
        }
    }
}

/// Where the sets stand, for an observer (cheap: no memory trimming).
fn progress_of(shared: &Shared, slot: &LatestSlot<Emitted>, totals: &SinkTotals) -> SetProgress {
    SetProgress {
        emitted: shared.emitted.load(Ordering::Relaxed),
        reconstructed: totals.reconstructed,
        replaced: slot.replaced(),
        failed: totals.failed.len() as u64,
        rss_mib: resident_mib(),
    }
}

fn sample(
    started: Instant,
    shared: &Shared,
    slot: &LatestSlot<Emitted>,
    totals: &SinkTotals,
) -> RunSample {
    return_freed_memory();
    RunSample {
        seconds: started.elapsed().as_secs_f64(),
        frames: shared.frames.load(Ordering::Relaxed),
        sets_emitted: shared.emitted.load(Ordering::Relaxed),
        sets_replaced: slot.replaced(),
        sets_reconstructed: totals.reconstructed,
        rss_mib: resident_mib(),
        heap_mib: heap_in_use_mib(),
    }
}

/// Hands memory the allocator holds but nothing uses back to the system
/// (glibc's `malloc_trim`): a long run's resident size then follows its heap
/// instead of keeping the high-water mark of every arena, which grows in
/// steps whenever the load changes (measured in `docs/soak.md`).
fn return_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free pages of the allocator's arenas.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Heap bytes in use by this process, MiB (glibc's `mallinfo2`: small
/// blocks in use plus mmapped large ones).
pub fn heap_in_use_mib() -> Option<f64> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallinfo2 only reads the allocator's statistics.
        let info = unsafe { libc::mallinfo2() };
        Some((info.uordblks + info.hblkhd) as f64 / (1024.0 * 1024.0))
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        None
    }
}

/// This process's resident set size, MiB (Linux /proc).
pub fn resident_mib() -> Option<f64> {
    process_status_mib("VmRSS:")
}

/// The most memory this process has had resident so far, MiB (Linux /proc).
pub fn peak_resident_mib() -> Option<f64> {
    process_status_mib("VmHWM:")
}

/// A size field of /proc/self/status (in kB there), MiB.
fn process_status_mib(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}
