//! Faces off the model's span. No real subject's face is a combination of
//! the model's identity and expression shapes, so a reconstruction that can
//! only produce such combinations is off by whatever a person adds. This
//! displaces a synthetic identity by smooth bumps along the neutral skin's
//! normals with every part that the identity and expression shapes, a rigid
//! motion or a scale could explain removed over the face: only a
//! reconstruction that follows the images recovers it.

use nalgebra::{DMatrix, DVector, Point3, Vector3};
use rand::Rng;

use super::face_model::{FACE_VERTICES, FaceModel, IDENTITY_COUNT, ShapeIndex};
use crate::mesh::vertex_normals;

/// The skin the bumps lie on: the face and the rest of the head and neck
/// (ICT-FaceKit's first two vertex groups); eyes, mouth and teeth stay as
/// the model shapes them.
pub const SKIN_VERTICES: std::ops::Range<usize> = 0..11248;

/// Bumps per displacement and their Gaussian radius range, metres: wider
/// than a lip or lid, smaller than the cheek.
const BUMPS: usize = 16;
const BUMP_RADIUS_M: std::ops::Range<f32> = 0.012..0.025;

/// A whole-head displacement (metres, head frame, one per model vertex)
/// whose face region has root-mean-square length `rms_m` and no component
/// in the span of the model's identity and expression shapes, rigid
/// motions and scale (the face region's coordinates as one vector).
pub fn off_span_displacement(
    model: &FaceModel,
    rms_m: f32,
    rng: &mut impl Rng,
) -> Vec<Vector3<f32>> {
    let bumps = normal_bumps(model, rng);
    let span = SpanBasis::new(model);
    // Twice: the second pass removes what rounding left of the first.
    let orthogonal = span.remove_from(&span.remove_from(&bumps));
    let face = &orthogonal[FACE_VERTICES];
    let rms = (face.iter().map(|d| d.norm_squared()).sum::<f32>() / face.len() as f32).sqrt();
    let scale = if rms > 0.0 { rms_m / rms } else { 0.0 };
    orthogonal.iter().map(|d| d * scale).collect()
}

/// Gaussian bumps of random sign and height centred on random face
/// vertices, along the neutral skin's normals, zero off the skin.
fn normal_bumps(model: &FaceModel, rng: &mut impl Rng) -> Vec<Vector3<f32>> {
    let neutral: Vec<Point3<f32>> = model.neutral().iter().map(|v| Point3::from(*v)).collect();
    let normals = vertex_normals(&neutral, &model.topology.triangles);
    let bumps: Vec<(Point3<f32>, f32, f32)> = (0..BUMPS)
        .map(|_| {
            let centre = neutral[rng.random_range(FACE_VERTICES)];
            let radius = rng.random_range(BUMP_RADIUS_M);
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            (centre, radius, sign * rng.random_range(0.5f32..1.0))
        })
        .collect();
    (0..neutral.len())
        .map(|i| {
            if !SKIN_VERTICES.contains(&i) {
                return Vector3::zeros();
            }
            let height: f32 = bumps
                .iter()
                .map(|(c, r, a)| a * (-(neutral[i] - c).norm_squared() / (2.0 * r * r)).exp())
                .sum();
            normals[i] * height
        })
        .collect()
}

/// The directions a face-region displacement must not have: per column,
/// one way the model's face can change (a shape, a translation, a
/// rotation about the face's centroid, a scale about it), over the whole
/// head so that removing one keeps the head in one piece.
struct SpanBasis {
    /// (3 · head vertices, columns), f64.
    whole_head: DMatrix<f64>,
    /// Face-row displacement → the basis coefficients of its
    /// least-squares fit: (FᵀF)⁺ Fᵀ, F the face rows of `whole_head`.
    fit: DMatrix<f64>,
}

impl SpanBasis {
    fn new(model: &FaceModel) -> SpanBasis {
        let neutral = model.neutral();
        let shapes: Vec<&[Vector3<f32>]> = (0..IDENTITY_COUNT)
            .map(ShapeIndex::Identity)
            .chain((0..model.expression_names.len()).map(ShapeIndex::Expression))
            .map(|s| model.shape_delta(s))
            .collect();
        let face = &neutral[FACE_VERTICES];
        let centroid = face.iter().sum::<Vector3<f32>>() / face.len() as f32;
        let rigid = 7;
        let columns = shapes.len() + rigid;
        let mut whole_head = DMatrix::<f64>::zeros(3 * neutral.len(), columns);
        for (v, p) in neutral.iter().enumerate() {
            let arm = p - centroid;
            let mut rows = whole_head.rows_mut(3 * v, 3);
            for (c, shape) in shapes.iter().enumerate() {
                rows.column_mut(c).copy_from(&shape[v].cast::<f64>());
            }
            for axis in 0..3 {
                let direction = Vector3::ith(axis, 1.0f32);
                rows.column_mut(shapes.len() + axis)
                    .copy_from(&direction.cast::<f64>());
                rows.column_mut(shapes.len() + 3 + axis)
                    .copy_from(&direction.cross(&arm).cast::<f64>());
            }
            rows.column_mut(shapes.len() + 6)
                .copy_from(&arm.cast::<f64>());
        }
        let face = whole_head.rows(0, 3 * FACE_VERTICES.end);
        let transposed = face.transpose();
        let gram = &transposed * face;
        let tolerance = 1e-12 * gram.diagonal().max();
        // Shapes that repeat one another leave the Gram matrix singular: the
        // pseudo-inverse fits with the rest.
        let inverse = gram
            .pseudo_inverse(tolerance)
            .unwrap_or_else(|_| DMatrix::zeros(columns, columns));
        SpanBasis {
            fit: inverse * transposed,
            whole_head,
        }
    }

    /// `displacement` minus its least-squares fit by the basis over the
    /// face rows (the fit subtracted from the whole head).
    fn remove_from(&self, displacement: &[Vector3<f32>]) -> Vec<Vector3<f32>> {
        let face_rows = DVector::<f64>::from_iterator(
            3 * FACE_VERTICES.end,
            displacement[FACE_VERTICES]
                .iter()
                .flat_map(|d| [d.x as f64, d.y as f64, d.z as f64]),
        );
        let explained = &self.whole_head * (&self.fit * face_rows);
        displacement
            .iter()
            .enumerate()
            .map(|(v, d)| {
                d - Vector3::new(
                    explained[3 * v] as f32,
                    explained[3 * v + 1] as f32,
                    explained[3 * v + 2] as f32,
                )
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn a_displacement_is_off_the_span_and_of_its_size() {
        let dir = super::super::face_model::face_model_dir(None);
        let model = FaceModel::load(&dir).expect("the face model");
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let displacement = off_span_displacement(&model, 0.0015, &mut rng);
        let face = &displacement[FACE_VERTICES];
        let rms = (face.iter().map(|d| d.norm_squared()).sum::<f32>() / face.len() as f32).sqrt();
        assert!((rms - 0.0015).abs() < 1e-6, "rms {rms}");
        // What the span explains of it is nothing: its fit by the basis
        // leaves it as it is.
        let span = SpanBasis::new(&model);
        let again = span.remove_from(&displacement);
        let change = face
            .iter()
            .zip(&again[FACE_VERTICES])
            .map(|(a, b)| (a - b).norm())
            .fold(0.0f32, f32::max);
        assert!(change < 1e-6, "the span still explains {change} m of it");
        // Not a uniform field: bumps, some millimetres at their peaks.
        let peak = face.iter().map(|d| d.norm()).fold(0.0f32, f32::max);
        assert!(peak > 2.0 * rms && peak < 0.02, "peak {peak}");
        assert!(
            displacement[SKIN_VERTICES.end..]
                .iter()
                .all(|d| d.norm() < 0.02)
        );
    }
}
