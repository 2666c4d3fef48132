//! Views checked before they are trusted: an image that decodes can still be
//! useless (a camera capped or blinded, a stuck sensor, a lens out of focus,
//! a JPEG whose damaged entropy data decodes into shifted, recoloured
//! blocks) and a single such view pulls the whole mesh off. Each check names
//! the problem; the prepare stage leaves a view that fails on its own out of
//! its set, and the reconstruct stage one that disagrees with the others on
//! the reconstructed surface.

use std::sync::Mutex;

use nalgebra::Point3;

use crate::mesh::vertex_normals;
use crate::model::view_image::ViewImage;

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
                tracing::debug!(view = i, share, "out of focus");
                (
                    i,
                    format!(
                        "image is out of focus (under {:.0} % of the other views' median detail)",
                        100.0 * FOCUS_SHARE
                    ),
                )
            })
        })
        .collect()
}

/// A view is compared at a vertex that it faces by at least this cosine
/// (60°): at grazing angles a pixel spans too much skin to compare.
const AGREEMENT_FACING: f32 = 0.5;
/// A view disagrees at a vertex where its colour (its gain removed) is this
/// far from the other views' median colour there, relative to that colour.
const COLOUR_TOLERANCE: f32 = 0.25;
/// A view disagreeing over more than this share of the surface it sees…
const DISAGREEING_SHARE: f32 = 0.06;
/// …and over more than this many times the other views' median share is
/// left out.
const DISAGREEING_RATIO: f32 = 3.0;
/// Views a set needs before one can be told to disagree with the rest.
const AGREEMENT_MIN_VIEWS: usize = 4;
/// Vertices a view must be compared at for its share to mean anything.
const AGREEMENT_MIN_VERTICES: usize = 200;

/// How each view of a set agrees with the others on a reconstructed
/// surface: per view, the share of the vertices it faces where its colour
/// is off the other views' (`None` where it faces too few vertices shared
/// with two others).
#[derive(Debug, Clone, PartialEq)]
pub struct ViewAgreement {
    /// Per view, the share of its compared vertices where it disagrees.
    pub disagreeing_share: Vec<Option<f32>>,
}

impl ViewAgreement {
    /// The agreement of `views` on the surface `points` (mesh `faces`),
    /// model world units. Each view's per-channel gain is estimated first
    /// (cameras differ in exposure and white balance), so what remains is a
    /// view seeing something else than the others where the surface is:
    /// damaged pixels, a moved camera, a wrong calibration.
    pub fn of(views: &[ViewImage], points: &[Point3<f32>], faces: &[[u32; 3]]) -> ViewAgreement {
        let normals = vertex_normals(points, faces);
        let colours: Vec<Vec<Option<[f32; 3]>>> = views
            .iter()
            .map(|view| {
                points
                    .iter()
                    .zip(&normals)
                    .map(|(p, n)| {
                        view.faces(p, n, AGREEMENT_FACING)
                            .then(|| view.colour(p))
                            .flatten()
                    })
                    .collect()
            })
            .collect();
        let gains = view_gains(&colours);
        let disagreeing_share = (0..views.len())
            .map(|v| disagreeing_share(v, &colours, &gains))
            .collect();
        ViewAgreement { disagreeing_share }
    }

    /// The views (indices) that disagree with the others, with the reason;
    /// none with fewer than [`AGREEMENT_MIN_VIEWS`] views to compare.
    pub fn disagreeing(&self) -> Vec<(usize, String)> {
        let shares = &self.disagreeing_share;
        if shares.iter().flatten().count() < AGREEMENT_MIN_VIEWS {
            return Vec::new();
        }
        shares
            .iter()
            .enumerate()
            .filter_map(|(v, share)| {
                let share = (*share)?;
                let mut others: Vec<f32> = shares
                    .iter()
                    .enumerate()
                    .filter(|&(u, _)| u != v)
                    .filter_map(|(_, s)| *s)
                    .collect();
                let typical = median(&mut others);
                (share > DISAGREEING_SHARE && share > DISAGREEING_RATIO * typical).then(|| {
                    tracing::debug!(view = v, share, typical, "view disagrees");
                    (v, disagreeing_reason())
                })
            })
            .collect()
    }

    /// The view that disagrees most, with the reason. One damaged view bends
    /// the surface it was reconstructed on, so a good neighbour can disagree
    /// with that surface too: only the worst is sure to be wrong.
    pub fn most_disagreeing(&self) -> Option<(usize, String)> {
        let share = |v: usize| self.disagreeing_share[v].unwrap_or(0.0);
        self.disagreeing()
            .into_iter()
            .max_by(|(a, _), (b, _)| share(*a).total_cmp(&share(*b)))
    }
}

/// Why a disagreeing view is left out: the rule, not the set's figures, so
/// that a camera has one reason in the summaries.
fn disagreeing_reason() -> String {
    format!(
        "image disagrees with the other views on the reconstructed surface (colour over \
         {:.0} % off theirs on over {:.0} % of the skin it sees, {DISAGREEING_RATIO} times \
         their median share)",
        100.0 * COLOUR_TOLERANCE,
        100.0 * DISAGREEING_SHARE
    )
}

/// The share of the vertices view `v` is compared at where its colour
/// (`colours` per view and vertex, `gains` removed) is off the median of
/// the other views seeing it; `None` under [`AGREEMENT_MIN_VERTICES`].
fn disagreeing_share(
    v: usize,
    colours: &[Vec<Option<[f32; 3]>>],
    gains: &[[f32; 3]],
) -> Option<f32> {
    let mut scratch = Vec::with_capacity(colours.len());
    let (mut compared, mut off) = (0usize, 0usize);
    for (i, own) in colours[v].iter().enumerate() {
        let Some(own) = own else { continue };
        let mut consensus = [0f32; 3];
        for (c, value) in consensus.iter_mut().enumerate() {
            scratch.clear();
            scratch.extend(
                (0..colours.len())
                    .filter(|&u| u != v)
                    .filter_map(|u| colours[u][i].map(|colour| colour[c] / gains[u][c])),
            );
            *value = median(&mut scratch);
        }
        if scratch.len() < 2 {
            continue;
        }
        compared += 1;
        let difference: f32 = (0..3)
            .map(|c| (own[c] / gains[v][c] - consensus[c]).abs())
            .sum();
        if difference > COLOUR_TOLERANCE * consensus.iter().sum::<f32>().max(0.05) {
            off += 1;
        }
    }
    (compared >= AGREEMENT_MIN_VERTICES).then(|| off as f32 / compared as f32)
}

/// Per view and channel, its gain against the median of all views at the
/// vertices three or more views see (1 where it cannot be told).
fn view_gains(colours: &[Vec<Option<[f32; 3]>>]) -> Vec<[f32; 3]> {
    let vertices = colours.first().map_or(0, Vec::len);
    let mut ratios: Vec<[Vec<f32>; 3]> = vec![Default::default(); colours.len()];
    let mut scratch = Vec::with_capacity(colours.len());
    for i in 0..vertices {
        for c in 0..3 {
            scratch.clear();
            scratch.extend(
                colours
                    .iter()
                    .filter_map(|view| view[i].map(|colour| colour[c])),
            );
            if scratch.len() < 3 {
                continue;
            }
            let all = median(&mut scratch);
            if all < 0.02 {
                continue;
            }
            for (view, ratios) in colours.iter().zip(ratios.iter_mut()) {
                if let Some(colour) = view[i] {
                    ratios[c].push(colour[c] / all);
                }
            }
        }
    }
    ratios
        .into_iter()
        .map(|mut per_channel| {
            std::array::from_fn(|c| {
                let gain = median(&mut per_channel[c]);
                if gain.is_finite() && gain > 0.05 {
                    gain
                } else {
                    1.0
                }
            })
        })
        .collect()
}

/// The median of `values` (reordered; NaN when empty).
fn median(values: &mut [f32]) -> f32 {
    crate::model::median(values).unwrap_or(f32::NAN)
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
    use nalgebra::Matrix3x4;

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

    /// Skin-like texture on the plane z = 1 m: smooth blobs and finer
    /// detail, a different pattern per channel.
    fn skin(x: f32, y: f32, channel: usize) -> f32 {
        use std::f32::consts::TAU;
        let c = channel as f32;
        0.5 + 0.2 * (TAU * x / (0.05 + 0.01 * c)).sin() * (TAU * y / 0.04).cos()
            + 0.1 * (TAU * (x + y) / 0.017).sin()
    }

    /// A 160×120 pinhole view from (`centre_x`, 0, 0) looking along +z at
    /// the plane z = 1, with per-channel `gain`, of `texture` (a shift of
    /// the texture is a view that sees something else).
    fn plane_view(centre_x: f32, gain: [f32; 3], shift_x: f32) -> ViewImage {
        let (width, height, focal) = (160usize, 120usize, 200.0f32);
        let (cx, cy) = (80.0f32, 60.0f32);
        let projection = Matrix3x4::new(
            focal,
            0.0,
            cx,
            -focal * centre_x,
            0.0,
            focal,
            cy,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
        );
        // The inverse of ViewImage::colour's pixel convention.
        let projected =
            |index: usize, size: usize| (index as f32 + 0.5) * (size as f32 - 1.0) / size as f32;
        let mut rgb = vec![0.0; 3 * width * height];
        for c in 0..3 {
            for row in 0..height {
                for column in 0..width {
                    let x = centre_x + (projected(column, width) - cx) / focal;
                    let y = (projected(row, height) - cy) / focal;
                    rgb[(c * height + row) * width + column] = gain[c] * skin(x + shift_x, y, c);
                }
            }
        }
        ViewImage::new(rgb, width, height, projection).unwrap()
    }

    /// A 40×30 vertex patch of the plane z = 1 facing the cameras.
    fn plane_patch() -> (Vec<Point3<f32>>, Vec<[u32; 3]>) {
        let (columns, rows) = (40u32, 30u32);
        let points = (0..rows)
            .flat_map(|r| (0..columns).map(move |c| (c, r)))
            .map(|(c, r)| {
                Point3::new(
                    -0.15 + 0.3 * c as f32 / 39.0,
                    -0.1 + 0.2 * r as f32 / 29.0,
                    1.0,
                )
            })
            .collect();
        let mut faces = Vec::new();
        for r in 0..rows - 1 {
            for c in 0..columns - 1 {
                let at = |c: u32, r: u32| r * columns + c;
                faces.push([at(c, r), at(c, r + 1), at(c + 1, r)]);
                faces.push([at(c + 1, r), at(c, r + 1), at(c + 1, r + 1)]);
            }
        }
        (points, faces)
    }

    #[test]
    fn a_view_that_sees_something_else_disagrees_and_gains_do_not() {
        let (points, faces) = plane_patch();
        let normals = vertex_normals(&points, &faces);
        assert!(
            normals[0].z < -0.99,
            "the patch faces the cameras: {:?}",
            normals[0]
        );
        let gains = [
            [1.0, 1.0, 1.0],
            [0.8, 0.9, 1.1],
            [1.2, 1.0, 0.9],
            [0.9, 0.9, 0.9],
            [1.1, 1.2, 1.0],
        ];
        let mut views: Vec<ViewImage> = gains
            .iter()
            .enumerate()
            .map(|(i, gain)| plane_view(-0.1 + 0.05 * i as f32, *gain, 0.0))
            .collect();
        let agreeing = ViewAgreement::of(&views, &points, &faces);
        assert!(agreeing.disagreeing().is_empty(), "{agreeing:?}");
        assert!(
            agreeing
                .disagreeing_share
                .iter()
                .all(|s| s.is_some_and(|s| s < 0.05)),
            "{agreeing:?}"
        );

        views.push(plane_view(0.02, [1.0; 3], 0.025));
        let agreement = ViewAgreement::of(&views, &points, &faces);
        let disagreeing = agreement.disagreeing();
        assert_eq!(disagreeing.len(), 1, "{agreement:?}");
        assert_eq!(disagreeing[0].0, 5);
        assert!(
            disagreeing[0].1.contains("disagrees with the other views"),
            "{}",
            disagreeing[0].1
        );
    }

    #[test]
    fn of_several_disagreeing_views_the_worst_is_named_first() {
        let agreement = ViewAgreement {
            disagreeing_share: vec![
                Some(0.01),
                Some(0.12),
                Some(0.02),
                Some(0.3),
                None,
                Some(0.015),
            ],
        };
        let disagreeing: Vec<usize> = agreement
            .disagreeing()
            .into_iter()
            .map(|(v, _)| v)
            .collect();
        assert_eq!(disagreeing, [1, 3]);
        assert_eq!(agreement.most_disagreeing().map(|(v, _)| v), Some(3));
        let agreeing = ViewAgreement {
            disagreeing_share: vec![Some(0.01), Some(0.02), Some(0.015), Some(0.02)],
        };
        assert_eq!(agreeing.most_disagreeing(), None);
    }

    #[test]
    fn three_views_cannot_tell_which_one_disagrees() {
        let (points, faces) = plane_patch();
        let views = [
            plane_view(-0.05, [1.0; 3], 0.0),
            plane_view(0.0, [1.0; 3], 0.0),
            plane_view(0.05, [1.0; 3], 0.025),
        ];
        assert!(
            ViewAgreement::of(&views, &points, &faces)
                .disagreeing()
                .is_empty()
        );
    }
}
