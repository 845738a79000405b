//! Preprocessing: the aerial image -> the sparse semantic image (obstacles dark on white).
//!
//! Mask extraction by colour: a pixel belongs to an obstacle when its red excess
//! `r - max(g, b)` exceeds [`RED_EXCESS`] (roofs are red; grass, soil, shadows and follower
//! markers are not). With anti-aliased edges this keeps pixels more than about 40% covered
//! by a roof. A 3x3 majority filter then removes isolated pixels and fills pinholes. The
//! output is binary: 0 on obstacles, 1 on background.

use crate::render::RgbImage;
use ipc_types::GrayImage;

/// Red excess above which a pixel is a roof.
pub const RED_EXCESS: f32 = 0.2;

/// Mask extraction + majority filter.
pub fn semantic_image(aerial: &RgbImage) -> GrayImage {
    let side = aerial.side;
    let mask: Vec<bool> = aerial
        .pixels
        .iter()
        .map(|p| p[0] - p[1].max(p[2]) > RED_EXCESS)
        .collect();
    let mut out = GrayImage::filled(side, 1.0);
    for row in 0..side {
        for col in 0..side {
            let mut votes = 0;
            let mut total = 0;
            for dr in -1i64..=1 {
                for dc in -1i64..=1 {
                    let (r, c) = (row as i64 + dr, col as i64 + dc);
                    if r >= 0 && c >= 0 && (r as usize) < side && (c as usize) < side {
                        total += 1;
                        votes += mask[r as usize * side + c as usize] as usize;
                    }
                }
            }
            // Majority of the neighbourhood, but a pixel never flips on a tie against itself.
            let me = mask[row * side + col];
            let obstacle = if me {
                2 * votes + 1 > total
            } else {
                2 * votes > total + 1
            };
            if obstacle {
                out.set(col, row, 0.0);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::{AerialCamera, Disc};
    use ipc_types::Footprint;
    use nalgebra::Vector2;

    #[test]
    fn semantic_image_keeps_roofs_drops_ground_and_markers() {
        let cam = AerialCamera::new(Footprint::new(Vector2::zeros(), 4.0), 7);
        let obstacles = [
            Disc {
                center: Vector2::new(1.0, -1.0),
                radius: 0.25,
            },
            Disc {
                center: Vector2::new(-2.5, 3.0),
                radius: 0.25,
            },
        ];
        let followers = [Disc {
            center: Vector2::new(0.0, 0.0),
            radius: 0.05,
        }];
        let sem = semantic_image(&cam.render(&obstacles, &followers));
        let dark = sem.pixels.iter().filter(|v| **v == 0.0).count();
        // Each roof covers pi * 2^2 ~ 12.6 px.
        assert!((16..=34).contains(&dark), "{dark} obstacle pixels");
        for o in &obstacles {
            let uv = cam.footprint().world_to_pixel(o.center);
            assert_eq!(sem.get(uv.x as usize, uv.y as usize), 0.0);
        }
        let uv = cam.footprint().world_to_pixel(followers[0].center);
        assert_eq!(sem.get(uv.x as usize, uv.y as usize), 1.0);
        assert!(sem.pixels.iter().all(|v| *v == 0.0 || *v == 1.0));
    }
}
