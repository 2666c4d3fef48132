//! Commands that make a model: `train`, and the inference-time searches
//! `shape-prior`, `surface-sweep` and `surface-fit` (each tries settings on
//! the validation set and writes the bundle with the best).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use tofu_rig::model::bundle::ModelBundle;
use tofu_rig::model::config::DenseColour;
use tofu_rig::model::config::{DepthWeighting, SurfaceDetail};
use tofu_rig::report::RunInfo;
use tofu_rig::rig::Rig;
use tofu_rig::synth::FaceModel;
use tofu_rig::train::validation::ValidationSet;

use super::args::{
    ModelArgs, ReportArgs, SyntheticRigArgs, TrackingArgs, ValidationArgs, run_info,
};

/// What every search reads and writes.
#[derive(Args)]
pub struct SearchArgs {
    /// Model bundle to start from (what the search sets is replaced).
    #[command(flatten)]
    model: ModelArgs,
    /// Where to write the bundle with the chosen settings (may be --model).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    synthetic: SyntheticRigArgs,
    #[command(flatten)]
    validation: ValidationArgs,
    #[command(flatten)]
    report: ReportArgs,
}

/// What a search has to work with.
struct SearchInputs {
    face_model: FaceModel,
    rig: Rig,
    bundle: ModelBundle,
    validation: ValidationSet,
}

impl SearchInputs {
    /// Millimetres per model world unit.
    fn mm_per_unit(&self) -> f64 {
        self.bundle.config.metres_per_unit * 1000.0
    }
}

/// A search's outcome: the bundle to write and its report.
struct Searched {
    bundle: ModelBundle,
    report: Box<dyn FnOnce(&RunInfo) -> String>,
}

impl SearchArgs {
    /// Loads the inputs, runs `search`, writes the chosen bundle and the
    /// report; `default_seed` is the command's own validation seed.
    fn run(
        &self,
        default_seed: u64,
        search: impl FnOnce(&SearchInputs) -> anyhow::Result<Searched>,
    ) -> anyhow::Result<()> {
        let validation = self.validation.set(default_seed);
        let (rig, face_model) = self.synthetic.load_for_views(validation.views)?;
        let inputs = SearchInputs {
            face_model,
            rig,
            bundle: self.model.load()?,
            validation,
        };
        let started = Instant::now();
        let searched = search(&inputs)?;
        searched.bundle.save(&self.out)?;
        let run = run_info(&self.model, &self.synthetic, started);
        self.report.publish(&(searched.report)(&run))
    }
}

/// Search progress on the log (`-v`).
fn progress(message: &str) {
    tracing::info!("{message}");
}

/// Lengths given in mm as model units.
fn model_units(mm: &[f32], inputs: &SearchInputs) -> Vec<f32> {
    let mm_per_unit = inputs.mm_per_unit();
    mm.iter()
        .map(|&mm| (mm as f64 / mm_per_unit) as f32)
        .collect()
}

#[derive(Args)]
pub struct ShapePriorArgs {
    #[command(flatten)]
    search: SearchArgs,
    /// Training-range identities whose shapes build the prior.
    #[arg(long, default_value_t = 400)]
    subjects: usize,
    /// Random expressions per identity.
    #[arg(long, default_value_t = 10)]
    expressions: usize,
    /// Component counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "10,20,40")]
    components: Vec<usize>,
    /// Noise variances to try (model units², per coordinate), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0.3,1,3,10")]
    noise_variances: Vec<f32>,
    /// Global grid counts to try, comma-separated (1 = unrotated only).
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    rotations: Vec<usize>,
}

pub fn shape_prior(args: ShapePriorArgs) -> anyhow::Result<()> {
    use tofu_rig::train::prior::{PriorSettings, report, select_shape_prior};
    let out = args.search.out.clone();
    args.search.run(5, |inputs| {
        let settings = PriorSettings {
            subjects: args.subjects.max(1),
            expressions: args.expressions.max(1),
            components: args.components.clone(),
            noise_variances: args.noise_variances.clone(),
            rotations: args.rotations.clone(),
            validation: inputs.validation.clone(),
        };
        let selection = select_shape_prior(
            &inputs.face_model,
            &inputs.rig,
            &inputs.bundle,
            &settings,
            progress,
        )?;
        Ok(Searched {
            bundle: selection.bundle.clone(),
            report: Box::new(move |run| report(&selection, &settings, run, &out)),
        })
    })
}

#[derive(Args)]
pub struct SurfaceSweepArgs {
    #[command(flatten)]
    search: SearchArgs,
    /// Half ranges to try, mm, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "4")]
    half_ranges_mm: Vec<f32>,
    /// Offsets per side of the surface.
    #[arg(long, default_value_t = 6)]
    steps_per_side: usize,
    /// Round counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "2,4,6,8")]
    rounds: Vec<usize>,
    /// Cost pooling pass counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pooling_passes: Vec<usize>,
    /// Facing thresholds to try (cosine between normal and camera direction), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0.6,0.7,0.8")]
    min_facings: Vec<f32>,
    /// Tangent-patch spacings to try, mm, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "3,4")]
    patch_spacings_mm: Vec<f32>,
}

pub fn surface_sweep(args: SurfaceSweepArgs) -> anyhow::Result<()> {
    use tofu_rig::train::sweep::{SweepSettings, report, select_surface_sweep};
    let out = args.search.out.clone();
    args.search.run(6, |inputs| {
        let bundle = &inputs.bundle;
        let settings = SweepSettings {
            half_ranges: model_units(&args.half_ranges_mm, inputs),
            steps_per_side: args.steps_per_side.max(1),
            rounds: args.rounds.clone(),
            pooling_passes: args.pooling_passes.clone(),
            min_facings: args.min_facings.clone(),
            patch_spacings: model_units(&args.patch_spacings_mm, inputs),
            validation: inputs.validation.clone(),
        };
        let selection =
            select_surface_sweep(&inputs.face_model, &inputs.rig, bundle, &settings, progress)?;
        let mm_per_unit = inputs.mm_per_unit();
        Ok(Searched {
            bundle: selection.bundle.clone(),
            report: Box::new(move |run| report(&selection, &settings, run, &out, mm_per_unit)),
        })
    })
}

#[derive(Args)]
pub struct SurfaceFitArgs {
    #[command(flatten)]
    search: SearchArgs,
    /// Hierarchy level the prior spans (1 = the level above the finest).
    #[arg(long, default_value_t = 1)]
    level: usize,
    /// Training-range identities whose shapes build the prior.
    #[arg(long, default_value_t = 200)]
    subjects: usize,
    /// Random expressions per identity.
    #[arg(long, default_value_t = 8)]
    expressions: usize,
    /// Component counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "60,100")]
    components: Vec<usize>,
    /// Standard deviations of the swept surface along its normals to try, mm, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1.25,1.5,2")]
    normal_sigmas_mm: Vec<f32>,
    /// Huber thresholds to try, standard deviations along the normal, comma-separated (0 = none); points beyond it are left out in the second half of the iterations.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    outlier_sigmas: Vec<f32>,
    /// Gauss–Newton iteration counts to try, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "30")]
    iterations: Vec<usize>,
    /// Weightings of the swept points by the depth of their sweep cost minimum to try, comma-separated: `none`, or `ZERO:FULL` (weight 0 at depth ZERO and below, 1 from FULL; depths 0…1).
    #[arg(long, value_delimiter = ',', default_value = "none,0.5:0.8", value_parser = DepthWeighting::parse_option)]
    depth_weightings: Vec<Option<DepthWeighting>>,
    /// Resweep round counts up to this many are tried (0 included).
    #[arg(long, default_value_t = 2)]
    max_resweep_rounds: usize,
}

pub fn surface_fit(args: SurfaceFitArgs) -> anyhow::Result<()> {
    use tofu_rig::train::fit::{FitSettings, report, select_surface_fit};
    let out = args.search.out.clone();
    args.search.run(7, |inputs| {
        let bundle = &inputs.bundle;
        let settings = FitSettings {
            level: args.level,
            subjects: args.subjects.max(1),
            expressions: args.expressions.max(1),
            components: args.components.clone(),
            normal_sigmas: model_units(&args.normal_sigmas_mm, inputs),
            outlier_sigmas: args
                .outlier_sigmas
                .iter()
                .map(|&h| (h > 0.0).then_some(h))
                .collect(),
            iterations: args.iterations.clone(),
            depth_weightings: args.depth_weightings.clone(),
            max_resweep_rounds: args.max_resweep_rounds,
            validation: inputs.validation.clone(),
        };
        let selection =
            select_surface_fit(&inputs.face_model, &inputs.rig, bundle, &settings, progress)?;
        let mm_per_unit = inputs.mm_per_unit();
        Ok(Searched {
            bundle: selection.bundle.clone(),
            report: Box::new(move |run| report(&selection, &settings, run, &out, mm_per_unit)),
        })
    })
}

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    synthetic: SyntheticRigArgs,
    /// Run folder: checkpoint, state and training log (resumed when present).
    #[arg(long, default_value = "runs/lite")]
    run: PathBuf,
    /// Model bundle written at every checkpoint.
    #[arg(long, default_value = super::args::DEFAULT_MODEL)]
    bundle: PathBuf,
    /// Total steps.
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    /// Adam learning rate from the first step.
    #[arg(long, default_value_t = 1e-3)]
    learning_rate: f64,
    /// A later learning rate from a step on, STEP=RATE (e.g. 2100=3e-4); repeatable.
    #[arg(long, value_name = "STEP=RATE")]
    learning_rate_from: Vec<tofu_rig::train::RateChange>,
    /// Training subjects.
    #[arg(long, default_value_t = 32)]
    subjects: usize,
    /// Fewest views per sample.
    #[arg(long, default_value_t = 4)]
    min_views: usize,
    /// Vertices per refined level in each step's loss.
    #[arg(long, default_value_t = 256)]
    local_vertices: usize,
    /// Sampling seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 25)]
    checkpoint_every: u64,
    /// Networks that learn: all, or local (the local V2V alone, the rest frozen).
    #[arg(long, default_value = "all")]
    stages: tofu_rig::train::TrainedStages,
    /// Start the local stage's chain at the true coarsest vertices plus
    /// Gaussian noise of this σ per axis (cm) instead of the global output.
    #[arg(long)]
    local_start_noise_cm: Option<f64>,
    /// Weights a new run starts from (a run's checkpoint.safetensors).
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Colour the local stage samples beside the features: none, raw (the
    /// network input) or contrast (normalised over each vertex's grid per view).
    #[arg(long, default_value = "none")]
    dense_colour: DenseColour,
    /// Capture conditions of the training samples: studio (the rig's cameras,
    /// fixed lighting) or randomised (lighting, shadows, backdrop, camera
    /// response and optics, moved cameras; `tofu synth sheet --randomised`).
    #[arg(long, default_value = "studio")]
    conditions: tofu_rig::train::data::Conditions,
}

pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let (rig, model) = args.synthetic.load()?;
    if args.min_views < 2 || args.min_views > rig.cameras.len() {
        bail!(
            "--min-views must be between 2 and the rig's {} cameras",
            rig.cameras.len()
        );
    }
    if let Some(sigma) = args.local_start_noise_cm
        && !(sigma.is_finite() && sigma >= 0.0)
    {
        bail!("--local-start-noise-cm must be a non-negative number of cm, got {sigma}");
    }
    let settings = tofu_rig::train::TrainSettings {
        steps: args.steps,
        learning_rate: args.learning_rate,
        learning_rate_changes: args.learning_rate_from,
        subjects: args.subjects.max(1),
        min_views: args.min_views,
        local_vertices: args.local_vertices.max(1),
        seed: args.seed,
        checkpoint_every: args.checkpoint_every.max(1),
        stages: args.stages,
        local_start_noise_cm: args.local_start_noise_cm,
        init_from: args.init_from,
        dense_colour: args.dense_colour,
        conditions: args.conditions,
    };
    if let Some(parent) = args.bundle.parent() {
        std::fs::create_dir_all(parent)?;
    }
    tofu_rig::train::train(&model, &rig, &settings, &args.run, &args.bundle)
}

#[derive(Args)]
pub struct ConfigureArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Output bundle (may be the input).
    #[arg(long)]
    out: PathBuf,
    /// Resample every view so that a metre at the capture volume's centre
    /// spans this many network-input pixels (the shipped lite model learned
    /// 400: 800 px focal length at 1 m, halved).
    #[arg(long, value_name = "PX_PER_M")]
    view_scale: Option<f64>,
    /// Network input size of the view scale, pixels.
    #[arg(long, value_name = "WIDTHxHEIGHT", default_value = "256x188", value_parser = parse_size)]
    view_size: (u32, u32),
    /// Resize each image by the bundle's input scale instead of a view scale.
    #[arg(long, conflicts_with = "view_scale")]
    no_view_scale: bool,
    /// Grids the global stage averages its points over (the first
    /// unrotated, the others turned by the bundle's fixed rotations).
    #[arg(long)]
    global_grids: Option<usize>,
    /// Local levels refined frame by frame, coarsest first, the finer ones
    /// only upsampled before the surface steps (0: none).
    #[arg(long, conflicts_with = "all_local_levels")]
    local_levels: Option<usize>,
    /// Refine every local level frame by frame.
    #[arg(long)]
    all_local_levels: bool,
    /// Most passes of the surface sweep and fit, each from where the last ended.
    #[arg(long)]
    surface_passes: Option<usize>,
    /// Stop the passes once one moved the mesh by less than this (median), mm.
    #[arg(long, value_name = "MM")]
    surface_settled_mm: Option<f64>,
    /// Rounds of each surface sweep of a pass (frame by frame; tracked sets
    /// have `--tracking-rounds`).
    #[arg(long)]
    sweep_rounds: Option<usize>,
    /// Most iterations of the surface fit in a set's passes after its first
    /// (0: as many as the first's).
    #[arg(long)]
    refit_iterations: Option<usize>,
    /// What one swept point counts for in the surface fit against its
    /// prior (1: an independent measurement with the prior's noise; the
    /// sweep's neighbouring points share their errors).
    #[arg(long)]
    surface_fit_point_weight: Option<f32>,
    /// From the second pass on, scale each set's sweep minimum depths so
    /// that their median reads as this before the fit and the detail weigh
    /// them (the shipped ramps were chosen where it is 0.58).
    #[arg(long, value_name = "MEDIAN", conflicts_with = "absolute_depths")]
    relative_depths: Option<f32>,
    /// Weigh the sweep minimum depths as they are, in every pass.
    #[arg(long)]
    absolute_depths: bool,
    /// Free-form detail after the last pass: the fitted surface moved along
    /// its normals towards the swept surface where the sweep was sure (off
    /// the prior's span), with the settings below.
    #[arg(long, conflicts_with = "no_surface_detail")]
    surface_detail: bool,
    /// No free-form detail: the output stays in the prior's span.
    #[arg(long)]
    no_surface_detail: bool,
    /// The detail's smoothness: weight of an offset difference across a mesh
    /// edge against a miss of a fully trusted swept point.
    #[arg(long, default_value_t = 4.0)]
    surface_detail_smoothness: f32,
    /// The detail's largest offset from the fitted surface, mm.
    #[arg(long, value_name = "MM", default_value_t = 3.0)]
    surface_detail_max_mm: f64,
    /// The sweep minimum depths over which a swept point goes from not
    /// counting to counting fully in the detail, ZERO:FULL.
    #[arg(long, value_name = "ZERO:FULL", default_value = "0.5:0.8")]
    surface_detail_depths: String,
    /// With --tracking: the tracking settings given with it become the
    /// bundle's own (what `--tracking` uses unless told otherwise).
    #[command(flatten)]
    tracking: TrackingArgs,
}

fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let (w, h) = text
        .split_once('x')
        .ok_or_else(|| format!("`{text}` is not WIDTHxHEIGHT"))?;
    let side = |s: &str| s.trim().parse::<u32>().map_err(|e| format!("`{s}`: {e}"));
    Ok((side(w)?, side(h)?))
}

pub fn configure(args: ConfigureArgs) -> anyhow::Result<()> {
    let mut bundle = args.model.load()?;
    let config = &mut bundle.config;
    if let Some(pixels_per_metre) = args.view_scale {
        config.view_scale = Some(tofu_rig::model::config::ViewScale {
            pixels_per_metre,
            width: args.view_size.0,
            height: args.view_size.1,
        });
    }
    if args.no_view_scale {
        config.view_scale = None;
    }
    if let Some(grids) = args.global_grids {
        config.global_rotations = grids;
    }
    if let Some(levels) = args.local_levels {
        let refinable = bundle.refinable_levels();
        anyhow::ensure!(
            levels <= refinable,
            "--local-levels {levels}: {} refines at most {refinable} local levels",
            args.model.model.display()
        );
        bundle.config.local_levels = Some(levels);
    }
    if args.all_local_levels {
        bundle.config.local_levels = None;
    }
    let lacks =
        |flag: &str, stage: &str| format!("{flag}: {} has no {stage}", args.model.model.display());
    let config = &mut bundle.config;
    if let Some(passes) = args.surface_passes {
        config.surface_passes = passes;
    }
    if let Some(rounds) = args.sweep_rounds {
        anyhow::ensure!(rounds > 0, "--sweep-rounds: a sweep runs at least 1 round");
        let sweep = config
            .surface_sweep
            .as_mut()
            .with_context(|| lacks("--sweep-rounds", "surface sweep"))?;
        sweep.rounds = rounds;
    }
    if let Some(mm) = args.surface_settled_mm {
        config.surface_settled = (mm / 1000.0 / config.metres_per_unit) as f32;
    }
    if let Some(iterations) = args.refit_iterations {
        let fit = config
            .surface_fit
            .as_mut()
            .with_context(|| lacks("--refit-iterations", "surface fit"))?;
        fit.refit_iterations = iterations;
    }
    if let Some(weight) = args.surface_fit_point_weight {
        anyhow::ensure!(
            weight.is_finite() && weight > 0.0,
            "--surface-fit-point-weight {weight}: a point counts for a positive weight"
        );
        let fit = config
            .surface_fit
            .as_mut()
            .with_context(|| lacks("--surface-fit-point-weight", "surface fit"))?;
        fit.point_weight = weight;
    }
    if let Some(median) = args.relative_depths {
        config.relative_depths = Some(median);
    }
    if args.absolute_depths {
        config.relative_depths = None;
    }
    if args.surface_detail {
        config.surface_detail = Some(SurfaceDetail {
            smoothness: args.surface_detail_smoothness,
            depth_weighting: DepthWeighting::parse_option(&args.surface_detail_depths)
                .map_err(|e| anyhow::anyhow!("--surface-detail-depths: {e}"))?
                .context("--surface-detail-depths: the detail needs ZERO:FULL")?,
            max_offset: (args.surface_detail_max_mm / 1000.0 / config.metres_per_unit) as f32,
        });
    }
    if args.no_surface_detail {
        config.surface_detail = None;
    }
    if let Some(tracking) = args.tracking.settings(&bundle)? {
        bundle.config.tracking = tracking;
    }
    let config = &mut bundle.config;
    config
        .check()
        .map_err(|problem| anyhow::anyhow!("{}: {problem}", args.model.model.display()))?;
    if let Some(detail) = &config.surface_detail {
        detail
            .check(config.surface_sweep.is_some())
            .map_err(|problem| {
                anyhow::anyhow!("{}: surface detail: {problem}", args.model.model.display())
            })?;
    }
    bundle.save(&args.out)?;
    let config = &bundle.config;
    let views = match config.view_scale {
        Some(v) => format!(
            "views resampled to {} px per metre at the capture volume, {}×{} px",
            v.pixels_per_metre, v.width, v.height
        ),
        None => format!("views resized by {}", config.input_scale),
    };
    let mm = |units: f32| units as f64 * config.metres_per_unit * 1000.0;
    let detail = match &config.surface_detail {
        Some(d) => format!(
            "; then free-form detail (smoothness {}, at most {:.1} mm, swept points counting from depth {} to {})",
            d.smoothness,
            mm(d.max_offset),
            d.depth_weighting.zero_at,
            d.depth_weighting.full_at
        ),
        None => String::new(),
    };
    let depths = match config.relative_depths {
        Some(median) => format!(
            "; from the second pass on, sweep minimum depths scaled to a median of {median}"
        ),
        None => String::new(),
    };
    let local = match config.local_levels {
        Some(levels) => format!("{levels} local level(s) refined"),
        None => "every local level refined".to_owned(),
    };
    let fit = match (&config.surface_fit, &bundle.surface_prior) {
        (Some(fit), Some(prior)) => format!(
            " (σ {:.2} mm along the normal, a point counting {}, at most {} iterations, {} after the first pass)",
            mm(prior.noise_variance.sqrt()),
            fit.point_weight,
            fit.iterations,
            fit.iterations_capped_at(fit.refit_iterations)
        ),
        _ => String::new(),
    };
    println!(
        "wrote {}: {views}; {} global grid(s), {local}; up to {} pass(es) of the surface sweep ({} rounds) and fit{fit}, the last once one moves the mesh less than {:.2} mm{depths}{detail}; tracking {:?}",
        args.out.display(),
        config.global_rotations,
        config.surface_passes,
        config.surface_sweep.map_or(0, |s| s.rounds),
        mm(config.surface_settled),
        config.tracking
    );
    Ok(())
}
