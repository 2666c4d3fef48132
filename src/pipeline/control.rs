//! Control of a live session over HTTP (`tofu live --control ADDR`): an
//! operator's capture application reads the session's state and starts and
//! stops named takes, each its own MCAP file with the take's name, slate and
//! notes as metadata.
//!
//! - `GET /status`: cameras (frames, refused, trigger gaps, rate), frame
//!   sets, model latency, memory, what is being recorded (JSON);
//! - `POST /takes` with `{"name", "slate", "notes", "operator"}` starts a
//!   take (201; 409 while one runs), `POST /takes/stop` stops it (200, with
//!   what was written; 409 when none runs);
//! - `GET /metrics`: the same counters in Prometheus text format.
//!
//! Bound to a loopback address unless a token is configured; with a token,
//! a request without `Authorization: Bearer TOKEN` gets 401 and changes
//! nothing. The server runs on its own thread (a tokio runtime: network
//! I/O), apart from the capture and compute threads.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use axum::Router;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};

use super::accounting::StageLatencies;
use super::record::{TriggerGaps, record_queue_frames, write_frames};
use crate::frame::Frame;
use crate::recording::{ChunkCompression, ImageFormat, RecordingWriteError};
use crate::rig::Rig;

/// Where the control server listens and who may use it.
#[derive(Debug, Clone)]
pub struct ControlSettings {
    /// Address to bind (loopback unless `token` is set).
    pub address: SocketAddr,
    /// Required as `Authorization: Bearer TOKEN` on every request.
    pub token: Option<String>,
    /// Folder takes are written to (`<name>.mcap`).
    pub takes_dir: PathBuf,
}

/// Why the control server could not start.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// A non-loopback address without a token.
    #[error(
        "--control {0} is reachable from other hosts: give a token (--control-token or TOFU_CONTROL_TOKEN), or bind to 127.0.0.1"
    )]
    OpenWithoutToken(SocketAddr),
    /// The address could not be bound, or the runtime not started.
    #[error("--control {address}: {problem}")]
    Bind {
        /// The address.
        address: SocketAddr,
        /// What failed.
        problem: String,
    },
    /// The takes folder is not usable.
    #[error("takes folder {path}: {problem}")]
    TakesDir {
        /// The folder.
        path: String,
        /// What failed.
        problem: String,
    },
}

/// A take to start: what the operator gave.
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct TakeRequest {
    /// The take's name; also its file name (letters, digits, `-`, `_`, `.`).
    pub name: String,
    /// Slate (scene / shot), free text.
    #[serde(default)]
    pub slate: Option<String>,
    /// Operator notes, free text.
    #[serde(default)]
    pub notes: Option<String>,
    /// Who ran it.
    #[serde(default)]
    pub operator: Option<String>,
}

/// A take being recorded or just finished.
#[derive(Debug, Clone, Serialize)]
pub struct TakeStatus {
    /// What the operator gave.
    #[serde(flatten)]
    pub request: TakeRequest,
    /// Its MCAP file.
    pub path: String,
    /// When it started, ns since the Unix epoch.
    pub started_ns: u64,
    /// Seconds since it started (or its length, once stopped).
    pub seconds: f64,
    /// Frames handed to its writer.
    pub frames: u64,
    /// Frames its writer's queue could not take (counted, not hidden).
    pub dropped: u64,
    /// Frames written per camera (rig order), once stopped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub written: Option<Vec<u64>>,
}

struct ActiveTake {
    status: TakeStatus,
    started: Instant,
    frames: crossbeam_channel::Sender<Frame>,
    writer: std::thread::JoinHandle<Result<Vec<u64>, RecordingWriteError>>,
}

#[derive(Debug, Clone, Default)]
struct CameraState {
    received: u64,
    refused: u64,
    gaps: TriggerGaps,
    /// Arrival times of the last second's frames.
    recent: VecDeque<Instant>,
}

/// How the session's frame sets stand, as the driver last said.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct SetProgress {
    /// Emitted by the synchronizer.
    pub emitted: u64,
    /// Reconstructed.
    pub reconstructed: u64,
    /// Replaced by a newer set before the model was free.
    pub replaced: u64,
    /// Failed.
    pub failed: u64,
    /// Resident memory, MiB.
    pub rss_mib: Option<f64>,
}

/// What a live session shares with its control server: fed by the source
/// (every frame) and the sinks (every set), read by requests.
pub struct SessionState {
    rig: Rig,
    started: Instant,
    cameras: Mutex<Vec<CameraState>>,
    sets: Mutex<(SetProgress, Option<StageLatencies>)>,
    take: Mutex<Option<ActiveTake>>,
    /// Takes stopped so far, in order.
    finished: Mutex<Vec<TakeStatus>>,
    /// The session-wide recording (`--record`), if any.
    session_recording: Option<String>,
}

impl SessionState {
    /// The state of a session on `rig`.
    pub fn new(rig: &Rig, session_recording: Option<String>) -> SessionState {
        SessionState {
            rig: rig.clone(),
            started: Instant::now(),
            cameras: Mutex::new(vec![CameraState::default(); rig.cameras.len()]),
            sets: Mutex::new((SetProgress::default(), None)),
            take: Mutex::new(None),
            finished: Mutex::new(Vec::new()),
            session_recording,
        }
    }

    /// A frame received: counted, and handed to the running take.
    pub fn on_frame(&self, frame: &Frame) {
        let now = Instant::now();
        {
            let mut cameras = self.cameras.lock().expect("not poisoned");
            if let Some(camera) = cameras.get_mut(frame.stamp.camera) {
                camera.received += 1;
                camera.gaps.add(frame.stamp.trigger);
                camera.recent.push_back(now);
                while camera
                    .recent
                    .front()
                    .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1))
                {
                    camera.recent.pop_front();
                }
            }
        }
        if let Some(take) = self.take.lock().expect("not poisoned").as_mut() {
            take.status.frames += 1;
            if take.frames.try_send(frame.clone()).is_err() {
                take.status.dropped += 1;
            }
        }
    }

    /// A frame refused for its header.
    pub fn on_refused(&self, camera: usize) {
        if let Some(camera) = self.cameras.lock().expect("not poisoned").get_mut(camera) {
            camera.refused += 1;
        }
    }

    /// Where the frame sets stand.
    pub fn on_sets(&self, progress: SetProgress, latencies: Option<StageLatencies>) {
        let mut sets = self.sets.lock().expect("not poisoned");
        sets.0 = progress;
        if latencies.is_some() {
            sets.1 = latencies;
        }
    }

    /// Starts a take into `dir`.
    fn start_take(
        &self,
        request: TakeRequest,
        dir: &std::path::Path,
    ) -> Result<TakeStatus, (StatusCode, String)> {
        let valid = !request.name.is_empty()
            && request.name.len() <= 128
            && !request.name.starts_with('.')
            && request
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
        if !valid {
            return Err((
                StatusCode::BAD_REQUEST,
                format!(
                    "take name `{}`: 1–128 letters, digits, `-`, `_` or `.` (it names the file), not starting with `.`",
                    request.name
                ),
            ));
        }
        let mut take = self.take.lock().expect("not poisoned");
        if let Some(running) = take.as_ref() {
            return Err((
                StatusCode::CONFLICT,
                format!(
                    "take `{}` is being recorded: stop it first",
                    running.status.request.name
                ),
            ));
        }
        let path = dir.join(format!("{}.mcap", request.name));
        if path.exists() {
            return Err((
                StatusCode::CONFLICT,
                format!("{} exists: takes are never overwritten", path.display()),
            ));
        }
        let mut metadata = BTreeMap::from([("name".to_string(), request.name.clone())]);
        for (key, value) in [
            ("slate", &request.slate),
            ("notes", &request.notes),
            ("operator", &request.operator),
        ] {
            if let Some(value) = value {
                metadata.insert(key.to_string(), value.clone());
            }
        }
        let started_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        metadata.insert("started_ns".to_string(), started_ns.to_string());
        let (sender, receiver) = crossbeam_channel::bounded(record_queue_frames(&self.rig));
        let rig = self.rig.clone();
        let file = path.clone();
        let writer = std::thread::Builder::new()
            .name("take-writer".into())
            .spawn(move || {
                write_frames(
                    &file,
                    &rig,
                    ImageFormat::Raw,
                    ChunkCompression::Lz4,
                    receiver,
                    Some(("take", &metadata)),
                )
            })
            .map_err(|e| {
                (
                    StatusCode::INTERNAL_SERVER_ERROR,
                    format!("cannot start the take's writer: {e}"),
                )
            })?;
        let status = TakeStatus {
            request,
            path: path.display().to_string(),
            started_ns,
            seconds: 0.0,
            frames: 0,
            dropped: 0,
            written: None,
        };
        tracing::info!(
            "take `{}` started into {}",
            status.request.name,
            status.path
        );
        *take = Some(ActiveTake {
            status: status.clone(),
            started: Instant::now(),
            frames: sender,
            writer,
        });
        Ok(status)
    }

    /// Stops the running take, closing its file; what it wrote.
    pub fn stop_take(&self) -> Result<TakeStatus, (StatusCode, String)> {
        let active = self.take.lock().expect("not poisoned").take();
        let Some(ActiveTake {
            mut status,
            started,
            frames,
            writer,
        }) = active
        else {
            return Err((
                StatusCode::CONFLICT,
                "no take is being recorded".to_string(),
            ));
        };
        drop(frames); // the writer drains its queue and closes the file
        status.seconds = started.elapsed().as_secs_f64();
        match writer.join().expect("the take writer does not panic") {
            Ok(written) => {
                tracing::info!(
                    "take `{}` stopped: {} frames written to {}",
                    status.request.name,
                    written.iter().sum::<u64>(),
                    status.path
                );
                status.written = Some(written);
                self.finished
                    .lock()
                    .expect("not poisoned")
                    .push(status.clone());
                Ok(status)
            }
            Err(e) => Err((
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("take `{}`: {e}", status.request.name),
            )),
        }
    }

    /// Ends the session: a take still running is stopped (its file
    /// closed); every take of the session, in order.
    pub fn finish(&self) -> Vec<TakeStatus> {
        if self.take.lock().expect("not poisoned").is_some()
            && let Err((_, e)) = self.stop_take()
        {
            tracing::error!("{e}");
        }
        self.finished.lock().expect("not poisoned").clone()
    }

    fn status(&self) -> Status {
        let cameras = self.cameras.lock().expect("not poisoned");
        let (sets, latencies) = *self.sets.lock().expect("not poisoned");
        let take = self
            .take
            .lock()
            .expect("not poisoned")
            .as_ref()
            .map(|t| TakeStatus {
                seconds: t.started.elapsed().as_secs_f64(),
                ..t.status.clone()
            });
        Status {
            rig: self.rig.name.clone(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            cameras: self
                .rig
                .cameras
                .iter()
                .zip(cameras.iter())
                .map(|(c, s)| CameraStatus {
                    name: c.name.clone(),
                    received: s.received,
                    refused: s.refused,
                    trigger_gaps: s.gaps.gaps,
                    fps: s.recent.len() as f64,
                })
                .collect(),
            sets,
            latency: latencies,
            recording: RecordingStatus {
                session: self.session_recording.clone(),
                take,
            },
        }
    }
}

#[derive(Debug, Serialize)]
struct CameraStatus {
    name: String,
    received: u64,
    refused: u64,
    trigger_gaps: u64,
    /// Frames received in the last second.
    fps: f64,
}

#[derive(Debug, Serialize)]
struct RecordingStatus {
    /// The session-wide recording (`--record`).
    session: Option<String>,
    /// The take being recorded.
    take: Option<TakeStatus>,
}

#[derive(Debug, Serialize)]
struct Status {
    rig: String,
    uptime_s: f64,
    cameras: Vec<CameraStatus>,
    sets: SetProgress,
    /// Per-stage latencies over the reconstructed sets (the model's is `reconstruct`).
    latency: Option<StageLatencies>,
    recording: RecordingStatus,
}

impl Status {
    /// Prometheus text exposition format.
    fn metrics(&self) -> String {
        let per_camera = |value: fn(&CameraStatus) -> f64| {
            self.cameras
                .iter()
                .map(|c| (format!("{{camera=\"{}\"}}", c.name), value(c)))
                .collect()
        };
        let one = |value: f64| vec![(String::new(), value)];
        let take = self.recording.take.as_ref();
        let model = self.latency.and_then(|l| l.reconstruct);
        // (name, type, help, samples); a family without samples is left out.
        #[rustfmt::skip]
        let families: Vec<(&str, &str, &str, Vec<(String, f64)>)> = vec![
            ("tofu_frames_received_total", "counter", "Frames received per camera.", per_camera(|c| c.received as f64)),
            ("tofu_frames_refused_total", "counter", "Frames refused for their header per camera.", per_camera(|c| c.refused as f64)),
            ("tofu_trigger_gaps_total", "counter", "Triggers missed between consecutive frames per camera.", per_camera(|c| c.trigger_gaps as f64)),
            ("tofu_camera_fps", "gauge", "Frames received in the last second per camera.", per_camera(|c| c.fps)),
            ("tofu_sets_emitted_total", "counter", "Frame sets emitted by the synchronizer.", one(self.sets.emitted as f64)),
            ("tofu_sets_reconstructed_total", "counter", "Frame sets reconstructed.", one(self.sets.reconstructed as f64)),
            ("tofu_sets_replaced_total", "counter", "Frame sets replaced by newer ones before the model was free.", one(self.sets.replaced as f64)),
            ("tofu_sets_failed_total", "counter", "Frame sets that failed.", one(self.sets.failed as f64)),
            ("tofu_model_latency_p50_seconds", "gauge", "Median model time per set.", model.map_or_else(Vec::new, |m| one(m.p50_ms / 1e3))),
            ("tofu_model_latency_p95_seconds", "gauge", "95th percentile model time per set.", model.map_or_else(Vec::new, |m| one(m.p95_ms / 1e3))),
            ("tofu_resident_memory_bytes", "gauge", "Resident memory of the process.", self.sets.rss_mib.map_or_else(Vec::new, |mib| one(mib * 1024.0 * 1024.0))),
            ("tofu_take_recording", "gauge", "1 while a take is being recorded.", one(if take.is_some() { 1.0 } else { 0.0 })),
            ("tofu_take_frames_total", "counter", "Frames handed to the current take.", one(take.map_or(0.0, |t| t.frames as f64))),
            ("tofu_take_frames_dropped_total", "counter", "Frames the current take's writer could not take.", one(take.map_or(0.0, |t| t.dropped as f64))),
        ];
        let mut out = String::new();
        for (name, kind, help, samples) in families.into_iter().filter(|f| !f.3.is_empty()) {
            out.push_str(&format!("# HELP {name} {help}\n# TYPE {name} {kind}\n"));
            for (labels, value) in samples {
                out.push_str(&format!("{name}{labels} {value}\n"));
            }
        }
        out
    }
}

impl std::fmt::Debug for SessionState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionState")
            .field("rig", &self.rig.name)
            .field("uptime_s", &self.started.elapsed().as_secs_f64())
            .finish_non_exhaustive()
    }
}

/// A running control server; stopping it (or dropping it) ends it.
pub struct ControlServer {
    address: SocketAddr,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

struct Control {
    state: Arc<SessionState>,
    token: Option<String>,
    takes_dir: PathBuf,
}

impl ControlServer {
    /// Binds `settings.address` and serves `state` until stopped.
    pub fn start(
        settings: &ControlSettings,
        state: Arc<SessionState>,
    ) -> Result<ControlServer, ControlError> {
        let address = settings.address;
        if !address.ip().is_loopback() && settings.token.is_none() {
            return Err(ControlError::OpenWithoutToken(address));
        }
        std::fs::create_dir_all(&settings.takes_dir).map_err(|e| ControlError::TakesDir {
            path: settings.takes_dir.display().to_string(),
            problem: e.to_string(),
        })?;
        let bind = |problem: String| ControlError::Bind { address, problem };
        let listener = std::net::TcpListener::bind(address).map_err(|e| bind(e.to_string()))?;
        let address = listener.local_addr().map_err(|e| bind(e.to_string()))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| bind(e.to_string()))?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| bind(format!("cannot start the server's runtime: {e}")))?;
        let control = Arc::new(Control {
            state,
            token: settings.token.clone(),
            takes_dir: settings.takes_dir.clone(),
        });
        let app = Router::new()
            .route("/status", get(get_status))
            .route("/metrics", get(get_metrics))
            .route("/takes", post(post_take))
            .route("/takes/stop", post(post_stop))
            .with_state(control);
        let (shutdown, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("control".into())
            .spawn(move || {
                runtime.block_on(async move {
                    let listener = match tokio::net::TcpListener::from_std(listener) {
                        Ok(listener) => listener,
                        Err(e) => return tracing::error!("control server: {e}"),
                    };
                    let served = axum::serve(listener, app)
                        .with_graceful_shutdown(async move {
                            let _ = stopped.await;
                        })
                        .await;
                    if let Err(e) = served {
                        tracing::error!("control server: {e}");
                    }
                })
            })
            .map_err(|e| bind(format!("cannot start the server's thread: {e}")))?;
        tracing::info!("control server on http://{address}");
        Ok(ControlServer {
            address,
            shutdown: Some(shutdown),
            thread: Some(thread),
        })
    }

    /// The address it listens on.
    pub fn address(&self) -> SocketAddr {
        self.address
    }
}

impl Drop for ControlServer {
    fn drop(&mut self) {
        if let Some(shutdown) = self.shutdown.take() {
            let _ = shutdown.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// 401 unless the request carries the configured token.
fn refused_without_token(control: &Control, headers: &HeaderMap) -> Option<Response> {
    let token = control.token.as_ref()?;
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    (given != Some(token.as_str())).then(|| {
        (
            StatusCode::UNAUTHORIZED,
            [(header::WWW_AUTHENTICATE, "Bearer")],
            "a valid `Authorization: Bearer TOKEN` header is needed\n",
        )
            .into_response()
    })
}

fn error_response((status, message): (StatusCode, String)) -> Response {
    (status, axum::Json(serde_json::json!({ "error": message }))).into_response()
}

async fn get_status(State(control): State<Arc<Control>>, headers: HeaderMap) -> Response {
    if let Some(refused) = refused_without_token(&control, &headers) {
        return refused;
    }
    axum::Json(control.state.status()).into_response()
}

async fn get_metrics(State(control): State<Arc<Control>>, headers: HeaderMap) -> Response {
    if let Some(refused) = refused_without_token(&control, &headers) {
        return refused;
    }
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        control.state.status().metrics(),
    )
        .into_response()
}

async fn post_take(
    State(control): State<Arc<Control>>,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    if let Some(refused) = refused_without_token(&control, &headers) {
        return refused;
    }
    let request: TakeRequest = match serde_json::from_slice(&body) {
        Ok(request) => request,
        Err(e) => {
            return error_response((
                StatusCode::BAD_REQUEST,
                format!(
                    "the body must be JSON {{\"name\", \"slate\", \"notes\", \"operator\"}}: {e}"
                ),
            ));
        }
    };
    match control.state.start_take(request, &control.takes_dir) {
        Ok(take) => (StatusCode::CREATED, axum::Json(take)).into_response(),
        Err(e) => error_response(e),
    }
}

async fn post_stop(State(control): State<Arc<Control>>, headers: HeaderMap) -> Response {
    if let Some(refused) = refused_without_token(&control, &headers) {
        return refused;
    }
    // Closing the file waits for its writer: off the server's thread.
    let state = control.state.clone();
    match tokio::task::spawn_blocking(move || state.stop_take()).await {
        Ok(Ok(take)) => axum::Json(take).into_response(),
        Ok(Err(e)) => error_response(e),
        Err(e) => error_response((StatusCode::INTERNAL_SERVER_ERROR, e.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_address_other_hosts_reach_needs_a_token() {
        let rig = Rig::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/sparse-4cam.toml"
        )))
        .expect("shipped rig");
        let dir = tempfile::tempdir().expect("temporary folder");
        let settings = |address: &str, token: Option<&str>| ControlSettings {
            address: address.parse().expect("address"),
            token: token.map(str::to_string),
            takes_dir: dir.path().to_path_buf(),
        };
        let state = Arc::new(SessionState::new(&rig, None));
        let refused = ControlServer::start(&settings("0.0.0.0:0", None), state.clone());
        assert!(matches!(refused, Err(ControlError::OpenWithoutToken(_))));
        let open = ControlServer::start(&settings("0.0.0.0:0", Some("t")), state.clone());
        assert!(open.is_ok());
        let local = ControlServer::start(&settings("127.0.0.1:0", None), state).expect("loopback");
        assert!(local.address().ip().is_loopback() && local.address().port() != 0);
    }

    #[test]
    fn take_names_are_file_names_and_one_take_runs_at_a_time() {
        let rig = Rig::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/sparse-4cam.toml"
        )))
        .expect("shipped rig");
        let dir = tempfile::tempdir().expect("temporary folder");
        let state = SessionState::new(&rig, None);
        let take = |name: &str| TakeRequest {
            name: name.into(),
            slate: None,
            notes: None,
            operator: None,
        };
        for bad in ["", "../escape", ".hidden", "a b"] {
            let refused = state.start_take(take(bad), dir.path()).unwrap_err();
            assert_eq!(refused.0, StatusCode::BAD_REQUEST, "{bad}");
        }
        state
            .start_take(take("t1"), dir.path())
            .expect("first take");
        assert_eq!(
            state.start_take(take("t2"), dir.path()).unwrap_err().0,
            StatusCode::CONFLICT
        );
        let stopped = state.stop_take().expect("stopped");
        assert_eq!(stopped.written.as_deref(), Some(&[0u64, 0, 0, 0][..]));
        assert_eq!(state.stop_take().unwrap_err().0, StatusCode::CONFLICT);
        // Never overwritten.
        assert_eq!(
            state.start_take(take("t1"), dir.path()).unwrap_err().0,
            StatusCode::CONFLICT
        );
    }
}
