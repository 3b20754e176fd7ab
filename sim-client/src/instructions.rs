//! Instructions from expert routes, in the manner of OpenFly's constructor.
//!
//! 1. Cut the demonstration where the action changes: runs of forward/lateral
//!    moves become "fly" legs, runs of turns become one turn event with a net angle.
//! 2. For each real turn (60 degrees or more), find what the UAV sees there: the
//!    nearest landmark building (colour/shape an instruction can name), the street
//!    it turns onto, and how many intersections it passed on the leg before
//!    (ordinal counting: "at the third intersection").
//! 3. Describe the goal: a nearby landmark, or the street whose end it is near.
//! 4. Join the phrases with varied templates and synonyms into English sentences.
//!
//! Deterministic: every choice draws from the episode's own RNG. The phrases can
//! also be merged by an LLM (see [`crate::llm`]) as the paper does with Qwen3-VL.

use rand::Rng;
use worldfly_proto::action::Primitive;

use crate::city::{Building, CityMap};
use crate::episodes::RouteSketch;
use crate::skeleton::point_segment_distance;

/// One cue extracted from the route, before it becomes words.
#[derive(Debug, Clone, PartialEq)]
pub enum Cue {
    /// Fly along the street for about this many metres, passing this many intersections.
    Fly { metres: f64, junctions_passed: usize },
    /// Turn by the net angle (degrees, positive = left).
    Turn { degrees: i32, at_start: bool, ordinal: Option<usize>, landmark: Option<String>, street: Option<String> },
    /// The goal.
    Goal { landmark: Option<String>, street: Option<String> },
}

fn dist2(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn centroid(b: &Building) -> [f64; 2] {
    let n = b.footprint.len().max(1) as f64;
    let s = b.footprint.iter().fold([0.0, 0.0], |s, p| [s[0] + p[0], s[1] + p[1]]);
    [s[0] / n, s[1] / n]
}

/// The nearest landmark within `radius` of `p`, by its description.
pub fn nearest_landmark(map: &CityMap, p: [f64; 2], radius: f64) -> Option<String> {
    map.buildings
        .iter()
        .filter_map(|b| b.landmark.as_ref().map(|l| (dist2(centroid(b), p), l)))
        .filter(|(d, _)| *d <= radius)
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, l)| l.description.clone())
}

/// The name of the street whose centre-line is nearest to `p`, within `radius`.
pub fn nearest_street(map: &CityMap, p: [f64; 2], radius: f64) -> Option<String> {
    map.streets
        .iter()
        .map(|s| (point_segment_distance(p, s.from, s.to), &s.name))
        .filter(|(d, _)| *d <= radius)
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, n)| n.clone())
}

/// Turns separated by less than this much flying are one manoeuvre: the lattice
/// expert often turns 30 degrees, moves a step, and turns again.
const TURN_MERGE_METRES: f64 = 30.0;
/// Fly legs shorter than this are not worth a phrase.
const MIN_FLY_METRES: f64 = 10.0;

/// A manoeuvre being collected: net angle and where it began.
struct TurnCluster {
    net: i32,
    at: [f64; 2],
    /// Metres flown in the episode when the cluster began.
    flown_before: f64,
    /// Metres flown since the cluster's last turn.
    since_last_turn: f64,
    /// Index of the pose after the cluster's last turn.
    end_pose: usize,
}

/// Extract the route's cues (steps 1-3 above).
pub fn cues(route: &RouteSketch<'_>) -> Vec<Cue> {
    let map = &route.ctx.map;
    let graph = &route.ctx.graph;
    let junctions: Vec<[f64; 2]> = graph.junctions().iter().map(|&n| graph.nodes[n].position).collect();
    let actions = &route.plan.actions;
    let poses = &route.plan.poses;
    let xy = |k: usize| poses.get(k).map_or([route.goal[0], route.goal[1]], |p| [p.position[0], p.position[1]]);
    let start_xy = xy(0);
    let mut out = Vec::new();
    let mut flown = 0.0;
    let mut leg_start = start_xy;
    let mut leg_flown_at_start = 0.0;
    let mut cluster: Option<TurnCluster> = None;

    // Emit the cluster if it is a real turn (else it was a heading correction).
    let flush = |c: TurnCluster, out: &mut Vec<Cue>, leg_start: &mut [f64; 2], leg_flown_at_start: &mut f64| {
        if c.net.abs() < 60 {
            return;
        }
        let fly = c.flown_before - *leg_flown_at_start;
        if fly >= MIN_FLY_METRES {
            out.push(Cue::Fly { metres: fly, junctions_passed: junctions_along(&junctions, *leg_start, c.at, start_xy) });
        }
        let yaw = poses.get(c.end_pose).map_or(0.0, |p| p.yaw);
        let from = xy(c.end_pose);
        let ahead = [from[0] + 25.0 * yaw.cos(), from[1] + 25.0 * yaw.sin()];
        let at_start = c.flown_before < MIN_FLY_METRES;
        let near_junction = junctions.iter().any(|j| dist2(*j, c.at) < 18.0);
        let passed = junctions_along(&junctions, *leg_start, c.at, start_xy);
        out.push(Cue::Turn {
            degrees: c.net,
            at_start,
            ordinal: (near_junction && !at_start).then_some(passed + 1),
            landmark: nearest_landmark(map, c.at, 70.0),
            street: nearest_street(map, ahead, 12.0),
        });
        *leg_start = c.at;
        *leg_flown_at_start = c.flown_before;
    };

    for (k, &a) in actions.iter().enumerate() {
        match a {
            Primitive::Stop => break,
            Primitive::TurnLeft30 | Primitive::TurnRight30 => {
                let d = if a == Primitive::TurnLeft30 { 30 } else { -30 };
                match cluster.as_mut() {
                    Some(c) if c.since_last_turn < TURN_MERGE_METRES => {
                        c.net += d;
                        c.since_last_turn = 0.0;
                        c.end_pose = k + 1;
                    }
                    _ => {
                        if let Some(c) = cluster.take() {
                            flush(c, &mut out, &mut leg_start, &mut leg_flown_at_start);
                        }
                        cluster = Some(TurnCluster { net: d, at: xy(k), flown_before: flown, since_last_turn: 0.0, end_pose: k + 1 });
                    }
                }
            }
            _ => {
                let step = dist2(xy(k), xy(k + 1));
                flown += step;
                if let Some(c) = cluster.as_mut() {
                    c.since_last_turn += step;
                }
            }
        }
    }
    if let Some(c) = cluster.take() {
        flush(c, &mut out, &mut leg_start, &mut leg_flown_at_start);
    }
    let goal_xy = [route.goal[0], route.goal[1]];
    let last_fly = flown - leg_flown_at_start;
    if last_fly >= MIN_FLY_METRES {
        out.push(Cue::Fly { metres: last_fly, junctions_passed: junctions_along(&junctions, leg_start, goal_xy, start_xy) });
    }
    // The goal's street: the one under the route's last graph edge (the nearest
    // centre-line to the goal itself may be the cross street at the end).
    let probe = match route.nodes.len() {
        n if n >= 2 => {
            let (a, b) = (graph.nodes[route.nodes[n - 2]].position, graph.nodes[route.nodes[n - 1]].position);
            [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0]
        }
        _ => goal_xy,
    };
    out.push(Cue::Goal { landmark: nearest_landmark(map, goal_xy, 50.0), street: nearest_street(map, probe, 15.0) });
    out
}

/// Junctions strictly between `from` and `to` along the straight leg (within
/// 12 m of it, not at either end, and not the start intersection).
fn junctions_along(junctions: &[[f64; 2]], from: [f64; 2], to: [f64; 2], start: [f64; 2]) -> usize {
    junctions
        .iter()
        .filter(|j| point_segment_distance(**j, from, to) < 12.0 && dist2(**j, from) > 15.0 && dist2(**j, to) > 15.0 && dist2(**j, start) > 15.0)
        .count()
}

const ORDINALS: [&str; 10] = ["first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth", "tenth"];

fn pick<'a, R: Rng>(rng: &mut R, options: &[&'a str]) -> &'a str {
    options[rng.random_range(0..options.len())]
}

fn direction_word(degrees: i32) -> &'static str {
    if degrees > 0 {
        "left"
    } else {
        "right"
    }
}

fn round_metres(m: f64) -> i64 {
    ((m / 5.0).round() * 5.0).max(5.0) as i64
}

/// One phrase per cue (no capitalisation, no final punctuation).
pub fn phrases<R: Rng>(cues: &[Cue], rng: &mut R) -> Vec<String> {
    let mut out = Vec::new();
    for cue in cues {
        let s = match cue {
            Cue::Fly { metres, junctions_passed } => {
                let verb = pick(rng, &["fly straight ahead", "go straight", "continue forward", "keep flying along the street", "proceed down the street", "head straight on"]);
                let m = round_metres(*metres);
                match junctions_passed {
                    0 => match rng.random_range(0..3) {
                        0 => format!("{verb} for about {m} meters"),
                        1 => format!("{verb} roughly {m} meters"),
                        _ => verb.to_string(),
                    },
                    1 => format!("{verb} through the next intersection"),
                    n => format!("{verb} past {n} intersections"),
                }
            }
            Cue::Turn { degrees, at_start, ordinal, landmark, street } => {
                let dir = direction_word(*degrees);
                let mut s = if degrees.abs() >= 150 {
                    pick(rng, &["turn around", "make a U-turn", "turn back"]).to_string()
                } else {
                    match rng.random_range(0..4) {
                        0 => format!("turn {dir}"),
                        1 => format!("make a {dir} turn"),
                        2 => format!("take a {dir}"),
                        _ => format!("swing {dir}"),
                    }
                };
                if *at_start {
                    s.push_str(pick(rng, &[" at this intersection", " right away", " at the crossing where you start"]));
                } else if let Some(k) = ordinal {
                    if *k == 1 {
                        s.push_str(pick(rng, &[" at the next intersection", " at the first intersection", " at the first crossing"]));
                    } else {
                        let word = ORDINALS.get(k - 1).copied().unwrap_or("next");
                        s.push_str(&format!(" at the {word} {}", pick(rng, &["intersection", "crossing", "junction"])));
                    }
                }
                if let Some(l) = landmark {
                    s.push_str(&format!(" {} {l}", pick(rng, &["by", "near", "next to", "close to"])));
                }
                if let Some(st) = street {
                    s.push_str(&format!(" {} {st}", pick(rng, &["onto", "into"])));
                }
                s
            }
            Cue::Goal { landmark, street } => {
                let stop = pick(rng, &["stop", "hover and stop", "come to a stop", "halt"]);
                match (landmark, street) {
                    (Some(l), _) if rng.random_bool(0.7) => format!("{stop} {} {l}", pick(rng, &["near", "in front of", "close to", "beside"])),
                    (_, Some(st)) => format!("{stop} {} {st}", pick(rng, &["near the end of", "at the far end of", "towards the end of"])),
                    (Some(l), None) => format!("{stop} near {l}"),
                    (None, None) => format!("{stop} {}", pick(rng, &["near the end of the street", "before the street ends", "at the end of the block"])),
                }
            }
        };
        out.push(s);
    }
    out
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

/// Join phrases into sentences: two phrases per sentence at most, varied connectives.
pub fn join<R: Rng>(phrases: &[String], rng: &mut R) -> String {
    let mut sentences: Vec<String> = Vec::new();
    let mut k = 0;
    while k < phrases.len() {
        let first = &phrases[k];
        let lead = if k == 0 { "" } else { pick(rng, &["", "then ", "after that, ", "next, ", "now "]) };
        if k + 1 < phrases.len() && rng.random_bool(0.6) {
            let conj = pick(rng, &[", then ", " and ", ", and then ", " before you "]);
            let second = &phrases[k + 1];
            sentences.push(capitalise(&format!("{lead}{first}{conj}{second}.")));
            k += 2;
        } else {
            sentences.push(capitalise(&format!("{lead}{first}.")));
            k += 1;
        }
    }
    sentences.join(" ")
}

/// The template instruction for a route, and the phrases it was joined from
/// (kept so an LLM can merge them later).
pub fn generate<R: Rng>(route: &RouteSketch<'_>, rng: &mut R) -> (String, Vec<String>) {
    let cs = cues(route);
    let ps = phrases(&cs, rng);
    (join(&ps, rng), ps)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn example() -> Vec<Cue> {
        vec![
            Cue::Turn { degrees: 90, at_start: true, ordinal: None, landmark: None, street: Some("Oak Street".into()) },
            Cue::Fly { metres: 92.0, junctions_passed: 2 },
            Cue::Turn { degrees: -90, at_start: false, ordinal: Some(3), landmark: Some("the red tower".into()), street: None },
            Cue::Fly { metres: 40.0, junctions_passed: 0 },
            Cue::Goal { landmark: None, street: Some("Market Avenue".into()) },
        ]
    }

    #[test]
    fn phrases_name_turns_ordinals_landmarks_and_goal() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let ps = phrases(&example(), &mut rng);
        assert_eq!(ps.len(), 5);
        assert!(ps[0].contains("left") && ps[0].contains("Oak Street"), "{}", ps[0]);
        assert!(ps[1].contains("past 2 intersections"), "{}", ps[1]);
        assert!(ps[2].contains("right") && ps[2].contains("third") && ps[2].contains("the red tower"), "{}", ps[2]);
        assert!(ps[4].contains("Market Avenue"), "{}", ps[4]);
    }

    #[test]
    fn deterministic_and_varied() {
        let text = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let ps = phrases(&example(), &mut rng);
            join(&ps, &mut rng)
        };
        assert_eq!(text(7), text(7));
        let distinct: std::collections::HashSet<String> = (0..20).map(text).collect();
        assert!(distinct.len() >= 10, "{distinct:?}");
        let t = text(3);
        assert!(t.ends_with('.') && t.chars().next().unwrap().is_uppercase(), "{t}");
    }
}
