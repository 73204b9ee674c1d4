//! R2R-CE and RxR-CE episode files (VLN-CE's `{split}.json.gz`, RxR-CE's
//! `{split}_guide.json.gz`) and their optional ground-truth paths (`{split}_gt.json.gz`).
//!
//! A pure reader: files in, validated structs out. Positions stay in Habitat's world frame
//! (y up, metres, on the floor), as the files give them. Every refusal names the file, the
//! episode (its index in `episodes`, and its id once known) and the field.

use std::collections::BTreeMap;
use std::fmt::Display;
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde_json::Value;

use crate::geometry::heading_of;

/// Goal radius when an episode's goal has none: VLN-CE's success distance, in metres.
pub const DEFAULT_GOAL_RADIUS: f64 = 3.0;

/// How far a start rotation may tilt the agent's forward vector out of the horizontal plane.
pub const MAX_START_TILT_DEG: f64 = 1.0;

/// One navigation episode.
#[derive(Debug, Clone, PartialEq)]
pub struct VlnceEpisode {
    /// Integer or string in the file; kept as written (an integer as its decimal digits).
    pub episode_id: String,
    pub trajectory_id: Option<i64>,
    /// As written, e.g. `mp3d/17DRP5sb8fy/17DRP5sb8fy.glb`; see [`scan_name`].
    pub scene_id: String,
    pub start_position: [f64; 3],
    /// Quaternion (x, y, z, w), as Habitat stores it.
    pub start_rotation: [f64; 4],
    /// Habitat heading of `start_rotation` (see [`heading_from_rotation`]), in [0, 2π).
    pub start_heading: f64,
    pub goal_position: [f64; 3],
    pub goal_radius: f64,
    pub geodesic_distance: Option<f64>,
    pub instruction_text: String,
    /// Empty when the file has none (RxR-CE's guide files carry no tokens).
    pub instruction_tokens: Vec<i64>,
    /// RxR-CE's `language` (e.g. "en-US", "hi-IN", "te-IN"); `None` for R2R-CE, which is
    /// English: the caller picks the default.
    pub language: Option<String>,
    /// RxR-CE's `instruction_id`; `None` for R2R-CE.
    pub instruction_id: Option<String>,
    pub reference_path: Vec<[f64; 3]>,
    /// The ground-truth path's locations, filled in by [`join_gt`].
    pub gt_locations: Option<Vec<[f64; 3]>>,
}

/// One entry of a `_gt` file.
#[derive(Debug, Clone, PartialEq)]
pub struct GtPath {
    pub locations: Vec<[f64; 3]>,
    /// Habitat action ids (0 stop, 1 forward, 2 left, 3 right); empty when absent.
    pub actions: Vec<i64>,
    pub forward_steps: Option<u64>,
}

/// Which episodes [`read_episodes`] keeps.
#[derive(Debug, Clone, Default)]
pub struct EpisodeFilter {
    /// Keep episodes whose scan name (e.g. "17DRP5sb8fy") or full `scene_id` is listed.
    pub scenes: Option<Vec<String>>,
    /// At most this many episodes (after the scene filter), in file order.
    pub limit: Option<usize>,
}

/// The files of one split.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitFiles {
    pub episodes: PathBuf,
    pub gt: Option<PathBuf>,
}

/// The scan name of a scene id: the file stem, `mp3d/17DRP5sb8fy/17DRP5sb8fy.glb` → `17DRP5sb8fy`.
pub fn scan_name(scene_id: &str) -> &str {
    let file = scene_id.rsplit(['/', '\\']).next().unwrap_or(scene_id);
    file.split_once('.').map_or(file, |(stem, _)| stem)
}

/// Finds a split's episode file and its `_gt` file, trying in order
/// `{dir}/{split}/{split}{suffix}` then `{dir}/{split}{suffix}` for the suffixes
/// `.json.gz`, `.json`, `_guide.json.gz`, `_guide.json` (VLN-CE keeps
/// `R2R_VLNCE_v1-3_preprocessed/{split}/{split}.json.gz`, RxR-CE `{split}/{split}_guide.json.gz`).
/// The gt file sits next to it with `_gt` before `.json`: `val_seen_gt.json.gz`,
/// `val_seen_guide_gt.json.gz`.
pub fn split_files(dir: &Path, split: &str) -> Result<SplitFiles> {
    let mut tried = Vec::new();
    for folder in [dir.join(split), dir.to_path_buf()] {
        for stem in [split.to_string(), format!("{split}_guide")] {
            for ext in [".json.gz", ".json"] {
                let episodes = folder.join(format!("{stem}{ext}"));
                if episodes.is_file() {
                    let gt = [".json.gz", ".json"]
                        .iter()
                        .map(|e| folder.join(format!("{stem}_gt{e}")))
                        .find(|p| p.is_file());
                    return Ok(SplitFiles { episodes, gt });
                }
                tried.push(episodes.display().to_string());
            }
        }
    }
    bail!("no episode file for split {split} in {}: tried {}", dir.display(), tried.join(", "))
}

/// Reads a split's episodes (found by [`split_files`]) and joins its gt paths when it has
/// a gt file.
pub fn load_split(files: &SplitFiles, filter: &EpisodeFilter) -> Result<Vec<VlnceEpisode>> {
    let mut episodes = read_episodes(&files.episodes, filter)?;
    if let Some(gt) = &files.gt {
        join_gt(&mut episodes, &read_gt(gt)?);
    }
    Ok(episodes)
}

/// Reads an episode file (gzip JSON or plain JSON, told apart by the first bytes). Every
/// episode is validated, including those the filter then drops, so a file either loads
/// whole or is refused whatever the filter.
pub fn read_episodes(path: &Path, filter: &EpisodeFilter) -> Result<Vec<VlnceEpisode>> {
    let root = read_json(path)?;
    let Some(list) = root.get("episodes").and_then(Value::as_array) else {
        bail!("{}: episodes: must be an array of episodes (got {})", path.display(), describe(root.get("episodes")));
    };
    let mut out = Vec::with_capacity(list.len());
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    for (i, v) in list.iter().enumerate() {
        let ep = episode(path, i, v)?;
        if let Some(first) = seen.insert(ep.episode_id.clone(), i) {
            bail!(
                "{}: episodes[{i}].episode_id: {} is also the id of episodes[{first}]",
                path.display(),
                ep.episode_id
            );
        }
        out.push(ep);
    }
    if let Some(scenes) = &filter.scenes {
        out.retain(|e| scenes.iter().any(|s| *s == e.scene_id || s == scan_name(&e.scene_id)));
    }
    if let Some(limit) = filter.limit {
        out.truncate(limit);
    }
    Ok(out)
}

/// Reads a `_gt` file: `{"<episode_id>": {"locations": [[x, y, z], ...], "actions": [...],
/// "forward_steps": n}}`.
pub fn read_gt(path: &Path) -> Result<BTreeMap<String, GtPath>> {
    let root = read_json(path)?;
    let Some(map) = root.as_object() else {
        bail!("{}: must be an object keyed by episode id (got {})", path.display(), describe(Some(&root)));
    };
    let mut out = BTreeMap::new();
    for (id, v) in map {
        let loc = Loc { file: path, at: format!("episode {id}: "), id: String::new() };
        let locations = points(&loc, "locations", v.get("locations"))?;
        let actions = match v.get("actions") {
            None | Some(Value::Null) => Vec::new(),
            Some(a) => integers(&loc, "actions", a)?,
        };
        let forward_steps = match v.get("forward_steps") {
            None | Some(Value::Null) => None,
            Some(n) => Some(n.as_u64().ok_or_else(|| {
                loc.err("forward_steps", format!("must be a non-negative integer (got {})", describe(Some(n))))
            })?),
        };
        out.insert(id.clone(), GtPath { locations, actions, forward_steps });
    }
    Ok(out)
}

/// Fills `gt_locations` of the episodes that have a gt path; returns how many got one.
pub fn join_gt(episodes: &mut [VlnceEpisode], gt: &BTreeMap<String, GtPath>) -> usize {
    let mut joined = 0;
    for e in episodes {
        if let Some(g) = gt.get(&e.episode_id) {
            e.gt_locations = Some(g.locations.clone());
            joined += 1;
        }
    }
    joined
}

/// Habitat heading of a rotation quaternion (x, y, z, w): the agent's forward axis −Z rotated
/// by it, as [`heading_of`] measures it. Habitat stores a turn θ about +Y as
/// `[0, sin(θ/2), 0, cos(θ/2)]`, which gives heading θ. Refuses a quaternion that is not unit
/// length within 1e-3 or that tilts forward out of the horizontal by more than
/// [`MAX_START_TILT_DEG`] (the agent would not be standing upright).
pub fn heading_from_rotation(q: [f64; 4]) -> Result<f64> {
    let [x, y, z, w] = q;
    let norm = (x * x + y * y + z * z + w * w).sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        bail!("[{x}, {y}, {z}, {w}] is not a unit quaternion (length {norm:.6})");
    }
    let forward = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)) * Vector3::new(0.0, 0.0, -1.0);
    let tilt = forward.y.clamp(-1.0, 1.0).asin().to_degrees();
    if tilt.abs() > MAX_START_TILT_DEG {
        bail!("[{x}, {y}, {z}, {w}] tilts the forward axis {tilt:.2} degrees out of the horizontal plane");
    }
    Ok(heading_of(forward.x, forward.z))
}

/// Where a value sits, for messages: `{file}: {at}{field}{id}: {message}`.
struct Loc<'a> {
    file: &'a Path,
    /// "episodes[3]." or "episode 17: ".
    at: String,
    /// " (episode_id 17)" once known.
    id: String,
}

impl Loc<'_> {
    fn err(&self, field: &str, msg: impl Display) -> anyhow::Error {
        anyhow!("{}: {}{field}{}: {msg}", self.file.display(), self.at, self.id)
    }
}

fn episode(file: &Path, i: usize, v: &Value) -> Result<VlnceEpisode> {
    let mut loc = Loc { file, at: format!("episodes[{i}]."), id: String::new() };
    if !v.is_object() {
        bail!("{}: episodes[{i}]: must be an object (got {})", file.display(), describe(Some(v)));
    }
    let episode_id = id_string(v.get("episode_id")).ok_or_else(|| {
        loc.err("episode_id", format!("must be an integer or a string (got {})", describe(v.get("episode_id"))))
    })?;
    loc.id = format!(" (episode_id {episode_id})");
    let trajectory_id = match v.get("trajectory_id") {
        None | Some(Value::Null) => None,
        Some(t) => Some(
            t.as_i64()
                .or_else(|| t.as_str().and_then(|s| s.parse().ok()))
                .ok_or_else(|| loc.err("trajectory_id", format!("must be an integer (got {})", describe(Some(t)))))?,
        ),
    };
    let scene_id = string(&loc, "scene_id", v.get("scene_id"))?;
    let start_position = numbers::<3>(&loc, "start_position", v.get("start_position"))?;
    let start_rotation = numbers::<4>(&loc, "start_rotation", v.get("start_rotation"))?;
    let start_heading = heading_from_rotation(start_rotation).map_err(|e| loc.err("start_rotation", e))?;

    let goals = v.get("goals").and_then(Value::as_array);
    let goal = match goals.map(Vec::as_slice) {
        Some([g]) => g,
        _ => {
            let got = describe(v.get("goals"));
            return Err(loc.err("goals", format!("must be an array of exactly one goal (got {got})")));
        }
    };
    let goal_position = numbers::<3>(&loc, "goals[0].position", goal.get("position"))?;
    let goal_radius = match goal.get("radius") {
        None | Some(Value::Null) => DEFAULT_GOAL_RADIUS,
        r => number(&loc, "goals[0].radius", r)?,
    };
    let geodesic_distance = match v.get("info").and_then(|i| i.get("geodesic_distance")) {
        None | Some(Value::Null) => None,
        d => Some(number(&loc, "info.geodesic_distance", d)?),
    };

    let instruction = v.get("instruction");
    if !instruction.is_some_and(Value::is_object) {
        return Err(loc.err("instruction", format!("must be an object (got {})", describe(instruction))));
    }
    let field = |k: &str| instruction.and_then(|o| o.get(k));
    let instruction_text = string(&loc, "instruction.instruction_text", field("instruction_text"))?;
    let instruction_tokens = match field("instruction_tokens") {
        None | Some(Value::Null) => Vec::new(),
        Some(t) => integers(&loc, "instruction.instruction_tokens", t)?,
    };
    let language = match field("language") {
        None | Some(Value::Null) => None,
        l => Some(string(&loc, "instruction.language", l)?),
    };
    let instruction_id = match field("instruction_id") {
        None | Some(Value::Null) => None,
        Some(d) => Some(id_string(Some(d)).ok_or_else(|| {
            loc.err("instruction.instruction_id", format!("must be an integer or a string (got {})", describe(Some(d))))
        })?),
    };

    let reference_path = points(&loc, "reference_path", v.get("reference_path"))?;
    Ok(VlnceEpisode {
        episode_id,
        trajectory_id,
        scene_id,
        start_position,
        start_rotation,
        start_heading,
        goal_position,
        goal_radius,
        geodesic_distance,
        instruction_text,
        instruction_tokens,
        language,
        instruction_id,
        reference_path,
        gt_locations: None,
    })
}

/// Reads a JSON file, gunzipping it when it starts with the gzip magic bytes.
fn read_json(path: &Path) -> Result<Value> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let text = if bytes.starts_with(&[0x1f, 0x8b]) {
        let mut out = Vec::new();
        flate2::read::MultiGzDecoder::new(bytes.as_slice())
            .read_to_end(&mut out)
            .map_err(|e| anyhow!("{}: not a readable gzip file: {e}", path.display()))?;
        out
    } else {
        bytes
    };
    serde_json::from_slice(&text).map_err(|e| {
        // Python's json writes NaN and Infinity, which JSON (and serde) refuse: say so.
        anyhow!(
            "{}: not valid JSON: {e} (a NaN or Infinity, which JSON does not allow, reads like this)",
            path.display()
        )
    })
}

/// What a value is, for messages (never its debug form).
fn describe(v: Option<&Value>) -> String {
    match v {
        None => "nothing: the field is missing".into(),
        Some(Value::Null) => "null".into(),
        Some(Value::Bool(b)) => format!("the boolean {b}"),
        Some(Value::Number(n)) => format!("the number {n}"),
        Some(Value::String(s)) if s.chars().count() <= 40 => format!("the string \"{s}\""),
        Some(Value::String(_)) => "a string".into(),
        Some(Value::Array(a)) if a.is_empty() => "an empty array".into(),
        Some(Value::Array(a)) if a.len() == 1 => "an array of 1 value".into(),
        Some(Value::Array(a)) => format!("an array of {} values", a.len()),
        Some(Value::Object(_)) => "an object".into(),
    }
}

/// An integer or a string, as a string.
fn id_string(v: Option<&Value>) -> Option<String> {
    match v? {
        Value::String(s) => Some(s.clone()),
        Value::Number(n) if n.is_i64() || n.is_u64() => Some(n.to_string()),
        _ => None,
    }
}

fn string(loc: &Loc, field: &str, v: Option<&Value>) -> Result<String> {
    v.and_then(Value::as_str)
        .map(str::to_string)
        .ok_or_else(|| loc.err(field, format!("must be a string (got {})", describe(v))))
}

fn number(loc: &Loc, field: &str, v: Option<&Value>) -> Result<f64> {
    v.and_then(Value::as_f64)
        .filter(|x| x.is_finite())
        .ok_or_else(|| loc.err(field, format!("must be a finite number (got {})", describe(v))))
}

fn numbers<const N: usize>(loc: &Loc, field: &str, v: Option<&Value>) -> Result<[f64; N]> {
    let a = v
        .and_then(Value::as_array)
        .filter(|a| a.len() == N)
        .ok_or_else(|| loc.err(field, format!("must be an array of {N} finite numbers (got {})", describe(v))))?;
    let mut out = [0.0; N];
    for (k, (o, x)) in out.iter_mut().zip(a).enumerate() {
        *o = number(loc, &format!("{field}[{k}]"), Some(x))?;
    }
    Ok(out)
}

/// A non-empty array of [x, y, z] points; a bad point is named by its index.
fn points(loc: &Loc, field: &str, v: Option<&Value>) -> Result<Vec<[f64; 3]>> {
    let a = v.and_then(Value::as_array).filter(|a| !a.is_empty()).ok_or_else(|| {
        loc.err(field, format!("must be a non-empty array of [x, y, z] points (got {})", describe(v)))
    })?;
    a.iter().enumerate().map(|(k, p)| numbers::<3>(loc, &format!("{field}[{k}]"), Some(p))).collect()
}

fn integers(loc: &Loc, field: &str, v: &Value) -> Result<Vec<i64>> {
    let a = v
        .as_array()
        .ok_or_else(|| loc.err(field, format!("must be an array of integers (got {})", describe(Some(v)))))?;
    a.iter()
        .enumerate()
        .map(|(k, t)| {
            t.as_i64().ok_or_else(|| {
                loc.err(&format!("{field}[{k}]"), format!("must be an integer (got {})", describe(Some(t))))
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::forward_of;
    use serde_json::json;
    use std::f64::consts::FRAC_PI_2;
    use std::io::Write;

    fn write_gz(path: &Path, v: &Value) {
        let file = std::fs::File::create(path).unwrap();
        let mut gz = flate2::write::GzEncoder::new(file, flate2::Compression::fast());
        gz.write_all(serde_json::to_string(v).unwrap().as_bytes()).unwrap();
        gz.finish().unwrap();
    }

    /// Habitat's rotation of a turn θ about +Y.
    fn yaw(theta: f64) -> Value {
        json!([0.0, (theta / 2.0).sin(), 0.0, (theta / 2.0).cos()])
    }

    fn r2r_episode(id: i64, scan: &str, theta: f64) -> Value {
        json!({
            "episode_id": id,
            "trajectory_id": id * 10,
            "scene_id": format!("mp3d/{scan}/{scan}.glb"),
            "start_position": [1.5, 0.1, -2.0],
            "start_rotation": yaw(theta),
            "info": {"geodesic_distance": 7.25},
            "goals": [{"position": [4.0, 0.1, -6.5], "radius": 3.0}],
            "instruction": {"instruction_text": "walk past the sofa and stop", "instruction_tokens": [5, 9, 2, 0]},
            "reference_path": [[1.5, 0.1, -2.0], [3.0, 0.1, -4.0], [4.0, 0.1, -6.5]]
        })
    }

    fn r2r_file(dir: &Path, episodes: Vec<Value>) -> PathBuf {
        let path = dir.join("val_seen.json.gz");
        write_gz(&path, &json!({"episodes": episodes, "instruction_vocab": {"word_list": ["a"]}}));
        path
    }

    fn refusal(path: &Path, episodes: Vec<Value>) -> String {
        let file = r2r_file(path, episodes);
        format!("{:#}", read_episodes(&file, &EpisodeFilter::default()).unwrap_err())
    }

    #[test]
    fn a_quarter_turn_looks_down_negative_x() {
        let q = [0.0, (FRAC_PI_2 / 2.0).sin(), 0.0, (FRAC_PI_2 / 2.0).cos()];
        let h = heading_from_rotation(q).unwrap();
        assert!((h - FRAC_PI_2).abs() < 1e-12, "{h}");
        let (dx, dz) = forward_of(h);
        assert!((dx + 1.0).abs() < 1e-12 && dz.abs() < 1e-12);
        assert_eq!(heading_from_rotation([0.0, 0.0, 0.0, 1.0]).unwrap(), 0.0);
        // A turn of 3 radians, stored with the quaternion's sign flipped, is the same rotation.
        let h = heading_from_rotation([0.0, -(1.5f64).sin(), 0.0, -(1.5f64).cos()]).unwrap();
        assert!((h - 3.0).abs() < 1e-12, "{h}");
    }

    #[test]
    fn a_tilted_or_unnormalised_rotation_is_refused() {
        let s = (0.1f64).sin();
        let e = heading_from_rotation([s, 0.0, 0.0, (0.1f64).cos()]).unwrap_err().to_string();
        assert!(e.contains("tilts"), "{e}");
        let e = heading_from_rotation([0.0, 0.0, 0.0, 2.0]).unwrap_err().to_string();
        assert!(e.contains("not a unit quaternion"), "{e}");
    }

    #[test]
    fn every_r2r_field_lands_and_the_gt_joins_by_id() {
        let dir = tempfile::tempdir().unwrap();
        let split = dir.path().join("val_seen");
        std::fs::create_dir(&split).unwrap();
        r2r_file(&split, vec![r2r_episode(1, "17DRP5sb8fy", FRAC_PI_2), r2r_episode(2, "zsNo4HB9uLZ", 0.0)]);
        write_gz(
            &split.join("val_seen_gt.json.gz"),
            &json!({"2": {"locations": [[0.0, 0.1, 0.0], [0.0, 0.1, -0.25]], "actions": [1, 0], "forward_steps": 1}}),
        );
        let files = split_files(dir.path(), "val_seen").unwrap();
        assert_eq!(files.episodes, split.join("val_seen.json.gz"));
        assert_eq!(files.gt, Some(split.join("val_seen_gt.json.gz")));

        let eps = load_split(&files, &EpisodeFilter::default()).unwrap();
        assert_eq!(eps.len(), 2);
        let e = &eps[0];
        assert_eq!(e.episode_id, "1");
        assert_eq!(e.trajectory_id, Some(10));
        assert_eq!(e.scene_id, "mp3d/17DRP5sb8fy/17DRP5sb8fy.glb");
        assert_eq!(e.start_position, [1.5, 0.1, -2.0]);
        assert!((e.start_rotation[1] - (FRAC_PI_2 / 2.0).sin()).abs() < 1e-15);
        assert!((e.start_heading - FRAC_PI_2).abs() < 1e-12);
        assert_eq!(e.goal_position, [4.0, 0.1, -6.5]);
        assert_eq!(e.goal_radius, 3.0);
        assert_eq!(e.geodesic_distance, Some(7.25));
        assert_eq!(e.instruction_text, "walk past the sofa and stop");
        assert_eq!(e.instruction_tokens, vec![5, 9, 2, 0]);
        assert_eq!(e.language, None);
        assert_eq!(e.instruction_id, None);
        assert_eq!(e.reference_path.len(), 3);
        assert_eq!(e.reference_path[1], [3.0, 0.1, -4.0]);
        assert_eq!(e.gt_locations, None, "episode 1 has no gt path");
        assert_eq!(eps[1].gt_locations, Some(vec![[0.0, 0.1, 0.0], [0.0, 0.1, -0.25]]));

        let gt = read_gt(files.gt.as_ref().unwrap()).unwrap();
        assert_eq!(gt["2"].actions, vec![1, 0]);
        assert_eq!(gt["2"].forward_steps, Some(1));
    }

    #[test]
    fn an_rxr_guide_file_keeps_language_and_instruction_id() {
        let dir = tempfile::tempdir().unwrap();
        let mut ep = r2r_episode(0, "17DRP5sb8fy", 1.0);
        ep["episode_id"] = json!("41");
        ep["instruction"] = json!({
            "instruction_id": "77",
            "instruction_text": "मेज़ के पास रुकें",
            "language": "hi-IN",
            "annotator_id": "3",
            "edit_distance": 0.1,
            "timed_instruction": []
        });
        // Plain JSON, one level up: the other layout split_files accepts.
        let path = dir.path().join("val_unseen_guide.json");
        std::fs::write(&path, serde_json::to_string(&json!({"episodes": [ep]})).unwrap()).unwrap();
        write_gz(&dir.path().join("val_unseen_guide_gt.json.gz"), &json!({"41": {"locations": [[1.0, 0.0, 2.0]]}}));
        let files = split_files(dir.path(), "val_unseen").unwrap();
        assert_eq!(files, SplitFiles { episodes: path, gt: Some(dir.path().join("val_unseen_guide_gt.json.gz")) });
        let eps = load_split(&files, &EpisodeFilter::default()).unwrap();
        let e = &eps[0];
        assert_eq!(e.episode_id, "41");
        assert_eq!(e.language.as_deref(), Some("hi-IN"));
        assert_eq!(e.instruction_id.as_deref(), Some("77"));
        assert_eq!(e.instruction_text, "मेज़ के पास रुकें");
        assert!(e.instruction_tokens.is_empty());
        assert!((e.start_heading - 1.0).abs() < 1e-12);
        assert_eq!(e.gt_locations, Some(vec![[1.0, 0.0, 2.0]]));
    }

    #[test]
    fn scene_filter_and_limit() {
        let dir = tempfile::tempdir().unwrap();
        let scans = ["a1", "b2", "a1", "c3", "a1"];
        let path = r2r_file(dir.path(), scans.iter().enumerate().map(|(i, s)| r2r_episode(i as i64, s, 0.0)).collect());
        let by_scan = EpisodeFilter { scenes: Some(vec!["a1".into(), "mp3d/c3/c3.glb".into()]), limit: None };
        let ids: Vec<String> = read_episodes(&path, &by_scan).unwrap().into_iter().map(|e| e.episode_id).collect();
        assert_eq!(ids, ["0", "2", "3", "4"]);
        let limited = EpisodeFilter { limit: Some(2), ..by_scan };
        let ids: Vec<String> = read_episodes(&path, &limited).unwrap().into_iter().map(|e| e.episode_id).collect();
        assert_eq!(ids, ["0", "2"]);
        assert_eq!(scan_name("mp3d/17DRP5sb8fy/17DRP5sb8fy.glb"), "17DRP5sb8fy");
        assert_eq!(scan_name("17DRP5sb8fy"), "17DRP5sb8fy");
    }

    #[test]
    fn a_malformed_episode_is_refused_with_file_index_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let good = || r2r_episode(1, "s", 0.0);
        let cases: Vec<(Box<dyn Fn(&mut Value)>, &str)> = vec![
            (
                Box::new(|e: &mut Value| e["start_position"] = json!([1.0, "x", 2.0])),
                "episodes[1].start_position[1] (episode_id 7): must be a finite number (got the string \"x\")",
            ),
            (Box::new(|e: &mut Value| e["start_position"] = json!([1.0, 2.0])), "episodes[1].start_position"),
            (Box::new(|e: &mut Value| e["reference_path"] = json!([])), "episodes[1].reference_path (episode_id 7)"),
            (
                Box::new(|e: &mut Value| e["reference_path"][2] = json!([0, 0])),
                "episodes[1].reference_path[2] (episode_id 7)",
            ),
            (
                Box::new(|e: &mut Value| {
                    e.as_object_mut().unwrap().remove("scene_id");
                }),
                "episodes[1].scene_id (episode_id 7): must be a string (got nothing: the field is missing)",
            ),
            (
                Box::new(|e: &mut Value| e["episode_id"] = json!(1.5)),
                "episodes[1].episode_id: must be an integer or a string",
            ),
            (Box::new(|e: &mut Value| e["start_rotation"] = json!([0.0, 0.0, 0.0, 3.0])), "episodes[1].start_rotation"),
            (Box::new(|e: &mut Value| e["goals"] = json!([])), "episodes[1].goals"),
            (Box::new(|e: &mut Value| e["goals"][0]["position"] = json!(null)), "episodes[1].goals[0].position"),
            (
                Box::new(|e: &mut Value| e["instruction"]["instruction_text"] = json!(3)),
                "episodes[1].instruction.instruction_text",
            ),
            (
                Box::new(|e: &mut Value| e["instruction"]["instruction_tokens"][1] = json!("w")),
                "instruction.instruction_tokens[1]",
            ),
            (
                Box::new(|e: &mut Value| e["info"]["geodesic_distance"] = json!("far")),
                "episodes[1].info.geodesic_distance",
            ),
            (Box::new(|e: &mut Value| e["trajectory_id"] = json!([1])), "episodes[1].trajectory_id"),
        ];
        for (k, (spoil, want)) in cases.iter().enumerate() {
            let mut bad = good();
            bad["episode_id"] = json!(7);
            spoil(&mut bad);
            let msg = refusal(dir.path(), vec![good(), bad]);
            assert!(msg.contains("val_seen.json.gz: ") && msg.contains(want), "case {k}: {msg}");
            assert!(!msg.contains("Some(") && !msg.contains("[\""), "case {k}: {msg}");
        }
        let msg = refusal(dir.path(), vec![good(), good()]);
        assert!(msg.contains("episodes[1].episode_id: 1 is also the id of episodes[0]"), "{msg}");

        let path = dir.path().join("broken.json");
        std::fs::write(&path, "{\"episodes\": [{\"episode_id\": NaN}]}").unwrap();
        let msg = format!("{:#}", read_episodes(&path, &EpisodeFilter::default()).unwrap_err());
        assert!(msg.contains("broken.json: not valid JSON"), "{msg}");
        let e = split_files(dir.path(), "train").unwrap_err().to_string();
        assert!(e.contains("no episode file for split train") && e.contains("train_guide.json.gz"), "{e}");
    }

    #[test]
    fn a_malformed_gt_entry_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x_gt.json.gz");
        write_gz(&path, &json!({"5": {"locations": [[0.0, 0.0, 0.0], [1.0, 0.0]]}}));
        let msg = format!("{:#}", read_gt(&path).unwrap_err());
        assert!(msg.contains("x_gt.json.gz: episode 5: locations[1]: must be an array of 3"), "{msg}");
    }
}
