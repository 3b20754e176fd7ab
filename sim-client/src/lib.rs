//! `worldfly_sim`: the Urban Canyon Traversal simulator and benchmark.
//!
//! Module map (one concept each):
//! - [`city`]: the map data model and file format (shared by everything below).
//! - [`pose`]: the UAV/camera pose (position, yaw).
//! - [`spatial`]: uniform-grid index: collision, ray casts, clearance.

pub mod city;
pub mod pose;
pub mod spatial;
