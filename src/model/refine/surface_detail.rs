//! Free-form detail over the fitted finest surface. The fit keeps the
//! surface in its prior's span, a face the training faces can make; no real
//! face is one, so where the views were sure of the swept surface and it
//! lies off the fitted one, the output follows the sweep. Per vertex of the
//! fitted surface: how far along its normal the swept surface lies, trusted
//! by the depth of the sweep's cost minima there; then the offsets that
//! meet those distances, as smooth as the settings ask over the mesh's
//! edges (a membrane), held to the fitted surface where nothing is sure.
//! Vertices move along the fitted normals only: where they sit on the skin
//! stays the fit's.

use nalgebra::{Point3, Vector3};

use super::RefineSettingsError;
use crate::mesh::closest::NearSurface;
use crate::mesh::{Connectivity, vertex_normals};
use crate::model::config::SurfaceDetail;

/// Pull of every offset towards the fitted surface, against a fully
/// trusted distance: keeps vertices that no view is sure of, and patches
/// of them, on the fit.
const ANCHOR: f64 = 1e-3;
/// Conjugate-gradient iterations at most, and the relative residual that
/// ends them.
const SOLVER_ITERATIONS: usize = 300;
const SOLVER_TOLERANCE: f64 = 1e-5;

impl SurfaceDetail {
    /// Settings the detail can run with on a bundle (`has_sweep`: whether
    /// it has the surface sweep whose surface it follows).
    pub fn check(&self, has_sweep: bool) -> std::result::Result<(), RefineSettingsError> {
        let out_of_range = RefineSettingsError::out_of_range;
        if !has_sweep {
            return Err(RefineSettingsError::DetailWithoutSweep);
        }
        if !(self.smoothness.is_finite() && self.smoothness >= 0.0) {
            return Err(out_of_range(
                "smoothness",
                self.smoothness,
                "a non-negative weight",
            ));
        }
        if !(self.max_offset.is_finite() && self.max_offset > 0.0) {
            return Err(out_of_range(
                "max_offset",
                self.max_offset,
                "a positive length",
            ));
        }
        self.depth_weighting.check()
    }

    /// The finest level `fitted` (its `mesh` and that mesh's closest-point
    /// index `surface`) moved along its normals towards the surface `swept`
    /// (the same mesh as the sweep left it) where the sweep was sure:
    /// `depths` per swept vertex, the depth of its cost minimum
    /// ([`super::surface_sweep::minimum_depth`]).
    pub fn follow(
        &self,
        fitted: &[Point3<f32>],
        swept: &[Point3<f32>],
        depths: &[Option<f32>],
        mesh: &Connectivity,
        surface: &NearSurface,
    ) -> Vec<Point3<f32>> {
        use rayon::prelude::*;
        let normals = vertex_normals(fitted, mesh.faces());
        let (targets, weights): (Vec<f32>, Vec<f32>) = fitted
            .par_iter()
            .zip(&normals)
            .enumerate()
            .map(|(i, (p, n))| {
                let Some((found, _)) = surface.closest_walking(p, i, swept) else {
                    return (0.0, 0.0);
                };
                let gap = found.position - p;
                let along = n.dot(&gap);
                // A closest point beside the vertex rather than over it
                // (the swept mesh's border, a fold) says nothing of it.
                if (gap - n * along).norm() > self.max_offset {
                    return (0.0, 0.0);
                }
                let trust: f32 = mesh.faces()[found.face]
                    .iter()
                    .zip(found.weights)
                    .map(|(&c, w)| {
                        w * self
                            .depth_weighting
                            .weight(depths.get(c as usize).copied().flatten())
                    })
                    .sum();
                (along, trust)
            })
            .unzip();
        let offsets: Vec<f32> =
            smooth_offsets(&targets, &weights, mesh.neighbours(), self.smoothness)
                .into_iter()
                .map(|d| d.clamp(-self.max_offset, self.max_offset))
                .collect();
        displaced(fitted, &normals, &offsets)
    }
}

/// `points` moved by `offsets` along `normals`.
fn displaced(
    points: &[Point3<f32>],
    normals: &[Vector3<f32>],
    offsets: &[f32],
) -> Vec<Point3<f32>> {
    points
        .iter()
        .zip(normals)
        .zip(offsets)
        .map(|((p, n), d)| p + n * *d)
        .collect()
}

/// The offsets x minimising Σᵢ wᵢ (xᵢ − tᵢ)² + λ Σ over edges (xᵢ − xⱼ)²
/// + ε Σᵢ xᵢ² (`targets` t, `weights` w, one-rings `ring`, `smoothness` λ,
/// [`ANCHOR`] ε): the symmetric positive definite system
/// (W + εI + λL) x = W t, L the graph Laplacian, by Jacobi-preconditioned
/// conjugate gradients.
fn smooth_offsets(
    targets: &[f32],
    weights: &[f32],
    ring: &[Vec<u32>],
    smoothness: f32,
) -> Vec<f32> {
    let n = targets.len();
    let lambda = f64::from(smoothness);
    let diagonal: Vec<f64> = (0..n)
        .map(|i| f64::from(weights[i]) + ANCHOR + lambda * ring[i].len() as f64)
        .collect();
    let apply = |x: &[f64], out: &mut [f64]| {
        for i in 0..n {
            let neighbours: f64 = ring[i].iter().map(|&j| x[j as usize]).sum();
            out[i] = diagonal[i] * x[i] - lambda * neighbours;
        }
    };
    let rhs: Vec<f64> = (0..n)
        .map(|i| f64::from(weights[i]) * f64::from(targets[i]))
        .collect();
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    let mut x = vec![0f64; n];
    let mut residual = rhs.clone();
    let mut preconditioned: Vec<f64> = residual.iter().zip(&diagonal).map(|(r, d)| r / d).collect();
    let mut direction = preconditioned.clone();
    let mut product = vec![0f64; n];
    let mut rho = dot(&residual, &preconditioned);
    let stop = SOLVER_TOLERANCE * dot(&rhs, &rhs).sqrt();
    for _ in 0..SOLVER_ITERATIONS {
        if dot(&residual, &residual).sqrt() <= stop {
            break;
        }
        apply(&direction, &mut product);
        let curvature = dot(&direction, &product);
        if curvature <= 0.0 {
            break;
        }
        let step = rho / curvature;
        for i in 0..n {
            x[i] += step * direction[i];
            residual[i] -= step * product[i];
            preconditioned[i] = residual[i] / diagonal[i];
        }
        let next = dot(&residual, &preconditioned);
        let beta = next / rho;
        rho = next;
        for i in 0..n {
            direction[i] = preconditioned[i] + beta * direction[i];
        }
    }
    x.into_iter().map(|v| v as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::DepthWeighting;

    /// A strip of `n` vertices, each joined to the next.
    fn chain(n: usize) -> Vec<Vec<u32>> {
        (0..n)
            .map(|i| {
                [i.checked_sub(1), (i + 1 < n).then_some(i + 1)]
                    .into_iter()
                    .flatten()
                    .map(|j| j as u32)
                    .collect()
            })
            .collect()
    }

    #[test]
    fn trusted_minima_are_met_and_the_rest_filled_in_smoothly() {
        let ring = chain(5);
        // Ends sure at 1 and 3, the middle unsure.
        let targets = [1.0, 0.0, 0.0, 0.0, 3.0];
        let weights = [1.0, 0.0, 0.0, 0.0, 1.0];
        let stiff = smooth_offsets(&targets, &weights, &ring, 0.05);
        assert!(
            (stiff[0] - 1.0).abs() < 0.05 && (stiff[4] - 3.0).abs() < 0.05,
            "{stiff:?}"
        );
        // Between them a membrane: a straight line.
        for (i, x) in stiff.iter().enumerate() {
            assert!((x - (1.0 + 0.5 * i as f32)).abs() < 0.1, "{stiff:?}");
        }
        // Without any trust the surface stays where it was.
        let none = smooth_offsets(&targets, &[0.0; 5], &ring, 1.0);
        assert!(none.iter().all(|x| x.abs() < 1e-6), "{none:?}");
        // Smoothness averages a lone outlier away.
        let spike = smooth_offsets(&[0.0, 0.0, 2.0, 0.0, 0.0], &[1.0; 5], &ring, 4.0);
        assert!(spike[2] < 1.0 && spike[2] > 0.0, "{spike:?}");
    }

    #[test]
    fn settings_are_checked() {
        let detail = SurfaceDetail {
            smoothness: 4.0,
            depth_weighting: DepthWeighting {
                zero_at: 0.5,
                full_at: 0.8,
            },
            max_offset: 0.3,
        };
        assert!(detail.check(true).is_ok());
        assert!(
            detail.check(false).is_err(),
            "nothing to follow without a sweep"
        );
        assert!(
            SurfaceDetail {
                max_offset: f32::NAN,
                ..detail
            }
            .check(true)
            .is_err()
        );
        assert!(
            SurfaceDetail {
                smoothness: -1.0,
                ..detail
            }
            .check(true)
            .is_err()
        );
    }
}
