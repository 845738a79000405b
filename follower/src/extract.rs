//! Classical obstacle extraction from the reconstructed image: threshold, 8-connected
//! components, size filter, centroid, pixel -> world through the leader's footprint. The
//! baseline that the learned detector replaces.

use crate::scheme::Decoded;
use crate::sensor::ObstacleEstimate;
use ipc_types::digital::ListedObstacle;
use ipc_types::{Footprint, GrayImage};
use nalgebra::Vector2;

/// Obstacles found in `image`: components of pixels darker than `threshold` with at least
/// `min_pixels` pixels; radius from the area (`sqrt(area / pi)`).
pub fn extract_obstacles(
    image: &GrayImage,
    footprint: &Footprint,
    threshold: f32,
    min_pixels: usize,
) -> Vec<ObstacleEstimate> {
    let mut out = Vec::new();
    for component in image.dark_components(threshold) {
        let count = component.len();
        if count >= min_pixels {
            let (su, sv) = component.iter().fold((0.0, 0.0), |(su, sv), &(c, r)| {
                (su + c as f64 + 0.5, sv + r as f64 + 0.5)
            });
            let centroid = Vector2::new(su / count as f64, sv / count as f64);
            out.push(ObstacleEstimate {
                center: footprint.pixel_to_world(centroid),
                radius: (count as f64 / std::f64::consts::PI).sqrt() * footprint.metres_per_pixel(),
            });
        }
    }
    out
}

/// How a follower finds obstacles in a reconstructed image: the learned detector, or the
/// classical connected components.
pub enum ObstacleFinder {
    /// Threshold + 8-connected components ([`extract_obstacles`]).
    Components {
        /// Pixels darker than this are obstacle pixels.
        threshold: f32,
        /// Smaller components are noise.
        min_pixels: usize,
    },
    /// The YOLOv5-style detector; box centres and half widths become obstacle estimates.
    Detector(Box<crate::detector::Detector>),
}

impl ObstacleFinder {
    /// The finder the configuration names, loading the detector's weights if needed.
    pub fn from_config(
        cfg: &ipc_types::SwarmConfig,
    ) -> Result<Self, crate::detector::DetectorError> {
        let e = &cfg.extraction;
        if e.method == "detector" {
            let (d, _) =
                crate::detector::Detector::load_for_inference(std::path::Path::new(&e.detector))?;
            Ok(Self::Detector(Box::new(d)))
        } else {
            Ok(Self::Components {
                threshold: e.threshold,
                min_pixels: e.min_component_pixels,
            })
        }
    }

    /// Its name in configs and logs.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Components { .. } => "components",
            Self::Detector(_) => "detector",
        }
    }

    /// The obstacles of a reconstruction: [`Self::find`] on an image; a `digital-list`
    /// list needs no finder, its obstacles are the estimates ([`listed_obstacles`]).
    pub fn find_decoded(
        &self,
        decoded: &Decoded,
        footprint: &Footprint,
    ) -> Result<Vec<ObstacleEstimate>, crate::detector::DetectorError> {
        match decoded {
            Decoded::Image(image) => self.find(image, footprint),
            Decoded::List(list) => Ok(listed_obstacles(list, footprint)),
        }
    }

    /// The obstacles in `image`, in world coordinates through `footprint`.
    pub fn find(
        &self,
        image: &GrayImage,
        footprint: &Footprint,
    ) -> Result<Vec<ObstacleEstimate>, crate::detector::DetectorError> {
        match self {
            Self::Components {
                threshold,
                min_pixels,
            } => Ok(extract_obstacles(image, footprint, *threshold, *min_pixels)),
            Self::Detector(d) => {
                let mpp = footprint.metres_per_pixel();
                Ok(d.detect(image)?
                    .iter()
                    .map(|det| ObstacleEstimate {
                        center: footprint.pixel_to_world(det.bbox.center()),
                        radius: 0.25 * (det.bbox.width() + det.bbox.height()) * mpp,
                    })
                    .collect())
            }
        }
    }
}

/// A decoded obstacle list in world coordinates through the leader's `footprint`.
pub fn listed_obstacles(list: &[ListedObstacle], footprint: &Footprint) -> Vec<ObstacleEstimate> {
    let mpp = footprint.metres_per_pixel();
    list.iter()
        .map(|o| ObstacleEstimate {
            center: footprint.pixel_to_world(Vector2::new(o.center_px[0], o.center_px[1])),
            radius: o.radius_px * mpp,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_centroids_and_noise_filter() {
        let f = Footprint::new(Vector2::zeros(), 4.0);
        let mut img = GrayImage::filled(64, 1.0);
        // A 4x4 block at cols 10..14, rows 20..24: centroid (12, 22) in pixel coordinates.
        for r in 20..24 {
            for c in 10..14 {
                img.set(c, r, 0.0);
            }
        }
        // A diagonal pair (8-connected) of 2 pixels: noise, filtered out.
        img.set(40, 40, 0.0);
        img.set(41, 41, 0.0);
        // A 2x2 block: kept with min_pixels 4.
        for (c, r) in [(50, 5), (51, 5), (50, 6), (51, 6)] {
            img.set(c, r, 0.0);
        }
        let obs = extract_obstacles(&img, &f, 0.5, 4);
        assert_eq!(obs.len(), 2);
        let a = f.pixel_to_world(Vector2::new(12.0, 22.0));
        assert!((obs[0].center - a).norm() < 1e-12 || (obs[1].center - a).norm() < 1e-12);
        let block = obs.iter().find(|o| (o.center - a).norm() < 1e-9).unwrap();
        assert!((block.radius - (16.0 / std::f64::consts::PI).sqrt() * 0.125).abs() < 1e-12);
        assert_eq!(extract_obstacles(&img, &f, 0.5, 2).len(), 3);
    }
}
