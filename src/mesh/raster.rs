//! Triangle rasterisation with perspective-correct barycentrics: the one
//! scan-conversion routine behind both image rendering and UV-space texture
//! baking.

/// A triangle corner after projection: pixel position and the depth used for
/// perspective correction (camera z, metres; 1 for affine/UV rasterisation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScreenVertex {
    /// Column, pixels (pixel centres at integers).
    pub x: f32,
    /// Row, pixels.
    pub y: f32,
    /// Camera-frame depth, metres (> 0).
    pub depth: f32,
}

/// A covered pixel: its position, the interpolated depth and the
/// perspective-correct barycentric weights of the three corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fragment {
    /// Column.
    pub x: u32,
    /// Row.
    pub y: u32,
    /// Depth at the pixel centre, metres.
    pub depth: f32,
    /// Weights of corners 0, 1, 2 (sum to 1) for attributes in 3D.
    pub weights: [f32; 3],
}

/// Calls `shade` for every pixel centre of a `width × height` image inside the
/// triangle (either winding). Triangles with a corner behind the camera are
/// skipped: the capture volume is always in front of every camera.
pub fn rasterize(
    corners: [ScreenVertex; 3],
    width: u32,
    height: u32,
    mut shade: impl FnMut(Fragment),
) {
    let [a, b, c] = corners;
    if a.depth <= 0.0 || b.depth <= 0.0 || c.depth <= 0.0 {
        return;
    }
    let area = edge(a, b, c.x, c.y);
    if area.abs() < 1e-12 {
        return;
    }
    let min_x = a.x.min(b.x).min(c.x).ceil().max(0.0);
    let max_x = a.x.max(b.x).max(c.x).floor().min(width as f32 - 1.0);
    let min_y = a.y.min(b.y).min(c.y).ceil().max(0.0);
    let max_y = a.y.max(b.y).max(c.y).floor().min(height as f32 - 1.0);
    if min_x > max_x || min_y > max_y {
        return;
    }
    let inverse_depth = [1.0 / a.depth, 1.0 / b.depth, 1.0 / c.depth];
    for y in min_y as u32..=max_y as u32 {
        for x in min_x as u32..=max_x as u32 {
            let (px, py) = (x as f32, y as f32);
            // Screen-space barycentrics; the same sign as `area` means inside.
            let screen = [
                edge(b, c, px, py) / area,
                edge(c, a, px, py) / area,
                edge(a, b, px, py) / area,
            ];
            if screen.iter().any(|&w| w < 0.0) {
                continue;
            }
            // 1/z is affine in screen space; attributes are affine in 3D.
            let perspective = [
                screen[0] * inverse_depth[0],
                screen[1] * inverse_depth[1],
                screen[2] * inverse_depth[2],
            ];
            let sum = perspective[0] + perspective[1] + perspective[2];
            shade(Fragment {
                x,
                y,
                depth: 1.0 / sum,
                weights: [
                    perspective[0] / sum,
                    perspective[1] / sum,
                    perspective[2] / sum,
                ],
            });
        }
    }
}

/// Twice the signed area of (a, b, p).
fn edge(a: ScreenVertex, b: ScreenVertex, px: f32, py: f32) -> f32 {
    (b.x - a.x) * (py - a.y) - (b.y - a.y) * (px - a.x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corner(x: f32, y: f32, depth: f32) -> ScreenVertex {
        ScreenVertex { x, y, depth }
    }

    #[test]
    fn covers_pixel_centres_inside_either_winding() {
        for corners in [
            [
                corner(0.0, 0.0, 1.0),
                corner(4.0, 0.0, 1.0),
                corner(0.0, 4.0, 1.0),
            ],
            [
                corner(0.0, 0.0, 1.0),
                corner(0.0, 4.0, 1.0),
                corner(4.0, 0.0, 1.0),
            ],
        ] {
            let mut count = 0;
            rasterize(corners, 10, 10, |f| {
                assert!(f.x + f.y <= 4);
                count += 1;
            });
            // Pixel centres with x + y ≤ 4: 5 + 4 + 3 + 2 + 1.
            assert_eq!(count, 15);
        }
    }

    #[test]
    fn weights_are_perspective_correct() {
        // A segment from depth 1 to depth 3: the screen midpoint sees the 3D
        // point at a quarter of the way (1/z interpolates linearly).
        let corners = [
            corner(0.0, 0.0, 1.0),
            corner(8.0, 0.0, 3.0),
            corner(0.0, 8.0, 1.0),
        ];
        let mut found = None;
        rasterize(corners, 16, 16, |f| {
            if f.x == 4 && f.y == 0 {
                found = Some(f);
            }
        });
        let f = found.expect("pixel (4, 0) is on the edge");
        approx::assert_abs_diff_eq!(f.weights[1], 0.25, epsilon = 1e-6);
        approx::assert_abs_diff_eq!(f.depth, 1.5, epsilon = 1e-6);
    }
}
