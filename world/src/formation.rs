//! Formation patterns for any swarm size and the Hausdorff formation error.
//!
//! Pattern rule (the paper's Figure 2 shows polygons; sizes below 3 and above what one ring
//! holds are our choice): N >= 3: a regular N-gon of radius R centred on the target, vertex k
//! at angle pi/2 + 2*pi*k/N, as long as its sides are at least `min_spacing` long (with
//! R = 0.5 m and 0.3 m, up to N = 10: the paper's sizes 3..8 are untouched); beyond, the
//! fewest concentric rings of radii R, R + s, R + 2s, ... (s = `min_spacing`) that hold N with
//! sides of at least s, the N slots shared among the rings in proportion to what each holds
//! (largest remainders), each ring a regular polygon with its vertex 0 at pi/2 (N = 64: 9 +
//! 13 + 18 + 24 on rings of 0.5, 0.8, 1.1 and 1.4 m). N = 2: two points at target +- (R, 0); N = 1:
//! the target itself. Slots never come closer than `min_spacing`, which the configuration
//! keeps above what the safety layer holds two followers apart.
//! The error is the Hausdorff distance between the live followers and the pattern placed at
//! the target (not centred: reaching the target is part of forming), so it needs no slot
//! assignment.

use ipc_types::config::FormationConfig;
use nalgebra::Vector2;

/// The pattern's geometry: the paper's ring radius and the least distance between slots.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shape {
    /// Radius of the (innermost) ring, metres.
    pub radius: f64,
    /// Least distance between two slots, metres.
    pub min_spacing: f64,
}

impl Shape {
    /// The shape `formation` configures.
    pub fn of(formation: &FormationConfig) -> Self {
        Self {
            radius: formation.radius,
            min_spacing: formation.min_slot_spacing,
        }
    }
}

/// Most vertices of a regular polygon of `radius` with sides of at least `spacing`.
fn ring_capacity(radius: f64, spacing: f64) -> usize {
    if spacing >= 2.0 * radius {
        return 2;
    }
    (std::f64::consts::PI / (spacing / (2.0 * radius)).asin()).floor() as usize
}

/// The rings of the pattern for `n >= 3`: (radius, slots on it), innermost first.
pub fn rings(n: usize, shape: Shape) -> Vec<(f64, usize)> {
    if n <= ring_capacity(shape.radius, shape.min_spacing).max(3) {
        return vec![(shape.radius, n)];
    }
    let mut caps: Vec<(f64, usize)> = Vec::new();
    while caps.iter().map(|c| c.1).sum::<usize>() < n {
        let r = shape.radius + caps.len() as f64 * shape.min_spacing;
        caps.push((r, ring_capacity(r, shape.min_spacing)));
    }
    // Largest-remainder shares of n in proportion to the capacities (each share is at most
    // its ring's capacity because the capacities sum to at least n).
    let total: usize = caps.iter().map(|c| c.1).sum();
    let exact: Vec<f64> = caps
        .iter()
        .map(|c| n as f64 * c.1 as f64 / total as f64)
        .collect();
    let mut counts: Vec<usize> = exact.iter().map(|e| e.floor() as usize).collect();
    let mut order: Vec<usize> = (0..caps.len()).collect();
    order.sort_by(|&a, &b| (exact[b] - exact[b].floor()).total_cmp(&(exact[a] - exact[a].floor())));
    let mut left = n - counts.iter().sum::<usize>();
    for k in order {
        if left == 0 {
            break;
        }
        if counts[k] < caps[k].1 {
            counts[k] += 1;
            left -= 1;
        }
    }
    caps.iter().zip(counts).map(|(c, k)| (c.0, k)).collect()
}

/// The desired positions for `n` followers around `target`.
pub fn pattern(n: usize, target: Vector2<f64>, shape: Shape) -> Vec<Vector2<f64>> {
    match n {
        0 => Vec::new(),
        1 => vec![target],
        2 => vec![
            target + Vector2::new(shape.radius, 0.0),
            target - Vector2::new(shape.radius, 0.0),
        ],
        _ => rings(n, shape)
            .into_iter()
            .flat_map(|(radius, k)| {
                (0..k).map(move |j| {
                    let a = std::f64::consts::FRAC_PI_2
                        + 2.0 * std::f64::consts::PI * j as f64 / k as f64;
                    target + radius * Vector2::new(a.cos(), a.sin())
                })
            })
            .collect(),
    }
}

/// The distance from the target to the pattern's farthest slot for `n`.
pub fn outer_radius(n: usize, shape: Shape) -> f64 {
    match n {
        0 | 1 => 0.0,
        2 => shape.radius,
        _ => rings(n, shape).last().map_or(shape.radius, |r| r.0),
    }
}

/// The slot of the follower of `rank` (its index among the live ids, ascending) in the
/// pattern for `n`: the membership rule every follower can apply alone.
pub fn slot(n: usize, rank: usize, target: Vector2<f64>, shape: Shape) -> Vector2<f64> {
    let p = pattern(n.max(1), target, shape);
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
pub fn formation_error(positions: &[Vector2<f64>], target: Vector2<f64>, shape: Shape) -> f64 {
    hausdorff(positions, &pattern(positions.len(), target, shape))
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER: Shape = Shape {
        radius: 0.5,
        min_spacing: 0.3,
    };

    #[test]
    fn patterns_have_the_documented_shape() {
        let t = Vector2::new(3.0, -3.0);
        for n in 1..=64 {
            let p = pattern(n, t, PAPER);
            assert_eq!(p.len(), n);
            let c: Vector2<f64> = p.iter().sum::<Vector2<f64>>() / n as f64;
            assert!(
                (c - t).norm() < 1e-9,
                "pattern for {n} is centred on the target"
            );
            if (2..=10).contains(&n) {
                for q in &p {
                    assert!(((q - t).norm() - 0.5).abs() < 1e-12);
                }
            }
        }
        let tri = pattern(
            3,
            Vector2::zeros(),
            Shape {
                radius: 1.0,
                ..PAPER
            },
        );
        assert!((tri[0] - Vector2::new(0.0, 1.0)).norm() < 1e-12);
        // The paper's sizes are the regular polygons of radius 0.5 m, vertex 0 on top.
        for n in 3..=8 {
            let p = pattern(n, t, PAPER);
            for (k, q) in p.iter().enumerate() {
                let a =
                    std::f64::consts::FRAC_PI_2 + 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                assert!((q - (t + 0.5 * Vector2::new(a.cos(), a.sin()))).norm() < 1e-12);
            }
        }
        assert_eq!(
            rings(64, PAPER).iter().map(|r| r.1).collect::<Vec<_>>(),
            [9, 13, 18, 24]
        );
        assert!((outer_radius(64, PAPER) - 1.4).abs() < 1e-12);
        assert_eq!(rings(10, PAPER), [(0.5, 10)]);
        assert_eq!(outer_radius(8, PAPER), 0.5);
    }

    #[test]
    fn slots_keep_the_minimum_spacing_for_every_size() {
        for n in 1..=64 {
            let p = pattern(n, Vector2::zeros(), PAPER);
            let mut closest = f64::INFINITY;
            for i in 0..n {
                for j in i + 1..n {
                    closest = closest.min((p[i] - p[j]).norm());
                }
            }
            assert!(closest >= PAPER.min_spacing - 1e-12, "N = {n}: {closest}");
        }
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
        let mut p = pattern(7, t, PAPER);
        p.reverse();
        assert!(formation_error(&p, t, PAPER) < 1e-12);
        // One follower 0.2 m off its slot: the sides are 2 R sin(pi/7) = 0.43 m, so the
        // nearest slot to it and the nearest follower to its empty slot are both 0.2 m away.
        let q = p.clone();
        p[2] += Vector2::new(0.2, 0.0);
        assert!((formation_error(&p, t, PAPER) - 0.2).abs() < 1e-12);
        // The same follower on its neighbour's slot: nobody is off a slot, but its own slot
        // is empty, a side away from the nearest follower.
        let mut on_neighbour = q.clone();
        on_neighbour[2] = q[3];
        let side = 2.0 * PAPER.radius * (std::f64::consts::PI / 7.0).sin();
        assert!((formation_error(&on_neighbour, t, PAPER) - side).abs() < 1e-12);
    }
}
