//! Formation patterns for any swarm size and the Hausdorff formation error.
//!
//! Pattern rule (the paper's Figure 2 shows polygons; sizes below 3 are our choice):
//! N >= 3: regular N-gon of radius R centred on the target, vertex k at angle
//! pi/2 + 2*pi*k/N; N = 2: two points at target +- (R, 0); N = 1: the target itself.
//! The error is the Hausdorff distance between the live followers and the pattern placed at
//! the target (not centred: reaching the target is part of forming), so it needs no slot
//! assignment.

use nalgebra::Vector2;

/// The desired positions for `n` followers around `target`.
pub fn pattern(n: usize, target: Vector2<f64>, radius: f64) -> Vec<Vector2<f64>> {
    match n {
        0 => Vec::new(),
        1 => vec![target],
        2 => vec![
            target + Vector2::new(radius, 0.0),
            target - Vector2::new(radius, 0.0),
        ],
        _ => (0..n)
            .map(|k| {
                let a =
                    std::f64::consts::FRAC_PI_2 + 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                target + radius * Vector2::new(a.cos(), a.sin())
            })
            .collect(),
    }
}

/// The slot of the follower of `rank` (its index among the live ids, ascending) in the
/// pattern for `n`: the membership rule every follower can apply alone.
pub fn slot(n: usize, rank: usize, target: Vector2<f64>, radius: f64) -> Vector2<f64> {
    let p = pattern(n.max(1), target, radius);
    p[rank.min(p.len() - 1)]
}

/// Directed Hausdorff distance `max_{p in a} min_{q in b} |p - q|` (0 for empty `a`,
/// infinite for empty `b` and non-empty `a`).
pub fn directed_hausdorff(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> f64 {
    a.iter()
        .map(|p| {
            b.iter()
                .map(|q| (p - q).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max)
}

/// Symmetric Hausdorff distance.
pub fn hausdorff(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> f64 {
    directed_hausdorff(a, b).max(directed_hausdorff(b, a))
}

/// Formation error of the live followers' positions against the pattern for their count.
pub fn formation_error(positions: &[Vector2<f64>], target: Vector2<f64>, radius: f64) -> f64 {
    hausdorff(positions, &pattern(positions.len(), target, radius))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_have_the_documented_shape() {
        let t = Vector2::new(3.0, -3.0);
        for n in 1..=64 {
            let p = pattern(n, t, 0.5);
            assert_eq!(p.len(), n);
            let c: Vector2<f64> = p.iter().sum::<Vector2<f64>>() / n as f64;
            assert!(
                (c - t).norm() < 1e-9,
                "pattern for {n} is centred on the target"
            );
            if n >= 2 {
                for q in &p {
                    assert!(((q - t).norm() - 0.5).abs() < 1e-12);
                }
            }
        }
        let tri = pattern(3, Vector2::zeros(), 1.0);
        assert!((tri[0] - Vector2::new(0.0, 1.0)).norm() < 1e-12);
    }

    #[test]
    fn hausdorff_on_known_sets() {
        let a = [Vector2::new(0.0, 0.0), Vector2::new(1.0, 0.0)];
        let b = [
            Vector2::new(0.0, 0.0),
            Vector2::new(1.0, 0.0),
            Vector2::new(0.0, 3.0),
        ];
        assert_eq!(directed_hausdorff(&a, &b), 0.0);
        assert_eq!(directed_hausdorff(&b, &a), 3.0);
        assert_eq!(hausdorff(&a, &b), 3.0);
        assert_eq!(hausdorff(&a, &a), 0.0);
        // Shift by (0.3, 0.4): every point is 0.5 away from its twin.
        let s: Vec<_> = a.iter().map(|p| p + Vector2::new(0.3, 0.4)).collect();
        assert!((hausdorff(&a, &s) - 0.5).abs() < 1e-12);
        assert_eq!(hausdorff(&[], &[]), 0.0);
    }

    #[test]
    fn formation_error_is_zero_on_the_pattern_in_any_order() {
        let t = Vector2::new(-3.0, 3.0);
        let mut p = pattern(7, t, 0.5);
        p.reverse();
        assert!(formation_error(&p, t, 0.5) < 1e-12);
        p[2] += Vector2::new(0.2, 0.0);
        assert!((formation_error(&p, t, 0.5) - 0.2).abs() < 0.2);
        assert!(formation_error(&p, t, 0.5) > 0.05);
    }
}
