//! Renders the sample frames committed under `docs/frames/` (an
//! intersection, a landmark, a street canyon) and prints map statistics.
//! Deterministic: rerunning it rewrites byte-identical PNGs.
//!
//! `cargo run --release -p worldfly-sim-client --example render_samples [OUT_DIR]`

use worldfly_sim::citygen::{benchmark_maps, junctions};
use worldfly_sim::pose::Pose;
use worldfly_sim::render::{CameraParams, Renderer};

fn main() -> anyhow::Result<()> {
    let out = std::env::args().nth(1).unwrap_or_else(|| "docs/frames".to_string());
    std::fs::create_dir_all(&out)?;
    let maps = benchmark_maps();
    for m in &maps {
        let js = junctions(&m.streets);
        let four = js.iter().filter(|(_, n)| *n >= 4).count();
        let landmarks: Vec<&str> =
            m.buildings.iter().filter_map(|b| b.landmark.as_ref().map(|l| l.description.as_str())).collect();
        let tall = m.buildings.iter().filter(|b| b.height > 25.0).count();
        println!(
            "{}: {:.0}x{:.0} m, {} street segments, {} junctions ({} with 4 branches, {} T), {} buildings ({} above 25 m), landmarks: {}",
            m.name,
            m.bounds.max[0] - m.bounds.min[0],
            m.bounds.max[1] - m.bounds.min[1],
            m.streets.len(),
            js.len(),
            four,
            js.len() - four,
            m.buildings.len(),
            tall,
            landmarks.join(", ")
        );
    }
    let map = &maps[0];
    let renderer = Renderer::new(map);
    let cam = CameraParams::default();
    let centre = [0.5 * (map.bounds.min[0] + map.bounds.max[0]), 0.5 * (map.bounds.min[1] + map.bounds.max[1])];
    let dist = |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    let js = junctions(&map.streets);

    // 1. An intersection: 28 m before the 4-way junction nearest the centre.
    let Some(&(jp, _)) = js.iter().filter(|(_, n)| *n == 4).min_by(|a, b| dist(a.0, centre).total_cmp(&dist(b.0, centre)))
    else {
        anyhow::bail!("no 4-way junction");
    };
    let Some(seg) = map.streets.iter().find(|s| dist(s.to, jp) < 0.01) else { anyhow::bail!("no street into junction") };
    let (dx, dy) = (jp[0] - seg.from[0], jp[1] - seg.from[1]);
    let l = (dx * dx + dy * dy).sqrt();
    let p = [jp[0] - 28.0 * dx / l, jp[1] - 28.0 * dy / l, 14.0];
    save(&renderer, Pose::new(p, dy.atan2(dx)), &cam, &format!("{out}/intersection.png"))?;

    // 2. A landmark: the red tower, from the nearest street point 80-250 m
    //    away that has a clear line of sight to it.
    let find = |name: &str| {
        map.buildings.iter().position(|b| b.landmark.as_ref().is_some_and(|l| l.description == name))
    };
    let Some(ti) = find("the red tower") else { anyhow::bail!("no red tower") };
    let Some((vp, yaw)) = viewpoint(map, &renderer, ti, 80.0..250.0, &[30.0, 60.0]) else {
        anyhow::bail!("no viewpoint sees the red tower")
    };
    save(&renderer, Pose::new(vp, yaw), &cam, &format!("{out}/landmark.png"))?;

    // 3. A street canyon: mid-block on the longest street segment, looking along it.
    let Some(long) = map.streets.iter().max_by(|a, b| dist(a.from, a.to).total_cmp(&dist(b.from, b.to))) else {
        anyhow::bail!("no streets");
    };
    let (dx, dy) = (long.to[0] - long.from[0], long.to[1] - long.from[1]);
    let p = [long.from[0] + 0.2 * dx, long.from[1] + 0.2 * dy, 12.0];
    save(&renderer, Pose::new(p, dy.atan2(dx)), &cam, &format!("{out}/canyon.png"))?;

    // 4. The glass rotunda, from 40-120 m.
    if let Some(ri) = find("the glass rotunda") {
        if let Some((vp, yaw)) = viewpoint(map, &renderer, ri, 40.0..120.0, &[8.0, 15.0]) {
            save(&renderer, Pose::new(vp, yaw), &cam, &format!("{out}/rotunda.png"))?;
        }
    }
    Ok(())
}

/// The street point (sampled along every segment, 15 m up) nearest to
/// building `bi` within `range` metres from which sight lines to the
/// building's centre at each height in `zs` all reach it; with the yaw that
/// faces it.
fn viewpoint(
    map: &worldfly_sim::city::CityMap,
    r: &Renderer,
    bi: usize,
    range: std::ops::Range<f64>,
    zs: &[f64],
) -> Option<([f64; 3], f64)> {
    let fp = &map.buildings[bi].footprint;
    let n = fp.len() as f64;
    let c = fp.iter().fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
    let mut best: Option<([f64; 3], f64)> = None;
    for s in &map.streets {
        for k in 0..=20 {
            let t = k as f64 / 20.0;
            let p = [s.from[0] + t * (s.to[0] - s.from[0]), s.from[1] + t * (s.to[1] - s.from[1]), 15.0];
            let dd = ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt();
            if !range.contains(&dd) || best.is_some_and(|b| b.1 <= dd) {
                continue;
            }
            let sees = zs.iter().all(|z| {
                let d = [c[0] - p[0], c[1] - p[1], z - p[2]];
                r.index().cast_ray(p, d, 1000.0).is_some_and(|h| h.building == bi)
            });
            if sees {
                best = Some((p, dd));
            }
        }
    }
    best.map(|(p, _)| (p, (c[1] - p[1]).atan2(c[0] - p[0])))
}

fn save(r: &Renderer, pose: Pose, cam: &CameraParams, path: &str) -> anyhow::Result<()> {
    let img = r.render_image(&pose, cam);
    img.save(path)?;
    println!("wrote {path} from {:?}", pose);
    Ok(())
}
