//! The route to the slot around the obstacles a follower knows: what turns an obstacle map
//! into time saved.
//!
//! The formation part of the policy steers along the offset to its slot. Around a scattered
//! obstacle a late swerve costs next to nothing, but a row of obstacles too tight to pass
//! must be rounded at one end, and which end is nearer is a fact about the whole row. So the
//! policy's slot features are built from the *navigation offset*: the direction of the first
//! leg of the shortest path to the slot around the known obstacles, with the path's length
//! as its norm. With no known obstacle on the straight line it is exactly `slot - pos`, so a
//! policy trained without obstacles reads the same numbers.
//!
//! The path is computed around one cluster at a time: the obstacles (inflated by
//! [`ROUTE_CLEARANCE`]) whose discs overlap the straight line's first blocking disc
//! transitively, replaced by their convex hull; the shortest path from an outside point to an
//! outside point around a convex polygon runs along tangents and the hull boundary, so it is
//! the shortest of "visible vertex, boundary one way or the other, visible vertex". A second
//! cluster farther along is rounded when the first is behind. Written by hand because no
//! planning crate does this small exact case without a grid, and a grid is too slow for the
//! training loop (one call per agent and step, with estimates that move every step).

use crate::sensor::ObstacleEstimate;
use nalgebra::Vector2;

/// Distance kept from an obstacle's edge: the follower's radius (0.05 m) plus a margin inside
/// the reward's 0.3 m avoidance band, so the route's corners are where the obstacle part
/// would steer anyway.
pub const ROUTE_CLEARANCE: f64 = 0.25;
/// Vertices of the polygon that stands in for each inflated disc (circumscribed, so the
/// polygon contains the disc).
const DISC_VERTICES: usize = 12;

/// Offset whose direction is the first leg of the shortest known-free path from `pos` to
/// `goal` and whose norm is that path's length.
pub fn navigation_offset(
    pos: Vector2<f64>,
    goal: Vector2<f64>,
    obstacles: &[ObstacleEstimate],
) -> Vector2<f64> {
    let direct = goal - pos;
    let radius = |o: &ObstacleEstimate| o.radius + ROUTE_CLEARANCE;
    // The first disc the straight line enters.
    let first = obstacles
        .iter()
        .enumerate()
        .filter_map(|(i, o)| segment_entry(pos, goal, o.center, radius(o)).map(|t| (i, t)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let Some((first, _)) = first else {
        return direct;
    };
    // Its cluster: discs that overlap, transitively.
    let mut cluster = vec![first];
    let mut k = 0;
    while k < cluster.len() {
        let a = &obstacles[cluster[k]];
        for (j, b) in obstacles.iter().enumerate() {
            if !cluster.contains(&j) && (a.center - b.center).norm() < radius(a) + radius(b) {
                cluster.push(j);
            }
        }
        k += 1;
    }
    let step = std::f64::consts::TAU / DISC_VERTICES as f64;
    let grow = 1.0 / (step / 2.0).cos();
    let points: Vec<Vector2<f64>> = cluster
        .iter()
        .flat_map(|&i| {
            let o = &obstacles[i];
            let r = radius(o) * grow;
            (0..DISC_VERTICES).map(move |v| {
                let a = v as f64 * step;
                o.center + Vector2::new(a.cos(), a.sin()) * r
            })
        })
        .collect();
    let hull = convex_hull(points);
    // Inside the hull (in the clearance band, or in a row's concave side): the way out is
    // the nearest point of the boundary, and the route continues from there. Falling back
    // to the straight line here pointed a follower wedged between two wall pieces into the
    // wall, where the classical controller's sliding cancelled out and it stayed for good
    // (16% of its wall episodes never formed, `swarm eval formation`).
    let (start, lead) = if inside(&hull, pos) && !inside(&hull, goal) {
        let exit = nearest_on_boundary(&hull, pos);
        (exit, (exit - pos).norm())
    } else {
        (pos, 0.0)
    };
    let route = if start != pos && sees(&hull, start, goal) {
        Some((goal, (goal - start).norm()))
    } else {
        around_convex(start, goal, &hull)
    };
    match route {
        Some((waypoint, length)) if (waypoint - pos).norm() > 1e-9 => {
            (waypoint - pos).normalize() * (lead + length)
        }
        // The slot inside the hull, or on a vertex: the straight line, and the obstacle part
        // keeps the follower off the obstacle.
        _ => direct,
    }
}

/// Whether `p` is inside the convex polygon `hull` (CCW) or on its boundary.
fn inside(hull: &[Vector2<f64>], p: Vector2<f64>) -> bool {
    hull.len() >= 3 && (0..hull.len()).all(|i| !faces(hull, i, p))
}

/// The point of the boundary of `hull` nearest to `p`, pushed a hair outwards so that it
/// counts as outside.
fn nearest_on_boundary(hull: &[Vector2<f64>], p: Vector2<f64>) -> Vector2<f64> {
    let m = hull.len();
    let mut best = (f64::INFINITY, p, Vector2::zeros());
    for i in 0..m {
        let (a, b) = (hull[i], hull[(i + 1) % m]);
        let e = b - a;
        let t = ((p - a).dot(&e) / e.dot(&e).max(1e-18)).clamp(0.0, 1.0);
        let q = a + e * t;
        let d = (q - p).norm();
        if d < best.0 {
            // CCW polygon: the outward normal of edge a -> b is its right-hand side.
            best = (d, q, Vector2::new(e.y, -e.x).normalize());
        }
    }
    best.1 + best.2 * 1e-6
}

/// Whether the segment from `a` (outside) to `b` misses the interior of `hull`.
fn sees(hull: &[Vector2<f64>], a: Vector2<f64>, b: Vector2<f64>) -> bool {
    // Separating axes: a segment and a convex polygon are disjoint iff their projections
    // onto one of the polygon's edge normals or the segment's normal do not overlap.
    let m = hull.len();
    let separated = |axis: Vector2<f64>| {
        let (lo, hi) = hull
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                let d = v.dot(&axis);
                (l.min(d), h.max(d))
            });
        let (sa, sb) = (a.dot(&axis), b.dot(&axis));
        sa.max(sb) <= lo || sa.min(sb) >= hi
    };
    let d = b - a;
    separated(Vector2::new(-d.y, d.x))
        || (0..m).any(|i| {
            let e = hull[(i + 1) % m] - hull[i];
            separated(Vector2::new(e.y, -e.x))
        })
}

/// Fraction along `a -> b` where the segment first enters the disc, if it does (0 when `a`
/// is inside).
fn segment_entry(a: Vector2<f64>, b: Vector2<f64>, c: Vector2<f64>, r: f64) -> Option<f64> {
    let d = b - a;
    let f = a - c;
    let dd = d.dot(&d);
    if f.norm() <= r {
        return Some(0.0);
    }
    if dd == 0.0 {
        return None;
    }
    let bq = f.dot(&d);
    let disc = bq * bq - dd * (f.dot(&f) - r * r);
    if disc < 0.0 {
        return None;
    }
    let t = (-bq - disc.sqrt()) / dd;
    (0.0..=1.0).contains(&t).then_some(t)
}

fn cross(o: Vector2<f64>, a: Vector2<f64>, b: Vector2<f64>) -> f64 {
    (a - o).perp(&(b - o))
}

/// Counter-clockwise convex hull (Andrew's monotone chain), no collinear vertices.
fn convex_hull(mut p: Vec<Vector2<f64>>) -> Vec<Vector2<f64>> {
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    if p.len() < 3 {
        return p;
    }
    // Lower chain left to right, then upper chain right to left.
    let mut hull: Vec<Vector2<f64>> = Vec::with_capacity(p.len() + 1);
    for chain in [p.clone(), p.into_iter().rev().collect()] {
        let start = hull.len();
        for q in chain {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

/// Whether `p` sees the edge `hull[i] -> hull[i + 1]` from outside (strictly right of it).
fn faces(hull: &[Vector2<f64>], i: usize, p: Vector2<f64>) -> bool {
    cross(hull[i], hull[(i + 1) % hull.len()], p) < 0.0
}

/// The first vertex and length of the shortest path from `a` to `b` around the convex
/// polygon `hull` (CCW); `None` when either end is inside it.
fn around_convex(
    a: Vector2<f64>,
    b: Vector2<f64>,
    hull: &[Vector2<f64>],
) -> Option<(Vector2<f64>, f64)> {
    let m = hull.len();
    if m < 3 {
        return None;
    }
    // A vertex is visible from an outside point when one of its two edges faces the point.
    let visible = |p: Vector2<f64>| -> Vec<usize> {
        (0..m)
            .filter(|&i| faces(hull, i, p) || faces(hull, (i + m - 1) % m, p))
            .collect()
    };
    let (va, vb) = (visible(a), visible(b));
    if va.is_empty() || vb.is_empty() {
        return None;
    }
    // Boundary length from vertex 0 to vertex i, counter-clockwise.
    let mut prefix = vec![0.0; m + 1];
    for i in 0..m {
        prefix[i + 1] = prefix[i] + (hull[(i + 1) % m] - hull[i]).norm();
    }
    let perimeter = prefix[m];
    let mut best: Option<(Vector2<f64>, f64)> = None;
    for &i in &va {
        let lead = (hull[i] - a).norm();
        for &j in &vb {
            let ccw = (prefix[j] - prefix[i]).rem_euclid(perimeter);
            let along = ccw.min(perimeter - ccw);
            let length = lead + along + (b - hull[j]).norm();
            if best.is_none_or(|(_, l)| length < l) {
                best = Some((hull[i], length));
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(x: f64, y: f64, r: f64) -> ObstacleEstimate {
        ObstacleEstimate {
            center: Vector2::new(x, y),
            radius: r,
        }
    }

    #[test]
    fn a_clear_line_is_the_plain_offset() {
        let pos = Vector2::new(0.0, 0.0);
        let goal = Vector2::new(3.0, 1.0);
        // Beside the line, and behind the follower.
        let obs = [est(1.5, 2.0, 0.25), est(-1.0, 0.0, 0.25)];
        assert_eq!(navigation_offset(pos, goal, &obs), goal - pos);
        assert_eq!(navigation_offset(pos, goal, &[]), goal - pos);
    }

    #[test]
    fn one_disc_matches_the_tangent_arc_tangent_length() {
        // Goal and start 2 m either side of a disc of radius 0.5 (inflated): the shortest
        // path is tangent + arc + tangent = 2 sqrt(d^2 - R^2) + R (pi - 2 acos(R / d)).
        let r = 0.25;
        let big_r = r + ROUTE_CLEARANCE;
        let d: f64 = 2.0;
        let pos = Vector2::new(-d, 0.0);
        let goal = Vector2::new(d, 0.0);
        let v = navigation_offset(pos, goal, &[est(0.0, 0.0, r)]);
        let exact = 2.0 * (d * d - big_r * big_r).sqrt()
            + big_r * (std::f64::consts::PI - 2.0 * (big_r / d).acos());
        // The 12-gon is circumscribed: a little longer than the circle, never shorter.
        assert!(
            v.norm() >= exact - 1e-9 && v.norm() < exact * 1.01,
            "{} vs {exact}",
            v.norm()
        );
        // The first leg points off the line by about the tangent angle.
        let angle = v.y.atan2(v.x).abs();
        let tangent = (big_r / d).asin();
        assert!((angle - tangent).abs() < 0.08, "{angle} vs {tangent}");
    }

    #[test]
    fn a_row_is_rounded_at_its_nearer_end() {
        // A row of touching discs across the x axis, shifted up: the way round is below.
        let row: Vec<ObstacleEstimate> = (0..6)
            .map(|i| est(1.5, 0.6 + (i as f64 - 2.5) * 0.55, 0.25))
            .collect();
        let pos = Vector2::new(0.0, 0.0);
        let goal = Vector2::new(3.0, 0.0);
        let v = navigation_offset(pos, goal, &row);
        assert!(v.y < 0.0, "{v:?}");
        // Lower end at y = 0.6 - 1.375 - 0.5 = -1.275: at least the two legs to it.
        let corner = Vector2::new(1.5, -1.275);
        let lower = (corner - pos).norm() + (goal - corner).norm();
        assert!(
            v.norm() >= lower - 1e-9 && v.norm() < lower + 0.3,
            "{}",
            v.norm()
        );
        // Only the middle of the row within sensing range: the path rounds that part instead.
        let seen = &row[1..4];
        let w = navigation_offset(pos, goal, seen);
        assert!(w.norm() < v.norm());
    }

    #[test]
    fn inside_a_hull_the_route_leaves_by_the_nearest_side() {
        let goal = Vector2::new(3.0, 0.0);
        // In the clearance band of a disc just ahead, a little below the line: the way
        // round is below, and it starts sideways rather than into the disc.
        let pos = Vector2::new(0.0, -0.1);
        let v = navigation_offset(pos, goal, &[est(0.3, 0.0, 0.25)]);
        assert!(v.y < 0.0 && v.y.abs() > v.x.abs(), "{v:?}");
        assert!(v.norm() > (goal - pos).norm(), "a detour is longer: {v:?}");
        // Wedged in the pocket between two pieces of a row across the way (the row's
        // hull contains the follower): out towards the start side first, not into the row.
        let row: Vec<ObstacleEstimate> = (0..4)
            .map(|i| est(1.5, (i as f64 - 1.5) * 0.55, 0.25))
            .collect();
        let wedged = Vector2::new(1.2, 0.0);
        let w = navigation_offset(wedged, goal, &row);
        assert!(w.x <= 0.0, "into the row: {w:?}");
        // Leaving the band with a clear line to the goal: the goal itself.
        let beside = Vector2::new(0.3, -0.45);
        let u = navigation_offset(beside, Vector2::new(3.0, -0.6), &[est(0.3, 0.0, 0.25)]);
        assert!(u.x > 0.0, "{u:?}");
        // The slot itself inside the hull: the straight line.
        let slot = Vector2::new(1.5, 0.0);
        assert_eq!(navigation_offset(wedged, slot, &row), slot - wedged);
    }

    #[test]
    fn a_segment_sees_past_a_polygon_or_not() {
        let sq: Vec<Vector2<f64>> = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
            .iter()
            .map(|&(x, y)| Vector2::new(x, y))
            .collect();
        let p = |x: f64, y: f64| Vector2::new(x, y);
        assert!(sees(&sq, p(-1.0, 2.0), p(2.0, 2.0)));
        assert!(!sees(&sq, p(-1.0, 0.5), p(2.0, 0.5)));
        assert!(sees(&sq, p(-1.0, 1.5), p(0.0, 3.0)));
        assert!(!sees(&sq, p(-1.0, -1.0), p(2.0, 2.0)));
    }

    #[test]
    fn hull_is_counter_clockwise_and_convex() {
        let pts: Vec<Vector2<f64>> = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.5, 0.5)]
            .iter()
            .map(|&(x, y)| Vector2::new(x, y))
            .collect();
        let h = convex_hull(pts);
        assert_eq!(h.len(), 4);
        for i in 0..4 {
            assert!(cross(h[i], h[(i + 1) % 4], h[(i + 2) % 4]) > 0.0);
        }
    }
}
