//! Episodes on a house: start and goal in different rooms, the shortest path between
//! them as reference waypoints, a templated instruction, and CWP-style candidate waypoints.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::house::House;
use super::navmap::{polyline_length, NavMap};
use crate::geometry::{forward_of, heading_of, wrap_angle};

/// Limits of an episode's reference path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeParams {
    pub max_steps: u32,
    pub min_spacing: f64,
    pub max_spacing: f64,
}

impl Default for EpisodeParams {
    fn default() -> Self {
        EpisodeParams { max_steps: 10, min_spacing: 0.25, max_spacing: 3.0 }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Floor positions (y = 0) of the reference path; the agent stands on waypoint k at step k.
    pub waypoints: Vec<[f64; 3]>,
    /// Agent heading at each step: the start heading, then the direction it walked in.
    pub headings: Vec<f64>,
    pub geodesic_distance: f64,
    pub instruction: String,
    /// Rooms the path passes, in order.
    pub rooms: Vec<usize>,
}

/// A candidate waypoint as the CWP predictor reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Clockwise angle from the agent heading, in [0, 2π): the sense of the panorama views.
    pub angle: f64,
    pub distance: f64,
    pub position: [f64; 3],
}

/// Samples an episode with the given seed; `None` if no valid one was found in the tries.
pub fn sample_episode(house: &House, seed: u64, params: &EpisodeParams) -> Option<Episode> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cells = house.nav.navigable_cells();
    if cells.is_empty() {
        return None;
    }
    for _ in 0..500 {
        let a = cells[rng.random_range(0..cells.len())];
        let b = cells[rng.random_range(0..cells.len())];
        let (ra, rb) = (house.nav.room(a.0, a.1), house.nav.room(b.0, b.1));
        if ra.is_none() || rb.is_none() || ra == rb {
            continue;
        }
        let start = house.nav.centre(a.0, a.1);
        let goal = house.nav.centre(b.0, b.1);
        let Some(path) = house.nav.shortest_path(start, goal) else {
            continue;
        };
        let length = polyline_length(&path);
        let Some(points) = resample(&path, params) else {
            continue;
        };
        let rooms = rooms_along(house, &path);
        if rooms.len() < 2 {
            continue;
        }
        let start_heading = wrap_angle(rng.random_range(0.0..std::f64::consts::TAU));
        let waypoints: Vec<[f64; 3]> = points.iter().map(|&(x, z)| [x, 0.0, z]).collect();
        let headings = step_headings(start_heading, &waypoints);
        let instruction = describe(house, &path, &mut rng);
        return Some(Episode { waypoints, headings, geodesic_distance: length, instruction, rooms });
    }
    None
}

/// Agent heading at each step: the start heading, then the direction of the last move
/// (the agent arrives at a waypoint facing the way it walked).
pub fn step_headings(start_heading: f64, waypoints: &[[f64; 3]]) -> Vec<f64> {
    let mut headings = vec![wrap_angle(start_heading)];
    for w in waypoints.windows(2) {
        headings.push(heading_of(w[1][0] - w[0][0], w[1][2] - w[0][2]));
    }
    headings
}

/// Splits each polyline segment into equal pieces no longer than a spacing, choosing the
/// smallest spacing in [2 m, max] that fits `max_steps` waypoints; rejects paths that
/// cannot fit or that have a piece shorter than the minimum spacing.
fn resample(path: &[(f64, f64)], params: &EpisodeParams) -> Option<Vec<(f64, f64)>> {
    let mut spacing = params.max_spacing.min(2.0);
    loop {
        let pts = sample_polyline(path, spacing);
        if pts.len() <= params.max_steps as usize {
            let ok = pts.windows(2).all(|w| {
                let d = ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt();
                d >= params.min_spacing - 1e-9 && d <= params.max_spacing + 1e-9
            });
            return ok.then_some(pts);
        }
        if spacing >= params.max_spacing {
            return None;
        }
        spacing = (spacing + 0.25).min(params.max_spacing);
    }
}

fn rooms_along(house: &House, path: &[(f64, f64)]) -> Vec<usize> {
    let mut rooms: Vec<usize> = Vec::new();
    for (x, z) in sample_polyline(path, 0.05) {
        if let Some(r) = house.room_at(x, z) {
            if rooms.last() != Some(&r) {
                rooms.push(r);
            }
        }
    }
    rooms
}

fn sample_polyline(path: &[(f64, f64)], step: f64) -> Vec<(f64, f64)> {
    let mut out = vec![path[0]];
    for w in path.windows(2) {
        let len = ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt();
        let n = (len / step).ceil().max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            out.push((w[0].0 + t * (w[1].0 - w[0].0), w[0].1 + t * (w[1].1 - w[0].1)));
        }
    }
    out
}

/// A templated instruction from what the path passes: furniture close to it, doorways
/// (with their side relative to the walking direction), the rooms entered, and the
/// furniture next to the goal.
fn describe(house: &House, path: &[(f64, f64)], rng: &mut ChaCha8Rng) -> String {
    let samples = sample_polyline(path, 0.05);
    let goal = *samples.last().unwrap();
    let stop_at = house
        .furniture
        .iter()
        .enumerate()
        .map(|(k, f)| (k, f.footprint.distance(goal.0, goal.1)))
        .filter(|&(_, d)| d < 1.5)
        .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
        .map(|(k, _)| k);

    // Events in walking order: (sample index, phrase).
    let mut events: Vec<(usize, String)> = Vec::new();
    for (k, f) in house.furniture.iter().enumerate() {
        if Some(k) == stop_at {
            continue;
        }
        let (idx, d) = samples
            .iter()
            .enumerate()
            .map(|(i, &(x, z))| (i, f.footprint.distance(x, z)))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
            .unwrap();
        if d < 0.8 && idx > 0 && idx + 1 < samples.len() {
            let verb = ["walk past", "pass", "go past"][rng.random_range(0..3)];
            events.push((idx, format!("{verb} the {} {}", f.colour, f.kind.name())));
        }
    }
    let mut prev_room = house.room_at(samples[0].0, samples[0].1);
    for i in 1..samples.len() {
        let room = house.room_at(samples[i].0, samples[i].1);
        if room.is_some() && room != prev_room && prev_room.is_some() {
            // Side of the doorway: compare the heading through it with the heading ~1 m before.
            let back = i.saturating_sub(20);
            let fwd = (i + 6).min(samples.len() - 1);
            let h_before = heading_of(samples[i].0 - samples[back].0, samples[i].1 - samples[back].1);
            let h_through = heading_of(samples[fwd].0 - samples[i].0, samples[fwd].1 - samples[i].1);
            let mut turn = h_through - h_before;
            if turn > std::f64::consts::PI {
                turn -= std::f64::consts::TAU;
            } else if turn < -std::f64::consts::PI {
                turn += std::f64::consts::TAU;
            }
            let side = if turn > 0.6 {
                "on your left"
            } else if turn < -0.6 {
                "on your right"
            } else {
                "ahead"
            };
            let name = &house.rooms[room.unwrap()].name;
            events.push((i, format!("go through the doorway {side} into the {name}")));
        }
        if room.is_some() {
            prev_room = room;
        }
    }
    events.sort_by_key(|e| e.0);
    let mut phrases: Vec<String> = events.into_iter().map(|e| e.1).collect();
    let goal_room = house.room_at(goal.0, goal.1).map(|r| house.rooms[r].name.clone());
    phrases.push(match (stop_at, goal_room) {
        (Some(k), _) => {
            let f = &house.furniture[k];
            format!("stop next to the {} {}", f.colour, f.kind.name())
        }
        (None, Some(room)) => format!("stop in the {room}"),
        (None, None) => "stop there".to_string(),
    });
    let mut text = String::new();
    for (k, p) in phrases.iter().enumerate() {
        if k > 0 {
            text.push_str(if k + 1 == phrases.len() { " and " } else { ", then " });
        }
        text.push_str(p);
    }
    let mut chars = text.chars();
    let first = chars.next().map(|c| c.to_ascii_uppercase()).unwrap_or('S');
    format!("{first}{}.", chars.as_str())
}

/// Up to 5 navigable directions around `position`, the way the CWP waypoint predictor
/// reports them: 120 headings (3° bins) are scored by how far one can walk straight,
/// then non-maximum suppression keeps the longest ones at least 45° apart. Each candidate
/// sits at min(free distance, max) metres, and only those at ≥ min metres are kept.
pub fn candidates(nav: &NavMap, position: [f64; 3], heading: f64, min: f64, max: f64) -> Vec<Candidate> {
    const BINS: usize = 120;
    const MAX_CANDIDATES: usize = 5;
    let sep = 45f64.to_radians();
    let p = (position[0], position[2]);
    let free: Vec<(f64, f64)> = (0..BINS)
        .map(|b| {
            // Bin b looks b·3° clockwise of the heading.
            let angle = b as f64 * std::f64::consts::TAU / BINS as f64;
            let dir = forward_of(heading - angle);
            (angle, nav.free_distance(p, dir, max))
        })
        .collect();
    let mut order: Vec<usize> = (0..BINS).collect();
    order.sort_by(|&a, &b| free[b].1.total_cmp(&free[a].1).then(a.cmp(&b)));
    let mut chosen: Vec<Candidate> = Vec::new();
    for b in order {
        let (angle, d) = free[b];
        if d < min || chosen.len() >= MAX_CANDIDATES {
            continue;
        }
        let close = chosen.iter().any(|c| {
            let diff = (c.angle - angle).rem_euclid(std::f64::consts::TAU);
            diff.min(std::f64::consts::TAU - diff) < sep
        });
        if close {
            continue;
        }
        let (fx, fz) = forward_of(heading - angle);
        chosen.push(Candidate { angle, distance: d, position: [p.0 + d * fx, position[1], p.1 + d * fz] });
    }
    chosen.sort_by(|a, b| a.angle.total_cmp(&b.angle));
    chosen
}
