//! `rig check` and `rig import`: rig descriptions validated and made from
//! calibration files.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use nalgebra::{Point3, Vector3};
use tofu_rig::rig::import::{self, LengthUnit, RigSettings};
use tofu_rig::rig::{self, Rig};

#[derive(Subcommand)]
pub enum RigCommand {
    /// Load and validate a rig TOML, then print its cameras and coverage.
    Check {
        /// Rig description (rig-config/*.toml).
        rig: PathBuf,
    },
    /// Convert calibration files into a rig TOML (validated, then summarised).
    Import(ImportArgs),
}

pub fn run(command: RigCommand) -> anyhow::Result<()> {
    match command {
        RigCommand::Check { rig } => {
            let rig = Rig::load(&rig)?;
            print!("{}", rig::check_report(&rig));
            Ok(())
        }
        RigCommand::Import(args) => import_rig(args),
    }
}

#[derive(Args)]
pub struct ImportArgs {
    /// Calibration files: one reference calibration JSON (all cameras), or one
    /// OpenCV/ROS CameraInfo YAML per camera.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output rig TOML.
    #[arg(short, long)]
    output: PathBuf,
    /// Unit of the translations in the inputs [default: cm for reference JSON, m for YAML].
    #[arg(long)]
    units: Option<LengthUnit>,
    /// Rig name [default: the output file stem].
    #[arg(long)]
    name: Option<String>,
    /// Nominal frame rate, frames per second.
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    /// Largest timestamp spread of one frame set, milliseconds.
    #[arg(long, default_value_t = 1.0)]
    sync_tolerance_ms: f64,
    /// Fewest views to reconstruct a frame set [default: half the cameras, at least 2].
    #[arg(long)]
    min_views: Option<usize>,
    /// Capture volume centre "x,y,z" in metres [default: where the optical axes converge].
    #[arg(long, value_parser = parse_vector)]
    volume_centre: Option<Vector3<f64>>,
    /// Capture volume size "x,y,z" in metres.
    #[arg(long, value_parser = parse_vector, default_value = "0.3,0.3,0.3")]
    volume_size: Vector3<f64>,
}

fn parse_vector(text: &str) -> Result<Vector3<f64>, String> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("expected three comma-separated numbers: {e}"))?;
    match values[..] {
        [x, y, z] => Ok(Vector3::new(x, y, z)),
        _ => Err(format!(
            "expected three comma-separated numbers, got {}",
            values.len()
        )),
    }
}

fn import_rig(args: ImportArgs) -> anyhow::Result<()> {
    let is_json = |p: &PathBuf| {
        p.extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("json"))
    };
    let cameras = if args.inputs.iter().all(is_json) {
        if args.inputs.len() != 1 {
            bail!(
                "give one reference calibration JSON (it holds all cameras), got {}",
                args.inputs.len()
            );
        }
        let unit = args.units.unwrap_or(LengthUnit::Centimetre);
        import::cameras_from_reference_json(&args.inputs[0], unit)?
    } else if args.inputs.iter().any(is_json) {
        bail!(
            "mix of JSON and YAML inputs: import either one reference JSON or CameraInfo YAML files"
        );
    } else {
        let unit = args.units.unwrap_or(LengthUnit::Metre);
        args.inputs
            .iter()
            .map(|path| import::camera_from_camera_info_yaml(path, unit))
            .collect::<Result<Vec<_>, _>>()?
    };
    let name = args.name.unwrap_or_else(|| {
        args.output
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "imported".into())
    });
    let settings = RigSettings {
        name,
        fps: args.fps,
        sync_tolerance_ms: args.sync_tolerance_ms,
        min_views: args.min_views,
        volume_centre_m: args.volume_centre.map(Point3::from),
        volume_size_m: args.volume_size,
    };
    let inputs: Vec<String> = args
        .inputs
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    let rig = import::assemble_rig(cameras, &settings, &inputs.join(", "))?;
    rig.save(&args.output)
        .with_context(|| format!("writing {}", args.output.display()))?;
    println!("wrote {}", args.output.display());
    print!("{}", rig::check_report(&rig));
    Ok(())
}
