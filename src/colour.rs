//! sRGB transfer: images are 8-bit sRGB, shading and texture arithmetic are
//! linear.

/// Linear [0, 1] → 8-bit sRGB (clamped, rounded).
pub fn srgb_u8(linear: f32) -> u8 {
    let l = linear.clamp(0.0, 1.0);
    let s = if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// 8-bit sRGB → linear [0, 1].
pub fn linear_from_srgb(value: u8) -> f32 {
    LINEAR.get_or_init(|| {
        std::array::from_fn(|i| {
            let s = i as f32 / 255.0;
            if s <= 0.040_45 {
                s / 12.92
            } else {
                ((s + 0.055) / 1.055).powf(2.4)
            }
        })
    })[value as usize]
}

static LINEAR: std::sync::OnceLock<[f32; 256]> = std::sync::OnceLock::new();

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_round_trips_every_code() {
        for code in 0..=255u8 {
            assert_eq!(srgb_u8(linear_from_srgb(code)), code);
        }
        assert_eq!(srgb_u8(0.25), 137);
    }
}
