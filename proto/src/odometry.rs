//! Progress since the start of an episode: how far the UAV has flown and how
//! much it has turned. The `odometry_conditioning` model option (not in the
//! paper) reads it next to the frames, because a three-frame policy cannot
//! otherwise tell "about 175 metres along this street" from the street's
//! first block (`trainer/README.md`, "Flying past the goal").
//!
//! One function, [`Odometry::from_poses`], turns a pose track into the
//! summary, so the trainer (from the expert episodes' `pos` / `yaw`) and the
//! sim-client (from its UAV's poses) compute it the same way.

use crate::v1;

/// Distance flown and yaw turned since the episode started.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Odometry {
    /// Sum of the distances between consecutive positions, metres.
    pub distance_m: f32,
    /// Sum of the absolute yaw changes between consecutive poses, degrees
    /// (each change wrapped to [-180, 180] first).
    pub turned_deg: f32,
}

/// Number of values [`Odometry::features`] returns.
pub const ODOMETRY_FEATURES: usize = 2;

/// Largest accepted value of either field: ten times a long benchmark
/// episode; anything above is a unit error (millimetres, radians x 1000).
pub const MAX_ODOMETRY_VALUE: f32 = 100_000.0;

/// An odometry value that is not a finite, non-negative number in range.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct OdometryError {
    pub field: String,
    pub problem: String,
}

impl Odometry {
    /// The summary of the poses `0 ..= t` of a track (`positions[i]` in
    /// metres, `yaws[i]` in radians; both slices the same length, the pose
    /// before each step's action). An empty or single-pose track is zero.
    pub fn from_poses(positions: &[[f64; 3]], yaws: &[f64]) -> Self {
        let distance: f64 = positions
            .windows(2)
            .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt())
            .sum();
        let turned: f64 = yaws
            .windows(2)
            .map(|w| {
                let d = (w[1] - w[0]).rem_euclid(std::f64::consts::TAU);
                d.min(std::f64::consts::TAU - d)
            })
            .sum();
        Self { distance_m: distance as f32, turned_deg: turned.to_degrees() as f32 }
    }

    /// The model's input: `[distance_m, turned_deg]`.
    pub fn features(&self) -> [f32; ODOMETRY_FEATURES] {
        [self.distance_m, self.turned_deg]
    }

    /// Reads a request's odometry; `field` is its path in the message
    /// (`odometry`), used in errors.
    pub fn from_wire(o: &v1::Odometry, field: &str) -> Result<Self, OdometryError> {
        for (name, v) in [("distance_m", o.distance_m), ("turned_deg", o.turned_deg)] {
            if !v.is_finite() || !(0.0..=MAX_ODOMETRY_VALUE).contains(&v) {
                return Err(OdometryError {
                    field: format!("{field}.{name}"),
                    problem: format!("{v} is not a number in [0, {MAX_ODOMETRY_VALUE}]"),
                });
            }
        }
        Ok(Self { distance_m: o.distance_m, turned_deg: o.turned_deg })
    }

    /// The wire message.
    pub fn to_wire(self) -> v1::Odometry {
        v1::Odometry { distance_m: self.distance_m, turned_deg: self.turned_deg }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_path_length_and_wrapped_yaw_changes() {
        let pos = [[0.0, 0.0, 5.0], [0.0, 3.0, 5.0], [0.0, 3.0, 5.0], [4.0, 6.0, 5.0], [4.0, 6.0, 7.0]];
        // +30 deg, then across the +-pi seam (-170 -> 170 is 20 deg, not 340), then none.
        let d = std::f64::consts::PI / 180.0;
        let yaw = [0.0, 30.0 * d, -170.0 * d, 170.0 * d, 170.0 * d];
        let o = Odometry::from_poses(&pos, &yaw);
        assert!((o.distance_m - 10.0).abs() < 1e-4, "{o:?}");
        assert!((o.turned_deg - (30.0 + 160.0 + 20.0)).abs() < 1e-3, "{o:?}");
        assert_eq!(Odometry::from_poses(&pos[..1], &yaw[..1]), Odometry::default());
    }

    #[test]
    fn wire_values_out_of_range_name_the_field() {
        let bad = |distance_m, turned_deg| Odometry::from_wire(&v1::Odometry { distance_m, turned_deg }, "odometry").unwrap_err().field;
        assert_eq!(bad(-1.0, 0.0), "odometry.distance_m");
        assert_eq!(bad(f32::NAN, 0.0), "odometry.distance_m");
        assert_eq!(bad(1.0, f32::INFINITY), "odometry.turned_deg");
        assert_eq!(bad(1.0, 2e5), "odometry.turned_deg");
        let ok = Odometry::from_wire(&v1::Odometry { distance_m: 12.5, turned_deg: 90.0 }, "odometry").unwrap();
        assert_eq!(ok.to_wire(), v1::Odometry { distance_m: 12.5, turned_deg: 90.0 });
    }
}
