//! Weights of the reference-parity fixtures
//! (`../shared/fixtures/tofu-reference-parity/`), regenerated bit for bit
//! from the integer-hash recipe its `weights_manifest.json` describes: no
//! trained weights are needed to check that this port computes what the
//! reference computes.
//!
//! Per tensor `name` with constants a, b and the model's fixture seed:
//! `seed = FNV-1a-64(name) ^ fixture_seed`; element i (row-major):
//! SplitMix64-style mixing of `seed + (i+1)·0x9E3779B97F4A7C15` → z;
//! `u = (z >> 11)·2⁻⁵³`; value = f32(a + b·u) with b·u and the sum rounded to
//! f64 separately (no FMA).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

/// Why fixture weights cannot be generated.
#[derive(Debug, thiserror::Error)]
pub enum FixtureError {
    /// The manifest could not be read or parsed.
    #[error("{path}: {problem}")]
    Manifest {
        /// File path.
        path: String,
        /// What is wrong.
        problem: String,
    },
    /// Building a tensor failed.
    #[error("tensor `{name}`: {source}")]
    Tensor {
        /// State-dict key.
        name: String,
        /// candle's error.
        source: candle_core::Error,
    },
}

/// FNV-1a, 64 bit.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    crate::frame::content_hash(bytes)
}

/// The recipe's uniform sample of element `index` of a tensor with `seed`.
pub fn recipe_uniform(seed: u64, index: u64) -> f64 {
    let mut z = seed.wrapping_add((index + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 * 2f64.powi(-53)
}

/// Element `index` of a recipe tensor: f32(a + b·u), two f64 roundings.
pub fn recipe_value(seed: u64, index: u64, a: f64, b: f64) -> f32 {
    let product = b * recipe_uniform(seed, index);
    (a + product) as f32
}

/// Parses Python's `float.hex` format (`-0x1.9dc26dce39b45p-3`).
pub fn parse_hex_float(text: &str) -> Option<f64> {
    let (negative, rest) = match text.strip_prefix('-') {
        Some(rest) => (true, rest),
        None => (false, text.strip_prefix('+').unwrap_or(text)),
    };
    let rest = rest.strip_prefix("0x")?;
    let (mantissa, exponent) = rest.split_once('p')?;
    let exponent: i32 = exponent.parse().ok()?;
    let (whole, fraction) = mantissa.split_once('.').unwrap_or((mantissa, ""));
    let mut value = u64::from_str_radix(whole, 16).ok()? as f64;
    let mut scale = 1.0 / 16.0;
    for digit in fraction.chars() {
        value += digit.to_digit(16)? as f64 * scale;
        scale /= 16.0;
    }
    let value = value * 2f64.powi(exponent);
    Some(if negative { -value } else { value })
}

/// Every float32 tensor of one model of the fixture ("sparse" = global model,
/// "dense" = local model), by state-dict key.
pub fn fixture_weights(
    manifest: &Path,
    model: &str,
    device: &Device,
) -> Result<HashMap<String, Tensor>, FixtureError> {
    let origin = manifest.display().to_string();
    let problem = |problem: String| FixtureError::Manifest {
        path: origin.clone(),
        problem,
    };
    let text = std::fs::read_to_string(manifest).map_err(|e| problem(e.to_string()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| problem(e.to_string()))?;
    let entry = &json["models"][model];
    let fixture_seed = entry["fixture_seed"]
        .as_str()
        .and_then(|s| u64::from_str_radix(s.trim_start_matches("0x"), 16).ok())
        .ok_or_else(|| problem(format!("models.{model}.fixture_seed missing")))?;
    let tensors = entry["tensors"]
        .as_array()
        .ok_or_else(|| problem(format!("models.{model}.tensors missing")))?;
    let mut weights = HashMap::with_capacity(tensors.len());
    for tensor in tensors {
        let name = tensor["name"]
            .as_str()
            .ok_or_else(|| problem("a tensor without name".into()))?;
        if tensor["dtype"].as_str() != Some("float32") {
            continue; // num_batches_tracked counters
        }
        let field = |key: &str| problem(format!("tensor `{name}`: bad `{key}`"));
        let shape: Vec<usize> = tensor["shape"]
            .as_array()
            .ok_or_else(|| field("shape"))?
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<_>>()
            .ok_or_else(|| field("shape"))?;
        let a = tensor["a_hex"]
            .as_str()
            .and_then(parse_hex_float)
            .ok_or_else(|| field("a_hex"))?;
        let b = tensor["b_hex"]
            .as_str()
            .and_then(parse_hex_float)
            .ok_or_else(|| field("b_hex"))?;
        let seed = fnv1a64(name.as_bytes()) ^ fixture_seed;
        let count: usize = shape.iter().product();
        let values: Vec<f32> = (0..count as u64)
            .map(|i| recipe_value(seed, i, a, b))
            .collect();
        let tensor = Tensor::from_vec(values, shape, device)
            .and_then(|t| t.to_dtype(DType::F32))
            .map_err(|source| FixtureError::Tensor {
                name: name.to_string(),
                source,
            })?;
        weights.insert(name.to_string(), tensor);
    }
    Ok(weights)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fixture README's first test vector (global model, conv1).
    #[test]
    fn recipe_matches_the_published_test_vector() {
        let name = "feature_net.model.resnet34_32s.conv1.weight";
        assert_eq!(fnv1a64(name.as_bytes()), 0x959F_A4F8_71C4_C9CA);
        let seed = fnv1a64(name.as_bytes()) ^ 0x7A3F_00D5_EED0_A001;
        assert_eq!(seed, 0xEFA0_A42D_9F14_69CB);
        let a = parse_hex_float("-0x1.9dc26dce39b45p-3").unwrap();
        let b = parse_hex_float("0x1.9dc26dce39b45p-2").unwrap();
        assert_eq!(a, -0.202031);
        assert_eq!(b, 0.404062);
        assert_eq!(recipe_uniform(seed, 0), 0.3656315231560572);
        let bits: Vec<u32> = (0..5)
            .map(|i| recipe_value(seed, i, a, b).to_bits())
            .collect();
        assert_eq!(
            bits,
            vec![0xBD5E628B, 0x3DF07FA9, 0x3E1AB360, 0xBDFD91C3, 0x3D7B8D37]
        );
    }
}
