//! The leader's camera footprint and the image type that crosses from the leader's renderer
//! to the followers' decoders.
//!
//! The camera looks straight down on the square `[cx - h, cx + h] x [cy - h, cy + h]` and
//! produces a `side x side` image, row 0 at the top (largest y), column 0 at the left
//! (smallest x). Continuous pixel coordinates (u, v) run from 0 to `side`; the centre of
//! pixel (col, row) is at (col + 0.5, row + 0.5).

use crate::limits::IMAGE_SIDE;
use nalgebra::Vector2;

/// The ground square the leader's image covers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    /// World coordinates of the image centre.
    pub center: Vector2<f64>,
    /// Half the side of the covered square, in metres.
    pub half_size: f64,
    /// Image side in pixels.
    pub side: usize,
}

impl Footprint {
    /// A footprint centred on `center` covering `2 * half_size` metres with [`IMAGE_SIDE`]
    /// pixels.
    pub fn new(center: Vector2<f64>, half_size: f64) -> Self {
        Self {
            center,
            half_size,
            side: IMAGE_SIDE,
        }
    }

    /// Metres per pixel.
    pub fn metres_per_pixel(&self) -> f64 {
        2.0 * self.half_size / self.side as f64
    }

    /// World point -> continuous pixel coordinates (u right, v down).
    pub fn world_to_pixel(&self, p: Vector2<f64>) -> Vector2<f64> {
        let s = self.side as f64 / (2.0 * self.half_size);
        Vector2::new(
            (p.x - self.center.x + self.half_size) * s,
            (self.center.y + self.half_size - p.y) * s,
        )
    }

    /// Continuous pixel coordinates -> world point (inverse of [`Self::world_to_pixel`]).
    pub fn pixel_to_world(&self, uv: Vector2<f64>) -> Vector2<f64> {
        let m = self.metres_per_pixel();
        Vector2::new(
            self.center.x - self.half_size + uv.x * m,
            self.center.y + self.half_size - uv.y * m,
        )
    }

    /// World point of the centre of pixel (col, row).
    pub fn pixel_center(&self, col: usize, row: usize) -> Vector2<f64> {
        self.pixel_to_world(Vector2::new(col as f64 + 0.5, row as f64 + 0.5))
    }
}

/// A square grayscale image, values in [0, 1], row-major. In the semantic image obstacles
/// are dark (0) on white (1).
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    /// Side in pixels.
    pub side: usize,
    /// `side * side` values, row-major.
    pub pixels: Vec<f32>,
}

impl GrayImage {
    /// An image of one value.
    pub fn filled(side: usize, value: f32) -> Self {
        Self {
            side,
            pixels: vec![value; side * side],
        }
    }

    /// Value at (col, row).
    pub fn get(&self, col: usize, row: usize) -> f32 {
        self.pixels[row * self.side + col]
    }

    /// Sets (col, row).
    pub fn set(&mut self, col: usize, row: usize, v: f32) {
        self.pixels[row * self.side + col] = v;
    }

    /// The 8-connected components of the pixels darker than `threshold`, each as its
    /// (col, row) pixels, in raster order of their first pixel. Shared by the followers'
    /// classical obstacle extraction and the leader's obstacle list.
    pub fn dark_components(&self, threshold: f32) -> Vec<Vec<(usize, usize)>> {
        let side = self.side;
        let dark: Vec<bool> = self.pixels.iter().map(|v| *v < threshold).collect();
        let mut seen = vec![false; side * side];
        let mut out = Vec::new();
        let mut stack = Vec::new();
        for start in 0..side * side {
            if !dark[start] || seen[start] {
                continue;
            }
            seen[start] = true;
            stack.push(start);
            let mut component = Vec::new();
            while let Some(i) = stack.pop() {
                let (row, col) = (i / side, i % side);
                component.push((col, row));
                for dr in -1i64..=1 {
                    for dc in -1i64..=1 {
                        let (r, c) = (row as i64 + dr, col as i64 + dc);
                        if r < 0 || c < 0 || r as usize >= side || c as usize >= side {
                            continue;
                        }
                        let j = r as usize * side + c as usize;
                        if dark[j] && !seen[j] {
                            seen[j] = true;
                            stack.push(j);
                        }
                    }
                }
            }
            out.push(component);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_world_round_trip_and_orientation() {
        let f = Footprint::new(Vector2::new(0.0, 0.0), 4.0);
        assert_eq!(f.metres_per_pixel(), 0.125);
        // Top-left corner of the image is the arena's (-4, +4).
        let tl = f.pixel_to_world(Vector2::new(0.0, 0.0));
        assert!((tl - Vector2::new(-4.0, 4.0)).norm() < 1e-12);
        // Centre pixel (32, 32)'s centre is just right of and below the origin.
        let c = f.pixel_center(32, 32);
        assert!((c - Vector2::new(0.0625, -0.0625)).norm() < 1e-12);
        let p = Vector2::new(1.3, -2.7);
        assert!((f.pixel_to_world(f.world_to_pixel(p)) - p).norm() < 1e-12);
        // An offset footprint maps its centre to the image centre.
        let g = Footprint::new(Vector2::new(1.0, 2.0), 2.0);
        assert!(
            (g.world_to_pixel(Vector2::new(1.0, 2.0)) - Vector2::new(32.0, 32.0)).norm() < 1e-12
        );
    }
}
