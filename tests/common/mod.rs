//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use tofu_rig::rig::Rig;

/// The median of `values` (the upper one of an even count).
pub fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// The repository root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A file under `tests/data/`.
pub fn test_data(relative: &str) -> PathBuf {
    repo_root().join("tests/data").join(relative)
}

/// A file under `rig-config/`.
pub fn rig_config(name: &str) -> PathBuf {
    repo_root().join("rig-config").join(name)
}

/// The face model folder (beside the repository, or `$TOFU_FACE_MODEL`).
pub fn face_model_dir() -> PathBuf {
    std::env::var_os("TOFU_FACE_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("../shared/facemodel/ict-facekit"))
}

/// The face model, loaded once per test binary.
pub fn face_model() -> &'static tofu_rig::synth::FaceModel {
    static MODEL: std::sync::OnceLock<tofu_rig::synth::FaceModel> = std::sync::OnceLock::new();
    MODEL.get_or_init(|| {
        tofu_rig::synth::FaceModel::load(&face_model_dir()).expect("face model loads")
    })
}

/// The reference-parity fixture folder (beside the repository).
pub fn parity_fixture_dir() -> PathBuf {
    repo_root().join("../shared/fixtures/tofu-reference-parity")
}

/// A shipped rig under a name of its own, saved into `dir`: a test's
/// iceoryx2 services cannot meet another run's.
pub fn rig_of_its_own(shipped: &str, purpose: &str, dir: &Path) -> Result<(Rig, PathBuf)> {
    let mut rig = Rig::load(&rig_config(shipped))?;
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)?
        .as_nanos();
    rig.name = format!("{purpose}-{}-{nanos}", std::process::id());
    let path = dir.join("rig.toml");
    rig.save(&path)?;
    Ok((rig, path))
}

/// A child process whose stdout and stderr are read as it runs (a full pipe
/// would block a chatty child), killed if the test fails while it runs.
pub struct Reaped {
    pub child: Child,
    output: Option<(Drain, Drain)>,
}

type Drain = std::thread::JoinHandle<Vec<u8>>;

fn drain(pipe: Option<impl std::io::Read + Send + 'static>) -> Drain {
    std::thread::spawn(move || {
        let mut bytes = Vec::new();
        if let Some(mut pipe) = pipe {
            let _ = pipe.read_to_end(&mut bytes);
        }
        bytes
    })
}

impl Reaped {
    /// Spawns `command` with its stdout and stderr captured.
    pub fn spawn(command: &mut std::process::Command) -> Result<Reaped> {
        let mut child = command
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()?;
        let output = (drain(child.stdout.take()), drain(child.stderr.take()));
        Ok(Reaped {
            child,
            output: Some(output),
        })
    }
}

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Waits for a child with a deadline (a watchdog: never hang CI).
pub fn wait_with_deadline(
    child: &mut Reaped,
    limit: Duration,
    what: &str,
) -> Result<std::process::Output> {
    let deadline = Instant::now() + limit;
    while child.child.try_wait()?.is_none() {
        if Instant::now() > deadline {
            bail!("{what} did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = child.child.wait()?;
    let (stdout, stderr) = child
        .output
        .take()
        .with_context(|| format!("{what} was waited for already"))?;
    let joined = |d: Drain| d.join().unwrap_or_default();
    Ok(std::process::Output {
        status,
        stdout: joined(stdout),
        stderr: joined(stderr),
    })
}

/// A finished child's stdout, if it succeeded; else its status and both
/// outputs as the error.
pub fn succeeded(output: &std::process::Output, what: &str) -> Result<String> {
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    anyhow::ensure!(
        output.status.success(),
        "{what} failed ({}): {stdout}\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    Ok(stdout)
}

/// `rig-sim` on `rig_path` (2 rendered frames, `seed`) with `args`, its
/// output captured.
pub fn rig_sim(rig_path: &Path, seed: u64, args: &[&str]) -> Result<Reaped> {
    Reaped::spawn(
        std::process::Command::new(env!("CARGO_BIN_EXE_rig-sim"))
            .arg("--rig")
            .arg(rig_path)
            .args(["--rendered-frames", "2", "--seed", &seed.to_string()])
            .args(args)
            .env("TOFU_FACE_MODEL", face_model_dir()),
    )
}
