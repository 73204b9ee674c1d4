//! Other tools' files: Parquet as pyarrow writes it (snappy by default, and gzip, lz4, zstd,
//! uncompressed), PNGs with transparency composited as transformers' CLIPImageProcessor does,
//! JPEGs decoded as Pillow does, and a Hugging Face config.json beside the weights. The
//! fixtures come from tools/interop_golden.py (pyarrow, Pillow).

mod common;

use std::path::{Path, PathBuf};

use arrow::array::{Float32Array, StringArray, UInt32Array, UInt8Array};
use unitedvln::dataset::{self, column, open_part};
use unitedvln::encoder::files::{read_image, read_jpeg, read_png};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/interop").join(name)
}

#[test]
fn parquet_from_pyarrow_reads_with_every_common_codec() {
    let spec = dataset::spec("point_cloud").unwrap();
    for codec in ["default", "snappy", "gzip", "lz4", "zstd", "none"] {
        let path = fixture(&format!("point_cloud_{codec}.parquet"));
        let mut rows = 0usize;
        for batch in open_part(&path, spec, 64).unwrap() {
            let batch = batch.unwrap();
            let ids = column::<StringArray>(&batch, "episode_id", &path).unwrap();
            let steps = column::<UInt32Array>(&batch, "step", &path).unwrap();
            let x = column::<Float32Array>(&batch, "x", &path).unwrap();
            let z = column::<Float32Array>(&batch, "z", &path).unwrap();
            let g = column::<UInt8Array>(&batch, "g", &path).unwrap();
            for k in 0..batch.num_rows() {
                let i = rows + k;
                assert_eq!(ids.value(k), if i < 200 { "ep-a" } else { "ep-b" }, "{codec} row {i}");
                assert_eq!(steps.value(k) as usize, i / 50);
                assert_eq!(x.value(k), i as f32 * 0.25);
                assert_eq!(z.value(k), -(i as f32) / 7.0);
                assert_eq!(g.value(k) as usize, (i * 7) % 256);
            }
            rows += batch.num_rows();
        }
        assert_eq!(rows, 300, "{codec}");
        let v = common::unitedvln(&["schema", "validate", path.to_str().unwrap(), "--dataset", "point_cloud"]);
        common::ok(&v);
    }
}

#[test]
fn a_damaged_page_names_the_file() {
    // The data pages of a snappy part, damaged: the error says which file.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("part.parquet");
    let mut bytes = std::fs::read(fixture("point_cloud_snappy.parquet")).unwrap();
    for b in &mut bytes[200..1200] {
        *b = 0xA5;
    }
    std::fs::write(&path, &bytes).unwrap();
    let err = match open_part(&path, dataset::spec("point_cloud").unwrap(), 64) {
        Err(e) => format!("{e:#}"),
        Ok(reader) => reader.filter_map(|b| b.err()).map(|e| format!("{e:#}")).next().expect("a decoding error"),
    };
    assert!(err.contains("part.parquet"), "{err}");
}

fn bytes(name: &str) -> Vec<u8> {
    std::fs::read(fixture(name)).unwrap()
}

#[test]
fn transparent_pngs_are_composited_onto_white_like_clip_image_processor() {
    for (png, want) in [("rgba.png", "rgba_clip_rgb.bin"), ("la.png", "la_clip_rgb.bin")] {
        let (rgb, w, h) = read_png(&fixture(png)).unwrap();
        assert_eq!((w, h), (37, 29));
        let want = bytes(want);
        let diff = rgb.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "{png}: {diff} bytes differ from transformers' convert_to_rgb");
        assert_eq!(rgb.len(), want.len());
    }
    // Fully transparent pixels are white, whatever colour they hold.
    let (rgb, _, _) = read_png(&fixture("rgba.png")).unwrap();
    assert!(rgb[..37 * 3].iter().all(|&v| v == 255));
}

#[test]
fn jpegs_decode_like_pillow() {
    for name in ["photo", "photo444"] {
        let (rgb, w, h) = read_jpeg(&fixture(&format!("{name}.jpg"))).unwrap();
        assert_eq!((w, h), (61, 45));
        let want = bytes(&format!("{name}_pil_rgb.bin"));
        assert_eq!(rgb.len(), want.len());
        let max = rgb.iter().zip(&want).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
        let mean =
            rgb.iter().zip(&want).map(|(a, b)| (*a as i32 - *b as i32).abs() as f64).sum::<f64>() / rgb.len() as f64;
        eprintln!("{name}: max |zune-jpeg - Pillow| = {max}, mean {mean:.3}");
        // libjpeg-turbo (Pillow) and zune-jpeg round the IDCT and the chroma upsampling
        // differently: measured at most 4 levels, mean 0.37, on 4:2:0; exact-ish on 4:4:4.
        assert!(max <= 4 && mean < 0.5, "{name}: max {max}, mean {mean}");
    }
    // Told apart by content, not name.
    let dir = tempfile::tempdir().unwrap();
    let renamed = dir.path().join("photo.png");
    std::fs::copy(fixture("photo.jpg"), &renamed).unwrap();
    assert_eq!(read_image(&renamed).unwrap(), read_jpeg(&fixture("photo.jpg")).unwrap());
    let not = dir.path().join("x.jpg");
    std::fs::write(&not, b"GIF89a").unwrap();
    assert!(format!("{:#}", read_image(&not).unwrap_err()).contains("neither a PNG nor a JPEG"));
}

#[test]
fn embed_reads_jpeg_and_rgba_and_the_config_json_beside_the_weights() {
    let dir = tempfile::tempdir().unwrap();
    // A tiny random model saved as safetensors with Hugging Face names, and its config.json.
    let weights = dir.path().join("model.safetensors");
    std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/clip/model.safetensors"), &weights)
        .unwrap();
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/clip/meta.json")).unwrap(),
    )
    .unwrap();
    let c = &meta["config"];
    let hf = serde_json::json!({
        "architectures": ["CLIPModel"],
        "projection_dim": c["projection"],
        "vision_config": {
            "hidden_size": c["hidden"], "intermediate_size": c["intermediate"],
            "num_hidden_layers": c["layers"], "num_attention_heads": c["heads"],
            "patch_size": c["patch"], "image_size": c["image"], "hidden_act": "quick_gelu"
        }
    });
    let images = dir.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    std::fs::copy(fixture("photo.jpg"), images.join("a.jpg")).unwrap();
    std::fs::copy(fixture("rgba.png"), images.join("b.png")).unwrap();
    let out = dir.path().join("e.parquet");
    let args = [
        "embed",
        "--weights",
        weights.to_str().unwrap(),
        "--images",
        images.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    // Without the config the default ViT-B/16 does not fit the tiny weights, and the error says what to do.
    let r = common::unitedvln(&args);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("--config") && err.contains("config.json"), "{err}");
    assert!(!err.contains("[64]") && !err.contains("Some("), "no debug formatting: {err}");
    std::fs::write(dir.path().join("config.json"), hf.to_string()).unwrap();
    let log = common::ok(&common::unitedvln(&args));
    assert!(log.contains("config.json"), "{log}");
    let batches = dataset::read_part(&out, dataset::spec("embeddings").unwrap()).unwrap();
    assert_eq!(batches.iter().map(|b| b.num_rows()).sum::<usize>(), 2);
}
