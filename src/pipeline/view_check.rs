//! Views checked before they are trusted: an image that decodes can still be
//! useless (a camera capped or blinded, a stuck sensor, a lens out of focus)
//! and a single such view pulls the whole mesh off. Each check names the
//! problem; the prepare stage leaves such a view out of its set.

use std::sync::Mutex;

/// A view's level, contrast, clipping and sharpness, from every second
/// pixel of every second row (luma, 0–255).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewStats {
    /// Mean luma.
    pub mean: f32,
    /// Standard deviation of luma.
    pub spread: f32,
    /// Share of pixels at or above 250.
    pub saturated: f32,
    /// Mean absolute Laplacian of luma (one sample apart): detail.
    pub sharpness: f32,
}

/// Darker than this mean luma is a black image.
const BLACK_MEAN: f32 = 3.0;
/// Less luma spread than this is a uniform image (a cap, a fill).
const UNIFORM_SPREAD: f32 = 2.0;
/// More than this share of clipped pixels is a blinded camera.
const SATURATED_SHARE: f32 = 0.6;
/// Less than this share of the other views' median sharpness is out of focus.
const FOCUS_SHARE: f32 = 0.15;

impl ViewStats {
    /// The statistics of `image`.
    pub fn of(image: &image::RgbImage) -> ViewStats {
        let (width, height) = image.dimensions();
        let luma = |x: u32, y: u32| {
            let p = image.get_pixel(x, y).0;
            0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32
        };
        let (mut n, mut sum, mut sum2, mut clipped, mut laplacian, mut m) =
            (0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
        for y in (0..height).step_by(2) {
            for x in (0..width).step_by(2) {
                let l = luma(x, y);
                n += 1.0;
                sum += l as f64;
                sum2 += (l as f64) * (l as f64);
                if l >= 250.0 {
                    clipped += 1.0;
                }
                if x >= 2 && y >= 2 && x + 2 < width && y + 2 < height {
                    let around = luma(x - 2, y) + luma(x + 2, y) + luma(x, y - 2) + luma(x, y + 2);
                    laplacian += (around - 4.0 * l).abs() as f64;
                    m += 1.0;
                }
            }
        }
        let n = n.max(1.0);
        let mean = sum / n;
        ViewStats {
            mean: mean as f32,
            spread: (sum2 / n - mean * mean).max(0.0).sqrt() as f32,
            saturated: (clipped / n) as f32,
            sharpness: (laplacian / m.max(1.0)) as f32,
        }
    }

    /// What is wrong with the view on its own, if anything.
    pub fn own_problem(&self) -> Option<String> {
        if self.mean < BLACK_MEAN {
            return Some(format!(
                "image is black (mean level {:.1} of 255)",
                self.mean
            ));
        }
        if self.saturated > SATURATED_SHARE {
            return Some(format!(
                "image is saturated ({:.0} % of pixels at full scale)",
                100.0 * self.saturated
            ));
        }
        if self.spread < UNIFORM_SPREAD {
            return Some(format!(
                "image is uniform (level {:.0} ± {:.1})",
                self.mean, self.spread
            ));
        }
        None
    }
}

/// The views (indices into `stats`) far less sharp than the median of the
/// others, with the reason; needs at least three views to compare.
pub fn out_of_focus(stats: &[ViewStats]) -> Vec<(usize, String)> {
    if stats.len() < 3 {
        return Vec::new();
    }
    (0..stats.len())
        .filter_map(|i| {
            let mut others: Vec<f32> = stats
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .map(|(_, s)| s.sharpness)
                .collect();
            others.sort_by(f32::total_cmp);
            let median = others[others.len() / 2];
            let share = stats[i].sharpness / median.max(1e-6);
            (median > 0.0 && share < FOCUS_SHARE).then(|| {
                (
                    i,
                    format!(
                        "image is out of focus (detail {:.0} % of the other views' median)",
                        100.0 * share
                    ),
                )
            })
        })
        .collect()
}

/// Per camera, the last frame's bytes (hash) and frame set: a camera that
/// sends the same bytes in consecutive frame sets is frozen (sensor noise
/// alone makes every real frame differ). Sets further apart are not
/// compared: a live run that skips sets may meet a looping test source's
/// frame again.
#[derive(Debug, Default)]
pub struct FrozenWatch {
    last: Mutex<Vec<Option<(u64, u64)>>>,
}

impl FrozenWatch {
    /// Records `camera`'s frame of set `set` with content hash `hash`; the
    /// problem when it repeats the camera's previous frame.
    pub fn check(&self, camera: usize, hash: u64, set: u64) -> Option<String> {
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        if last.len() <= camera {
            last.resize(camera + 1, None);
        }
        let previous = last[camera].replace((hash, set));
        match previous {
            Some((h, s)) if h == hash && s + 1 == set => Some(format!(
                "image is the same as in frame set {s} (camera frozen)"
            )),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn textured(gain: f32, offset: f32, blur: bool) -> image::RgbImage {
        image::RgbImage::from_fn(128, 96, |x, y| {
            let v = if blur {
                0.5 + 0.25 * (x as f32 / 20.0).sin() * (y as f32 / 20.0).cos()
            } else {
                (((x * 7 + y * 13) % 17) as f32 / 17.0 + ((x / 16 + y / 16) % 2) as f32) * 0.5
            };
            let l = (offset + gain * v * 255.0).clamp(0.0, 255.0) as u8;
            image::Rgb([l, l, l])
        })
    }

    #[test]
    fn black_saturated_and_uniform_views_are_named() {
        let good = ViewStats::of(&textured(1.0, 0.0, false));
        assert_eq!(good.own_problem(), None, "{good:?}");
        let black = ViewStats::of(&image::RgbImage::new(64, 48));
        assert!(black.own_problem().unwrap().contains("black"));
        let blinded = ViewStats::of(&textured(0.2, 250.0, false));
        assert!(blinded.own_problem().unwrap().contains("saturated"));
        let grey = ViewStats::of(&image::RgbImage::from_pixel(64, 48, image::Rgb([128; 3])));
        assert!(grey.own_problem().unwrap().contains("uniform"));
    }

    #[test]
    fn a_view_far_blurrier_than_the_others_is_out_of_focus() {
        let mut stats: Vec<ViewStats> = (0..5)
            .map(|i| ViewStats::of(&textured(0.8 + 0.1 * i as f32, 0.0, false)))
            .collect();
        assert!(out_of_focus(&stats).is_empty());
        stats.push(ViewStats::of(&textured(1.0, 0.0, true)));
        let blurred = out_of_focus(&stats);
        assert_eq!(blurred.len(), 1);
        assert_eq!(blurred[0].0, 5);
        assert!(blurred[0].1.contains("out of focus"));
    }

    #[test]
    fn a_camera_repeating_its_frame_is_frozen() {
        let watch = FrozenWatch::default();
        assert_eq!(watch.check(2, 7, 0), None);
        assert_eq!(watch.check(2, 8, 1), None);
        assert!(watch.check(2, 8, 2).unwrap().contains("frame set 1"));
        assert_eq!(watch.check(1, 8, 2), None, "another camera");
        assert_eq!(watch.check(1, 8, 9), None, "sets apart");
    }
}
