//! `synth sheet` and `synth record`: the synthetic capture rig rendered into
//! a contact sheet or a recording with ground truth.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};

use super::args::SyntheticRigArgs;
use super::reconstruct::image_format;

#[derive(Subcommand)]
pub enum SynthCommand {
    /// Render one frame of a sampled subject in every view into a contact sheet PNG.
    Sheet(SheetArgs),
    /// Render a 30 fps performance and write it as an MCAP recording with ground truth.
    Record(RecordArgs),
}

pub fn run(command: SynthCommand) -> anyhow::Result<()> {
    match command {
        SynthCommand::Sheet(args) => sheet(args),
        SynthCommand::Record(args) => record(args),
    }
}

#[derive(Args)]
pub struct RecordArgs {
    #[command(flatten)]
    synthetic: SyntheticRigArgs,
    /// Seed of the subject (identity and appearance).
    #[arg(long, default_value_t = 1)]
    subject_seed: u64,
    /// Seed of the performance (expressions, motion, noise, faults).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Length, seconds.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Frame rate [default: the rig's].
    #[arg(long)]
    fps: Option<f64>,
    /// Image storage: jpeg, png (lossless) or raw (rgb8).
    #[arg(long, default_value = "jpeg", value_parser = ["jpeg", "png", "raw"])]
    format: String,
    /// JPEG quality (1–100).
    #[arg(long, default_value_t = 85)]
    quality: u8,
    /// Sensor noise, 8-bit units.
    #[arg(long, default_value_t = 1.5)]
    noise: f32,
    /// Per-camera clock offset, drawn from ±this, ms.
    #[arg(long, default_value_t = 0.0)]
    clock_offset_ms: f64,
    /// Per-image timestamp jitter, drawn from ±this, ms.
    #[arg(long, default_value_t = 0.0)]
    jitter_ms: f64,
    /// Probability of dropping each image.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Leave trigger counters out (frames then match by time only).
    #[arg(long)]
    no_trigger: bool,
    /// Per-camera exposure gains drawn from 1 ± this.
    #[arg(long, default_value_t = 0.0)]
    exposure_spread: f32,
    /// Output MCAP file.
    #[arg(short, long)]
    output: PathBuf,
}

fn record(args: RecordArgs) -> anyhow::Result<()> {
    use tofu_rig::synth::faults::TimingFaults;
    use tofu_rig::synth::record::{RecordSpec, record_synthetic};
    use tofu_rig::synth::sequence::PerformanceSpec;

    let (rig, model) = args.synthetic.load()?;
    let fps = args.fps.unwrap_or(rig.fps);
    if !(fps.is_finite() && fps > 0.0 && args.seconds.is_finite() && args.seconds > 0.0) {
        bail!(
            "--fps and --seconds must be positive (got {fps} fps, {} s)",
            args.seconds
        );
    }
    if !(0.0..=1.0).contains(&args.drop_rate) {
        bail!(
            "--drop-rate must be a probability in [0, 1], got {}",
            args.drop_rate
        );
    }
    let spec = RecordSpec {
        performance: PerformanceSpec {
            fps,
            frames: (args.seconds * fps).round().max(1.0) as usize,
            seed: args.seed,
        },
        subject_seed: args.subject_seed,
        image_format: image_format(&args.format, args.quality),
        faults: TimingFaults {
            clock_offset_ms: args.clock_offset_ms,
            jitter_ms: args.jitter_ms,
            drop_probability: args.drop_rate,
        },
        noise_sigma: args.noise,
        triggers: !args.no_trigger,
        exposure_spread: args.exposure_spread,
    };
    let progress = indicatif::ProgressBar::new(spec.performance.frames as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} frames, {per_sec}, ETA {eta}",
        )
        .expect("valid progress template"),
    );
    let started = std::time::Instant::now();
    let report = record_synthetic(&model, &rig, &spec, &args.output, |_| progress.inc(1))?;
    progress.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(&args.output)
        .map(|m| m.len())
        .unwrap_or(0);
    println!(
        "wrote {}: {} frames × {} cameras of rig `{}`, {} images, {:.2} MB, in {:.1} s ({:.1} frames/s)",
        args.output.display(),
        report.frames,
        rig.cameras.len(),
        rig.name,
        report.images,
        bytes as f64 / 1e6,
        seconds,
        report.frames as f64 / seconds
    );
    let dropped: u64 = report.dropped_per_camera.iter().sum();
    if dropped > 0 || args.clock_offset_ms > 0.0 {
        for (camera, (drops, offset)) in rig.cameras.iter().zip(
            report
                .dropped_per_camera
                .iter()
                .zip(&report.clock_offsets_ms),
        ) {
            println!(
                "  {:<10} dropped {drops:>4}  clock offset {offset:+.3} ms",
                camera.name
            );
        }
    }
    Ok(())
}

#[derive(Args)]
pub struct SheetArgs {
    #[command(flatten)]
    synthetic: SyntheticRigArgs,
    /// Seed of the subject and its pose.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Views per row.
    #[arg(long, default_value_t = 4)]
    columns: u32,
    /// Output PNG.
    #[arg(short, long)]
    output: PathBuf,
    /// Also write the subject's albedo texture (UV layout) to this PNG.
    #[arg(long)]
    albedo: Option<PathBuf>,
    /// Render under randomised conditions, as training does (lighting,
    /// shadows, backdrop, camera response and optics, moved cameras).
    #[arg(long)]
    randomised: bool,
}

fn sheet(args: SheetArgs) -> anyhow::Result<()> {
    use rand::SeedableRng;
    use tofu_rig::synth::conditions::{perturbed_camera, random_exposure, random_lighting};
    use tofu_rig::synth::{self, Exposure, Lighting, Subject};

    let (rig, model) = args.synthetic.load()?;
    let subject = Subject::sample(&model, args.seed);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed ^ 0x5eed);
    let params = synth::sample_still(&model, &subject, &mut rng);
    let (cameras, lighting, exposures): (Vec<_>, _, Vec<Exposure>) = if args.randomised {
        (
            rig.cameras
                .iter()
                .map(|c| perturbed_camera(c, &mut rng))
                .collect(),
            random_lighting(&mut rng),
            rig.cameras
                .iter()
                .map(|_| random_exposure(&mut rng))
                .collect(),
        )
    } else {
        (
            rig.cameras.clone(),
            Lighting::default(),
            (0..rig.cameras.len() as u64)
                .map(|camera| Exposure::for_frame(args.seed, 0, camera))
                .collect(),
        )
    };
    let started = std::time::Instant::now();
    let (_, views) = synth::render_frame(
        &model,
        &subject.appearance,
        &params,
        &cameras,
        &lighting,
        &exposures,
    );
    let elapsed = started.elapsed().as_secs_f64();
    synth::contact_sheet(&views, args.columns)
        .save(&args.output)
        .with_context(|| format!("writing {}", args.output.display()))?;
    println!(
        "wrote {} ({} views of rig `{}` in {:.3} s, {:.1} views/s)",
        args.output.display(),
        views.len(),
        rig.name,
        elapsed,
        views.len() as f64 / elapsed
    );
    if let Some(path) = args.albedo {
        subject
            .appearance
            .to_image()
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
