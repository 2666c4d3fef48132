//! Builds a coarse-to-fine hierarchy from a template mesh: every coarser
//! level is a quadric-error simplification (meshoptimizer) whose vertices are
//! a subset of the finer level's, and every finer vertex is bound to one
//! coarse triangle by barycentric weights plus an offset along the
//! interpolated coarse normal (ToFu's Q_k and D_k blocks of U_k).
//!
//! Binding follows the mesh, not Euclidean proximity: a fine vertex may only
//! bind to triangles around the coarse vertices nearest to it and to its
//! neighbours *along the fine mesh's edges*. Where two surface sheets touch
//! without sharing edges (the lips of a closed mouth), the other sheet is far
//! away along the mesh, so an open jaw cannot drag vertices across the mouth.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use nalgebra::{Point3, Vector3};

use super::hierarchy::{HierarchyLevel, MeshHierarchy, SparseMatrix};
use super::vertex_normals;

/// Why a hierarchy cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum SimplifyError {
    /// The requested vertex counts do not decrease from the template's.
    #[error("level vertex counts must decrease from the template's {template}: got {requested:?}")]
    Counts {
        /// Template vertices.
        template: usize,
        /// Requested counts, finest first.
        requested: Vec<usize>,
    },
    /// The simplifier could not reach a level's count.
    #[error("cannot simplify to {target} vertices (reached {reached})")]
    Unreachable {
        /// Requested vertices.
        target: usize,
        /// Closest count reached.
        reached: usize,
    },
    /// A fine vertex has no coarse triangle near it along the mesh.
    #[error("vertex {vertex} of level {level} has no coarse triangle to bind to")]
    Unbound {
        /// Fine level.
        level: usize,
        /// Vertex index within it.
        vertex: usize,
    },
}

/// A built hierarchy and, per level, each vertex's index in the template.
#[derive(Debug, Clone)]
pub struct BuiltHierarchy {
    /// The hierarchy (level 0 = the template).
    pub hierarchy: MeshHierarchy,
    /// `template_ids[l][i]`: template vertex of vertex i of level l.
    pub template_ids: Vec<Vec<u32>>,
}

/// Simplifies `template` (positions, counter-clockwise triangles, per-vertex
/// UVs) to each of `counts` vertices (decreasing, coarser after finer).
///
/// `probes` are deformed versions of the template (same vertices; e.g. the
/// open jaw): among the triangles a vertex may bind to, the one whose
/// embedding reproduces the vertex best over the template and every probe
/// wins, so the binding holds where the mesh moves most.
pub fn build_hierarchy(
    positions: &[Point3<f32>],
    probes: &[Vec<Point3<f32>>],
    triangles: &[[u32; 3]],
    uvs: &[[f32; 2]],
    counts: &[usize],
) -> Result<BuiltHierarchy, SimplifyError> {
    let decreasing = counts.windows(2).all(|w| w[0] > w[1]);
    if counts.is_empty() || !decreasing || counts[0] >= positions.len() {
        return Err(SimplifyError::Counts {
            template: positions.len(),
            requested: counts.to_vec(),
        });
    }
    let mut template_ids: Vec<Vec<u32>> = vec![(0..positions.len() as u32).collect()];
    let mut level_triangles = vec![triangles.to_vec()]; // template indices
    for &count in counts {
        let finer = level_triangles.last().expect("level 0 exists");
        let coarse = simplify_to(positions, finer, count)?;
        template_ids.push(used_vertices(&coarse));
        level_triangles.push(coarse);
    }
    let levels: Vec<HierarchyLevel> = template_ids
        .iter()
        .zip(&level_triangles)
        .map(|(ids, tris)| local_level(ids, tris, uvs))
        .collect();
    let shapes: Vec<&[Point3<f32>]> = std::iter::once(positions)
        .chain(probes.iter().map(Vec::as_slice))
        .collect();
    let mut upsampling = Vec::with_capacity(counts.len());
    for l in 0..counts.len() {
        let pick = |ids: &[u32]| -> Vec<Vec<Point3<f32>>> {
            shapes
                .iter()
                .map(|shape| ids.iter().map(|&t| shape[t as usize]).collect())
                .collect()
        };
        let binding = Binding {
            fine: pick(&template_ids[l]),
            fine_faces: &levels[l].faces,
            coarse: pick(&template_ids[l + 1]),
            coarse_faces: &levels[l + 1].faces,
            coarse_in_fine: subset_positions(&template_ids[l], &template_ids[l + 1]),
        };
        upsampling.push(
            binding
                .matrix()
                .map_err(|vertex| SimplifyError::Unbound { level: l, vertex })?,
        );
    }
    Ok(BuiltHierarchy {
        hierarchy: MeshHierarchy { levels, upsampling },
        template_ids,
    })
}

/// Triangles (template indices) of a simplification of `triangles` with
/// about `count` used vertices: a bisection over the triangle budget.
fn simplify_to(
    positions: &[Point3<f32>],
    triangles: &[[u32; 3]],
    count: usize,
) -> Result<Vec<[u32; 3]>, SimplifyError> {
    let flat: Vec<f32> = positions.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
    let bytes: &[u8] = bytemuck_f32(&flat);
    let adapter = meshopt::VertexDataAdapter::new(bytes, 12, 0).expect("stride 12 over f32 xyz");
    let indices: Vec<u32> = triangles.iter().flatten().copied().collect();
    let run = |budget: usize| -> Vec<[u32; 3]> {
        let out = meshopt::simplify(
            &indices,
            &adapter,
            budget * 3,
            1.0,
            meshopt::SimplifyOptions::Regularize,
            None,
        );
        out.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect()
    };
    let (mut low, mut high) = (1usize, triangles.len());
    let mut best: Option<(usize, Vec<[u32; 3]>)> = None;
    while low <= high {
        let budget = (low + high) / 2;
        let result = run(budget);
        let reached = used_vertices(&result).len();
        let better = best
            .as_ref()
            .is_none_or(|(b, _)| reached.abs_diff(count) < b.abs_diff(count));
        match reached.cmp(&count) {
            Ordering::Less => low = budget + 1,
            Ordering::Greater => high = budget.saturating_sub(1),
            Ordering::Equal => return Ok(result),
        }
        if better {
            best = Some((reached, result));
        }
    }
    match best {
        // Within 1 %: counts are targets, not exact requirements.
        Some((reached, result)) if reached.abs_diff(count) * 100 <= count => Ok(result),
        other => Err(SimplifyError::Unreachable {
            target: count,
            reached: other.map_or(0, |(r, _)| r),
        }),
    }
}

fn bytemuck_f32(values: &[f32]) -> &[u8] {
    // SAFETY: f32 has no padding and any byte pattern is a valid u8.
    unsafe { std::slice::from_raw_parts(values.as_ptr().cast(), std::mem::size_of_val(values)) }
}

/// Sorted template vertices used by `triangles`.
fn used_vertices(triangles: &[[u32; 3]]) -> Vec<u32> {
    let mut ids: Vec<u32> = triangles.iter().flatten().copied().collect();
    ids.sort_unstable();
    ids.dedup();
    ids
}

/// A level with its triangles and UVs re-indexed to its own vertices.
fn local_level(ids: &[u32], triangles: &[[u32; 3]], uvs: &[[f32; 2]]) -> HierarchyLevel {
    let local = |t: u32| ids.binary_search(&t).expect("triangle uses a level vertex") as u32;
    HierarchyLevel {
        vertex_count: ids.len(),
        faces: triangles
            .iter()
            .map(|&[a, b, c]| [local(a), local(b), local(c)])
            .collect(),
        uvs: ids.iter().map(|&t| uvs[t as usize]).collect(),
        template_ids: Some(ids.to_vec()),
    }
}

/// For each coarse vertex, its index among the fine level's vertices.
fn subset_positions(fine_ids: &[u32], coarse_ids: &[u32]) -> Vec<u32> {
    coarse_ids
        .iter()
        .map(|t| fine_ids.binary_search(t).expect("coarse ⊂ fine") as u32)
        .collect()
}

/// One pair of levels to bind, positions per shape (template first).
struct Binding<'a> {
    fine: Vec<Vec<Point3<f32>>>,
    fine_faces: &'a [[u32; 3]],
    coarse: Vec<Vec<Point3<f32>>>,
    coarse_faces: &'a [[u32; 3]],
    coarse_in_fine: Vec<u32>,
}

/// A fine vertex as a coarse triangle's weights and normal offset.
#[derive(Clone, Copy)]
struct Embedding {
    face: usize,
    weights: [f32; 3],
    offset: f32,
}

impl Binding<'_> {
    /// U (N_fine × 2·N_coarse); `Err(vertex)` names a fine vertex with no
    /// candidate triangle.
    fn matrix(&self) -> Result<SparseMatrix, usize> {
        let template = &self.fine[0];
        let neighbours = adjacency(template.len(), self.fine_faces);
        let owner = nearest_along_mesh(template, &neighbours, &self.coarse_in_fine);
        let n_coarse = self.coarse[0].len();
        let mut faces_of = vec![Vec::new(); n_coarse];
        for (f, face) in self.coarse_faces.iter().enumerate() {
            for &v in face {
                faces_of[v as usize].push(f);
            }
        }
        let normals: Vec<Vec<Vector3<f32>>> = self
            .coarse
            .iter()
            .map(|shape| vertex_normals(shape, self.coarse_faces))
            .collect();
        let mut is_coarse = vec![None; template.len()];
        for (c, &f) in self.coarse_in_fine.iter().enumerate() {
            is_coarse[f as usize] = Some(c as u32);
        }
        let mut entries: Vec<(u32, u32, f32)> = Vec::new();
        for v in 0..template.len() {
            if let Some(c) = is_coarse[v] {
                entries.push((v as u32, c, 1.0));
                continue;
            }
            let mut candidates: Vec<usize> = std::iter::once(v)
                .chain(neighbours[v].iter().map(|&n| n as usize))
                .filter_map(|u| owner[u])
                .flat_map(|c| faces_of[c as usize].iter().copied())
                .collect();
            candidates.sort_unstable();
            candidates.dedup();
            let best = candidates
                .into_iter()
                .map(|face| self.embed(v, face, &normals[0]))
                .map(|e| (self.worst_error(v, &e, &normals), e))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let Some((_, e)) = best else {
                return Err(v);
            };
            let corners = self.coarse_faces[e.face];
            for (&corner, &weight) in corners.iter().zip(&e.weights) {
                if weight != 0.0 {
                    entries.push((v as u32, corner, weight));
                    let normal_column = n_coarse as u32 + corner;
                    entries.push((v as u32, normal_column, weight * e.offset));
                }
            }
        }
        entries.sort_by_key(|&(r, c, _)| (r, c));
        Ok(SparseMatrix {
            shape: (template.len(), 2 * n_coarse),
            rows: entries.iter().map(|e| e.0).collect(),
            cols: entries.iter().map(|e| e.1).collect(),
            values: entries.iter().map(|e| e.2).collect(),
        })
    }

    /// Template vertex `v` on coarse triangle `face`: exact when possible,
    /// else the closest point plus the offset along the interpolated normal.
    fn embed(&self, v: usize, face: usize, normals: &[Vector3<f32>]) -> Embedding {
        let point = &self.fine[0][v];
        let corners = self.coarse_faces[face];
        let points = corners.map(|c| self.coarse[0][c as usize]);
        let corner_normals = corners.map(|c| normals[c as usize]);
        if let Some((weights, offset)) = embed_exactly(point, &points, &corner_normals) {
            return Embedding {
                face,
                weights,
                offset,
            };
        }
        let weights = closest_barycentric(point, &points);
        let on_triangle: Vector3<f32> = (0..3).map(|i| points[i].coords * weights[i]).sum();
        let m: Vector3<f32> = (0..3).map(|i| corner_normals[i] * weights[i]).sum();
        let offset = (point.coords - on_triangle).dot(&m) / m.norm_squared().max(1e-12);
        Embedding {
            face,
            weights,
            offset,
        }
    }

    /// Largest distance over all shapes between vertex `v` and its embedding.
    fn worst_error(&self, v: usize, e: &Embedding, normals: &[Vec<Vector3<f32>>]) -> f32 {
        let corners = self.coarse_faces[e.face];
        (0..self.fine.len())
            .map(|s| {
                let rebuilt: Vector3<f32> = (0..3)
                    .map(|i| {
                        let c = corners[i] as usize;
                        (self.coarse[s][c].coords + normals[s][c] * e.offset) * e.weights[i]
                    })
                    .sum();
                (rebuilt - self.fine[s][v].coords).norm()
            })
            .fold(0.0, f32::max)
    }
}

fn adjacency(vertex_count: usize, faces: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut neighbours = vec![Vec::new(); vertex_count];
    for &[a, b, c] in faces {
        for (x, y) in [(a, b), (b, c), (c, a)] {
            neighbours[x as usize].push(y);
            neighbours[y as usize].push(x);
        }
    }
    for list in &mut neighbours {
        list.sort_unstable();
        list.dedup();
    }
    neighbours
}

/// For every fine vertex, the coarse vertex closest along the fine mesh's
/// edges (multi-source Dijkstra); `None` where no coarse vertex is reachable.
fn nearest_along_mesh(
    fine: &[Point3<f32>],
    neighbours: &[Vec<u32>],
    coarse_in_fine: &[u32],
) -> Vec<Option<u32>> {
    #[derive(PartialEq)]
    struct Item(f32, u32);
    impl Eq for Item {}
    impl PartialOrd for Item {
        fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
            Some(self.cmp(other))
        }
    }
    impl Ord for Item {
        fn cmp(&self, other: &Self) -> Ordering {
            other.0.total_cmp(&self.0) // min-heap
        }
    }
    let mut distance = vec![f32::INFINITY; fine.len()];
    let mut owner = vec![None; fine.len()];
    let mut heap = BinaryHeap::new();
    for (c, &f) in coarse_in_fine.iter().enumerate() {
        distance[f as usize] = 0.0;
        owner[f as usize] = Some(c as u32);
        heap.push(Item(0.0, f));
    }
    while let Some(Item(d, v)) = heap.pop() {
        if d > distance[v as usize] {
            continue;
        }
        for &n in &neighbours[v as usize] {
            let candidate = d + (fine[v as usize] - fine[n as usize]).norm();
            if candidate < distance[n as usize] {
                distance[n as usize] = candidate;
                owner[n as usize] = owner[v as usize];
                heap.push(Item(candidate, n));
            }
        }
    }
    owner
}

const EXTRAPOLATION: f32 = 0.5;

/// Weights b and offset d with `p = Σ b_i·(t_i + d·n_i)` exactly (fixed
/// point on the interpolated normal), or `None` when the solution leaves the
/// triangle's neighbourhood (any weight below −0.25) or does not converge.
fn embed_exactly(
    p: &Point3<f32>,
    t: &[Point3<f32>; 3],
    n: &[Vector3<f32>; 3],
) -> Option<([f32; 3], f32)> {
    let mut weights = closest_barycentric(p, t);
    let mut offset = 0.0;
    for _ in 0..8 {
        let m: Vector3<f32> = (0..3).map(|i| n[i] * weights[i]).sum();
        let system = nalgebra::Matrix3::from_columns(&[t[1] - t[0], t[2] - t[0], m]);
        let solution = system.try_inverse()? * (p - t[0]);
        weights = [1.0 - solution.x - solution.y, solution.x, solution.y];
        offset = solution.z;
    }
    let rebuilt: Vector3<f32> = (0..3)
        .map(|i| (t[i].coords + n[i] * offset) * weights[i])
        .sum();
    let exact = (rebuilt - p.coords).norm() < 1e-4 * (1.0 + p.coords.norm());
    (exact && weights.iter().all(|&w| w > -EXTRAPOLATION)).then_some((weights, offset))
}

/// Barycentric weights of the point of triangle `t` closest to `p`
/// (Ericson, Real-Time Collision Detection, 5.1.5).
pub fn closest_barycentric(p: &Point3<f32>, t: &[Point3<f32>; 3]) -> [f32; 3] {
    let (a, b, c) = (t[0], t[1], t[2]);
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return [1.0, 0.0, 0.0];
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return [0.0, 1.0, 0.0];
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return [1.0 - v, v, 0.0];
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return [0.0, 0.0, 1.0];
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return [1.0 - w, 0.0, w];
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return [0.0, 1.0 - w, w];
    }
    let denominator = va + vb + vc;
    if denominator.abs() < 1e-30 {
        return [1.0, 0.0, 0.0]; // degenerate triangle
    }
    let (v, w) = (vb / denominator, vc / denominator);
    [1.0 - v - w, v, w]
}

/// Applies U to coarse positions with their normals on `coarse_faces`: the
/// fine positions (the CPU twin of the model's upsampling, for checks).
pub fn upsample_positions(
    u: &SparseMatrix,
    coarse: &[Point3<f32>],
    coarse_faces: &[[u32; 3]],
) -> Vec<Point3<f32>> {
    let normals = vertex_normals(coarse, coarse_faces);
    let n = coarse.len();
    let mut fine = vec![Point3::origin(); u.shape.0];
    for ((&r, &c), &w) in u.rows.iter().zip(&u.cols).zip(&u.values) {
        let c = c as usize;
        let term = if c < n {
            coarse[c].coords
        } else {
            normals[c - n]
        };
        fine[r as usize] += term * w;
    }
    fine
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_point_weights_cover_inside_edges_and_corners() {
        let t = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
        ];
        let inside = closest_barycentric(&Point3::new(0.25, 0.25, 3.0), &t);
        approx::assert_abs_diff_eq!(
            inside.as_slice(),
            [0.5, 0.25, 0.25].as_slice(),
            epsilon = 1e-6
        );
        assert_eq!(
            closest_barycentric(&Point3::new(-1.0, -1.0, 0.0), &t),
            [1.0, 0.0, 0.0]
        );
        let edge = closest_barycentric(&Point3::new(0.5, -1.0, 0.0), &t);
        approx::assert_abs_diff_eq!(edge.as_slice(), [0.5, 0.5, 0.0].as_slice(), epsilon = 1e-6);
    }
}
