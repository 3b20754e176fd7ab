//! `worldfly_sim`: the Urban Canyon Traversal simulator and benchmark.
//!
//! Module map (one concept each):
//! - [`city`]: the map data model and file format (shared by everything below).

pub mod city;
