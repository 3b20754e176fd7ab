//! First-person CPU renderer: what the UAV's forward camera sees.
//!
//! The camera never pitches or rolls and every building is a vertical
//! extrusion, so all pixels of one image column share the same *horizontal*
//! ray. The renderer exploits that (like a "voxel space" / column renderer,
//! but exact):
//!
//! 1. per column, one 2D grid walk ([`CityIndex::walk_cells`]) lists the
//!    footprints the horizontal ray crosses, front to back;
//! 2. each footprint covers a contiguous range of ray slopes on screen (wall
//!    from its ground line up to its top edge, then roof when seen from
//!    above), so one upward sweep over the rows of the column assigns every
//!    pixel to ground, a wall, a roof or the sky;
//! 3. pixels are shaded: facades by orientation to a fixed sun plus windows
//!    from the building's [`WindowPattern`], roofs, the ground from a
//!    precomputed road texture (asphalt, kerbs, lane and centre lines,
//!    crosswalks), a sky gradient, and exponential distance fog.
//!
//! The result is exactly the first surface along each pixel's ray (the tests
//! compare it against [`CityIndex::cast_ray`]). Columns are rendered in
//! parallel with rayon, but each column is a pure function of its inputs and
//! writes only its own pixels, so the output is bit-identical for the same
//! input regardless of thread count or scheduling.

use crate::city::{CityMap, Street};
use crate::pose::Pose;
use crate::spatial::CityIndex;
use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Camera intrinsics. The camera sits at the pose, looking along its yaw.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraParams {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, degrees (pinhole; vertical follows from the
    /// aspect ratio with square pixels).
    pub hfov_deg: f64,
}

impl Default for CameraParams {
    /// The benchmark camera: 224 x 224, 90 degree horizontal FOV.
    fn default() -> Self {
        Self { width: 224, height: 224, hfov_deg: 90.0 }
    }
}

/// Ground texel edge, metres: fine enough for 10-15 cm lane lines to show.
const TEXEL: f64 = 0.25;
/// Fog density per metre: half the contrast is gone at ~420 m.
const FOG_DENSITY: f64 = 1.0 / 600.0;
const FOG_LUT_STEP: f64 = 1.0;
const FOG_LUT_LEN: usize = 4096;
/// Sky lookup: entries per unit of ray slope, and length (the gradient is
/// flat above slope 1 / 1.4).
const SKY_LUT_SCALE: f64 = 1024.0;
const SKY_LUT_LEN: usize = 1024;

/// Ground material classes stored in the texture (high 3 bits; the low 5
/// bits are a per-texel brightness jitter so surfaces are not flat).
#[derive(Clone, Copy)]
#[repr(u8)]
enum Ground {
    Pavement = 0,
    Asphalt = 1,
    WhiteLine = 2,
    YellowLine = 3,
    Kerb = 4,
    Outside = 5,
}

const GROUND_BASE: [[f32; 3]; 6] = [
    [168.0, 164.0, 156.0], // pavement
    [62.0, 63.0, 66.0],    // asphalt
    [228.0, 228.0, 222.0], // white marking
    [230.0, 180.0, 30.0],  // yellow marking
    [190.0, 188.0, 182.0], // kerb
    [96.0, 110.0, 80.0],   // outside the city: scrubland
];

/// Precomputed per-building shading data.
#[derive(Debug, Clone)]
struct Look {
    wall: [f32; 3],
    ground_floor: [f32; 3],
    glass: [f32; 3],
    roof: [f32; 3],
    floor_height: f64,
    spacing: f64,
    win_w: f64,
    win_h: f64,
    height: f64,
    id: u32,
}

/// The ground texture plus its 256-entry colour palette.
#[derive(Debug, Clone)]
struct GroundTexture {
    origin: [f64; 2],
    nx: usize,
    ny: usize,
    texels: Vec<u8>,
    palette: Vec<[f32; 3]>,
}

/// A renderer for one map. Build once (it rasterises the road texture and
/// indexes the buildings), then render any number of frames from `&self`.
#[derive(Debug, Clone)]
pub struct Renderer {
    index: CityIndex,
    looks: Vec<Look>,
    ground: GroundTexture,
    /// Unit vector towards the sun.
    sun: [f64; 3],
    sky_horizon: [f32; 3],
    sky_zenith: [f32; 3],
    fog_lut: Vec<f32>,
    sky_lut: Vec<[u8; 3]>,
}

/// What a pixel's ray meets first. `d` is the horizontal distance, metres.
#[cfg(test)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Surface {
    Sky,
    Ground { d: f64 },
    /// `edge`: footprint edge (facade) index, `usize::MAX` if unknown.
    Wall { building: usize, edge: usize, d: f64 },
    Roof { building: usize, d: f64 },
}

/// A run of consecutive rows of one column that see the same kind of
/// surface (see [`Renderer::column_runs`]).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Run {
    Sky,
    Ground,
    /// The facade `edge` of `building`, at horizontal distance `d`.
    Wall { building: usize, edge: usize, d: f64 },
    Roof { building: usize },
}

/// One footprint crossed by a column's horizontal ray.
#[derive(Debug, Clone, Copy)]
struct Span {
    building: u32,
    d_in: f64,
    d_out: f64,
    edge: usize,
}

/// See [`Renderer::facade`].
#[derive(Debug, Clone, Copy)]
struct Facade {
    fog: f32,
    lit: f32,
    in_bay: bool,
    bay: u32,
    inv_floor: f64,
}

/// Per-thread scratch space for the column walk.
struct Scratch {
    seen: Vec<u32>,
    stamp: u32,
    pending: Vec<Span>,
}

impl Scratch {
    fn new(n: usize) -> Self {
        Self { seen: vec![0; n], stamp: 0, pending: Vec::with_capacity(32) }
    }
}

/// Camera rays of one frame, as the column sweep needs them.
struct Rays {
    /// Per column: unit horizontal direction and `L = |(1, u)|`.
    col_dir: Vec<[f64; 2]>,
    col_len: Vec<f64>,
    /// Per row, from the top: `v` (vertical image coordinate over focal).
    row_v: Vec<f64>,
}

impl Rays {
    fn new(pose: &Pose, cam: &CameraParams) -> Self {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let hfov = cam.hfov_deg.clamp(1.0, 179.0).to_radians();
        let f = 0.5 * w as f64 / (0.5 * hfov).tan();
        let fwd = pose.forward();
        let right = [fwd[1], -fwd[0]];
        let mut col_dir = Vec::with_capacity(w);
        let mut col_len = Vec::with_capacity(w);
        for px in 0..w {
            let u = (px as f64 + 0.5 - 0.5 * w as f64) / f;
            let hx = fwd[0] + u * right[0];
            let hy = fwd[1] + u * right[1];
            let l = (1.0 + u * u).sqrt();
            col_dir.push([hx / l, hy / l]);
            col_len.push(l);
        }
        let row_v = (0..h).map(|py| (0.5 * h as f64 - py as f64 - 0.5) / f).collect();
        Self { col_dir, col_len, row_v }
    }
}

impl Renderer {
    /// Prepares the renderer for a map: spatial index, per-building colours,
    /// and the road texture rasterised from `map.streets`.
    pub fn new(map: &CityMap) -> Self {
        let index = CityIndex::new(map);
        let looks = map
            .buildings
            .iter()
            .map(|b| {
                let c = b.color.map(|v| v as f32);
                let g = b.windows.color.map(|v| v as f32);
                // Landmarks keep their vivid colour dominant: lighter glass.
                let glass = if b.landmark.is_some() { [0, 1, 2].map(|k| 0.55 * c[k] + 0.45 * g[k]) } else { g };
                Look {
                    wall: c,
                    ground_floor: c.map(|v| v * 0.62),
                    glass,
                    roof: [0, 1, 2].map(|k| 0.45 * c[k] + 0.55 * 105.0),
                    floor_height: b.windows.floor_height.max(0.5),
                    spacing: b.windows.spacing.max(0.5),
                    win_w: b.windows.width_fraction.clamp(0.0, 1.0),
                    win_h: b.windows.height_fraction.clamp(0.0, 1.0),
                    height: b.height,
                    id: b.id,
                }
            })
            .collect();
        let (az, el) = (35f64.to_radians(), 50f64.to_radians());
        let sun = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
        let fog_lut = (0..FOG_LUT_LEN)
            .map(|i| if i + 1 == FOG_LUT_LEN { 0.0 } else { (-(i as f64 * FOG_LUT_STEP) * FOG_DENSITY).exp() as f32 })
            .collect();
        let mut r = Self {
            index,
            looks,
            ground: GroundTexture::new(map),
            sun,
            sky_horizon: [205.0, 218.0, 230.0],
            sky_zenith: [70.0, 125.0, 200.0],
            fog_lut,
            sky_lut: Vec::new(),
        };
        r.sky_lut = (0..SKY_LUT_LEN).map(|i| to_u8(r.sky(i as f64 / SKY_LUT_SCALE))).collect();
        r
    }

    /// The spatial index the renderer uses (handy for callers that also
    /// need collision checks on the same map).
    pub fn index(&self) -> &CityIndex {
        &self.index
    }

    /// Renders one frame into `out`, resizing it to the camera size if
    /// needed. Deterministic: the same map, pose and camera always give the
    /// same bytes.
    pub fn render(&self, pose: &Pose, cam: &CameraParams, out: &mut RgbImage) {
        let (w, h) = (cam.width.max(1) as usize, cam.height.max(1) as usize);
        let cam = CameraParams { width: w as u32, height: h as u32, ..*cam };
        if out.width() as usize != w || out.height() as usize != h {
            *out = RgbImage::new(w as u32, h as u32);
        }
        let rays = Rays::new(pose, &cam);
        // Column-major scratch image: one contiguous run of pixels per column,
        // so columns can be rendered independently and in parallel.
        let mut cols = vec![0u8; w * h * 3];
        const COLS_PER_TASK: usize = 8;
        cols.par_chunks_mut(h * 3 * COLS_PER_TASK).enumerate().for_each_init(
            || Scratch::new(self.looks.len()),
            |scratch, (chunk, buf)| {
                for (k, col) in buf.chunks_mut(h * 3).enumerate() {
                    self.render_column(pose, &rays, chunk * COLS_PER_TASK + k, scratch, col);
                }
            },
        );
        let dst: &mut [u8] = out;
        for py in 0..h {
            let row = &mut dst[py * w * 3..(py + 1) * w * 3];
            for px in 0..w {
                let s = (px * h + py) * 3;
                row[px * 3..px * 3 + 3].copy_from_slice(&cols[s..s + 3]);
            }
        }
    }

    /// Convenience: renders into a fresh image.
    pub fn render_image(&self, pose: &Pose, cam: &CameraParams) -> RgbImage {
        let mut img = RgbImage::new(cam.width.max(1), cam.height.max(1));
        self.render(pose, cam, &mut img);
        img
    }

    fn render_column(&self, pose: &Pose, rays: &Rays, px: usize, scratch: &mut Scratch, col: &mut [u8]) {
        let o = pose.position;
        let oz = o[2].max(1e-3);
        let dir = rays.col_dir[px];
        let len = rays.col_len[px];
        let row_v = &rays.row_v;
        let hz = self.sky_horizon;
        let put = |col: &mut [u8], py: usize, c: [u8; 3]| {
            col[py * 3..py * 3 + 3].copy_from_slice(&c);
        };
        let fogged = |color: [f32; 3], f: f32| to_u8([0, 1, 2].map(|c| hz[c] + (color[c] - hz[c]) * f));
        self.column_runs(o, dir, len, row_v, scratch, |lo, hi, run| match run {
            Run::Sky => {
                for py in lo..=hi {
                    put(col, py, self.sky_pixel(row_v[py] / len));
                }
            }
            Run::Ground => {
                for py in lo..=hi {
                    let d = -oz / (row_v[py] / len);
                    let c = self.ground.sample(o[0] + d * dir[0], o[1] + d * dir[1]);
                    put(col, py, fogged(c, self.fog(d as f32)));
                }
            }
            Run::Wall { building, edge, d } => {
                let f = self.facade(building, edge, o, dir, d);
                for py in lo..=hi {
                    let z = oz + (row_v[py] / len) * d;
                    put(col, py, fogged(self.wall_pixel(building, &f, z), f.fog));
                }
            }
            Run::Roof { building } => {
                let hb = self.index.prisms[building].height;
                let lit = 0.55 + 0.45 * self.sun[2] as f32;
                let roof = self.looks[building].roof.map(|v| v * lit);
                for py in lo..=hi {
                    let d = (hb - oz) / (row_v[py] / len);
                    put(col, py, fogged(roof, self.fog(d as f32)));
                }
            }
        });
    }

    /// Classifies the pixels of one column (rows `row_v`, top first) by the
    /// first surface their rays meet, as runs of consecutive rows:
    /// `emit(lo, hi, run)` covers rows `lo..=hi`, every row exactly once.
    /// `dir` is the unit horizontal direction, `len = |(1, u)|`, so the ray
    /// slope of row `r` is `row_v[r] / len`; slopes grow from the bottom row
    /// up, which is why each footprint is a ground, wall, roof sequence.
    fn column_runs(
        &self,
        o: [f64; 3],
        dir: [f64; 2],
        len: f64,
        row_v: &[f64],
        scratch: &mut Scratch,
        mut emit: impl FnMut(usize, usize, Run),
    ) {
        // A camera at or below the ground still renders (as if just above).
        let oz = o[2].max(1e-3);
        let o2 = [o[0], o[1]];
        let h = row_v.len();
        let slope = |py: usize| row_v[py] / len;
        // Sweep upwards: `next` is the lowest row not yet assigned.
        let mut next: isize = h as isize - 1;
        scratch.stamp = scratch.stamp.wrapping_add(1);
        if scratch.stamp == 0 {
            scratch.seen.iter_mut().for_each(|s| *s = 0);
            scratch.stamp = 1;
        }
        let stamp = scratch.stamp;
        scratch.pending.clear();
        let max_h = self.index.max_height();
        let prisms = &self.index.prisms;
        let seen = &mut scratch.seen;
        let pending = &mut scratch.pending;
        // Advances `next` upwards while `cond(slope)` holds; emits the run.
        let advance = |next: &mut isize, cond: &dyn Fn(f64) -> bool, run: Run, emit: &mut dyn FnMut(usize, usize, Run)| {
            let start = *next;
            while *next >= 0 && cond(slope(*next as usize)) {
                *next -= 1;
            }
            if *next < start {
                emit((*next + 1) as usize, start as usize, run);
            }
        };
        let emit_span = |s: &Span, next: &mut isize, emit: &mut dyn FnMut(usize, usize, Run)| {
            let b = s.building as usize;
            let hb = prisms[b].height;
            let d_in = s.d_in.max(1e-3);
            let d_out = s.d_out.max(d_in);
            let bottom = -oz / d_in;
            let wall_top = (hb - oz) / d_in;
            let top = wall_top.max((hb - oz) / d_out);
            advance(next, &|k| k < top && k < bottom, Run::Ground, emit);
            advance(next, &|k| k < top && k <= wall_top, Run::Wall { building: b, edge: s.edge, d: d_in }, emit);
            advance(next, &|k| k < top, Run::Roof { building: b }, emit);
        };
        self.index.walk_cells(o2, dir, f64::INFINITY, |items, _t_in, t_out| {
            for &i in items {
                let slot = &mut seen[i as usize];
                if *slot == stamp {
                    continue;
                }
                *slot = stamp;
                if let Some((d_in, d_out, edge)) = prisms[i as usize].footprint_interval(o2, dir) {
                    if d_out > 0.0 {
                        pending.push(Span { building: i, d_in, d_out, edge });
                    }
                }
            }
            // Every footprint the ray enters before leaving this cell is
            // known now (it overlaps the cell), so those can be drawn in order.
            pending.sort_by(|a, b| b.d_in.total_cmp(&a.d_in).then(b.building.cmp(&a.building)));
            while let Some(s) = pending.last() {
                if s.d_in > t_out {
                    break;
                }
                let s = *s;
                pending.pop();
                emit_span(&s, &mut next, &mut emit);
            }
            if next < 0 {
                return false;
            }
            // Nothing farther than t_out can rise above the current row.
            let k = slope(next as usize);
            let reach = if max_h >= oz { (max_h - oz) / t_out.max(1e-9) } else { 0.0 };
            k < reach
        });
        // Footprints still pending (walk ended at the grid border).
        pending.sort_by(|a, b| b.d_in.total_cmp(&a.d_in).then(b.building.cmp(&a.building)));
        while let Some(s) = pending.pop() {
            emit_span(&s, &mut next, &mut emit);
        }
        advance(&mut next, &|k| k < 0.0, Run::Ground, &mut emit);
        advance(&mut next, &|_| true, Run::Sky, &mut emit);
    }

    #[inline]
    fn fog(&self, dist: f32) -> f32 {
        let i = (dist * (1.0 / FOG_LUT_STEP as f32)) as i32;
        // The last entry is ~0 (fully fogged); clamp instead of branching.
        self.fog_lut[(i.max(0) as usize).min(FOG_LUT_LEN - 1)]
    }

    #[inline]
    fn sky(&self, k: f64) -> [f32; 3] {
        let t = (k * 1.4).clamp(0.0, 1.0) as f32;
        let t = t.sqrt();
        [0, 1, 2].map(|c| self.sky_horizon[c] + (self.sky_zenith[c] - self.sky_horizon[c]) * t)
    }

    // Fog uses the *horizontal* distance: for a camera 10-20 m up it is
    // within a few percent of the 3D distance for anything far enough to be
    // visibly fogged, and it is constant along a wall column, so it is
    // computed once per facade run.

    /// Sky colour for ray slope `k`, from a lookup table of [`Self::sky`].
    #[inline(always)]
    fn sky_pixel(&self, k: f64) -> [u8; 3] {
        let i = (k * SKY_LUT_SCALE) as i32;
        self.sky_lut[(i.max(0) as usize).min(SKY_LUT_LEN - 1)]
    }

    /// Per-facade-column constants of a wall pixel run: everything that
    /// does not depend on the pixel's height, computed once per span.
    fn facade(&self, building: usize, edge: usize, o: [f64; 3], dir: [f64; 2], d: f64) -> Facade {
        let prism = &self.index.prisms[building];
        let lk = &self.looks[building];
        let p = [o[0] + d * dir[0], o[1] + d * dir[1]];
        let n = prism.normals.len();
        let edge = if edge < n {
            edge
        } else {
            // Unknown facade (camera inside the footprint): take the edge
            // whose line the point is closest to.
            let mut best = (f64::NEG_INFINITY, 0);
            for e in 0..n {
                let s = prism.normals[e][0] * p[0] + prism.normals[e][1] * p[1] - prism.offsets[e];
                if s > best.0 {
                    best = (s, e);
                }
            }
            best.1
        };
        let nrm = prism.normals[edge];
        let a = prism.verts[edge];
        // Position along the facade (edge direction = normal turned CCW).
        let along = (p[0] - a[0]) * (-nrm[1]) + (p[1] - a[1]) * nrm[0];
        let ndots = (nrm[0] * self.sun[0] + nrm[1] * self.sun[1]).max(0.0);
        // Facing the sun: bright; facing away: sky-lit only.
        let lit = (0.50 + 0.62 * ndots + 0.06 * nrm[1]) as f32;
        let bay = along / lk.spacing;
        let bay_floor = fast_floor(bay);
        let fx = bay - bay_floor;
        Facade {
            fog: self.fog(d as f32),
            lit,
            in_bay: (fx - 0.5).abs() < 0.5 * lk.win_w,
            bay: bay_floor as i64 as u32,
            inv_floor: 1.0 / lk.floor_height,
        }
    }

    #[inline(always)]
    fn wall_pixel(&self, building: usize, f: &Facade, z: f64) -> [f32; 3] {
        let lk = &self.looks[building];
        // Darker near the ground (cheap ambient occlusion of the canyon).
        let ao = (0.78 + 0.22 * (z * 0.125).min(1.0)) as f32;
        let storey = z * f.inv_floor;
        let c = if storey < 1.0 {
            lk.ground_floor
        } else {
            let fz = storey - fast_floor(storey);
            if f.in_bay && z < lk.height - 0.8 && (fz - 0.5).abs() < 0.5 * lk.win_h {
                // Some windows are lit or reflect the sky: a stable hash of
                // (building, storey, bay) picks which.
                let hsh = hash3(lk.id, storey as i64 as u32, f.bay);
                let g = lk.glass;
                match hsh % 11 {
                    0 => [215.0, 190.0, 120.0],
                    1 | 2 => [0, 1, 2].map(|c| 0.6 * g[c] + 0.4 * self.sky_horizon[c]),
                    _ => g,
                }
            } else {
                lk.wall
            }
        };
        let s = f.lit * ao;
        [c[0] * s, c[1] * s, c[2] * s]
    }

    /// Test hook: the surface seen by every pixel, row-major.
    #[cfg(test)]
    pub(crate) fn surfaces(&self, pose: &Pose, cam: &CameraParams) -> Vec<Surface> {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let rays = Rays::new(pose, cam);
        let mut out = vec![Surface::Sky; w * h];
        let mut scratch = Scratch::new(self.looks.len());
        let oz = pose.position[2].max(1e-3);
        let mut count = vec![0u32; w * h];
        for px in 0..w {
            let len = rays.col_len[px];
            self.column_runs(pose.position, rays.col_dir[px], len, &rays.row_v, &mut scratch, |lo, hi, run| {
                for py in lo..=hi {
                    let k = rays.row_v[py] / len;
                    count[py * w + px] += 1;
                    out[py * w + px] = match run {
                        Run::Sky => Surface::Sky,
                        Run::Ground => Surface::Ground { d: -oz / k },
                        Run::Wall { building, edge, d } => Surface::Wall { building, edge, d },
                        Run::Roof { building } => {
                            Surface::Roof { building, d: (self.index.prisms[building].height - oz) / k }
                        }
                    };
                }
            });
        }
        assert!(count.iter().all(|c| *c == 1), "every pixel is emitted exactly once");
        out
    }
}

/// `floor` without a libm call (the baseline x86-64 target has no SSE4.1
/// rounding instruction). Exact for |x| < 2^52, which covers any map.
#[inline(always)]
fn fast_floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

#[inline]
fn to_u8(c: [f32; 3]) -> [u8; 3] {
    // Integer clamp after the conversion: much cheaper than `f32::clamp`
    // (which checks its bounds and NaN), same result (NaN becomes 0).
    c.map(|v| (v as i32).clamp(0, 255) as u8)
}

#[inline]
fn hash3(a: u32, b: u32, c: u32) -> u32 {
    let mut h = a.wrapping_mul(0x9E37_79B1) ^ b.wrapping_mul(0x85EB_CA77) ^ c.wrapping_mul(0xC2B2_AE3D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h
}

impl GroundTexture {
    fn new(map: &CityMap) -> Self {
        let margin = 4.0;
        let origin = [map.bounds.min[0] - margin, map.bounds.min[1] - margin];
        let ext = |k: usize| map.bounds.max[k] - map.bounds.min[k] + 2.0 * margin;
        let to_n = |v: f64| ((v / TEXEL).ceil().clamp(1.0, 16384.0)) as usize;
        let (nx, ny) = (to_n(ext(0)), to_n(ext(1)));
        let mut texels = vec![Ground::Pavement as u8; nx * ny];
        // Border strip outside the city bounds.
        let (bx0, by0) = (((margin) / TEXEL) as usize, ((margin) / TEXEL) as usize);
        for y in 0..ny {
            for x in 0..nx {
                if x < bx0 || y < by0 || x >= nx.saturating_sub(bx0) || y >= ny.saturating_sub(by0) {
                    texels[y * nx + x] = Ground::Outside as u8;
                }
            }
        }
        let ext_at = junction_extents(&map.streets);
        let mut tex = Self { origin, nx, ny, texels, palette: Vec::new() };
        // Kerbs, then asphalt over them, then markings on top.
        for pass in 0..3 {
            for (i, s) in map.streets.iter().enumerate() {
                tex.paint_street(s, ext_at[i], pass);
            }
        }
        // Palette: class in the high 3 bits, brightness jitter in the low 5.
        let mut palette = vec![[0.0f32; 3]; 256];
        for (class, base) in GROUND_BASE.iter().enumerate() {
            for j in 0..32 {
                let f = 0.92 + 0.16 * (j as f32 / 31.0);
                palette[(class << 5) | j] = base.map(|v| v * f);
            }
        }
        tex.palette = palette;
        for (i, t) in tex.texels.iter_mut().enumerate() {
            let j = (hash3(i as u32, 7, 3) & 31) as u8;
            *t = (*t << 5) | j;
        }
        tex
    }

    /// Paints one street segment. `ext` = how far the asphalt extends past
    /// each end (half the widest crossing street at a junction, 0 at a dead
    /// end), so junction squares are filled and markings stop before them.
    fn paint_street(&mut self, s: &Street, ext: [f64; 2], pass: u8) {
        let (dx, dy) = (s.to[0] - s.from[0], s.to[1] - s.from[1]);
        let len = (dx * dx + dy * dy).sqrt();
        if !(len > 0.0) || !s.width.is_finite() {
            return;
        }
        let (ux, uy) = (dx / len, dy / len);
        let hw = 0.5 * s.width;
        let kerb = 0.35;
        let reach = hw + kerb;
        let a0 = -ext[0];
        let a1 = len + ext[1];
        // Bounding box of the (extended) rectangle.
        let corners = [(a0, -reach), (a0, reach), (a1, -reach), (a1, reach)].map(|(a, c)| {
            [s.from[0] + a * ux - c * uy, s.from[1] + a * uy + c * ux]
        });
        let fx = |v: f64| ((v - self.origin[0]) / TEXEL).floor();
        let fy = |v: f64| ((v - self.origin[1]) / TEXEL).floor();
        let minx = corners.iter().map(|p| fx(p[0])).fold(f64::INFINITY, f64::min).max(0.0) as usize;
        let maxx = corners.iter().map(|p| fx(p[0])).fold(f64::NEG_INFINITY, f64::max).min(self.nx as f64 - 1.0);
        let miny = corners.iter().map(|p| fy(p[1])).fold(f64::INFINITY, f64::min).max(0.0) as usize;
        let maxy = corners.iter().map(|p| fy(p[1])).fold(f64::NEG_INFINITY, f64::max).min(self.ny as f64 - 1.0);
        if maxx < 0.0 || maxy < 0.0 {
            return;
        }
        let (maxx, maxy) = (maxx as usize, maxy as usize);
        let wide = s.width >= 16.0;
        let cross_len = 3.0;
        for ty in miny..=maxy {
            for tx in minx..=maxx {
                let wx = self.origin[0] + (tx as f64 + 0.5) * TEXEL - s.from[0];
                let wy = self.origin[1] + (ty as f64 + 0.5) * TEXEL - s.from[1];
                let a = wx * ux + wy * uy;
                let c = -wx * uy + wy * ux;
                if a < a0 || a > a1 {
                    continue;
                }
                let ac = c.abs();
                let t = &mut self.texels[ty * self.nx + tx];
                match pass {
                    0 => {
                        if ac <= reach && *t != Ground::Asphalt as u8 && (*t == Ground::Pavement as u8 || *t == Ground::Outside as u8) {
                            *t = Ground::Kerb as u8;
                        }
                    }
                    1 => {
                        if ac <= hw {
                            *t = Ground::Asphalt as u8;
                        }
                    }
                    _ => {
                        // Markings only on this street's own stretch, never
                        // inside the junction square.
                        if ac > hw || a < 0.0 || a > len {
                            continue;
                        }
                        // Distances from the edges of the junction squares.
                        let from_start = a - ext[0];
                        let from_end = len - a - ext[1];
                        if (ext[0] > 0.0 && from_start < 0.0) || (ext[1] > 0.0 && from_end < 0.0) {
                            continue;
                        }
                        let near_start = ext[0] > 0.0 && from_start < cross_len + 0.5;
                        let near_end = ext[1] > 0.0 && from_end < cross_len + 0.5;
                        if near_start || near_end {
                            // Zebra crosswalk: bars along the street.
                            let edge_gap = if near_start { from_start } else { from_end };
                            if edge_gap > 0.5 && ac < hw - 0.6 && (c + hw).rem_euclid(1.2) < 0.6 {
                                *t = Ground::WhiteLine as u8;
                            }
                            continue;
                        }
                        // Stop line just before a crosswalk, on the incoming half.
                        if ext[1] > 0.0 && (from_end - cross_len - 1.0).abs() < 0.2 && c < 0.0 && ac < hw - 0.6 {
                            *t = Ground::WhiteLine as u8;
                            continue;
                        }
                        if ext[0] > 0.0 && (from_start - cross_len - 1.0).abs() < 0.2 && c > 0.0 && ac < hw - 0.6 {
                            *t = Ground::WhiteLine as u8;
                            continue;
                        }
                        // Edge lines.
                        if (ac - (hw - 0.45)).abs() < 0.1 {
                            *t = Ground::WhiteLine as u8;
                        } else if wide {
                            // Double yellow centre line and dashed lane lines.
                            if (ac - 0.22).abs() < 0.08 {
                                *t = Ground::YellowLine as u8;
                            } else if (ac - 0.5 * hw).abs() < 0.08 && a.rem_euclid(9.0) < 3.0 {
                                *t = Ground::WhiteLine as u8;
                            }
                        } else if ac < 0.08 && a.rem_euclid(8.0) < 3.5 {
                            *t = Ground::WhiteLine as u8;
                        }
                    }
                }
            }
        }
    }

    #[inline]
    fn sample(&self, x: f64, y: f64) -> [f32; 3] {
        let tx = (x - self.origin[0]) / TEXEL;
        let ty = (y - self.origin[1]) / TEXEL;
        if tx >= 0.0 && ty >= 0.0 && (tx as usize) < self.nx && (ty as usize) < self.ny {
            self.palette[self.texels[ty as usize * self.nx + tx as usize] as usize]
        } else {
            GROUND_BASE[Ground::Outside as usize]
        }
    }
}

/// For each street, how far its asphalt extends past `from` and `to`: half
/// the widest *other* street meeting it at that end point (0 at dead ends).
fn junction_extents(streets: &[Street]) -> Vec<[f64; 2]> {
    use std::collections::HashMap;
    let key = |p: [f64; 2]| ((p[0] * 100.0).round() as i64, (p[1] * 100.0).round() as i64);
    let mut at: HashMap<(i64, i64), Vec<(usize, f64)>> = HashMap::new();
    for (i, s) in streets.iter().enumerate() {
        at.entry(key(s.from)).or_default().push((i, s.width));
        at.entry(key(s.to)).or_default().push((i, s.width));
    }
    let widest_other = |p: [f64; 2], me: usize| -> f64 {
        let Some(list) = at.get(&key(p)) else { return 0.0 };
        // Only a real junction (3+ ends) gets a square and crosswalks.
        let others = list.iter().filter(|(j, _)| *j != me);
        if list.len() >= 3 {
            0.5 * others.map(|(_, w)| *w).fold(0.0, f64::max)
        } else {
            0.0
        }
    };
    streets.iter().enumerate().map(|(i, s)| [widest_other(s.from, i), widest_other(s.to, i)]).collect()
}

/// Result of [`render_bench`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RenderBenchReport {
    /// Frames rendered in the timed loop.
    pub frames: usize,
    /// Wall-clock seconds of the timed loop.
    pub seconds: f64,
    /// `frames / seconds`.
    pub fps: f64,
    pub width: u32,
    pub height: u32,
    /// Rayon worker threads available to the renderer.
    pub threads: usize,
    /// Seconds to build the renderer (index + road texture), not in `fps`.
    pub setup_seconds: f64,
}

/// Benchmarks the renderer on `map`: builds a [`Renderer`], renders a few
/// warm-up frames, then `frames` frames from poses spread along the
/// streets at 15 m altitude, looking down the street. Wall-clock timing, so
/// run it in a release build on an otherwise quiet machine.
pub fn render_bench(map: &CityMap, cam: &CameraParams, frames: usize) -> RenderBenchReport {
    let t0 = Instant::now();
    let renderer = Renderer::new(map);
    let setup_seconds = t0.elapsed().as_secs_f64();
    let poses = bench_poses(map, 64);
    let mut img = RgbImage::new(cam.width.max(1), cam.height.max(1));
    for p in poses.iter().take(4) {
        renderer.render(p, cam, &mut img);
    }
    let t1 = Instant::now();
    let mut checksum = 0u64;
    for i in 0..frames {
        renderer.render(&poses[i % poses.len()], cam, &mut img);
        checksum = checksum.wrapping_add(img.as_raw()[i % img.as_raw().len()] as u64);
    }
    std::hint::black_box(checksum);
    let seconds = t1.elapsed().as_secs_f64();
    RenderBenchReport {
        frames,
        seconds,
        fps: if seconds > 0.0 { frames as f64 / seconds } else { f64::INFINITY },
        width: img.width(),
        height: img.height(),
        threads: rayon::current_num_threads(),
        setup_seconds,
    }
}

/// Deterministic camera poses along the streets (midpoints of evenly spread
/// street segments, 15 m up, looking along the street), for benchmarks and
/// sample images. Falls back to the map centre for a map without streets.
pub fn bench_poses(map: &CityMap, n: usize) -> Vec<Pose> {
    let n = n.max(1);
    if map.streets.is_empty() {
        let c = [0.5 * (map.bounds.min[0] + map.bounds.max[0]), 0.5 * (map.bounds.min[1] + map.bounds.max[1])];
        return (0..n).map(|i| Pose::new([c[0], c[1], 15.0], i as f64 * std::f64::consts::TAU / n as f64)).collect();
    }
    (0..n)
        .map(|i| {
            let s = &map.streets[(i * 7919) % map.streets.len()];
            let (dx, dy) = (s.to[0] - s.from[0], s.to[1] - s.from[1]);
            let mut yaw = dy.atan2(dx);
            if i % 2 == 1 {
                yaw += std::f64::consts::PI;
            }
            Pose::new([0.5 * (s.from[0] + s.to[0]), 0.5 * (s.from[1] + s.to[1]), 15.0], yaw)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::citygen::{generate, CityParams};

    fn small_map() -> CityMap {
        generate("small", 11, &CityParams { size: [240.0, 240.0], ..CityParams::default() })
    }

    #[test]
    fn render_is_deterministic_and_not_blank() {
        let map = small_map();
        let r = Renderer::new(&map);
        let cam = CameraParams { width: 96, height: 80, hfov_deg: 90.0 };
        let pose = bench_poses(&map, 3)[0];
        let a = r.render_image(&pose, &cam);
        let b = r.render_image(&pose, &cam);
        assert_eq!(a.as_raw(), b.as_raw());
        assert_eq!((a.width(), a.height()), (96, 80));
        // A fresh renderer gives the same bytes too.
        let c = Renderer::new(&map).render_image(&pose, &cam);
        assert_eq!(a.as_raw(), c.as_raw());
        let distinct: std::collections::HashSet<[u8; 3]> = a.pixels().map(|p| p.0).collect();
        assert!(distinct.len() > 100, "only {} colours", distinct.len());
        // Same bytes whatever the number of worker threads.
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let d = pool.install(|| r.render_image(&pose, &cam));
            assert_eq!(a.as_raw(), d.as_raw(), "{threads} threads");
        }
        // A different pose gives a different picture.
        let other = r.render_image(&Pose::new(pose.position, pose.yaw + 1.0), &cam);
        assert_ne!(a.as_raw(), other.as_raw());
    }

    #[test]
    fn pixels_see_the_first_surface_along_their_ray() {
        let map = small_map();
        let r = Renderer::new(&map);
        let cam = CameraParams { width: 48, height: 40, hfov_deg: 90.0 };
        let (w, h) = (48usize, 40usize);
        let f = 0.5 * w as f64 / (45f64.to_radians()).tan();
        let (mut checked, mut mismatched, mut walls, mut roofs) = (0, 0, 0, 0);
        let mut poses = bench_poses(&map, 6);
        // Also from above the rooftops, looking across them.
        poses.push(Pose::new([120.0, 120.0, 130.0], 0.3));
        poses.push(Pose::new([30.0, 200.0, 60.0], -0.7));
        for pose in &poses {
            let surf = r.surfaces(pose, &cam);
            let fwd = pose.forward();
            let right = [fwd[1], -fwd[0]];
            for py in 0..h {
                for px in 0..w {
                    let u = (px as f64 + 0.5 - 0.5 * w as f64) / f;
                    let v = (0.5 * h as f64 - py as f64 - 0.5) / f;
                    let d3 = [fwd[0] + u * right[0], fwd[1] + u * right[1], v];
                    let hl = (d3[0] * d3[0] + d3[1] * d3[1]).sqrt();
                    let n3 = (hl * hl + v * v).sqrt();
                    let o = pose.position;
                    let hit = r.index().cast_ray(o, d3, 5000.0);
                    let t_ground = if v < 0.0 { -o[2] / (v / n3) } else { f64::INFINITY };
                    // Expected: (kind, building, horizontal distance).
                    let want = match hit {
                        Some(hh) if hh.t < t_ground => {
                            let kind = if hh.normal[2] > 0.5 { 2 } else { 1 };
                            (kind, hh.building, hh.t * hl / n3)
                        }
                        _ if v < 0.0 => (0, usize::MAX, t_ground * hl / n3),
                        _ => (3, usize::MAX, 0.0),
                    };
                    let got = match surf[py * w + px] {
                        Surface::Ground { d } => (0, usize::MAX, d),
                        Surface::Wall { building, d, .. } => (1, building, d),
                        Surface::Roof { building, d } => (2, building, d),
                        Surface::Sky => (3, usize::MAX, 0.0),
                    };
                    checked += 1;
                    if got.0 == 1 {
                        walls += 1;
                    }
                    if got.0 == 2 {
                        roofs += 1;
                    }
                    let same = got.0 == want.0 && got.1 == want.1 && (got.2 - want.2).abs() < 1e-6 * (1.0 + want.2);
                    if !same {
                        mismatched += 1;
                    }
                }
            }
        }
        assert!(walls > checked / 5 && roofs > 50, "walls {walls} roofs {roofs} of {checked}");
        eprintln!("{mismatched} of {checked} pixels differ from cast_ray");
        assert!(mismatched * 1000 <= checked, "{mismatched} of {checked} pixels disagree with cast_ray");
    }

    #[test]
    fn odd_poses_render_without_panicking() {
        let map = small_map();
        let r = Renderer::new(&map);
        let cam = CameraParams { width: 16, height: 12, hfov_deg: 90.0 };
        let b = &map.buildings[0].footprint;
        let inside = [(b[0][0] + b[2][0]) / 2.0, (b[0][1] + b[2][1]) / 2.0];
        let poses = [
            Pose::new([inside[0], inside[1], 5.0], 0.0),    // inside a building
            Pose::new([120.0, 120.0, 400.0], 1.0),          // above everything
            Pose::new([120.0, 120.0, -3.0], 2.0),           // below the ground
            Pose::new([-500.0, -500.0, 20.0], 0.7),         // outside the map
            Pose::new([f64::NAN, 0.0, 10.0], 0.0),          // garbage in
            Pose::new([10.0, 10.0, 10.0], f64::INFINITY),
        ];
        for p in &poses {
            let img = r.render_image(p, &cam);
            assert_eq!((img.width(), img.height()), (16, 12));
        }
        // From high above, the top rows are sky.
        let img = r.render_image(&poses[1], &cam);
        // Pixel (8, 0): focal 8 px, u = 0.5 / 8, v = 5.5 / 8, slope v / |(1, u)|.
        let (u, v) = (0.5 / 8.0, 5.5 / 8.0);
        assert_eq!(img.get_pixel(8, 0).0, r.sky_pixel(v / (1.0f64 + u * u).sqrt()));
        // Zero-sized cameras are clamped to 1x1.
        let tiny = r.render_image(&poses[0], &CameraParams { width: 0, height: 0, hfov_deg: 90.0 });
        assert_eq!((tiny.width(), tiny.height()), (1, 1));
    }

    #[test]
    fn bench_reports_consistent_fields() {
        let map = small_map();
        let cam = CameraParams { width: 32, height: 32, hfov_deg: 90.0 };
        let rep = render_bench(&map, &cam, 3);
        assert_eq!((rep.frames, rep.width, rep.height), (3, 32, 32));
        assert!(rep.fps > 0.0 && rep.seconds >= 0.0);
    }
}
