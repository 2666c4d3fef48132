//! A shape prior fitted to the swept finest surface: the sweep places the
//! surface within about a millimetre but leaves every vertex wherever it
//! had slid along the skin. A prior of a nested level (its mean and
//! principal components over training faces) is fitted to the swept points
//! as a surface: each point is matched to the closest point of the fitted
//! mesh, not to the vertex it came from, trusted along that surface's
//! normal only, and weighted by how sure the sweep was of it (the depth of
//! its cost minimum). The fit puts the vertices where a face with
//! that surface has them; it is upsampled to the finest level and may be
//! swept again for the detail the prior does not span.
//!
//! Bundle tensors: `surface_prior.*`, a [`ShapePrior`] of the level whose
//! `noise_variance` is the swept surface's error variance along the normal.

use candle_core::{Device, Result, Tensor};
use nalgebra::{DMatrix, DVector, Dyn, Point3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::RefineSettingsError;
use super::shape_prior::ShapePrior;
use crate::mesh::closest::{NearSurface, SurfacePoint};
use crate::mesh::hierarchy::MeshHierarchy;
use crate::mesh::rigid::rigid_pose;
use crate::model::config::{DepthWeighting, SurfaceFit, SurfaceSweep};
use crate::model::upsample::Upsampler;

impl DepthWeighting {
    /// `none`, or `ZERO:FULL` depths (as `tofu surface-fit` takes them).
    pub fn parse_option(text: &str) -> std::result::Result<Option<DepthWeighting>, String> {
        if text == "none" {
            return Ok(None);
        }
        let (zero, full) = text
            .split_once(':')
            .ok_or_else(|| format!("`{text}` is neither `none` nor ZERO:FULL"))?;
        let depth = |d: &str| {
            d.trim()
                .parse::<f32>()
                .map_err(|e| format!("`{d}` in `{text}`: {e}"))
        };
        Ok(Some(DepthWeighting {
            zero_at: depth(zero)?,
            full_at: depth(full)?,
        }))
    }

    /// The weight of a point whose minimum has `depth`.
    pub fn weight(&self, depth: Option<f32>) -> f32 {
        depth.map_or(0.0, |d| {
            ((d - self.zero_at) / (self.full_at - self.zero_at)).clamp(0.0, 1.0)
        })
    }

    pub(super) fn check(&self) -> std::result::Result<(), RefineSettingsError> {
        if !(0.0..1.0).contains(&self.zero_at)
            || !(self.zero_at < self.full_at && self.full_at <= 1.0)
        {
            return Err(RefineSettingsError::DepthRamp {
                zero_at: self.zero_at,
                full_at: self.full_at,
            });
        }
        Ok(())
    }
}

impl SurfaceFit {
    /// Why these settings cannot run, if they cannot.
    pub fn check(&self) -> std::result::Result<(), RefineSettingsError> {
        let out_of_range = RefineSettingsError::out_of_range;
        if self.iterations == 0 {
            return Err(out_of_range("iterations", 0.0, "at least 1"));
        }
        if self.level == 0 {
            return Err(out_of_range(
                "level",
                0.0,
                "a coarser level than the finest (≥ 1)",
            ));
        }
        if let Some(h) = self.outlier_sigmas
            && !(h.is_finite() && h > 0.0)
        {
            return Err(out_of_range("outlier_sigmas", f64::from(h), "positive"));
        }
        if !(self.point_weight.is_finite() && self.point_weight > 0.0) {
            return Err(out_of_range(
                "point_weight",
                f64::from(self.point_weight),
                "positive",
            ));
        }
        self.depth_weighting
            .as_ref()
            .map_or(Ok(()), DepthWeighting::check)
    }
}

/// A configured fit with its prior, index map and topology, ready to run.
#[derive(Debug, Clone)]
pub struct FinestFit {
    /// Settings.
    pub settings: SurfaceFit,
    /// The prior of level `settings.level`.
    pub prior: ShapePrior,
    /// Rows of the finest level that are the prior's vertices.
    pub rows: Vec<u32>,
    /// The prior level's triangles, for matching points to the fitted mesh.
    pub surface: NearSurface,
}

impl FinestFit {
    /// The fit of `settings` with `prior` on `hierarchy`; an error says why
    /// the level cannot be fitted.
    pub fn new(
        settings: SurfaceFit,
        prior: ShapePrior,
        hierarchy: &MeshHierarchy,
    ) -> std::result::Result<FinestFit, RefineSettingsError> {
        let level =
            hierarchy
                .levels
                .get(settings.level)
                .ok_or(RefineSettingsError::NoSuchLevel {
                    level: settings.level,
                    levels: hierarchy.levels.len(),
                })?;
        if prior.point_count() != level.vertex_count {
            return Err(RefineSettingsError::PriorSize {
                prior: prior.point_count(),
                level: settings.level,
                vertices: level.vertex_count,
            });
        }
        let rows =
            hierarchy
                .restriction(0, settings.level)
                .ok_or(RefineSettingsError::NotNested {
                    level: settings.level,
                })?;
        Ok(FinestFit {
            settings,
            prior,
            rows,
            surface: NearSurface::new(level.vertex_count, &level.faces),
        })
    }

    /// Whether [`FinestFit::fit`] reads the sweep's minimum depths.
    pub fn weighs_depths(&self) -> bool {
        self.settings.depth_weighting.is_some()
    }

    /// The finest level after the fit, before any resweep: the prior fitted
    /// to the prior level's rows of `swept` (N₀), each weighted by its
    /// sweep minimum's depth in `depths` (N₀; read only where
    /// [`FinestFit::weighs_depths`]), in at most `iterations` iterations
    /// (0: [`SurfaceFit::iterations`]), and upsampled back to the finest
    /// level with `upsampler`.
    pub fn fit(
        &self,
        swept: &[Point3<f32>],
        depths: &[Option<f32>],
        iterations: usize,
        upsampler: &Upsampler,
        device: &Device,
    ) -> Result<Tensor> {
        let points: Vec<_> = self.rows.iter().map(|&r| swept[r as usize]).collect();
        let vertices: Vec<usize> = (0..points.len()).collect();
        let weights: Vec<f32> = match &self.settings.depth_weighting {
            Some(weighting) => self
                .rows
                .iter()
                .map(|&r| weighting.weight(depths.get(r as usize).copied().flatten()))
                .collect(),
            None => vec![1.0; points.len()],
        };
        let iterations = self.settings.iterations_capped_at(iterations);
        let fitted = self.fit_level(&points, &vertices, &weights, iterations);
        upsampler.upsample_to_finest(
            &crate::model::points_tensor(&fitted, device)?,
            self.settings.level,
        )
    }

    /// The prior's mesh (its level, world) closest to a surface observed at
    /// `points`, point `j` seen where the networks put prior vertex
    /// `vertices[j]` (where its first closest-point search starts) and
    /// counting `weights[j]` (1 = as the prior's noise says). Each
    /// point is matched to the closest point of the current mesh, and its
    /// error along that triangle's normal has the prior's `noise_variance`,
    /// robustly ([`SurfaceFit::outlier_sigmas`]); across the normal it says
    /// nothing, so the vertices slide to where the prior's face with that
    /// surface has them. The coefficients are held to their variances
    /// (posterior mean).
    ///
    /// Levenberg–Marquardt on the rigid pose (rotation about the head
    /// origin) and the coefficients from [`FinestFit::start`]: the
    /// matches move with the mesh, so a plain Gauss–Newton step can
    /// overshoot along the directions the surface hardly fixes; a step is
    /// taken only where it lowers the cost; at most `iterations`
    /// iterations, the second half trimmed.
    pub fn fit_level(
        &self,
        points: &[Point3<f32>],
        vertices: &[usize],
        weights: &[f32],
        iterations: usize,
    ) -> Vec<Point3<f32>> {
        let basis = VertexBasis::of_prior(&self.prior);
        let mut state = self.start(points, vertices);
        state.place(&self.surface, points);
        let mut damping = INITIAL_DAMPING;
        let trim_from = iterations / 2;
        let (mut iteration, mut steps) = (0, 0);
        // Candidates tried, accepted or not (each is a closest-point search).
        let mut tries = 0;
        // The state's cost, kept from the try that accepted it while the
        // cost's form stays.
        let mut known_cost = None;
        while iteration < iterations {
            steps += 1;
            let trimming = iteration >= trim_from;
            if iteration == trim_from {
                // The cost changes; so does how far a step can be trusted.
                damping = INITIAL_DAMPING;
                known_cost = None;
            }
            let cost = known_cost
                .take()
                .unwrap_or_else(|| self.cost(&state, points, weights, trimming));
            let (system, rhs) = self.normal_equations(&state, &basis, points, weights, trimming);
            let mut accepted = false;
            while damping <= MAX_DAMPING {
                let mut damped = system.clone();
                let scale = 1.0 + 10f64.powi(damping);
                for d in 0..damped.nrows() {
                    damped[(d, d)] *= scale;
                }
                let Some(step) = damped.cholesky().map(|c| c.solve(&rhs)) else {
                    damping += 1;
                    continue;
                };
                tries += 1;
                let candidate = self.stepped(&state, &basis, &step, points);
                let candidate_cost = self.cost(&candidate, points, weights, trimming);
                if candidate_cost < cost {
                    state = candidate;
                    known_cost = Some(candidate_cost);
                    damping = (damping - 1).max(MIN_DAMPING);
                    accepted = true;
                    break;
                }
                damping += 1;
            }
            iteration += 1;
            if !accepted {
                // Converged: on to the trimmed half, or done.
                if trimming {
                    break;
                }
                iteration = iteration.max(trim_from);
            }
        }
        tracing::debug!(
            steps,
            tries,
            off_surface = self.median_off_surface(&state, points, weights),
            "surface fit"
        );
        state.world
    }

    /// The median distance along the normal of the points that count off
    /// the fitted surface: how noisy the swept surface was (logged).
    fn median_off_surface(&self, state: &FitState, points: &[Point3<f32>], weights: &[f32]) -> f64 {
        let mut offs: Vec<f64> = points
            .iter()
            .zip(&state.matches)
            .zip(weights)
            .filter(|(_, w)| **w > 0.0)
            .filter_map(|((p, found), _)| found.as_ref().map(|f| (p, f)))
            .map(|(p, found)| {
                let normal = self.surface.face_normal(found.face, &state.world);
                normal.dot(&(p - found.position)).abs() as f64
            })
            .collect();
        offs.sort_by(f64::total_cmp);
        offs.get(offs.len() / 2).copied().unwrap_or(0.0)
    }

    /// Where [`FinestFit::fit_level`] starts. Where every prior vertex has
    /// its point (`vertices` = 0…N), from the prior fitted to them as
    /// corresponding vertices ([`ShapePrior::fit_pose`]): the closest-point
    /// matches then start near the face the points show. From the mean, a
    /// wide-open jaw's points lie centimetres off the mean's closed one,
    /// are matched to the wrong parts or left out as outliers, and the fit
    /// pulls the jaw closed. Otherwise from the rigid pose of the mean.
    fn start(&self, points: &[Point3<f32>], vertices: &[usize]) -> FitState {
        let in_order = vertices.len() == self.prior.point_count()
            && vertices.iter().enumerate().all(|(i, &v)| i == v);
        let (pose, coefficients) = if in_order {
            self.prior.fit_pose(points)
        } else {
            let start_points: Vec<_> = vertices.iter().map(|&v| self.prior.mean[v]).collect();
            (
                rigid_pose(&start_points, points),
                DVector::zeros(self.prior.variances.len()),
            )
        };
        FitState {
            pose,
            shape: self.prior.shape(&coefficients),
            coefficients: coefficients.cast::<f64>(),
            world: Vec::new(),
            near: vertices.to_vec(),
            matches: Vec::new(),
        }
    }

    /// The cost `fit_level` lowers at `state`.
    fn cost(
        &self,
        state: &FitState,
        points: &[Point3<f32>],
        weights: &[f32],
        trimming: bool,
    ) -> f64 {
        let normal_sigma = (self.prior.noise_variance.max(f32::MIN_POSITIVE) as f64).sqrt();
        let surface: f64 = points
            .iter()
            .zip(&state.matches)
            .zip(weights)
            .filter_map(|((p, found), w)| found.as_ref().map(|f| (p, f, *w as f64)))
            .map(|(p, found, weight)| {
                let normal = self.surface.face_normal(found.face, &state.world);
                let sigmas = normal.dot(&(p - found.position)).abs() as f64 / normal_sigma;
                weight * robust_cost(sigmas, self.settings.outlier_sigmas, trimming)
            })
            .sum::<f64>()
            * f64::from(self.settings.point_weight);
        let shape: f64 = state
            .coefficients
            .iter()
            .zip(self.prior.variances.iter())
            .map(|(c, v)| c * c / (*v as f64).max(1e-12))
            .sum();
        surface + shape
    }

    /// Gauss–Newton normal equations (JᵀJ, −Jᵀr) at `state`, each point's
    /// row weighted as reweighted least squares weights the robust cost.
    fn normal_equations(
        &self,
        state: &FitState,
        basis: &VertexBasis,
        points: &[Point3<f32>],
        weights: &[f32],
        trimming: bool,
    ) -> (DMatrix<f64>, DVector<f64>) {
        let (n, k) = (points.len(), self.prior.variances.len());
        let normal_sigma = (self.prior.noise_variance.max(f32::MIN_POSITIVE) as f64).sqrt();
        let rotation = state
            .pose
            .rotation
            .cast::<f64>()
            .to_rotation_matrix()
            .into_inner();
        // One weighted row per point along its normal (zero when left out),
        // stored as a column: d(off-surface distance)/d(rotation,
        // translation, coefficients), its corners' derivatives interpolated.
        let mut rows = DMatrix::<f64>::zeros(6 + k, n);
        let mut residual = DVector::<f64>::zeros(n);
        let faces = self.surface.faces();
        let inputs = points.par_iter().zip(&state.matches).zip(weights);
        rows.as_mut_slice()
            .par_chunks_mut(6 + k)
            .zip(residual.as_mut_slice().par_iter_mut())
            .zip(inputs)
            .for_each(|((row, residual), ((p, found), &weight))| {
                let Some(found) = found else { return };
                let normal = self
                    .surface
                    .face_normal(found.face, &state.world)
                    .cast::<f64>();
                let off_surface = normal.dot(&(p - found.position).cast::<f64>());
                let trust = f64::from(weight * self.settings.point_weight)
                    * robust_weight(
                        off_surface.abs() / normal_sigma,
                        self.settings.outlier_sigmas,
                        trimming,
                    );
                if trust == 0.0 {
                    return;
                }
                let weight = trust.sqrt() / normal_sigma;
                // A coefficient moves a corner by the basis in the head
                // frame, the normal reads it there.
                let head_normal = rotation.transpose() * normal;
                let (pose_part, coefficient_part) = row.split_at_mut(6);
                let (mut turn, mut shift) = (Vector3::<f64>::zeros(), 0.0);
                for (&corner, w) in faces[found.face].iter().zip(found.weights) {
                    let w = w as f64 * weight;
                    let rotated = rotation * state.shape[corner as usize].coords.cast::<f64>();
                    turn += rotated.cross(&normal) * w;
                    shift += w;
                    let block = basis.of(corner as usize);
                    let (x, rest) = block.split_at(k);
                    let (y, z) = rest.split_at(k);
                    let (nx, ny, nz) = (head_normal.x * w, head_normal.y * w, head_normal.z * w);
                    for (c, out) in coefficient_part.iter_mut().enumerate() {
                        let (bx, by, bz) = (f64::from(x[c]), f64::from(y[c]), f64::from(z[c]));
                        *out += nx * bx + ny * by + nz * bz;
                    }
                }
                pose_part[..3].copy_from_slice(turn.as_slice());
                pose_part[3..].copy_from_slice((normal * shift).as_slice());
                *residual = off_surface * weight;
            });
        // JᵀJ as a blocked matrix product of the rows with a transposed view
        // of them (`tr_mul` is column dot products, several times slower
        // here; a transposed copy is megabytes per step). Symmetric: its
        // first c columns on one thread, the lower-right square on the
        // other (equal work where m·c = (m − c)²), the upper-right block
        // mirrored from the first.
        let m = 6 + k;
        let jacobian =
            nalgebra::MatrixView::<f64, Dyn, Dyn, Dyn, Dyn>::from_slice_with_strides_generic(
                rows.as_slice(),
                Dyn(n),
                Dyn(m),
                Dyn(m),
                Dyn(1),
            );
        let split = ((m as f64) * (3.0 - 5f64.sqrt()) / 2.0).round() as usize;
        let (left, corner) = rayon::join(
            || &rows * jacobian.columns(0, split),
            || rows.rows(split, m - split) * jacobian.columns(split, m - split),
        );
        let mut system = DMatrix::<f64>::zeros(m, m);
        system.columns_mut(0, split).copy_from(&left);
        system
            .view_mut((split, split), (m - split, m - split))
            .copy_from(&corner);
        let lower = left.rows(split, m - split).transpose();
        system
            .view_mut((0, split), (split, m - split))
            .copy_from(&lower);
        let mut rhs = &rows * &residual;
        for c in 0..k {
            let precision = 1.0 / (self.prior.variances[c] as f64).max(1e-12);
            system[(6 + c, 6 + c)] += precision;
            rhs[6 + c] -= precision * state.coefficients[c];
        }
        (system, rhs)
    }

    /// `state` moved by `step` (rotation, translation, coefficients), its
    /// points matched again.
    fn stepped(
        &self,
        state: &FitState,
        basis: &VertexBasis,
        step: &DVector<f64>,
        points: &[Point3<f32>],
    ) -> FitState {
        let k = self.prior.variances.len();
        let turn = UnitQuaternion::from_scaled_axis(step.fixed_rows::<3>(0).into_owned());
        let mut pose = state.pose;
        pose.rotation = turn.cast::<f32>() * pose.rotation;
        pose.translation += step.fixed_rows::<3>(3).into_owned().cast::<f32>();
        let coefficients = &state.coefficients + step.rows(6, k);
        let shape = self
            .prior
            .mean
            .par_iter()
            .enumerate()
            .map(|(v, m)| m + basis.offset(v, coefficients.as_slice()).cast::<f32>())
            .collect();
        let mut next = FitState {
            pose,
            coefficients,
            shape,
            world: Vec::new(),
            near: state.near.clone(),
            matches: Vec::new(),
        };
        next.place(&self.surface, points);
        next
    }

    /// The sweep run after the fit: the bundle's `sweep` with the fit's
    /// round count, `None` when that is 0.
    pub fn resweep(&self, sweep: &SurfaceSweep) -> Option<SurfaceSweep> {
        (self.settings.resweep_rounds > 0).then_some(SurfaceSweep {
            rounds: self.settings.resweep_rounds,
            ..*sweep
        })
    }
}

/// Damping of the first Levenberg–Marquardt step (× the diagonal) as a
/// power of ten, and its bounds. At the smallest the step is Gauss–Newton's
/// to five digits, so going lower only lengthens the climb back after an
/// overshoot; a step that cannot lower the cost even at the largest (about
/// a tenth of Gauss–Newton's) ends the fit's half. The range 10⁻⁹…10⁶ used
/// before took 53 candidates a fit instead of 33 for figures within their
/// spread (`docs/temporal.md`, "The fit's convergence").
const INITIAL_DAMPING: i32 = -3;
const MIN_DAMPING: i32 = -5;
const MAX_DAMPING: i32 = 1;

/// A prior's basis (3N × K) vertex by vertex: each vertex's x, y and z
/// rows next to each other, so one vertex's derivatives are one contiguous
/// read. Kept in f32 as the prior has it (half the memory a fit step reads)
/// and widened to f64 as it is used, exactly.
struct VertexBasis {
    components: usize,
    values: Vec<f32>,
}

impl VertexBasis {
    fn of_prior(prior: &ShapePrior) -> VertexBasis {
        let (rows, components) = prior.basis.shape();
        let mut values = Vec::with_capacity(rows * components);
        for r in 0..rows {
            values.extend(prior.basis.row(r).iter());
        }
        VertexBasis { components, values }
    }

    /// Vertex `v`'s x, y and z rows, one after the other.
    fn of(&self, v: usize) -> &[f32] {
        let size = 3 * self.components;
        &self.values[v * size..(v + 1) * size]
    }

    /// How far `coefficients` move vertex `v`.
    fn offset(&self, v: usize, coefficients: &[f64]) -> Vector3<f64> {
        let (x, rest) = self.of(v).split_at(self.components);
        let (y, z) = rest.split_at(self.components);
        // The three sums side by side (each in its own order, as `sum`
        // adds from −0): three independent chains instead of one.
        let mut sums = [-0.0f64; 3];
        for (((bx, by), bz), c) in x.iter().zip(y).zip(z).zip(coefficients) {
            sums[0] += f64::from(*bx) * c;
            sums[1] += f64::from(*by) * c;
            sums[2] += f64::from(*bz) * c;
        }
        Vector3::from(sums)
    }
}

/// One iterate of [`FinestFit::fit_level`].
#[derive(Clone)]
struct FitState {
    pose: crate::mesh::rigid::Pose,
    coefficients: DVector<f64>,
    /// The prior's shape at `coefficients`, head frame.
    shape: Vec<Point3<f32>>,
    /// `shape` posed.
    world: Vec<Point3<f32>>,
    /// Per point, the vertex its next closest-point search starts from.
    near: Vec<usize>,
    /// Per point, its closest point on `world`.
    matches: Vec<Option<SurfacePoint>>,
}

impl FitState {
    /// Poses the shape and matches every point to it.
    fn place(&mut self, surface: &NearSurface, points: &[Point3<f32>]) {
        self.world = self.shape.iter().map(|p| self.pose.apply(p)).collect();
        let world = &self.world;
        let bounds = surface.bounds(world);
        self.matches = points
            .par_iter()
            .zip(self.near.par_iter_mut())
            .map(|(p, near)| {
                surface
                    .closest_walking_bounded(p, *near, world, &bounds)
                    .map(|(found, start)| {
                        *near = start;
                        found
                    })
            })
            .collect();
    }
}

/// A point's cost `sigmas` standard deviations off the surface: quadratic,
/// then linear beyond `outlier_sigmas` (Huber), or, when `trimming`,
/// constant beyond it (the point left out).
fn robust_cost(sigmas: f64, outlier_sigmas: Option<f32>, trimming: bool) -> f64 {
    match outlier_sigmas.map(f64::from) {
        Some(h) if sigmas > h && trimming => h * h,
        Some(h) if sigmas > h => 2.0 * h * sigmas - h * h,
        _ => sigmas * sigmas,
    }
}

/// The reweighted least-squares weight of [`robust_cost`].
fn robust_weight(sigmas: f64, outlier_sigmas: Option<f32>, trimming: bool) -> f64 {
    match outlier_sigmas.map(f64::from) {
        Some(h) if sigmas > h && trimming => 0.0,
        Some(h) if sigmas > h => h / sigmas,
        _ => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, Vector3};

    const SIDE: usize = 7;
    const BOWL_ITERATIONS: usize = 30;

    /// A 7 × 7 patch of the paraboloid z = a·(x² + y²) at (x, y).
    fn bowl_point(a: f32, x: f32, y: f32) -> Point3<f32> {
        Point3::new(x, y, a * (x * x + y * y))
    }

    fn bowls() -> Vec<Vec<Point3<f32>>> {
        (0..20)
            .map(|i| {
                let a = 0.05 + 0.01 * i as f32;
                (0..SIDE * SIDE)
                    .map(|j| bowl_point(a, (j % SIDE) as f32 - 3.0, (j / SIDE) as f32 - 3.0))
                    .collect()
            })
            .collect()
    }

    fn patch_faces() -> Vec<[u32; 3]> {
        let mut faces = Vec::new();
        for y in 0..SIDE - 1 {
            for x in 0..SIDE - 1 {
                let (v, n) = ((y * SIDE + x) as u32, SIDE as u32);
                faces.push([v, v + 1, v + n + 1]);
                faces.push([v, v + n + 1, v + n]);
            }
        }
        faces
    }

    fn bowl_fit(outlier_sigmas: Option<f32>) -> FinestFit {
        FinestFit {
            settings: SurfaceFit {
                level: 1,
                outlier_sigmas,
                iterations: BOWL_ITERATIONS,
                refit_iterations: 0,
                depth_weighting: None,
                resweep_rounds: 0,
                point_weight: 1.0,
            },
            prior: ShapePrior::from_shapes(&bowls(), 1, 0.01),
            rows: Vec::new(),
            surface: NearSurface::new(SIDE * SIDE, &patch_faces()),
        }
    }

    fn pose() -> Isometry3<f32> {
        Isometry3::from_parts(
            Translation3::new(0.3, -0.2, 5.0),
            UnitQuaternion::from_euler_angles(0.2, -0.4, 0.1),
        )
    }

    /// Bowl 13's mesh posed, and the points of that mesh (on its
    /// triangles) at every vertex slid by (0.3, −0.2), where that stays on
    /// the patch: on the true surface, at the wrong place; with the vertex
    /// each slid point started from.
    fn slid_bowl() -> (Vec<Point3<f32>>, Vec<Point3<f32>>, Vec<usize>) {
        let truth: Vec<_> = bowls()[13].iter().map(|p| pose() * p).collect();
        let at = |x: usize, y: usize| truth[y * SIDE + x].coords;
        let mut observed = Vec::new();
        let mut starts = Vec::new();
        for v in 0..SIDE * SIDE {
            let (x, y) = ((v % SIDE) as f32 + 0.3, (v / SIDE) as f32 - 0.2);
            if x > (SIDE - 1) as f32 || y < 0.0 {
                continue;
            }
            let (cx, cy) = (x.floor() as usize, y.floor() as usize);
            let (fx, fy) = (x - cx as f32, y - cy as f32);
            // The patch's triangles split each cell along its diagonal.
            let p = if fx >= fy {
                at(cx, cy) * (1.0 - fx) + at(cx + 1, cy) * (fx - fy) + at(cx + 1, cy + 1) * fy
            } else {
                at(cx, cy) * (1.0 - fy) + at(cx + 1, cy + 1) * fx + at(cx, cy + 1) * (fy - fx)
            };
            observed.push(Point3::from(p));
            starts.push(v);
        }
        (truth, observed, starts)
    }

    fn worst(fitted: &[Point3<f32>], truth: &[Point3<f32>]) -> f32 {
        fitted
            .iter()
            .zip(truth)
            .map(|(p, t)| (p - t).norm())
            .fold(0.0f32, f32::max)
    }

    #[test]
    fn surface_fit_undoes_sliding_that_a_vertex_fit_keeps() {
        let (truth, observed, starts) = slid_bowl();
        let fit = bowl_fit(Some(2.0));
        let all_slid: Vec<_> = (0..SIDE * SIDE)
            .map(|v| match starts.iter().position(|&s| s == v) {
                Some(j) => observed[j],
                None => truth[v],
            })
            .collect();
        let by_vertex = worst(&fit.prior.fit(&all_slid), &truth);
        let by_surface = worst(
            &fit.fit_level(
                &observed,
                &starts,
                &vec![1.0; starts.len()],
                BOWL_ITERATIONS,
            ),
            &truth,
        );
        assert!(
            by_vertex > 0.2,
            "the vertex fit keeps the slide: {by_vertex}"
        );
        assert!(by_surface < 0.01, "worst surface-fitted error {by_surface}");
    }

    #[test]
    fn a_lighter_point_weight_is_the_same_points_with_more_noise() {
        let (truth, observed, starts) = slid_bowl();
        let alike = vec![1.0; starts.len()];
        let weighted = |point_weight: f32| {
            let mut fit = bowl_fit(None);
            fit.settings.point_weight = point_weight;
            fit.fit_level(&observed, &starts, &alike, BOWL_ITERATIONS)
        };
        let mut noisier = bowl_fit(None);
        noisier.prior.noise_variance *= 2.0;
        let noisier = noisier.fit_level(&observed, &starts, &alike, BOWL_ITERATIONS);
        let half = weighted(0.5);
        assert!(worst(&half, &noisier) < 1e-4, "{}", worst(&half, &noisier));
        // Nearly weightless points leave the prior's shape, posed on them.
        assert!(worst(&weighted(1.0), &truth) < 0.01);
        assert!(worst(&weighted(1e-6), &truth) > 0.1);
        let mut zero = bowl_fit(None).settings;
        zero.point_weight = 0.0;
        assert!(
            zero.check()
                .unwrap_err()
                .to_string()
                .contains("point_weight")
        );
    }

    #[test]
    fn depth_weights_ramp_from_zero_to_one() {
        let ramp = DepthWeighting {
            zero_at: 0.5,
            full_at: 0.8,
        };
        assert_eq!(ramp.weight(Some(0.3)), 0.0);
        assert!((ramp.weight(Some(0.65)) - 0.5).abs() < 1e-6);
        assert_eq!(ramp.weight(Some(0.9)), 1.0);
        assert_eq!(ramp.weight(None), 0.0, "no two views saw it");
        let backwards = SurfaceFit {
            level: 1,
            outlier_sigmas: None,
            iterations: 1,
            refit_iterations: 0,
            depth_weighting: Some(DepthWeighting {
                zero_at: 0.8,
                full_at: 0.5,
            }),
            resweep_rounds: 0,
            point_weight: 1.0,
        };
        let error = backwards.check().unwrap_err();
        assert!(
            matches!(error, RefineSettingsError::DepthRamp { .. }),
            "{error}"
        );
        assert!(error.to_string().contains("zero_at"));
    }

    #[test]
    fn points_far_off_the_fitted_surface_are_left_out() {
        let (truth, mut observed, starts) = slid_bowl();
        // A patch of wrong surface: three points 0.8 off along the bowl's axis.
        let up = pose().rotation * Vector3::z() * 0.8;
        for j in 14..17 {
            observed[j] += up;
        }
        let alike = vec![1.0; starts.len()];
        let plain = worst(
            &bowl_fit(None).fit_level(&observed, &starts, &alike, BOWL_ITERATIONS),
            &truth,
        );
        let trimmed = worst(
            &bowl_fit(Some(2.0)).fit_level(&observed, &starts, &alike, BOWL_ITERATIONS),
            &truth,
        );
        let mut unsure = alike.clone();
        unsure[14..17].fill(0.0);
        let weighed = worst(
            &bowl_fit(None).fit_level(&observed, &starts, &unsure, BOWL_ITERATIONS),
            &truth,
        );
        assert!(plain > 0.1, "least squares follows the patch: {plain}");
        assert!(trimmed < 0.02, "the trimmed fit ignores it: {trimmed}");
        assert!(
            weighed < 0.02,
            "points of no weight count for nothing: {weighed}"
        );
    }
}
