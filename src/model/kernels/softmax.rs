//! The soft-argmax's exponentials over channels-last rows: per channel,
//! Σ e, Σ e·x, Σ e·y, Σ e·z with e = exp(value − channel maximum), in loops
//! the compiler vectorises (a polynomial exponential instead of libm's
//! scalar call; 8 lanes where AVX2 is there, 4 otherwise).

/// Per-channel sums of one batch item, summed row by row in f32 and
/// gathered in f64 (a row is at most a few dozen voxels).
#[derive(Debug, Clone)]
pub struct ChannelSums {
    /// Σ e, Σ e·x, Σ e·y, Σ e·z: four planes of one value per channel.
    pub totals: [Vec<f64>; 4],
    /// The row being summed, f32.
    row: [Vec<f32>; 4],
}

impl ChannelSums {
    /// Zero sums of `channels` channels.
    pub fn new(channels: usize) -> ChannelSums {
        ChannelSums {
            totals: std::array::from_fn(|_| vec![0.0; channels]),
            row: std::array::from_fn(|_| vec![0.0; channels]),
        }
    }

    /// Adds one row: `values` channels-last (voxel-major, `max.len()`
    /// channels per voxel), voxel `x` at `positions[x]`.
    pub fn add_row(&mut self, values: &[f32], positions: &[[f32; 3]], max: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, which is all the function enables.
            unsafe { self.add_row_avx2(values, positions, max) };
            return;
        }
        self.add_row_portable(values, positions, max);
    }

    /// Adds another batch of sums (a parallel fold's reduction).
    pub fn merged(mut self, other: &ChannelSums) -> ChannelSums {
        for (mine, theirs) in self.totals.iter_mut().zip(&other.totals) {
            for (a, b) in mine.iter_mut().zip(theirs) {
                *a += b;
            }
        }
        self
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn add_row_avx2(&mut self, values: &[f32], positions: &[[f32; 3]], max: &[f32]) {
        self.add_row_portable(values, positions, max);
    }

    #[inline(always)]
    fn add_row_portable(&mut self, values: &[f32], positions: &[[f32; 3]], max: &[f32]) {
        let c = max.len();
        let [s, sx, sy, sz] = &mut self.row;
        for plane in [&mut *s, &mut *sx, &mut *sy, &mut *sz] {
            plane.fill(0.0);
        }
        for (voxel, &[px, py, pz]) in values.chunks_exact(c).zip(positions) {
            let lanes = voxel.iter().zip(max).zip(s.iter_mut()).zip(sx.iter_mut());
            for ((((&v, &m), s), sx), (sy, sz)) in lanes.zip(sy.iter_mut().zip(sz.iter_mut())) {
                let e = exp_nonpositive(v - m);
                *s += e;
                *sx += e * px;
                *sy += e * py;
                *sz += e * pz;
            }
        }
        for (total, row) in self.totals.iter_mut().zip(&self.row) {
            for (t, &r) in total.iter_mut().zip(row) {
                *t += f64::from(r);
            }
        }
    }
}

/// eˣ for x ≤ 0 (a value minus its channel's maximum), within 2 ulp of
/// libm; below −87 (e⁻⁸⁷ ≈ 1.6·10⁻³⁸, nothing beside the maximum's 1)
/// it is read as −87. Cephes' expf: x = n·ln 2 + r, |r| ≤ ln 2 / 2, a
/// degree-5 polynomial in r, 2ⁿ built in the exponent bits. Branch-free
/// and integer-conversion-free, so that it vectorises.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    /// 1.5·2²³: adding it rounds to an integer held in the low mantissa bits.
    const ROUNDING: f32 = 12_582_912.0;
    const LN2_HIGH: f32 = 0.693_359_4;
    const LN2_LOW: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 0.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUNDING;
    let n = shifted - ROUNDING;
    let r = x - n * LN2_HIGH - n * LN2_LOW;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let mantissa = p * r * r + r + 1.0;
    // n (−126 … 0) as an integer, from the rounding's low bits.
    let exponent = shifted.to_bits().wrapping_sub(ROUNDING.to_bits());
    mantissa * f32::from_bits(exponent.wrapping_add(127) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exponential_is_within_two_ulp_of_libm() {
        let mut worst = 0f64;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let exact = f64::from(x).exp();
            let relative = (f64::from(exp_nonpositive(x)) - exact).abs() / exact;
            worst = worst.max(relative);
        }
        assert!(worst < 2.5e-7, "worst relative error {worst:e}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1e6) < 1e-37, "far below: read as e⁻⁸⁷");
        assert!(exp_nonpositive(f32::NEG_INFINITY) < 1e-37);
    }

    #[test]
    fn row_sums_are_the_plain_sums() {
        let (c, voxels) = (5, 7);
        let values: Vec<f32> = (0..c * voxels)
            .map(|i| ((i * 37 % 11) as f32) * -0.7)
            .collect();
        let positions: Vec<[f32; 3]> = (0..voxels)
            .map(|x| [x as f32, 2.0 * x as f32, -(x as f32)])
            .collect();
        let max = vec![0.0; c];
        let mut sums = ChannelSums::new(c);
        sums.add_row(&values, &positions, &max);
        sums.add_row(&values, &positions, &max);
        for channel in 0..c {
            let e = |x: usize| f64::from(values[x * c + channel]).exp();
            let plain: f64 = (0..voxels).map(e).sum();
            let along_x: f64 = (0..voxels).map(|x| e(x) * x as f64).sum();
            assert!((sums.totals[0][channel] - 2.0 * plain).abs() < 1e-5 * plain);
            assert!((sums.totals[1][channel] - 2.0 * along_x).abs() < 1e-5 * along_x.max(1.0));
        }
    }
}
