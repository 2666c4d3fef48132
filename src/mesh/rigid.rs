//! Rigid poses of point sets: the least-squares rotation and translation
//! between two corresponding point sets (Kabsch), shared by the shape priors
//! (pose before shape) and the temporal filters (head motion apart from the
//! deformation).

use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};

/// A rigid pose: `world = rotation · head + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation.
    pub rotation: UnitQuaternion<f32>,
    /// Translation, metres.
    pub translation: Vector3<f32>,
}

impl Pose {
    /// A head-frame point in the world.
    pub fn apply(&self, p: &Point3<f32>) -> Point3<f32> {
        self.rotation * p + self.translation
    }

    /// A world point in the head frame.
    pub fn inverse_apply(&self, p: &Point3<f32>) -> Point3<f32> {
        self.rotation.inverse() * (p - self.translation)
    }
}

/// The least-squares rigid pose taking `from` onto `to` (Kabsch).
pub fn rigid_pose(from: &[Point3<f32>], to: &[Point3<f32>]) -> Pose {
    let n = from.len().max(1) as f32;
    let centre = |points: &[Point3<f32>]| {
        points
            .iter()
            .fold(Vector3::zeros(), |sum, p| sum + p.coords)
            / n
    };
    let (cf, ct) = (centre(from), centre(to));
    let covariance: Matrix3<f32> = from
        .iter()
        .zip(to)
        .map(|(a, b)| (b.coords - ct) * (a.coords - cf).transpose())
        .sum();
    let svd = covariance.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Pose {
            rotation: UnitQuaternion::identity(),
            translation: ct - cf,
        };
    };
    let d = (u * v_t).determinant().signum();
    let rotation = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
    let rotation =
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation));
    Pose {
        rotation,
        translation: ct - rotation * cf,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small irregular point cloud, metres.
    pub(crate) fn cloud() -> Vec<Point3<f32>> {
        (0..20)
            .map(|i| {
                let f = i as f32;
                Point3::new((f * 0.37).sin() * 0.1, (f * 0.91).cos() * 0.08, f * 0.004)
            })
            .collect()
    }

    #[test]
    fn kabsch_recovers_a_rigid_motion() {
        let from = cloud();
        let truth = Pose {
            rotation: UnitQuaternion::from_euler_angles(0.2, -0.4, 0.1),
            translation: Vector3::new(0.01, -0.02, 0.5),
        };
        let to: Vec<_> = from.iter().map(|p| truth.apply(p)).collect();
        let pose = rigid_pose(&from, &to);
        assert!(pose.rotation.angle_to(&truth.rotation) < 1e-4);
        assert!((pose.translation - truth.translation).norm() < 1e-5);
    }
}
