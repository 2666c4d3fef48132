//! Closest points on a mesh whose vertices move but whose topology does
//! not: the search starts from a vertex the caller knows to be near (the
//! vertex a point stands for, or where it was last found) and looks only
//! at that vertex's two-ring of triangles, so it costs a few dozen triangle
//! tests instead of all of them.

use nalgebra::{Point3, Vector3};

use super::simplify::closest_barycentric;

/// Steps a walking search takes at most before it settles for the best
/// point so far.
const MAX_WALK_STEPS: usize = 8;

/// Per vertex, the triangles of its two-ring, for closest-point searches.
#[derive(Debug, Clone)]
pub struct NearSurface {
    faces: Vec<[u32; 3]>,
    rings: Vec<Vec<u32>>,
}

/// A point on a triangle of the mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    /// Triangle index.
    pub face: usize,
    /// Barycentric weights of its three corners.
    pub weights: [f32; 3],
    /// The point, in the positions' frame.
    pub position: Point3<f32>,
}

impl SurfacePoint {
    /// Its triangle's corner with the largest weight.
    fn nearest_corner(&self, faces: &[[u32; 3]]) -> usize {
        let w = self.weights;
        let corner = if w[0] >= w[1] && w[0] >= w[2] {
            0
        } else if w[1] >= w[2] {
            1
        } else {
            2
        };
        faces[self.face][corner] as usize
    }
}

impl NearSurface {
    /// For `faces` over `vertex_count` vertices.
    pub fn new(vertex_count: usize, faces: &[[u32; 3]]) -> NearSurface {
        let mut faces_of = vec![Vec::new(); vertex_count];
        for (f, face) in faces.iter().enumerate() {
            for &v in face {
                faces_of[v as usize].push(f as u32);
            }
        }
        let rings = (0..vertex_count)
            .map(|v| {
                let mut ring: Vec<u32> = faces_of[v]
                    .iter()
                    .flat_map(|&f| faces[f as usize])
                    .flat_map(|u| faces_of[u as usize].iter().copied())
                    .collect();
                ring.sort_unstable();
                ring.dedup();
                ring
            })
            .collect();
        NearSurface {
            faces: faces.to_vec(),
            rings,
        }
    }

    /// The triangles.
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    /// The closest point to `p` on the two-ring of `vertex` of the mesh at
    /// `positions`; `None` for a vertex without triangles.
    pub fn closest_near(
        &self,
        p: &Point3<f32>,
        vertex: usize,
        positions: &[Point3<f32>],
    ) -> Option<SurfacePoint> {
        self.rings[vertex]
            .iter()
            .map(|&f| {
                let t = self.faces[f as usize].map(|v| positions[v as usize]);
                let weights = closest_barycentric(p, &t);
                let q =
                    t[0].coords * weights[0] + t[1].coords * weights[1] + t[2].coords * weights[2];
                SurfacePoint {
                    face: f as usize,
                    weights,
                    position: Point3::from(q),
                }
            })
            .min_by(|a, b| {
                (a.position - p)
                    .norm_squared()
                    .total_cmp(&(b.position - p).norm_squared())
            })
    }

    /// The closest point to `p`, found by walking from `vertex`: the
    /// two-ring search is repeated from the corner nearest the point found
    /// until that corner stays put (a point may have slid several rings
    /// away). Returns the point and that corner, where the next search
    /// should start.
    pub fn closest_walking(
        &self,
        p: &Point3<f32>,
        mut vertex: usize,
        positions: &[Point3<f32>],
    ) -> Option<(SurfacePoint, usize)> {
        let mut found = self.closest_near(p, vertex, positions)?;
        for _ in 0..MAX_WALK_STEPS {
            let corner = found.nearest_corner(&self.faces);
            if corner == vertex {
                break;
            }
            vertex = corner;
            found = self.closest_near(p, vertex, positions)?;
        }
        Some((found, vertex))
    }

    /// Distance from `p` to the surface of `positions` near `vertex`
    /// (infinite for a vertex without triangles).
    pub fn distance(&self, p: &Point3<f32>, vertex: usize, positions: &[Point3<f32>]) -> f32 {
        self.closest_near(p, vertex, positions)
            .map_or(f32::INFINITY, |q| (q.position - p).norm())
    }

    /// The unit normal of triangle `face` at `positions` (zero when
    /// degenerate).
    pub fn face_normal(&self, face: usize, positions: &[Point3<f32>]) -> Vector3<f32> {
        let [a, b, c] = self.faces[face].map(|v| positions[v as usize]);
        (b - a)
            .cross(&(c - a))
            .try_normalize(1e-12)
            .unwrap_or_else(Vector3::zeros)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flat (n × n)-vertex grid of unit spacing in z = 0.
    fn grid(n: usize) -> (Vec<Point3<f32>>, Vec<[u32; 3]>) {
        let positions = (0..n * n)
            .map(|i| Point3::new((i % n) as f32, (i / n) as f32, 0.0))
            .collect();
        let mut faces = Vec::new();
        for y in 0..n - 1 {
            for x in 0..n - 1 {
                let v = (y * n + x) as u32;
                let n = n as u32;
                faces.push([v, v + 1, v + n + 1]);
                faces.push([v, v + n + 1, v + n]);
            }
        }
        (positions, faces)
    }

    #[test]
    fn a_walk_finds_a_point_rings_away_that_the_ring_search_misses() {
        let (positions, faces) = grid(12);
        let surface = NearSurface::new(positions.len(), &faces);
        let p = Point3::new(8.3, 7.6, 0.5);
        let near = surface.closest_near(&p, 0, &positions).unwrap();
        assert!((near.position - p).norm() > 5.0);
        let (walked, corner) = surface.closest_walking(&p, 0, &positions).unwrap();
        assert!((walked.position - Point3::new(8.3, 7.6, 0.0)).norm() < 1e-4);
        assert!(surface.faces()[walked.face].contains(&(corner as u32)));
        assert!((surface.distance(&p, corner, &positions) - 0.5).abs() < 1e-5);
        let normal = surface.face_normal(walked.face, &positions);
        assert!((normal - Vector3::z()).norm() < 1e-6);
    }
}
