//! The city data model: what a map *is*, independent of how it was made.
//!
//! A [`CityMap`] is the single source of truth shared by the generator
//! (`citygen`), the renderer, collision checking, the street graph, the A*
//! expert and the instruction generator. It serialises to JSON (the map file
//! format, documented in `docs/map-format.md`), so a user can bring their own
//! layout: write a file with these fields and pass it where a map is expected.
//!
//! Conventions: metres, right-handed world frame, x east, y north, z up. The
//! ground is the plane z = 0. Yaw 0 looks along +x, positive yaw turns
//! counter-clockwise seen from above.

use serde::{Deserialize, Serialize};

/// Format version written into every map file; bump on incompatible changes.
pub const MAP_FORMAT_VERSION: u32 = 1;

/// A 2D point or vector in the ground plane, metres.
pub type Vec2 = [f64; 2];

/// A whole city: the ground rectangle, its streets and its buildings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CityMap {
    /// Always [`MAP_FORMAT_VERSION`] for files this code writes.
    pub format_version: u32,
    /// Stable name, e.g. `"canyon-a"`; episodes refer to maps by name.
    pub name: String,
    /// Seed the generator used (informational for hand-made maps).
    pub seed: u64,
    /// The city covers `[min, max]` in x and y. Flying outside is allowed but
    /// there is nothing to see there but ground and sky.
    pub bounds: Bounds,
    /// Street centre-line segments. Together they form the street network that
    /// the intersection extraction is tested against.
    pub streets: Vec<Street>,
    /// Buildings: extruded convex footprints.
    pub buildings: Vec<Building>,
}

/// Axis-aligned rectangle in the ground plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    pub min: Vec2,
    pub max: Vec2,
}

/// One straight street segment between two points, with a width.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Street {
    /// Human name used by instructions, e.g. `"Elm Street"`.
    pub name: String,
    pub from: Vec2,
    pub to: Vec2,
    /// Full carriageway width in metres (kerb to kerb).
    pub width: f64,
}

/// A building: a convex footprint polygon extruded from the ground to `height`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Building {
    /// Unique within the map.
    pub id: u32,
    /// Footprint vertices, counter-clockwise seen from above, convex, at least 3.
    pub footprint: Vec<Vec2>,
    /// Roof height above the ground, metres.
    pub height: f64,
    /// Facade base colour, sRGB.
    pub color: [u8; 3],
    /// Window pattern on the facades.
    pub windows: WindowPattern,
    /// Set for the few distinctive buildings an instruction can name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub landmark: Option<Landmark>,
}

/// A regular grid of windows on every facade.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WindowPattern {
    /// Storey height in metres (vertical window period).
    pub floor_height: f64,
    /// Horizontal window period along a facade, metres.
    pub spacing: f64,
    /// Fraction of each period that is glass, horizontally, in (0, 1).
    pub width_fraction: f64,
    /// Fraction of each storey that is glass, vertically, in (0, 1).
    pub height_fraction: f64,
    /// Window glass colour, sRGB.
    pub color: [u8; 3],
}

/// What makes a landmark building nameable in an instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Landmark {
    /// Noun phrase an instruction uses, e.g. `"the red tower"`.
    pub description: String,
    /// Kind of landmark, for the instruction generator's phrasing.
    pub kind: LandmarkKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LandmarkKind {
    /// Much taller than its neighbours.
    Tower,
    /// A vivid colour no ordinary facade has.
    Coloured,
    /// An unusual footprint (e.g. round or many-sided).
    Rotunda,
}

/// Errors loading or validating a map file.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("reading map file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("parsing map file {path}: {source}")]
    Parse { path: String, source: serde_json::Error },
    #[error("map {map}: unsupported format_version {found} (this build reads {MAP_FORMAT_VERSION})")]
    Version { map: String, found: u32 },
    #[error("map {map}: {field}: {problem}")]
    Invalid { map: String, field: String, problem: String },
}
