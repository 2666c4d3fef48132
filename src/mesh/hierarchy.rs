//! A coarse-to-fine mesh hierarchy (level 0 finest): per level the triangles
//! and per-vertex UVs, and per pair of levels the upsampling matrix U_l that
//! maps level l+1 to level l "with normals": fine = U_l · [P; Q] for coarse
//! positions P and unit vertex normals Q, so each fine vertex is a
//! barycentric combination of a coarse triangle plus an offset along its
//! interpolated normal (ToFu's Q_k and D_k blocks).

use std::path::Path;

use safetensors::SafeTensors;

/// A sparse matrix as COO triplets, sorted by (row, column).
#[derive(Debug, Clone, PartialEq)]
pub struct SparseMatrix {
    /// Rows, columns.
    pub shape: (usize, usize),
    /// Row of each entry.
    pub rows: Vec<u32>,
    /// Column of each entry.
    pub cols: Vec<u32>,
    /// Value of each entry.
    pub values: Vec<f32>,
}

/// One level of the hierarchy.
#[derive(Debug, Clone, PartialEq)]
pub struct HierarchyLevel {
    /// Vertices.
    pub vertex_count: usize,
    /// Triangles, counter-clockwise seen from outside.
    pub faces: Vec<[u32; 3]>,
    /// Per-vertex (u, v) in [0, 1].
    pub uvs: Vec<[f32; 2]>,
    /// Each vertex's index in the template mesh, where the level is a subset
    /// of it (hierarchies built here; the reference's are not): ground truth
    /// of any level is the template-topology truth at these indices.
    pub template_ids: Option<Vec<u32>>,
}

/// The hierarchy.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshHierarchy {
    /// Level 0 (finest) first.
    pub levels: Vec<HierarchyLevel>,
    /// `upsampling[l]` maps level l+1 to level l: shape (N_l, 2·N_{l+1}).
    pub upsampling: Vec<SparseMatrix>,
}

/// Why a hierarchy cannot be read.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {problem}")]
pub struct HierarchyError {
    /// File path.
    pub path: String,
    /// What is wrong.
    pub problem: String,
}

impl MeshHierarchy {
    /// Reads the safetensors layout of the parity fixtures: `num_nodes`,
    /// `faces_l{l}`, `U_l{l}_rows` / `_cols` / `_shape` (i32 or i64),
    /// `uv_l{l}`, `U_l{l}_vals` (f32).
    pub fn load(path: &Path) -> Result<MeshHierarchy, HierarchyError> {
        let fail = |problem: String| HierarchyError {
            path: path.display().to_string(),
            problem,
        };
        let bytes = std::fs::read(path).map_err(|e| fail(e.to_string()))?;
        let tensors = SafeTensors::deserialize(&bytes).map_err(|e| fail(e.to_string()))?;
        let ints = |name: &str| -> Result<Vec<i64>, String> {
            let view = tensors.tensor(name).map_err(|e| format!("`{name}`: {e}"))?;
            match view.dtype() {
                safetensors::Dtype::I32 => Ok(view
                    .data()
                    .chunks_exact(4)
                    .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64)
                    .collect()),
                safetensors::Dtype::I64 => Ok(view
                    .data()
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().expect("8-byte chunks")))
                    .collect()),
                other => Err(format!("`{name}` is {other:?}, expected I32 or I64")),
            }
        };
        let floats = |name: &str| -> Result<Vec<f32>, String> {
            let view = tensors.tensor(name).map_err(|e| format!("`{name}`: {e}"))?;
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(format!("`{name}` is {:?}, expected F32", view.dtype()));
            }
            Ok(view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect())
        };
        MeshHierarchy::from_arrays(ints, floats).map_err(fail)
    }

    /// Builds and checks a hierarchy from its named arrays (as in
    /// [`MeshHierarchy::load`]), whatever stores them.
    pub fn from_arrays(
        ints: impl Fn(&str) -> Result<Vec<i64>, String>,
        floats: impl Fn(&str) -> Result<Vec<f32>, String>,
    ) -> Result<MeshHierarchy, String> {
        let counts: Vec<usize> = ints("num_nodes")?
            .into_iter()
            .map(|n| n.max(0) as usize)
            .collect();
        let mut levels = Vec::new();
        for (l, &vertex_count) in counts.iter().enumerate() {
            let faces = ints(&format!("faces_l{l}"))?;
            if faces.len() % 3 != 0 || faces.iter().any(|&v| v < 0 || v as usize >= vertex_count) {
                return Err(format!(
                    "`faces_l{l}` must be (F, 3) indices below {vertex_count}"
                ));
            }
            let uvs = floats(&format!("uv_l{l}"))?;
            if uvs.len() != 2 * vertex_count {
                return Err(format!(
                    "`uv_l{l}` has {} values, expected {}",
                    uvs.len(),
                    2 * vertex_count
                ));
            }
            let template_ids = match ints(&format!("ids_l{l}")) {
                Ok(ids) if ids.len() == vertex_count && ids.iter().all(|&i| i >= 0) => {
                    Some(ids.into_iter().map(|i| i as u32).collect())
                }
                Ok(_) => return Err(format!("`ids_l{l}` must hold {vertex_count} indices")),
                Err(_) => None,
            };
            levels.push(HierarchyLevel {
                vertex_count,
                template_ids,
                faces: faces
                    .chunks_exact(3)
                    .map(|f| [f[0] as u32, f[1] as u32, f[2] as u32])
                    .collect(),
                uvs: uvs.chunks_exact(2).map(|uv| [uv[0], uv[1]]).collect(),
            });
        }
        let mut upsampling = Vec::new();
        for l in 0..counts.len().saturating_sub(1) {
            let shape = ints(&format!("U_l{l}_shape"))?;
            let rows = ints(&format!("U_l{l}_rows"))?;
            let cols = ints(&format!("U_l{l}_cols"))?;
            let values = floats(&format!("U_l{l}_vals"))?;
            let expected = (counts[l], 2 * counts[l + 1]);
            let valid = shape == [expected.0 as i64, expected.1 as i64]
                && rows.len() == values.len()
                && cols.len() == values.len()
                && rows.iter().all(|&r| r >= 0 && (r as usize) < expected.0)
                && cols.iter().all(|&c| c >= 0 && (c as usize) < expected.1);
            if !valid {
                return Err(format!(
                    "`U_l{l}` must be a {expected:?} COO matrix with entries inside it"
                ));
            }
            upsampling.push(SparseMatrix {
                shape: expected,
                rows: rows.into_iter().map(|r| r as u32).collect(),
                cols: cols.into_iter().map(|c| c as u32).collect(),
                values,
            });
        }
        Ok(MeshHierarchy { levels, upsampling })
    }

    /// For each vertex of level `coarse`, its index in level `fine`, when
    /// the coarse level's vertices are a subset of the fine one's (by
    /// template index); `None` otherwise. Positions of a coarse level are
    /// then read off a finer one.
    pub fn restriction(&self, fine: usize, coarse: usize) -> Option<Vec<u32>> {
        let fine_ids = self.levels.get(fine)?.template_ids.as_ref()?;
        let coarse_ids = self.levels.get(coarse)?.template_ids.as_ref()?;
        let index: std::collections::HashMap<u32, u32> = fine_ids
            .iter()
            .enumerate()
            .map(|(i, &t)| (t, i as u32))
            .collect();
        coarse_ids.iter().map(|t| index.get(t).copied()).collect()
    }
}
