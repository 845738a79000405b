//! The leader's camera: an aerial RGB image of the arena as seen from straight above.
//!
//! The ground is a static procedural texture (value noise of grass and soil, seeded, fixed
//! in world coordinates); obstacles are red roofs with radial shading, a dark rim and a
//! shadow; followers are small blue markers. Each pixel averages a 3x3 grid of samples
//! (anti-aliasing), so obstacle edges are partial-coverage colours as in a real photo.

use ipc_types::Footprint;
use nalgebra::Vector2;

/// Samples per pixel along each axis.
const SUPERSAMPLE: usize = 3;
/// Roof colour at the centre (bright) and at the rim (darker).
const ROOF_CENTER: [f32; 3] = [0.86, 0.26, 0.22];
const ROOF_RIM: [f32; 3] = [0.55, 0.12, 0.10];
/// Grass and soil tones mixed by the noise.
const GRASS: [f32; 3] = [0.28, 0.46, 0.20];
const SOIL: [f32; 3] = [0.46, 0.42, 0.30];
/// Follower marker.
const MARKER: [f32; 3] = [0.15, 0.30, 0.85];
/// Shadow offset (sun from the north-west) in metres and its darkening factor.
const SHADOW_OFFSET: [f64; 2] = [0.06, -0.06];
const SHADOW_DARKEN: f32 = 0.6;

/// An RGB image, values in [0, 1], row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Side in pixels.
    pub side: usize,
    /// `side * side` pixels.
    pub pixels: Vec<[f32; 3]>,
}

/// What the camera sees: discs of obstacles and followers.
#[derive(Debug, Clone, Copy)]
pub struct Disc {
    /// Centre, world metres.
    pub center: Vector2<f64>,
    /// Radius, metres.
    pub radius: f64,
}

/// The leader's camera over a fixed footprint.
#[derive(Debug, Clone)]
pub struct AerialCamera {
    footprint: Footprint,
    /// The ground texture, one sample grid per pixel, computed once (the ground is static).
    ground: Vec<[f32; 3]>,
}

fn hash2(seed: u64, x: i64, y: i64) -> f32 {
    // SplitMix64 over the lattice point: a cheap, well-mixed, reproducible hash.
    let mut z = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 40) as f32 / (1u64 << 24) as f32
}

fn value_noise(seed: u64, p: Vector2<f64>, cell: f64) -> f32 {
    let q = p / cell;
    let (x0, y0) = (q.x.floor(), q.y.floor());
    let (fx, fy) = ((q.x - x0) as f32, (q.y - y0) as f32);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (x0 as i64, y0 as i64);
    let a = hash2(seed, ix, iy);
    let b = hash2(seed, ix + 1, iy);
    let c = hash2(seed, ix, iy + 1);
    let d = hash2(seed, ix + 1, iy + 1);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

impl AerialCamera {
    /// A camera over `footprint` with the ground texture of `texture_seed`.
    pub fn new(footprint: Footprint, texture_seed: u64) -> Self {
        let side = footprint.side;
        let mut ground = Vec::with_capacity(side * side);
        for row in 0..side {
            for col in 0..side {
                let p = footprint.pixel_center(col, row);
                let n = 0.55 * value_noise(texture_seed, p, 1.1)
                    + 0.30 * value_noise(texture_seed ^ 0xA5, p, 0.37)
                    + 0.15 * value_noise(texture_seed ^ 0x5A, p, 0.13);
                ground.push(mix(GRASS, SOIL, n.clamp(0.0, 1.0)));
            }
        }
        Self { footprint, ground }
    }

    /// The footprint this camera covers.
    pub fn footprint(&self) -> &Footprint {
        &self.footprint
    }

    /// Renders obstacles (roofs) and followers (markers) over the ground.
    pub fn render(&self, obstacles: &[Disc], followers: &[Disc]) -> RgbImage {
        let side = self.footprint.side;
        let m = self.footprint.metres_per_pixel();
        let shadow = Vector2::new(SHADOW_OFFSET[0], SHADOW_OFFSET[1]);
        let mut pixels = self.ground.clone();
        // Only pixels under a disc, its shadow or a marker need supersampling; mark them by
        // bounding box so the cost is per covered pixel, not per pixel and disc.
        let mut touched = vec![false; side * side];
        let shadows = obstacles.iter().map(|o| Disc {
            center: o.center + shadow,
            radius: o.radius,
        });
        for d in obstacles
            .iter()
            .copied()
            .chain(shadows)
            .chain(followers.iter().copied())
        {
            let lo = self
                .footprint
                .world_to_pixel(d.center + Vector2::new(-d.radius, d.radius));
            let hi = self
                .footprint
                .world_to_pixel(d.center + Vector2::new(d.radius, -d.radius));
            let clamp = |v: f64| (v.max(0.0) as usize).min(side - 1);
            for row in clamp(lo.y.floor())..=clamp(hi.y.floor()) {
                for col in clamp(lo.x.floor())..=clamp(hi.x.floor()) {
                    touched[row * side + col] = true;
                }
            }
        }
        for row in 0..side {
            for col in 0..side {
                if !touched[row * side + col] {
                    continue;
                }
                let ground = self.ground[row * side + col];
                let corner = self
                    .footprint
                    .pixel_to_world(Vector2::new(col as f64, row as f64));
                let mut acc = [0.0f32; 3];
                for sy in 0..SUPERSAMPLE {
                    for sx in 0..SUPERSAMPLE {
                        let off = Vector2::new(
                            (sx as f64 + 0.5) / SUPERSAMPLE as f64 * m,
                            -(sy as f64 + 0.5) / SUPERSAMPLE as f64 * m,
                        );
                        let c = self.sample(corner + off, ground, obstacles, followers, shadow);
                        for k in 0..3 {
                            acc[k] += c[k];
                        }
                    }
                }
                let s = (SUPERSAMPLE * SUPERSAMPLE) as f32;
                pixels[row * side + col] = [acc[0] / s, acc[1] / s, acc[2] / s];
            }
        }
        RgbImage { side, pixels }
    }

    fn sample(
        &self,
        p: Vector2<f64>,
        ground: [f32; 3],
        obstacles: &[Disc],
        followers: &[Disc],
        shadow: Vector2<f64>,
    ) -> [f32; 3] {
        for o in obstacles {
            let d = (p - o.center).norm();
            if d <= o.radius {
                let t = (d / o.radius) as f32;
                return mix(ROOF_CENTER, ROOF_RIM, t * t);
            }
        }
        for f in followers {
            if (p - f.center).norm() <= f.radius {
                return MARKER;
            }
        }
        let shaded = obstacles
            .iter()
            .any(|o| (p - o.center - shadow).norm() <= o.radius);
        if shaded {
            [
                ground[0] * SHADOW_DARKEN,
                ground[1] * SHADOW_DARKEN,
                ground[2] * SHADOW_DARKEN,
            ]
        } else {
            ground
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn obstacles_are_red_ground_is_not() {
        let cam = AerialCamera::new(Footprint::new(Vector2::zeros(), 4.0), 7);
        let o = Disc {
            center: Vector2::new(1.0, -1.0),
            radius: 0.25,
        };
        let img = cam.render(&[o], &[]);
        let uv = cam.footprint().world_to_pixel(o.center);
        let px = img.pixels[uv.y as usize * 64 + uv.x as usize];
        assert!(px[0] - px[1] > 0.4, "roof centre is red: {px:?}");
        for p in img.pixels.iter().step_by(97) {
            assert!(p.iter().all(|v| (0.0..=1.0).contains(v)));
        }
        // Ground far from the obstacle is never red-dominant.
        let far = img.pixels[5 * 64 + 5];
        assert!(far[0] - far[1] < 0.15, "{far:?}");
        // Same seed, same ground; other seed, other ground.
        let again = AerialCamera::new(Footprint::new(Vector2::zeros(), 4.0), 7).render(&[o], &[]);
        assert_eq!(img, again);
        let other = AerialCamera::new(Footprint::new(Vector2::zeros(), 4.0), 8).render(&[o], &[]);
        assert_ne!(img, other);
    }
}
