//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use tofu_rig::rig::Rig;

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

/// Kills a child left running when the test fails.
pub struct Reaped(pub Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Waits for a child with a deadline (a watchdog: never hang CI).
pub fn wait_with_deadline(
    child: &mut Reaped,
    limit: Duration,
    what: &str,
) -> Result<std::process::Output> {
    let deadline = Instant::now() + limit;
    while child.0.try_wait()?.is_none() {
        if Instant::now() > deadline {
            bail!("{what} did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut stdout = String::new();
    let mut stderr = String::new();
    use std::io::Read;
    if let Some(mut out) = child.0.stdout.take() {
        out.read_to_string(&mut stdout)?;
    }
    if let Some(mut err) = child.0.stderr.take() {
        err.read_to_string(&mut stderr)?;
    }
    let status = child.0.wait()?;
    Ok(std::process::Output {
        status,
        stdout: stdout.into_bytes(),
        stderr: stderr.into_bytes(),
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
    Ok(Reaped(
        std::process::Command::new(env!("CARGO_BIN_EXE_rig-sim"))
            .arg("--rig")
            .arg(rig_path)
            .args(["--rendered-frames", "2", "--seed", &seed.to_string()])
            .args(args)
            .env("TOFU_FACE_MODEL", face_model_dir())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()?,
    ))
}
