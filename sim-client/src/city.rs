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

impl CityMap {
    /// Reads a map file (JSON, see `docs/map-format.md`) and validates it.
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<Self, MapError> {
        let path = path.as_ref();
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| MapError::Io { path: shown.clone(), source })?;
        let map: CityMap = serde_json::from_str(&text).map_err(|source| MapError::Parse { path: shown, source })?;
        map.validate()?;
        Ok(map)
    }

    /// Writes the map as pretty JSON. Atomic: the text goes to a temporary
    /// file in the same directory which is then renamed over `path`, so a
    /// reader never sees half a map and a crash never leaves one behind.
    pub fn save(&self, path: impl AsRef<std::path::Path>) -> Result<(), MapError> {
        use std::io::Write;
        let path = path.as_ref();
        let shown = path.display().to_string();
        let io = |source: std::io::Error| MapError::Io { path: shown.clone(), source };
        let text = serde_json::to_string_pretty(self).map_err(|source| MapError::Parse { path: shown.clone(), source })?;
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => std::path::Path::new("."),
        };
        let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(io)?;
        tmp.write_all(text.as_bytes()).map_err(io)?;
        tmp.write_all(b"\n").map_err(io)?;
        tmp.as_file().sync_all().map_err(io)?;
        tmp.persist(path).map_err(|e| io(e.error))?;
        Ok(())
    }

    /// Checks everything the renderer, collision and graph code rely on:
    /// the version, finite coordinates, non-empty bounds, positive widths and
    /// heights, convex counter-clockwise footprints, unique building ids and
    /// window fractions in (0, 1). The error names the offending field, e.g.
    /// `buildings[12].footprint`.
    pub fn validate(&self) -> Result<(), MapError> {
        if self.format_version != MAP_FORMAT_VERSION {
            return Err(MapError::Version { map: self.name.clone(), found: self.format_version });
        }
        let bad = |field: String, problem: &str| MapError::Invalid { map: self.name.clone(), field, problem: problem.to_string() };
        let finite2 = |p: &Vec2| p[0].is_finite() && p[1].is_finite();
        if self.name.trim().is_empty() {
            return Err(bad("name".into(), "must not be empty"));
        }
        let b = &self.bounds;
        if !finite2(&b.min) || !finite2(&b.max) {
            return Err(bad("bounds".into(), "coordinates must be finite"));
        }
        if !(b.min[0] < b.max[0] && b.min[1] < b.max[1]) {
            return Err(bad("bounds".into(), "min must be below max on both axes"));
        }
        for (i, s) in self.streets.iter().enumerate() {
            if !finite2(&s.from) || !finite2(&s.to) {
                return Err(bad(format!("streets[{i}].from/to"), "coordinates must be finite"));
            }
            if s.from == s.to {
                return Err(bad(format!("streets[{i}].to"), "segment has zero length"));
            }
            if !(s.width.is_finite() && s.width > 0.0) {
                return Err(bad(format!("streets[{i}].width"), "must be a positive number of metres"));
            }
        }
        let mut ids = std::collections::HashSet::new();
        for (i, bld) in self.buildings.iter().enumerate() {
            if !ids.insert(bld.id) {
                return Err(bad(format!("buildings[{i}].id"), "duplicate id"));
            }
            let fp = &bld.footprint;
            if fp.len() < 3 {
                return Err(bad(format!("buildings[{i}].footprint"), "needs at least 3 vertices"));
            }
            if !fp.iter().all(finite2) {
                return Err(bad(format!("buildings[{i}].footprint"), "coordinates must be finite"));
            }
            let n = fp.len();
            let area2: f64 = (0..n).map(|k| fp[k][0] * fp[(k + 1) % n][1] - fp[(k + 1) % n][0] * fp[k][1]).sum();
            if !(area2 > 0.0) {
                return Err(bad(format!("buildings[{i}].footprint"), "must be counter-clockwise seen from above (positive area)"));
            }
            for k in 0..n {
                let (a, c, d) = (fp[k], fp[(k + 1) % n], fp[(k + 2) % n]);
                let cross = (c[0] - a[0]) * (d[1] - c[1]) - (c[1] - a[1]) * (d[0] - c[0]);
                if cross <= 0.0 {
                    return Err(bad(format!("buildings[{i}].footprint"), "must be strictly convex (every turn to the left)"));
                }
            }
            if !(bld.height.is_finite() && bld.height > 0.0) {
                return Err(bad(format!("buildings[{i}].height"), "must be a positive number of metres"));
            }
            let w = &bld.windows;
            if !(w.floor_height.is_finite() && w.floor_height > 0.0) {
                return Err(bad(format!("buildings[{i}].windows.floor_height"), "must be positive"));
            }
            if !(w.spacing.is_finite() && w.spacing > 0.0) {
                return Err(bad(format!("buildings[{i}].windows.spacing"), "must be positive"));
            }
            for (name, f) in [("width_fraction", w.width_fraction), ("height_fraction", w.height_fraction)] {
                if !(f > 0.0 && f < 1.0) {
                    return Err(bad(format!("buildings[{i}].windows.{name}"), "must be in (0, 1)"));
                }
            }
            if let Some(l) = &bld.landmark {
                if l.description.trim().is_empty() {
                    return Err(bad(format!("buildings[{i}].landmark.description"), "must not be empty"));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> CityMap {
        CityMap {
            format_version: MAP_FORMAT_VERSION,
            name: "tiny".into(),
            seed: 0,
            bounds: Bounds { min: [0.0, 0.0], max: [100.0, 100.0] },
            streets: vec![Street { name: "Elm Street".into(), from: [50.0, 0.0], to: [50.0, 100.0], width: 12.0 }],
            buildings: vec![Building {
                id: 0,
                footprint: vec![[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0]],
                height: 40.0,
                color: [120, 120, 120],
                windows: WindowPattern { floor_height: 3.5, spacing: 3.0, width_fraction: 0.5, height_fraction: 0.5, color: [30, 40, 50] },
                landmark: Some(Landmark { description: "the red tower".into(), kind: LandmarkKind::Tower }),
            }],
        }
    }

    fn field_of(e: MapError) -> String {
        match e {
            MapError::Invalid { field, .. } => field,
            other => format!("not invalid: {other}"),
        }
    }

    #[test]
    fn validate_names_the_bad_field() {
        assert!(tiny().validate().is_ok());
        let mut m = tiny();
        m.buildings[0].footprint.reverse();
        assert_eq!(field_of(m.validate().unwrap_err()), "buildings[0].footprint");
        let mut m = tiny();
        m.buildings[0].footprint = vec![[10.0, 10.0], [30.0, 10.0], [15.0, 15.0], [10.0, 30.0]];
        assert_eq!(field_of(m.validate().unwrap_err()), "buildings[0].footprint");
        let mut m = tiny();
        m.buildings[0].height = -1.0;
        assert_eq!(field_of(m.validate().unwrap_err()), "buildings[0].height");
        let mut m = tiny();
        m.buildings[0].footprint[1][0] = f64::NAN;
        assert_eq!(field_of(m.validate().unwrap_err()), "buildings[0].footprint");
        let mut m = tiny();
        m.streets[0].width = 0.0;
        assert_eq!(field_of(m.validate().unwrap_err()), "streets[0].width");
        let mut m = tiny();
        m.buildings[0].windows.width_fraction = 1.0;
        assert_eq!(field_of(m.validate().unwrap_err()), "buildings[0].windows.width_fraction");
        let mut m = tiny();
        m.format_version = 99;
        assert!(matches!(m.validate(), Err(MapError::Version { found: 99, .. })));
    }

    #[test]
    fn save_load_round_trip_and_bad_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiny.json");
        let m = tiny();
        m.save(&path).unwrap();
        assert_eq!(CityMap::load(&path).unwrap(), m);
        // Only the map file is left behind (the temporary was renamed).
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        std::fs::write(&path, "{ not json").unwrap();
        assert!(matches!(CityMap::load(&path), Err(MapError::Parse { .. })));
        assert!(matches!(CityMap::load(dir.path().join("missing.json")), Err(MapError::Io { .. })));
        let mut bad = tiny();
        bad.buildings[0].height = 0.0;
        std::fs::write(&path, serde_json::to_string(&bad).unwrap()).unwrap();
        assert!(matches!(CityMap::load(&path), Err(MapError::Invalid { .. })));
    }

    #[test]
    fn hand_written_file_as_documented_loads() {
        // The shape shown in docs/map-format.md.
        let text = r#"{
          "format_version": 1, "name": "mine", "seed": 0,
          "bounds": { "min": [0.0, 0.0], "max": [100.0, 100.0] },
          "streets": [ { "name": "Elm Street", "from": [50.0, 0.0], "to": [50.0, 100.0], "width": 14.0 } ],
          "buildings": [
            { "id": 1, "footprint": [[10, 10], [30, 10], [30, 30], [10, 30]], "height": 40,
              "color": [200, 30, 30],
              "windows": { "floor_height": 3.5, "spacing": 3, "width_fraction": 0.5, "height_fraction": 0.5, "color": [30, 40, 50] },
              "landmark": { "description": "the red tower", "kind": "tower" } },
            { "id": 2, "footprint": [[60, 10], [80, 10], [70, 30]], "height": 12,
              "color": [120, 120, 120],
              "windows": { "floor_height": 3.0, "spacing": 4, "width_fraction": 0.4, "height_fraction": 0.6, "color": [30, 40, 50] } }
          ]
        }"#;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mine.json");
        std::fs::write(&path, text).unwrap();
        let m = CityMap::load(&path).unwrap();
        assert_eq!(m.buildings.len(), 2);
        assert_eq!(m.buildings[0].landmark.as_ref().map(|l| l.kind), Some(LandmarkKind::Tower));
        assert!(m.buildings[1].landmark.is_none());
    }

    #[test]
    fn generated_map_round_trips_through_json() {
        let m = crate::citygen::generate("rt", 5, &crate::citygen::CityParams::default());
        let text = serde_json::to_string(&m).unwrap();
        let back: CityMap = serde_json::from_str(&text).unwrap();
        assert_eq!(back, m);
    }
}
