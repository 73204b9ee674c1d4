//! Posed RGB-D captures: nerfstudio `transforms.json` and the 7-Scenes / BundleFusion folder
//! layout (`frame-NNNNNN.color.png|jpg`, `.depth.png`, `.pose.txt`).
//!
//! A pure reader. [`CaptureIndex::open`] lists the frames (names, poses, intrinsics, file
//! paths) and checks what it can without decoding images; [`CaptureIndex::load_frame`]
//! decodes one frame, since captures run to thousands of frames. Poses come out as
//! camera(OpenCV)-to-world in the capture's own world axes; depth in metres, 0 where there is
//! no measurement. Every refusal names the file or the frame.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde_json::Value;

use crate::encoder::files::read_image;
use crate::geometry::{Intrinsics, Pose};

/// 7-Scenes ships no intrinsics file; its documented (approximate) intrinsics at 640×480.
pub const SEVEN_SCENES_INTRINSICS: Intrinsics =
    Intrinsics { fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0, width: 640, height: 480 };

/// Metres per depth unit unless the caller or the file says otherwise: millimetres.
pub const DEFAULT_DEPTH_SCALE: f64 = 0.001;

/// 7-Scenes marks a missing depth measurement with 65535 (as well as 0).
pub const DEFAULT_INVALID_DEPTH: u16 = 65535;

/// How to read a capture.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureOptions {
    /// Metres per depth unit. `None`: nerfstudio's `depth_unit_scale_factor` when the file
    /// has it, else [`DEFAULT_DEPTH_SCALE`]. A value given here wins over the file.
    pub depth_scale: Option<f64>,
    /// A raw depth value meaning "no measurement" besides 0 (read as 0).
    pub invalid_depth: Option<u16>,
    /// Used only where the files give no intrinsics (7-Scenes: pass [`SEVEN_SCENES_INTRINSICS`]).
    pub intrinsics: Option<Intrinsics>,
}

impl Default for CaptureOptions {
    fn default() -> Self {
        CaptureOptions { depth_scale: None, invalid_depth: Some(DEFAULT_INVALID_DEPTH), intrinsics: None }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureFormat {
    Nerfstudio,
    SevenScenes,
}

/// A listed frame, not yet decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameEntry {
    pub name: String,
    pub pose: Pose,
    pub intrinsics: Intrinsics,
    pub rgb_path: PathBuf,
    pub depth_path: PathBuf,
}

/// A decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureFrame {
    /// E.g. "frame-000012" (7-Scenes) or the image's file stem (nerfstudio).
    pub name: String,
    /// Camera(OpenCV)-to-world.
    pub pose: Pose,
    pub intrinsics: Intrinsics,
    /// width·height·3, row-major; alpha composited onto white.
    pub rgb: Vec<u8>,
    /// width·height planar depths in metres, 0 = no measurement.
    pub depth: Vec<f32>,
}

/// Every frame of a capture, decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct Capture {
    pub id: String,
    pub frames: Vec<CaptureFrame>,
    /// Frames dropped because their pose has a non-finite number (BundleFusion writes `-inf`
    /// where tracking was lost).
    pub skipped_non_finite: usize,
}

/// A capture's frame list; frames decode on demand.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureIndex {
    /// The folder's name; a 7-Scenes `seq-NN` folder is prefixed by its scene (`chess/seq-01`).
    pub id: String,
    pub format: CaptureFormat,
    pub frames: Vec<FrameEntry>,
    pub skipped_non_finite: usize,
    /// Metres per raw depth unit, as resolved from the options and the file.
    pub depth_scale: f64,
    pub invalid_depth: Option<u16>,
}

/// Opens and decodes a whole capture.
pub fn read_capture(path: &Path, options: &CaptureOptions) -> Result<Capture> {
    CaptureIndex::open(path, options)?.load()
}

impl CaptureIndex {
    /// `path` is a `transforms.json` (or a folder holding one): nerfstudio; or a folder of
    /// `frame-*.pose.txt` files: 7-Scenes / BundleFusion.
    pub fn open(path: &Path, options: &CaptureOptions) -> Result<CaptureIndex> {
        if let Some(s) = options.depth_scale {
            if !(s.is_finite() && s > 0.0) {
                bail!("depth scale must be a positive number of metres per unit (got {s})");
            }
        }
        if path.is_file() {
            return open_nerfstudio(path, options);
        }
        if !path.is_dir() {
            bail!("{}: no such capture file or folder", path.display());
        }
        let transforms = path.join("transforms.json");
        if transforms.is_file() {
            return open_nerfstudio(&transforms, options);
        }
        open_seven_scenes(path, options)
    }

    /// Decodes frame `k`: colour, depth (scaled to metres, invalid values → 0), with checks
    /// that both match the intrinsics' size. Depth is never resized.
    pub fn load_frame(&self, k: usize) -> Result<CaptureFrame> {
        let f = self
            .frames
            .get(k)
            .ok_or_else(|| anyhow!("capture {}: no frame {k} (it has {})", self.id, self.frames.len()))?;
        let at = || format!("capture {}: frame {}", self.id, f.name);
        let (rgb, cw, ch) = read_image(&f.rgb_path).with_context(at)?;
        let (depth, dw, dh) = read_depth(&f.depth_path, self.depth_scale, self.invalid_depth).with_context(at)?;
        let (w, h) = (f.intrinsics.width as usize, f.intrinsics.height as usize);
        if (cw, ch) != (w, h) {
            bail!("{}: colour image {} is {cw}x{ch}, the intrinsics say {w}x{h}", at(), f.rgb_path.display());
        }
        if (dw, dh) != (cw, ch) {
            bail!(
                "{}: depth image {} is {dw}x{dh} and colour {cw}x{ch}; the reader does not resize depth \
                 (not even by an integer factor): give depth at the colour size",
                at(),
                f.depth_path.display()
            );
        }
        Ok(CaptureFrame { name: f.name.clone(), pose: f.pose, intrinsics: f.intrinsics, rgb, depth })
    }

    pub fn load(&self) -> Result<Capture> {
        let frames = (0..self.frames.len()).map(|k| self.load_frame(k)).collect::<Result<_>>()?;
        Ok(Capture { id: self.id.clone(), frames, skipped_non_finite: self.skipped_non_finite })
    }
}

/// A 4×4 row-major camera-to-world matrix as a rigid pose; `Ok(None)` when a number is not
/// finite (the frame is skipped). The rotation block must be orthonormal within 1e-3 and
/// the last row (0, 0, 0, 1), so a scaled or projective matrix is not taken for a pose.
fn rigid_pose(m: &[f64; 16]) -> Result<Option<Pose>> {
    if m.iter().any(|x| !x.is_finite()) {
        return Ok(None);
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let last = [m[12], m[13], m[14], m[15] - 1.0];
    if last.iter().any(|x| x.abs() > 1e-4) {
        bail!("the last row must be 0 0 0 1 (got {} {} {} {})", m[12], m[13], m[14], m[15]);
    }
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    if off > 1e-3 || r.determinant() < 0.0 {
        bail!("the rotation block is not a rotation (orthonormal to 1e-3 with determinant +1)");
    }
    Ok(Some(Pose::new(Rotation3::from_matrix_unchecked(r), Vector3::new(m[3], m[7], m[11]))))
}

/// Reads a 16-bit greyscale PNG as metres.
fn read_depth(path: &Path, scale: f64, invalid: Option<u16>) -> Result<(Vec<f32>, usize, usize)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading depth image {}", path.display()))?;
    if !bytes.starts_with(b"\x89PNG") {
        bail!("{}: not a PNG; depth must be a 16-bit greyscale PNG", path.display());
    }
    // No transformations: 16-bit samples must stay 16-bit.
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().map_err(|e| anyhow!("{}: not a readable PNG: {e}", path.display()))?;
    let (color, bits) = reader.output_color_type();
    if color != png::ColorType::Grayscale || bits != png::BitDepth::Sixteen {
        bail!(
            "{}: depth must be a 16-bit greyscale PNG, this one is {}-bit {}",
            path.display(),
            bits as u8,
            match color {
                png::ColorType::Grayscale => "greyscale",
                png::ColorType::GrayscaleAlpha => "greyscale with alpha",
                png::ColorType::Rgb => "RGB",
                png::ColorType::Rgba => "RGBA",
                png::ColorType::Indexed => "palette",
            }
        );
    }
    let mut buf = vec![0; reader.output_buffer_size().ok_or_else(|| anyhow!("{}: image too large", path.display()))?];
    let info = reader.next_frame(&mut buf).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    // PNG stores 16-bit samples big-endian.
    let depth = buf[..w * h * 2]
        .chunks_exact(2)
        .map(|b| match u16::from_be_bytes([b[0], b[1]]) {
            0 => 0.0,
            v if Some(v) == invalid => 0.0,
            v => (v as f64 * scale) as f32,
        })
        .collect();
    Ok((depth, w, h))
}

fn open_nerfstudio(path: &Path, options: &CaptureOptions) -> Result<CaptureIndex> {
    let file = path.display();
    let text = std::fs::read(path).with_context(|| format!("reading {file}"))?;
    let root: Value = serde_json::from_slice(&text).map_err(|e| anyhow!("{file}: not valid JSON: {e}"))?;
    let base = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let id = name_of(base);
    let frames = root
        .get("frames")
        .and_then(Value::as_array)
        .ok_or_else(|| anyhow!("{file}: frames: must be an array of frames"))?;
    let depth_scale = match (options.depth_scale, root.get("depth_unit_scale_factor")) {
        (Some(s), _) => s,
        (None, None | Some(Value::Null)) => DEFAULT_DEPTH_SCALE,
        (None, Some(v)) => v
            .as_f64()
            .filter(|s| s.is_finite() && *s > 0.0)
            .ok_or_else(|| anyhow!("{file}: depth_unit_scale_factor: must be a positive number"))?,
    };
    let mut out = Vec::with_capacity(frames.len());
    let mut skipped = 0;
    let mut names = BTreeSet::new();
    for (k, f) in frames.iter().enumerate() {
        let at = |field: &str| format!("{file}: frames[{k}].{field}");
        let rel = f
            .get("file_path")
            .and_then(Value::as_str)
            .ok_or_else(|| anyhow!("{}: must be a string", at("file_path")))?;
        let name = Path::new(rel).file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let m = nerfstudio_matrix(f.get("transform_matrix"))
            .map_err(|e| anyhow!("{} (frame {name}): {e}", at("transform_matrix")))?;
        let Some(gl) = rigid_pose(&m).map_err(|e| anyhow!("{} (frame {name}): {e}", at("transform_matrix")))? else {
            skipped += 1;
            continue;
        };
        // nerfstudio cameras use OpenGL axes (x right, y up, z back): c2w_cv = c2w_gl · diag(1, −1, −1).
        let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
        let pose = Pose::new(Rotation3::from_matrix_unchecked(gl.rotation.matrix() * flip), gl.translation);
        let depth_rel = match f.get("depth_file_path") {
            Some(Value::String(s)) => s,
            _ => bail!("{} (frame {name}): the frame has no depth (depth_file_path missing)", at("depth_file_path")),
        };
        let intrinsics =
            nerfstudio_intrinsics(&root, f, options).map_err(|e| anyhow!("{file}: frames[{k}] (frame {name}): {e}"))?;
        if !names.insert(name.clone()) {
            bail!("{} (frame {name}): another frame has the same file name", at("file_path"));
        }
        let entry = FrameEntry { name, pose, intrinsics, rgb_path: base.join(rel), depth_path: base.join(depth_rel) };
        check_files(&entry).with_context(|| format!("{file}: frames[{k}]"))?;
        out.push(entry);
    }
    Ok(CaptureIndex {
        id,
        format: CaptureFormat::Nerfstudio,
        frames: out,
        skipped_non_finite: skipped,
        depth_scale,
        invalid_depth: options.invalid_depth,
    })
}

/// `transform_matrix`: 4 rows of 4 numbers.
fn nerfstudio_matrix(v: Option<&Value>) -> Result<[f64; 16]> {
    let rows = v.and_then(Value::as_array).ok_or_else(|| anyhow!("must be a 4x4 array of numbers"))?;
    let numbers: Vec<Option<f64>> =
        rows.iter().flat_map(|r| r.as_array().map_or(vec![None], |r| r.iter().map(Value::as_f64).collect())).collect();
    if rows.len() != 4 || rows.iter().any(|r| r.as_array().is_none_or(|r| r.len() != 4)) {
        bail!("must be 4 rows of 4 numbers (a 4x4 matrix); got {} rows and {} numbers", rows.len(), numbers.len());
    }
    let mut m = [0.0; 16];
    for (o, x) in m.iter_mut().zip(&numbers) {
        *o = x.ok_or_else(|| anyhow!("must hold numbers only"))?;
    }
    Ok(m)
}

/// Per-frame keys override the file's global ones; the caller's intrinsics are used only
/// when neither gives any.
fn nerfstudio_intrinsics(root: &Value, frame: &Value, options: &CaptureOptions) -> Result<Intrinsics> {
    let get = |k: &str| frame.get(k).filter(|v| !v.is_null()).or_else(|| root.get(k).filter(|v| !v.is_null()));
    if let Some(model) = get("camera_model").and_then(Value::as_str) {
        if model.contains("FISHEYE") || model == "EQUIRECTANGULAR" {
            bail!("camera_model {model} is not a pinhole camera; undistort the images first");
        }
    }
    for k in ["k1", "k2", "k3", "k4", "p1", "p2"] {
        if get(k).and_then(Value::as_f64).is_some_and(|x| x != 0.0) {
            bail!("{k}: the images are distorted; the reader takes pinhole images only, undistort them first");
        }
    }
    let keys = ["fl_x", "fl_y", "cx", "cy", "w", "h"];
    let values: Vec<Option<f64>> = keys.iter().map(|k| get(k).and_then(Value::as_f64)).collect();
    if values.iter().all(Option::is_none) {
        return options.intrinsics.ok_or_else(|| {
            anyhow!("missing intrinsics: no fl_x, fl_y, cx, cy, w, h in the file or the frame, and none given by the caller")
        });
    }
    let missing: Vec<&str> = keys.iter().zip(&values).filter(|(_, v)| v.is_none()).map(|(k, _)| *k).collect();
    if !missing.is_empty() {
        bail!("missing intrinsics: {} (a number each, in the frame or at the top of the file)", missing.join(", "));
    }
    let v: Vec<f64> = values.into_iter().flatten().collect();
    let size = |x: f64, k: &str| {
        if x.fract() == 0.0 && x >= 1.0 && x <= u32::MAX as f64 {
            Ok(x as u32)
        } else {
            Err(anyhow!("{k}: must be a positive whole number of pixels (got {x})"))
        }
    };
    let intr = Intrinsics { fx: v[0], fy: v[1], cx: v[2], cy: v[3], width: size(v[4], "w")?, height: size(v[5], "h")? };
    check_intrinsics(&intr)?;
    Ok(intr)
}

fn check_intrinsics(k: &Intrinsics) -> Result<()> {
    if !(k.fx.is_finite() && k.fx > 0.0 && k.fy.is_finite() && k.fy > 0.0 && k.cx.is_finite() && k.cy.is_finite()) {
        bail!("intrinsics: focal lengths must be positive and the principal point finite");
    }
    Ok(())
}

/// The colour and depth files exist (decoding waits for `load_frame`).
fn check_files(f: &FrameEntry) -> Result<()> {
    if !f.rgb_path.is_file() {
        bail!("frame {}: colour image {} does not exist", f.name, f.rgb_path.display());
    }
    if !f.depth_path.is_file() {
        bail!("frame {}: the frame has no depth ({} does not exist)", f.name, f.depth_path.display());
    }
    Ok(())
}

fn name_of(dir: &Path) -> String {
    let abs = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    abs.file_name().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "capture".into())
}

/// Whitespace-separated numbers. BundleFusion (written on Windows) may spell a lost pose
/// `-1.#INF` or `1.#QNAN`; Rust's parser reads `inf`/`nan` but not those, so they are mapped
/// to NaN here: the frame is then skipped as non-finite.
fn read_numbers(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.split_whitespace()
        .map(|t| match t.parse::<f64>() {
            Ok(x) => Ok(x),
            Err(_) if t.contains("#INF") || t.contains("#IND") || t.contains("#QNAN") => Ok(f64::NAN),
            Err(_) => Err(anyhow!("{}: {t} is not a number", path.display())),
        })
        .collect()
}

fn open_seven_scenes(dir: &Path, options: &CaptureOptions) -> Result<CaptureIndex> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.starts_with("frame-"))
        .filter_map(|n| n.strip_suffix(".pose.txt").map(str::to_string))
        .collect();
    if names.is_empty() {
        bail!("{}: neither a transforms.json nor frame-*.pose.txt files: not a capture", dir.display());
    }
    names.sort();
    let id = {
        let name = name_of(dir);
        // 7-Scenes names its sequences seq-01, seq-02, … in every scene: keep the scene.
        match dir.canonicalize().ok().as_deref().and_then(Path::parent) {
            Some(parent) if name.starts_with("seq-") => format!("{}/{name}", name_of(parent)),
            _ => name,
        }
    };
    let intrinsics_file = dir.join("camera-intrinsics.txt");
    let mut intrinsics = None;
    let mut frames = Vec::with_capacity(names.len());
    let mut skipped = 0;
    for name in names {
        let pose_path = dir.join(format!("{name}.pose.txt"));
        let m = read_numbers(&pose_path)?;
        let m: [f64; 16] = m.as_slice().try_into().map_err(|_| {
            anyhow!("{}: a pose is a 4x4 matrix, 16 numbers; this file has {}", pose_path.display(), m.len())
        })?;
        // 7-Scenes and BundleFusion poses are camera-to-world in OpenCV axes already.
        let Some(pose) = rigid_pose(&m).map_err(|e| anyhow!("{}: {e}", pose_path.display()))? else {
            skipped += 1;
            continue;
        };
        let rgb_path =
            ["png", "jpg"].iter().map(|e| dir.join(format!("{name}.color.{e}"))).find(|p| p.is_file()).ok_or_else(
                || anyhow!("{}: frame {name} has no colour image ({name}.color.png or .jpg)", dir.display()),
            )?;
        let depth_path = dir.join(format!("{name}.depth.png"));
        if intrinsics.is_none() {
            intrinsics = Some(seven_scenes_intrinsics(&intrinsics_file, &rgb_path, options)?);
        }
        let entry = FrameEntry { name, pose, intrinsics: intrinsics.unwrap(), rgb_path, depth_path };
        check_files(&entry).with_context(|| dir.display().to_string())?;
        frames.push(entry);
    }
    Ok(CaptureIndex {
        id,
        format: CaptureFormat::SevenScenes,
        frames,
        skipped_non_finite: skipped,
        depth_scale: options.depth_scale.unwrap_or(DEFAULT_DEPTH_SCALE),
        invalid_depth: options.invalid_depth,
    })
}

/// `camera-intrinsics.txt` (3×3 K; the image size comes from the first colour image), else
/// the caller's intrinsics.
fn seven_scenes_intrinsics(file: &Path, first_rgb: &Path, options: &CaptureOptions) -> Result<Intrinsics> {
    if !file.is_file() {
        return options.intrinsics.ok_or_else(|| {
            anyhow!(
                "{}: missing intrinsics: no camera-intrinsics.txt, and none given by the caller \
                 (7-Scenes has none: its documented ones are fx = fy = 585, cx = 320, cy = 240 at 640x480)",
                file.parent().unwrap_or(file).display()
            )
        });
    }
    let k = read_numbers(file)?;
    let ok_shape = k.len() == 9 && k[1] == 0.0 && k[3] == 0.0 && k[6] == 0.0 && k[7] == 0.0 && k[8] == 1.0;
    if !ok_shape {
        bail!("{}: must be a 3x3 pinhole matrix fx 0 cx / 0 fy cy / 0 0 1 ({} numbers found)", file.display(), k.len());
    }
    let (_, w, h) = read_image(first_rgb)?;
    let intr = Intrinsics { fx: k[0], fy: k[4], cx: k[2], cy: k[5], width: w as u32, height: h as u32 };
    check_intrinsics(&intr).with_context(|| file.display().to_string())?;
    Ok(intr)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix4, Point3};
    use serde_json::json;

    const W: u32 = 16;
    const H: u32 = 12;

    fn write_png(path: &Path, w: u32, h: u32, color: png::ColorType, depth: png::BitDepth, data: &[u8]) {
        let file = std::fs::File::create(path).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
        enc.set_color(color);
        enc.set_depth(depth);
        enc.write_header().unwrap().write_image_data(data).unwrap();
    }

    /// Raw depth of frame `f` at pixel `p`: millimetres, with a 0 and a sentinel in each frame.
    fn raw_depth(f: usize, p: usize) -> u16 {
        match p {
            3 => 0,
            5 => 65535,
            _ => (500 + 37 * p + 1000 * f) as u16,
        }
    }

    fn rgb_of(f: usize) -> Vec<u8> {
        (0..(W * H * 3) as usize).map(|i| (i * 7 + f * 50) as u8).collect()
    }

    fn depth_bytes(f: usize) -> Vec<u8> {
        (0..(W * H) as usize).flat_map(|p| raw_depth(f, p).to_be_bytes()).collect()
    }

    /// A rigid camera(OpenCV)-to-world pose per frame.
    fn pose_of(f: usize) -> Pose {
        let a = f as f64;
        Pose::new(
            Rotation3::from_euler_angles(0.3 * a - 0.2, 1.1 * a + 0.4, -0.5 * a),
            Vector3::new(a, 1.5 - 0.25 * a, -2.0 * a),
        )
    }

    fn text_of(m: &Matrix4<f64>) -> String {
        (0..4).map(|r| (0..4).map(|c| m[(r, c)].to_string()).collect::<Vec<_>>().join(" ") + "\n").collect()
    }

    const K: Intrinsics = Intrinsics { fx: 14.5, fy: 15.25, cx: 7.75, cy: 6.0, width: W, height: H };

    /// Three frames as a 7-Scenes folder, with camera-intrinsics.txt.
    fn seven_scenes(dir: &Path) {
        std::fs::create_dir_all(dir).unwrap();
        for f in 0..3 {
            let name = format!("frame-{f:06}");
            write_png(
                &dir.join(format!("{name}.color.png")),
                W,
                H,
                png::ColorType::Rgb,
                png::BitDepth::Eight,
                &rgb_of(f),
            );
            write_png(
                &dir.join(format!("{name}.depth.png")),
                W,
                H,
                png::ColorType::Grayscale,
                png::BitDepth::Sixteen,
                &depth_bytes(f),
            );
            std::fs::write(dir.join(format!("{name}.pose.txt")), text_of(&pose_of(f).matrix())).unwrap();
        }
        std::fs::write(dir.join("camera-intrinsics.txt"), format!("{} 0 {}\n0 {} {}\n0 0 1\n", K.fx, K.cx, K.fy, K.cy))
            .unwrap();
    }

    /// The same three frames as nerfstudio: OpenGL camera axes, global intrinsics.
    fn nerfstudio(dir: &Path, extra: impl Fn(&mut Value)) -> PathBuf {
        std::fs::create_dir_all(dir.join("rgb")).unwrap();
        std::fs::create_dir_all(dir.join("depth")).unwrap();
        let mut frames = Vec::new();
        for f in 0..3 {
            let name = format!("frame-{f:06}");
            write_png(
                &dir.join(format!("rgb/{name}.png")),
                W,
                H,
                png::ColorType::Rgb,
                png::BitDepth::Eight,
                &rgb_of(f),
            );
            write_png(
                &dir.join(format!("depth/{name}.png")),
                W,
                H,
                png::ColorType::Grayscale,
                png::BitDepth::Sixteen,
                &depth_bytes(f),
            );
            let gl = pose_of(f).matrix() * Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0));
            let rows: Vec<Vec<f64>> = (0..4).map(|r| (0..4).map(|c| gl[(r, c)]).collect()).collect();
            frames.push(json!({"file_path": format!("rgb/{name}.png"), "depth_file_path": format!("depth/{name}.png"), "transform_matrix": rows}));
        }
        let mut root = json!({"fl_x": K.fx, "fl_y": K.fy, "cx": K.cx, "cy": K.cy, "w": W, "h": H, "camera_model": "OPENCV",
            "k1": 0.0, "frames": frames});
        extra(&mut root);
        let path = dir.join("transforms.json");
        std::fs::write(&path, serde_json::to_string_pretty(&root).unwrap()).unwrap();
        path
    }

    fn close(a: &Pose, b: &Pose) -> bool {
        (a.matrix() - b.matrix()).abs().max() < 1e-12
    }

    fn refusal(path: &Path, options: &CaptureOptions) -> String {
        match CaptureIndex::open(path, options).and_then(|c| c.load()) {
            Ok(_) => panic!("{} was accepted", path.display()),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn a_seven_scenes_folder_loads_poses_intrinsics_depth_and_colour() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("chess/seq-01");
        seven_scenes(&dir);
        let cap = read_capture(&dir, &CaptureOptions::default()).unwrap();
        assert_eq!(cap.id, "chess/seq-01");
        assert_eq!(cap.skipped_non_finite, 0);
        assert_eq!(cap.frames.len(), 3);
        for (f, fr) in cap.frames.iter().enumerate() {
            assert_eq!(fr.name, format!("frame-{f:06}"));
            assert!(close(&fr.pose, &pose_of(f)), "frame {f}");
            assert_eq!(fr.intrinsics, K);
            assert_eq!(fr.rgb, rgb_of(f));
            assert_eq!(fr.depth.len(), (W * H) as usize);
            assert_eq!(fr.depth[3], 0.0, "0 is no measurement");
            assert_eq!(fr.depth[5], 0.0, "the sentinel is no measurement");
            for p in [0, 7, 191] {
                assert_eq!(fr.depth[p], (raw_depth(f, p) as f64 * 0.001) as f32, "frame {f} pixel {p}");
            }
        }
        // Without the sentinel, 65535 mm is a (far) measurement; a caller's scale wins.
        let opts = CaptureOptions { invalid_depth: None, depth_scale: Some(0.0002), ..Default::default() };
        let fr = CaptureIndex::open(&dir, &opts).unwrap().load_frame(1).unwrap();
        assert_eq!(fr.depth[5], (65535.0 * 0.0002) as f32);
    }

    #[test]
    fn nerfstudio_poses_turn_from_opengl_to_opencv_axes() {
        let dir = tempfile::tempdir().unwrap();
        let path = nerfstudio(dir.path(), |root| {
            root["frames"][0]["transform_matrix"] =
                json!([[1.0, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, 1.5], [0.0, 0.0, 1.0, -2.0], [0.0, 0.0, 0.0, 1.0]]);
        });
        let idx = CaptureIndex::open(&path, &CaptureOptions::default()).unwrap();
        assert_eq!(idx.format, CaptureFormat::Nerfstudio);
        let pose = idx.frames[0].pose;
        // An identity OpenGL camera looks down world −Z with its image up along world +Y.
        assert!((pose.rotation * Vector3::z() - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-15);
        assert!((pose.rotation * Vector3::y() - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-15);
        assert_eq!(pose.origin(), Point3::new(0.5, 1.5, -2.0));
    }

    #[test]
    fn both_layouts_load_the_same_frames() {
        let root = tempfile::tempdir().unwrap();
        seven_scenes(&root.path().join("seven"));
        let ns = nerfstudio(&root.path().join("ns"), |_| {});
        let a = read_capture(&root.path().join("seven"), &CaptureOptions::default()).unwrap();
        // The folder and its transforms.json are the same capture.
        let b = read_capture(&ns, &CaptureOptions::default()).unwrap();
        assert_eq!(b, read_capture(&root.path().join("ns"), &CaptureOptions::default()).unwrap());
        assert_eq!(a.frames.len(), b.frames.len());
        for (x, y) in a.frames.iter().zip(&b.frames) {
            assert_eq!(x.name, y.name);
            assert!(close(&x.pose, &y.pose), "{}", x.name);
            assert_eq!((x.intrinsics, &x.rgb, &x.depth), (y.intrinsics, &y.rgb, &y.depth));
        }
    }

    #[test]
    fn nerfstudio_depth_scale_and_per_frame_intrinsics() {
        let dir = tempfile::tempdir().unwrap();
        let path = nerfstudio(dir.path(), |root| {
            root["depth_unit_scale_factor"] = json!(0.00025);
            root["frames"][2]["fl_x"] = json!(20.0);
            root["frames"][2]["cy"] = json!(5.5);
        });
        let cap = read_capture(&path, &CaptureOptions::default()).unwrap();
        assert_eq!(cap.frames[0].depth[0], (500.0 * 0.00025) as f32);
        assert_eq!(cap.frames[0].intrinsics, K);
        assert_eq!(cap.frames[2].intrinsics, Intrinsics { fx: 20.0, cy: 5.5, ..K });
        // The caller's scale wins over the file's.
        let opts = CaptureOptions { depth_scale: Some(0.001), ..Default::default() };
        assert_eq!(CaptureIndex::open(&path, &opts).unwrap().load_frame(0).unwrap().depth[0], 0.5);
    }

    #[test]
    fn non_finite_poses_are_skipped_and_counted() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("scan");
        seven_scenes(&dir);
        // BundleFusion's lost-tracking frames: no images needed, they are skipped before.
        std::fs::write(dir.join("frame-000003.pose.txt"), "-inf -inf -inf -inf\n".repeat(4)).unwrap();
        std::fs::write(dir.join("frame-000004.pose.txt"), "-1.#INF 0 0 0\n".repeat(4)).unwrap();
        let cap = read_capture(&dir, &CaptureOptions::default()).unwrap();
        assert_eq!(cap.frames.len(), 3);
        assert_eq!(cap.skipped_non_finite, 2);
    }

    #[test]
    fn bad_seven_scenes_inputs_are_refused_by_file_and_frame() {
        let root = tempfile::tempdir().unwrap();
        let fresh = |name: &str| {
            let dir = root.path().join(name);
            seven_scenes(&dir);
            dir
        };
        let opts = CaptureOptions::default();

        let dir = fresh("no_depth");
        std::fs::remove_file(dir.join("frame-000001.depth.png")).unwrap();
        let e = refusal(&dir, &opts);
        assert!(
            e.contains("frame frame-000001: the frame has no depth") && e.contains("frame-000001.depth.png"),
            "{e}"
        );

        let dir = fresh("short_pose");
        std::fs::write(dir.join("frame-000002.pose.txt"), "1 0 0 0\n0 1 0 0\n0 0 1 0\n").unwrap();
        let e = refusal(&dir, &opts);
        assert!(e.contains("frame-000002.pose.txt: a pose is a 4x4 matrix, 16 numbers; this file has 12"), "{e}");

        let dir = fresh("not_rigid");
        std::fs::write(dir.join("frame-000000.pose.txt"), "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
        let e = refusal(&dir, &opts);
        assert!(e.contains("frame-000000.pose.txt: the rotation block is not a rotation"), "{e}");

        let dir = fresh("not_an_image");
        std::fs::write(dir.join("frame-000001.color.png"), "hello").unwrap();
        let e = refusal(&dir, &opts);
        assert!(e.contains("frame frame-000001") && e.contains("neither a PNG nor a JPEG"), "{e}");

        let dir = fresh("eight_bit_depth");
        let grey = vec![9u8; (W * H) as usize];
        write_png(&dir.join("frame-000002.depth.png"), W, H, png::ColorType::Grayscale, png::BitDepth::Eight, &grey);
        let e = refusal(&dir, &opts);
        assert!(
            e.contains("frame frame-000002")
                && e.contains("depth must be a 16-bit greyscale PNG, this one is 8-bit greyscale"),
            "{e}"
        );

        let dir = fresh("exr_depth");
        std::fs::write(dir.join("frame-000000.depth.png"), b"v/1\x01 not a png").unwrap();
        let e = refusal(&dir, &opts);
        assert!(e.contains("frame-000000.depth.png: not a PNG; depth must be a 16-bit greyscale PNG"), "{e}");

        let dir = fresh("half_depth");
        let half: Vec<u8> = (0..(W * H / 4) as usize).flat_map(|_| 1000u16.to_be_bytes()).collect();
        write_png(
            &dir.join("frame-000001.depth.png"),
            W / 2,
            H / 2,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            &half,
        );
        let e = refusal(&dir, &opts);
        assert!(e.contains("frame frame-000001: depth image") && e.contains("is 8x6 and colour 16x12"), "{e}");

        let dir = fresh("no_intrinsics");
        std::fs::remove_file(dir.join("camera-intrinsics.txt")).unwrap();
        let e = refusal(&dir, &opts);
        assert!(e.contains("no_intrinsics: missing intrinsics: no camera-intrinsics.txt"), "{e}");
        // The caller's intrinsics fill in; 7-Scenes' own are for 640x480, so these frames refuse them.
        let with = CaptureOptions { intrinsics: Some(K), ..Default::default() };
        assert_eq!(read_capture(&dir, &with).unwrap().frames[0].intrinsics, K);
        let seven = CaptureOptions { intrinsics: Some(SEVEN_SCENES_INTRINSICS), ..Default::default() };
        let e = refusal(&dir, &seven);
        assert!(e.contains("frame frame-000000: colour image") && e.contains("the intrinsics say 640x480"), "{e}");

        let e = refusal(&root.path().join("nothing_here"), &opts);
        assert!(e.contains("no such capture file or folder"), "{e}");
        std::fs::create_dir(root.path().join("empty")).unwrap();
        let e = refusal(&root.path().join("empty"), &opts);
        assert!(e.contains("neither a transforms.json nor frame-*.pose.txt"), "{e}");
    }

    #[test]
    fn bad_nerfstudio_inputs_are_refused_by_file_and_frame() {
        let root = tempfile::tempdir().unwrap();
        let opts = CaptureOptions::default();
        let case = |name: &str, spoil: &dyn Fn(&mut Value)| refusal(&nerfstudio(&root.path().join(name), spoil), &opts);

        let e =
            case("no_depth", &|r: &mut Value| drop(r["frames"][1].as_object_mut().unwrap().remove("depth_file_path")));
        assert!(
            e.contains("transforms.json: frames[1].depth_file_path (frame frame-000001): the frame has no depth"),
            "{e}"
        );

        let e =
            case("three_rows", &|r: &mut Value| drop(r["frames"][2]["transform_matrix"].as_array_mut().unwrap().pop()));
        assert!(e.contains("frames[2].transform_matrix (frame frame-000002): must be 4 rows of 4 numbers"), "{e}");

        let e = case("no_intrinsics", &|r: &mut Value| {
            for k in ["fl_x", "fl_y", "cx", "cy", "w", "h"] {
                r.as_object_mut().unwrap().remove(k);
            }
        });
        assert!(e.contains("frames[0] (frame frame-000000): missing intrinsics: no fl_x"), "{e}");

        let e = case("no_fl_y", &|r: &mut Value| drop(r.as_object_mut().unwrap().remove("fl_y")));
        assert!(e.contains("frames[0] (frame frame-000000): missing intrinsics: fl_y"), "{e}");

        let e = case("distorted", &|r: &mut Value| r["k1"] = json!(0.1));
        assert!(e.contains("k1: the images are distorted"), "{e}");

        let e = case("missing_image", &|r: &mut Value| r["frames"][0]["file_path"] = json!("rgb/nope.png"));
        assert!(e.contains("frames[0]: frame nope: colour image") && e.contains("does not exist"), "{e}");

        let dir = root.path().join("text_image");
        let path = nerfstudio(&dir, |_| {});
        std::fs::write(dir.join("rgb/frame-000000.png"), "GIF89a").unwrap();
        let e = refusal(&path, &opts);
        assert!(e.contains("frame frame-000000") && e.contains("neither a PNG nor a JPEG"), "{e}");
        for e in [e] {
            assert!(!e.contains("Some(") && !e.contains("[\""), "{e}");
        }
    }
}
