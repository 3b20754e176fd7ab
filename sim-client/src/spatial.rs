//! Spatial index over the buildings: collision checks, ray casts, clearance.
//!
//! Buildings are vertical extrusions of convex footprints, so a uniform 2D
//! grid over the ground plane is all the acceleration needed: every cell lists
//! the buildings whose footprint bounding box overlaps it. Queries visit only
//! the cells a segment or ray can touch. All geometry here is `f64` because
//! collision answers decide whether an episode ends; the renderer does its own
//! `f32` shading on top of [`CityIndex::walk_cells`].

use crate::city::{Bounds, CityMap};

/// Edge length of one grid cell, metres. About a quarter of a typical block,
/// so a building touches a handful of cells and a cell holds one or two
/// buildings.
const CELL_SIZE: f64 = 8.0;

/// A building prepared for queries: its footprint as half-planes.
#[derive(Debug, Clone)]
pub(crate) struct Prism {
    /// Footprint vertices, counter-clockwise.
    pub verts: Vec<[f64; 2]>,
    /// Outward unit normal of edge `i` (from `verts[i]` to `verts[i + 1]`).
    pub normals: Vec<[f64; 2]>,
    /// `normals[i] . p <= offsets[i]` for every `i` iff `p` is in the footprint.
    pub offsets: Vec<f64>,
    pub height: f64,
    pub min: [f64; 2],
    pub max: [f64; 2],
}

impl Prism {
    fn new(footprint: &[[f64; 2]], height: f64) -> Self {
        let n = footprint.len();
        let mut normals = Vec::with_capacity(n);
        let mut offsets = Vec::with_capacity(n);
        let mut min = [f64::INFINITY; 2];
        let mut max = [f64::NEG_INFINITY; 2];
        for i in 0..n {
            let a = footprint[i];
            let b = footprint[(i + 1) % n];
            let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
            let len = (ex * ex + ey * ey).sqrt().max(1e-12);
            // CCW polygon: the outward normal is the edge turned clockwise.
            let nrm = [ey / len, -ex / len];
            normals.push(nrm);
            offsets.push(nrm[0] * a[0] + nrm[1] * a[1]);
            for k in 0..2 {
                min[k] = min[k].min(a[k]);
                max[k] = max[k].max(a[k]);
            }
        }
        Self { verts: footprint.to_vec(), normals, offsets, height, min, max }
    }

    /// Horizontal signed distance to the footprint boundary: positive outside
    /// (exact Euclidean distance), negative or zero inside (minus the distance
    /// to the nearest edge line).
    pub fn signed_distance_2d(&self, p: [f64; 2]) -> f64 {
        let mut max_s = f64::NEG_INFINITY;
        for (nrm, off) in self.normals.iter().zip(&self.offsets) {
            max_s = max_s.max(nrm[0] * p[0] + nrm[1] * p[1] - off);
        }
        if max_s <= 0.0 {
            return max_s;
        }
        let n = self.verts.len();
        let mut best = f64::INFINITY;
        for i in 0..n {
            best = best.min(point_segment_distance(p, self.verts[i], self.verts[(i + 1) % n]));
        }
        best
    }

    /// Euclidean distance from a 3D point to the solid prism (0 inside).
    pub fn distance_3d(&self, p: [f64; 3]) -> f64 {
        // The prism is footprint x [0, height]: the squared distance to a
        // Cartesian product of convex sets is the sum of the squared parts.
        let dh = self.signed_distance_2d([p[0], p[1]]).max(0.0);
        let dz = (p[2] - self.height).max(0.0).max(-p[2]);
        (dh * dh + dz * dz).sqrt()
    }

    /// Clips the line `o + t d` for `t` in `[t0, t1]` against the prism grown
    /// by `grow` metres on every face (mitred corners). Returns the surviving
    /// interval and the index of the plane that limits its start (`edges`,
    /// then `n` = roof, `n + 1` = floor), `None` when nothing survives.
    fn clip(&self, o: [f64; 3], d: [f64; 3], mut t0: f64, mut t1: f64, grow: f64) -> Option<(f64, f64, usize)> {
        let n = self.normals.len();
        let mut enter_plane = usize::MAX;
        let mut plane = |nrm: [f64; 3], c: f64, idx: usize, t0: &mut f64, t1: &mut f64| -> bool {
            let num = c - (nrm[0] * o[0] + nrm[1] * o[1] + nrm[2] * o[2]);
            let den = nrm[0] * d[0] + nrm[1] * d[1] + nrm[2] * d[2];
            if den == 0.0 {
                return num >= 0.0;
            }
            let t = num / den;
            if den > 0.0 {
                if t < *t1 {
                    *t1 = t;
                }
            } else if t > *t0 {
                *t0 = t;
                enter_plane = idx;
            }
            *t0 <= *t1
        };
        for i in 0..n {
            let nrm = self.normals[i];
            if !plane([nrm[0], nrm[1], 0.0], self.offsets[i] + grow, i, &mut t0, &mut t1) {
                return None;
            }
        }
        if !plane([0.0, 0.0, 1.0], self.height + grow, n, &mut t0, &mut t1) {
            return None;
        }
        if !plane([0.0, 0.0, -1.0], grow, n + 1, &mut t0, &mut t1) {
            return None;
        }
        Some((t0, t1, enter_plane))
    }

    /// Whether the segment `a`-`b` comes within `margin` of the prism.
    fn segment_within(&self, a: [f64; 3], b: [f64; 3], margin: f64) -> bool {
        let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        // Touching the solid itself is the common collision: decide it exactly.
        if self.clip(a, d, 0.0, 1.0, 0.0).is_some() {
            return true;
        }
        if margin <= 0.0 {
            return false;
        }
        // The mitred grown prism contains every point within `margin`, so
        // outside the clipped interval the segment is certainly clear.
        let Some((t0, t1, _)) = self.clip(a, d, 0.0, 1.0, margin) else {
            return false;
        };
        // Distance to a convex set is convex along a line: golden-section
        // search finds its minimum over the surviving interval.
        let at = |t: f64| self.distance_3d([a[0] + t * d[0], a[1] + t * d[1], a[2] + t * d[2]]);
        let (mut lo, mut hi) = (t0, t1);
        if at(lo) <= margin || at(hi) <= margin {
            return true;
        }
        const INV_PHI: f64 = 0.618_033_988_749_894_9;
        let mut x1 = hi - INV_PHI * (hi - lo);
        let mut x2 = lo + INV_PHI * (hi - lo);
        let (mut f1, mut f2) = (at(x1), at(x2));
        for _ in 0..60 {
            if f1.min(f2) <= margin {
                return true;
            }
            if hi - lo < 1e-9 {
                break;
            }
            if f1 < f2 {
                hi = x2;
                x2 = x1;
                f2 = f1;
                x1 = hi - INV_PHI * (hi - lo);
                f1 = at(x1);
            } else {
                lo = x1;
                x1 = x2;
                f1 = f2;
                x2 = lo + INV_PHI * (hi - lo);
                f2 = at(x2);
            }
        }
        f1.min(f2) <= margin
    }

    /// First intersection of the ray `o + t d` (`t >= 0`) with the solid.
    /// Returns `t` and the outward normal of the face that was hit.
    fn ray_hit(&self, o: [f64; 3], d: [f64; 3], max_t: f64) -> Option<(f64, [f64; 3])> {
        let (t0, _t1, plane) = self.clip(o, d, 0.0, max_t, 0.0)?;
        let n = self.normals.len();
        let normal = if plane < n {
            [self.normals[plane][0], self.normals[plane][1], 0.0]
        } else if plane == n {
            [0.0, 0.0, 1.0]
        } else if plane == n + 1 {
            [0.0, 0.0, -1.0]
        } else {
            // The origin is inside the solid: report a hit right here, facing
            // back along the ray.
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-300);
            [-d[0] / len, -d[1] / len, -d[2] / len]
        };
        Some((t0, normal))
    }

    /// 2D interval `[t_in, t_out]` where the horizontal ray `o + t d` is
    /// inside the footprint, with the index of the edge it enters through
    /// (`usize::MAX` when `o` is inside). `t` may be negative.
    pub fn footprint_interval(&self, o: [f64; 2], d: [f64; 2]) -> Option<(f64, f64, usize)> {
        let mut t0 = f64::NEG_INFINITY;
        let mut t1 = f64::INFINITY;
        let mut edge = usize::MAX;
        for (i, (nrm, off)) in self.normals.iter().zip(&self.offsets).enumerate() {
            let num = off - (nrm[0] * o[0] + nrm[1] * o[1]);
            let den = nrm[0] * d[0] + nrm[1] * d[1];
            if den == 0.0 {
                if num < 0.0 {
                    return None;
                }
                continue;
            }
            let t = num / den;
            if den > 0.0 {
                t1 = t1.min(t);
            } else if t > t0 {
                t0 = t;
                edge = i;
            }
            if t0 > t1 {
                return None;
            }
        }
        Some((t0, t1, edge))
    }
}

fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
    let (px, py) = (p[0] - a[0], p[1] - a[1]);
    let len2 = ex * ex + ey * ey;
    let t = if len2 > 0.0 { ((px * ex + py * ey) / len2).clamp(0.0, 1.0) } else { 0.0 };
    let (dx, dy) = (px - t * ex, py - t * ey);
    (dx * dx + dy * dy).sqrt()
}

/// Where a ray first meets a building.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (normalised) ray direction, metres.
    pub t: f64,
    /// Index into `CityMap::buildings`.
    pub building: usize,
    /// Outward unit normal of the face hit: horizontal for walls, `+z` for
    /// roofs.
    pub normal: [f64; 3],
    /// World position of the hit.
    pub point: [f64; 3],
}

/// Uniform-grid index over a map's buildings. Build once per map; all queries
/// take `&self`, so one index can serve many threads.
#[derive(Debug, Clone)]
pub struct CityIndex {
    pub(crate) prisms: Vec<Prism>,
    origin: [f64; 2],
    cell: f64,
    nx: usize,
    ny: usize,
    /// CSR layout: buildings of cell `c` are `items[starts[c]..starts[c + 1]]`.
    starts: Vec<u32>,
    items: Vec<u32>,
    max_height: f64,
}

impl CityIndex {
    /// Builds the index. Works on any map (validated or not); degenerate
    /// footprints simply never collide.
    pub fn new(map: &CityMap) -> Self {
        let prisms: Vec<Prism> = map.buildings.iter().map(|b| Prism::new(&b.footprint, b.height)).collect();
        let mut lo = map.bounds.min;
        let mut hi = map.bounds.max;
        for p in &prisms {
            for k in 0..2 {
                if p.min[k].is_finite() && p.max[k].is_finite() {
                    lo[k] = lo[k].min(p.min[k]);
                    hi[k] = hi[k].max(p.max[k]);
                }
            }
        }
        let Bounds { .. } = map.bounds;
        let cell = CELL_SIZE;
        let span = |k: usize| ((hi[k] - lo[k]) / cell).ceil().clamp(1.0, 4096.0) as usize;
        let (nx, ny) = (span(0), span(1));
        let mut per_cell: Vec<Vec<u32>> = vec![Vec::new(); nx * ny];
        let mut max_height: f64 = 0.0;
        for (i, p) in prisms.iter().enumerate() {
            if !(p.min[0].is_finite() && p.max[0].is_finite() && p.min[1].is_finite() && p.max[1].is_finite()) {
                continue;
            }
            max_height = max_height.max(p.height);
            let cx0 = (((p.min[0] - lo[0]) / cell).floor().max(0.0) as usize).min(nx - 1);
            let cx1 = (((p.max[0] - lo[0]) / cell).floor().max(0.0) as usize).min(nx - 1);
            let cy0 = (((p.min[1] - lo[1]) / cell).floor().max(0.0) as usize).min(ny - 1);
            let cy1 = (((p.max[1] - lo[1]) / cell).floor().max(0.0) as usize).min(ny - 1);
            for cy in cy0..=cy1 {
                for cx in cx0..=cx1 {
                    per_cell[cy * nx + cx].push(i as u32);
                }
            }
        }
        let mut starts = Vec::with_capacity(nx * ny + 1);
        let mut items = Vec::new();
        starts.push(0);
        for c in per_cell {
            items.extend(c);
            starts.push(items.len() as u32);
        }
        Self { prisms, origin: lo, cell, nx, ny, starts, items, max_height }
    }

    /// Number of buildings indexed (same as the map's).
    pub fn len(&self) -> usize {
        self.prisms.len()
    }

    /// True when the map has no buildings.
    pub fn is_empty(&self) -> bool {
        self.prisms.is_empty()
    }

    /// Tallest roof in the map, metres.
    pub fn max_height(&self) -> f64 {
        self.max_height
    }

    fn cell_items(&self, cx: usize, cy: usize) -> &[u32] {
        let c = cy * self.nx + cx;
        &self.items[self.starts[c] as usize..self.starts[c + 1] as usize]
    }

    /// Clamped cell coordinate of a world coordinate along axis `k`.
    fn cell_coord(&self, v: f64, k: usize) -> usize {
        let n = if k == 0 { self.nx } else { self.ny };
        let c = ((v - self.origin[k]) / self.cell).floor();
        if c.is_nan() || c < 0.0 {
            0
        } else {
            (c as usize).min(n - 1)
        }
    }

    /// True if the segment from `a` to `b` comes within `margin` metres of any
    /// building volume, or any point of it is lower than `margin` above the
    /// ground. This is the collision test for one motion primitive.
    /// Non-finite input counts as a collision (never fly into NaN).
    pub fn segment_collides(&self, a: [f64; 3], b: [f64; 3], margin: f64) -> bool {
        if a.iter().chain(b.iter()).any(|v| !v.is_finite()) || !margin.is_finite() {
            return true;
        }
        let margin = margin.max(0.0);
        if a[2].min(b[2]) < margin {
            return true;
        }
        if a[2].min(b[2]) > self.max_height + margin {
            return false;
        }
        let smin = [a[0].min(b[0]) - margin, a[1].min(b[1]) - margin];
        let smax = [a[0].max(b[0]) + margin, a[1].max(b[1]) + margin];
        let (cx0, cx1) = (self.cell_coord(smin[0], 0), self.cell_coord(smax[0], 0));
        let (cy0, cy1) = (self.cell_coord(smin[1], 1), self.cell_coord(smax[1], 1));
        for cy in cy0..=cy1 {
            for cx in cx0..=cx1 {
                for &i in self.cell_items(cx, cy) {
                    let p = &self.prisms[i as usize];
                    if p.max[0] < smin[0] || p.min[0] > smax[0] || p.max[1] < smin[1] || p.min[1] > smax[1] {
                        continue;
                    }
                    if a[2].min(b[2]) > p.height + margin {
                        continue;
                    }
                    if p.segment_within(a, b, margin) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Horizontal distance from `p` to the nearest wall of a building that
    /// reaches the altitude `p[2]` (buildings whose roof is below `p[2]` are
    /// not beside the point and are ignored). Negative or zero inside a
    /// footprint. `f64::INFINITY` when no building qualifies.
    pub fn point_clearance(&self, p: [f64; 3]) -> f64 {
        let q = [p[0], p[1]];
        let tall_enough = |pr: &Prism| pr.height >= p[2];
        let inside_grid = (0..2).all(|k| {
            let n = if k == 0 { self.nx } else { self.ny };
            q[k] >= self.origin[k] && q[k] < self.origin[k] + n as f64 * self.cell
        });
        if !inside_grid {
            return self
                .prisms
                .iter()
                .filter(|pr| tall_enough(pr))
                .map(|pr| pr.signed_distance_2d(q))
                .fold(f64::INFINITY, f64::min);
        }
        let (cx, cy) = (self.cell_coord(q[0], 0) as i64, self.cell_coord(q[1], 1) as i64);
        let mut best = f64::INFINITY;
        let max_ring = self.nx.max(self.ny) as i64;
        for r in 0..=max_ring {
            for y in (cy - r)..=(cy + r) {
                for x in (cx - r)..=(cx + r) {
                    let on_ring = (y - cy).abs() == r || (x - cx).abs() == r;
                    if !on_ring || x < 0 || y < 0 || x >= self.nx as i64 || y >= self.ny as i64 {
                        continue;
                    }
                    for &i in self.cell_items(x as usize, y as usize) {
                        let pr = &self.prisms[i as usize];
                        if tall_enough(pr) {
                            best = best.min(pr.signed_distance_2d(q));
                        }
                    }
                }
            }
            // Every building not yet seen lies outside the (2r+1)^2 block of
            // cells around p, hence at least r cells away.
            if best <= r as f64 * self.cell {
                break;
            }
        }
        best
    }

    /// Visits the grid cells crossed by the horizontal ray `o + t d`
    /// (`d` need not be unit; `t` in units of `d`) in order, for `t` in
    /// `[0, max_t]`. `visit(items, t_enter, t_exit)` gets each cell's
    /// building indices and the ray's parameter range inside the cell; return
    /// `false` to stop.
    pub(crate) fn walk_cells(&self, o: [f64; 2], d: [f64; 2], max_t: f64, mut visit: impl FnMut(&[u32], f64, f64) -> bool) {
        let gmin = self.origin;
        let gmax = [gmin[0] + self.nx as f64 * self.cell, gmin[1] + self.ny as f64 * self.cell];
        let mut t0: f64 = 0.0;
        let mut t1 = max_t;
        for k in 0..2 {
            if d[k] == 0.0 {
                if o[k] < gmin[k] || o[k] >= gmax[k] {
                    return;
                }
            } else {
                let ta = (gmin[k] - o[k]) / d[k];
                let tb = (gmax[k] - o[k]) / d[k];
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
        }
        if !(t0 <= t1) {
            return;
        }
        let start = [o[0] + t0 * d[0], o[1] + t0 * d[1]];
        let mut c = [self.cell_coord(start[0], 0) as i64, self.cell_coord(start[1], 1) as i64];
        let n = [self.nx as i64, self.ny as i64];
        let mut step = [0i64; 2];
        let mut t_next = [f64::INFINITY; 2];
        let mut t_delta = [f64::INFINITY; 2];
        for k in 0..2 {
            if d[k] > 0.0 {
                step[k] = 1;
                t_next[k] = (gmin[k] + (c[k] + 1) as f64 * self.cell - o[k]) / d[k];
                t_delta[k] = self.cell / d[k];
            } else if d[k] < 0.0 {
                step[k] = -1;
                t_next[k] = (gmin[k] + c[k] as f64 * self.cell - o[k]) / d[k];
                t_delta[k] = -self.cell / d[k];
            }
        }
        let mut t_cur = t0;
        loop {
            let t_exit = t_next[0].min(t_next[1]).min(t1);
            let items = self.cell_items(c[0] as usize, c[1] as usize);
            if !visit(items, t_cur, t_exit) || t_exit >= t1 {
                return;
            }
            let k = if t_next[0] < t_next[1] { 0 } else { 1 };
            c[k] += step[k];
            if c[k] < 0 || c[k] >= n[k] {
                return;
            }
            t_cur = t_exit;
            t_next[k] += t_delta[k];
        }
    }

    /// First building surface (wall or roof) hit by the ray from `origin`
    /// along `dir` within `max_t` metres. `dir` need not be unit; `t` in the
    /// result is metres along it. The ground is not a building: a ray that
    /// reaches z = 0 first returns whatever building lies beyond, if any, so
    /// callers that care about the ground intersect it themselves.
    pub fn cast_ray(&self, origin: [f64; 3], dir: [f64; 3], max_t: f64) -> Option<Hit> {
        let len = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
        if !(len > 0.0) || !len.is_finite() || origin.iter().any(|v| !v.is_finite()) || !(max_t >= 0.0) {
            return None;
        }
        let d = [dir[0] / len, dir[1] / len, dir[2] / len];
        let mut best: Option<(f64, usize, [f64; 3])> = None;
        let max_h = self.max_height;
        self.walk_cells([origin[0], origin[1]], [d[0], d[1]], max_t, |items, t_in, t_out| {
            // Above every roof and climbing: nothing left to hit.
            if d[2] >= 0.0 && origin[2] + d[2] * t_in > max_h {
                return false;
            }
            for &i in items {
                let limit = best.map_or(max_t, |b| b.0);
                if let Some((t, nrm)) = self.prisms[i as usize].ray_hit(origin, d, limit) {
                    if best.is_none_or(|b| t < b.0 || (t == b.0 && (i as usize) < b.1)) {
                        best = Some((t, i as usize, nrm));
                    }
                }
            }
            // A hit inside this cell cannot be beaten by later cells.
            !matches!(best, Some((t, _, _)) if t <= t_out)
        });
        // Purely vertical rays walk no cells in some edge cases; fall back.
        best.map(|(t, building, normal)| Hit {
            t,
            building,
            normal,
            point: [origin[0] + t * d[0], origin[1] + t * d[1], origin[2] + t * d[2]],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::{Building, WindowPattern, MAP_FORMAT_VERSION};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A random little city of rotated boxes and octagons, built here so the
    /// index is tested independently of the generator.
    fn random_city(seed: u64, n: usize) -> CityMap {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut buildings = Vec::new();
        for id in 0..n {
            let c = [rng.random_range(0.0..200.0), rng.random_range(0.0..200.0)];
            let sides = if rng.random_bool(0.3) { 8 } else { 4 };
            let r = rng.random_range(3.0..15.0);
            let rot: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let footprint = (0..sides)
                .map(|k| {
                    let a = rot + k as f64 * std::f64::consts::TAU / sides as f64;
                    [c[0] + r * a.cos(), c[1] + r * a.sin()]
                })
                .collect();
            buildings.push(Building {
                id: id as u32,
                footprint,
                height: rng.random_range(5.0..60.0),
                color: [128, 128, 128],
                windows: WindowPattern {
                    floor_height: 3.0,
                    spacing: 3.0,
                    width_fraction: 0.5,
                    height_fraction: 0.5,
                    color: [20, 30, 40],
                },
                landmark: None,
            });
        }
        CityMap {
            format_version: MAP_FORMAT_VERSION,
            name: "test".into(),
            seed,
            bounds: Bounds { min: [0.0, 0.0], max: [200.0, 200.0] },
            streets: vec![],
            buildings,
        }
    }

    /// Brute-force distance from a segment to a prism by dense sampling.
    fn sampled_segment_distance(p: &Prism, a: [f64; 3], b: [f64; 3]) -> f64 {
        (0..=400)
            .map(|i| {
                let t = i as f64 / 400.0;
                p.distance_3d([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])])
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn segment_collides_matches_brute_force() {
        let map = random_city(1, 60);
        let idx = CityIndex::new(&map);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..3000 {
            let a = [rng.random_range(-10.0..210.0), rng.random_range(-10.0..210.0), rng.random_range(0.5..70.0)];
            let len = rng.random_range(0.0..12.0);
            let th: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let dz = rng.random_range(-3.0..3.0);
            let b = [a[0] + len * th.cos(), a[1] + len * th.sin(), a[2] + dz];
            let margin = rng.random_range(0.0..2.0);
            let mut brute = a[2].min(b[2]) < margin;
            let mut ambiguous = false;
            for p in &idx.prisms {
                // Far-away prisms cannot matter; skip them to keep the test fast.
                let far = (0..2).any(|k| a[k].min(b[k]) > p.max[k] + 3.0 || a[k].max(b[k]) < p.min[k] - 3.0);
                if far {
                    continue;
                }
                let dist = sampled_segment_distance(p, a, b);
                // Sampling overestimates by at most half a sample step (< 0.02 m).
                if (dist - margin).abs() < 0.03 {
                    ambiguous = true;
                }
                brute |= dist <= margin;
            }
            if ambiguous {
                continue;
            }
            let got = idx.segment_collides(a, b, margin);
            assert_eq!(got, brute, "a={a:?} b={b:?} margin={margin}");
            if got {
                hits += 1
            } else {
                misses += 1
            }
        }
        assert!(hits > 200 && misses > 200, "test must exercise both answers: {hits} hits, {misses} misses");
    }

    #[test]
    fn segment_collides_ground_and_nan() {
        let idx = CityIndex::new(&random_city(3, 0));
        assert!(idx.segment_collides([0.0, 0.0, 5.0], [3.0, 0.0, 0.5], 1.0));
        assert!(!idx.segment_collides([0.0, 0.0, 5.0], [3.0, 0.0, 1.5], 1.0));
        assert!(idx.segment_collides([0.0, 0.0, f64::NAN], [3.0, 0.0, 10.0], 1.0));
    }

    #[test]
    fn segment_collides_margin_near_a_wall() {
        let mut map = random_city(4, 0);
        map.buildings = random_city(4, 1).buildings;
        map.buildings[0].footprint = vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]];
        map.buildings[0].height = 30.0;
        let idx = CityIndex::new(&map);
        // Flying parallel to the east wall at 1.5 m.
        assert!(!idx.segment_collides([11.5, -5.0, 10.0], [11.5, 15.0, 10.0], 1.0));
        assert!(idx.segment_collides([11.5, -5.0, 10.0], [11.5, 15.0, 10.0], 2.0));
        // Passing a corner diagonally: closest approach sqrt(2) * 1 m.
        assert!(!idx.segment_collides([12.0, 10.0, 10.0], [10.0, 12.0, 10.0], 1.4));
        assert!(idx.segment_collides([12.0, 10.0, 10.0], [10.0, 12.0, 10.0], 1.42));
        // Over the roof.
        assert!(!idx.segment_collides([2.0, 2.0, 31.5], [8.0, 8.0, 31.5], 1.0));
        assert!(idx.segment_collides([2.0, 2.0, 30.5], [8.0, 8.0, 31.5], 1.0));
    }

    /// Brute-force ray cast over every building, no grid.
    fn brute_ray(idx: &CityIndex, o: [f64; 3], d: [f64; 3], max_t: f64) -> Option<(f64, usize)> {
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let d = [d[0] / len, d[1] / len, d[2] / len];
        let mut best: Option<(f64, usize)> = None;
        for (i, p) in idx.prisms.iter().enumerate() {
            if let Some((t, _)) = p.ray_hit(o, d, max_t) {
                if best.is_none_or(|b| t < b.0) {
                    best = Some((t, i));
                }
            }
        }
        best
    }

    #[test]
    fn cast_ray_matches_brute_force_and_lands_on_surfaces() {
        let map = random_city(5, 80);
        let idx = CityIndex::new(&map);
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let (mut n_hit, mut n_roof) = (0, 0);
        for _ in 0..3000 {
            let o = [rng.random_range(-50.0..250.0), rng.random_range(-50.0..250.0), rng.random_range(0.5..80.0)];
            let d = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-0.6..0.3)];
            if idx.prisms.iter().any(|p| p.distance_3d(o) == 0.0) {
                continue;
            }
            let max_t = rng.random_range(10.0..400.0);
            let got = idx.cast_ray(o, d, max_t);
            let want = brute_ray(&idx, o, d, max_t);
            match (got, want) {
                (None, None) => {}
                (Some(h), Some((t, _))) => {
                    assert!((h.t - t).abs() < 1e-9, "t {} vs {}", h.t, t);
                    let p = &idx.prisms[h.building];
                    assert!(p.distance_3d(h.point) < 1e-6, "hit point is on the building");
                    n_hit += 1;
                    if h.normal[2] > 0.5 {
                        n_roof += 1;
                        assert!((h.point[2] - p.height).abs() < 1e-6);
                    } else {
                        assert!(p.signed_distance_2d([h.point[0], h.point[1]]).abs() < 1e-6);
                        // The ray came from outside through this wall.
                        let dn = h.normal[0] * d[0] + h.normal[1] * d[1];
                        assert!(dn <= 0.0);
                    }
                }
                (g, w) => panic!("grid {g:?} vs brute {w:?} for o={o:?} d={d:?}"),
            }
        }
        assert!(n_hit > 300 && n_roof > 20, "{n_hit} hits, {n_roof} roofs");
    }

    #[test]
    fn point_clearance_matches_brute_force() {
        let map = random_city(7, 50);
        let idx = CityIndex::new(&map);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for _ in 0..500 {
            let p = [rng.random_range(-30.0..230.0), rng.random_range(-30.0..230.0), rng.random_range(0.0..50.0)];
            let want = idx
                .prisms
                .iter()
                .filter(|pr| pr.height >= p[2])
                .map(|pr| pr.signed_distance_2d([p[0], p[1]]))
                .fold(f64::INFINITY, f64::min);
            let got = idx.point_clearance(p);
            assert!((got - want).abs() < 1e-9, "{got} vs {want} at {p:?}");
        }
    }
}
