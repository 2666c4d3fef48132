//! The capture volume: the oriented box where the head is expected.

use nalgebra::{Isometry3, Point3, Vector3};

/// An oriented box in the world, metres. Its own frame has its origin at the
/// box centre and its axes along the box edges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureVolume {
    /// Volume frame → world, metres.
    pub world_from_volume: Isometry3<f64>,
    /// Edge lengths along the volume's x, y, z axes, metres.
    pub size_m: Vector3<f64>,
}

impl CaptureVolume {
    /// Centre of the box in the world, metres.
    pub fn centre_in_world(&self) -> Point3<f64> {
        self.world_from_volume * Point3::origin()
    }

    /// The eight corners in the world, metres.
    pub fn corners_in_world(&self) -> [Point3<f64>; 8] {
        let half = self.size_m / 2.0;
        std::array::from_fn(|i| {
            let sign = |bit: usize| if i & (1 << bit) == 0 { -1.0 } else { 1.0 };
            let corner_in_volume =
                Point3::new(sign(0) * half.x, sign(1) * half.y, sign(2) * half.z);
            self.world_from_volume * corner_in_volume
        })
    }

    /// Whether a world point lies inside the box.
    pub fn contains(&self, point_in_world: &Point3<f64>) -> bool {
        let point_in_volume = self
            .world_from_volume
            .inverse_transform_point(point_in_world);
        let half: Vector3<f64> = self.size_m / 2.0;
        (0..3).all(|axis| point_in_volume[axis].abs() <= half[axis])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn corners_span_the_box() {
        let volume = CaptureVolume {
            world_from_volume: Isometry3::from_parts(
                Translation3::new(1.0, 2.0, 3.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
            ),
            size_m: Vector3::new(0.2, 0.4, 0.6),
        };
        let corners = volume.corners_in_world();
        let min_x = corners.iter().map(|c| c.x).fold(f64::INFINITY, f64::min);
        let max_x = corners
            .iter()
            .map(|c| c.x)
            .fold(f64::NEG_INFINITY, f64::max);
        // Rotated 90° about z: the 0.4 m edge now lies along world x.
        approx::assert_abs_diff_eq!(max_x - min_x, 0.4, epsilon = 1e-12);
        assert!(corners.iter().all(|c| volume.contains(&Point3::from(
            c.coords * (1.0 - 1e-9) + volume.centre_in_world().coords * 1e-9
        ))));
        assert!(!volume.contains(&Point3::new(1.0, 2.0, 3.4)));
    }
}
