//! Reference-parity fixtures (`../shared/fixtures/tofu-reference-parity/`
//! and folders like it): inputs, recipe weights, stored reference outputs and
//! their tolerances; and the checks of this port against them, step by step
//! along the fixture's test ladder.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, IndexOp, Module, Tensor};
use candle_nn::VarBuilder;

use super::fixture::fixture_weights;
use crate::mesh::hierarchy::MeshHierarchy;
use crate::model::bundle::ModelBundle;
use crate::model::config::{DenseColour, ModelConfig};
use crate::model::feature_net::{FeatureNet, FeatureNetConfig};
use crate::model::global::GlobalStage;
use crate::model::local::LocalStage;
use crate::model::preprocess::normalized_input;
use crate::model::upsample::Upsampler;
use crate::model::v2v::{V2v, V2vConfig};

/// Why a fixture cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ParityError {
    /// A fixture file is missing or malformed.
    #[error("{path}: {problem}")]
    Fixture {
        /// File path.
        path: String,
        /// What is wrong.
        problem: String,
    },
    /// Computing an output failed.
    #[error("computing `{output}`: {source}")]
    Compute {
        /// The output being computed.
        output: String,
        /// candle's error.
        source: candle_core::Error,
    },
}

/// One output compared with the reference.
#[derive(Debug, Clone, PartialEq)]
pub struct ParityCheck {
    /// Output name (as in `outputs.safetensors`).
    pub output: String,
    /// Which tolerance applies (`end_to_end`, `dense_stage_given_stored_pts_global`).
    pub scope: String,
    /// Largest absolute difference over all elements.
    pub max_abs_error: f64,
    /// The fixture's tolerance.
    pub tolerance: f64,
}

impl ParityCheck {
    /// Within tolerance.
    pub fn passed(&self) -> bool {
        self.max_abs_error <= self.tolerance
    }
}

/// An opened fixture folder.
pub struct ParityFixture {
    dir: PathBuf,
    outputs: HashMap<String, Tensor>,
    tolerances: serde_json::Value,
    /// View image files in run order.
    pub views: Vec<PathBuf>,
    device: Device,
    /// Weights and hierarchy to check instead of the fixture's recipe.
    model: Option<ModelBundle>,
}

impl ParityFixture {
    /// Opens a fixture folder (`cameras.json`, view PNGs, `outputs.safetensors`,
    /// `parity_report.json`, `weights_manifest.json`).
    pub fn open(dir: &Path, device: &Device) -> Result<ParityFixture, ParityError> {
        let fail = |file: &str, problem: String| ParityError::Fixture {
            path: dir.join(file).display().to_string(),
            problem,
        };
        let read_json = |file: &str| -> Result<serde_json::Value, ParityError> {
            let text =
                std::fs::read_to_string(dir.join(file)).map_err(|e| fail(file, e.to_string()))?;
            serde_json::from_str(&text).map_err(|e| fail(file, e.to_string()))
        };
        let cameras = read_json("cameras.json")?;
        let report = read_json("parity_report.json")?;
        let views = cameras["views"]
            .as_array()
            .ok_or_else(|| fail("cameras.json", "no `views` list".into()))?
            .iter()
            .map(|v| v["image"].as_str().map(|name| dir.join(name)))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| fail("cameras.json", "a view without `image`".into()))?;
        let outputs = candle_core::safetensors::load(dir.join("outputs.safetensors"), device)
            .map_err(|e| fail("outputs.safetensors", e.to_string()))?;
        Ok(ParityFixture {
            dir: dir.to_path_buf(),
            outputs,
            tolerances: report["tolerances"].clone(),
            views,
            device: device.clone(),
            model: None,
        })
    }

    /// A stored reference output.
    pub fn output(&self, name: &str) -> Result<&Tensor, ParityError> {
        self.outputs.get(name).ok_or_else(|| ParityError::Fixture {
            path: self.dir.join("outputs.safetensors").display().to_string(),
            problem: format!("no tensor `{name}`"),
        })
    }

    /// Compares `actual` with the stored output `name` under `scope`'s tolerance.
    pub fn check(
        &self,
        name: &str,
        scope: &str,
        actual: &Tensor,
    ) -> Result<ParityCheck, ParityError> {
        let expected = self.output(name)?;
        let compute = |source| ParityError::Compute {
            output: name.to_string(),
            source,
        };
        if actual.dims() != expected.dims() {
            return Err(ParityError::Fixture {
                path: self.dir.join("outputs.safetensors").display().to_string(),
                problem: format!(
                    "`{name}` has shape {:?}, the port computed {:?}",
                    expected.dims(),
                    actual.dims()
                ),
            });
        }
        let max_abs_error = (actual - expected)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(0))
            .and_then(|d| d.to_scalar::<f32>())
            .map_err(compute)? as f64;
        let tolerance =
            self.tolerances[name][scope]
                .as_f64()
                .ok_or_else(|| ParityError::Fixture {
                    path: self.dir.join("parity_report.json").display().to_string(),
                    problem: format!("no tolerance `tolerances.{name}.{scope}`"),
                })?;
        Ok(ParityCheck {
            output: name.to_string(),
            scope: scope.to_string(),
            max_abs_error,
            tolerance,
        })
    }

    /// The network input of every view, (V, 3, H, W).
    pub fn inputs(&self) -> Result<Tensor, ParityError> {
        let views = self
            .views
            .iter()
            .map(|path| {
                let image = image::open(path)
                    .map_err(|e| ParityError::Fixture {
                        path: path.display().to_string(),
                        problem: e.to_string(),
                    })?
                    .to_rgb8();
                normalized_input(&image, &self.device).map_err(|source| ParityError::Compute {
                    output: "network input".into(),
                    source,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Tensor::stack(&views, 0).map_err(|source| ParityError::Compute {
            output: "network input".into(),
            source,
        })
    }

    /// A reference-architecture model bundle of this fixture: its recipe
    /// weights, its hierarchy and the reference configuration.
    pub fn bundle(&self) -> Result<ModelBundle, ParityError> {
        let manifest = self.dir.join("weights_manifest.json");
        let weights = |model: &str| {
            fixture_weights(&manifest, model, &self.device).map_err(|e| ParityError::Fixture {
                path: manifest.display().to_string(),
                problem: e.to_string(),
            })
        };
        let hierarchy = self.fixture_hierarchy()?;
        Ok(ModelBundle {
            config: ModelConfig::reference(),
            global: weights("sparse")?,
            dense: weights("dense")?,
            hierarchy,
            shape_prior: None,
            surface_prior: None,
        })
    }

    /// Feature maps of every view, (V, 8, H, W), by a model's feature net.
    fn all_view_features(&self, weights: &VarBuilder) -> Result<Tensor, ParityError> {
        let inputs = self.inputs()?;
        FeatureNet::new(
            &FeatureNetConfig::reference(),
            weights.pp("feature_net.model"),
        )
        .and_then(|net| net.forward(&inputs))
        .map_err(|source| ParityError::Compute {
            output: "features of all views".into(),
            source,
        })
    }

    /// The fixture's own mesh hierarchy.
    fn fixture_hierarchy(&self) -> Result<MeshHierarchy, ParityError> {
        let path = self.dir.join("hierarchy.safetensors");
        MeshHierarchy::load(&path).map_err(|e| ParityError::Fixture {
            path: path.display().to_string(),
            problem: e.problem,
        })
    }

    /// The hierarchy under test: the bundle's, or the fixture's.
    fn hierarchy(&self) -> Result<MeshHierarchy, ParityError> {
        match &self.model {
            Some(bundle) => Ok(bundle.hierarchy.clone()),
            None => self.fixture_hierarchy(),
        }
    }

    /// Checks `bundle`'s weights and hierarchy (a converted reference
    /// release, say) instead of the recipe's: they must be the fixture's.
    pub fn with_bundle(mut self, bundle: ModelBundle) -> ParityFixture {
        self.model = Some(bundle);
        self
    }

    /// The weights of model `sparse` (global) or `dense` (local): the
    /// recipe's, or those of the bundle given to [`Self::with_bundle`].
    pub fn weights(&self, model: &str) -> Result<VarBuilder<'static>, ParityError> {
        if let Some(bundle) = &self.model {
            let weights = if model == "dense" {
                &bundle.dense
            } else {
                &bundle.global
            };
            return Ok(VarBuilder::from_tensors(
                weights.clone(),
                candle_core::DType::F32,
                &self.device,
            ));
        }
        let manifest = self.dir.join("weights_manifest.json");
        let weights =
            fixture_weights(&manifest, model, &self.device).map_err(|e| ParityError::Fixture {
                path: manifest.display().to_string(),
                problem: e.to_string(),
            })?;
        Ok(VarBuilder::from_tensors(
            weights,
            candle_core::DType::F32,
            &self.device,
        ))
    }

    /// Ladder steps 2 and 3: the preprocessed input of view 0 and both
    /// feature networks' view-0 maps (every 4th row and column, as stored).
    pub fn check_inputs_and_features(&self) -> Result<Vec<ParityCheck>, ParityError> {
        let compute = |output: &str| {
            let output = output.to_string();
            move |source| ParityError::Compute {
                output: output.clone(),
                source,
            }
        };
        let inputs = self.inputs()?;
        let view0 = inputs.i(0..1).map_err(compute("img_view0_sub4"))?;
        let mut checks = vec![
            self.check(
                "img_view0_sub4",
                "end_to_end",
                &every_fourth(&view0.squeeze(0).map_err(compute("img_view0_sub4"))?)
                    .map_err(compute("img_view0_sub4"))?,
            )?,
        ];
        for (model, output) in [
            ("sparse", "feat_view0_global"),
            ("dense", "feat_view0_dense"),
        ] {
            let net = FeatureNet::new(
                &FeatureNetConfig::reference(),
                self.weights(model)?.pp("feature_net.model"),
            )
            .map_err(compute(output))?;
            let features = net
                .forward(&view0)
                .map_err(compute(output))?
                .squeeze(0)
                .map_err(compute(output))?;
            checks.push(self.check(
                output,
                "end_to_end",
                &every_fourth(&features).map_err(compute(output))?,
            )?);
        }
        Ok(checks)
    }
}

impl ParityFixture {
    /// `K·[R|t]` of every view, (V, 3, 4), in the fixture's world unit (cm).
    pub fn projections(&self) -> Result<Tensor, ParityError> {
        let path = self.dir.join("cameras.json");
        let fail = |problem: String| ParityError::Fixture {
            path: path.display().to_string(),
            problem,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| fail(e.to_string()))?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| fail(e.to_string()))?;
        let matrix = |value: &serde_json::Value, rows: usize, cols: usize| -> Option<Vec<f32>> {
            let m: Vec<f32> = value
                .as_array()?
                .iter()
                .flat_map(|r| r.as_array().into_iter().flatten())
                .map(|v| v.as_f64().map(|v| v as f32))
                .collect::<Option<_>>()?;
            (m.len() == rows * cols).then_some(m)
        };
        let mut projections = Vec::new();
        for (i, view) in json["views"].as_array().into_iter().flatten().enumerate() {
            let k =
                matrix(&view["K"], 3, 3).ok_or_else(|| fail(format!("views[{i}].K is not 3×3")))?;
            let rt = matrix(&view["RT"], 3, 4)
                .ok_or_else(|| fail(format!("views[{i}].RT is not 3×4")))?;
            let compute = |source| ParityError::Compute {
                output: "projections".into(),
                source,
            };
            let k = Tensor::from_vec(k, (3, 3), &self.device).map_err(compute)?;
            let rt = Tensor::from_vec(rt, (3, 4), &self.device).map_err(compute)?;
            projections.push(k.matmul(&rt).map_err(compute)?);
        }
        Tensor::stack(&projections, 0).map_err(|source| ParityError::Compute {
            output: "projections".into(),
            source,
        })
    }

    /// Ladder steps 4–6 for the global stage: sampling and fusion of all
    /// views' features on the 32³ grid (`vol_global`), the global V2V on the
    /// stored volume (`logits_global_ch*`, the component check) and on this
    /// port's volume, and the soft-argmax (`pts_global`), end to end.
    pub fn check_global_stage(&self) -> Result<(Vec<ParityCheck>, Tensor), ParityError> {
        let compute = |output: &str| {
            let output = output.to_string();
            move |source| ParityError::Compute {
                output: output.clone(),
                source,
            }
        };
        let weights = self.weights("sparse")?;
        let features = self.all_view_features(&weights)?;
        let net = V2v::new(
            &V2vConfig::reference_global(),
            weights.pp("sparse_point_net.global_net"),
        )
        .map_err(compute("global V2V"))?;
        let stage = GlobalStage::reference(net, &self.device).map_err(compute("global grid"))?;
        let volume = stage
            .volume(&features, &self.projections()?)
            .map_err(compute("vol_global"))?;
        let mut checks = vec![self.check("vol_global", "end_to_end", &volume)?];

        let channel =
            |logits: &Tensor, c: usize| logits.i((0, c)).map_err(compute("logits_global"));
        let stored_logits = stage
            .logits(self.output("vol_global")?)
            .map_err(compute("logits_global"))?;
        for (name, c) in [("logits_global_ch0", 0), ("logits_global_ch340", 340)] {
            let mut check = self.check(name, "end_to_end", &channel(&stored_logits, c)?)?;
            check.scope = "component (stored vol_global)".into();
            checks.push(check);
        }
        let logits = stage.logits(&volume).map_err(compute("logits_global"))?;
        for (name, c) in [("logits_global_ch0", 0), ("logits_global_ch340", 340)] {
            checks.push(self.check(name, "end_to_end", &channel(&logits, c)?)?);
        }
        let points = stage.points(&logits).map_err(compute("pts_global"))?;
        checks.push(self.check("pts_global", "end_to_end", &points)?);
        Ok((checks, points))
    }
}

/// Tolerance scope of the dense stage run from the stored global points.
pub const DENSE_SCOPE: &str = "dense_stage_given_stored_pts_global";

impl ParityFixture {
    /// Ladder steps 7–9: the dense stage from `pts_global` (the stored one for
    /// [`DENSE_SCOPE`], or this port's for `end_to_end`): upsampling with
    /// normals, local volumes and logits of the first four vertices (and the
    /// local V2V on the stored volumes), refinement of every vertex, and the
    /// final upsampling to level 0.
    pub fn check_dense_stage(
        &self,
        pts_global: &Tensor,
        scope: &str,
    ) -> Result<Vec<ParityCheck>, ParityError> {
        let compute = |output: &str| {
            let output = output.to_string();
            move |source| ParityError::Compute {
                output: output.clone(),
                source,
            }
        };
        let hierarchy = self.hierarchy()?;
        let upsampler = Upsampler::new(&hierarchy, &self.device).map_err(compute("hierarchy"))?;
        let weights = self.weights("dense")?;
        let features = self.all_view_features(&weights)?;
        let projections = self.projections()?;
        let net = V2v::new(
            &V2vConfig::reference_local(),
            weights.pp("densify_net.local_net"),
        )
        .map_err(compute("local V2V"))?;
        let stage = LocalStage::new(
            net,
            &hierarchy,
            &ModelConfig::reference().local_grid,
            DenseColour::None,
            &self.device,
        )
        .map_err(compute("local stage"))?;

        let mut checks = Vec::new();
        let mut points = pts_global.clone();
        for level in [2usize, 1] {
            let up_name = format!("up_l{level}");
            let up = upsampler
                .upsample(&points, level)
                .map_err(compute(&up_name))?;
            checks.push(self.check(&up_name, scope, &up)?);
            let feat_name = format!("local_feat_l{level}_first4");
            let logits_name = format!("local_logits_l{level}_first4");
            let first4 = up
                .narrow(0, 0, 4)
                .and_then(|v| stage.volumes(&features, &projections, &v, level, 0))
                .map_err(compute(&feat_name))?;
            checks.push(self.check(&feat_name, scope, &first4)?);
            let stored_logits = stage
                .logits(self.output(&feat_name)?)
                .map_err(compute(&logits_name))?;
            let mut component = self.check(&logits_name, DENSE_SCOPE, &stored_logits)?;
            component.scope = format!("component (stored {feat_name})");
            checks.push(component);
            let logits = stage.logits(&first4).map_err(compute(&logits_name))?;
            checks.push(self.check(&logits_name, scope, &logits)?);
            let pts_name = format!("pts_l{level}");
            points = stage
                .refine(&features, &projections, &up, level)
                .map_err(compute(&pts_name))?
                .points;
            checks.push(self.check(&pts_name, scope, &points)?);
        }
        let finest = upsampler.upsample(&points, 0).map_err(compute("pts_l0"))?;
        checks.push(self.check("pts_l0", scope, &finest)?);
        Ok(checks)
    }
}

impl ParityFixture {
    /// The whole ladder: inputs and features, the global stage, and the
    /// dense stage from the stored global points and from this port's.
    pub fn check_all(&self) -> Result<Vec<ParityCheck>, ParityError> {
        let mut checks = self.check_inputs_and_features()?;
        let (global, pts_global) = self.check_global_stage()?;
        checks.extend(global);
        checks.extend(self.check_dense_stage(self.output("pts_global")?, DENSE_SCOPE)?);
        checks.extend(self.check_dense_stage(&pts_global, "end_to_end")?);
        Ok(checks)
    }
}

/// (C, H, W) → (C, ⌈H/4⌉, ⌈W/4⌉): rows and columns 0, 4, 8, …
fn every_fourth(t: &Tensor) -> candle_core::Result<Tensor> {
    let (_, h, w) = t.dims3()?;
    let device = t.device();
    let rows = Tensor::arange_step(0u32, h as u32, 4, device)?;
    let cols = Tensor::arange_step(0u32, w as u32, 4, device)?;
    t.index_select(&rows, 1)?.index_select(&cols, 2)
}
