//! `unitedvln embed`: PNG or JPEG files or an already-normalised NCHW .npy batch in, an
//! `embeddings` Parquet out, so the encoder can be checked against any CLIP implementation.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array};
use candle_core::Tensor;

use super::clip::l2_normalise;
use super::preprocess::clip_preprocess;
use super::{ClipVision, PatchFeatures};
use crate::dataset::arrays::{fixed_size_list, list, spec_type};
use crate::dataset::{self, PartWriter};

/// Pillow's `Image.alpha_composite` of one RGBA pixel over opaque white, which is what
/// transformers' CLIPImageProcessor does to every image that is not RGB (`convert_to_rgb`):
/// the same integer arithmetic (7 extra bits, rounded divisions by 255), so the bytes match.
pub fn composite_on_white(r: u8, g: u8, b: u8, a: u8) -> [u8; 3] {
    if a == 0 {
        return [255, 255, 255];
    }
    const PRECISION_BITS: u32 = 7;
    let a = a as u32;
    let blend = 255 * (255 - a);
    let outa255 = a * 255 + blend;
    let coef1 = a * 255 * 255 * (1 << PRECISION_BITS) / outa255;
    let coef2 = 255 * (1 << PRECISION_BITS) - coef1;
    let div255 = |v: u32| ((v >> 8) + v) >> 8;
    let mix = |c: u8| (div255(c as u32 * coef1 + 255 * coef2 + (0x80 << PRECISION_BITS)) >> PRECISION_BITS) as u8;
    [mix(r), mix(g), mix(b)]
}

/// Decodes an 8-bit PNG to RGB. Images with alpha (RGBA, grey + alpha, palettes with
/// transparency) are composited onto white as CLIPImageProcessor does; dropping alpha would
/// keep the colours under transparent pixels, which transformers never sees.
pub fn read_png(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| anyhow!("{}: not a readable PNG: {e}", path.display()))?;
    let mut buf = vec![0; reader.output_buffer_size().ok_or_else(|| anyhow!("{}: image too large", path.display()))?];
    let info = reader.next_frame(&mut buf).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf[..w * h * 3].to_vec(),
        png::ColorType::Rgba => {
            buf[..w * h * 4].chunks(4).flat_map(|p| composite_on_white(p[0], p[1], p[2], p[3])).collect()
        }
        png::ColorType::Grayscale => buf[..w * h].iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => {
            buf[..w * h * 2].chunks(2).flat_map(|p| composite_on_white(p[0], p[0], p[0], p[1])).collect()
        }
        png::ColorType::Indexed => bail!("{}: palette PNG left unexpanded", path.display()),
    };
    Ok((rgb, w, h))
}

/// Decodes a baseline or progressive JPEG to RGB (greyscale and CMYK converted).
pub fn read_jpeg(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(zune_core::bytestream::ZCursor::new(&bytes), options);
    let rgb = decoder.decode().map_err(|e| anyhow!("{}: not a readable JPEG: {e}", path.display()))?;
    let info = decoder.info().ok_or_else(|| anyhow!("{}: JPEG without a frame header", path.display()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    if rgb.len() != w * h * 3 {
        bail!("{}: decoded {} bytes for a {w}x{h} RGB image", path.display(), rgb.len());
    }
    Ok((rgb, w, h))
}

/// PNG or JPEG, told apart by their first bytes (not the file name).
pub fn read_image(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    let mut head = [0u8; 8];
    let n = std::io::Read::read(
        &mut std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?,
        &mut head,
    )
    .with_context(|| format!("reading {}", path.display()))?;
    match &head[..n] {
        [0x89, b'P', b'N', b'G', ..] => read_png(path),
        [0xFF, 0xD8, 0xFF, ..] => read_jpeg(path),
        _ => bail!("{}: neither a PNG nor a JPEG", path.display()),
    }
}

/// Whether a file name is one `embed` picks up from a directory.
fn is_image_name(f: &Path) -> bool {
    f.extension().is_some_and(|x| ["png", "jpg", "jpeg"].iter().any(|e| x.eq_ignore_ascii_case(e)))
}

/// The image files named, or the PNG and JPEG files in the directories named (sorted by name).
pub fn image_files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| is_image_name(f))
                .collect();
            files.sort();
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    if out.is_empty() {
        let names: Vec<String> = inputs.iter().map(|p| p.display().to_string()).collect();
        bail!("embed: no PNG or JPEG images in {}", names.join(", "));
    }
    Ok(out)
}

/// Embeds `names` with their (B, 3, S, S) normalised batch and writes the Parquet.
pub fn embed_batch(
    enc: &ClipVision,
    names: &[String],
    pixels: &Tensor,
    patch_grid: Option<PatchFeatures>,
    out: &Path,
) -> Result<()> {
    let o = enc.forward(pixels)?;
    let n = names.len();
    let emb: Vec<f32> = l2_normalise(&o.image_embeds)?.flatten_all()?.to_vec1()?;
    let pooled: Vec<f32> = o.pooled.flatten_all()?.to_vec1()?;
    let spec = dataset::spec("embeddings")?;
    let (pe, hd) = (enc.config.projection, enc.config.hidden);
    let mut writer = PartWriter::create_sized(out, spec, &[("embedding", pe as i32), ("pooled", hd as i32)], 1 << 12)?;
    let grid: ArrayRef = match patch_grid {
        Some(kind) => {
            let g: Vec<f32> = enc.patch_grid(&o, kind)?.flatten_all()?.to_vec1()?;
            let per = g.len() / n.max(1);
            list(spec_type(spec, "patch_grid"), &vec![per; n], Arc::new(Float32Array::from(g)))?
        }
        None => arrow::array::new_null_array(spec_type(spec, "patch_grid"), n),
    };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from_iter_values(0..n as u32)),
        Arc::new(StringArray::from_iter_values(names.iter())),
        fixed_size_list(writer.schema().field_with_name("embedding")?.data_type(), Arc::new(Float32Array::from(emb)))?,
        fixed_size_list(writer.schema().field_with_name("pooled")?.data_type(), Arc::new(Float32Array::from(pooled)))?,
        grid,
    ];
    writer.write(&RecordBatch::try_new(writer.schema(), columns)?)?;
    writer.finish()?;
    Ok(())
}

/// PNG or JPEG files → preprocessed batch.
pub fn load_images(enc: &ClipVision, files: &[PathBuf]) -> Result<(Vec<String>, Tensor)> {
    let mut pixels = Vec::new();
    let mut names = Vec::new();
    for f in files {
        let (rgb, w, h) = read_image(f)?;
        if w.min(h) < 2 {
            bail!("{}: a {w}x{h} image is too small", f.display());
        }
        pixels.extend(clip_preprocess(&rgb, w, h, enc.config.image));
        names.push(f.file_name().unwrap_or_default().to_string_lossy().to_string());
    }
    Ok((names, enc.batch(pixels, files.len())?))
}

/// An already-normalised (B, 3, S, S) float32 .npy batch.
pub fn load_npy(enc: &ClipVision, path: &Path) -> Result<(Vec<String>, Tensor)> {
    let t = Tensor::read_npy(path)
        .map_err(|e| anyhow!("{}: not a readable .npy: {e}", path.display()))?
        .to_dtype(candle_core::DType::F32)?;
    let s = enc.config.image;
    match t.dims() {
        [b, 3, h, w] if *h == s && *w == s => Ok(((0..*b).map(|i| format!("npy[{i}]")).collect(), t)),
        dims => {
            let shape: Vec<String> = dims.iter().map(|d| d.to_string()).collect();
            bail!(
                "{}: shape ({}), the encoder wants (B, 3, {s}, {s}) already normalised",
                path.display(),
                shape.join(", ")
            )
        }
    }
}
