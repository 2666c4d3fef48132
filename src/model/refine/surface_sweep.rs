//! Photometric refinement of the finest level along its normals, the step
//! multi-view stereo calls a plane sweep: per vertex, the offset along its
//! normal where the views that face it agree best on the skin's contrast
//! over a small patch, its cost profile pooled with its neighbours', and
//! applied; repeated for a few rounds. The local stage
//! refines the coarser levels from 8×-strided features on a 0.9 cm grid;
//! the finest level is otherwise only upsampled, so pixel-scale agreement
//! between views is left on the table there.
//!
//! Contrast is each view's colour divided by its mean along the vertex's
//! profile, minus one: a camera's gain cancels (see `docs/training.md`, "Why
//! contrast"). Occlusion is not modelled; a view counts where the normal
//! faces it.

use candle_core::{Result, Tensor};
use nalgebra::{Point3, Vector3};

use super::RefineSettingsError;
use crate::mesh::{Connectivity, vertex_normals};
use crate::model::config::SurfaceSweep;
use crate::model::view_image::{Lattice, Texels, ViewImage};

impl SurfaceSweep {
    /// Settings a sweep can run with: a positive finite range, a finite
    /// patch spacing, a facing cosine in −1…1, at least one offset per side.
    pub fn check(&self) -> std::result::Result<(), RefineSettingsError> {
        let out_of_range = RefineSettingsError::out_of_range;
        if !(self.half_range.is_finite() && self.half_range > 0.0) {
            return Err(out_of_range(
                "half_range",
                self.half_range,
                "a positive length",
            ));
        }
        if !(self.patch_spacing.is_finite() && self.patch_spacing >= 0.0) {
            return Err(out_of_range(
                "patch_spacing",
                self.patch_spacing,
                "a length",
            ));
        }
        if !(-1.0..=1.0).contains(&self.min_facing) {
            return Err(out_of_range("min_facing", self.min_facing, "a cosine"));
        }
        if self.steps_per_side == 0 {
            return Err(out_of_range("steps_per_side", 0.0, "at least 1"));
        }
        Ok(())
    }

    /// The finest level `points` (N, 3) moved along their normals (mesh
    /// `faces`) onto where the views of `inputs` (V, 3, H, W network inputs)
    /// and `projections` (V, 3, 4) agree.
    pub fn refine(
        &self,
        inputs: &Tensor,
        projections: &Tensor,
        points: &Tensor,
        faces: &[[u32; 3]],
    ) -> Result<Tensor> {
        let mesh = Connectivity::new(points.dim(0)?, faces);
        self.refine_in(&ViewImage::all(inputs, projections)?, points, &mesh)
    }

    /// [`SurfaceSweep::refine`] in views already read ([`ViewImage::all`]:
    /// a frame set's passes share them) on the finest level's `mesh`.
    pub fn refine_in(
        &self,
        views: &[ViewImage],
        points: &Tensor,
        mesh: &Connectivity,
    ) -> Result<Tensor> {
        let swept = self.sweep_in(views, crate::model::tensor_points(points)?, mesh);
        crate::model::points_tensor(&swept.points, points.device())
    }

    /// [`SurfaceSweep::refine`] with how sure the sweep is of each vertex
    /// ([`Swept::depths`]).
    pub fn sweep(
        &self,
        inputs: &Tensor,
        projections: &Tensor,
        points: &[Point3<f32>],
        faces: &[[u32; 3]],
    ) -> Result<Swept> {
        let mesh = Connectivity::new(points.len(), faces);
        let views = ViewImage::all(inputs, projections)?;
        Ok(self.sweep_in(&views, points.to_vec(), &mesh))
    }

    /// [`SurfaceSweep::sweep`] from `start` in views already read, on the
    /// finest level's `mesh`.
    pub fn sweep_in(
        &self,
        views: &[ViewImage],
        start: Vec<Point3<f32>>,
        mesh: &Connectivity,
    ) -> Swept {
        let mut points = start;
        let mut depths = None;
        for _ in 0..self.rounds {
            let (moved, round_depths) = self.round(views, &points, mesh);
            points = moved;
            depths = Some(round_depths);
        }
        let depths = depths.unwrap_or_else(|| self.round(views, &points, mesh).1);
        Swept { points, depths }
    }

    /// [`SurfaceSweep::refine`] one round at a time: `rounds()` yields the
    /// points after each round (for choosing the round count).
    pub fn rounds<'a>(
        &'a self,
        inputs: &Tensor,
        projections: &Tensor,
        points: &Tensor,
        faces: &[[u32; 3]],
    ) -> Result<impl Iterator<Item = Vec<Point3<f32>>> + 'a> {
        let views = ViewImage::all(inputs, projections)?;
        let mut current = crate::model::tensor_points(points)?;
        let mesh = Connectivity::new(current.len(), faces);
        Ok((0..self.rounds).map(move |_| {
            current = self.round(&views, &current, &mesh).0;
            current.clone()
        }))
    }

    /// One sweep over every vertex, the offsets smoothed and applied, with
    /// the [`minimum_depth`] of each vertex's pooled profile (`None` where
    /// fewer than two views see it).
    fn round(
        &self,
        views: &[ViewImage],
        points: &[Point3<f32>],
        mesh: &Connectivity,
    ) -> (Vec<Point3<f32>>, Vec<Option<f32>>) {
        let normals = vertex_normals(points, mesh.faces());
        let costs = self.pooled_costs(views, points, &normals, mesh.neighbours());
        let moved = points
            .iter()
            .zip(&normals)
            .zip(&costs)
            .map(|((p, n), c)| p + n * c.as_ref().map_or(0.0, |c| self.minimum(c)))
            .collect();
        let depths = costs
            .iter()
            .map(|c| c.as_deref().map(minimum_depth))
            .collect();
        (moved, depths)
    }

    /// Every vertex's cost profile along its normal, pooled.
    fn pooled_costs(
        &self,
        views: &[ViewImage],
        points: &[Point3<f32>],
        normals: &[Vector3<f32>],
        neighbours: &[Vec<u32>],
    ) -> Vec<Option<Vec<f32>>> {
        use rayon::prelude::*;
        let probes = Lattice::new(&self.probe_steps());
        let costs: Vec<Option<Vec<f32>>> = points
            .par_iter()
            .zip(normals.par_iter())
            .map_init(Profiles::default, |scratch, (p, n)| {
                self.costs(views, p, n, &probes, scratch)
            })
            .collect();
        pooled(costs, neighbours, self.pooling_passes)
    }

    /// Offsets tried along a normal, model world units.
    fn offsets(&self) -> Vec<f32> {
        let steps = self.steps_per_side as i32;
        let step = self.half_range / steps as f32;
        (-steps..=steps).map(|j| j as f32 * step).collect()
    }

    /// Every probe of a vertex's profile as (offset along the normal, and
    /// along the two tangents in patch spacings), offset-major, patch
    /// point-minor.
    fn probe_steps(&self) -> Vec<[f32; 3]> {
        self.offsets()
            .into_iter()
            .flat_map(|t| {
                (-1..=1).flat_map(move |a| (-1..=1).map(move |b| [t, a as f32, b as f32]))
            })
            .collect()
    }

    /// Per offset along `normal`, how much the facing views' contrast
    /// disagrees over the patch there, divided by its mean over the
    /// offsets; `None` where fewer than two views see the whole profile.
    /// `probes` from [`SurfaceSweep::probe_steps`]; `scratch` is reused
    /// from vertex to vertex.
    fn costs(
        &self,
        views: &[ViewImage],
        point: &Point3<f32>,
        normal: &Vector3<f32>,
        probes: &Lattice,
        scratch: &mut Profiles,
    ) -> Option<Vec<f32>> {
        let (t1, t2) = tangents(normal);
        let (t1, t2) = (t1 * self.patch_spacing, t2 * self.patch_spacing);
        // Per facing view, its colour at every probe (offset-major).
        let Profiles {
            samples, texels, ..
        } = scratch;
        samples.clear();
        let mut seen = 0;
        for view in views
            .iter()
            .filter(|view| view.faces(point, normal, self.min_facing))
        {
            let directions = [
                view.project_direction(normal),
                view.project_direction(&t1),
                view.project_direction(&t2),
            ];
            let start = samples.len();
            if view.colours_on_lattice(&view.project(point), &directions, probes, texels, samples) {
                contrast(&mut samples[start..]);
                seen += 1;
            }
        }
        if seen < 2 {
            return None;
        }
        let patch = probes.len() / (2 * self.steps_per_side + 1);
        scratch.disagreement_costs(seen, patch)
    }

    /// The offset of the lowest cost, between steps.
    fn minimum(&self, costs: &[f32]) -> f32 {
        let step = self.half_range / self.steps_per_side as f32;
        let best = (0..costs.len())
            .min_by(|&a, &b| costs[a].total_cmp(&costs[b]))
            .unwrap_or(costs.len() / 2);
        self.offsets()[best] + step * parabola_vertex(costs, best)
    }
}

/// A finest level after a sweep, with how sure the sweep was of it.
#[derive(Debug, Clone)]
pub struct Swept {
    /// The swept points.
    pub points: Vec<Point3<f32>>,
    /// Per point, the [`minimum_depth`] of the pooled cost profile whose
    /// minimum placed it in the last round (`None` where fewer than two
    /// views saw it): wrong surfaces the sweep settles on are mostly
    /// shallow minima. With no round, of the profile where it stands.
    pub depths: Vec<Option<f32>>,
}

/// Cost profiles summed `passes` times over each vertex and its neighbours
/// (vertices without a profile add nothing): the offset a neighbourhood
/// agrees on, as a larger patch would find it.
fn pooled(
    costs: Vec<Option<Vec<f32>>>,
    neighbours: &[Vec<u32>],
    passes: usize,
) -> Vec<Option<Vec<f32>>> {
    use rayon::prelude::*;
    let mut current = costs;
    for _ in 0..passes {
        current = (0..current.len())
            .into_par_iter()
            .map(|i| {
                let mut around = std::iter::once(i)
                    .chain(neighbours[i].iter().map(|&u| u as usize))
                    .filter_map(|j| current[j].as_deref());
                let mut sum = around.next()?.to_vec();
                for c in around {
                    sum.iter_mut().zip(c).for_each(|(s, c)| *s += c);
                }
                Some(sum)
            })
            .collect();
    }
    current
}

/// How far a cost profile's lowest value lies below its mean, relative
/// to the mean: 0 for a flat profile, 1 for a minimum of zero cost.
pub fn minimum_depth(costs: &[f32]) -> f32 {
    let mean = costs.iter().sum::<f32>() / costs.len().max(1) as f32;
    let lowest = costs.iter().copied().fold(f32::INFINITY, f32::min);
    if mean > 0.0 {
        (1.0 - lowest / mean).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// `depths` ([`minimum_depth`]s) scaled so that the median of those known
/// is `median`, each at most 1: a set whose images give shallower minima
/// everywhere is read as one that gives the depths a ramp was chosen on.
/// Unchanged where none is known or their median is 0.
pub fn scale_to_median(depths: &mut [Option<f32>], median: f32) {
    let mut known: Vec<f32> = depths.iter().flatten().copied().collect();
    if let Some(own) = crate::model::median(&mut known)
        && own > 0.0
    {
        let scale = median / own;
        for depth in depths.iter_mut().flatten() {
            *depth = (*depth * scale).min(1.0);
        }
    }
}

/// Two unit vectors spanning the plane normal to `normal`.
fn tangents(normal: &Vector3<f32>) -> (Vector3<f32>, Vector3<f32>) {
    let helper = if normal.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let t1 = normal
        .cross(&helper)
        .try_normalize(1e-12)
        .unwrap_or_else(Vector3::z);
    (t1, normal.cross(&t1))
}

/// A vertex's samples, kept from vertex to vertex by one worker.
#[derive(Default)]
struct Profiles {
    /// Per facing view that sees every probe, its contrast at each probe.
    samples: Vec<[f32; 4]>,
    /// One view's texels of the probes.
    texels: Texels,
    /// Per probe, its mean over the views, then the squared deviations.
    means: Vec<[f32; 4]>,
    variances: Vec<[f32; 4]>,
}

impl Profiles {
    /// Per patch of `patch` probes, the variance over the `seen` views of
    /// `samples` (view-major, their contrast at every probe), summed over
    /// the patch's probes and RGB, divided by its mean over the patches;
    /// `None` for a profile without contrast.
    fn disagreement_costs(&mut self, seen: usize, patch: usize) -> Option<Vec<f32>> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, which is all the function enables.
            return unsafe { self.disagreement_costs_avx2(seen, patch) };
        }
        self.disagreement_costs_portable(seen, patch)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn disagreement_costs_avx2(&mut self, seen: usize, patch: usize) -> Option<Vec<f32>> {
        self.disagreement_costs_portable(seen, patch)
    }

    #[inline(always)]
    fn disagreement_costs_portable(&mut self, seen: usize, patch: usize) -> Option<Vec<f32>> {
        let Profiles {
            samples,
            means,
            variances,
            ..
        } = self;
        let n = samples.len() / seen;
        // The views read one after the other, as flat runs of every probe's
        // channels (each value on its own: the runs vectorise).
        let views_seen = seen as f32;
        let by_view = || samples.chunks_exact(n).take(seen).map(|v| v.as_flattened());
        means.clear();
        means.resize(n, [0.0; 4]);
        let flat_means = means.as_flattened_mut();
        for view in by_view() {
            for (m, s) in flat_means.iter_mut().zip(view) {
                *m += s;
            }
        }
        for m in flat_means.iter_mut() {
            *m /= views_seen;
        }
        variances.clear();
        variances.resize(n, [0.0; 4]);
        let flat_variances = variances.as_flattened_mut();
        for view in by_view() {
            for ((q, s), m) in flat_variances
                .iter_mut()
                .zip(view)
                .zip(means.as_flattened())
            {
                let d = s - m;
                *q += d * d;
            }
        }
        let costs: Vec<f32> = variances
            .chunks_exact(patch)
            .map(|patch| {
                let mut cost = 0.0f32;
                for q in patch {
                    for squares in &q[..3] {
                        cost += squares / views_seen;
                    }
                }
                cost
            })
            .collect();
        let mean = costs.iter().sum::<f32>() / costs.len() as f32;
        (mean > 0.0).then(|| costs.iter().map(|c| c / mean).collect())
    }
}

/// Each channel divided by its mean along the profile, minus one (RGB and
/// a fourth lane carried along, so that a probe is one vector), in place.
fn contrast(profile: &mut [[f32; 4]]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, which is all the function enables.
        unsafe { contrast_avx2(profile) };
        return;
    }
    contrast_portable(profile);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn contrast_avx2(profile: &mut [[f32; 4]]) {
    contrast_portable(profile);
}

#[inline(always)]
fn contrast_portable(profile: &mut [[f32; 4]]) {
    let n = profile.len() as f32;
    let sums = profile
        .iter()
        .fold([0.0f32; 4], |sum, s| std::array::from_fn(|c| sum[c] + s[c]));
    let mean = sums.map(|sum| sum / n);
    // Two probes per eight lanes: the flat run vectorises across probes.
    let divisors = [mean, mean].map(|m| m.map(|m| m + 1e-3));
    let divisors = divisors.as_flattened();
    for pair in profile.as_flattened_mut().chunks_mut(8) {
        for (s, d) in pair.iter_mut().zip(divisors) {
            *s = *s / d - 1.0;
        }
    }
}

/// Sub-step position of a discrete minimum at `best` from its neighbours'
/// costs (−0.5…0.5 steps; 0 at the ends or on a flat profile).
fn parabola_vertex(costs: &[f32], best: usize) -> f32 {
    if best == 0 || best + 1 >= costs.len() {
        return 0.0;
    }
    let (a, b, c) = (costs[best - 1], costs[best], costs[best + 1]);
    let curvature = a - 2.0 * b + c;
    if curvature <= 0.0 {
        return 0.0;
    }
    (0.5 * (a - c) / curvature).clamp(-0.5, 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_parabola_finds_a_minimum_between_steps() {
        // Costs of (x − 0.25)² at −1, 0, 1.
        let costs = [1.5625f32, 0.0625, 0.5625];
        assert!((parabola_vertex(&costs, 1) - 0.25).abs() < 1e-5);
        assert_eq!(parabola_vertex(&costs, 0), 0.0);
    }

    #[test]
    fn pooling_lets_neighbours_outvote_a_stray_minimum() {
        // Three vertices of one triangle; the first's profile points the
        // other way, the third has none.
        let mesh = Connectivity::new(3, &[[0u32, 1, 2]]);
        let ring = mesh.neighbours();
        let costs = vec![Some(vec![0.5, 1.0, 1.5]), Some(vec![1.5, 1.2, 0.3]), None];
        let once = pooled(costs.clone(), ring, 1);
        assert_eq!(once[0], Some(vec![2.0, 2.2, 1.8]));
        assert_eq!(
            once[2],
            Some(vec![2.0, 2.2, 1.8]),
            "filled from its neighbours"
        );
        assert_eq!(pooled(costs.clone(), ring, 0), costs);
    }

    #[test]
    fn a_minimum_is_as_deep_as_it_is_below_the_mean() {
        assert_eq!(minimum_depth(&[1.0, 1.0, 1.0]), 0.0);
        assert!((minimum_depth(&[1.5, 0.0, 1.5]) - 1.0).abs() < 1e-6);
        assert!((minimum_depth(&[1.2, 0.6, 1.2]) - 0.4).abs() < 1e-6);
        assert_eq!(minimum_depth(&[0.0, 0.0]), 0.0, "no contrast at all");
    }

    #[test]
    fn depths_scale_to_a_median_and_stay_depths() {
        let mut depths = vec![Some(0.2), None, Some(0.4), Some(0.3), Some(0.9)];
        scale_to_median(&mut depths, 0.6);
        // The known median 0.4 (of 0.2, 0.3, 0.4, 0.9) becomes 0.6.
        let expected = [Some(0.3), None, Some(0.6), Some(0.45), Some(1.0)];
        for (d, e) in depths.iter().zip(expected) {
            match (d, e) {
                (Some(d), Some(e)) => assert!((d - e).abs() < 1e-6, "{depths:?}"),
                (d, e) => assert_eq!(*d, e),
            }
        }
        let mut flat = vec![Some(0.0), Some(0.0), None];
        scale_to_median(&mut flat, 0.6);
        assert_eq!(flat, vec![Some(0.0), Some(0.0), None], "no contrast at all");
        let mut unseen: Vec<Option<f32>> = vec![None, None];
        scale_to_median(&mut unseen, 0.6);
        assert_eq!(unseen, vec![None, None]);
    }

    #[test]
    fn contrast_cancels_gain() {
        let mut dim = [[0.2, 0.4, 0.6, 0.0], [0.4, 0.4, 0.3, 0.0]];
        let mut bright = [[0.26, 0.52, 0.78, 0.0], [0.52, 0.52, 0.39, 0.0]];
        contrast(&mut dim);
        contrast(&mut bright);
        for (a, b) in dim.iter().zip(&bright) {
            for c in 0..3 {
                assert!((a[c] - b[c]).abs() < 0.01, "{dim:?} {bright:?}");
            }
        }
    }
}
