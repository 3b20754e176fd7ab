//! Procedural city generation: a seeded, irregular street network with
//! blocks filled by extruded convex buildings.
//!
//! The layout is a *perturbed* grid, which is what the benchmark needs (many
//! clear intersections, long canyons) without being a perfect grid:
//!
//! - Street lines run roughly north-south ("streets") and east-west
//!   ("avenues"); their spacing (block size) is drawn per line, each line
//!   gets its own width (10-24 m) and its two ends are shifted independently,
//!   so most streets are slightly angled.
//! - A few interior street pieces are removed, which merges two blocks and
//!   turns both ends into T-junctions.
//! - Every street line ends at the map border (a dead end, degree 1), so each
//!   crossing of two lines is a junction with 3 or 4 branches.
//! - [`CityMap::streets`] holds the generator's own centre-line segments, each
//!   running exactly from one junction or end point to the next: the street
//!   graph's intersection extraction is tested against them.
//! - Blocks are inset from the kerbs by a sidewalk and split into lots; each
//!   lot gets one building with its own height, facade colour and windows.
//!   Heights are mostly far above the 10-20 m flight altitude, so streets
//!   are canyons. A few blocks host landmarks with vivid colours, extreme
//!   heights or a round footprint, which instructions can name.
//!
//! Everything is drawn from one `ChaCha8Rng` seeded explicitly, in a fixed
//! order, so the same `(name, seed, params)` always gives the same map.

use crate::city::{Bounds, Building, CityMap, Landmark, LandmarkKind, Street, Vec2, WindowPattern, MAP_FORMAT_VERSION};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Knobs of the generator. The defaults give a ~600 m square downtown.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CityParams {
    /// Map extent `[width, depth]` in metres; the map covers `[0, w] x [0, d]`.
    pub size: [f64; 2],
    /// Range of centre-line spacing between neighbouring parallel streets.
    pub block_size: [f64; 2],
    /// Range of carriageway widths, metres.
    pub street_width: [f64; 2],
    /// Each end of a street line is shifted sideways by up to this much,
    /// which tilts the street by a few degrees.
    pub end_jitter: f64,
    /// Probability that an interior street piece is removed (T-junctions).
    pub removal_probability: f64,
    /// Sidewalk between kerb and building line, metres.
    pub sidewalk: f64,
    /// Range of lot frontage when splitting a block into buildings.
    pub lot_size: [f64; 2],
    /// How many landmark buildings to place.
    pub landmarks: usize,
}

impl Default for CityParams {
    fn default() -> Self {
        Self {
            size: [600.0, 600.0],
            block_size: [55.0, 105.0],
            street_width: [10.0, 24.0],
            end_jitter: 9.0,
            removal_probability: 0.08,
            sidewalk: 3.0,
            lot_size: [16.0, 34.0],
            landmarks: 5,
        }
    }
}

/// Names of the canonical training maps, in [`benchmark_maps`] order.
pub const TRAIN_MAP_NAMES: [&str; 3] = ["canyon-a", "canyon-b", "canyon-c"];
/// Name of the map reserved for TEST-HARD (never used by `train`).
pub const HARD_MAP_NAME: &str = "canyon-hard";

/// The canonical benchmark maps: three training maps and, last, the map
/// reserved for TEST-HARD. Fixed seeds: these never change without a
/// benchmark version bump.
pub fn benchmark_maps() -> Vec<CityMap> {
    let base = CityParams::default();
    let specs: [(&str, u64, [f64; 2]); 4] = [
        (TRAIN_MAP_NAMES[0], 101, [620.0, 620.0]),
        (TRAIN_MAP_NAMES[1], 202, [560.0, 680.0]),
        (TRAIN_MAP_NAMES[2], 303, [680.0, 560.0]),
        (HARD_MAP_NAME, 404, [600.0, 600.0]),
    ];
    specs
        .iter()
        .map(|&(name, seed, size)| generate(name, seed, &CityParams { size, ..base.clone() }))
        .collect()
}

/// One street line of the perturbed grid: a straight line across the map.
#[derive(Debug, Clone)]
struct Line {
    /// End on the low border (y = 0 for streets, x = 0 for avenues).
    start: Vec2,
    /// End on the high border.
    end: Vec2,
    width: f64,
    name: String,
}

const STREET_NAMES: [&str; 24] = [
    "Elm", "Oak", "Maple", "Cedar", "Pine", "Birch", "Walnut", "Chestnut", "Willow", "Aspen", "Poplar", "Spruce",
    "Hawthorn", "Linden", "Magnolia", "Juniper", "Cypress", "Alder", "Hazel", "Laurel", "Sycamore", "Rowan",
    "Beech", "Holly",
];
const AVENUE_NAMES: [&str; 24] = [
    "Harbor", "Market", "Union", "Mercer", "Franklin", "Madison", "Lexington", "Columbus", "Hudson", "Liberty",
    "Canal", "Bridge", "Station", "Park", "River", "Summit", "Garden", "Victoria", "Crown", "Regent", "Kings",
    "Queens", "Chapel", "Mill",
];

/// A landmark template: description, kind, colour.
struct LandmarkSpec {
    description: &'static str,
    kind: LandmarkKind,
    color: [u8; 3],
}

const LANDMARKS: [LandmarkSpec; 8] = [
    LandmarkSpec { description: "the red tower", kind: LandmarkKind::Tower, color: [214, 32, 28] },
    LandmarkSpec { description: "the glass rotunda", kind: LandmarkKind::Rotunda, color: [110, 205, 235] },
    LandmarkSpec { description: "the yellow building", kind: LandmarkKind::Coloured, color: [245, 205, 20] },
    LandmarkSpec { description: "the blue tower", kind: LandmarkKind::Tower, color: [25, 70, 220] },
    LandmarkSpec { description: "the green building", kind: LandmarkKind::Coloured, color: [40, 175, 60] },
    LandmarkSpec { description: "the orange building", kind: LandmarkKind::Coloured, color: [245, 120, 20] },
    LandmarkSpec { description: "the purple tower", kind: LandmarkKind::Tower, color: [140, 40, 190] },
    LandmarkSpec { description: "the white rotunda", kind: LandmarkKind::Rotunda, color: [245, 245, 240] },
];

/// Muted facade palette (concrete, brick, sandstone, slate, glass); each
/// building perturbs one entry so no two look alike, and none reaches the
/// saturation of a landmark colour.
const FACADE_PALETTE: [[u8; 3]; 10] = [
    [150, 148, 142],
    [172, 160, 140],
    [140, 96, 80],
    [120, 124, 130],
    [190, 180, 160],
    [100, 110, 120],
    [160, 130, 110],
    [130, 140, 145],
    [200, 195, 185],
    [110, 100, 95],
];

/// Generates a city from a seed. Deterministic: same inputs, same map.
pub fn generate(name: &str, seed: u64, params: &CityParams) -> CityMap {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let [w, d] = params.size;
    // Streets (x roughly constant) then avenues (y roughly constant).
    let streets = make_lines(&mut rng, params, w, d, true);
    let avenues = make_lines(&mut rng, params, d, w, false);
    let (ns, na) = (streets.len(), avenues.len());

    // junction[i][j]: crossing of street i and avenue j.
    let junction: Vec<Vec<Vec2>> =
        streets.iter().map(|s| avenues.iter().map(|a| intersect(s.start, s.end, a.start, a.end)).collect()).collect();

    // Interior pieces: street i between avenues j and j+1 ("s", i, j) and
    // avenue j between streets i and i+1 ("a", i, j). Remove a few, keeping
    // every junction at 3 or more branches.
    let mut degree = vec![vec![4u8; na]; ns];
    let mut street_removed = vec![vec![false; na.saturating_sub(1)]; ns];
    let mut avenue_removed = vec![vec![false; ns.saturating_sub(1)]; na];
    for i in 0..ns {
        for j in 0..na.saturating_sub(1) {
            if rng.random_bool(params.removal_probability) && degree[i][j] == 4 && degree[i][j + 1] == 4 {
                street_removed[i][j] = true;
                degree[i][j] -= 1;
                degree[i][j + 1] -= 1;
            }
        }
    }
    for j in 0..na {
        for i in 0..ns.saturating_sub(1) {
            if rng.random_bool(params.removal_probability) && degree[i][j] == 4 && degree[i + 1][j] == 4 {
                avenue_removed[j][i] = true;
                degree[i][j] -= 1;
                degree[i + 1][j] -= 1;
            }
        }
    }

    let mut out_streets = Vec::new();
    for (i, s) in streets.iter().enumerate() {
        let mut pts = vec![s.start];
        pts.extend((0..na).map(|j| junction[i][j]));
        pts.push(s.end);
        for k in 0..pts.len() - 1 {
            // Piece k runs from pts[k] to pts[k+1]; interior pieces are k = 1..na-1
            // (between avenue k-1 and avenue k).
            if k >= 1 && k < na && street_removed[i][k - 1] {
                continue;
            }
            out_streets.push(Street { name: s.name.clone(), from: pts[k], to: pts[k + 1], width: s.width });
        }
    }
    for (j, a) in avenues.iter().enumerate() {
        let mut pts = vec![a.start];
        pts.extend((0..ns).map(|i| junction[i][j]));
        pts.push(a.end);
        for k in 0..pts.len() - 1 {
            if k >= 1 && k < ns && avenue_removed[j][k - 1] {
                continue;
            }
            out_streets.push(Street { name: a.name.clone(), from: pts[k], to: pts[k + 1], width: a.width });
        }
    }

    // Blocks: cells between consecutive lines, including the border strips.
    // Each cell side is either a street (inset by half its width plus the
    // sidewalk), a removed street (shared with the neighbouring lot: small
    // inset so buildings fill the merged block) or the map border.
    #[derive(Clone, Copy)]
    struct Side {
        a: Vec2,
        b: Vec2,
        inset: f64,
    }
    let border_inset = 2.0;
    let removed_inset = 0.5;
    let west = Side { a: [0.0, 0.0], b: [0.0, d], inset: border_inset };
    let east = Side { a: [w, 0.0], b: [w, d], inset: -border_inset };
    let south = Side { a: [0.0, 0.0], b: [w, 0.0], inset: border_inset };
    let north = Side { a: [0.0, d], b: [w, d], inset: -border_inset };
    let half = |l: &Line| 0.5 * l.width + params.sidewalk;

    let mut lots: Vec<Vec<Vec2>> = Vec::new();
    for ci in 0..=ns {
        for cj in 0..=na {
            // Left side (street ci-1), right side (street ci), bottom (avenue cj-1), top (avenue cj).
            // Insets are signed along +x / +y: positive moves the line towards +.
            let piece_removed_street = |i: usize| -> bool {
                // Street i between avenues cj-1 and cj is interior only for 1 <= cj < na... use indices.
                cj >= 1 && cj < na && street_removed[i][cj - 1]
            };
            let piece_removed_avenue = |j: usize| -> bool { ci >= 1 && ci < ns && avenue_removed[j][ci - 1] };
            let left = if ci == 0 {
                west
            } else {
                let l = &streets[ci - 1];
                Side { a: l.start, b: l.end, inset: if piece_removed_street(ci - 1) { removed_inset } else { half(l) } }
            };
            let right = if ci == ns {
                east
            } else {
                let l = &streets[ci];
                Side { a: l.start, b: l.end, inset: if piece_removed_street(ci) { -removed_inset } else { -half(l) } }
            };
            let bottom = if cj == 0 {
                south
            } else {
                let l = &avenues[cj - 1];
                Side { a: l.start, b: l.end, inset: if piece_removed_avenue(cj - 1) { removed_inset } else { half(l) } }
            };
            let top = if cj == na {
                north
            } else {
                let l = &avenues[cj];
                Side { a: l.start, b: l.end, inset: if piece_removed_avenue(cj) { -removed_inset } else { -half(l) } }
            };
            // Offset the x-ish lines along x, the y-ish lines along y (the
            // lines are within a few degrees of the axes, so this is the
            // perpendicular offset up to a cosine factor close to 1).
            let shift_x = |s: Side| ([s.a[0] + s.inset, s.a[1]], [s.b[0] + s.inset, s.b[1]]);
            let shift_y = |s: Side| ([s.a[0], s.a[1] + s.inset], [s.b[0], s.b[1] + s.inset]);
            let (l0, l1) = shift_x(left);
            let (r0, r1) = shift_x(right);
            let (b0, b1) = shift_y(bottom);
            let (t0, t1) = shift_y(top);
            let quad = [intersect(l0, l1, b0, b1), intersect(r0, r1, b0, b1), intersect(r0, r1, t0, t1), intersect(l0, l1, t0, t1)];
            let width_u = dist(quad[0], quad[1]).min(dist(quad[3], quad[2]));
            let width_v = dist(quad[0], quad[3]).min(dist(quad[1], quad[2]));
            if width_u < 6.0 || width_v < 6.0 || signed_area(&quad) <= 0.0 {
                continue;
            }
            let nu = lot_count(&mut rng, width_u, params.lot_size);
            let nv = lot_count(&mut rng, width_v, params.lot_size).min(3);
            let cuts_u = cuts(&mut rng, nu);
            let cuts_v = cuts(&mut rng, nv);
            // Small gaps between neighbouring buildings (in parameter units).
            let gap_u = 0.3 / width_u;
            let gap_v = 0.3 / width_v;
            for jv in 0..nv {
                for iu in 0..nu {
                    let (u0, u1) = (cuts_u[iu] + if iu > 0 { gap_u } else { 0.0 }, cuts_u[iu + 1] - if iu + 1 < nu { gap_u } else { 0.0 });
                    let (v0, v1) = (cuts_v[jv] + if jv > 0 { gap_v } else { 0.0 }, cuts_v[jv + 1] - if jv + 1 < nv { gap_v } else { 0.0 });
                    let fp = vec![bilerp(&quad, u0, v0), bilerp(&quad, u1, v0), bilerp(&quad, u1, v1), bilerp(&quad, u0, v1)];
                    if is_convex_ccw(&fp) {
                        lots.push(fp);
                    }
                }
            }
        }
    }

    let mut buildings: Vec<Building> = lots
        .into_iter()
        .enumerate()
        .map(|(id, footprint)| ordinary_building(&mut rng, id as u32, footprint))
        .collect();
    place_landmarks(&mut rng, params, &mut buildings, &out_streets, [w, d]);

    CityMap {
        format_version: MAP_FORMAT_VERSION,
        name: name.to_string(),
        seed,
        bounds: Bounds { min: [0.0, 0.0], max: [w, d] },
        streets: out_streets,
        buildings,
    }
}

/// Draws parallel street lines across a map of extent `along` (the axis the
/// lines are spaced on) by `across`. `vertical`: lines of constant x.
fn make_lines(rng: &mut ChaCha8Rng, p: &CityParams, along: f64, across: f64, vertical: bool) -> Vec<Line> {
    let mut lines: Vec<Line> = Vec::new();
    let mut pos = rng.random_range(p.block_size[0]..p.block_size[1]);
    let mut names: Vec<&str> = if vertical { STREET_NAMES.to_vec() } else { AVENUE_NAMES.to_vec() };
    // Shuffle names deterministically (Fisher-Yates with our rng).
    for k in (1..names.len()).rev() {
        let j = rng.random_range(0..=k);
        names.swap(k, j);
    }
    while pos < along - 0.6 * p.block_size[0] {
        let width = rng.random_range(p.street_width[0]..=p.street_width[1]);
        let mut s = pos + rng.random_range(-p.end_jitter..=p.end_jitter);
        let mut e = pos + rng.random_range(-p.end_jitter..=p.end_jitter);
        // Keep neighbouring lines far enough apart at both ends that the
        // block between them still holds a building.
        if let Some(prev) = lines.last() {
            let (ps, pe) = if vertical { (prev.start[0], prev.end[0]) } else { (prev.start[1], prev.end[1]) };
            let min_gap = 0.5 * (prev.width + width) + 2.0 * p.sidewalk + 24.0;
            s = s.max(ps + min_gap);
            e = e.max(pe + min_gap);
        }
        if s > along - 30.0 || e > along - 30.0 {
            break;
        }
        let suffix = if vertical { "Street" } else { "Avenue" };
        let name = format!("{} {}", names[lines.len() % names.len()], suffix);
        let (start, end) = if vertical { ([s, 0.0], [e, across]) } else { ([0.0, s], [across, e]) };
        lines.push(Line { start, end, width, name });
        pos += rng.random_range(p.block_size[0]..p.block_size[1]);
    }
    lines
}

fn lot_count(rng: &mut ChaCha8Rng, extent: f64, lot: [f64; 2]) -> usize {
    let target = rng.random_range(lot[0]..lot[1]);
    ((extent / target).round() as usize).max(1)
}

/// `n + 1` increasing cut positions from 0 to 1 with jittered spacing.
fn cuts(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
    let weights: Vec<f64> = (0..n).map(|_| rng.random_range(0.7..1.3)).collect();
    let total: f64 = weights.iter().sum();
    let mut acc = 0.0;
    let mut out = vec![0.0];
    for wgt in weights {
        acc += wgt / total;
        out.push(acc);
    }
    if let Some(last) = out.last_mut() {
        *last = 1.0;
    }
    out
}

fn ordinary_building(rng: &mut ChaCha8Rng, id: u32, footprint: Vec<Vec2>) -> Building {
    // Mostly mid- and high-rise so the flight altitude is inside a canyon.
    let r: f64 = rng.random_range(0.0..1.0);
    let height = if r < 0.12 {
        rng.random_range(9.0..18.0)
    } else if r < 0.72 {
        rng.random_range(26.0..60.0)
    } else {
        rng.random_range(60.0..110.0)
    };
    let base = FACADE_PALETTE[rng.random_range(0..FACADE_PALETTE.len())];
    let jitter = rng.random_range(-18i32..=18);
    let tint: [i32; 3] = [rng.random_range(-8..=8), rng.random_range(-8..=8), rng.random_range(-8..=8)];
    let color = [0, 1, 2].map(|k| (base[k] as i32 + jitter + tint[k]).clamp(30, 225) as u8);
    let glass: [[u8; 3]; 5] = [[40, 55, 75], [30, 40, 50], [60, 85, 105], [70, 70, 65], [35, 60, 70]];
    let windows = WindowPattern {
        floor_height: rng.random_range(3.0..4.2),
        spacing: rng.random_range(2.4..5.0),
        width_fraction: rng.random_range(0.35..0.8),
        height_fraction: rng.random_range(0.35..0.7),
        color: glass[rng.random_range(0..glass.len())],
    };
    Building { id, footprint, height, color, windows, landmark: None }
}

/// Turns a few buildings into landmarks, spread over the map: each chosen
/// from a different region so instructions can use them across the city.
fn place_landmarks(rng: &mut ChaCha8Rng, p: &CityParams, buildings: &mut [Building], streets: &[Street], size: [f64; 2]) {
    if buildings.is_empty() {
        return;
    }
    let mut order: Vec<usize> = (0..LANDMARKS.len()).collect();
    for k in (1..order.len()).rev() {
        let j = rng.random_range(0..=k);
        order.swap(k, j);
    }
    // Always include the three canonical ones first (red tower, rotunda,
    // yellow building) when there is room, then the shuffled rest.
    let mut chosen: Vec<usize> = vec![0, 1, 2];
    chosen.extend(order.into_iter().filter(|i| *i > 2));
    chosen.truncate(p.landmarks);
    let mut used: Vec<Vec2> = Vec::new();
    for &li in &chosen {
        let spec = &LANDMARKS[li];
        // Pick the candidate farthest from the landmarks already placed
        // among a few random draws: spreads them without a global search.
        let mut best: Option<(f64, usize)> = None;
        for _ in 0..64 {
            let i = rng.random_range(0..buildings.len());
            if buildings[i].landmark.is_some() {
                continue;
            }
            let c = centroid(&buildings[i].footprint);
            let inside = c[0] > 40.0 && c[1] > 40.0 && c[0] < size[0] - 40.0 && c[1] < size[1] - 40.0;
            // Only buildings on a street front: a landmark hidden in the
            // middle of a block could never be seen from the street.
            if !inside || !fronts_street(&buildings[i].footprint, streets, p.sidewalk) {
                continue;
            }
            let score = used.iter().map(|u| dist(*u, c)).fold(1e9, f64::min);
            if best.is_none_or(|b| score > b.0) {
                best = Some((score, i));
            }
        }
        let Some((_, i)) = best else { continue };
        let b = &mut buildings[i];
        used.push(centroid(&b.footprint));
        b.color = spec.color;
        b.landmark = Some(Landmark { description: spec.description.to_string(), kind: spec.kind });
        match spec.kind {
            LandmarkKind::Tower => {
                b.height = rng.random_range(140.0..180.0);
                b.windows.color = [25, 25, 30];
            }
            LandmarkKind::Coloured => {
                b.height = rng.random_range(30.0..55.0);
            }
            LandmarkKind::Rotunda => {
                // A many-sided footprint inscribed in the lot.
                let c = centroid(&b.footprint);
                let r = inscribed_radius(&b.footprint, c) * 0.95;
                if r > 4.0 {
                    let sides = 20;
                    b.footprint = (0..sides)
                        .map(|k| {
                            let a = k as f64 * std::f64::consts::TAU / sides as f64;
                            [c[0] + r * a.cos(), c[1] + r * a.sin()]
                        })
                        .collect();
                }
                b.height = rng.random_range(22.0..40.0);
                b.windows.width_fraction = 0.85;
                b.windows.height_fraction = 0.8;
                b.windows.color = [150, 225, 245];
            }
        }
    }
}

/// Whether some footprint vertex lies on the building line of a street
/// (within half its width plus the sidewalk plus a metre of the centre line).
fn fronts_street(footprint: &[Vec2], streets: &[Street], sidewalk: f64) -> bool {
    streets.iter().any(|s| {
        let reach = 0.5 * s.width + sidewalk + 1.0;
        footprint.iter().any(|v| point_segment_distance(*v, s.from, s.to) <= reach)
    })
}

fn point_segment_distance(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let e = [b[0] - a[0], b[1] - a[1]];
    let len2 = e[0] * e[0] + e[1] * e[1];
    let t = if len2 > 0.0 { (((p[0] - a[0]) * e[0] + (p[1] - a[1]) * e[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
    dist(p, [a[0] + t * e[0], a[1] + t * e[1]])
}

fn intersect(a0: Vec2, a1: Vec2, b0: Vec2, b1: Vec2) -> Vec2 {
    let r = [a1[0] - a0[0], a1[1] - a0[1]];
    let s = [b1[0] - b0[0], b1[1] - b0[1]];
    let den = r[0] * s[1] - r[1] * s[0];
    if den.abs() < 1e-12 {
        return a0;
    }
    let t = ((b0[0] - a0[0]) * s[1] - (b0[1] - a0[1]) * s[0]) / den;
    [a0[0] + t * r[0], a0[1] + t * r[1]]
}

fn dist(a: Vec2, b: Vec2) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn bilerp(q: &[Vec2; 4], u: f64, v: f64) -> Vec2 {
    let bottom = [q[0][0] + u * (q[1][0] - q[0][0]), q[0][1] + u * (q[1][1] - q[0][1])];
    let top = [q[3][0] + u * (q[2][0] - q[3][0]), q[3][1] + u * (q[2][1] - q[3][1])];
    [bottom[0] + v * (top[0] - bottom[0]), bottom[1] + v * (top[1] - bottom[1])]
}

/// Twice the signed area (positive for counter-clockwise).
fn signed_area(poly: &[Vec2]) -> f64 {
    let n = poly.len();
    (0..n).map(|i| poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1]).sum()
}

fn is_convex_ccw(poly: &[Vec2]) -> bool {
    let n = poly.len();
    n >= 3
        && (0..n).all(|i| {
            let a = poly[i];
            let b = poly[(i + 1) % n];
            let c = poly[(i + 2) % n];
            (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) > 1e-9
        })
}

fn centroid(poly: &[Vec2]) -> Vec2 {
    let n = poly.len() as f64;
    let s = poly.iter().fold([0.0, 0.0], |acc, p| [acc[0] + p[0], acc[1] + p[1]]);
    [s[0] / n, s[1] / n]
}

/// Distance from `c` (inside) to the nearest edge line of a convex polygon.
fn inscribed_radius(poly: &[Vec2], c: Vec2) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let a = poly[i];
            let b = poly[(i + 1) % n];
            let e = [b[0] - a[0], b[1] - a[1]];
            let len = (e[0] * e[0] + e[1] * e[1]).sqrt().max(1e-12);
            ((c[0] - a[0]) * e[1] - (c[1] - a[1]) * e[0]).abs() / len
        })
        .fold(f64::INFINITY, f64::min)
}

/// Junctions of a street network given as centre-line segments: the points
/// where three or more segment ends meet (within 1 cm). Returned with their
/// branch counts, in a deterministic order (sorted by x, then y).
pub fn junctions(streets: &[Street]) -> Vec<(Vec2, usize)> {
    let mut ends: Vec<Vec2> = streets.iter().flat_map(|s| [s.from, s.to]).collect();
    ends.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let mut out: Vec<(Vec2, usize)> = Vec::new();
    let mut used = vec![false; ends.len()];
    for i in 0..ends.len() {
        if used[i] {
            continue;
        }
        let mut count = 0;
        for j in i..ends.len() {
            if ends[j][0] - ends[i][0] > 0.01 {
                break;
            }
            if !used[j] && dist(ends[i], ends[j]) <= 0.01 {
                used[j] = true;
                count += 1;
            }
        }
        if count >= 3 {
            out.push((ends[i], count));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_map_different_seed_different_map() {
        let p = CityParams::default();
        let a = generate("x", 7, &p);
        let b = generate("x", 7, &p);
        let c = generate("x", 8, &p);
        assert_eq!(a, b);
        assert_ne!(a.buildings, c.buildings);
    }

    #[test]
    fn benchmark_maps_are_valid_and_have_enough_junctions() {
        let maps = benchmark_maps();
        assert_eq!(maps.len(), 4);
        let mut train = 0;
        for m in &maps {
            m.validate().unwrap();
            let j = junctions(&m.streets).len();
            let landmarks = m.buildings.iter().filter(|b| b.landmark.is_some()).count();
            assert!(landmarks >= 4, "{}: {landmarks} landmarks", m.name);
            let tall = m.buildings.iter().filter(|b| b.height > 25.0).count() as f64 / m.buildings.len() as f64;
            assert!(tall > 0.75, "{}: only {tall} of buildings above 25 m", m.name);
            if m.name == HARD_MAP_NAME {
                assert!(j >= 14, "hard map has {j} junctions");
            } else {
                train += j;
            }
        }
        assert!(train >= 70, "training maps have {train} junctions");
        assert_eq!(maps.last().map(|m| m.name.as_str()), Some(HARD_MAP_NAME));
    }

    #[test]
    fn network_is_irregular_with_t_junctions_and_varied_widths() {
        let m = &benchmark_maps()[0];
        let js = junctions(&m.streets);
        assert!(js.iter().any(|(_, n)| *n == 3), "some T-junctions");
        assert!(js.iter().any(|(_, n)| *n == 4), "some crossings");
        let widths: Vec<f64> = m.streets.iter().map(|s| s.width).collect();
        let (lo, hi) = widths.iter().fold((f64::INFINITY, 0.0f64), |(l, h), w| (l.min(*w), h.max(*w)));
        assert!(lo >= 10.0 && hi <= 24.0 && hi - lo > 5.0, "widths {lo}..{hi}");
        // Not a perfect grid: some streets are angled.
        let angled = m.streets.iter().filter(|s| {
            let (dx, dy) = ((s.to[0] - s.from[0]).abs(), (s.to[1] - s.from[1]).abs());
            dx.min(dy) / dx.max(dy) > 0.01
        });
        assert!(angled.count() > 10);
    }

    #[test]
    fn every_landmark_is_visible_from_a_street() {
        for m in benchmark_maps() {
            let idx = crate::spatial::CityIndex::new(&m);
            for (bi, b) in m.buildings.iter().enumerate().filter(|(_, b)| b.landmark.is_some()) {
                let c = centroid(&b.footprint);
                let target_z = 0.5 * b.height.min(40.0);
                let seen = m.streets.iter().any(|s| {
                    (0..=10).any(|k| {
                        let t = k as f64 / 10.0;
                        let p = [s.from[0] + t * (s.to[0] - s.from[0]), s.from[1] + t * (s.to[1] - s.from[1]), 15.0];
                        let d = [c[0] - p[0], c[1] - p[1], target_z - p[2]];
                        idx.cast_ray(p, d, 1000.0).is_some_and(|h| h.building == bi)
                    })
                });
                let name = b.landmark.as_ref().map(|l| l.description.clone()).unwrap_or_default();
                assert!(seen, "{}: {name} is not visible from any street", m.name);
            }
        }
    }

    #[test]
    fn buildings_stay_off_the_streets() {
        let m = &benchmark_maps()[1];
        let idx = crate::spatial::CityIndex::new(m);
        for s in &m.streets {
            let a = [s.from[0], s.from[1], 15.0];
            let b = [s.to[0], s.to[1], 15.0];
            // Every building line is at least half the narrowest street
            // (5 m) plus the 3 m sidewalk from any centre line, including
            // across the far side of a T-junction.
            assert!(!idx.segment_collides(a, b, 7.5), "{} from {:?} to {:?}", s.name, s.from, s.to);
        }
    }
}
