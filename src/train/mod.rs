//! Training ToFu on the synthetic rig with candle's autograd: samples are
//! rendered on the fly, the global stage is fitted by L2 on the coarsest
//! vertices and the local stage by L2 on a random subset of the vertices of
//! every refined level; sampling grids are randomly rotated, view subsets
//! random (4 … all views), the optimiser Adam. Checkpoints (weights and
//! state) make a run resumable; every checkpoint also writes the model
//! bundle.

pub mod adam;
pub mod data;
pub mod fit;
pub mod prior;
pub mod sweep;
pub mod validation;

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::files::write_atomically;
use crate::mesh::hierarchy::MeshHierarchy;
use crate::mesh::simplify::build_hierarchy;
use crate::model::bundle::ModelBundle;
use crate::model::config::{DenseColour, ModelConfig};
use crate::model::global::random_rotation;
use crate::model::tofu::Tofu;
use crate::rig::Rig;
use crate::synth::face_model::FACE_VERTICES;
use crate::synth::{FaceModel, FaceParams};
use adam::Adam;
use data::{Conditions, SampleSource, TRAINING_SEED_BASE};

/// Vertex counts of the face hierarchy below the template (9409 vertices).
pub const FACE_LEVEL_COUNTS: [usize; 3] = [3400, 1200, 341];

/// The face-region hierarchy of the lite model, in model world units: built
/// from the neutral template, bindings scored on the open jaw.
pub fn face_hierarchy(model: &FaceModel, metres_per_unit: f64) -> Result<MeshHierarchy> {
    let scale = (1.0 / metres_per_unit) as f32;
    let region = |params: &FaceParams| -> Vec<Point3<f32>> {
        model.evaluate(params)[FACE_VERTICES]
            .iter()
            .map(|p| p * scale)
            .collect()
    };
    let neutral = region(&FaceParams::neutral());
    let mut open = FaceParams::neutral();
    if let Some(jaw) = model.expression_index("jawOpen") {
        open.expression[jaw] = 1.0;
    }
    let topology = &model.face_topology;
    let built = build_hierarchy(
        &neutral,
        &[region(&open)],
        &topology.triangles,
        &topology.vertex_uvs(),
        &FACE_LEVEL_COUNTS,
    )?;
    Ok(built.hierarchy)
}

/// Settings of a training run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainSettings {
    /// Steps to reach (a resumed run continues to this count).
    pub steps: u64,
    /// Adam learning rate from the first step.
    pub learning_rate: f64,
    /// Later learning rates, each from its step on (ascending steps).
    #[serde(default)]
    pub learning_rate_changes: Vec<RateChange>,
    /// Training subjects (seeds from [`TRAINING_SEED_BASE`]).
    pub subjects: usize,
    /// Fewest views per sample (the most is the rig's camera count).
    pub min_views: usize,
    /// Vertices per refined level in each step's local loss.
    pub local_vertices: usize,
    /// Seed of sampling.
    pub seed: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Which networks learn.
    #[serde(default)]
    pub stages: TrainedStages,
    /// Where the local stage's chain starts: `None`, the global stage's
    /// (detached) output, as at inference; `Some(σ)`, the true coarsest
    /// vertices plus Gaussian noise of σ cm per axis (the local stage then
    /// learns on errors of a chosen size, independent of the global stage's).
    #[serde(default)]
    pub local_start_noise_cm: Option<f64>,
    /// Colour the local stage samples ([`ModelConfig::lite_with_dense_colour`]).
    #[serde(default)]
    pub dense_colour: DenseColour,
    /// Weights a new run starts from (a run folder's `checkpoint.safetensors`
    /// of the same architecture); variables the file lacks are initialised.
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// Capture conditions of the samples.
    #[serde(default)]
    pub conditions: Conditions,
}

/// The networks a run trains.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainedStages {
    /// Feature net, global and local V2V.
    #[default]
    All,
    /// The local V2V only (feature net and global stage frozen).
    Local,
}

impl std::str::FromStr for TrainedStages {
    type Err = String;

    fn from_str(text: &str) -> Result<TrainedStages, String> {
        match text {
            "all" => Ok(TrainedStages::All),
            "local" => Ok(TrainedStages::Local),
            _ => Err(format!("`{text}` is neither all nor local")),
        }
    }
}

/// Variable-name prefix of the local V2V.
const LOCAL_NET_PREFIX: &str = "dense.densify_net.local_net.";

/// A learning rate that applies from a step on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RateChange {
    /// First step (counted from 0) trained at `learning_rate`.
    pub from_step: u64,
    /// Adam learning rate.
    pub learning_rate: f64,
}

impl std::str::FromStr for RateChange {
    type Err = String;

    /// `STEP=RATE`, e.g. `2100=3e-4`.
    fn from_str(text: &str) -> Result<RateChange, String> {
        let (step, rate) = text
            .split_once('=')
            .ok_or_else(|| format!("`{text}` is not STEP=RATE"))?;
        let from_step = step
            .trim()
            .parse()
            .map_err(|_| format!("`{step}` is not a step number"))?;
        let learning_rate: f64 = rate
            .trim()
            .parse()
            .map_err(|_| format!("`{rate}` is not a learning rate"))?;
        if !(learning_rate.is_finite() && learning_rate > 0.0) {
            return Err(format!("learning rate {learning_rate} is not positive"));
        }
        Ok(RateChange {
            from_step,
            learning_rate,
        })
    }
}

impl TrainSettings {
    /// The learning rate of step `step` (counted from 0).
    pub fn learning_rate_at(&self, step: u64) -> f64 {
        self.learning_rate_changes
            .iter()
            .filter(|change| change.from_step <= step)
            .max_by_key(|change| change.from_step)
            .map_or(self.learning_rate, |change| change.learning_rate)
    }
}

/// Resumable state, next to the weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    step: u64,
    settings: TrainSettings,
}

/// Files of a run directory.
struct RunFiles {
    weights: PathBuf,
    optimiser: PathBuf,
    state: PathBuf,
    log: PathBuf,
}

impl RunFiles {
    fn new(dir: &Path) -> RunFiles {
        RunFiles {
            weights: dir.join("checkpoint.safetensors"),
            optimiser: dir.join("adam.safetensors"),
            state: dir.join("state.json"),
            log: dir.join("train-log.tsv"),
        }
    }
}

/// Trains (or resumes) the lite model on `rig`, writing checkpoints to
/// `run_dir` and the bundle to `bundle_path`.
pub fn train(
    model: &FaceModel,
    rig: &Rig,
    settings: &TrainSettings,
    run_dir: &Path,
    bundle_path: &Path,
) -> Result<()> {
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let files = RunFiles::new(run_dir);
    let device = Device::Cpu;
    let coarse_vertices = FACE_LEVEL_COUNTS[FACE_LEVEL_COUNTS.len() - 1];
    let config = match settings.dense_colour {
        DenseColour::None => ModelConfig::lite(coarse_vertices),
        colour => ModelConfig::lite_with_dense_colour(coarse_vertices, colour),
    };
    let hierarchy = face_hierarchy(model, config.metres_per_unit)?;
    let mut varmap = VarMap::new();
    let mut tofu = build(&config, &hierarchy, &varmap, &device)?;
    let first_step = if files.state.exists() {
        let state: TrainState = serde_json::from_str(&std::fs::read_to_string(&files.state)?)
            .with_context(|| format!("reading {}", files.state.display()))?;
        varmap
            .load(&files.weights)
            .with_context(|| format!("loading {}", files.weights.display()))?;
        tracing::info!(step = state.step, "resuming");
        state.step
    } else {
        initialise(&varmap, settings.seed)?;
        if let Some(weights) = &settings.init_from {
            load_present(&varmap, weights)?;
        }
        0
    };
    tofu.place_on_rig(&config, rig)?;
    let source = SampleSource::new(
        model,
        rig,
        (0..settings.subjects as u64).map(|i| TRAINING_SEED_BASE + i),
        config.metres_per_unit,
    )
    .under(settings.conditions);
    let stages = settings.stages;
    let mut optimiser = Adam::new(&varmap, settings.learning_rate, |name| {
        stages == TrainedStages::All || name.starts_with(LOCAL_NET_PREFIX)
    })?;
    if first_step > 0 {
        if files.optimiser.exists() {
            optimiser.load(&files.optimiser)?;
        } else {
            tracing::warn!(
                path = %files.optimiser.display(),
                "no optimiser state: Adam's moments start afresh"
            );
        }
    }
    let mut log = open_log(&files.log, log_header(settings), first_step)?;
    let bar = indicatif::ProgressBar::new(settings.steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("valid template"),
    );
    bar.set_position(first_step);
    for step in first_step..settings.steps {
        let started = Instant::now();
        optimiser.learning_rate = settings.learning_rate_at(step);
        // Every step has its own generator: a resumed run draws the same data.
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed ^ step.wrapping_mul(0x9E37_79B9));
        let views = rng.random_range(settings.min_views..=rig.cameras.len());
        let sample = source.sample(views, &mut rng);
        let (inputs, projections) = sample.network_views(&config, rig, &device)?;
        let truth = level_truth(&hierarchy, &sample.face_vertices, &device)?;
        let rotation = random_rotation(&mut rng, &device)?;
        let losses = step_losses(
            &tofu,
            &inputs,
            &projections,
            &truth,
            &rotation,
            settings,
            &mut rng,
        )?;
        let total = match (&losses.global, stages) {
            (Some(global), TrainedStages::All) => (global + &losses.local)?,
            _ => losses.local.clone(),
        };
        optimiser.step(&total.backward()?)?;
        // The third column: the global stage's error, or in a local-only
        // run the error of the refined levels before refinement.
        let first = match (&losses.global, stages) {
            (Some(global), TrainedStages::All) => global.to_scalar::<f32>()?.sqrt(),
            _ => losses.level_mean(&losses.unrefined)?,
        };
        let local = losses.level_mean(&losses.local)?;
        let seconds = started.elapsed().as_secs_f64();
        writeln!(
            log,
            "{}\t{views}\t{first:.4}\t{local:.4}\t{seconds:.2}",
            step + 1
        )?;
        bar.set_message(format!(
            "{first:.3} cm → local {local:.3} cm, {seconds:.1} s/step"
        ));
        bar.inc(1);
        let done = step + 1;
        if done % settings.checkpoint_every == 0 || done == settings.steps {
            save(
                &varmap,
                &optimiser,
                &files,
                done,
                settings,
                &config,
                &hierarchy,
                bundle_path,
            )?;
        }
    }
    bar.finish();
    Ok(())
}

/// Header of the training log: the third column is the global stage's RMS
/// error, or in a local-only run that of the refined levels' starting points.
fn log_header(settings: &TrainSettings) -> &'static str {
    match settings.stages {
        TrainedStages::All => "step\tviews\tglobal_rmse_cm\tlocal_rmse_cm\tseconds",
        TrainedStages::Local => "step\tviews\tstart_rmse_cm\tlocal_rmse_cm\tseconds",
    }
}

/// The training log, ready to append the step after `checkpoint_step`: a
/// new log gets its header; rows of steps past the checkpoint (a run
/// stopped between checkpoints) are dropped, since those steps run again.
fn open_log(path: &Path, header: &str, checkpoint_step: u64) -> Result<std::fs::File> {
    let context = || format!("training log {}", path.display());
    let kept: Vec<String> = if checkpoint_step == 0 || !path.exists() {
        vec![header.to_string()]
    } else {
        std::fs::read_to_string(path)
            .with_context(context)?
            .lines()
            .enumerate()
            .filter(|(i, line)| {
                *i == 0
                    || line
                        .split('\t')
                        .next()
                        .and_then(|step| step.parse::<u64>().ok())
                        .is_some_and(|step| step <= checkpoint_step)
            })
            .map(|(_, line)| line.to_string())
            .collect()
    };
    let mut text = kept.join("\n");
    text.push('\n');
    std::fs::write(path, text).with_context(context)?;
    std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .with_context(context)
}

/// The model over trainable variables: global-model names under `global.`,
/// dense-model names under `dense.`.
fn build(
    config: &ModelConfig,
    hierarchy: &MeshHierarchy,
    varmap: &VarMap,
    device: &Device,
) -> Result<Tofu> {
    let vb = VarBuilder::from_varmap(varmap, DType::F32, device);
    Ok(Tofu::from_weights(
        config,
        hierarchy,
        vb.pp("global"),
        vb.pp("dense"),
        device,
    )?)
}

/// Sets every variable that `path` holds; the others keep their values
/// (a local stage can start afresh on trained feature and global nets).
fn load_present(varmap: &VarMap, path: &Path) -> Result<()> {
    let context = || format!("initial weights {}", path.display());
    let stored = candle_core::safetensors::load(path, &Device::Cpu).with_context(context)?;
    let data = varmap.data().lock().expect("variable map lock");
    let mut fresh = Vec::new();
    for (name, var) in data.iter() {
        match stored.get(name) {
            Some(tensor) => var
                .set(tensor)
                .with_context(|| format!("{}: `{name}`", context()))?,
            None => fresh.push(name.as_str()),
        }
    }
    fresh.sort_unstable();
    tracing::info!(
        loaded = data.len() - fresh.len(),
        initialised = fresh.len(),
        "initial weights from {}",
        path.display()
    );
    Ok(())
}

/// He-normal weights (fan-in of everything but the first axis; for 2×2×2
/// up-convolutions, whose layout is (in, out, k³), of the input channels),
/// the last convolution of every residual branch ×0.1 (no batch norm: the
/// blocks start close to identity), output layers small, biases zero.
fn initialise(varmap: &VarMap, seed: u64) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data = varmap.data().lock().expect("variable map lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        if dims.len() < 2 {
            var.set(&var.zeros_like()?)?;
            continue;
        }
        let receptive: usize = dims[2..].iter().product();
        let fan_in = if name.contains("decoder_upsample") {
            dims[0]
        } else {
            dims[1] * receptive
        };
        let mut std = (2.0 / fan_in as f64).sqrt();
        if name.contains("res_branch.3.") || name.ends_with("conv2.weight") {
            std *= 0.1;
        }
        if name.contains("output_layer") || name.contains("score_") {
            std = 0.01;
        }
        let values: Vec<f32> = (0..var.elem_count())
            .map(|_| (Distribution::<f64>::sample(&StandardNormal, &mut rng) * std) as f32)
            .collect();
        var.set(&Tensor::from_vec(values, dims, var.device())?)?;
    }
    Ok(())
}

/// Ground truth of every level: the template-topology vertices at each
/// level's template indices, (N_l, 3).
fn level_truth(
    hierarchy: &MeshHierarchy,
    face_vertices: &[Point3<f32>],
    device: &Device,
) -> Result<Vec<Tensor>> {
    hierarchy
        .levels
        .iter()
        .enumerate()
        .map(|(l, level)| {
            let ids = level
                .template_ids
                .as_ref()
                .with_context(|| format!("hierarchy level {l} has no template indices"))?;
            let flat: Vec<f32> = ids
                .iter()
                .flat_map(|&i| {
                    let p = face_vertices[i as usize];
                    [p.x, p.y, p.z]
                })
                .collect();
            Ok(Tensor::from_vec(flat, (ids.len(), 3), device)?)
        })
        .collect()
}

/// Mean squared distances of one step.
struct StepLosses {
    /// The global stage's, when it ran.
    global: Option<Tensor>,
    /// Sum over refined levels.
    local: Tensor,
    /// Sum over refined levels of the points before refinement (no gradient).
    unrefined: Tensor,
    levels: usize,
}

impl StepLosses {
    /// RMS distance from a sum over the refined levels, mean over levels.
    fn level_mean(&self, sum: &Tensor) -> Result<f32> {
        Ok((sum.to_scalar::<f32>()? / self.levels.max(1) as f32).sqrt())
    }
}

/// Mean squared distance between point sets (N, 3).
fn mean_squared_distance(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    Ok((a - b)?.sqr()?.sum(1)?.mean(0)?)
}

/// Forward pass with the losses: the global stage on rotated grids (unless
/// the local stage alone learns from noisy true starts), then per refined
/// level a random vertex subset refined from the upsampled (unrefined) chain
/// of the detached start points.
fn step_losses(
    tofu: &Tofu,
    inputs: &Tensor,
    projections: &Tensor,
    truth: &[Tensor],
    rotation: &Tensor,
    settings: &TrainSettings,
    rng: &mut impl Rng,
) -> Result<StepLosses> {
    let coarsest = truth.len() - 1;
    let (mut features, mut dense_features) = tofu.features(inputs)?;
    if settings.stages == TrainedStages::Local {
        (features, dense_features) = (features.detach(), dense_features.detach());
    }
    let needs_global =
        settings.stages == TrainedStages::All || settings.local_start_noise_cm.is_none();
    let coarse = if needs_global {
        Some(
            tofu.global()
                .rotated(rotation)?
                .predict(&features, projections)?,
        )
    } else {
        None
    };
    let global_loss = coarse
        .as_ref()
        .map(|coarse| mean_squared_distance(coarse, &truth[coarsest]))
        .transpose()?;
    let mut previous = match (settings.local_start_noise_cm, &coarse) {
        (Some(sigma), _) => with_noise(&truth[coarsest], sigma, rng)?,
        (None, Some(coarse)) => coarse.detach(),
        (None, None) => unreachable!("the global stage runs without start noise"),
    };
    let local = tofu.local().rotated(rotation)?;
    let mut local_loss = Tensor::zeros((), DType::F32, inputs.device())?;
    let mut unrefined_loss = local_loss.clone();
    let mut levels = 0;
    for level in (1..coarsest).rev() {
        let up = tofu.upsampler().upsample(&previous, level)?;
        let n = up.dim(0)?;
        let picked: Vec<u32> = rand::seq::index::sample(rng, n, settings.local_vertices.min(n))
            .into_iter()
            .map(|i| i as u32)
            .collect();
        let index = Tensor::new(picked.as_slice(), inputs.device())?;
        let start = up.index_select(&index, 0)?;
        let refined = local.refine_vertices(
            &dense_features,
            projections,
            &start,
            &local.uvs(level).index_select(&index, 0)?,
        )?;
        let target = truth[level].index_select(&index, 0)?;
        local_loss = (local_loss + mean_squared_distance(&refined, &target)?)?;
        unrefined_loss = (unrefined_loss + mean_squared_distance(&start, &target)?)?;
        levels += 1;
        previous = up;
    }
    Ok(StepLosses {
        global: global_loss,
        local: local_loss,
        unrefined: unrefined_loss,
        levels,
    })
}

/// `points` (N, 3) plus independent Gaussian noise of `sigma` per axis.
fn with_noise(points: &Tensor, sigma: f64, rng: &mut impl Rng) -> Result<Tensor> {
    let noise: Vec<f32> = (0..points.elem_count())
        .map(|_| (Distribution::<f64>::sample(&StandardNormal, rng) * sigma) as f32)
        .collect();
    Ok((points + Tensor::from_vec(noise, points.shape(), points.device())?)?)
}

/// Writes weights, optimiser state, run state and the bundle (weights
/// renamed to reference names), each file whole or not at all: a run
/// stopped while it checkpoints resumes from the checkpoint before.
#[allow(clippy::too_many_arguments)]
fn save(
    varmap: &VarMap,
    optimiser: &Adam,
    files: &RunFiles,
    step: u64,
    settings: &TrainSettings,
    config: &ModelConfig,
    hierarchy: &MeshHierarchy,
    bundle_path: &Path,
) -> Result<()> {
    write_atomically(&files.weights, |path| Ok(varmap.save(path)?))?;
    write_atomically(&files.optimiser, |path| optimiser.save(path))?;
    let state = TrainState {
        step,
        settings: settings.clone(),
    };
    let state = serde_json::to_string_pretty(&state)?;
    write_atomically(&files.state, |path| Ok(std::fs::write(path, &state)?))?;
    let mut global = HashMap::new();
    let mut dense = HashMap::new();
    for (name, var) in varmap.data().lock().expect("variable map lock").iter() {
        let tensor = Var::as_tensor(var).copy()?;
        if let Some(key) = name.strip_prefix("global.") {
            global.insert(key.to_string(), tensor);
        } else if let Some(key) = name.strip_prefix("dense.") {
            dense.insert(key.to_string(), tensor);
        }
    }
    let bundle = ModelBundle {
        config: config.clone(),
        global,
        dense,
        hierarchy: hierarchy.clone(),
        shape_prior: None,
        surface_prior: None,
    };
    Ok(bundle.save(bundle_path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_follows_its_changes() {
        let settings = TrainSettings {
            steps: 10,
            learning_rate: 1e-3,
            learning_rate_changes: vec!["5=1e-4".parse().unwrap(), "2 = 3e-4".parse().unwrap()],
            subjects: 1,
            min_views: 4,
            local_vertices: 1,
            seed: 0,
            checkpoint_every: 1,
            stages: TrainedStages::All,
            local_start_noise_cm: None,
            init_from: None,
            dense_colour: DenseColour::None,
            conditions: Conditions::Studio,
        };
        let rates: Vec<f64> = [0, 1, 2, 4, 5, 9]
            .map(|step| settings.learning_rate_at(step))
            .to_vec();
        assert_eq!(rates, [1e-3, 1e-3, 3e-4, 3e-4, 1e-4, 1e-4]);
        for bad in ["2100", "x=1e-4", "10=fast", "10=-1e-4", "10=0"] {
            assert!(bad.parse::<RateChange>().is_err(), "{bad} parsed");
        }
    }
}
