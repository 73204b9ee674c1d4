//! PSNR, SSIM and L1 against closed forms and the 3DGS formulas run in PyTorch
//! (tools/metrics_golden.py).

use unitedvln::metrics::{coverage, l1, psnr, ssim};

#[test]
fn identical_images_give_infinite_psnr_and_unit_ssim() {
    let img: Vec<f32> = (0..24 * 20 * 3).map(|i| ((i * 37) % 101) as f32 / 100.0).collect();
    assert!(psnr(&img, &img).is_infinite());
    assert!((ssim(&img, &img, 24, 20, 3) - 1.0).abs() < 1e-12);
    assert_eq!(l1(&img, &img), 0.0);
}

#[test]
fn psnr_of_a_constant_offset_is_closed_form() {
    let a = vec![0.25f32; 300];
    let b = vec![0.35f32; 300];
    // MSE = 0.01 → 20 dB.
    assert!((psnr(&a, &b) - 20.0).abs() < 1e-5);
    assert!((l1(&a, &b) - 0.1).abs() < 1e-6);
}

#[test]
fn noisy_pair_matches_pytorch() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/metrics");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{dir}/pair.json")).unwrap()).unwrap();
    let bytes = std::fs::read(format!("{dir}/pair.bin")).unwrap();
    let vals: Vec<f32> = bytes.chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let (w, h) = (meta["width"].as_u64().unwrap() as usize, meta["height"].as_u64().unwrap() as usize);
    let (a, b) = vals.split_at(w * h * 3);
    assert!((psnr(a, b) - meta["psnr"].as_f64().unwrap()).abs() < 1e-9);
    // The 3DGS code builds its window in float32 (torch.Tensor), ours is f64: ~1e-6 apart.
    assert!(
        (ssim(a, b, w, h, 3) - meta["ssim"].as_f64().unwrap()).abs() < 1e-5,
        "{} vs {}",
        ssim(a, b, w, h, 3),
        meta["ssim"]
    );
    assert!((l1(a, b) - meta["l1"].as_f64().unwrap()).abs() < 1e-9);
}

#[test]
fn coverage_counts_alpha_above_half() {
    assert_eq!(coverage(&[0.0, 0.4, 0.5, 0.51, 1.0]), 0.4);
}
