//! The UAV pose: where the camera is and which way it looks.
//!
//! Shared by the renderer (camera placement) and the kinematics (state after
//! each primitive), so both agree on the frame conventions of [`crate::city`]:
//! metres, z up, yaw 0 looks along +x, positive yaw turns counter-clockwise
//! seen from above. There is deliberately no pitch or roll: the primitives
//! never tilt the UAV and the camera looks horizontally.

use serde::{Deserialize, Serialize};

/// Position and heading of the UAV (and of its forward-looking camera).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// `[x, y, z]` in metres, z above the ground.
    pub position: [f64; 3],
    /// Heading in radians, 0 = +x, counter-clockwise positive.
    pub yaw: f64,
}

impl Pose {
    /// Convenience constructor.
    pub fn new(position: [f64; 3], yaw: f64) -> Self {
        Self { position, yaw }
    }

    /// Unit horizontal forward vector `[cos yaw, sin yaw]`.
    pub fn forward(&self) -> [f64; 2] {
        [self.yaw.cos(), self.yaw.sin()]
    }

    /// Unit horizontal left vector (forward rotated +90 degrees).
    pub fn left(&self) -> [f64; 2] {
        [-self.yaw.sin(), self.yaw.cos()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_and_left_follow_ccw_yaw() {
        let p = Pose::new([0.0, 0.0, 10.0], std::f64::consts::FRAC_PI_2);
        let f = p.forward();
        let l = p.left();
        assert!((f[0]).abs() < 1e-12 && (f[1] - 1.0).abs() < 1e-12);
        assert!((l[0] + 1.0).abs() < 1e-12 && l[1].abs() < 1e-12);
    }
}
