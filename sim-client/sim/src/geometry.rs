//! The static sea: obstacles as parry2d shapes (islands as convex polygons,
//! rocks as balls), the HVU's waypoint path, the named benchmark layouts and the
//! seeded procedural ones, and the two geometric queries the step needs: line of
//! sight (a ray cast against every obstacle) and push-out (a boat never ends a
//! step inside an obstacle), and the chart's polar clearance scan. The ray
//! queries first run cheap conservative tests (a bounding box, the hull's
//! vertices to one side, the rays within an obstacle's angular width) and
//! leave every case they cannot settle to parry's exact cast, so the
//! answers are the exact casts' to the bit (a test compares them); the
//! planner's rollouts spend much of their time here
//! (`benches/planner_decision.rs`).
//!
//! Math type: the simulator's own code uses glam's `Vec2` (re-exported by
//! parry2d 0.31, which is built on glam), so no conversion happens at the parry
//! boundary; `domain::Vec2` is produced only when observations are written.

use parry2d::math::Vector as V2;
use parry2d::query::{PointQuery, Ray, RayCast};
use std::sync::Arc;

use parry2d::shape::{Ball, ConvexPolygon, Polyline};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Distance a pushed-out boat is left clear of the obstacle surface, m.
const PUSH_OUT_SLACK_M: f32 = 0.05;

/// How far outside a shape's vertices a segment must pass for the cheap
/// tests ([`segment_clear_of`], [`segment_box_clear_of`]) to skip the exact
/// query, m: far more than f32 rounding at the sea's coordinates (under a
/// millimetre) or parry's GJK tolerance, so a skipped query is one whose
/// exact answer is a miss, and every answer is the exact query's.
const CHEAP_TEST_SLACK_M: f32 = 0.5;

/// The angular slack of the clearance scan's test of which rays can meet
/// an obstacle's bounding circle, rad: about 6 mm a metre out, many times
/// the rounding of the angles it compares.
const CHEAP_TEST_SLACK_RAD: f32 = 0.01;

/// Which obstacles and HVU path an episode uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum LayoutConfig {
    /// One of the fixed benchmark layouts (same map every episode).
    Named(NamedLayout),
    /// A new map every episode, drawn from the episode seed.
    Procedural(ProceduralLayout),
    /// A user's own waters, written in a scenario file: the same obstacles
    /// and route every episode.
    Fixed(FixedLayout),
}

impl Default for LayoutConfig {
    fn default() -> Self {
        LayoutConfig::Procedural(ProceduralLayout::default())
    }
}

impl LayoutConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        match self {
            LayoutConfig::Named(_) => Ok(()),
            LayoutConfig::Procedural(p) => p.validate(),
            LayoutConfig::Fixed(f) => f.validate(),
        }
    }
}

/// A fixed layout in local metres: x east, y north, the sea spanning
/// `[0, sea_size_m]` on both axes. Islands may be any simple polygon
/// (convex or not, either winding); GeoJSON coastlines are read into
/// `islands` by [`crate::scenario`] when the file is loaded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FixedLayout {
    /// The HVU's waypoints, start first, m; at least two.
    pub route: Vec<[f32; 2]>,
    /// Islands and coastline: polygons, m.
    #[serde(default)]
    pub islands: Vec<IslandConfig>,
    /// Rocks: circles, m.
    #[serde(default)]
    pub rocks: Vec<RockConfig>,
    /// Coastlines to read from GeoJSON files (resolved when the scenario
    /// file is loaded; a config that still holds one cannot run).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub geojson: Vec<GeoJsonImport>,
}

/// One island or stretch of coast: a simple polygon (no edge crosses
/// another), given once around without repeating the first vertex.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IslandConfig {
    /// What the user calls it (shown in errors), may be empty.
    #[serde(default)]
    pub name: String,
    /// Vertices, m.
    pub points: Vec<[f32; 2]>,
}

/// One rock: a circle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RockConfig {
    /// Centre, m.
    pub center: [f32; 2],
    /// Radius, m.
    pub radius_m: f32,
}

/// A GeoJSON file of Polygon and MultiPolygon features (WGS84 longitude,
/// latitude) read as islands: each polygon's outer ring becomes one island
/// (holes, lakes inside land, are ignored). Projection: a local tangent
/// plane at the origin, `x = R (lon - lon0) cos(lat0)`, `y = R (lat - lat0)`
/// with R = 6,371,008.8 m (the mean Earth radius), placed so the origin sits
/// at `origin_m` in the sea; within 10 km of the origin its distances are
/// off by under 0.1% below 60 degrees of latitude.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GeoJsonImport {
    /// The file, relative to the scenario file.
    pub path: String,
    /// Latitude of the origin, deg (north positive).
    pub origin_lat_deg: f64,
    /// Longitude of the origin, deg (east positive).
    pub origin_lon_deg: f64,
    /// Where the origin lies in the sea, m.
    pub origin_m: [f32; 2],
}

/// The signed area of a polygon (positive when counter-clockwise), m^2.
pub fn signed_area(points: &[V2]) -> f32 {
    let n = points.len();
    (0..n)
        .map(|i| points[i].perp_dot(points[(i + 1) % n]))
        .sum::<f32>()
        / 2.0
}

/// A file's `[x, y]` pairs as the simulator's vectors.
pub fn points(pairs: &[[f32; 2]]) -> Vec<V2> {
    pairs.iter().map(|p| v(p[0], p[1])).collect()
}

/// The corners (lowest, highest) of the box around `points`; an empty
/// slice gives an empty box (lowest above highest).
pub fn bounds(points: &[V2]) -> (V2, V2) {
    points
        .iter()
        .fold((V2::splat(f32::MAX), V2::splat(f32::MIN)), |(lo, hi), p| {
            (lo.min(*p), hi.max(*p))
        })
}

/// Whether `p` lies inside the polygon `points` (either winding; even-odd
/// rule).
pub fn point_in_polygon(p: V2, points: &[V2]) -> bool {
    let n = points.len();
    let mut inside = false;
    for i in 0..n {
        let (a, b) = (points[i], points[(i + 1) % n]);
        if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) / (b.y - a.y) * (b.x - a.x) {
            inside = !inside;
        }
    }
    inside
}

/// Whether a polygon (either winding) is convex, collinear vertices allowed.
pub fn is_convex(points: &[V2]) -> bool {
    let n = points.len();
    let mut sign = 0.0f32;
    for i in 0..n {
        let (a, b, c) = (points[i], points[(i + 1) % n], points[(i + 2) % n]);
        let cross = (b - a).perp_dot(c - b);
        if cross.abs() <= 1e-6 * (b - a).length() * (c - b).length() {
            continue;
        }
        if sign == 0.0 {
            sign = cross.signum();
        } else if cross.signum() != sign {
            return false;
        }
    }
    true
}

/// Whether the segments `a0 -> a1` and `b0 -> b1` cross or touch.
pub fn segments_intersect(a0: V2, a1: V2, b0: V2, b1: V2) -> bool {
    let orient = |p: V2, q: V2, r: V2| (q - p).perp_dot(r - p);
    let on = |p: V2, q: V2, r: V2| {
        r.x >= p.x.min(q.x) && r.x <= p.x.max(q.x) && r.y >= p.y.min(q.y) && r.y <= p.y.max(q.y)
    };
    let (d1, d2) = (orient(b0, b1, a0), orient(b0, b1, a1));
    let (d3, d4) = (orient(a0, a1, b0), orient(a0, a1, b1));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    (d1 == 0.0 && on(b0, b1, a0))
        || (d2 == 0.0 && on(b0, b1, a1))
        || (d3 == 0.0 && on(a0, a1, b0))
        || (d4 == 0.0 && on(a0, a1, b1))
}

/// The first pair of edges of a closed polygon that cross (edge `i` runs
/// from vertex `i` to `i + 1`), edges that share a vertex excepted; found
/// through the edges' bounding-volume tree, so a 10,000-vertex coastline
/// takes milliseconds.
pub fn self_intersection(points: &[V2]) -> Option<(usize, usize)> {
    let n = points.len();
    if n < 4 {
        return None;
    }
    let line = closed_polyline(points.to_vec());
    let mut found: Option<(usize, usize)> = None;
    let mut workspace = parry2d::partitioning::BvhWorkspace::default();
    line.bvh()
        .traverse_bvtt_single_tree::<false>(&mut workspace, &mut |i, j| {
            let (i, j) = (i.min(j) as usize, i.max(j) as usize);
            if found.is_some() || i == j || j == i + 1 || (i == 0 && j == n - 1) {
                return;
            }
            let (a, b) = (line.segment(i as u32), line.segment(j as u32));
            if segments_intersect(a.a, a.b, b.a, b.b) {
                found = Some((i, j));
            }
        });
    found
}

fn closed_polyline(points: Vec<V2>) -> Polyline {
    let n = points.len() as u32;
    let indices = (0..n).map(|i| [i, (i + 1) % n]).collect();
    Polyline::new(points, Some(indices))
}

impl FixedLayout {
    fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field: String, reason: String| Err(ConfigError::Layout { field, reason });
        if !self.geojson.is_empty() {
            return bad(
                "layout.Fixed.geojson".into(),
                "is read when a scenario file is loaded (sim::scenario); load the file with it"
                    .into(),
            );
        }
        if self.route.len() < 2 {
            return bad(
                "layout.Fixed.route".into(),
                format!("needs at least two waypoints, has {}", self.route.len()),
            );
        }
        let finite = |p: &[f32; 2]| p[0].is_finite() && p[1].is_finite();
        for (i, w) in self.route.iter().enumerate() {
            if !finite(w) {
                return bad(format!("layout.Fixed.route[{i}]"), "must be finite".into());
            }
            if i > 0 && v(w[0], w[1]).distance(v(self.route[i - 1][0], self.route[i - 1][1])) < 1.0
            {
                return bad(
                    format!("layout.Fixed.route[{i}]"),
                    "repeats the waypoint before it (legs must be at least 1 m long)".into(),
                );
            }
        }
        for (i, island) in self.islands.iter().enumerate() {
            let field = || format!("layout.Fixed.islands[{i}]{}", island.label());
            if island.points.len() < 3 {
                return bad(
                    field(),
                    format!("needs at least 3 points, has {}", island.points.len()),
                );
            }
            if let Some(k) = island.points.iter().position(|p| !finite(p)) {
                return bad(field(), format!("point {k} is not finite"));
            }
            let pts = island.vertices();
            if signed_area(&pts).abs() < 1.0 {
                return bad(field(), "has no area (its points are on one line)".into());
            }
            if let Some((a, b)) = self_intersection(&pts) {
                return bad(
                    field(),
                    format!(
                        "crosses itself: edge {a} ({:?} -> {:?}) crosses edge {b} ({:?} -> {:?})",
                        island.points[a],
                        island.points[(a + 1) % pts.len()],
                        island.points[b],
                        island.points[(b + 1) % pts.len()]
                    ),
                );
            }
        }
        for (i, r) in self.rocks.iter().enumerate() {
            if !(finite(&r.center) && r.radius_m.is_finite() && r.radius_m > 0.0) {
                return bad(
                    format!("layout.Fixed.rocks[{i}]"),
                    "needs a finite centre and a radius_m > 0".into(),
                );
            }
        }
        Ok(())
    }

    /// The map of this layout (validated first).
    pub fn map(&self, sea_size: f32) -> Map {
        let mut obstacles: Vec<Obstacle> = self
            .islands
            .iter()
            .filter_map(|i| Obstacle::polygon_of(&i.vertices()))
            .collect();
        obstacles.extend(
            self.rocks
                .iter()
                .map(|r| Obstacle::rock(v(r.center[0], r.center[1]), r.radius_m)),
        );
        let path = points(&self.route);
        Map::new(sea_size, obstacles, path)
    }
}

impl IslandConfig {
    /// The vertices as the simulator's vectors.
    pub fn vertices(&self) -> Vec<V2> {
        points(&self.points)
    }

    fn label(&self) -> String {
        if self.name.is_empty() {
            String::new()
        } else {
            format!(" ({:?})", self.name)
        }
    }
}

/// The fixed benchmark layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum NamedLayout {
    /// No obstacles: a straight 1.5 km run east through the middle of the sea.
    OpenSea,
    /// Islands and rocks scattered on both sides of a dog-leg route.
    Archipelago,
    /// Two large islands forming a 1.4 km wide channel the HVU passes through.
    Strait,
}

/// Parameters of the seeded procedural layouts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ProceduralLayout {
    /// Number of islands (convex polygons).
    pub islands: u32,
    /// Island radius range, m.
    pub island_radius_m: (f32, f32),
    /// Number of rocks (balls).
    pub rocks: u32,
    /// Rock radius range, m.
    pub rock_radius_m: (f32, f32),
    /// Obstacles are placed within this distance of the path's midpoint, m.
    pub scatter_radius_m: f32,
    /// Minimum clearance between the HVU path and any obstacle, m.
    pub path_clearance_m: f32,
    /// Minimum gap between two obstacles, m (wider than any boat).
    pub obstacle_gap_m: f32,
    /// Total HVU path length, m.
    pub path_length_m: f32,
    /// Number of straight legs of the path.
    pub path_legs: u32,
    /// Largest turn between two legs, deg.
    pub max_leg_turn_deg: f32,
}

impl Default for ProceduralLayout {
    fn default() -> Self {
        ProceduralLayout {
            islands: 6,
            island_radius_m: (150.0, 450.0),
            rocks: 10,
            rock_radius_m: (10.0, 40.0),
            scatter_radius_m: 3_500.0,
            path_clearance_m: 450.0,
            obstacle_gap_m: 60.0,
            path_length_m: 1_500.0,
            path_legs: 3,
            max_leg_turn_deg: 35.0,
        }
    }
}

impl ProceduralLayout {
    fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, reason| Err(ConfigError::Invalid { field, reason });
        if !(self.island_radius_m.0 > 0.0 && self.island_radius_m.1 >= self.island_radius_m.0) {
            return bad("layout.island_radius_m", "must be 0 < min <= max");
        }
        if !(self.rock_radius_m.0 > 0.0 && self.rock_radius_m.1 >= self.rock_radius_m.0) {
            return bad("layout.rock_radius_m", "must be 0 < min <= max");
        }
        if self.path_length_m.is_nan() || self.path_length_m <= 0.0 || self.path_legs == 0 {
            return bad("layout.path_length_m", "path must have length and legs");
        }
        if !(self.scatter_radius_m > 0.0 && self.path_clearance_m >= 0.0) {
            return bad("layout.scatter_radius_m", "must be > 0");
        }
        if self.obstacle_gap_m.is_nan() || self.obstacle_gap_m < 0.0 {
            return bad("layout.obstacle_gap_m", "must be >= 0");
        }
        Ok(())
    }
}

/// What an obstacle is (for plotting and recording; physics treats both alike).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ObstacleKind {
    /// A large convex island.
    Island,
    /// A small round rock.
    Rock,
}

/// The parry2d shape of an obstacle, in world coordinates.
#[derive(Debug, Clone)]
pub enum ObstacleShape {
    /// A convex polygon whose vertices are world coordinates (identity pose).
    Polygon(ConvexPolygon),
    /// A ball centred on the obstacle's `center`.
    Ball(Ball),
    /// Any simple polygon (a coastline, an island that is not convex): its
    /// closed outline, wound counter-clockwise, shared between the clones
    /// of a map (a branched simulator copies no vertices).
    Outline(Arc<Polyline>),
}

/// One static obstacle: its shape plus a bounding circle for cheap rejection.
#[derive(Debug, Clone)]
pub struct Obstacle {
    /// Island or rock.
    pub kind: ObstacleKind,
    /// The exact shape.
    pub shape: ObstacleShape,
    /// Centre of the bounding circle (the ball's centre for rocks), m.
    pub center: V2,
    /// Radius of the bounding circle, m.
    pub bound_radius: f32,
}

impl Obstacle {
    /// A rock (ball) of `radius` at `center`.
    pub fn rock(center: V2, radius: f32) -> Obstacle {
        Obstacle {
            kind: ObstacleKind::Rock,
            shape: ObstacleShape::Ball(Ball::new(radius)),
            center,
            bound_radius: radius,
        }
    }

    /// An island: the convex hull of `points` (world coordinates); `None` if degenerate.
    pub fn island(points: &[V2]) -> Option<Obstacle> {
        let poly = ConvexPolygon::from_convex_hull(points)?;
        let n = poly.points().len() as f32;
        let center = poly.points().iter().fold(V2::ZERO, |a, p| a + *p) / n;
        let bound_radius = poly
            .points()
            .iter()
            .map(|p| p.distance(center))
            .fold(0.0, f32::max);
        Some(Obstacle {
            kind: ObstacleKind::Island,
            shape: ObstacleShape::Polygon(poly),
            center,
            bound_radius,
        })
    }

    /// An island of any simple polygon (either winding): convex ones as a
    /// [`ConvexPolygon`], the others as their outline; `None` if degenerate.
    pub fn polygon_of(points: &[V2]) -> Option<Obstacle> {
        if is_convex(points) {
            return Obstacle::island(points);
        }
        let mut pts = points.to_vec();
        if signed_area(&pts) < 0.0 {
            pts.reverse();
        }
        let n = pts.len() as f32;
        let center = pts.iter().fold(V2::ZERO, |a, p| a + *p) / n;
        let bound_radius = pts.iter().map(|p| p.distance(center)).fold(0.0, f32::max);
        Some(Obstacle {
            kind: ObstacleKind::Island,
            shape: ObstacleShape::Outline(Arc::new(closed_polyline(pts))),
            center,
            bound_radius,
        })
    }

    /// Whether its bounding circle stands for it well enough to steer
    /// around (a rock, a convex island); an outline (a coast, a bay) is
    /// steered around by its shape.
    pub fn is_compact(&self) -> bool {
        !matches!(self.shape, ObstacleShape::Outline(_))
    }

    /// The island's vertices (counter-clockwise) or, for a rock, `None`.
    pub fn polygon(&self) -> Option<&[V2]> {
        match &self.shape {
            ObstacleShape::Polygon(p) => Some(p.points()),
            ObstacleShape::Outline(l) => Some(l.vertices()),
            ObstacleShape::Ball(_) => None,
        }
    }

    /// The nearest surface point to `p` and whether `p` is inside (polygons).
    fn project(&self, p: V2) -> Option<(V2, bool)> {
        match &self.shape {
            ObstacleShape::Ball(_) => None,
            ObstacleShape::Polygon(poly) => {
                let proj = poly.project_local_point(p, false);
                Some((proj.point, proj.is_inside))
            }
            ObstacleShape::Outline(line) => {
                let (proj, _) = line.project_local_point_assuming_solid_interior_ccw(p);
                Some((proj.point, proj.is_inside))
            }
        }
    }

    /// Signed distance from `p` to the surface (negative inside), m.
    pub fn signed_distance(&self, p: V2) -> f32 {
        match &self.shape {
            ObstacleShape::Ball(b) => p.distance(self.center) - b.radius,
            ObstacleShape::Polygon(_) | ObstacleShape::Outline(_) => {
                let (point, inside) = self.project(p).expect("a polygon projects");
                let d = p.distance(point);
                if inside {
                    -d
                } else {
                    d
                }
            }
        }
    }

    /// Whether the segment `a -> b` crosses the obstacle (ray cast, solid).
    fn blocks(&self, a: V2, b: V2) -> bool {
        let d = b - a;
        match &self.shape {
            ObstacleShape::Ball(ball) => {
                let ray = Ray::new(a - self.center, d);
                ball.cast_local_ray(&ray, 1.0, true).is_some()
            }
            ObstacleShape::Polygon(poly) => {
                !segment_clear_of(poly.points(), a, d)
                    && poly.cast_local_ray(&Ray::new(a, d), 1.0, true).is_some()
            }
            ObstacleShape::Outline(line) => {
                line.cast_local_ray(&Ray::new(a, d), 1.0, true).is_some()
            }
        }
    }

    /// Distance from `a` along the unit direction `dir` to the obstacle's
    /// surface, if it is met within `max` (0 from inside).
    pub(crate) fn ray_distance(&self, a: V2, dir: V2, max: f32) -> Option<f32> {
        match &self.shape {
            ObstacleShape::Ball(ball) => {
                ball.cast_local_ray(&Ray::new(a - self.center, dir), max, true)
            }
            ObstacleShape::Polygon(poly) => {
                if segment_clear_of(poly.points(), a, dir * max) {
                    return None;
                }
                poly.cast_local_ray(&Ray::new(a, dir), max, true)
            }
            ObstacleShape::Outline(line) => line.cast_local_ray(&Ray::new(a, dir), max, true),
        }
    }

    /// Pushes a disc of `radius` at `p` out of the obstacle; returns the outward
    /// normal when it was in contact.
    fn push_out(&self, p: &mut V2, radius: f32) -> Option<V2> {
        match &self.shape {
            ObstacleShape::Ball(b) => {
                let d = *p - self.center;
                let dist = d.length();
                let min = b.radius + radius;
                if dist >= min {
                    return None;
                }
                let n = if dist > 1e-6 { d / dist } else { V2::X };
                *p = self.center + n * (min + PUSH_OUT_SLACK_M);
                Some(n)
            }
            ObstacleShape::Polygon(_) | ObstacleShape::Outline(_) => {
                let (point, inside) = self.project(*p).expect("a polygon projects");
                let d = *p - point;
                let dist = d.length();
                if !inside && dist >= radius {
                    return None;
                }
                let n = if dist > 1e-6 {
                    if inside {
                        -d / dist
                    } else {
                        d / dist
                    }
                } else {
                    (*p - self.center).normalize_or(V2::X)
                };
                *p = point + n * (radius + PUSH_OUT_SLACK_M);
                Some(n)
            }
        }
    }
}

/// Whether the segment from `a` along `d` (to `a + d`) certainly misses
/// the convex hull of `points`: every vertex lies more than
/// [`CHEAP_TEST_SLACK_M`] to one side of its line, or before its start, or
/// past its end. A few products per vertex, where parry's ray cast on a
/// convex polygon runs GJK; `false` says nothing (the exact cast decides).
fn segment_clear_of(points: &[V2], a: V2, d: V2) -> bool {
    let len = d.length();
    let slack = CHEAP_TEST_SLACK_M * len;
    let (mut left, mut right, mut behind, mut beyond) = (true, true, true, true);
    for &v in points {
        let r = v - a;
        let side = d.perp_dot(r);
        let along = d.dot(r);
        left &= side > slack;
        right &= side < -slack;
        behind &= along < -slack;
        beyond &= along > len * len + slack;
    }
    left || right || behind || beyond
}

/// Whether the segment `a -> b` certainly passes farther than `r` from
/// `c`: `c` lies more than `r` (and [`CHEAP_TEST_SLACK_M`]) outside the
/// segment's bounding box. Four comparisons, before the exact
/// [`point_segment_distance`].
fn segment_box_clear_of(c: V2, r: f32, a: V2, b: V2) -> bool {
    let r = r + CHEAP_TEST_SLACK_M;
    c.x < a.x.min(b.x) - r
        || c.x > a.x.max(b.x) + r
        || c.y < a.y.min(b.y) - r
        || c.y > a.y.max(b.y) + r
}

/// Distance from `p` to the segment `a -> b`.
pub fn point_segment_distance(p: V2, a: V2, b: V2) -> f32 {
    let ab = b - a;
    let len2 = ab.length_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    p.distance(a + ab * t)
}

/// The static world of one episode: obstacles and the HVU's route.
#[derive(Debug, Clone)]
pub struct Map {
    /// Side of the square sea, m (the sea is `[0, size]^2`).
    pub sea_size: f32,
    /// Static obstacles.
    pub obstacles: Vec<Obstacle>,
    /// HVU waypoints, start first.
    pub path: Vec<V2>,
    /// Cumulative arc length at each waypoint, m (`cum[0] = 0`).
    cum: Vec<f32>,
}

impl Map {
    /// A map from parts; the path needs at least two distinct waypoints.
    pub fn new(sea_size: f32, obstacles: Vec<Obstacle>, path: Vec<V2>) -> Map {
        assert!(path.len() >= 2, "an HVU path needs two waypoints");
        let mut cum = Vec::with_capacity(path.len());
        let mut s = 0.0;
        cum.push(0.0);
        for w in path.windows(2) {
            s += w[0].distance(w[1]);
            cum.push(s);
        }
        Map {
            sea_size,
            obstacles,
            path,
            cum,
        }
    }

    /// Builds the map of an episode for `layout` (procedural layouts draw from `rng`).
    pub fn generate(layout: &LayoutConfig, sea_size: f32, rng: &mut impl Rng) -> Map {
        match layout {
            LayoutConfig::Named(n) => named(*n, sea_size),
            LayoutConfig::Procedural(p) => procedural(p, sea_size, rng),
            LayoutConfig::Fixed(f) => f.map(sea_size),
        }
    }

    /// Total path length, m.
    pub fn path_length(&self) -> f32 {
        *self.cum.last().expect("path has waypoints")
    }

    /// Position and heading at arc length `s` along the path (clamped to its ends).
    pub fn path_point(&self, s: f32) -> (V2, f32) {
        let s = s.clamp(0.0, self.path_length());
        let mut i = 0;
        while i + 2 < self.path.len() && self.cum[i + 1] < s {
            i += 1;
        }
        let (a, b) = (self.path[i], self.path[i + 1]);
        let seg = self.cum[i + 1] - self.cum[i];
        let t = if seg > 0.0 {
            (s - self.cum[i]) / seg
        } else {
            0.0
        };
        let d = b - a;
        (a + d * t, d.y.atan2(d.x))
    }

    /// Smallest distance from `p` to the path polyline, m.
    pub fn distance_to_path(&self, p: V2) -> f32 {
        self.path
            .windows(2)
            .map(|w| point_segment_distance(p, w[0], w[1]))
            .fold(f32::INFINITY, f32::min)
    }

    /// Whether an obstacle blocks the line of sight from `a` to `b`.
    pub fn line_blocked(&self, a: V2, b: V2) -> bool {
        self.obstacles.iter().any(|o| {
            !segment_box_clear_of(o.center, o.bound_radius, a, b)
                && point_segment_distance(o.center, a, b) <= o.bound_radius
                && o.blocks(a, b)
        })
    }

    /// Pushes a disc of `radius` at `p` out of every obstacle it overlaps; returns
    /// the last contact normal, if any. Obstacles are at least `obstacle_gap_m`
    /// apart, so one pass resolves every contact; a second pass guards the corner case.
    pub fn push_out(&self, p: &mut V2, radius: f32) -> Option<V2> {
        let mut hit = None;
        for _ in 0..2 {
            let mut any = false;
            for o in &self.obstacles {
                if p.distance_squared(o.center) >= (o.bound_radius + radius).powi(2) {
                    continue;
                }
                if let Some(n) = o.push_out(p, radius) {
                    hit = Some(n);
                    any = true;
                }
            }
            if !any {
                break;
            }
        }
        hit
    }

    /// The chart's polar clearance scan from `p` for a boat heading
    /// `heading`: per ray (ray `i` at `heading + i * 2 pi / rays`) the
    /// distance to the first obstacle, `range` where there is none within
    /// it, written into `out`.
    pub fn clearance_scan(&self, p: V2, heading: f32, rays: usize, range: f32, out: &mut Vec<f32>) {
        out.clear();
        out.resize(rays, range);
        let step = std::f32::consts::TAU / rays as f32;
        let near = self
            .obstacles
            .iter()
            .filter(|o| p.distance_squared(o.center) <= (o.bound_radius + range).powi(2));
        for o in near {
            // The rays that can meet the obstacle's bounding circle: those
            // within its angular half-width of its bearing (widened by a
            // slack), found by index; the others pass it and are not cast.
            let to = o.center - p;
            let dist = to.length();
            let (first, count) = if dist <= o.bound_radius + CHEAP_TEST_SLACK_M {
                (0, rays as i64)
            } else {
                let half = (o.bound_radius / dist).asin() + CHEAP_TEST_SLACK_RAD;
                let bearing = to.y.atan2(to.x) - heading;
                let lo = ((bearing - half) / step).ceil() as i64;
                let hi = ((bearing + half) / step).floor() as i64;
                (lo, (hi - lo + 1).clamp(0, rays as i64))
            };
            for k in first..first + count {
                let i = k.rem_euclid(rays as i64) as usize;
                let d = &mut out[i];
                let dir = V2::from_angle(heading + i as f32 * std::f32::consts::TAU / rays as f32);
                let far = p + dir * range;
                if point_segment_distance(o.center, p, far) > o.bound_radius {
                    continue;
                }
                if let Some(t) = o.ray_distance(p, dir, *d) {
                    *d = d.min(t);
                }
            }
        }
    }

    /// Smallest signed distance from a disc of `radius` at `p` to any obstacle
    /// (negative: overlapping), m; `INFINITY` without obstacles.
    pub fn clearance(&self, p: V2, radius: f32) -> f32 {
        self.obstacles
            .iter()
            .map(|o| o.signed_distance(p) - radius)
            .fold(f32::INFINITY, f32::min)
    }
}

fn v(x: f32, y: f32) -> V2 {
    V2::new(x, y)
}

/// A regular-ish polygon of `n` vertices around `c` (radius `r`, rotated by `rot`).
fn blob(c: V2, r: f32, n: usize, rot: f32, squash: f32) -> Vec<V2> {
    (0..n)
        .map(|i| {
            let a = rot + i as f32 * std::f32::consts::TAU / n as f32;
            c + v(a.cos() * r, a.sin() * r * squash)
        })
        .collect()
}

fn named(layout: NamedLayout, sea: f32) -> Map {
    let c = sea / 2.0;
    match layout {
        NamedLayout::OpenSea => Map::new(sea, Vec::new(), vec![v(c - 750.0, c), v(c + 750.0, c)]),
        NamedLayout::Archipelago => {
            let path = vec![
                v(c - 800.0, c - 300.0),
                v(c, c + 100.0),
                v(c + 600.0, c + 100.0),
            ];
            let islands = [
                (v(c - 700.0, c + 700.0), 300.0, 7, 0.3, 0.8),
                (v(c + 200.0, c - 700.0), 400.0, 8, 0.1, 0.7),
                (v(c + 1_400.0, c + 900.0), 350.0, 6, 0.5, 1.0),
                (v(c - 1_900.0, c - 1_200.0), 450.0, 9, 0.2, 0.6),
                (v(c + 1_800.0, c - 1_300.0), 300.0, 7, 0.9, 0.9),
                (v(c - 400.0, c + 1_900.0), 500.0, 8, 0.0, 0.5),
            ];
            let mut obstacles: Vec<Obstacle> = islands
                .iter()
                .map(|&(ctr, r, n, rot, sq)| {
                    Obstacle::island(&blob(ctr, r, n, rot, sq)).expect("named island is convex")
                })
                .collect();
            for (x, y, r) in [
                (-1_300.0, 300.0, 25.0),
                (900.0, 700.0, 30.0),
                (-200.0, -600.0, 20.0),
                (1_300.0, -300.0, 35.0),
                (-1_000.0, -900.0, 15.0),
                (400.0, 1_000.0, 25.0),
            ] {
                obstacles.push(Obstacle::rock(v(c + x, c + y), r));
            }
            Map::new(sea, obstacles, path)
        }
        NamedLayout::Strait => {
            let path = vec![v(c - 750.0, c), v(c + 750.0, c)];
            let north = [
                v(c - 1_600.0, c + 700.0),
                v(c + 1_600.0, c + 700.0),
                v(c + 1_200.0, c + 1_600.0),
                v(c - 1_100.0, c + 1_500.0),
            ];
            let south = [
                v(c - 1_500.0, c - 700.0),
                v(c - 900.0, c - 1_700.0),
                v(c + 1_000.0, c - 1_500.0),
                v(c + 1_700.0, c - 700.0),
            ];
            let obstacles = vec![
                Obstacle::island(&north).expect("north island"),
                Obstacle::island(&south).expect("south island"),
                Obstacle::rock(v(c - 2_200.0, c + 300.0), 30.0),
                Obstacle::rock(v(c + 2_300.0, c - 250.0), 40.0),
            ];
            Map::new(sea, obstacles, path)
        }
    }
}

fn procedural(p: &ProceduralLayout, sea: f32, rng: &mut impl Rng) -> Map {
    // Path: start near the centre, legs with bounded turns, kept inside the middle of the sea.
    let c = sea / 2.0;
    let legs = p.path_legs.max(1) as usize;
    let leg = p.path_length_m / legs as f32;
    let mut heading: f32 = rng.random_range(0.0..std::f32::consts::TAU);
    let mut path = Vec::with_capacity(legs + 1);
    // Centre the path on the sea centre: start half a length behind it.
    let start = v(c, c) - V2::from_angle(heading) * (p.path_length_m / 2.0);
    path.push(start);
    let max_turn = p.max_leg_turn_deg.to_radians();
    for i in 0..legs {
        if i > 0 {
            heading += rng.random_range(-max_turn..=max_turn);
        }
        let last = *path.last().expect("path started");
        path.push(last + V2::from_angle(heading) * leg);
    }
    let mid = path[path.len() / 2];
    let mut map = Map::new(sea, Vec::new(), path);
    let margin = 200.0;
    let place = |map: &mut Map, rng: &mut dyn rand::RngCore, island: bool| {
        for _ in 0..50 {
            let ang = rng.random_range(0.0..std::f32::consts::TAU);
            let dist = p.scatter_radius_m * rng.random_range(0.0f32..1.0).sqrt();
            let ctr = mid + V2::from_angle(ang) * dist;
            let (lo, hi) = if island {
                p.island_radius_m
            } else {
                p.rock_radius_m
            };
            let r = if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            };
            if ctr.x - r < margin
                || ctr.y - r < margin
                || ctr.x + r > sea - margin
                || ctr.y + r > sea - margin
            {
                continue;
            }
            if map.distance_to_path(ctr) - r < p.path_clearance_m {
                continue;
            }
            if map
                .obstacles
                .iter()
                .any(|o| o.center.distance(ctr) < o.bound_radius + r + p.obstacle_gap_m)
            {
                continue;
            }
            let o = if island {
                let n = rng.random_range(6..=11);
                let rot = rng.random_range(0.0..std::f32::consts::TAU);
                let pts: Vec<V2> = (0..n)
                    .map(|i| {
                        let a = rot + i as f32 * std::f32::consts::TAU / n as f32;
                        let rr = r * rng.random_range(0.6f32..1.0);
                        ctr + V2::from_angle(a) * rr
                    })
                    .collect();
                match Obstacle::island(&pts) {
                    Some(o) => o,
                    None => continue,
                }
            } else {
                Obstacle::rock(ctr, r)
            };
            map.obstacles.push(o);
            return;
        }
    };
    for _ in 0..p.islands {
        place(&mut map, rng, true);
    }
    for _ in 0..p.rocks {
        place(&mut map, rng, false);
    }
    map
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn ray_through_island_is_blocked_and_around_it_is_not() {
        let island = Obstacle::island(&blob(v(0.0, 0.0), 100.0, 8, 0.0, 1.0)).unwrap();
        let map = Map::new(10_000.0, vec![island], vec![v(0.0, 500.0), v(100.0, 500.0)]);
        assert!(map.line_blocked(v(-300.0, 0.0), v(300.0, 0.0)));
        assert!(!map.line_blocked(v(-300.0, 150.0), v(300.0, 150.0)));
        // A segment that stops short of the island is clear.
        assert!(!map.line_blocked(v(-300.0, 0.0), v(-150.0, 0.0)));
    }

    /// The scan as it was before its cheap tests: every ray, every
    /// obstacle whose bounding circle it meets, parry's exact cast.
    fn exact_scan(map: &Map, p: V2, heading: f32, rays: usize, range: f32) -> Vec<f32> {
        let mut out = vec![range; rays];
        for o in &map.obstacles {
            for (i, d) in out.iter_mut().enumerate() {
                let dir = V2::from_angle(heading + i as f32 * std::f32::consts::TAU / rays as f32);
                if point_segment_distance(o.center, p, p + dir * range) > o.bound_radius {
                    continue;
                }
                let t = match &o.shape {
                    ObstacleShape::Ball(ball) => {
                        ball.cast_local_ray(&Ray::new(p - o.center, dir), *d, true)
                    }
                    ObstacleShape::Polygon(poly) => {
                        poly.cast_local_ray(&Ray::new(p, dir), *d, true)
                    }
                    ObstacleShape::Outline(line) => {
                        line.cast_local_ray(&Ray::new(p, dir), *d, true)
                    }
                };
                if let Some(t) = t {
                    *d = d.min(t);
                }
            }
        }
        out
    }

    /// Line of sight as it was before its cheap tests.
    fn exact_line_blocked(map: &Map, a: V2, b: V2) -> bool {
        map.obstacles.iter().any(|o| {
            let d = b - a;
            point_segment_distance(o.center, a, b) <= o.bound_radius
                && match &o.shape {
                    ObstacleShape::Ball(ball) => ball
                        .cast_local_ray(&Ray::new(a - o.center, d), 1.0, true)
                        .is_some(),
                    ObstacleShape::Polygon(poly) => {
                        poly.cast_local_ray(&Ray::new(a, d), 1.0, true).is_some()
                    }
                    ObstacleShape::Outline(line) => {
                        line.cast_local_ray(&Ray::new(a, d), 1.0, true).is_some()
                    }
                }
        })
    }

    #[test]
    fn the_cheap_tests_change_no_scan_distance_and_no_sight_line() {
        // Procedural maps, points scattered around each obstacle (inside
        // it, on its edge, just off it, across the scan's range) and in
        // open water, every heading: the scan's distances are the exact
        // casts' to the bit, and each sight line's answer is theirs.
        let layout = ProceduralLayout::default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let (mut scans, mut hits, mut lines, mut blocked) = (0, 0, 0, 0);
        for seed in 0..20 {
            let map = procedural(
                &layout,
                10_000.0,
                &mut rand::rngs::StdRng::seed_from_u64(seed),
            );
            let mut points: Vec<V2> = (0..40)
                .map(|_| {
                    v(
                        rng.random_range(0.0..10_000.0),
                        rng.random_range(0.0..10_000.0),
                    )
                })
                .collect();
            for o in &map.obstacles {
                for _ in 0..30 {
                    let r =
                        o.bound_radius * rng.random_range(0.0..3.0) + rng.random_range(0.0..600.0);
                    points.push(o.center + V2::from_angle(rng.random_range(0.0..6.3)) * r);
                }
                if let Some(vertices) = o.polygon() {
                    points.extend(
                        vertices
                            .iter()
                            .map(|&q| q + (q - o.center).normalize() * 0.3),
                    );
                }
            }
            for (k, &p) in points.iter().enumerate() {
                let heading = rng.random_range(-10.0..10.0);
                let rays = [32, 7, 360][k % 3];
                let mut out = Vec::new();
                map.clearance_scan(p, heading, rays, 500.0, &mut out);
                let exact = exact_scan(&map, p, heading, rays, 500.0);
                assert_eq!(
                    out.iter().map(|d| d.to_bits()).collect::<Vec<_>>(),
                    exact.iter().map(|d| d.to_bits()).collect::<Vec<_>>(),
                    "scan from {p:?} heading {heading} on map {seed}"
                );
                scans += 1;
                hits += out.iter().filter(|&&d| d < 500.0).count();
                let b = points[(k * 7 + 3) % points.len()];
                for end in [b, p + (b - p) * 0.1] {
                    let got = map.line_blocked(p, end);
                    assert_eq!(got, exact_line_blocked(&map, p, end), "{p:?} -> {end:?}");
                    lines += 1;
                    blocked += got as usize;
                }
            }
        }
        // The samples reach the cases the tests are for.
        assert!(hits > scans, "{hits} rays met an obstacle in {scans} scans");
        assert!(
            blocked > lines / 10 && blocked < lines,
            "{blocked} of {lines} blocked"
        );
    }

    #[test]
    fn push_out_leaves_a_disc_clear_of_polygon_and_ball() {
        let island = Obstacle::island(&blob(v(0.0, 0.0), 100.0, 6, 0.2, 0.7)).unwrap();
        let rock = Obstacle::rock(v(500.0, 0.0), 30.0);
        let map = Map::new(
            10_000.0,
            vec![island, rock],
            vec![v(0.0, 900.0), v(10.0, 900.0)],
        );
        for (x, y) in [
            (0.0, 0.0),
            (50.0, 10.0),
            (-95.0, 0.0),
            (500.0, 0.0),
            (520.0, 5.0),
        ] {
            let mut p = v(x, y);
            assert!(map.push_out(&mut p, 6.0).is_some());
            assert!(map.clearance(p, 6.0) >= 0.0, "{p:?} still inside");
        }
        let mut far = v(300.0, 300.0);
        assert!(map.push_out(&mut far, 6.0).is_none());
        assert_eq!(far, v(300.0, 300.0));
    }

    #[test]
    fn procedural_layouts_keep_the_path_clear() {
        let layout = ProceduralLayout::default();
        for seed in 0..50 {
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let map = procedural(&layout, 10_000.0, &mut rng);
            assert!((map.path_length() - layout.path_length_m).abs() < 1.0);
            assert!(!map.obstacles.is_empty());
            for k in 0..=100 {
                let (p, _) = map.path_point(map.path_length() * k as f32 / 100.0);
                assert!(map.clearance(p, 0.0) >= layout.path_clearance_m - 1.0);
            }
        }
    }

    #[test]
    fn named_layouts_keep_the_path_clear() {
        for n in [
            NamedLayout::OpenSea,
            NamedLayout::Archipelago,
            NamedLayout::Strait,
        ] {
            let map = named(n, 10_000.0);
            for k in 0..=100 {
                let (p, _) = map.path_point(map.path_length() * k as f32 / 100.0);
                assert!(
                    map.clearance(p, 0.0) > 300.0,
                    "{n:?} path too close at {p:?}"
                );
            }
        }
    }
}
