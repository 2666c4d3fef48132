//! The evaluation's pictures, drawn pixel by pixel (no plotting or font
//! dependency; axes and colours are explained where the pictures are used):
//! cumulative error curves, a per-vertex error heat map of the face, and the
//! line drawing they and the trajectory plot share.

use image::{Rgb, RgbImage};
use nalgebra::Point3;

use crate::mesh::raster::{ScreenVertex, rasterize};

/// Curve colours in order: red, blue, green, orange.
pub const CURVE_COLOURS: [[u8; 3]; 4] =
    [[220, 40, 40], [40, 80, 220], [30, 160, 60], [230, 140, 0]];

/// Draws a one-pixel line from `a` to `b` (pixels), clipped to the image.
pub fn draw_line(image: &mut RgbImage, a: (f32, f32), b: (f32, f32), colour: [u8; 3]) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=steps {
        let f = i as f32 / steps as f32;
        let (x, y) = (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1));
        if x >= 0.0 && y >= 0.0 && (x as u32) < image.width() && (y as u32) < image.height() {
            image.put_pixel(x as u32, y as u32, Rgb(colour));
        }
    }
}

/// Cumulative error curves: for each sorted list of distances (mm), the
/// share of them below x, x from 0 to `max_mm` left to right, 0–100 % bottom
/// to top. Grey grid lines every 5 mm and every 25 %; curves coloured as
/// [`CURVE_COLOURS`] in order.
pub fn cumulative_curves(curves: &[&[f64]], max_mm: f64) -> RgbImage {
    const W: u32 = 640;
    const H: u32 = 400;
    const MARGIN: f32 = 20.0;
    let mut image = RgbImage::from_pixel(W, H, Rgb([255, 255, 255]));
    let to_pixel = |mm: f64, share: f64| {
        let x = MARGIN + (mm / max_mm) as f32 * (W as f32 - 2.0 * MARGIN);
        let y = H as f32 - MARGIN - share as f32 * (H as f32 - 2.0 * MARGIN);
        (x, y)
    };
    let grey = [200, 200, 200];
    for k in 0..=(max_mm / 5.0).floor() as usize {
        let mm = 5.0 * k as f64;
        draw_line(&mut image, to_pixel(mm, 0.0), to_pixel(mm, 1.0), grey);
    }
    for k in 0..=4 {
        let share = k as f64 / 4.0;
        draw_line(
            &mut image,
            to_pixel(0.0, share),
            to_pixel(max_mm, share),
            grey,
        );
    }
    for (c, distances) in curves.iter().enumerate() {
        let n = distances.len().max(1) as f64;
        let steps = 400;
        let mut below = 0usize;
        let mut previous = to_pixel(0.0, 0.0);
        for s in 1..=steps {
            let mm = max_mm * s as f64 / steps as f64;
            while below < distances.len() && distances[below] <= mm {
                below += 1;
            }
            let point = to_pixel(mm, below as f64 / n);
            draw_line(
                &mut image,
                previous,
                point,
                CURVE_COLOURS[c % CURVE_COLOURS.len()],
            );
            previous = point;
        }
    }
    image
}

/// The face seen from the front (the model's head frame: y up, looking
/// along −z at the face, orthographic) with each triangle coloured by its
/// corners' errors, interpolated: blue at 0, through green and yellow, red
/// at `max_mm` and above; the nearest surface wins.
pub fn error_heat_map(
    vertices: &[Point3<f32>],
    triangles: &[[u32; 3]],
    errors_mm: &[f64],
    max_mm: f64,
    width: u32,
) -> RgbImage {
    let (mut lo, mut hi) = (Point3::from([f32::MAX; 3]), Point3::from([f32::MIN; 3]));
    for v in vertices {
        lo = lo.inf(v);
        hi = hi.sup(v);
    }
    let margin = 10.0;
    let scale = (width as f32 - 2.0 * margin) / (hi.x - lo.x).max(1e-6);
    let height = ((hi.y - lo.y) * scale + 2.0 * margin).ceil().max(1.0) as u32;
    let mut image = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    let mut nearest = vec![f32::MIN; (width * height) as usize];
    let screen = |v: &Point3<f32>| ScreenVertex {
        x: margin + (v.x - lo.x) * scale,
        y: margin + (hi.y - v.y) * scale,
        depth: 1.0,
    };
    for triangle in triangles {
        let corners = triangle.map(|i| vertices[i as usize]);
        let error = triangle.map(|i| errors_mm[i as usize]);
        rasterize(corners.map(|c| screen(&c)), width, height, |f| {
            let w = f.weights;
            let z = w[0] * corners[0].z + w[1] * corners[1].z + w[2] * corners[2].z;
            let pixel = (f.y * width + f.x) as usize;
            if z > nearest[pixel] {
                nearest[pixel] = z;
                let e = w[0] as f64 * error[0] + w[1] as f64 * error[1] + w[2] as f64 * error[2];
                image.put_pixel(f.x, f.y, Rgb(ramp((e / max_mm).clamp(0.0, 1.0))));
            }
        });
    }
    image
}

/// Blue → cyan → green → yellow → red over `t` in [0, 1].
fn ramp(t: f64) -> [u8; 3] {
    let stops = [
        [40.0, 60.0, 220.0],
        [0.0, 200.0, 220.0],
        [40.0, 190.0, 60.0],
        [240.0, 220.0, 0.0],
        [220.0, 30.0, 30.0],
    ];
    let x = t * (stops.len() - 1) as f64;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f64;
    let mix = |k: usize| (stops[i][k] * (1.0 - f) + stops[i + 1][k] * f) as u8;
    [mix(0), mix(1), mix(2)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_of_errors_all_below_a_limit_reaches_the_top_there() {
        // Every distance is 5 mm: the curve jumps from 0 to 100 % at x = 5 mm.
        let image = cumulative_curves(&[&[5.0; 10]], 10.0);
        let red = Rgb(CURVE_COLOURS[0]);
        let top = 20u32; // the 100 % line
        let columns: Vec<u32> = (0..image.width())
            .filter(|&x| *image.get_pixel(x, top) == red)
            .collect();
        let five_mm = 20 + (600 / 2);
        assert!(
            columns.first().is_some_and(|&x| x.abs_diff(five_mm) <= 2),
            "{columns:?}"
        );
    }

    #[test]
    fn the_heat_map_shows_the_front_surface() {
        // Two squares, one behind the other (z = 0 with error 0, z = 1 with
        // error 10): the front one (larger z) is seen, red.
        let v = |x: f32, y: f32, z: f32| Point3::new(x, y, z);
        let vertices = [
            v(0.0, 0.0, 0.0),
            v(1.0, 0.0, 0.0),
            v(1.0, 1.0, 0.0),
            v(0.0, 1.0, 0.0),
            v(0.0, 0.0, 1.0),
            v(1.0, 0.0, 1.0),
            v(1.0, 1.0, 1.0),
            v(0.0, 1.0, 1.0),
        ];
        let triangles = [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]];
        let errors = [0.0, 0.0, 0.0, 0.0, 10.0, 10.0, 10.0, 10.0];
        let image = error_heat_map(&vertices, &triangles, &errors, 10.0, 100);
        assert_eq!(*image.get_pixel(50, 50), Rgb(ramp(1.0)));
    }
}
