//! Progress since the start of an episode: how far the UAV has flown and how
//! much it has turned, and how far along its current straight leg it is. The
//! `odometry_conditioning` model option (not in the paper) reads it next to
//! the frames, because a three-frame policy cannot otherwise tell "about 175
//! metres along this street" from the street's first block
//! (`trainer/README.md`, "Flying past the goal"); `odometry_leg` adds the
//! leg distance, because the instructions give each leg's length ("head
//! straight on for about 175 meters, then ...") and the distance since the
//! start covers every leg flown before.
//!
//! One function, [`Odometry::from_poses`], turns a pose track into the
//! summary, so the trainer (from the expert episodes' `pos` / `yaw`) and the
//! sim-client (from its UAV's poses) compute it the same way.

use crate::v1;

/// Distance flown and yaw turned since the episode started, and the distance
/// flown since the yaw last changed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Odometry {
    /// Sum of the distances between consecutive positions, metres.
    pub distance_m: f32,
    /// Sum of the absolute yaw changes between consecutive poses, degrees
    /// (each change wrapped to [-180, 180] first).
    pub turned_deg: f32,
    /// Sum of the distances between consecutive positions after the last
    /// pose whose yaw differs from its predecessor's, metres (the whole path
    /// while the UAV has not turned; 0 right after a turn). `None` when a
    /// client did not send it.
    pub leg_distance_m: Option<f32>,
}

/// Number of values [`Odometry::features`] returns without the leg distance.
pub const ODOMETRY_FEATURES: usize = 2;

/// Number of values [`Odometry::features`] returns with the leg distance.
pub const ODOMETRY_LEG_FEATURES: usize = 3;

/// The model input width for odometry read with or without the leg distance.
pub fn odometry_feature_count(with_leg: bool) -> usize {
    if with_leg {
        ODOMETRY_LEG_FEATURES
    } else {
        ODOMETRY_FEATURES
    }
}

/// Largest accepted value of any field: ten times a long benchmark episode;
/// anything above is a unit error (millimetres, radians x 1000).
pub const MAX_ODOMETRY_VALUE: f32 = 100_000.0;

/// A yaw change smaller than this (radians) is float noise, not a turn.
const TURN_EPSILON_RAD: f64 = 1e-6;

/// An odometry value that is not a finite, non-negative number in range.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct OdometryError {
    pub field: String,
    pub problem: String,
}

impl Odometry {
    /// Nothing flown yet: the odometry of an episode's first step, every
    /// feature present (`Default` leaves the leg distance unsent).
    pub const AT_START: Self = Self { distance_m: 0.0, turned_deg: 0.0, leg_distance_m: Some(0.0) };

    /// The summary of the poses `0 ..= t` of a track (`positions[i]` in
    /// metres, `yaws[i]` in radians; both slices the same length, the pose
    /// before each step's action). An empty or single-pose track is zero.
    pub fn from_poses(positions: &[[f64; 3]], yaws: &[f64]) -> Self {
        let step_length = |w: &[[f64; 3]]| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt();
        let yaw_change = |w: &[f64]| {
            let d = (w[1] - w[0]).rem_euclid(std::f64::consts::TAU);
            d.min(std::f64::consts::TAU - d)
        };
        let distance: f64 = positions.windows(2).map(step_length).sum();
        let turned: f64 = yaws.windows(2).map(yaw_change).sum();
        // The leg starts at the last pose reached by a yaw change.
        let leg_start = yaws.windows(2).rposition(|w| yaw_change(w) > TURN_EPSILON_RAD).map_or(0, |i| i + 1);
        let leg: f64 = positions.get(leg_start..).unwrap_or(&[]).windows(2).map(step_length).sum();
        Self { distance_m: distance as f32, turned_deg: turned.to_degrees() as f32, leg_distance_m: Some(leg as f32) }
    }

    /// The model's input: `[distance_m, turned_deg]`, with `with_leg`
    /// `[distance_m, turned_deg, leg_distance_m]`; `None` when the leg
    /// distance is asked for and absent.
    pub fn features(&self, with_leg: bool) -> Option<Vec<f32>> {
        if with_leg {
            Some(vec![self.distance_m, self.turned_deg, self.leg_distance_m?])
        } else {
            Some(vec![self.distance_m, self.turned_deg])
        }
    }

    /// Reads a request's odometry; `field` is its path in the message
    /// (`odometry`), used in errors.
    pub fn from_wire(o: &v1::Odometry, field: &str) -> Result<Self, OdometryError> {
        let odometry = Self { distance_m: o.distance_m, turned_deg: o.turned_deg, leg_distance_m: o.leg_distance_m };
        odometry.validate(field)?;
        Ok(odometry)
    }

    /// Checks every value is a finite number in `[0, MAX_ODOMETRY_VALUE]` and
    /// the leg no longer than the path; `field` prefixes the error's field.
    pub fn validate(&self, field: &str) -> Result<(), OdometryError> {
        let leg = self.leg_distance_m.map(|v| ("leg_distance_m", v));
        for (name, v) in [("distance_m", self.distance_m), ("turned_deg", self.turned_deg)].into_iter().chain(leg) {
            if !v.is_finite() || !(0.0..=MAX_ODOMETRY_VALUE).contains(&v) {
                return Err(OdometryError {
                    field: format!("{field}.{name}"),
                    problem: format!("{v} is not a number in [0, {MAX_ODOMETRY_VALUE}]"),
                });
            }
        }
        if let Some(leg) = self.leg_distance_m {
            // A leg is part of the path; a small slack for float sums.
            if leg > self.distance_m * 1.001 + 0.01 {
                return Err(OdometryError {
                    field: format!("{field}.leg_distance_m"),
                    problem: format!("{leg} is longer than the whole path, distance_m {}", self.distance_m),
                });
            }
        }
        Ok(())
    }

    /// The wire message.
    pub fn to_wire(self) -> v1::Odometry {
        v1::Odometry { distance_m: self.distance_m, turned_deg: self.turned_deg, leg_distance_m: self.leg_distance_m }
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
        // The last yaw change is into pose 3: the leg is pose 3 -> 4, 2 m.
        assert!((o.leg_distance_m.unwrap() - 2.0).abs() < 1e-4, "{o:?}");
        assert_eq!(Odometry::from_poses(&pos[..1], &yaw[..1]), Odometry::AT_START);
    }

    #[test]
    fn the_leg_is_the_whole_path_until_the_first_turn_and_restarts_at_each() {
        let pos: Vec<[f64; 3]> = (0..5).map(|i| [0.0, 9.0 * i as f64, 5.0]).collect();
        let straight = Odometry::from_poses(&pos, &[0.5; 5]);
        assert!((straight.leg_distance_m.unwrap() - 36.0).abs() < 1e-4, "{straight:?}");
        // A turn in place between poses 2 and 3 (same position): the leg
        // restarts at pose 3 and is only the last 9 m step.
        let mut turned = pos.clone();
        turned[3] = turned[2];
        turned[4] = [0.0, 27.0, 5.0];
        let o = Odometry::from_poses(&turned, &[0.5, 0.5, 0.5, 1.0, 1.0]);
        assert!((o.leg_distance_m.unwrap() - 9.0).abs() < 1e-4, "{o:?}");
        // Right after the turn, nothing flown on the new leg yet.
        let at_turn = Odometry::from_poses(&turned[..4], &[0.5, 0.5, 0.5, 1.0]);
        assert_eq!(at_turn.leg_distance_m, Some(0.0));
        assert!((at_turn.distance_m - 18.0).abs() < 1e-4);
    }

    #[test]
    fn features_carry_the_leg_only_when_asked_and_present() {
        let o = Odometry { distance_m: 40.0, turned_deg: 90.0, leg_distance_m: Some(12.0) };
        assert_eq!(o.features(false), Some(vec![40.0, 90.0]));
        assert_eq!(o.features(true), Some(vec![40.0, 90.0, 12.0]));
        assert_eq!(Odometry { leg_distance_m: None, ..o }.features(true), None);
        assert_eq!(odometry_feature_count(true), 3);
    }

    #[test]
    fn wire_values_out_of_range_name_the_field() {
        let bad = |distance_m, turned_deg| Odometry::from_wire(&v1::Odometry { distance_m, turned_deg, leg_distance_m: None }, "odometry").unwrap_err().field;
        assert_eq!(bad(-1.0, 0.0), "odometry.distance_m");
        assert_eq!(bad(f32::NAN, 0.0), "odometry.distance_m");
        assert_eq!(bad(1.0, f32::INFINITY), "odometry.turned_deg");
        assert_eq!(bad(1.0, 2e5), "odometry.turned_deg");
        let leg = |leg_distance_m| Odometry::from_wire(&v1::Odometry { distance_m: 20.0, turned_deg: 0.0, leg_distance_m: Some(leg_distance_m) }, "odometry");
        assert_eq!(leg(-1.0).unwrap_err().field, "odometry.leg_distance_m");
        let longer = leg(30.0).unwrap_err();
        assert_eq!(longer.field, "odometry.leg_distance_m");
        assert!(longer.problem.contains("longer than the whole path"), "{}", longer.problem);
        assert_eq!(leg(20.0).unwrap().leg_distance_m, Some(20.0));
        let ok = Odometry::from_wire(&v1::Odometry { distance_m: 12.5, turned_deg: 90.0, leg_distance_m: None }, "odometry").unwrap();
        assert_eq!(ok.to_wire(), v1::Odometry { distance_m: 12.5, turned_deg: 90.0, leg_distance_m: None });
    }
}
