//! Plane geometry for Needle Master in canvas pixels: points, polygons, and the three tests the
//! game needs (point strictly inside a polygon, segment touching a closed polygon, two convex
//! polygons overlapping), with the semantics of shapely's `contains` and `intersects` that the
//! reference uses.
//!
//! Coordinates here are whatever the caller passes (the simulator uses screen pixels, y from
//! the top); nothing here knows about gates, tissue or rendering.

/// A point or vector in canvas pixels.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
}

impl Point {
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }

    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }
}

/// z component of (b − a) × (c − a): > 0 when c is left of a→b in a y-up frame.
fn orient(a: Point, b: Point, c: Point) -> f64 {
    (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x)
}

/// Whether `p` lies on the closed segment a–b.
fn on_segment(a: Point, b: Point, p: Point) -> bool {
    orient(a, b, p) == 0.0
        && p.x >= a.x.min(b.x)
        && p.x <= a.x.max(b.x)
        && p.y >= a.y.min(b.y)
        && p.y <= a.y.max(b.y)
}

/// Whether the closed segments a–b and c–d share a point.
pub fn segments_intersect(a: Point, b: Point, c: Point, d: Point) -> bool {
    let d1 = orient(c, d, a);
    let d2 = orient(c, d, b);
    let d3 = orient(a, b, c);
    let d4 = orient(a, b, d);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    on_segment(c, d, a) || on_segment(c, d, b) || on_segment(a, b, c) || on_segment(a, b, d)
}

/// A simple polygon given by its vertices (implicitly closed), with its bounding box cached.
#[derive(Debug, Clone, PartialEq)]
pub struct Polygon {
    vertices: Vec<Point>,
    min: Point,
    max: Point,
}

impl Polygon {
    /// A polygon over `vertices`; a repeated closing vertex is dropped. The caller guarantees
    /// at least three finite vertices.
    pub fn new(mut vertices: Vec<Point>) -> Self {
        if vertices.len() > 3 && vertices.first() == vertices.last() {
            vertices.pop();
        }
        let mut min = Point::new(f64::INFINITY, f64::INFINITY);
        let mut max = Point::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
        for v in &vertices {
            min = Point::new(min.x.min(v.x), min.y.min(v.y));
            max = Point::new(max.x.max(v.x), max.y.max(v.y));
        }
        Self { vertices, min, max }
    }

    pub fn vertices(&self) -> &[Point] {
        &self.vertices
    }

    /// Mean of the vertices.
    pub fn centroid_of_vertices(&self) -> Point {
        let n = self.vertices.len().max(1) as f64;
        let (sx, sy) = self
            .vertices
            .iter()
            .fold((0.0, 0.0), |(sx, sy), v| (sx + v.x, sy + v.y));
        Point::new(sx / n, sy / n)
    }

    fn edges(&self) -> impl Iterator<Item = (Point, Point)> + '_ {
        let n = self.vertices.len();
        (0..n).map(move |i| (self.vertices[i], self.vertices[(i + 1) % n]))
    }

    fn in_bounds(&self, p: Point) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }

    fn on_boundary(&self, p: Point) -> bool {
        self.edges().any(|(a, b)| on_segment(a, b, p))
    }

    /// Even–odd crossing test; boundary points give either answer.
    fn crossing_inside(&self, p: Point) -> bool {
        let mut inside = false;
        for (a, b) in self.edges() {
            if (a.y > p.y) != (b.y > p.y) {
                let x_at = a.x + (p.y - a.y) / (b.y - a.y) * (b.x - a.x);
                if p.x < x_at {
                    inside = !inside;
                }
            }
        }
        inside
    }

    /// Whether `p` lies in the interior (shapely `contains`: boundary points are outside).
    pub fn contains(&self, p: Point) -> bool {
        self.in_bounds(p) && !self.on_boundary(p) && self.crossing_inside(p)
    }

    /// Whether `p` lies in the closed polygon (interior or boundary).
    pub fn covers(&self, p: Point) -> bool {
        self.in_bounds(p) && (self.on_boundary(p) || self.crossing_inside(p))
    }

    /// Whether the closed segment a–b shares a point with the closed polygon (shapely
    /// `intersects`); a degenerate segment is a point.
    pub fn intersects_segment(&self, a: Point, b: Point) -> bool {
        let seg_min = Point::new(a.x.min(b.x), a.y.min(b.y));
        let seg_max = Point::new(a.x.max(b.x), a.y.max(b.y));
        if seg_max.x < self.min.x
            || seg_min.x > self.max.x
            || seg_max.y < self.min.y
            || seg_min.y > self.max.y
        {
            return false;
        }
        self.covers(a)
            || self.covers(b)
            || self.edges().any(|(c, d)| segments_intersect(a, b, c, d))
    }

    /// Whether two polygons share a point (exact for any simple polygons: an edge crossing,
    /// or one containing a vertex of the other).
    pub fn intersects(&self, other: &Polygon) -> bool {
        if self.max.x < other.min.x
            || other.max.x < self.min.x
            || self.max.y < other.min.y
            || other.max.y < self.min.y
        {
            return false;
        }
        self.edges()
            .any(|(a, b)| other.edges().any(|(c, d)| segments_intersect(a, b, c, d)))
            || self.vertices.first().is_some_and(|&v| other.covers(v))
            || other.vertices.first().is_some_and(|&v| self.covers(v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Polygon {
        Polygon::new(vec![
            Point::new(0.0, 0.0),
            Point::new(10.0, 0.0),
            Point::new(10.0, 10.0),
            Point::new(0.0, 10.0),
        ])
    }

    #[test]
    fn contains_excludes_boundary_covers_includes_it() {
        let s = square();
        assert!(s.contains(Point::new(5.0, 5.0)));
        assert!(!s.contains(Point::new(10.0, 5.0)));
        assert!(s.covers(Point::new(10.0, 5.0)));
        assert!(!s.contains(Point::new(11.0, 5.0)));
        assert!(!s.covers(Point::new(-0.1, 5.0)));
    }

    #[test]
    fn closing_vertex_is_dropped_and_concave_shapes_work() {
        let p = Polygon::new(vec![
            Point::new(0.0, 0.0),
            Point::new(10.0, 0.0),
            Point::new(10.0, 10.0),
            Point::new(5.0, 2.0),
            Point::new(0.0, 10.0),
            Point::new(0.0, 0.0),
        ]);
        assert_eq!(p.vertices().len(), 5);
        assert!(p.contains(Point::new(1.0, 1.0)));
        assert!(!p.contains(Point::new(5.0, 8.0)));
    }

    #[test]
    fn segment_tests_cover_crossing_touching_and_inside() {
        let s = square();
        assert!(s.intersects_segment(Point::new(-5.0, 5.0), Point::new(15.0, 5.0)));
        assert!(s.intersects_segment(Point::new(2.0, 2.0), Point::new(3.0, 3.0)));
        assert!(s.intersects_segment(Point::new(-5.0, 10.0), Point::new(0.0, 10.0)));
        assert!(!s.intersects_segment(Point::new(-5.0, 11.0), Point::new(15.0, 11.0)));
        assert!(!s.intersects_segment(Point::new(11.0, 0.0), Point::new(20.0, 20.0)));
        assert!(s.intersects_segment(Point::new(5.0, 5.0), Point::new(5.0, 5.0)));
    }

    #[test]
    fn polygon_overlap() {
        let a = square();
        let shift = |dx: f64| {
            Polygon::new(
                a.vertices()
                    .iter()
                    .map(|v| Point::new(v.x + dx, v.y + 1.0))
                    .collect::<Vec<_>>(),
            )
        };
        assert!(a.intersects(&shift(5.0)));
        assert!(!a.intersects(&shift(10.5)));
        let inner = Polygon::new(vec![
            Point::new(2.0, 2.0),
            Point::new(3.0, 2.0),
            Point::new(3.0, 3.0),
        ]);
        assert!(a.intersects(&inner) && inner.intersects(&a));
    }
}
