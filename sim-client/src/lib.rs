//! `worldfly_sim`: the Urban Canyon Traversal simulator and benchmark.
//!
//! Module map (one concept each):
//! - [`city`]: the map data model and file format (shared by everything below).
//! - [`pose`]: the UAV/camera pose (position, yaw).
//! - [`spatial`]: uniform-grid index: collision, ray casts, clearance.
//! - [`skeleton`], [`graph`]: bird's-eye street raster, thinning, street graph, intersections.
//! - [`uav`]: kinematics of the 10 primitives and the collision rule.
//! - [`metrics`]: NE, SR, OSR, SPL, ... and the summary.
//! - [`citygen`]: seeded procedural cities and the canonical benchmark maps.
//! - [`render`]: first-person CPU renderer (column sweep over the grid) and its benchmark.

pub mod city;
pub mod pose;
pub mod spatial;
pub mod graph;
pub mod metrics;
pub mod skeleton;
pub mod uav;
pub mod citygen;
pub mod render;
