//! Texture images: PNG and JPEG decoded to RGBA8, told apart by their first bytes.
//!
//! Unlike the encoder's readers (which composite alpha onto white for CLIP), a texture keeps
//! its colours under transparent texels: the renderer ignores alpha.

use anyhow::{anyhow, bail, Result};

use super::{Texture, Wrap};

const PNG_MAGIC: &[u8] = b"\x89PNG\r\n\x1a\n";

/// Decodes PNG or JPEG bytes; `what` names the image in errors (a file, "image 3 of the GLB").
pub fn decode(bytes: &[u8], what: &str, wrap_s: Wrap, wrap_t: Wrap) -> Result<Texture> {
    let (rgba, width, height) = if bytes.starts_with(PNG_MAGIC) {
        decode_png(bytes).map_err(|e| anyhow!("{what}: not a readable PNG: {e}"))?
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        decode_jpeg(bytes).map_err(|e| anyhow!("{what}: not a readable JPEG: {e}"))?
    } else {
        bail!("{what}: not an image (a texture must be a PNG or a JPEG)");
    };
    if width == 0 || height == 0 {
        bail!("{what}: the image is empty ({width}x{height})");
    }
    Ok(Texture { width, height, rgba, wrap_s, wrap_t })
}

fn decode_png(bytes: &[u8]) -> Result<(Vec<u8>, usize, usize)> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info()?;
    let mut buf = vec![0; reader.output_buffer_size().ok_or_else(|| anyhow!("image too large"))?];
    let info = reader.next_frame(&mut buf)?;
    let (w, h) = (info.width as usize, info.height as usize);
    let n = w * h;
    let rgba = match info.color_type {
        png::ColorType::Rgba => buf[..n * 4].to_vec(),
        png::ColorType::Rgb => buf[..n * 3].chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect(),
        png::ColorType::Grayscale => buf[..n].iter().flat_map(|&g| [g, g, g, 255]).collect(),
        png::ColorType::GrayscaleAlpha => buf[..n * 2].chunks_exact(2).flat_map(|p| [p[0], p[0], p[0], p[1]]).collect(),
        png::ColorType::Indexed => bail!("palette left unexpanded"),
    };
    Ok((rgba, w, h))
}

fn decode_jpeg(bytes: &[u8]) -> Result<(Vec<u8>, usize, usize)> {
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(zune_core::bytestream::ZCursor::new(bytes), options);
    let rgb = decoder.decode().map_err(|e| anyhow!("{e}"))?;
    let info = decoder.info().ok_or_else(|| anyhow!("no frame header"))?;
    let (w, h) = (info.width as usize, info.height as usize);
    if rgb.len() != w * h * 3 {
        bail!("decoded {} bytes for a {w}x{h} RGB image", rgb.len());
    }
    Ok((rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect(), w, h))
}

/// Encodes 8-bit RGB as PNG (for exported textures).
pub fn encode_png_rgb(rgb: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header()?;
        writer.write_image_data(rgb)?;
    }
    Ok(out)
}
