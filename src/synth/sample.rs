//! Seeded sampling of subjects (identities) and expressions.
//!
//! Expressions are sparse, plausible blendshape combinations drawn from
//! archetypes, extremes included (jaw wide open, asymmetric jaw, cheek puff,
//! eyes shut), plus a few random low-weight extras.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use super::face_model::{EXPRESSION_COUNT, FaceModel, IDENTITY_COUNT};

/// Identity coefficients: independent standard normals (the model's modes are
/// scaled by their standard deviation), clamped to ±3σ to stay human.
pub fn sample_identity(rng: &mut impl Rng) -> Vec<f32> {
    (0..IDENTITY_COUNT)
        .map(|_| {
            let a: f32 = StandardNormal.sample(rng);
            a.clamp(-3.0, 3.0)
        })
        .collect()
}

/// Archetypes: (blendshape, lower weight, upper weight) sets.
const ARCHETYPES: &[&[(&str, f32, f32)]] = &[
    &[],
    &[
        ("mouthSmile_L", 0.5, 1.0),
        ("mouthSmile_R", 0.5, 1.0),
        ("cheekSquint_L", 0.2, 0.6),
        ("cheekSquint_R", 0.2, 0.6),
    ],
    &[
        ("jawOpen", 0.8, 1.0),
        ("mouthStretch_L", 0.0, 0.5),
        ("mouthStretch_R", 0.0, 0.5),
    ],
    &[
        ("jawOpen", 0.4, 0.8),
        ("jawLeft", 0.5, 1.0),
        ("mouthLeft", 0.2, 0.6),
    ],
    &[
        ("jawOpen", 0.4, 0.8),
        ("jawRight", 0.5, 1.0),
        ("mouthRight", 0.2, 0.6),
    ],
    &[
        ("cheekPuff_L", 0.7, 1.0),
        ("cheekPuff_R", 0.7, 1.0),
        ("mouthClose", 0.2, 0.5),
    ],
    &[("eyeBlink_L", 0.9, 1.0), ("eyeBlink_R", 0.9, 1.0)],
    &[("eyeBlink_L", 0.8, 1.0), ("mouthSmile_L", 0.3, 0.8)],
    &[
        ("browInnerUp_L", 0.5, 1.0),
        ("browInnerUp_R", 0.5, 1.0),
        ("eyeWide_L", 0.4, 1.0),
        ("eyeWide_R", 0.4, 1.0),
        ("jawOpen", 0.2, 0.5),
    ],
    &[
        ("browDown_L", 0.5, 1.0),
        ("browDown_R", 0.5, 1.0),
        ("mouthFrown_L", 0.4, 0.9),
        ("mouthFrown_R", 0.4, 0.9),
        ("noseSneer_L", 0.2, 0.7),
        ("noseSneer_R", 0.2, 0.7),
    ],
    &[("mouthFunnel", 0.5, 1.0), ("mouthPucker", 0.3, 0.8)],
    &[
        ("mouthRollLower", 0.4, 0.9),
        ("mouthRollUpper", 0.4, 0.9),
        ("mouthPress_L", 0.3, 0.7),
        ("mouthPress_R", 0.3, 0.7),
    ],
    &[("jawForward", 0.5, 1.0), ("mouthShrugLower", 0.3, 0.8)],
];

/// Every blendshape name the archetypes use.
pub fn archetype_blendshapes() -> impl Iterator<Item = &'static str> {
    ARCHETYPES
        .iter()
        .flat_map(|a| a.iter().map(|&(name, _, _)| name))
}

/// A sparse expression weight vector for the model.
pub fn sample_expression(model: &FaceModel, rng: &mut impl Rng) -> Vec<f32> {
    let mut weights = vec![0.0f32; EXPRESSION_COUNT];
    let archetype = ARCHETYPES[rng.random_range(0..ARCHETYPES.len())];
    for &(name, low, high) in archetype {
        if let Some(i) = model.expression_index(name) {
            weights[i] = rng.random_range(low..=high);
        }
    }
    // A few extra shapes at low weight, for variety between archetypes.
    for _ in 0..rng.random_range(0..4) {
        let i = rng.random_range(0..EXPRESSION_COUNT);
        weights[i] = (weights[i] + rng.random_range(0.0..0.35)).min(1.0);
    }
    weights
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn identity_sampling_is_seeded() {
        let a = sample_identity(&mut rand_chacha::ChaCha8Rng::seed_from_u64(5));
        let b = sample_identity(&mut rand_chacha::ChaCha8Rng::seed_from_u64(5));
        assert_eq!(a, b);
        assert_eq!(a.len(), IDENTITY_COUNT);
        assert!(a.iter().all(|v| v.abs() <= 3.0));
    }
}
