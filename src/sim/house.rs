//! Procedural indoor houses: a rectangular footprint split into rooms (binary space
//! partition), doorways chosen so every room is reachable, textured walls, floors and
//! ceilings, and furniture.

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::navmap::NavMap;
use super::scene::{Object, Scene, Shape};
use super::texture::{Material, Pattern};

/// Knobs of the generator (the pipeline TOML's `[simulator]` table feeds these).
#[derive(Debug, Clone, PartialEq)]
pub struct HouseParams {
    pub rooms_min: u32,
    pub rooms_max: u32,
    pub furniture_min: u32,
    pub furniture_max: u32,
    /// Nav-map cell size in metres.
    pub nav_cell: f64,
    /// Clearance the agent keeps from walls and furniture.
    pub agent_radius: f64,
}

impl Default for HouseParams {
    fn default() -> Self {
        HouseParams {
            rooms_min: 3,
            rooms_max: 5,
            furniture_min: 2,
            furniture_max: 4,
            nav_cell: 0.1,
            agent_radius: 0.18,
        }
    }
}

/// An axis-aligned rectangle in the floor plane (world x and z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub x0: f64,
    pub z0: f64,
    pub x1: f64,
    pub z1: f64,
}

impl Rect {
    pub fn width(&self) -> f64 {
        self.x1 - self.x0
    }
    pub fn depth(&self) -> f64 {
        self.z1 - self.z0
    }
    pub fn area(&self) -> f64 {
        self.width() * self.depth()
    }
    pub fn contains(&self, x: f64, z: f64) -> bool {
        x >= self.x0 && x <= self.x1 && z >= self.z0 && z <= self.z1
    }
    pub fn expand(&self, m: f64) -> Rect {
        Rect { x0: self.x0 - m, z0: self.z0 - m, x1: self.x1 + m, z1: self.z1 + m }
    }
    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.z0 < o.z1 && o.z0 < self.z1
    }
    /// Euclidean distance from a point to the rectangle (0 inside).
    pub fn distance(&self, x: f64, z: f64) -> f64 {
        let dx = (self.x0 - x).max(0.0).max(x - self.x1);
        let dz = (self.z0 - z).max(0.0).max(z - self.z1);
        (dx * dx + dz * dz).sqrt()
    }
    pub fn centre(&self) -> (f64, f64) {
        (0.5 * (self.x0 + self.x1), 0.5 * (self.z0 + self.z1))
    }
}

#[derive(Debug, Clone)]
pub struct Room {
    pub rect: Rect,
    pub name: String,
    pub wall: Material,
    pub floor: Material,
    pub ceiling: Material,
}

/// A doorway in a wall between two rooms.
#[derive(Debug, Clone, Copy)]
pub struct Door {
    /// The gap in the floor plane (the wall's thickness by the door's width).
    pub gap: Rect,
    pub rooms: (usize, usize),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FurnitureKind {
    Cabinet,
    Barrel,
    Table,
    Shelf,
}

impl FurnitureKind {
    pub fn name(&self) -> &'static str {
        match self {
            FurnitureKind::Cabinet => "cabinet",
            FurnitureKind::Barrel => "barrel",
            FurnitureKind::Table => "table",
            FurnitureKind::Shelf => "shelf",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Furniture {
    pub kind: FurnitureKind,
    pub colour: &'static str,
    pub room: usize,
    pub footprint: Rect,
    pub height: f64,
}

/// A generated house: its plan, its renderable scene and its navigable floor map.
#[derive(Debug, Clone)]
pub struct House {
    pub seed: u64,
    pub footprint: Rect,
    pub ceiling_height: f64,
    pub rooms: Vec<Room>,
    pub doors: Vec<Door>,
    pub furniture: Vec<Furniture>,
    pub scene: Scene,
    pub nav: NavMap,
}

const PALETTE: [(&str, [f64; 3]); 12] = [
    ("red", [0.78, 0.16, 0.14]),
    ("green", [0.2, 0.6, 0.25]),
    ("blue", [0.18, 0.32, 0.75]),
    ("yellow", [0.92, 0.8, 0.2]),
    ("orange", [0.93, 0.5, 0.12]),
    ("purple", [0.5, 0.25, 0.62]),
    ("white", [0.92, 0.92, 0.9]),
    ("black", [0.1, 0.1, 0.11]),
    ("brown", [0.45, 0.29, 0.16]),
    ("grey", [0.5, 0.5, 0.52]),
    ("teal", [0.12, 0.55, 0.55]),
    ("pink", [0.92, 0.55, 0.68]),
];

const ROOM_NAMES: [&str; 8] =
    ["living room", "kitchen", "bedroom", "office", "bathroom", "dining room", "hallway", "study"];

const WALL_THICKNESS: f64 = 0.1;
const DOOR_WIDTH: f64 = 1.0;
const DOOR_HEIGHT: f64 = 2.1;

/// A straight wall line: `x = c` for z in [a0, a1] when `along_z`, else `z = c` for x in [a0, a1].
#[derive(Debug, Clone, Copy)]
struct WallLine {
    along_z: bool,
    c: f64,
    a0: f64,
    a1: f64,
}

/// A stretch of a wall line with the same room on each side (None outside the house).
#[derive(Debug, Clone, Copy)]
struct WallRun {
    line: WallLine,
    a0: f64,
    a1: f64,
    neg: Option<usize>,
    pos: Option<usize>,
}

impl House {
    /// Generates the house for `seed`. Generation retries internally (with seeds derived
    /// from `seed`) until every room is reachable on the nav map, so it always succeeds.
    pub fn generate(seed: u64, params: &HouseParams) -> House {
        for attempt in 0u64.. {
            let sub = seed ^ attempt.wrapping_mul(0xA076_1D64_78BD_642F);
            if let Some(h) = try_generate(seed, sub, params) {
                return h;
            }
        }
        unreachable!("the attempt loop only ends by returning")
    }

    /// Index of the room containing floor point (x, z).
    pub fn room_at(&self, x: f64, z: f64) -> Option<usize> {
        room_index(&self.rooms, x, z)
    }
}

fn room_index(rooms: &[Room], x: f64, z: f64) -> Option<usize> {
    rooms.iter().position(|r| r.rect.contains(x, z))
}

fn pick_colour(rng: &mut ChaCha8Rng) -> (&'static str, [f64; 3]) {
    PALETTE[rng.random_range(0..PALETTE.len())]
}

fn tint(c: [f64; 3], k: f64) -> [f64; 3] {
    [(c[0] * k).min(1.0), (c[1] * k).min(1.0), (c[2] * k).min(1.0)]
}

fn pastel(rng: &mut ChaCha8Rng) -> [f64; 3] {
    let base = pick_colour(rng).1;
    let w = rng.random_range(0.45..0.7);
    [base[0] * (1.0 - w) + w, base[1] * (1.0 - w) + w, base[2] * (1.0 - w) + w]
}

fn room_materials(rng: &mut ChaCha8Rng) -> (Material, Material, Material) {
    let wall_pattern = [Pattern::Stripes, Pattern::Noise, Pattern::Stripes, Pattern::Checks][rng.random_range(0..4)];
    let wall_colour = pastel(rng);
    let wall = Material {
        pattern: wall_pattern,
        primary: wall_colour,
        secondary: tint(wall_colour, rng.random_range(0.7..0.85)),
        period: rng.random_range(0.12..0.4),
        seed: rng.random(),
    };
    let floor_pattern = [Pattern::Wood, Pattern::Checks, Pattern::Noise][rng.random_range(0..3)];
    let floor_colour = match floor_pattern {
        Pattern::Wood => [rng.random_range(0.5..0.7), rng.random_range(0.33..0.45), rng.random_range(0.18..0.26)],
        _ => pastel(rng),
    };
    let floor = Material {
        pattern: floor_pattern,
        primary: floor_colour,
        secondary: tint(floor_colour, rng.random_range(0.45..0.7)),
        period: match floor_pattern {
            Pattern::Checks => rng.random_range(0.3..0.6),
            _ => rng.random_range(0.15..0.35),
        },
        seed: rng.random(),
    };
    let ceiling_colour = [0.93, 0.93, 0.9];
    let ceiling = Material {
        pattern: Pattern::Noise,
        primary: ceiling_colour,
        secondary: tint(ceiling_colour, 0.85),
        period: 0.5,
        seed: rng.random(),
    };
    (wall, floor, ceiling)
}

fn try_generate(seed: u64, sub: u64, params: &HouseParams) -> Option<House> {
    let mut rng = ChaCha8Rng::seed_from_u64(sub);
    let footprint =
        Rect { x0: 0.0, z0: 0.0, x1: snap(rng.random_range(8.0..13.0)), z1: snap(rng.random_range(6.0..10.0)) };
    // Centre the house on the world origin, as Habitat scenes roughly are.
    let (cx, cz) = (snap(footprint.width() / 2.0), snap(footprint.depth() / 2.0));
    let footprint = Rect { x0: -cx, z0: -cz, x1: footprint.x1 - cx, z1: footprint.z1 - cz };
    let ceiling_height = snap(rng.random_range(2.6..2.9));
    let n_rooms = rng.random_range(params.rooms_min..=params.rooms_max.max(params.rooms_min)) as usize;

    // Binary space partition: split the largest splittable rectangle until n rooms.
    let min_side = 2.4;
    let mut rects = vec![footprint];
    let mut lines = vec![
        WallLine { along_z: false, c: footprint.z0, a0: footprint.x0, a1: footprint.x1 },
        WallLine { along_z: false, c: footprint.z1, a0: footprint.x0, a1: footprint.x1 },
        WallLine { along_z: true, c: footprint.x0, a0: footprint.z0, a1: footprint.z1 },
        WallLine { along_z: true, c: footprint.x1, a0: footprint.z0, a1: footprint.z1 },
    ];
    while rects.len() < n_rooms {
        let mut order: Vec<usize> = (0..rects.len()).collect();
        order.sort_by(|&a, &b| rects[b].area().total_cmp(&rects[a].area()).then(a.cmp(&b)));
        let Some(&i) = order.iter().find(|&&i| rects[i].width().max(rects[i].depth()) >= 2.0 * min_side) else {
            break;
        };
        let r = rects[i];
        let split_x = r.width() >= r.depth();
        let len = if split_x { r.width() } else { r.depth() };
        let lo = min_side / len;
        let frac = rng.random_range(lo.max(0.35)..(1.0 - lo).min(0.65).max(lo.max(0.35) + 1e-6));
        if split_x {
            let c = snap(r.x0 + frac * len);
            rects[i] = Rect { x1: c, ..r };
            rects.push(Rect { x0: c, ..r });
            lines.push(WallLine { along_z: true, c, a0: r.z0, a1: r.z1 });
        } else {
            let c = snap(r.z0 + frac * len);
            rects[i] = Rect { z1: c, ..r };
            rects.push(Rect { z0: c, ..r });
            lines.push(WallLine { along_z: false, c, a0: r.x0, a1: r.x1 });
        }
    }

    let mut names: Vec<&str> = ROOM_NAMES[1..].to_vec();
    names.shuffle(&mut rng);
    let largest = (0..rects.len()).max_by(|&a, &b| rects[a].area().total_cmp(&rects[b].area()).then(b.cmp(&a)))?;
    let mut rooms = Vec::new();
    for (k, rect) in rects.iter().enumerate() {
        let name = if k == largest { ROOM_NAMES[0] } else { names.pop().unwrap_or("storage room") };
        let (wall, floor, ceiling) = room_materials(&mut rng);
        rooms.push(Room { rect: *rect, name: name.to_string(), wall, floor, ceiling });
    }

    let runs = wall_runs(&lines, &rooms);

    // Doors: a random spanning tree over the rooms, then maybe one extra for a loop.
    let mut candidates: Vec<usize> = (0..runs.len())
        .filter(|&k| runs[k].neg.is_some() && runs[k].pos.is_some() && runs[k].a1 - runs[k].a0 >= DOOR_WIDTH + 0.6)
        .collect();
    candidates.shuffle(&mut rng);
    let mut parent: Vec<usize> = (0..rooms.len()).collect();
    fn find(p: &mut [usize], i: usize) -> usize {
        let mut i = i;
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    let mut doors: Vec<(usize, f64)> = Vec::new(); // (run, door centre along the run)
    let mut spare = Vec::new();
    for &k in &candidates {
        let (a, b) = (runs[k].neg.unwrap(), runs[k].pos.unwrap());
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        let centre = rng.random_range(runs[k].a0 + 0.3 + DOOR_WIDTH / 2.0..=runs[k].a1 - 0.3 - DOOR_WIDTH / 2.0);
        if ra != rb {
            parent[ra] = rb;
            doors.push((k, snap(centre)));
        } else {
            spare.push((k, snap(centre)));
        }
    }
    let root = find(&mut parent, 0);
    if (0..rooms.len()).any(|i| find(&mut parent, i) != root) {
        return None;
    }
    if !spare.is_empty() && rng.random_bool(0.3) {
        doors.push(spare[0]);
    }

    let mut objects = Vec::new();
    let mut obstacles: Vec<Rect> = Vec::new();
    for room in &rooms {
        let r = room.rect;
        objects.push(Object {
            shape: Shape::Box { min: [r.x0, -0.05, r.z0], max: [r.x1, 0.0, r.z1] },
            material: room.floor,
        });
        objects.push(Object {
            shape: Shape::Box { min: [r.x0, ceiling_height, r.z0], max: [r.x1, ceiling_height + 0.05, r.z1] },
            material: room.ceiling,
        });
    }
    let mut door_list = Vec::new();
    for (k, run) in runs.iter().enumerate() {
        let gaps: Vec<(f64, f64)> =
            doors.iter().filter(|(r, _)| *r == k).map(|&(_, c)| (c - DOOR_WIDTH / 2.0, c + DOOR_WIDTH / 2.0)).collect();
        for &(g0, g1) in &gaps {
            let gap = plan_rect(run.line, g0, g1, -WALL_THICKNESS / 2.0, WALL_THICKNESS / 2.0);
            door_list.push(Door { gap, rooms: (run.neg.unwrap(), run.pos.unwrap()) });
        }
        // Solid pieces between the gaps, and lintels above the gaps.
        let mut pieces = Vec::new();
        let mut start = run.a0;
        let mut sorted = gaps.clone();
        sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
        for &(g0, g1) in &sorted {
            pieces.push((start, g0, 0.0, ceiling_height));
            pieces.push((g0, g1, DOOR_HEIGHT, ceiling_height));
            start = g1;
        }
        pieces.push((start, run.a1, 0.0, ceiling_height));
        for (a0, a1, y0, y1) in pieces {
            if a1 - a0 < 1e-6 {
                continue;
            }
            // Each side of a wall carries the texture of the room it faces.
            for (side, room) in [(-1.0, run.neg), (1.0, run.pos)] {
                let Some(room) = room.or(run.neg).or(run.pos) else {
                    continue;
                };
                let (t0, t1) = if side < 0.0 { (-WALL_THICKNESS / 2.0, 0.0) } else { (0.0, WALL_THICKNESS / 2.0) };
                let pr = plan_rect(run.line, a0, a1, t0, t1);
                objects.push(Object {
                    shape: Shape::Box { min: [pr.x0, y0, pr.z0], max: [pr.x1, y1, pr.z1] },
                    material: rooms[room].wall,
                });
                if y0 == 0.0 {
                    obstacles.push(pr);
                }
            }
        }
    }

    let mut furniture = Vec::new();
    for (ri, room) in rooms.iter().enumerate() {
        let count = rng.random_range(params.furniture_min..=params.furniture_max.max(params.furniture_min));
        for _ in 0..count {
            for _try in 0..40 {
                if let Some((f, objs)) = propose_furniture(&mut rng, ri, room, &door_list, &furniture) {
                    obstacles.push(f.footprint);
                    objects.extend(objs);
                    furniture.push(f);
                    break;
                }
            }
        }
    }

    let nav = NavMap::build(&footprint, &rooms_rects(&rooms), &obstacles, params.nav_cell, params.agent_radius);
    // Every room must be reachable; otherwise furniture cut the plan apart.
    let reachable_rooms: std::collections::BTreeSet<usize> =
        nav.cells().filter(|&(i, j)| nav.navigable(i, j)).filter_map(|(i, j)| nav.room(i, j)).collect();
    if reachable_rooms.len() != rooms.len() {
        return None;
    }

    let light = normalise([0.45, 0.75, 0.3]);
    Some(House {
        seed,
        footprint,
        ceiling_height,
        rooms,
        doors: door_list,
        furniture,
        scene: Scene::new(objects, light, 0.4),
        nav,
    })
}

fn rooms_rects(rooms: &[Room]) -> Vec<Rect> {
    rooms.iter().map(|r| r.rect).collect()
}

fn normalise(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

/// Metres snapped to 0.05 so plans stay on a clean grid.
fn snap(v: f64) -> f64 {
    (v * 20.0).round() / 20.0
}

/// The floor-plan rectangle of a wall stretch [a0, a1] between offsets [t0, t1] across it.
fn plan_rect(line: WallLine, a0: f64, a1: f64, t0: f64, t1: f64) -> Rect {
    if line.along_z {
        Rect { x0: line.c + t0, x1: line.c + t1, z0: a0, z1: a1 }
    } else {
        Rect { x0: a0, x1: a1, z0: line.c + t0, z1: line.c + t1 }
    }
}

/// Splits every wall line into runs with the same room on each side.
fn wall_runs(lines: &[WallLine], rooms: &[Room]) -> Vec<WallRun> {
    let step = 0.05;
    let probe = 0.06;
    let mut runs = Vec::new();
    for &line in lines {
        let n = ((line.a1 - line.a0) / step).round() as usize;
        let side_rooms = |k: usize| {
            let a = line.a0 + (k as f64 + 0.5) * step;
            let (neg, pos) = if line.along_z {
                (room_index(rooms, line.c - probe, a), room_index(rooms, line.c + probe, a))
            } else {
                (room_index(rooms, a, line.c - probe), room_index(rooms, a, line.c + probe))
            };
            (neg, pos)
        };
        let mut k0 = 0;
        while k0 < n {
            let key = side_rooms(k0);
            let mut k1 = k0 + 1;
            while k1 < n && side_rooms(k1) == key {
                k1 += 1;
            }
            // A run with the same room on both sides is the inside of a room: a split line
            // that was later subdivided away does not exist there.
            if key.0 != key.1 {
                runs.push(WallRun {
                    line,
                    a0: line.a0 + k0 as f64 * step,
                    a1: line.a0 + k1 as f64 * step,
                    neg: key.0,
                    pos: key.1,
                });
            }
            k0 = k1;
        }
    }
    runs
}

fn propose_furniture(
    rng: &mut ChaCha8Rng,
    room_index: usize,
    room: &Room,
    doors: &[Door],
    placed: &[Furniture],
) -> Option<(Furniture, Vec<Object>)> {
    let inner = room.rect.expand(-(WALL_THICKNESS / 2.0 + 0.05));
    let kind = [FurnitureKind::Cabinet, FurnitureKind::Barrel, FurnitureKind::Table, FurnitureKind::Shelf]
        [rng.random_range(0..4)];
    let (colour_name, colour) = pick_colour(rng);
    let (w, d, h) = match kind {
        FurnitureKind::Cabinet => (rng.random_range(0.4..1.2), rng.random_range(0.4..0.6), rng.random_range(0.5..1.3)),
        FurnitureKind::Barrel => {
            let r = rng.random_range(0.18..0.35);
            (2.0 * r, 2.0 * r, rng.random_range(0.4..1.0))
        }
        FurnitureKind::Table => (rng.random_range(0.8..1.6), rng.random_range(0.6..1.0), rng.random_range(0.7..0.78)),
        FurnitureKind::Shelf => (rng.random_range(0.8..1.4), rng.random_range(0.3..0.4), rng.random_range(1.5..2.0)),
    };
    // Shelves stand against a wall; the rest anywhere.
    let (w, d, x0, z0) = if kind == FurnitureKind::Shelf {
        match rng.random_range(0..4) {
            0 => (w, d, rng.random_range(inner.x0..(inner.x1 - w).max(inner.x0 + 1e-6)), inner.z0),
            1 => (w, d, rng.random_range(inner.x0..(inner.x1 - w).max(inner.x0 + 1e-6)), inner.z1 - d),
            2 => (d, w, inner.x0, rng.random_range(inner.z0..(inner.z1 - w).max(inner.z0 + 1e-6))),
            _ => (d, w, inner.x1 - d, rng.random_range(inner.z0..(inner.z1 - w).max(inner.z0 + 1e-6))),
        }
    } else {
        let (w, d) = if rng.random_bool(0.5) { (w, d) } else { (d, w) };
        (
            w,
            d,
            rng.random_range(inner.x0..(inner.x1 - w).max(inner.x0 + 1e-6)),
            rng.random_range(inner.z0..(inner.z1 - d).max(inner.z0 + 1e-6)),
        )
    };
    let fp = Rect { x0: snap(x0), z0: snap(z0), x1: snap(x0) + w, z1: snap(z0) + d };
    if fp.x0 < inner.x0 - 1e-9 || fp.z0 < inner.z0 - 1e-9 || fp.x1 > inner.x1 + 1e-9 || fp.z1 > inner.z1 + 1e-9 {
        return None;
    }
    // Keep doorways and a walkway around other furniture clear.
    if doors.iter().any(|door| door.gap.expand(1.1).overlaps(&fp)) {
        return None;
    }
    if placed.iter().any(|f| f.footprint.expand(0.75).overlaps(&fp)) {
        return None;
    }
    let mut objects = Vec::new();
    let solid = Material {
        pattern: Pattern::Noise,
        primary: colour,
        secondary: tint(colour, 0.82),
        period: 0.08,
        seed: rng.random(),
    };
    let wood = Material {
        pattern: Pattern::Wood,
        primary: colour,
        secondary: tint(colour, 0.65),
        period: 0.05,
        seed: rng.random(),
    };
    let bx = |x0: f64, y0: f64, z0: f64, x1: f64, y1: f64, z1: f64, m: Material| Object {
        shape: Shape::Box { min: [x0, y0, z0], max: [x1, y1, z1] },
        material: m,
    };
    match kind {
        FurnitureKind::Cabinet => objects.push(bx(fp.x0, 0.0, fp.z0, fp.x1, h, fp.z1, solid)),
        FurnitureKind::Barrel => {
            let (cx, cz) = fp.centre();
            let stripes = Material { pattern: Pattern::Stripes, period: 0.1, ..solid };
            objects.push(Object {
                shape: Shape::Cylinder { x: cx, z: cz, radius: w / 2.0, y0: 0.0, y1: h },
                material: stripes,
            });
        }
        FurnitureKind::Table => {
            let top = 0.04;
            let leg = 0.06;
            objects.push(bx(fp.x0, h - top, fp.z0, fp.x1, h, fp.z1, wood));
            for (lx, lz) in [(fp.x0, fp.z0), (fp.x1 - leg, fp.z0), (fp.x0, fp.z1 - leg), (fp.x1 - leg, fp.z1 - leg)] {
                objects.push(bx(lx, 0.0, lz, lx + leg, h - top, lz + leg, solid));
            }
        }
        FurnitureKind::Shelf => {
            let t = 0.03;
            let along_x = fp.width() >= fp.depth();
            // Sides at both ends of the long axis, boards across.
            if along_x {
                objects.push(bx(fp.x0, 0.0, fp.z0, fp.x0 + t, h, fp.z1, wood));
                objects.push(bx(fp.x1 - t, 0.0, fp.z0, fp.x1, h, fp.z1, wood));
            } else {
                objects.push(bx(fp.x0, 0.0, fp.z0, fp.x1, h, fp.z0 + t, wood));
                objects.push(bx(fp.x0, 0.0, fp.z1 - t, fp.x1, h, fp.z1, wood));
            }
            let boards = 4 + (h > 1.8) as usize;
            for b in 0..=boards {
                let y = b as f64 * (h - t) / boards as f64;
                objects.push(bx(fp.x0, y, fp.z0, fp.x1, y + t, fp.z1, wood));
            }
            // Back panel on the wall side: the side nearer the room's wall.
            let back = if along_x {
                if (fp.z0 - inner.z0).abs() < (inner.z1 - fp.z1).abs() {
                    bx(fp.x0, 0.0, fp.z0, fp.x1, h, fp.z0 + 0.02, solid)
                } else {
                    bx(fp.x0, 0.0, fp.z1 - 0.02, fp.x1, h, fp.z1, solid)
                }
            } else if (fp.x0 - inner.x0).abs() < (inner.x1 - fp.x1).abs() {
                bx(fp.x0, 0.0, fp.z0, fp.x0 + 0.02, h, fp.z1, solid)
            } else {
                bx(fp.x1 - 0.02, 0.0, fp.z0, fp.x1, h, fp.z1, solid)
            };
            objects.push(back);
        }
    }
    Some((Furniture { kind, colour: colour_name, room: room_index, footprint: fp, height: h }, objects))
}
