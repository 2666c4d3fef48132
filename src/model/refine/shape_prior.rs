//! A linear shape prior on the coarsest level: the mean and principal
//! components of training shapes (head frame, model units). Fitted to the
//! global stage's soft-argmax points it keeps their pose and the part of
//! their shape the prior explains, each component shrunk by how much of it
//! the prior expects against the global stage's error (the Gaussian
//! posterior mean), so no vertex wanders off the face on its own.
//!
//! Bundle tensors: `shape_prior.mean` (N, 3), `shape_prior.basis` (3N, K,
//! stored as f16: its orthonormal columns need no more, and it is most of
//! a prior's size), `shape_prior.variances` (K), `shape_prior.noise_variance`
//! (1).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use nalgebra::{DMatrix, DVector, Point3, SymmetricEigen};

use crate::mesh::rigid::{Pose, rigid_pose};

/// Rigid-pose and shape iterations of one fit.
const FIT_ITERATIONS: usize = 8;

/// Mean shape and principal components of the coarsest level.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapePrior {
    /// Mean shape (N points), head frame, model units.
    pub mean: Vec<Point3<f32>>,
    /// (3N, K) orthonormal components, x y z per point.
    pub basis: DMatrix<f32>,
    /// Variance of each component over the training shapes, model units².
    pub variances: DVector<f32>,
    /// Variance of the fitted points' error per coordinate, model units².
    pub noise_variance: f32,
}

impl ShapePrior {
    /// The prior of `shapes` (each the same N points in one frame) with its
    /// `components` largest principal components.
    pub fn from_shapes(
        shapes: &[Vec<Point3<f32>>],
        components: usize,
        noise_variance: f32,
    ) -> ShapePrior {
        let n = shapes.first().map_or(0, Vec::len);
        let count = shapes.len().max(1) as f64;
        let flat = |s: &Vec<Point3<f32>>| {
            DVector::from_iterator(
                3 * n,
                s.iter().flat_map(|p| [p.x as f64, p.y as f64, p.z as f64]),
            )
        };
        let mean = shapes
            .iter()
            .map(flat)
            .fold(DVector::zeros(3 * n), |sum, s| sum + s)
            / count;
        let mut centred = DMatrix::<f64>::zeros(3 * n, shapes.len());
        for (c, shape) in shapes.iter().enumerate() {
            centred.set_column(c, &(flat(shape) - &mean));
        }
        let (basis, variances) = principal_components(&centred, components);
        ShapePrior {
            mean: points_of(mean.as_slice()),
            // At the bundle's precision, so a prior fits alike before and
            // after it is saved.
            basis: basis.map(|v| half::f16::from_f64(v).to_f32()),
            variances: variances.map(|v| v.max(0.0) as f32),
            noise_variance,
        }
    }

    /// The same prior with only its `components` largest components and
    /// another noise variance.
    pub fn truncated(&self, components: usize, noise_variance: f32) -> ShapePrior {
        let k = components.min(self.variances.len());
        ShapePrior {
            mean: self.mean.clone(),
            basis: self.basis.columns(0, k).into_owned(),
            variances: self.variances.rows(0, k).into_owned(),
            noise_variance,
        }
    }

    /// Points per shape.
    pub fn point_count(&self) -> usize {
        self.mean.len()
    }

    /// The prior's shape closest to `points` (N, world), posed: alternately
    /// the rigid pose of the current shape and the posterior-mean
    /// coefficients of the points brought into the head frame. `points` are
    /// the prior's N points (a caller's invariant: bundles are checked).
    pub fn fit(&self, points: &[Point3<f32>]) -> Vec<Point3<f32>> {
        let (pose, coefficients) = self.fit_pose(points);
        self.shape(&coefficients)
            .iter()
            .map(|p| pose.apply(p))
            .collect()
    }

    /// The pose and coefficients of [`ShapePrior::fit`].
    pub fn fit_pose(&self, points: &[Point3<f32>]) -> (Pose, DVector<f32>) {
        assert_eq!(
            points.len(),
            self.point_count(),
            "shape prior fit: point count"
        );
        let shrink = self.variances.map(|v| v / (v + self.noise_variance));
        let mut coefficients = DVector::zeros(self.variances.len());
        let mut pose = rigid_pose(&self.mean, points);
        for _ in 0..FIT_ITERATIONS {
            let residual = DVector::from_iterator(
                3 * points.len(),
                points.iter().zip(&self.mean).flat_map(|(p, m)| {
                    let d = pose.inverse_apply(p) - m;
                    [d.x, d.y, d.z]
                }),
            );
            coefficients = self.basis.tr_mul(&residual).component_mul(&shrink);
            pose = rigid_pose(&self.shape(&coefficients), points);
        }
        (pose, coefficients)
    }

    /// The shape at `coefficients`, head frame.
    pub fn shape(&self, coefficients: &DVector<f32>) -> Vec<Point3<f32>> {
        let offsets = &self.basis * coefficients;
        self.mean
            .iter()
            .enumerate()
            .map(|(i, m)| m + offsets.fixed_rows::<3>(3 * i))
            .collect()
    }

    /// [`ShapePrior::fit`] of a (N, 3) tensor.
    pub fn fit_tensor(&self, points: &Tensor) -> candle_core::Result<Tensor> {
        if points.dims() != [self.point_count(), 3] {
            candle_core::bail!(
                "the shape prior has {} points, the global stage gave {:?}",
                self.point_count(),
                points.dims()
            );
        }
        let fitted = self.fit(&crate::model::tensor_points(points)?);
        crate::model::points_tensor(&fitted, points.device())
    }

    /// The bundle tensors, names without the `shape_prior.` prefix.
    pub fn to_tensors(&self, device: &Device) -> candle_core::Result<HashMap<String, Tensor>> {
        let n = self.point_count();
        let (rows, k) = self.basis.shape();
        let mean: Vec<f32> = self.mean.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
        // nalgebra is column-major; the tensor is row-major.
        let basis: Vec<f32> = self.basis.transpose().as_slice().to_vec();
        Ok(HashMap::from([
            ("mean".into(), Tensor::from_vec(mean, (n, 3), device)?),
            (
                "basis".into(),
                Tensor::from_vec(basis, (rows, k), device)?.to_dtype(DType::F16)?,
            ),
            (
                "variances".into(),
                Tensor::from_vec(self.variances.as_slice().to_vec(), k, device)?,
            ),
            (
                "noise_variance".into(),
                Tensor::from_vec(vec![self.noise_variance], 1, device)?,
            ),
        ]))
    }

    /// The prior from its bundle tensors (names after `prefix.`); errors
    /// name the tensor.
    pub fn from_tensors(
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
    ) -> Result<ShapePrior, String> {
        let floats = |name: &str| -> Result<(Vec<f32>, Vec<usize>), String> {
            let tensor = tensors
                .get(name)
                .ok_or_else(|| format!("missing tensor `{prefix}.{name}`"))?;
            let values = tensor
                .flatten_all()
                .and_then(|t| t.to_dtype(DType::F32))
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(|e| format!("`{prefix}.{name}`: {e}"))?;
            Ok((values, tensor.dims().to_vec()))
        };
        let (mean, mean_shape) = floats("mean")?;
        let (basis, basis_shape) = floats("basis")?;
        let (variances, _) = floats("variances")?;
        let (noise, _) = floats("noise_variance")?;
        let n = mean.len() / 3;
        let k = variances.len();
        if mean_shape != [n, 3] || basis_shape != [3 * n, k] || noise.len() != 1 {
            return Err(format!(
                "`{prefix}.*` shapes disagree: mean {mean_shape:?}, basis {basis_shape:?}, {k} variances, {} noise variances (want (N, 3), (3N, K), K, 1)",
                noise.len()
            ));
        }
        Ok(ShapePrior {
            mean: points_of(&mean),
            basis: DMatrix::from_row_slice(3 * n, k, &basis),
            variances: DVector::from_vec(variances),
            noise_variance: noise[0],
        })
    }
}

fn points_of<T: Copy + Into<f64>>(flat: &[T]) -> Vec<Point3<f32>> {
    flat.chunks_exact(3)
        .map(|p| Point3::new(p[0].into() as f32, p[1].into() as f32, p[2].into() as f32))
        .collect()
}

/// The `components` largest principal components (orthonormal columns) of
/// the centred samples' columns and their variances: the eigenvectors of
/// the covariance, or, with fewer samples than dimensions, those of the
/// samples' Gram matrix mapped back (the same components, far cheaper for
/// dense levels).
fn principal_components(centred: &DMatrix<f64>, components: usize) -> (DMatrix<f64>, DVector<f64>) {
    let (dims, samples) = centred.shape();
    let count = samples.max(1) as f64;
    let gram = samples < dims;
    let scatter = if gram {
        centred.tr_mul(centred) / count
    } else {
        centred * centred.transpose() / count
    };
    let eigen = SymmetricEigen::new(scatter);
    let mut order: Vec<usize> = (0..eigen.eigenvalues.len()).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let k = components.min(order.len());
    let variances = DVector::from_fn(k, |c, _| eigen.eigenvalues[order[c]]);
    let mut basis = DMatrix::zeros(dims, k);
    for c in 0..k {
        let v = eigen.eigenvectors.column(order[c]);
        let column = if gram { centred * v } else { v.into_owned() };
        let norm = column.norm();
        if norm > 0.0 {
            basis.set_column(c, &(column / norm));
        }
    }
    (basis, variances)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// Shapes of a 5 × 5 grid of points whose width varies: one principal
    /// component.
    fn squares() -> Vec<Vec<Point3<f32>>> {
        (0..20)
            .map(|i| {
                let w = 1.0 + 0.05 * i as f32;
                (0..25)
                    .map(|j| Point3::new(w * (j % 5) as f32 - 2.0 * w, (j / 5) as f32 - 2.0, 0.0))
                    .collect()
            })
            .collect()
    }

    #[test]
    fn fit_recovers_a_posed_training_shape_and_drops_what_the_prior_lacks() {
        let prior = ShapePrior::from_shapes(&squares(), 1, 1e-6);
        let pose = nalgebra::Isometry3::from_parts(
            Translation3::new(0.3, -0.2, 5.0),
            UnitQuaternion::from_euler_angles(0.2, -0.4, 0.1),
        );
        let truth: Vec<_> = squares()[15].iter().map(|p| pose * p).collect();
        // Noise the prior cannot explain: one corner lifted off the plane.
        let mut observed = truth.clone();
        observed[0] += pose.rotation * Vector3::new(0.0, 0.0, 0.2);
        let fitted = prior.fit(&observed);
        let worst = fitted
            .iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0f32, f32::max);
        // The observed corner was 0.2 off; the fit spreads little of it.
        assert!(worst < 0.05, "worst fitted error {worst}");
    }

    #[test]
    fn a_noisier_global_stage_is_pulled_closer_to_the_mean() {
        let shapes = squares();
        let wide = &shapes[19];
        let width = |s: &[Point3<f32>]| s[4].x - s[0].x;
        let trusting = ShapePrior::from_shapes(&shapes, 1, 1e-6).fit(wide);
        let doubting = ShapePrior::from_shapes(&shapes, 1, 10.0).fit(wide);
        // Within the f16 basis's rounding (0.0016 of a width of 5 here).
        let off = (width(&trusting) - width(wide)).abs();
        assert!(off < 5e-3, "{off}");
        assert!(width(&doubting) < width(&trusting) - 0.1);
    }

    #[test]
    fn tensors_round_trip() {
        let prior = ShapePrior::from_shapes(&squares(), 2, 0.5);
        let tensors = prior.to_tensors(&Device::Cpu).unwrap();
        assert_eq!(
            tensors["basis"].dtype(),
            DType::F16,
            "the basis is most of the prior"
        );
        assert_eq!(
            ShapePrior::from_tensors(&tensors, "shape_prior").unwrap(),
            prior,
            "the basis is built at f16 precision"
        );
        let mut broken = tensors;
        broken.remove("basis");
        let error = ShapePrior::from_tensors(&broken, "shape_prior").unwrap_err();
        assert!(error.contains("shape_prior.basis"), "{error}");
    }
}
