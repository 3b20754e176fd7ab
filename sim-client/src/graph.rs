//! The street skeleton as a graph; its junctions (three or more branches) are the
//! benchmark's intersections.
//!
//! Pipeline: street surface raster -> Zhang-Suen skeleton -> node cells (cells
//! whose skeleton degree is not 2) clustered into nodes -> edges traced along the
//! skeleton between nodes -> clean-up (spurs from rectangular street ends and
//! corners pruned, junction pairs joined by a very short edge merged, degree-2
//! nodes contracted). Node positions are cell-centre means, so they are accurate
//! to about a cell.

use std::collections::{BinaryHeap, HashMap};

use crate::city::CityMap;
use crate::skeleton::{street_surface, zhang_suen, Grid, NEIGHBOURS};

/// Knobs of the extraction, in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraphParams {
    /// Raster cell size.
    pub resolution: f64,
    /// Node cells closer than this are one node (thick skeleton spots at junctions).
    pub cluster_radius: f64,
    /// Dead-end edges shorter than this are thinning artefacts, not streets.
    pub spur_length: f64,
    /// Junctions joined by an edge shorter than this are one intersection
    /// (wide or oblique crossings thin into two nearby 3-way junctions).
    pub junction_merge: f64,
}

impl Default for GraphParams {
    fn default() -> Self {
        GraphParams { resolution: 1.0, cluster_radius: 3.0, spur_length: 15.0, junction_merge: 12.0 }
    }
}

/// A node of the street graph: a junction (degree >= 3), a street end (degree 1),
/// or (only on closed loops) a degree-2 anchor.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    pub position: [f64; 2],
    /// Incident edge indices.
    pub edges: Vec<usize>,
}

impl Node {
    pub fn degree(&self) -> usize {
        self.edges.len()
    }
    pub fn is_junction(&self) -> bool {
        self.edges.len() >= 3
    }
}

/// A street stretch between two nodes, following the skeleton.
#[derive(Debug, Clone, PartialEq)]
pub struct Edge {
    pub a: usize,
    pub b: usize,
    /// Skeleton points from node `a` to node `b`, both node positions included.
    pub polyline: Vec<[f64; 2]>,
    pub length: f64,
}

impl Edge {
    /// The other end of the edge.
    pub fn other(&self, node: usize) -> usize {
        if self.a == node {
            self.b
        } else {
            self.a
        }
    }

    /// The polyline oriented to start at `node`.
    pub fn polyline_from(&self, node: usize) -> Vec<[f64; 2]> {
        let mut p = self.polyline.clone();
        if self.a != node {
            p.reverse();
        }
        p
    }
}

/// The street graph of one map.
#[derive(Debug, Clone, PartialEq)]
pub struct StreetGraph {
    pub nodes: Vec<Node>,
    pub edges: Vec<Edge>,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn polyline_length(p: &[[f64; 2]]) -> f64 {
    p.windows(2).map(|w| dist(w[0], w[1])).sum()
}

/// Point at arc length `s` along a polyline (clamped to its ends).
pub fn point_along(p: &[[f64; 2]], s: f64) -> [f64; 2] {
    let mut left = s.max(0.0);
    for w in p.windows(2) {
        let l = dist(w[0], w[1]);
        if left <= l && l > 0.0 {
            let t = left / l;
            return [w[0][0] + t * (w[1][0] - w[0][0]), w[0][1] + t * (w[1][1] - w[0][1])];
        }
        left -= l;
    }
    p.last().copied().unwrap_or([0.0, 0.0])
}

impl StreetGraph {
    /// Extract the graph of a map's streets.
    pub fn from_map(map: &CityMap, params: &GraphParams) -> Self {
        let surface = street_surface(map, params.resolution);
        Self::from_skeleton(&zhang_suen(&surface), params)
    }

    /// Build the graph from a one-cell-wide skeleton raster.
    pub fn from_skeleton(skel: &Grid, params: &GraphParams) -> Self {
        let w = skel.width as i64;
        let idx = |i: i64, j: i64| (j * w + i) as usize;
        let on = |i: i64, j: i64| skel.get_signed(i, j);
        let degree = |i: i64, j: i64| NEIGHBOURS.iter().filter(|(di, dj)| on(i + di, j + dj)).count();

        // 1. Node cells, clustered by proximity (union-find).
        let mut node_cells: Vec<(i64, i64)> = Vec::new();
        for j in 0..skel.height as i64 {
            for i in 0..w {
                if on(i, j) && degree(i, j) != 2 {
                    node_cells.push((i, j));
                }
            }
        }
        let r_cells = (params.cluster_radius / skel.resolution).ceil() as i64;
        let mut parent: Vec<usize> = (0..node_cells.len()).collect();
        fn find(parent: &mut [usize], x: usize) -> usize {
            let mut r = x;
            while parent[r] != r {
                r = parent[r];
            }
            let mut y = x;
            while parent[y] != r {
                let next = parent[y];
                parent[y] = r;
                y = next;
            }
            r
        }
        let cell_pos: HashMap<(i64, i64), usize> = node_cells.iter().enumerate().map(|(k, c)| (*c, k)).collect();
        for (k, &(i, j)) in node_cells.iter().enumerate() {
            // Isolated cells and end cells (degree <= 1) are their own node unless
            // touching another node cell; junction cells merge within the radius.
            let r = if degree(i, j) >= 3 { r_cells } else { 1 };
            for dj in -r..=r {
                for di in -r..=r {
                    if let Some(&other) = cell_pos.get(&(i + di, j + dj)) {
                        let (oi, oj) = node_cells[other];
                        let both_junction = degree(oi, oj) >= 3 && degree(i, j) >= 3;
                        if both_junction || (di.abs() <= 1 && dj.abs() <= 1) {
                            let (a, b) = (find(&mut parent, k), find(&mut parent, other));
                            if a != b {
                                parent[a.max(b)] = a.min(b);
                            }
                        }
                    }
                }
            }
        }
        let mut cluster_of_root: HashMap<usize, usize> = HashMap::new();
        let mut node_of_cell: HashMap<usize, usize> = HashMap::new();
        let mut sums: Vec<([f64; 2], usize)> = Vec::new();
        for (k, &(i, j)) in node_cells.iter().enumerate() {
            let root = find(&mut parent, k);
            let n = *cluster_of_root.entry(root).or_insert_with(|| {
                sums.push(([0.0, 0.0], 0));
                sums.len() - 1
            });
            node_of_cell.insert(idx(i, j), n);
            let c = skel.center(i as usize, j as usize);
            sums[n].0[0] += c[0];
            sums[n].0[1] += c[1];
            sums[n].1 += 1;
        }
        let mut nodes: Vec<Node> =
            sums.iter().map(|(s, n)| Node { position: [s[0] / *n as f64, s[1] / *n as f64], edges: Vec::new() }).collect();

        // 2. Trace edges: from every node cell, walk each non-node neighbour along
        // degree-2 cells until a node cell is reached.
        let mut visited = vec![false; skel.cells.len()];
        let mut edges: Vec<Edge> = Vec::new();
        for &(i, j) in &node_cells {
            let start_node = node_of_cell[&idx(i, j)];
            for (di, dj) in NEIGHBOURS {
                let (mut ci, mut cj) = (i + di, j + dj);
                if !on(ci, cj) {
                    continue;
                }
                if let Some(&n) = node_of_cell.get(&idx(ci, cj)) {
                    // Two node cells of different nodes touching directly.
                    if n != start_node && start_node < n && (di == 0 || dj == 0) {
                        let poly = vec![nodes[start_node].position, nodes[n].position];
                        edges.push(Edge { a: start_node, b: n, length: polyline_length(&poly), polyline: poly });
                    }
                    continue;
                }
                if visited[idx(ci, cj)] {
                    continue;
                }
                let mut poly = vec![nodes[start_node].position];
                let (mut pi, mut pj) = (i, j);
                let end_node = loop {
                    visited[idx(ci, cj)] = true;
                    poly.push(skel.center(ci as usize, cj as usize));
                    // Next: an unvisited neighbour that is not where we came from;
                    // prefer a node cell of another walk's end, then 4-neighbours.
                    let mut next: Option<(i64, i64)> = None;
                    let mut node_next: Option<usize> = None;
                    for (ei, ej) in NEIGHBOURS {
                        let (ni, nj) = (ci + ei, cj + ej);
                        if !on(ni, nj) || (ni == pi && nj == pj) {
                            continue;
                        }
                        if let Some(&n) = node_of_cell.get(&idx(ni, nj)) {
                            // Do not return into the start node right away.
                            if !(n == start_node && poly.len() <= 2) {
                                node_next = Some(n);
                            }
                            continue;
                        }
                        if visited[idx(ni, nj)] {
                            continue;
                        }
                        if next.is_none() || (ei == 0 || ej == 0) {
                            next = Some((ni, nj));
                        }
                    }
                    if let Some(n) = node_next {
                        break Some(n);
                    }
                    match next {
                        Some((ni, nj)) => {
                            pi = ci;
                            pj = cj;
                            ci = ni;
                            cj = nj;
                        }
                        None => break None,
                    }
                };
                if let Some(n) = end_node {
                    poly.push(nodes[n].position);
                    edges.push(Edge { a: start_node, b: n, length: polyline_length(&poly), polyline: poly });
                }
            }
        }
        // Self-loops (a walk returning into its own node) carry no branch information.
        edges.retain(|e| e.a != e.b);
        for (k, e) in edges.iter().enumerate() {
            nodes[e.a].edges.push(k);
            nodes[e.b].edges.push(k);
        }
        let mut g = StreetGraph { nodes, edges };
        g.clean(params);
        g
    }

    /// Prune spurs, merge near junction pairs, contract degree-2 nodes, repeat until stable.
    fn clean(&mut self, params: &GraphParams) {
        loop {
            let before = (self.live_edges(), self.live_nodes());
            self.contract_degree_two();
            // Spurs: a dead end hanging off a junction, shorter than spur_length.
            let spurs: Vec<usize> = (0..self.edges.len())
                .filter(|&k| {
                    let e = &self.edges[k];
                    if e.a == usize::MAX {
                        return false;
                    }
                    let (da, db) = (self.nodes[e.a].degree(), self.nodes[e.b].degree());
                    e.length < params.spur_length && ((da == 1 && db >= 3) || (db == 1 && da >= 3))
                })
                .collect();
            for k in spurs {
                self.remove_edge(k);
            }
            self.contract_degree_two();
            // Merge junction pairs joined by a short edge.
            let mut k = 0;
            while k < self.edges.len() {
                let e = &self.edges[k];
                if e.a != usize::MAX
                    && e.a != e.b
                    && !self.nodes[e.a].edges.is_empty()
                    && self.nodes[e.a].degree() >= 3
                    && self.nodes[e.b].degree() >= 3
                    && e.length < params.junction_merge
                {
                    self.merge_edge(k);
                }
                k += 1;
            }
            if (self.live_edges(), self.live_nodes()) == before {
                break;
            }
        }
        self.compact();
    }

    fn live_edges(&self) -> usize {
        self.edges.iter().filter(|e| e.a != usize::MAX).count()
    }
    fn live_nodes(&self) -> usize {
        self.nodes.iter().filter(|n| !n.edges.is_empty()).count()
    }

    fn remove_edge(&mut self, k: usize) {
        let (a, b) = (self.edges[k].a, self.edges[k].b);
        if a == usize::MAX {
            return;
        }
        self.nodes[a].edges.retain(|&x| x != k);
        self.nodes[b].edges.retain(|&x| x != k);
        self.edges[k].a = usize::MAX;
        self.edges[k].b = usize::MAX;
    }

    /// Collapse edge `k` into its endpoint `a`, placed at the midpoint.
    fn merge_edge(&mut self, k: usize) {
        let (a, b) = (self.edges[k].a, self.edges[k].b);
        let (pa, pb) = (self.nodes[a].position, self.nodes[b].position);
        self.remove_edge(k);
        let mid = [(pa[0] + pb[0]) / 2.0, (pa[1] + pb[1]) / 2.0];
        let moved: Vec<usize> = std::mem::take(&mut self.nodes[b].edges);
        for &e in &moved {
            let edge = &mut self.edges[e];
            if edge.a == b {
                edge.a = a;
                edge.polyline[0] = mid;
            }
            if edge.b == b {
                edge.b = a;
                if let Some(last) = edge.polyline.last_mut() {
                    *last = mid;
                }
            }
        }
        for &e in &self.nodes[a].edges {
            let edge = &mut self.edges[e];
            if edge.a == a {
                edge.polyline[0] = mid;
            }
            if edge.b == a {
                if let Some(last) = edge.polyline.last_mut() {
                    *last = mid;
                }
            }
        }
        self.nodes[a].position = mid;
        self.nodes[a].edges.extend(moved);
        // Edges that became self-loops are dropped.
        let loops: Vec<usize> = self.nodes[a].edges.iter().copied().filter(|&e| self.edges[e].a == self.edges[e].b).collect();
        for e in loops {
            self.nodes[a].edges.retain(|&x| x != e);
            self.edges[e].a = usize::MAX;
            self.edges[e].b = usize::MAX;
        }
        for e in self.nodes[a].edges.clone() {
            self.edges[e].length = polyline_length(&self.edges[e].polyline);
        }
    }

    /// Replace every degree-2 node by the concatenation of its two edges.
    fn contract_degree_two(&mut self) {
        for n in 0..self.nodes.len() {
            if self.nodes[n].degree() != 2 {
                continue;
            }
            let (e1, e2) = (self.nodes[n].edges[0], self.nodes[n].edges[1]);
            let (o1, o2) = (self.edges[e1].other(n), self.edges[e2].other(n));
            if o1 == n || o2 == n || e1 == e2 {
                continue;
            }
            // o1 -> n -> o2
            let mut poly = self.edges[e1].polyline_from(o1);
            let tail = self.edges[e2].polyline_from(n);
            poly.extend_from_slice(&tail[1..]);
            self.remove_edge(e1);
            self.remove_edge(e2);
            if o1 == o2 {
                continue; // a closed loop hanging off one node: drop it
            }
            let k = self.edges.len();
            self.edges.push(Edge { a: o1, b: o2, length: polyline_length(&poly), polyline: poly });
            self.nodes[o1].edges.push(k);
            self.nodes[o2].edges.push(k);
        }
    }

    /// Drop removed edges and isolated nodes, renumbering.
    fn compact(&mut self) {
        let mut node_map = vec![usize::MAX; self.nodes.len()];
        let mut nodes = Vec::new();
        for (k, n) in self.nodes.iter().enumerate() {
            if !n.edges.is_empty() {
                node_map[k] = nodes.len();
                nodes.push(Node { position: n.position, edges: Vec::new() });
            }
        }
        let mut edges = Vec::new();
        for e in &self.edges {
            if e.a == usize::MAX {
                continue;
            }
            let k = edges.len();
            let (a, b) = (node_map[e.a], node_map[e.b]);
            nodes[a].edges.push(k);
            nodes[b].edges.push(k);
            edges.push(Edge { a, b, polyline: e.polyline.clone(), length: e.length });
        }
        self.nodes = nodes;
        self.edges = edges;
    }

    /// Indices of the junction nodes (three or more branches): the intersections.
    pub fn junctions(&self) -> Vec<usize> {
        (0..self.nodes.len()).filter(|&n| self.nodes[n].is_junction()).collect()
    }

    /// Unit direction in which edge `e` leaves `node`, measured to the point
    /// `look_ahead` metres along it (so the first cells' jitter does not matter).
    pub fn branch_direction(&self, node: usize, e: usize, look_ahead: f64) -> [f64; 2] {
        let poly = self.edges[e].polyline_from(node);
        let p0 = self.nodes[node].position;
        let p1 = point_along(&poly, look_ahead.min(self.edges[e].length));
        let d = dist(p0, p1);
        if d > 0.0 {
            [(p1[0] - p0[0]) / d, (p1[1] - p0[1]) / d]
        } else {
            [1.0, 0.0]
        }
    }

    /// Shortest graph distances from `source`, with the route's first edge
    /// restricted by `first_edge_allowed`. Returns, for every node, the distance
    /// and the previous (node, edge) on the shortest route.
    pub fn dijkstra(&self, source: usize, first_edge_allowed: impl Fn(usize) -> bool) -> Vec<(f64, Option<(usize, usize)>)> {
        #[derive(PartialEq)]
        struct Item(f64, usize);
        impl Eq for Item {}
        impl PartialOrd for Item {
            fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
                Some(self.cmp(o))
            }
        }
        impl Ord for Item {
            fn cmp(&self, o: &Self) -> std::cmp::Ordering {
                o.0.total_cmp(&self.0).then_with(|| o.1.cmp(&self.1))
            }
        }
        let mut best: Vec<(f64, Option<(usize, usize)>)> = vec![(f64::INFINITY, None); self.nodes.len()];
        best[source].0 = 0.0;
        let mut heap = BinaryHeap::new();
        heap.push(Item(0.0, source));
        while let Some(Item(d, n)) = heap.pop() {
            if d > best[n].0 {
                continue;
            }
            for &e in &self.nodes[n].edges {
                if n == source && !first_edge_allowed(e) {
                    continue;
                }
                let m = self.edges[e].other(n);
                let nd = d + self.edges[e].length;
                if nd < best[m].0 {
                    best[m] = (nd, Some((n, e)));
                    heap.push(Item(nd, m));
                }
            }
        }
        best
    }
}

/// The generator's own intersections: street end-points shared by at least three
/// segments (points within `tolerance` are the same point).
pub fn layout_junctions(map: &CityMap, tolerance: f64) -> Vec<[f64; 2]> {
    let mut points: Vec<([f64; 2], usize)> = Vec::new();
    for s in &map.streets {
        for p in [s.from, s.to] {
            match points.iter_mut().find(|(q, _)| dist(*q, p) <= tolerance) {
                Some(entry) => entry.1 += 1,
                None => points.push((p, 1)),
            }
        }
    }
    points.into_iter().filter(|(_, n)| *n >= 3).map(|(p, _)| p).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::{Bounds, CityMap, Street, MAP_FORMAT_VERSION};

    pub(crate) fn street(from: [f64; 2], to: [f64; 2], width: f64) -> Street {
        Street { name: "Test Street".into(), from, to, width }
    }

    fn map_with(streets: Vec<Street>, size: f64) -> CityMap {
        CityMap {
            format_version: MAP_FORMAT_VERSION,
            name: "test".into(),
            seed: 0,
            bounds: Bounds { min: [0.0, 0.0], max: [size, size] },
            streets,
            buildings: vec![],
        }
    }

    fn check_against_layout(map: &CityMap, tolerance: f64) -> StreetGraph {
        let g = StreetGraph::from_map(map, &GraphParams::default());
        let truth = layout_junctions(map, 0.5);
        let found: Vec<[f64; 2]> = g.junctions().iter().map(|&n| g.nodes[n].position).collect();
        assert_eq!(found.len(), truth.len(), "found {found:?}, layout {truth:?}");
        for t in &truth {
            let nearest = found.iter().map(|f| dist(*f, *t)).fold(f64::INFINITY, f64::min);
            assert!(nearest < tolerance, "layout junction {t:?}: nearest extracted {nearest:.1} m away ({found:?})");
        }
        g
    }

    #[test]
    fn a_cross_has_one_four_way_junction() {
        let c = [100.0, 100.0];
        let m = map_with(
            vec![
                street([0.0, 100.0], c, 14.0),
                street(c, [200.0, 100.0], 14.0),
                street([100.0, 0.0], c, 20.0),
                street(c, [100.0, 200.0], 20.0),
            ],
            200.0,
        );
        let g = check_against_layout(&m, 4.0);
        let j = g.junctions()[0];
        assert_eq!(g.nodes[j].degree(), 4);
        // Branches point roughly W, E, S, N.
        let mut dirs: Vec<f64> =
            g.nodes[j].edges.iter().map(|&e| g.branch_direction(j, e, 20.0)).map(|d| d[1].atan2(d[0]).to_degrees()).collect();
        dirs.sort_by(f64::total_cmp);
        for (got, want) in dirs.iter().zip([-90.0, 0.0, 90.0, 180.0]) {
            let diff = (got - want + 540.0).rem_euclid(360.0) - 180.0;
            assert!(diff.abs() < 5.0, "{dirs:?}");
        }
    }

    #[test]
    fn an_irregular_network_matches_its_layout() {
        // Two oblique 4-way crossings and a Y, streets of different widths.
        let a = [80.0, 120.0];
        let b = [210.0, 135.0];
        let c = [150.0, 240.0];
        let m = map_with(
            vec![
                street([0.0, 110.0], a, 12.0),
                street(a, b, 16.0),
                street(b, [300.0, 150.0], 12.0),
                street(a, [70.0, 0.0], 10.0),
                street(b, [230.0, 0.0], 14.0),
                street(a, c, 12.0),
                street(b, c, 12.0),
                street(c, [160.0, 300.0], 18.0),
            ],
            300.0,
        );
        // The medial axis of an acute Y meets inside the wedge, a few metres
        // from the centre-lines' crossing: half the widest street is the tolerance.
        let g = check_against_layout(&m, 9.0);
        assert_eq!(g.junctions().len(), 3);
        let mut degrees: Vec<usize> = g.junctions().iter().map(|&n| g.nodes[n].degree()).collect();
        degrees.sort();
        assert_eq!(degrees, vec![3, 4, 4]);
        // Five street ends at the map border.
        assert_eq!(g.nodes.iter().filter(|n| n.degree() == 1).count(), 5);
    }

    #[test]
    fn dijkstra_respects_the_first_edge_rule() {
        let c = [100.0, 100.0];
        let m = map_with(
            vec![street([0.0, 100.0], c, 14.0), street(c, [200.0, 100.0], 14.0), street(c, [100.0, 200.0], 14.0)],
            200.0,
        );
        let g = StreetGraph::from_map(&m, &GraphParams::default());
        let j = g.junctions()[0];
        let east = *g.nodes[j].edges.iter().find(|&&e| g.branch_direction(j, e, 20.0)[0] > 0.9).unwrap();
        let d = g.dijkstra(j, |e| e != east);
        let east_end = g.edges[east].other(j);
        assert_eq!(d[east_end].0, f64::INFINITY);
        let reachable = d.iter().filter(|x| x.0.is_finite()).count();
        assert_eq!(reachable, 3);
    }
}
