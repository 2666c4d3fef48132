//! Model bundles: one safetensors file with everything a reconstruction
//! needs. Tensors: the global model's weights under `global.` and the dense
//! model's under `dense.` (reference state-dict names after the prefix), and
//! the mesh hierarchy (`hierarchy.faces_l{l}`, `hierarchy.uv_l{l}`,
//! `hierarchy.U_l{l}_{rows,cols,vals,shape}`), and optionally the coarsest
//! level's shape prior (`shape_prior.*`, [`ShapePrior`]) and the surface
//! fit's prior of a finer level (`surface_prior.*`). Metadata `tofu_rig.config`:
//! the [`ModelConfig`] as JSON (architecture, grids, world unit).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use super::config::{ModelConfig, TrackingOverrides, TrackingSettings, TrackingSettingsError};
use super::refine::shape_prior::ShapePrior;
use super::refine::surface_fit::FinestFit;
use crate::files::write_atomically;
use crate::mesh::hierarchy::MeshHierarchy;

/// Metadata key of the configuration.
pub const CONFIG_KEY: &str = "tofu_rig.config";

/// Why a bundle cannot be read or written.
#[derive(Debug, thiserror::Error)]
#[error("model bundle {path}: {problem}")]
pub struct BundleError {
    /// File path.
    pub path: String,
    /// What is wrong (naming the tensor or field).
    pub problem: String,
}

/// A loaded bundle.
#[derive(Debug, Clone)]
pub struct ModelBundle {
    /// Architecture and placement.
    pub config: ModelConfig,
    /// Global model weights, reference names.
    pub global: HashMap<String, Tensor>,
    /// Dense model weights, reference names.
    pub dense: HashMap<String, Tensor>,
    /// Mesh hierarchy, level 0 finest.
    pub hierarchy: MeshHierarchy,
    /// Fitted to the global stage's points, when present.
    pub shape_prior: Option<ShapePrior>,
    /// Fitted to the swept finest surface ([`ModelConfig::surface_fit`]).
    pub surface_prior: Option<ShapePrior>,
}

impl ModelBundle {
    /// This bundle without the finest level's surface sweep and the surface
    /// fit that follows it (the fit fits the swept surface): the networks'
    /// mesh as it is.
    pub fn without_surface_refinement(mut self) -> ModelBundle {
        self.config.surface_sweep = None;
        self.config.surface_fit = None;
        self.surface_prior = None;
        self
    }

    /// Levels the local stage refines: all but the coarsest (the global
    /// stage's) and the finest (only upsampled).
    pub fn refinable_levels(&self) -> usize {
        self.hierarchy.levels.len().saturating_sub(2)
    }

    /// The model's own tracking settings with `overrides` applied.
    pub fn tracking_settings(
        &self,
        overrides: &TrackingOverrides,
    ) -> Result<TrackingSettings, TrackingSettingsError> {
        self.config.tracking.with_overrides(
            overrides,
            self.refinable_levels(),
            self.reads_sweep_depths(),
        )
    }

    /// Whether the surface steps measure the sweep's minimum depths (a
    /// set's [`SurfaceConfidence`](crate::model::tofu::SurfaceConfidence)):
    /// a sweep, and a fit with its prior after it.
    pub fn reads_sweep_depths(&self) -> bool {
        let config = &self.config;
        config.surface_sweep.is_some()
            && self.surface_prior.is_some()
            && config.surface_fit.is_some()
    }

    /// Writes the bundle whole or not at all (the previous file stays until
    /// the new one is complete).
    pub fn save(&self, path: &Path) -> Result<(), BundleError> {
        let fail = |problem: String| BundleError {
            path: path.display().to_string(),
            problem,
        };
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for (prefix, weights) in [("global", &self.global), ("dense", &self.dense)] {
            for (name, tensor) in weights {
                tensors.insert(format!("{prefix}.{name}"), tensor.clone());
            }
        }
        let device = Device::Cpu;
        let tensor_error = |e: candle_core::Error| fail(e.to_string());
        for (prefix, prior) in [
            ("shape_prior", &self.shape_prior),
            ("surface_prior", &self.surface_prior),
        ] {
            if let Some(prior) = prior {
                for (name, tensor) in prior.to_tensors(&device).map_err(tensor_error)? {
                    tensors.insert(format!("{prefix}.{name}"), tensor);
                }
            }
        }
        let ints = |values: Vec<i64>, shape: Vec<usize>| {
            Tensor::from_vec(values, shape, &device).and_then(|t| t.to_dtype(DType::I64))
        };
        let counts: Vec<i64> = self
            .hierarchy
            .levels
            .iter()
            .map(|l| l.vertex_count as i64)
            .collect();
        tensors.insert(
            "hierarchy.num_nodes".into(),
            ints(counts.clone(), vec![counts.len()]).map_err(tensor_error)?,
        );
        for (l, level) in self.hierarchy.levels.iter().enumerate() {
            let faces: Vec<i64> = level.faces.iter().flatten().map(|&v| v as i64).collect();
            tensors.insert(
                format!("hierarchy.faces_l{l}"),
                ints(faces, vec![level.faces.len(), 3]).map_err(tensor_error)?,
            );
            if let Some(ids) = &level.template_ids {
                tensors.insert(
                    format!("hierarchy.ids_l{l}"),
                    ints(ids.iter().map(|&i| i as i64).collect(), vec![ids.len()])
                        .map_err(tensor_error)?,
                );
            }
            let uvs: Vec<f32> = level.uvs.iter().flatten().copied().collect();
            tensors.insert(
                format!("hierarchy.uv_l{l}"),
                Tensor::from_vec(uvs, (level.vertex_count, 2), &device).map_err(tensor_error)?,
            );
        }
        for (l, u) in self.hierarchy.upsampling.iter().enumerate() {
            let nnz = u.values.len();
            tensors.insert(
                format!("hierarchy.U_l{l}_rows"),
                ints(u.rows.iter().map(|&r| r as i64).collect(), vec![nnz])
                    .map_err(tensor_error)?,
            );
            tensors.insert(
                format!("hierarchy.U_l{l}_cols"),
                ints(u.cols.iter().map(|&c| c as i64).collect(), vec![nnz])
                    .map_err(tensor_error)?,
            );
            tensors.insert(
                format!("hierarchy.U_l{l}_vals"),
                Tensor::from_vec(u.values.clone(), nnz, &device).map_err(tensor_error)?,
            );
            tensors.insert(
                format!("hierarchy.U_l{l}_shape"),
                ints(vec![u.shape.0 as i64, u.shape.1 as i64], vec![2]).map_err(tensor_error)?,
            );
        }
        let config = serde_json::to_string(&self.config).map_err(|e| fail(e.to_string()))?;
        let metadata = HashMap::from([(CONFIG_KEY.to_string(), config)]);
        let bytes = safetensors::serialize(
            tensors.iter().map(|(k, v)| (k.clone(), TensorView(v))),
            Some(metadata),
        )
        .map_err(|e| fail(e.to_string()))?;
        write_atomically(path, |temporary| Ok(std::fs::write(temporary, &bytes)?))
            .map_err(|e| fail(format!("cannot write: {}", e.root_cause())))
    }

    /// Reads a bundle; every problem names the tensor or field.
    pub fn load(path: &Path, device: &Device) -> Result<ModelBundle, BundleError> {
        let bytes = std::fs::read(path).map_err(|e| BundleError {
            path: path.display().to_string(),
            problem: format!("cannot read: {e}"),
        })?;
        ModelBundle::from_bytes(&bytes, &path.display().to_string(), device)
    }

    /// A bundle from the bytes of a file; `origin` names it in errors.
    pub fn from_bytes(
        bytes: &[u8],
        origin: &str,
        device: &Device,
    ) -> Result<ModelBundle, BundleError> {
        let fail = |problem: String| BundleError {
            path: origin.to_string(),
            problem,
        };
        let (_, header) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| fail(e.to_string()))?;
        let config_text = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(CONFIG_KEY))
            .ok_or_else(|| fail(format!("no `{CONFIG_KEY}` metadata")))?;
        let config: ModelConfig =
            serde_json::from_str(config_text).map_err(|e| fail(format!("`{CONFIG_KEY}`: {e}")))?;
        config
            .check()
            .map_err(|e| fail(format!("`{CONFIG_KEY}`: {e}")))?;
        if let Some(sweep) = &config.surface_sweep {
            sweep
                .check()
                .map_err(|e| fail(format!("`{CONFIG_KEY}` surface_sweep: {e}")))?;
        }
        if let Some(fit) = &config.surface_fit {
            fit.check()
                .map_err(|e| fail(format!("`{CONFIG_KEY}` surface_fit: {e}")))?;
        }
        if let Some(detail) = &config.surface_detail {
            detail
                .check(config.surface_sweep.is_some())
                .map_err(|e| fail(format!("`{CONFIG_KEY}` surface_detail: {e}")))?;
        }
        let all = candle_core::safetensors::load_buffer(bytes, device)
            .map_err(|e| fail(e.to_string()))?;
        for (name, tensor) in &all {
            if let Some(problem) = non_finite(tensor).map_err(|e| fail(format!("`{name}`: {e}")))? {
                return Err(fail(format!("`{name}` {problem}")));
            }
        }
        let mut global = HashMap::new();
        let mut dense = HashMap::new();
        let mut hierarchy_tensors = HashMap::new();
        let mut prior_tensors = HashMap::new();
        let mut surface_prior_tensors = HashMap::new();
        for (name, tensor) in all {
            if let Some(key) = name.strip_prefix("global.") {
                global.insert(key.to_string(), tensor);
            } else if let Some(key) = name.strip_prefix("dense.") {
                dense.insert(key.to_string(), tensor);
            } else if let Some(key) = name.strip_prefix("hierarchy.") {
                hierarchy_tensors.insert(key.to_string(), tensor);
            } else if let Some(key) = name.strip_prefix("shape_prior.") {
                prior_tensors.insert(key.to_string(), tensor);
            } else if let Some(key) = name.strip_prefix("surface_prior.") {
                surface_prior_tensors.insert(key.to_string(), tensor);
            }
        }
        let hierarchy = hierarchy_from_tensors(&hierarchy_tensors).map_err(fail)?;
        let shape_prior = if prior_tensors.is_empty() {
            None
        } else {
            Some(ShapePrior::from_tensors(&prior_tensors, "shape_prior").map_err(fail)?)
        };
        let coarsest = hierarchy.levels.last().map_or(0, |l| l.vertex_count);
        if let Some(prior) = &shape_prior
            && prior.point_count() != coarsest
        {
            return Err(fail(format!(
                "`shape_prior.mean` has {} points, the hierarchy's coarsest level {coarsest}",
                prior.point_count()
            )));
        }
        let surface_prior = if surface_prior_tensors.is_empty() {
            None
        } else {
            Some(ShapePrior::from_tensors(&surface_prior_tensors, "surface_prior").map_err(fail)?)
        };
        check_surface_fit(&config, &hierarchy, surface_prior.as_ref()).map_err(fail)?;
        Ok(ModelBundle {
            config,
            global,
            dense,
            hierarchy,
            shape_prior,
            surface_prior,
        })
    }
}

/// Where a floating-point tensor holds NaN or an infinity, if it does
/// (weights like that reconstruct garbage, silently).
fn non_finite(tensor: &Tensor) -> candle_core::Result<Option<String>> {
    if tensor.dtype().is_int() {
        return Ok(None);
    }
    let values = tensor
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    Ok(values.iter().position(|v| !v.is_finite()).map(|at| {
        let count = values.iter().filter(|v| !v.is_finite()).count();
        format!(
            "holds {count} non-finite values (the first, {}, at element {at})",
            values[at]
        )
    }))
}

/// A configured surface fit needs its prior, on a level nested in the
/// finest; a prior needs the fit configured.
fn check_surface_fit(
    config: &ModelConfig,
    hierarchy: &MeshHierarchy,
    prior: Option<&ShapePrior>,
) -> Result<(), String> {
    match (&config.surface_fit, prior) {
        (None, None) => Ok(()),
        (None, Some(_)) => Err(format!(
            "`surface_prior.*` tensors but no `surface_fit` in `{CONFIG_KEY}`"
        )),
        (Some(_), None) => Err(format!(
            "`{CONFIG_KEY}` surface_fit needs the `surface_prior.*` tensors"
        )),
        (Some(_), Some(_)) if config.surface_sweep.is_none() => Err(format!(
            "`{CONFIG_KEY}` surface_fit needs a surface_sweep: it fits the swept surface"
        )),
        (Some(fit), Some(prior)) => FinestFit::new(*fit, prior.clone(), hierarchy)
            .map(|_| ())
            .map_err(|e| format!("`{CONFIG_KEY}` {e}")),
    }
}

fn hierarchy_from_tensors(tensors: &HashMap<String, Tensor>) -> Result<MeshHierarchy, String> {
    let get = |name: &str| {
        tensors
            .get(name)
            .ok_or_else(|| format!("missing tensor `hierarchy.{name}`"))
    };
    let ints = |name: &str| -> Result<Vec<i64>, String> {
        get(name)?
            .to_dtype(DType::I64)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<i64>())
            .map_err(|e| format!("`hierarchy.{name}`: {e}"))
    };
    let floats = |name: &str| -> Result<Vec<f32>, String> {
        get(name)?
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| format!("`hierarchy.{name}`: {e}"))
    };
    MeshHierarchy::from_arrays(ints, floats)
}

/// A candle tensor as a safetensors view (CPU bytes).
struct TensorView<'a>(&'a Tensor);

impl safetensors::View for TensorView<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        // Bundles hold i64 indices, f16 prior bases and f32 values; anything
        // else is stored as f32.
        match self.0.dtype() {
            DType::I64 => safetensors::Dtype::I64,
            DType::F16 => safetensors::Dtype::F16,
            _ => safetensors::Dtype::F32,
        }
    }

    fn shape(&self) -> &[usize] {
        self.0.dims()
    }

    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        let flat = self.0.flatten_all();
        let bytes = match self.0.dtype() {
            DType::I64 => flat
                .and_then(|t| t.to_vec1::<i64>())
                .map(|v| v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            DType::F16 => flat
                .and_then(|t| t.to_vec1::<half::f16>())
                .map(|v| v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            _ => flat
                .and_then(|t| t.to_dtype(DType::F32))
                .and_then(|t| t.to_vec1::<f32>())
                .map(|v| v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        };
        std::borrow::Cow::Owned(bytes.unwrap_or_default())
    }

    fn data_len(&self) -> usize {
        let bytes = match self.0.dtype() {
            DType::I64 => 8,
            DType::F16 => 2,
            _ => 4,
        };
        self.0.elem_count() * bytes
    }
}
