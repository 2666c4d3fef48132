//! Mesh topology (triangles, UV corners, materials), vertex normals and OBJ
//! reading. Positions live outside the topology so that one topology serves
//! every frame of a sequence.

pub mod closest;
pub mod hierarchy;
pub mod obj;
pub mod raster;
pub mod rigid;
pub mod simplify;

use std::ops::Range;

use nalgebra::{Point3, Vector3};

pub use obj::{ObjError, ObjMesh, ObjPolygon, read_obj};

/// Triangles over a vertex array, with a texture coordinate per corner and a
/// material per triangle. Fixed for a model: only positions change per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Topology {
    /// Number of vertices the triangles index.
    pub vertex_count: usize,
    /// Vertex indices, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
    /// Texture-coordinate index per triangle corner.
    pub triangle_uvs: Vec<[u32; 3]>,
    /// Texture coordinates (u right, v up).
    pub uvs: Vec<[f32; 2]>,
    /// Material index per triangle.
    pub triangle_materials: Vec<u16>,
    /// Material names.
    pub materials: Vec<String>,
}

impl Topology {
    /// Triangulates an OBJ mesh (each polygon as a fan from its first corner,
    /// so a quad (a, b, c, d) becomes (a, b, c) and (a, c, d)).
    pub fn from_obj(mesh: &ObjMesh) -> Topology {
        Topology::from_obj_region(mesh, 0..mesh.polygons.len(), mesh.positions.len())
    }

    /// Triangulates the polygons `polygons` of an OBJ mesh, which index only
    /// the vertex prefix `[0, vertex_count)` (a region stored first, like the
    /// face model's face area); see [`Topology::is_closed_over_vertices`].
    pub fn from_obj_region(
        mesh: &ObjMesh,
        polygons: Range<usize>,
        vertex_count: usize,
    ) -> Topology {
        let polygons = &mesh.polygons[polygons];
        let mut topology = Topology {
            vertex_count,
            triangles: Vec::with_capacity(polygons.len() * 2),
            triangle_uvs: Vec::with_capacity(polygons.len() * 2),
            uvs: mesh.uvs.clone(),
            triangle_materials: Vec::with_capacity(polygons.len() * 2),
            materials: mesh.materials.clone(),
        };
        for polygon in polygons {
            for corner in 1..polygon.vertices.len() - 1 {
                let pick = |list: &[u32]| [list[0], list[corner], list[corner + 1]];
                topology.triangles.push(pick(&polygon.vertices));
                // A polygon without texture coordinates uses uv 0 throughout.
                topology.triangle_uvs.push(if polygon.uvs.is_empty() {
                    [0; 3]
                } else {
                    pick(&polygon.uvs)
                });
                topology.triangle_materials.push(polygon.material);
            }
        }
        topology
    }

    /// Whether every triangle indexes a vertex below `vertex_count`.
    pub fn is_closed_over_vertices(&self) -> bool {
        self.triangles
            .iter()
            .flatten()
            .all(|&v| (v as usize) < self.vertex_count)
    }

    /// One texture coordinate per vertex (the first corner's where a seam
    /// gives a vertex several; (0, 0) for unused vertices).
    pub fn vertex_uvs(&self) -> Vec<[f32; 2]> {
        let mut uvs = vec![None; self.vertex_count];
        for (triangle, corners) in self.triangles.iter().zip(&self.triangle_uvs) {
            for (&v, &t) in triangle.iter().zip(corners) {
                let slot = &mut uvs[v as usize];
                if slot.is_none() {
                    *slot = self.uvs.get(t as usize).copied();
                }
            }
        }
        uvs.into_iter().map(|uv| uv.unwrap_or([0.0, 0.0])).collect()
    }

    /// Index of a material by name.
    pub fn material(&self, name: &str) -> Option<u16> {
        self.materials
            .iter()
            .position(|m| m == name)
            .map(|i| i as u16)
    }
}

/// A triangle mesh's connectivity: its triangles and, per vertex, the
/// vertices it shares a triangle with (sorted), built once per topology and
/// read by every step that smooths or pools over neighbours.
#[derive(Debug, Clone, PartialEq)]
pub struct Connectivity {
    faces: Vec<[u32; 3]>,
    neighbours: Vec<Vec<u32>>,
}

impl Connectivity {
    /// Of `faces` over `vertex_count` vertices.
    pub fn new(vertex_count: usize, faces: &[[u32; 3]]) -> Connectivity {
        let mut neighbours = vec![Vec::new(); vertex_count];
        for face in faces {
            for (i, &v) in face.iter().enumerate() {
                for (j, &u) in face.iter().enumerate() {
                    if i != j {
                        neighbours[v as usize].push(u);
                    }
                }
            }
        }
        for list in &mut neighbours {
            list.sort_unstable();
            list.dedup();
        }
        Connectivity {
            faces: faces.to_vec(),
            neighbours,
        }
    }

    /// The triangles.
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    /// Per vertex, its neighbours.
    pub fn neighbours(&self) -> &[Vec<u32>] {
        &self.neighbours
    }
}

/// Area-weighted vertex normals (unit length; zero for unused vertices).
pub fn vertex_normals(positions: &[Point3<f32>], triangles: &[[u32; 3]]) -> Vec<Vector3<f32>> {
    let mut normals = vec![Vector3::zeros(); positions.len()];
    for &[a, b, c] in triangles {
        let (pa, pb, pc) = (
            positions[a as usize],
            positions[b as usize],
            positions[c as usize],
        );
        // The cross product's length is twice the area: it weights by area.
        let weighted = (pb - pa).cross(&(pc - pa));
        for v in [a, b, c] {
            normals[v as usize] += weighted;
        }
    }
    for normal in &mut normals {
        *normal = normal.try_normalize(1e-20).unwrap_or_else(Vector3::zeros);
    }
    normals
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quad_fans_into_two_triangles_and_regions_stay_inside() {
        let obj = obj::parse_obj(
            "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 5 5 5\nvt 0 0\nf 1/1 2/1 3/1 4/1\nf 1/1 2/1 5/1\n",
            "t.obj",
        )
        .unwrap();
        let topology = Topology::from_obj(&obj);
        assert_eq!(topology.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 1, 4]]);
        let region = Topology::from_obj_region(&obj, 0..1, 4);
        assert_eq!(region.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert!(region.is_closed_over_vertices());
        assert!(!Topology::from_obj_region(&obj, 0..2, 4).is_closed_over_vertices());
    }

    #[test]
    fn neighbours_are_the_vertices_sharing_a_triangle_once_each() {
        // A quad's two triangles, and a vertex no triangle uses.
        let mesh = Connectivity::new(5, &[[0, 1, 2], [0, 2, 3]]);
        assert_eq!(
            mesh.neighbours(),
            &[vec![1, 2, 3], vec![0, 2], vec![0, 1, 3], vec![0, 2], vec![]]
        );
        assert_eq!(mesh.faces(), &[[0, 1, 2], [0, 2, 3]]);
    }

    #[test]
    fn normals_of_a_flat_quad_point_along_z() {
        let positions = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(1.0, 1.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
        ];
        let normals = vertex_normals(&positions, &[[0, 1, 2], [0, 2, 3]]);
        for normal in normals {
            approx::assert_abs_diff_eq!(normal, Vector3::z(), epsilon = 1e-6);
        }
    }
}
