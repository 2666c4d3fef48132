//! The ICT-FaceKit morphable face model: topology, identity and expression
//! shapes, gaze and rigid head pose.
//!
//! Files (see the model folder's README): `generic_neutral_mesh.obj` (topology,
//! UVs, materials), `shapes.safetensors` (neutral, 100 identity and 53
//! expression deltas, centimetres), `vertex_indices.json` (expression order,
//! 68 landmark vertices). Everything is converted to metres on load.
//!
//! vertices = neutral + Σ aᵢ·identityᵢ + Σ eⱼ·expressionⱼ, then the eyeballs
//! rotate for gaze and the head moves rigidly (`world_from_head`).

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use half::f16;
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use safetensors::SafeTensors;

use crate::mesh::{self, Topology};

/// Face area (incl. forehead, ears, front of neck): the output topology.
pub const FACE_VERTICES: Range<usize> = 0..9409;
/// Polygons (all quads) of the face area.
pub const FACE_POLYGONS: Range<usize> = 0..9230;
/// Narrow face area, for evaluation.
pub const NARROW_FACE_VERTICES: Range<usize> = 0..6706;
/// Left eyeball (sclera and iris).
pub const EYEBALL_LEFT: Range<usize> = 21451..23021;
/// Right eyeball (sclera and iris).
pub const EYEBALL_RIGHT: Range<usize> = 23021..24591;
/// Sclera and iris vertex ranges of each eye.
pub const EYES: [(Range<usize>, Range<usize>); 2] =
    [(21451..22221, 22221..23021), (23021..23791, 23791..24591)];
/// Identity modes in the model.
pub const IDENTITY_COUNT: usize = 100;
/// Expression blendshapes in the model.
pub const EXPRESSION_COUNT: usize = 53;

const METRES_PER_CM: f32 = 0.01;

/// Environment variable naming the face model folder.
pub const FACE_MODEL_ENV: &str = "TOFU_FACE_MODEL";
/// Where the face model is looked for when no path is given: beside the
/// repository, as the workspace lays it out.
pub const DEFAULT_FACE_MODEL_DIR: &str = "../shared/facemodel/ict-facekit";

/// The face model folder: an explicit path, else `$TOFU_FACE_MODEL`, else
/// [`DEFAULT_FACE_MODEL_DIR`].
pub fn face_model_dir(explicit: Option<&Path>) -> PathBuf {
    explicit
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os(FACE_MODEL_ENV).map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(DEFAULT_FACE_MODEL_DIR))
}

/// Why the face model cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum FaceModelError {
    /// The folder or one of its files is missing or unreadable.
    #[error("face model: cannot read {path}: {source} (set --face-model or {FACE_MODEL_ENV})")]
    Read {
        /// File path.
        path: String,
        /// I/O failure.
        source: std::io::Error,
    },
    /// The mesh file is malformed.
    #[error("face model: {0}")]
    Obj(#[from] mesh::ObjError),
    /// A file's content does not match the model's layout.
    #[error("face model: {path}: {problem}")]
    Content {
        /// File path.
        path: String,
        /// What does not match.
        problem: String,
    },
}

/// Parameters of one face instance.
#[derive(Debug, Clone, PartialEq)]
pub struct FaceParams {
    /// Identity coefficients (standard deviations), [`IDENTITY_COUNT`] long.
    pub identity: Vec<f32>,
    /// Expression blendshape weights in [0, 1], [`EXPRESSION_COUNT`] long.
    pub expression: Vec<f32>,
    /// Gaze as (yaw right, pitch up) in radians, both eyes.
    pub gaze_rad: [f32; 2],
    /// Head frame (the model's: y up, face along +z, metres) → world.
    pub world_from_head: Isometry3<f32>,
    /// A displacement of every head vertex (metres, head frame) added to
    /// the model's shapes: a face off the model's span
    /// ([`super::off_span`]); `None` for the model's own faces.
    pub off_span: Option<Arc<[Vector3<f32>]>>,
}

impl FaceParams {
    /// The mean face, neutral expression, looking ahead, at the world origin.
    pub fn neutral() -> FaceParams {
        FaceParams {
            identity: vec![0.0; IDENTITY_COUNT],
            expression: vec![0.0; EXPRESSION_COUNT],
            gaze_rad: [0.0; 2],
            world_from_head: Isometry3::identity(),
            off_span: None,
        }
    }
}

/// Names one stored shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShapeIndex {
    /// Identity mode `i` (0..100).
    Identity(usize),
    /// Expression blendshape `i` (0..53).
    Expression(usize),
}

/// The loaded morphable model.
pub struct FaceModel {
    /// Whole-head topology (all materials), triangulated.
    pub topology: Topology,
    /// The output topology: the face area, over vertices [`FACE_VERTICES`].
    pub face_topology: Topology,
    /// Expression names in weight order.
    pub expression_names: Vec<String>,
    /// The 68 Multi-PIE landmark vertices.
    pub landmarks: Vec<u32>,
    neutral: Vec<Vector3<f32>>,
    /// Shape deltas in metres, shape-major: `[shape][vertex]`.
    identity: Vec<Vec<Vector3<f32>>>,
    expression: Vec<Vec<Vector3<f32>>>,
}

const LANDMARKS_PROBLEM: &str = "`idx_to_landmark_verts` must list 68 vertex indices";

/// The 68 landmark vertex indices of `vertex_indices.json`.
fn parse_landmarks(indices: &serde_json::Value) -> Option<Vec<u32>> {
    indices["idx_to_landmark_verts"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_u64().and_then(|i| u32::try_from(i).ok()))
                .collect::<Vec<u32>>()
        })
        .filter(|l| l.len() == 68)
}

/// The 68 Multi-PIE landmark vertices of the model in `dir` (template
/// indices), read from its `vertex_indices.json` alone.
pub fn landmark_indices(dir: &Path) -> Result<Vec<u32>, FaceModelError> {
    let path = dir.join("vertex_indices.json");
    let content = |problem: String| FaceModelError::Content {
        path: path.display().to_string(),
        problem,
    };
    let indices: serde_json::Value =
        serde_json::from_slice(&read(&path)?).map_err(|e| content(e.to_string()))?;
    parse_landmarks(&indices).ok_or_else(|| content(LANDMARKS_PROBLEM.into()))
}

impl FaceModel {
    /// Loads the model from its folder.
    pub fn load(dir: &Path) -> Result<FaceModel, FaceModelError> {
        let obj = mesh::read_obj(&dir.join("generic_neutral_mesh.obj"))?;
        let topology = Topology::from_obj(&obj);
        let face_topology = (obj.polygons.len() >= FACE_POLYGONS.end)
            .then(|| Topology::from_obj_region(&obj, FACE_POLYGONS, FACE_VERTICES.end))
            .filter(Topology::is_closed_over_vertices)
            .ok_or_else(|| FaceModelError::Content {
                path: dir.join("generic_neutral_mesh.obj").display().to_string(),
                problem: format!(
                    "polygons {FACE_POLYGONS:?} must exist and use only vertices {FACE_VERTICES:?} (the face area)"
                ),
            })?;
        let shapes_path = dir.join("shapes.safetensors");
        let bytes = read(&shapes_path)?;
        let content = |problem: String| FaceModelError::Content {
            path: shapes_path.display().to_string(),
            problem,
        };
        let tensors = SafeTensors::deserialize(&bytes).map_err(|e| content(e.to_string()))?;
        let vertex_count = obj.positions.len();
        // The region ranges (face, eyes, mouth) are those of ICT-FaceKit.
        if vertex_count < EYEBALL_RIGHT.end {
            return Err(FaceModelError::Content {
                path: dir.join("generic_neutral_mesh.obj").display().to_string(),
                problem: format!(
                    "{vertex_count} vertices; the ICT-FaceKit layout needs at least {}",
                    EYEBALL_RIGHT.end
                ),
            });
        }
        let neutral = shape_rows(&tensors, "neutral", 1, vertex_count).map_err(content)?;
        let identity =
            shape_rows(&tensors, "identity", IDENTITY_COUNT, vertex_count).map_err(content)?;
        let expression =
            shape_rows(&tensors, "expression", EXPRESSION_COUNT, vertex_count).map_err(content)?;

        let indices_path = dir.join("vertex_indices.json");
        let indices: serde_json::Value =
            serde_json::from_slice(&read(&indices_path)?).map_err(|e| FaceModelError::Content {
                path: indices_path.display().to_string(),
                problem: e.to_string(),
            })?;
        let index_content = |problem: &str| FaceModelError::Content {
            path: indices_path.display().to_string(),
            problem: problem.to_string(),
        };
        let expression_names: Vec<String> = indices["expressions"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|v| v.as_str().map(str::to_string))
                    .collect()
            })
            .filter(|names: &Vec<String>| names.len() == EXPRESSION_COUNT)
            .ok_or_else(|| index_content("`expressions` must list 53 names"))?;
        let landmarks = parse_landmarks(&indices)
            .filter(|l| l.iter().all(|&i| (i as usize) < vertex_count))
            .ok_or_else(|| index_content(LANDMARKS_PROBLEM))?;

        Ok(FaceModel {
            topology,
            face_topology,
            expression_names,
            landmarks,
            neutral: neutral.into_iter().next().unwrap_or_default(),
            identity,
            expression,
        })
    }

    /// Number of vertices of the whole head.
    pub fn vertex_count(&self) -> usize {
        self.neutral.len()
    }

    /// Neutral head vertices, metres, head frame.
    pub fn neutral(&self) -> &[Vector3<f32>] {
        &self.neutral
    }

    /// Index of an expression by name.
    pub fn expression_index(&self, name: &str) -> Option<usize> {
        self.expression_names.iter().position(|n| n == name)
    }

    /// One stored shape delta (metres): identity modes first, then expressions.
    pub fn shape_delta(&self, shape: ShapeIndex) -> &[Vector3<f32>] {
        match shape {
            ShapeIndex::Identity(i) => &self.identity[i],
            ShapeIndex::Expression(i) => &self.expression[i],
        }
    }

    /// Reads a shape in the original per-shape OBJ format (the full mesh of
    /// that shape, centimetres) as a delta from the neutral, metres.
    pub fn delta_from_obj(&self, path: &Path) -> Result<Vec<Vector3<f32>>, FaceModelError> {
        let obj = mesh::read_obj(path)?;
        if obj.positions.len() != self.vertex_count() {
            return Err(FaceModelError::Content {
                path: path.display().to_string(),
                problem: format!(
                    "{} vertices, the model has {}",
                    obj.positions.len(),
                    self.vertex_count()
                ),
            });
        }
        Ok(obj
            .positions
            .iter()
            .zip(&self.neutral)
            .map(|(p, n)| Vector3::from(*p) * METRES_PER_CM - n)
            .collect())
    }

    /// Head vertices in the head frame (metres), before gaze and pose.
    pub fn shape(&self, params: &FaceParams) -> Vec<Vector3<f32>> {
        let mut vertices = self.neutral.clone();
        let shapes = self.identity.iter().zip(&params.identity);
        let expressions = self.expression.iter().zip(&params.expression);
        for (delta, &weight) in shapes.chain(expressions) {
            if weight != 0.0 {
                for (v, d) in vertices.iter_mut().zip(delta) {
                    *v += d * weight;
                }
            }
        }
        if let Some(off_span) = &params.off_span {
            for (v, d) in vertices.iter_mut().zip(off_span.iter()) {
                *v += d;
            }
        }
        vertices
    }

    /// All head vertices in the world, metres.
    pub fn evaluate(&self, params: &FaceParams) -> Vec<Point3<f32>> {
        let mut vertices = self.shape(params);
        let gaze = UnitQuaternion::from_euler_angles(-params.gaze_rad[1], params.gaze_rad[0], 0.0);
        for eye in [EYEBALL_LEFT, EYEBALL_RIGHT] {
            let eyeball = &mut vertices[eye];
            let centre = eyeball.iter().sum::<Vector3<f32>>() / eyeball.len() as f32;
            for v in eyeball.iter_mut() {
                *v = centre + gaze * (*v - centre);
            }
        }
        vertices
            .into_iter()
            .map(|v| params.world_from_head * Point3::from(v))
            .collect()
    }
}

fn read(path: &Path) -> Result<Vec<u8>, FaceModelError> {
    std::fs::read(path).map_err(|source| FaceModelError::Read {
        path: path.display().to_string(),
        source,
    })
}

/// Reads a `[shapes, vertices, 3]` (or `[vertices, 3]` for one shape) f32/f16
/// tensor in centimetres into per-shape vectors in metres.
fn shape_rows(
    tensors: &SafeTensors,
    name: &str,
    shapes: usize,
    vertices: usize,
) -> Result<Vec<Vec<Vector3<f32>>>, String> {
    let view = tensors
        .tensor(name)
        .map_err(|e| format!("tensor `{name}`: {e}"))?;
    let expected: Vec<usize> = if shapes == 1 {
        vec![vertices, 3]
    } else {
        vec![shapes, vertices, 3]
    };
    if view.shape() != expected.as_slice() {
        return Err(format!(
            "tensor `{name}` has shape {:?}, expected {expected:?}",
            view.shape()
        ));
    }
    let values: Vec<f32> = match view.dtype() {
        safetensors::Dtype::F32 => view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        safetensors::Dtype::F16 => view
            .data()
            .chunks_exact(2)
            .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        other => {
            return Err(format!(
                "tensor `{name}` has dtype {other:?}, expected F32 or F16"
            ));
        }
    };
    Ok(values
        .chunks_exact(vertices * 3)
        .map(|shape| {
            shape
                .chunks_exact(3)
                .map(|v| Vector3::new(v[0], v[1], v[2]) * METRES_PER_CM)
                .collect()
        })
        .collect())
}
