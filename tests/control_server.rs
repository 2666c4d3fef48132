//! Session control of `tofu live` over HTTP, with a real HTTP client: status,
//! a named take started and stopped (its own MCAP file with its metadata),
//! Prometheus metrics, and requests without the token refused, changing
//! nothing.

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, ensure};
use common::{Reaped, succeeded, wait_with_deadline};
use tofu_rig::recording::Recording;

const TOKEN: &str = "s3cret-token";

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(30)))
        .build()
        .into()
}

fn get(agent: &ureq::Agent, url: &str, token: Option<&str>) -> Result<(u16, String)> {
    let mut request = agent.get(url);
    if let Some(token) = token {
        request = request.header("Authorization", &format!("Bearer {token}"));
    }
    let mut response = request.call()?;
    Ok((
        response.status().as_u16(),
        response.body_mut().read_to_string()?,
    ))
}

fn post(
    agent: &ureq::Agent,
    url: &str,
    token: Option<&str>,
    body: serde_json::Value,
) -> Result<(u16, String)> {
    let mut request = agent.post(url);
    if let Some(token) = token {
        request = request.header("Authorization", &format!("Bearer {token}"));
    }
    let mut response = request.send_json(body)?;
    Ok((
        response.status().as_u16(),
        response.body_mut().read_to_string()?,
    ))
}

#[test]
fn an_operator_starts_and_stops_a_named_take_and_nobody_else_can() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (rig, rig_path) = common::rig_of_its_own("sparse-4cam.toml", "control", dir.path())?;
    let rig_arg = rig_path.to_str().context("path")?;
    let takes = dir.path().join("takes");
    let report = dir.path().join("live.json");
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let base = format!("http://127.0.0.1:{port}");
    let mut live = Reaped::spawn(
        Command::new(env!("CARGO_BIN_EXE_tofu"))
            .current_dir(common::repo_root())
            .args([
                "live",
                "--rig",
                rig_arg,
                "--no-surface-sweep",
                "--idle-timeout-s",
                "3",
            ])
            .args([
                "--control",
                &format!("127.0.0.1:{port}"),
                "--control-token",
                TOKEN,
            ])
            .arg("--takes-dir")
            .arg(&takes)
            .arg("--report")
            .arg(&report),
    )?;
    let agent = agent();
    let deadline = Instant::now() + Duration::from_secs(60);
    while get(&agent, &format!("{base}/status"), Some(TOKEN)).is_err() {
        ensure!(
            Instant::now() < deadline,
            "the control server never answered"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut cameras = common::rig_sim(
        &rig_path,
        1,
        &["--triggers", "240", "--wait-subscribers", "1"],
    )?;

    // Without the token (or with another), nothing is told and nothing changes.
    let take = serde_json::json!({
        "name": "take-01", "slate": "sc1-sh2", "notes": "wide jaw, then blinks", "operator": "ana"
    });
    for token in [None, Some("wrong")] {
        ensure!(
            get(&agent, &format!("{base}/status"), token)?.0 == 401,
            "status without the token"
        );
        ensure!(
            get(&agent, &format!("{base}/metrics"), token)?.0 == 401,
            "metrics without the token"
        );
        ensure!(
            post(&agent, &format!("{base}/takes"), token, take.clone())?.0 == 401,
            "take without the token"
        );
        ensure!(
            post(
                &agent,
                &format!("{base}/takes/stop"),
                token,
                serde_json::json!({})
            )?
            .0 == 401,
            "stop without the token"
        );
    }
    ensure!(
        !takes.join("take-01.mcap").exists(),
        "a refused request started a take"
    );

    // Wait for frames, then a take.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let (_, body) = get(&agent, &format!("{base}/status"), Some(TOKEN))?;
        let status: serde_json::Value = serde_json::from_str(&body)?;
        if status["cameras"][0]["received"].as_u64().unwrap_or(0) > 0 {
            break;
        }
        ensure!(Instant::now() < deadline, "no frames: {body}");
        std::thread::sleep(Duration::from_millis(100));
    }
    let (code, body) = post(&agent, &format!("{base}/takes"), Some(TOKEN), take.clone())?;
    ensure!(code == 201, "start: {code} {body}");
    let (code, body) = post(&agent, &format!("{base}/takes"), Some(TOKEN), take.clone())?;
    ensure!(code == 409, "a second take while one runs: {code} {body}");
    std::thread::sleep(Duration::from_secs(2));
    let (code, body) = get(&agent, &format!("{base}/status"), Some(TOKEN))?;
    ensure!(code == 200, "status: {code} {body}");
    let status: serde_json::Value = serde_json::from_str(&body)?;
    ensure!(status["recording"]["take"]["name"] == "take-01", "{body}");
    ensure!(
        status["recording"]["take"]["frames"].as_u64().unwrap_or(0) > 0,
        "{body}"
    );
    ensure!(
        status["cameras"].as_array().map(Vec::len) == Some(rig.cameras.len()),
        "{body}"
    );
    let (code, metrics) = get(&agent, &format!("{base}/metrics"), Some(TOKEN))?;
    ensure!(code == 200, "metrics: {code}");
    for expected in [
        "# TYPE tofu_frames_received_total counter",
        &format!(
            "tofu_frames_received_total{{camera=\"{}\"}}",
            rig.cameras[0].name
        ),
        "tofu_sets_emitted_total ",
        "tofu_take_recording 1",
    ] {
        ensure!(
            metrics.contains(expected),
            "`{expected}` not in the metrics:\n{metrics}"
        );
    }
    let (code, body) = post(
        &agent,
        &format!("{base}/takes/stop"),
        Some(TOKEN),
        serde_json::json!({}),
    )?;
    ensure!(code == 200, "stop: {code} {body}");
    let stopped: serde_json::Value = serde_json::from_str(&body)?;
    let written: u64 = stopped["written"]
        .as_array()
        .context("written per camera")?
        .iter()
        .filter_map(serde_json::Value::as_u64)
        .sum();
    ensure!(written > 0, "nothing written: {body}");
    let (code, _) = post(
        &agent,
        &format!("{base}/takes/stop"),
        Some(TOKEN),
        serde_json::json!({}),
    )?;
    ensure!(code == 409, "stopping twice");

    // The take's file: its frames and the operator's metadata.
    let path = takes.join("take-01.mcap");
    let recording = Recording::open(&path, Some(&rig))?;
    ensure!(
        recording.image_counts().iter().sum::<u64>() == written,
        "frames in the take's file"
    );
    let bytes = std::fs::read(&path)?;
    let metadata = mcap::read::LinearReader::new(&bytes)?
        .filter_map(|record| match record {
            Ok(mcap::records::Record::Metadata(m)) if m.name == "take" => Some(m.metadata),
            _ => None,
        })
        .next()
        .context("the take's metadata record")?;
    for (key, value) in [
        ("name", "take-01"),
        ("slate", "sc1-sh2"),
        ("operator", "ana"),
    ] {
        ensure!(
            metadata.get(key).map(String::as_str) == Some(value),
            "{key}: {metadata:?}"
        );
    }

    succeeded(
        &wait_with_deadline(&mut cameras, Duration::from_secs(120), "rig-sim")?,
        "rig-sim",
    )?;
    let stdout = succeeded(
        &wait_with_deadline(&mut live, Duration::from_secs(120), "tofu live")?,
        "tofu live",
    )?;
    ensure!(
        stdout.contains("take `take-01`"),
        "the summary names the take:\n{stdout}"
    );
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report)?)?;
    ensure!(
        summary["takes"][0]["name"] == "take-01",
        "the report lists the take"
    );
    Ok(())
}
