//! The command line: argument groups shared by the commands (`args`) and one
//! file per command family; each turns its arguments into the library's
//! settings once and prints what the library returns.

mod args;
mod evaluate;
mod reconstruct;
mod reference;
mod rig;
mod synth;
mod tune;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "tofu",
    version,
    about = "Multi-view face capture to a mesh in one topology (ToFu)"
)]
pub struct Cli {
    /// More log output on stderr: -v progress of each stage, -vv every frame set.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Rig descriptions: check and import.
    #[command(subcommand)]
    Rig(rig::RigCommand),
    /// The synthetic capture rig (face model rendered from a rig's cameras).
    #[command(subcommand)]
    Synth(synth::SynthCommand),
    /// Record a live rig (iceoryx2 shared memory or Zenoh) into an MCAP file.
    Record(reconstruct::LiveRecordArgs),
    /// Reconstruct every frame set of a recording: rerun log, exports, summary.
    Replay(reconstruct::ReplayArgs),
    /// Reconstruct a running rig (iceoryx2 shared memory or Zenoh), newest frame set first: rerun, exports, summary.
    Live(reconstruct::LiveArgs),
    /// Forward this host's camera services (iceoryx2) to a processor on another host over Zenoh.
    Bridge(reconstruct::BridgeArgs),
    /// Summarise a recording and how its frames synchronize into frame sets.
    Inspect(reconstruct::InspectArgs),
    /// Train the lite model on the synthetic rig (resumes from the run folder).
    Train(tune::TrainArgs),
    /// Measure a model on the held-out synthetic set; writes a markdown report.
    Eval(evaluate::EvalArgs),
    /// Give a trained model the coarsest level's shape prior and global grid rotations that measure best on validation subjects.
    ShapePrior(tune::ShapePriorArgs),
    /// Give a trained model the finest level's surface sweep (photometric refinement along normals) that measures best on validation subjects.
    SurfaceSweep(tune::SurfaceSweepArgs),
    /// Give a model with a surface sweep the surface fit (a shape prior of a finer level fitted to the swept surface, then swept again) that measures best on validation subjects.
    SurfaceFit(tune::SurfaceFitArgs),
    /// Change a bundle's inference settings: how it frames its views, how many passes of the sweep and fit it runs.
    Configure(tune::ConfigureArgs),
    /// Temporal stability on a synthetic 30 fps sequence: frame by frame vs the One-Euro filter vs the smoother.
    EvalTemporal(evaluate::EvalTemporalArgs),
    /// Bake textures on the held-out synthetic set and score them against the ground-truth albedo.
    EvalTexture(evaluate::EvalTextureArgs),
    /// Time the networks of one frame set stage by stage (lite model, reference architecture) on the CPU or a GPU.
    BenchModel(evaluate::BenchModelArgs),
    /// Check this port against a reference-parity fixture folder; non-zero exit if any output is over its tolerance.
    Parity(reference::ParityArgs),
    /// Convert the reference implementation's released checkpoints and resampling pickle into a model bundle.
    ConvertReference(reference::ConvertReferenceArgs),
}

/// Runs one command.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Rig(command) => rig::run(command),
        Command::Synth(command) => synth::run(command),
        Command::Record(args) => reconstruct::record_live(args),
        Command::Replay(args) => reconstruct::replay(args),
        Command::Live(args) => reconstruct::live(args),
        Command::Bridge(args) => reconstruct::bridge(args),
        Command::Inspect(args) => reconstruct::inspect(args),
        Command::Train(args) => tune::train(args),
        Command::Eval(args) => evaluate::eval(args),
        Command::ShapePrior(args) => tune::shape_prior(args),
        Command::SurfaceSweep(args) => tune::surface_sweep(args),
        Command::SurfaceFit(args) => tune::surface_fit(args),
        Command::Configure(args) => tune::configure(args),
        Command::EvalTemporal(args) => evaluate::eval_temporal(args),
        Command::EvalTexture(args) => evaluate::eval_texture(args),
        Command::BenchModel(args) => evaluate::bench_model(args),
        Command::Parity(args) => reference::parity(args),
        Command::ConvertReference(args) => reference::convert_reference(args),
    }
}
