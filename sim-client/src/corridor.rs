//! The instructed route as a planning corridor, for an expert that takes
//! over mid-flight.
//!
//! A takeover expert (`sim-client takeover`) plans from wherever the policy
//! went. Planning the shortest flight to the goal from there labels the
//! policy's states with a route the instruction does not describe: on the
//! street-aligned rollouts of 25 Dec, 24 % of the takeover samples lay more
//! than 15 m off the demonstrated route, where "turn right at the first
//! crossing" no longer names the turn the label takes. Charging
//! `off_route_cost` per metre flown outside a corridor around the
//! demonstration makes the expert return to the instructed route by the
//! cheapest way (back to a missed junction, if need be) and follow it to the
//! goal, the "return to the path" oracle of vision-and-language navigation.
//! The corridor is the demonstration of the expert in use: with
//! `--off-axis-cost` above 1 the street-aligned one, which keeps to the
//! instruction's streets but in 6.8 % of the first 1,200 train episodes
//! strays more than 30 m from the benchmark demonstration the words were
//! written from (see `crate::replan`), so there "the instructed route" is
//! the aligned expert's reading of it. Not in the paper (it trains on
//! expert demonstrations only).

use crate::skeleton::point_segment_distance;

/// Half-width of the corridor, metres: the benchmark's success radius, about
/// half the widest street (10-24 m), so a flight along the route's street
/// stays inside while a parallel street a block away does not.
pub const ROUTE_RADIUS_M: f64 = 12.0;

/// The demonstrated route in the ground plane, with what leaving it costs.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteCorridor {
    points: Vec<[f64; 2]>,
    radius: f64,
    off_route_cost: f64,
}

impl RouteCorridor {
    /// The corridor around the polyline through `positions` (x, y of each;
    /// altitude is ignored). An `off_route_cost` below 1 or not finite is
    /// refused ([`check_off_route_cost`]): the planner's heuristic must stay
    /// a lower bound.
    pub fn new(positions: impl IntoIterator<Item = [f64; 3]>, off_route_cost: f64) -> Result<Self, String> {
        check_off_route_cost(off_route_cost)?;
        let mut points: Vec<[f64; 2]> = Vec::new();
        for p in positions {
            if points.last() != Some(&[p[0], p[1]]) {
                points.push([p[0], p[1]]);
            }
        }
        Ok(RouteCorridor { points, radius: ROUTE_RADIUS_M, off_route_cost })
    }

    /// Ground distance from `p` to the route, metres (infinite for an empty route).
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        let q = [p[0], p[1]];
        match self.points.as_slice() {
            [] => f64::INFINITY,
            [only] => point_segment_distance(q, *only, *only),
            pts => pts.windows(2).map(|w| point_segment_distance(q, w[0], w[1])).fold(f64::INFINITY, f64::min),
        }
    }

    /// The cost factor of flying to `p`: 1 inside the corridor,
    /// `off_route_cost` outside it.
    pub fn factor(&self, p: [f64; 3]) -> f64 {
        if self.off_route_cost == 1.0 || self.distance(p) <= self.radius {
            1.0
        } else {
            self.off_route_cost
        }
    }
}

/// Checks `--off-route-cost`: finite and at least 1 (1 = the goal-seeking
/// expert, no corridor).
pub fn check_off_route_cost(cost: f64) -> Result<(), String> {
    if cost.is_finite() && cost >= 1.0 {
        Ok(())
    } else {
        Err(format!(
            "invalid --off-route-cost {cost}: must be a finite number of at least 1 (a planning cost per metre outside the instructed route; 1 plans the shortest flight to the goal)"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distance_and_factor_follow_the_polyline() {
        // An L: east 100 m, then north 50 m.
        let c = RouteCorridor::new([[0.0, 0.0, 9.0], [0.0, 0.0, 9.0], [100.0, 0.0, 9.0], [100.0, 50.0, 9.0]], 3.0).unwrap();
        assert_eq!(c.points.len(), 3, "repeated positions (turns) collapse");
        assert!((c.distance([50.0, 5.0, 0.0]) - 5.0).abs() < 1e-9);
        assert!((c.distance([110.0, 25.0, 0.0]) - 10.0).abs() < 1e-9);
        assert!((c.distance([-3.0, -4.0, 0.0]) - 5.0).abs() < 1e-9, "past the start: the distance to the start");
        assert_eq!(c.factor([50.0, 12.0, 0.0]), 1.0);
        assert_eq!(c.factor([50.0, 12.5, 0.0]), 3.0);
        assert_eq!(RouteCorridor::new([[0.0, 0.0, 0.0]], 3.0).unwrap().distance([3.0, 4.0, 0.0]), 5.0);
        assert_eq!(RouteCorridor::new([[0.0, 0.0, 0.0]], 1.0).unwrap().factor([300.0, 0.0, 0.0]), 1.0, "cost 1: no corridor");
        assert_eq!(RouteCorridor::new(Vec::<[f64; 3]>::new(), 3.0).unwrap().distance([0.0; 3]), f64::INFINITY);
        assert!(RouteCorridor::new([[0.0, 0.0, 0.0]], 0.5).unwrap_err().contains("--off-route-cost"));
    }

    #[test]
    fn the_cost_is_checked_by_name() {
        assert_eq!(check_off_route_cost(1.0), Ok(()));
        assert_eq!(check_off_route_cost(4.0), Ok(()));
        for bad in [0.5, -1.0, f64::NAN, f64::INFINITY] {
            let e = check_off_route_cost(bad).unwrap_err();
            assert!(e.contains("--off-route-cost"), "{e}");
        }
    }
}
