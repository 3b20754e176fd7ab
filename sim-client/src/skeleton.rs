//! Bird's-eye occupancy grids and Zhang-Suen thinning.
//!
//! The OpenFly toolchain finds intersections by skeletonising a top-down image of
//! the free space; we do the same on a raster of the street surface, so the
//! benchmark's intersections come from the same kind of process and are tested
//! against the generator's own street layout rather than copied from it.

use crate::city::CityMap;

/// A boolean raster over the ground plane. Cell `(i, j)` covers
/// `[origin + i*res, origin + (i+1)*res) x [..]`; row-major, `j` is the row (y).
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    pub origin: [f64; 2],
    pub resolution: f64,
    pub width: usize,
    pub height: usize,
    pub cells: Vec<bool>,
}

impl Grid {
    /// An all-false grid covering `[min, max]` with a margin of one cell.
    pub fn empty(min: [f64; 2], max: [f64; 2], resolution: f64) -> Self {
        let origin = [min[0] - resolution, min[1] - resolution];
        let width = (((max[0] - min[0]) / resolution).ceil() as usize + 2).max(1);
        let height = (((max[1] - min[1]) / resolution).ceil() as usize + 2).max(1);
        Grid { origin, resolution, width, height, cells: vec![false; width * height] }
    }

    pub fn get(&self, i: usize, j: usize) -> bool {
        self.cells[j * self.width + i]
    }

    /// False outside the grid.
    pub fn get_signed(&self, i: i64, j: i64) -> bool {
        i >= 0 && j >= 0 && (i as usize) < self.width && (j as usize) < self.height && self.get(i as usize, j as usize)
    }

    pub fn set(&mut self, i: usize, j: usize, v: bool) {
        self.cells[j * self.width + i] = v;
    }

    /// World coordinates of a cell centre.
    pub fn center(&self, i: usize, j: usize) -> [f64; 2] {
        [self.origin[0] + (i as f64 + 0.5) * self.resolution, self.origin[1] + (j as f64 + 0.5) * self.resolution]
    }

    /// The cell containing a world point, if inside.
    pub fn cell_of(&self, p: [f64; 2]) -> Option<(usize, usize)> {
        let i = ((p[0] - self.origin[0]) / self.resolution).floor();
        let j = ((p[1] - self.origin[1]) / self.resolution).floor();
        if i >= 0.0 && j >= 0.0 && (i as usize) < self.width && (j as usize) < self.height {
            Some((i as usize, j as usize))
        } else {
            None
        }
    }

    pub fn count(&self) -> usize {
        self.cells.iter().filter(|c| **c).count()
    }

    /// Set every cell whose centre is within `radius` of the segment `a`-`b`
    /// (a capsule), visiting only the segment's bounding box.
    pub fn fill_capsule(&mut self, a: [f64; 2], b: [f64; 2], radius: f64) {
        let lo = [a[0].min(b[0]) - radius, a[1].min(b[1]) - radius];
        let hi = [a[0].max(b[0]) + radius, a[1].max(b[1]) + radius];
        let (i0, j0) = self.clamped_cell(lo);
        let (i1, j1) = self.clamped_cell(hi);
        for j in j0..=j1 {
            for i in i0..=i1 {
                if point_segment_distance(self.center(i, j), a, b) <= radius {
                    self.set(i, j, true);
                }
            }
        }
    }

    fn clamped_cell(&self, p: [f64; 2]) -> (usize, usize) {
        let i = ((p[0] - self.origin[0]) / self.resolution).floor().max(0.0) as usize;
        let j = ((p[1] - self.origin[1]) / self.resolution).floor().max(0.0) as usize;
        (i.min(self.width - 1), j.min(self.height - 1))
    }
}

/// Distance from `p` to the segment `a`-`b`.
pub fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    let t = if len2 > 0.0 { (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
    let q = [a[0] + t * d[0], a[1] + t * d[1]];
    ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()
}

/// The street surface seen from above: cells within half a street's width of its
/// centre-line, clipped to the map bounds (streets leaving the map end there).
pub fn street_surface(map: &CityMap, resolution: f64) -> Grid {
    let mut grid = Grid::empty(map.bounds.min, map.bounds.max, resolution);
    for s in &map.streets {
        grid.fill_capsule(s.from, s.to, s.width / 2.0);
    }
    for j in 0..grid.height {
        for i in 0..grid.width {
            let c = grid.center(i, j);
            let inside = c[0] >= map.bounds.min[0] && c[0] <= map.bounds.max[0] && c[1] >= map.bounds.min[1] && c[1] <= map.bounds.max[1];
            if !inside {
                grid.set(i, j, false);
            }
        }
    }
    grid
}

/// The 8 neighbours in Zhang-Suen order P2..P9: N, NE, E, SE, S, SW, W, NW
/// (with `j` growing north).
pub const NEIGHBOURS: [(i64, i64); 8] = [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)];

/// Zhang-Suen thinning (1984): peel boundary cells in two alternating
/// sub-iterations until nothing changes, leaving a one-cell-wide, connected
/// skeleton that preserves the topology (junctions, ends) of the shape.
pub fn zhang_suen(grid: &Grid) -> Grid {
    let mut g = grid.clone();
    let mut to_clear = Vec::new();
    loop {
        let mut changed = false;
        for pass in 0..2 {
            to_clear.clear();
            for j in 0..g.height {
                for i in 0..g.width {
                    if !g.get(i, j) {
                        continue;
                    }
                    let p: [bool; 8] = NEIGHBOURS.map(|(di, dj)| g.get_signed(i as i64 + di, j as i64 + dj));
                    let b = p.iter().filter(|x| **x).count();
                    if !(2..=6).contains(&b) {
                        continue;
                    }
                    let a = (0..8).filter(|&k| !p[k] && p[(k + 1) % 8]).count();
                    if a != 1 {
                        continue;
                    }
                    // p[0]=P2 (N), p[2]=P4 (E), p[4]=P6 (S), p[6]=P8 (W).
                    let ok = if pass == 0 {
                        !(p[0] && p[2] && p[4]) && !(p[2] && p[4] && p[6])
                    } else {
                        !(p[0] && p[2] && p[6]) && !(p[0] && p[4] && p[6])
                    };
                    if ok {
                        to_clear.push((i, j));
                    }
                }
            }
            changed |= !to_clear.is_empty();
            for &(i, j) in &to_clear {
                g.set(i, j, false);
            }
        }
        if !changed {
            return g;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_a_bar_leaves_a_line() {
        let mut g = Grid::empty([0.0, 0.0], [40.0, 10.0], 1.0);
        g.fill_capsule([5.0, 5.0], [35.0, 5.0], 3.0);
        let s = zhang_suen(&g);
        assert!(s.count() > 25 && s.count() < 40, "{}", s.count());
        // Every skeleton cell lies near the bar's axis.
        for j in 0..s.height {
            for i in 0..s.width {
                if s.get(i, j) {
                    assert!((s.center(i, j)[1] - 5.0).abs() <= 1.5);
                }
            }
        }
    }

    #[test]
    fn thinning_is_idempotent() {
        let mut g = Grid::empty([0.0, 0.0], [30.0, 30.0], 1.0);
        g.fill_capsule([2.0, 15.0], [28.0, 15.0], 3.0);
        g.fill_capsule([15.0, 2.0], [15.0, 28.0], 3.0);
        let s = zhang_suen(&g);
        assert_eq!(zhang_suen(&s), s);
    }
}
