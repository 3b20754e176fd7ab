//! UAV kinematics and collision: what each of the 10 primitives does to a [`Pose`].
//!
//! The motions are exactly those of the conventions file (OpenFly's semantics):
//! forward moves go along the heading, lateral moves perpendicular to it (left
//! is counter-clockwise), vertical moves along world z, turns change yaw by
//! 30 degrees and wrap it to [-pi, pi). The numbers come from
//! [`worldfly_proto::action::Primitive::motion`]; nothing here repeats the table.
//!
//! A motion is the straight segment from the old to the new position. If it comes
//! within the safety margin of a building, or of the ground (z = 0), the motion is
//! not executed and the episode ends as a collision; the UAV stays at its last
//! collision-free pose, from which NE is measured.

use worldfly_proto::action::{Motion, Primitive};

use crate::pose::Pose;

/// Clearance the UAV keeps from buildings and the ground, metres. Small compared
/// with street widths (about 10-30 m) and with the 3 m step, so narrow streets
/// stay flyable.
pub const DEFAULT_SAFETY_MARGIN: f64 = 1.0;

/// Something the UAV can collide with. Implemented by the map's spatial index
/// ([`crate::spatial::CityIndex`]) and by simple test worlds, so kinematics, the
/// expert and the evaluation loop can be tested on hand-built scenes.
pub trait CollisionWorld: Sync {
    /// True if the segment from `a` to `b` comes within `margin` of a building.
    /// The ground is handled by [`Kinematics`] itself.
    fn segment_collides(&self, a: [f64; 3], b: [f64; 3], margin: f64) -> bool;
}

impl CollisionWorld for crate::spatial::CityIndex {
    fn segment_collides(&self, a: [f64; 3], b: [f64; 3], margin: f64) -> bool {
        crate::spatial::CityIndex::segment_collides(self, a, b, margin)
    }
}

/// Wrap an angle to [-pi, pi).
pub fn wrap_yaw(yaw: f64) -> f64 {
    use std::f64::consts::PI;
    let w = (yaw + PI).rem_euclid(2.0 * PI) - PI;
    // rem_euclid can return exactly 2*pi for tiny negative inputs through rounding.
    if w >= PI {
        w - 2.0 * PI
    } else {
        w
    }
}

/// The pose after executing `primitive` from `pose`, ignoring obstacles.
/// Stop leaves the pose unchanged.
pub fn apply(pose: Pose, primitive: Primitive) -> Pose {
    let [x, y, z] = pose.position;
    match primitive.motion() {
        Motion::Stop => pose,
        Motion::Forward(d) => {
            let [fx, fy] = pose.forward();
            Pose::new([x + d * fx, y + d * fy, z], pose.yaw)
        }
        Motion::Lateral(d) => {
            let [lx, ly] = pose.left();
            Pose::new([x + d * lx, y + d * ly, z], pose.yaw)
        }
        Motion::Vertical(d) => Pose::new([x, y, z + d], pose.yaw),
        Motion::Yaw(degrees) => Pose::new(pose.position, wrap_yaw(pose.yaw + degrees.to_radians())),
    }
}

/// What executing one primitive did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepOutcome {
    /// The UAV moved (or turned) to this pose.
    Moved(Pose),
    /// Stop: the episode ends here.
    Stopped,
    /// The motion would have hit a building or the ground; the UAV did not move.
    Collided,
}

/// The motion model with its collision rule, shared by the evaluation loop, the
/// expert planner and dataset export so they can never disagree.
#[derive(Clone, Copy)]
pub struct Kinematics<'w> {
    pub world: &'w dyn CollisionWorld,
    /// Clearance from buildings and the ground, metres.
    pub safety_margin: f64,
}

impl<'w> Kinematics<'w> {
    pub fn new(world: &'w dyn CollisionWorld, safety_margin: f64) -> Self {
        Kinematics { world, safety_margin }
    }

    /// True if moving in a straight line from `a` to `b` collides: the segment
    /// dips below `safety_margin` above the ground (its lowest point is an
    /// endpoint) or comes within the margin of a building.
    pub fn motion_collides(&self, a: [f64; 3], b: [f64; 3]) -> bool {
        a[2].min(b[2]) < self.safety_margin || self.world.segment_collides(a, b, self.safety_margin)
    }

    /// Execute one primitive from `pose`. Turns never collide (the UAV rotates in place).
    pub fn step(&self, pose: Pose, primitive: Primitive) -> StepOutcome {
        if primitive == Primitive::Stop {
            return StepOutcome::Stopped;
        }
        let next = apply(pose, primitive);
        if next.position != pose.position && self.motion_collides(pose.position, next.position) {
            StepOutcome::Collided
        } else {
            StepOutcome::Moved(next)
        }
    }
}

/// Simple worlds for tests: axis-aligned boxes standing on the ground.
#[cfg(test)]
pub(crate) mod testworld {
    use super::CollisionWorld;

    /// A camera rendering a `width x height` frame whose red channel is the
    /// x position (so a test can read back where each frame was taken).
    pub struct XCamera {
        pub width: u32,
        pub height: u32,
    }

    impl crate::eval::Camera for XCamera {
        fn render(&self, pose: &crate::pose::Pose) -> image::RgbImage {
            image::RgbImage::from_pixel(self.width, self.height, image::Rgb([pose.position[0] as u8, 0, 0]))
        }
    }

    /// Axis-aligned boxes `[min_x, min_y, max_x, max_y, height]`, checked by
    /// dense sampling along the segment (slow but obviously right).
    pub struct Boxes(pub Vec<[f64; 5]>);

    impl CollisionWorld for Boxes {
        fn segment_collides(&self, a: [f64; 3], b: [f64; 3], margin: f64) -> bool {
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
            let n = (len / 0.05).ceil().max(1.0) as usize;
            (0..=n).any(|i| {
                let t = i as f64 / n as f64;
                let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])];
                self.0.iter().any(|bx| {
                    let dx = (bx[0] - p[0]).max(0.0).max(p[0] - bx[2]);
                    let dy = (bx[1] - p[1]).max(0.0).max(p[1] - bx[3]);
                    let dz = (p[2] - bx[4]).max(0.0);
                    (dx * dx + dy * dy + dz * dz).sqrt() < margin
                })
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testworld::Boxes;
    use super::*;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_6, PI};

    fn close(a: Pose, b: Pose) -> bool {
        a.position.iter().zip(b.position).all(|(x, y)| (x - y).abs() < 1e-9) && (wrap_yaw(a.yaw - b.yaw)).abs() < 1e-9
    }

    /// Facing north (+y): forward is +y, left is -x.
    const NORTH: f64 = FRAC_PI_2;

    #[test]
    fn every_primitive_moves_as_the_conventions_say() {
        let start = Pose::new([10.0, 20.0, 12.0], NORTH);
        let expected = [
            (Primitive::Stop, Pose::new([10.0, 20.0, 12.0], NORTH)),
            (Primitive::Forward3m, Pose::new([10.0, 23.0, 12.0], NORTH)),
            (Primitive::TurnLeft30, Pose::new([10.0, 20.0, 12.0], NORTH + FRAC_PI_6)),
            (Primitive::TurnRight30, Pose::new([10.0, 20.0, 12.0], NORTH - FRAC_PI_6)),
            (Primitive::Up3m, Pose::new([10.0, 20.0, 15.0], NORTH)),
            (Primitive::Down3m, Pose::new([10.0, 20.0, 9.0], NORTH)),
            (Primitive::Left3m, Pose::new([7.0, 20.0, 12.0], NORTH)),
            (Primitive::Right3m, Pose::new([13.0, 20.0, 12.0], NORTH)),
            (Primitive::Forward6m, Pose::new([10.0, 26.0, 12.0], NORTH)),
            (Primitive::Forward9m, Pose::new([10.0, 29.0, 12.0], NORTH)),
        ];
        assert_eq!(expected.len(), Primitive::ALL.len());
        for (p, want) in expected {
            let got = apply(start, p);
            assert!(close(got, want), "{p}: got {got:?}, want {want:?}");
        }
    }

    #[test]
    fn forward_follows_an_oblique_heading() {
        let start = Pose::new([0.0, 0.0, 10.0], FRAC_PI_6);
        let got = apply(start, Primitive::Forward6m);
        assert!(close(got, Pose::new([6.0 * (3f64).sqrt() / 2.0, 3.0, 10.0], FRAC_PI_6)));
        let right = apply(start, Primitive::Right3m);
        assert!(close(right, Pose::new([1.5, -1.5 * (3f64).sqrt(), 10.0], FRAC_PI_6)));
    }

    #[test]
    fn yaw_wraps_to_half_open_interval() {
        assert_eq!(wrap_yaw(PI), -PI);
        assert!((wrap_yaw(3.0 * PI / 2.0) + FRAC_PI_2).abs() < 1e-12);
        assert!((wrap_yaw(-PI - 0.1) - (PI - 0.1)).abs() < 1e-12);
        assert_eq!(wrap_yaw(0.0), 0.0);
        for i in -100..100 {
            let w = wrap_yaw(i as f64 * 0.37);
            assert!((-PI..PI).contains(&w), "{w}");
        }
        // Twelve left turns come back to the start; six reach the opposite heading.
        let mut p = Pose::new([0.0; 3], 0.0);
        for i in 1..=12 {
            p = apply(p, Primitive::TurnLeft30);
            assert!((-PI..PI).contains(&p.yaw));
            if i == 6 {
                assert!((p.yaw.abs() - PI).abs() < 1e-9);
            }
        }
        assert!(p.yaw.abs() < 1e-9);
    }

    #[test]
    fn collisions_stop_the_motion() {
        // A wall 2 m thick, 30 m high, 5 m ahead (east) of the start.
        let world = Boxes(vec![[5.0, -50.0, 7.0, 50.0, 30.0]]);
        let k = Kinematics::new(&world, 1.0);
        let start = Pose::new([0.0, 0.0, 10.0], 0.0);
        assert_eq!(k.step(start, Primitive::Forward3m), StepOutcome::Moved(apply(start, Primitive::Forward3m)));
        // 6 m forward crosses the wall.
        assert_eq!(k.step(start, Primitive::Forward6m), StepOutcome::Collided);
        // From 3 m, even 3 m more reaches the wall; turning in place is fine.
        let near = apply(start, Primitive::Forward3m);
        assert_eq!(k.step(near, Primitive::Forward3m), StepOutcome::Collided);
        assert!(matches!(k.step(near, Primitive::TurnLeft30), StepOutcome::Moved(_)));
        // Over the wall is free: 3 m up then forward at 31 m... still within margin of the
        // roof at 30 m? 31 - 30 = 1 m is not < 1 m, so it passes.
        let high = Pose::new([0.0, 0.0, 31.0], 0.0);
        assert!(matches!(k.step(high, Primitive::Forward9m), StepOutcome::Moved(_)));
        assert_eq!(k.step(start, Primitive::Stop), StepOutcome::Stopped);
    }

    #[test]
    fn the_ground_is_an_obstacle() {
        let world = Boxes(vec![]);
        let k = Kinematics::new(&world, 1.0);
        let low = Pose::new([0.0, 0.0, 3.5], 0.0);
        assert_eq!(k.step(low, Primitive::Down3m), StepOutcome::Collided);
        let lower = Pose::new([0.0, 0.0, 4.5], 0.0);
        assert!(matches!(k.step(lower, Primitive::Down3m), StepOutcome::Moved(_)));
    }
}
