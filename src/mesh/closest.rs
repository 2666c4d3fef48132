//! Closest points on a mesh whose vertices move but whose topology does
//! not: the search starts from a vertex the caller knows to be near (the
//! vertex a point stands for, or where it was last found) and looks only
//! at that vertex's two-ring of triangles, so it costs a few dozen triangle
//! tests instead of all of them.

use std::cmp::Ordering;

use nalgebra::{Point3, Vector3};

use super::simplify::closest_barycentric;

/// Steps a walking search takes at most before it settles for the best
/// point so far.
const MAX_WALK_STEPS: usize = 8;

/// Per vertex, the triangles of its two-ring, for closest-point searches.
#[derive(Debug, Clone)]
pub struct NearSurface {
    faces: Vec<[u32; 3]>,
    /// Per vertex, its own triangles first, then the rest of its two-ring,
    /// each part in face order: the search finds a near point early and
    /// skips more of the rest by its bounds.
    rings: Vec<Vec<u32>>,
}

/// Each triangle's bounding sphere (centre, radius) at one set of positions.
#[derive(Debug, Clone)]
pub struct TriangleBounds(Vec<(Point3<f32>, f32)>);

impl TriangleBounds {
    /// Whether every point of triangle `face` is farther from `p` than
    /// `distance`: its sphere lies beyond, compared squared (no root per
    /// triangle; the spheres' margin covers the rounding).
    fn beyond(&self, face: usize, p: &Point3<f32>, distance: f32) -> bool {
        let (centre, radius) = self.0[face];
        let reach = radius + distance;
        (p - centre).norm_squared() > reach * reach
    }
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
        use rayon::prelude::*;
        let rings = (0..vertex_count)
            .into_par_iter()
            .map(|v| {
                let mut own = faces_of[v].clone();
                own.sort_unstable();
                own.dedup();
                let mut rest: Vec<u32> = own
                    .iter()
                    .flat_map(|&f| faces[f as usize])
                    .flat_map(|u| faces_of[u as usize].iter().copied())
                    .filter(|f| own.binary_search(f).is_err())
                    .collect();
                rest.sort_unstable();
                rest.dedup();
                own.extend(rest);
                own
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
        self.closest_in_ring(p, vertex, positions, None)
    }

    /// [`NearSurface::closest_near`], skipping the triangles whose bounding
    /// sphere (`bounds`, of the same `positions`) lies farther than the
    /// best point so far: the same point, fewer triangle tests.
    fn closest_in_ring(
        &self,
        p: &Point3<f32>,
        vertex: usize,
        positions: &[Point3<f32>],
        bounds: Option<&TriangleBounds>,
    ) -> Option<SurfacePoint> {
        let mut best: Option<(SurfacePoint, f32)> = None;
        // The best distance so far, unsquared, for the bounds.
        let mut reach = f32::INFINITY;
        for &f in &self.rings[vertex] {
            if let Some(bounds) = bounds
                && bounds.beyond(f as usize, p, reach)
            {
                continue;
            }
            let t = self.faces[f as usize].map(|v| positions[v as usize]);
            let weights = closest_barycentric(p, &t);
            let q = t[0].coords * weights[0] + t[1].coords * weights[1] + t[2].coords * weights[2];
            let found = SurfacePoint {
                face: f as usize,
                weights,
                position: Point3::from(q),
            };
            let distance = (found.position - p).norm_squared();
            // Of equally close triangles the lowest-numbered wins, in
            // whatever order they were tried.
            if best.as_ref().is_none_or(|(nearest, closest)| {
                (distance.total_cmp(closest), f as usize)
                    .cmp(&(Ordering::Equal, nearest.face))
                    .is_lt()
            }) {
                best = Some((found, distance));
                reach = distance.sqrt();
            }
        }
        best.map(|(found, _)| found)
    }

    /// Every triangle's bounding sphere at `positions`, for
    /// [`NearSurface::closest_walking_bounded`].
    pub fn bounds(&self, positions: &[Point3<f32>]) -> TriangleBounds {
        TriangleBounds(
            self.faces
                .iter()
                .map(|face| {
                    let t = face.map(|v| positions[v as usize]);
                    let centre = Point3::from((t[0].coords + t[1].coords + t[2].coords) / 3.0);
                    let radius = t.iter().map(|c| (c - centre).norm()).fold(0.0f32, f32::max);
                    // Rounding must never make a sphere smaller than its triangle.
                    (centre, radius * (1.0 + 1e-5) + 1e-7)
                })
                .collect(),
        )
    }

    /// The closest point to `p`, found by walking from `vertex`: the
    /// two-ring search is repeated from the corner nearest the point found
    /// until that corner stays put (a point may have slid several rings
    /// away). Returns the point and that corner, where the next search
    /// should start.
    pub fn closest_walking(
        &self,
        p: &Point3<f32>,
        vertex: usize,
        positions: &[Point3<f32>],
    ) -> Option<(SurfacePoint, usize)> {
        self.walk(p, vertex, positions, None)
    }

    /// [`NearSurface::closest_walking`] with the triangles' bounding
    /// spheres at `positions` ([`NearSurface::bounds`]): the same point,
    /// for many points on one mesh.
    pub fn closest_walking_bounded(
        &self,
        p: &Point3<f32>,
        vertex: usize,
        positions: &[Point3<f32>],
        bounds: &TriangleBounds,
    ) -> Option<(SurfacePoint, usize)> {
        self.walk(p, vertex, positions, Some(bounds))
    }

    fn walk(
        &self,
        p: &Point3<f32>,
        mut vertex: usize,
        positions: &[Point3<f32>],
        bounds: Option<&TriangleBounds>,
    ) -> Option<(SurfacePoint, usize)> {
        let mut found = self.closest_in_ring(p, vertex, positions, bounds)?;
        for _ in 0..MAX_WALK_STEPS {
            let corner = found.nearest_corner(&self.faces);
            if corner == vertex {
                break;
            }
            vertex = corner;
            found = self.closest_in_ring(p, vertex, positions, bounds)?;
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

    #[test]
    fn of_equally_close_triangles_the_lowest_numbered_wins_from_any_start() {
        // Right above a vertex six triangles are equally close (the vertex
        // itself): the search answers the same one from the vertex and
        // from each of its neighbours, whatever order their rings hold.
        let (positions, faces) = grid(6);
        let surface = NearSurface::new(positions.len(), &faces);
        let vertex = 2 * 6 + 2;
        let first = faces
            .iter()
            .position(|f| f.contains(&(vertex as u32)))
            .unwrap();
        let p = positions[vertex] + Vector3::new(0.0, 0.0, 0.7);
        for start in [
            vertex,
            vertex - 1,
            vertex + 1,
            vertex - 6,
            vertex + 6,
            vertex + 7,
        ] {
            let found = surface.closest_near(&p, start, &positions).unwrap();
            assert_eq!(found.face, first, "from vertex {start}");
            assert_eq!(found.position, positions[vertex]);
        }
        // A vertex's own triangles come first in its ring.
        let own = faces
            .iter()
            .filter(|f| f.contains(&(vertex as u32)))
            .count();
        assert!(
            surface.rings[vertex][..own]
                .iter()
                .all(|&f| faces[f as usize].contains(&(vertex as u32)))
        );
    }

    #[test]
    fn bounding_spheres_skip_triangles_without_changing_the_point_found() {
        // A bumpy grid, points scattered above and below it, every search
        // started from a vertex a few rings off.
        let (flat, faces) = grid(15);
        let positions: Vec<Point3<f32>> = flat
            .iter()
            .map(|p| Point3::new(p.x, p.y, (0.7 * p.x).sin() * (0.4 * p.y).cos()))
            .collect();
        let surface = NearSurface::new(positions.len(), &faces);
        let bounds = surface.bounds(&positions);
        for i in 0..400u32 {
            let hash = i.wrapping_mul(2_654_435_761);
            let p = Point3::new(
                (hash % 1400) as f32 / 100.0,
                ((hash >> 11) % 1400) as f32 / 100.0,
                ((hash >> 22) % 300) as f32 / 100.0 - 1.5,
            );
            let start = (hash % positions.len() as u32) as usize;
            let plain = surface.closest_walking(&p, start, &positions);
            let bounded = surface.closest_walking_bounded(&p, start, &positions, &bounds);
            assert_eq!(plain, bounded, "point {p:?} from vertex {start}");
        }
    }
}
