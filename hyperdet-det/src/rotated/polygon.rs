//! Convex polygons in the plane: signed area and the intersection of two convex polygons
//! (Sutherland-Hodgman clipping of one by each edge of the other).

/// A point `[x, y]`.
pub type Point = [f64; 2];

/// Twice the signed area, positive for counter-clockwise vertices (shoelace formula).
pub fn signed_area2(poly: &[Point]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let [x0, y0] = poly[i];
            let [x1, y1] = poly[(i + 1) % n];
            x0 * y1 - x1 * y0
        })
        .sum()
}

/// The area of a simple polygon (either orientation).
pub fn area(poly: &[Point]) -> f64 {
    signed_area2(poly).abs() / 2.0
}

/// `(b - a) x (p - a)`: positive when `p` is left of the directed line `a -> b`.
fn cross(a: Point, b: Point, p: Point) -> f64 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

/// The vertices counter-clockwise (reversed when given clockwise).
pub fn counter_clockwise(poly: &[Point]) -> Vec<Point> {
    let mut v = poly.to_vec();
    if signed_area2(&v) < 0.0 {
        v.reverse();
    }
    v
}

/// The intersection of two convex polygons, counter-clockwise; empty when they do not overlap
/// in a region of positive area. Either input orientation is accepted.
pub fn convex_intersection(subject: &[Point], clip: &[Point]) -> Vec<Point> {
    if subject.len() < 3 || clip.len() < 3 {
        return Vec::new();
    }
    let clip = counter_clockwise(clip);
    let mut out = counter_clockwise(subject);
    for i in 0..clip.len() {
        if out.is_empty() {
            break;
        }
        let a = clip[i];
        let b = clip[(i + 1) % clip.len()];
        let input = std::mem::take(&mut out);
        for j in 0..input.len() {
            let p = input[j];
            let q = input[(j + 1) % input.len()];
            let dp = cross(a, b, p);
            let dq = cross(a, b, q);
            // Inside = on or left of the edge: a shared edge keeps its points.
            if dp >= 0.0 {
                out.push(p);
            }
            if (dp >= 0.0) != (dq >= 0.0) {
                let t = dp / (dp - dq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_and_orientation() {
        let sq = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]];
        assert_eq!(signed_area2(&sq), 8.0);
        let mut cw = sq;
        cw.reverse();
        assert_eq!(area(&cw), 4.0);
        assert_eq!(counter_clockwise(&cw), sq.to_vec());
    }

    #[test]
    fn clipping_two_offset_squares() {
        let a = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]];
        let b = [[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0]];
        assert!((area(&convex_intersection(&a, &b)) - 1.0).abs() < 1e-12);
        let far = [[5.0, 5.0], [6.0, 5.0], [6.0, 6.0], [5.0, 6.0]];
        assert_eq!(area(&convex_intersection(&a, &far)), 0.0);
    }
}
