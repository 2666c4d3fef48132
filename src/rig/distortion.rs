//! OpenCV lens distortion models on the normalised image plane (z = 1).

use nalgebra::{Matrix2, Vector2};

/// Lens distortion, with OpenCV's coefficient order and meaning.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Distortion {
    /// Ideal pinhole.
    #[default]
    None,
    /// OpenCV 5-parameter model (ROS `plumb_bob`): coefficients k1, k2, p1, p2, k3.
    PlumbBob {
        /// Radial r².
        k1: f64,
        /// Radial r⁴.
        k2: f64,
        /// Tangential.
        p1: f64,
        /// Tangential.
        p2: f64,
        /// Radial r⁶.
        k3: f64,
    },
    /// OpenCV 8-parameter model (ROS `rational_polynomial`): k1, k2, p1, p2,
    /// k3, k4, k5, k6 with radial factor (1 + k1r² + k2r⁴ + k3r⁶)/(1 + k4r² + k5r⁴ + k6r⁶).
    RationalPolynomial {
        /// Numerator r².
        k1: f64,
        /// Numerator r⁴.
        k2: f64,
        /// Tangential.
        p1: f64,
        /// Tangential.
        p2: f64,
        /// Numerator r⁶.
        k3: f64,
        /// Denominator r².
        k4: f64,
        /// Denominator r⁴.
        k5: f64,
        /// Denominator r⁶.
        k6: f64,
    },
}

/// Why a distortion description is not usable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DistortionError {
    /// The model name is not one of `none`, `plumb_bob`, `rational_polynomial`.
    #[error("unknown distortion model `{0}` (expected none, plumb_bob or rational_polynomial)")]
    UnknownModel(String),
    /// More coefficients than the model has.
    #[error("model `{model}` takes at most {max} coefficients, got {got}")]
    TooManyCoefficients {
        /// Model name.
        model: &'static str,
        /// Coefficients the model has.
        max: usize,
        /// Coefficients given.
        got: usize,
    },
}

impl Distortion {
    /// Builds a model from its name and OpenCV-ordered coefficients. Trailing
    /// coefficients may be omitted (zero), as OpenCV allows; extra ones are an
    /// error, as is an unknown name.
    pub fn from_coefficients(model: &str, coefficients: &[f64]) -> Result<Self, DistortionError> {
        let (model, max) = match model {
            "none" => ("none", 0),
            "plumb_bob" => ("plumb_bob", 5),
            "rational_polynomial" => ("rational_polynomial", 8),
            other => return Err(DistortionError::UnknownModel(other.to_string())),
        };
        if coefficients.len() > max {
            return Err(DistortionError::TooManyCoefficients {
                model,
                max,
                got: coefficients.len(),
            });
        }
        let c = |i: usize| coefficients.get(i).copied().unwrap_or(0.0);
        Ok(match model {
            "none" => Distortion::None,
            "plumb_bob" => Distortion::PlumbBob {
                k1: c(0),
                k2: c(1),
                p1: c(2),
                p2: c(3),
                k3: c(4),
            },
            _ => Distortion::RationalPolynomial {
                k1: c(0),
                k2: c(1),
                p1: c(2),
                p2: c(3),
                k3: c(4),
                k4: c(5),
                k5: c(6),
                k6: c(7),
            },
        })
    }

    /// The model name (`none`, `plumb_bob`, `rational_polynomial`).
    pub fn model_name(&self) -> &'static str {
        match self {
            Distortion::None => "none",
            Distortion::PlumbBob { .. } => "plumb_bob",
            Distortion::RationalPolynomial { .. } => "rational_polynomial",
        }
    }

    /// Coefficients in OpenCV order.
    pub fn coefficients(&self) -> Vec<f64> {
        match *self {
            Distortion::None => vec![],
            Distortion::PlumbBob { k1, k2, p1, p2, k3 } => vec![k1, k2, p1, p2, k3],
            Distortion::RationalPolynomial {
                k1,
                k2,
                p1,
                p2,
                k3,
                k4,
                k5,
                k6,
            } => vec![k1, k2, p1, p2, k3, k4, k5, k6],
        }
    }

    /// Distorted normalised point of an ideal normalised point.
    pub fn distort(&self, point: Vector2<f64>) -> Vector2<f64> {
        self.distort_with_jacobian(point).0
    }

    /// Distorted point and the Jacobian d(distorted)/d(point).
    pub fn distort_with_jacobian(&self, point: Vector2<f64>) -> (Vector2<f64>, Matrix2<f64>) {
        let (k1, k2, p1, p2, k3, k4, k5, k6) = match *self {
            Distortion::None => return (point, Matrix2::identity()),
            Distortion::PlumbBob { k1, k2, p1, p2, k3 } => (k1, k2, p1, p2, k3, 0.0, 0.0, 0.0),
            Distortion::RationalPolynomial {
                k1,
                k2,
                p1,
                p2,
                k3,
                k4,
                k5,
                k6,
            } => (k1, k2, p1, p2, k3, k4, k5, k6),
        };
        let (x, y) = (point.x, point.y);
        let r2 = x * x + y * y;
        let r4 = r2 * r2;
        let numerator = 1.0 + k1 * r2 + k2 * r4 + k3 * r4 * r2;
        let denominator = 1.0 + k4 * r2 + k5 * r4 + k6 * r4 * r2;
        let radial = numerator / denominator;
        // d(radial)/d(r²) by the quotient rule.
        let d_numerator = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4;
        let d_denominator = k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4;
        let d_radial =
            (d_numerator * denominator - numerator * d_denominator) / (denominator * denominator);
        let distorted = Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        );
        let jacobian = Matrix2::new(
            radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x,
            2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y,
            2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x,
        );
        (distorted, jacobian)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobian_matches_finite_differences() {
        let model = Distortion::RationalPolynomial {
            k1: 0.5,
            k2: -0.1,
            p1: 0.003,
            p2: -0.002,
            k3: 0.05,
            k4: 0.4,
            k5: 0.02,
            k6: -0.01,
        };
        let point = Vector2::new(0.31, -0.27);
        let (_, jacobian) = model.distort_with_jacobian(point);
        let h = 1e-7;
        for axis in 0..2 {
            let mut step = Vector2::zeros();
            step[axis] = h;
            let numeric = (model.distort(point + step) - model.distort(point - step)) / (2.0 * h);
            approx::assert_abs_diff_eq!(
                jacobian.column(axis).into_owned(),
                numeric,
                epsilon = 1e-7
            );
        }
    }

    #[test]
    fn coefficients_round_trip_and_pad() {
        let model = Distortion::from_coefficients("plumb_bob", &[0.1, 0.2]).unwrap();
        assert_eq!(model.coefficients(), vec![0.1, 0.2, 0.0, 0.0, 0.0]);
        assert_eq!(model.model_name(), "plumb_bob");
        let err = Distortion::from_coefficients("plumb_bob", &[0.0; 6]).unwrap_err();
        assert!(err.to_string().contains("at most 5"), "{err}");
        let err = Distortion::from_coefficients("fisheye", &[]).unwrap_err();
        assert!(
            err.to_string()
                .contains("unknown distortion model `fisheye`"),
            "{err}"
        );
    }
}
