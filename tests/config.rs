//! Bad pipeline files are refused with a message naming the key, a non-zero exit, and no output.

mod common;

use unitedvln::pipeline::PipelineConfig;

fn err(toml: &str) -> String {
    PipelineConfig::parse(toml, "bad.toml").unwrap_err().to_string()
}

#[test]
fn unknown_keys_are_errors_naming_the_key() {
    let e = err(&common::TINY.replace("hfov_deg = 90.0", "hfov_deg = 90.0\nfocal = 3"));
    assert!(e.contains("focal") && e.contains("bad.toml"), "{e}");
    let e = err(&format!("{}\n[renderer]\nx = 1\n", common::TINY));
    assert!(e.contains("renderer"), "{e}");
    let e = err(&common::TINY.replace("[pipeline]", "[pipeline]\nshardz = 3"));
    assert!(e.contains("shardz"), "{e}");
}

#[test]
fn non_positive_image_sizes_are_refused() {
    for (from, to, key) in [
        ("width = 32", "width = 0", "camera.width"),
        ("width = 32", "width = -4", "camera.width"),
        ("height = 32", "height = 0", "camera.height"),
    ] {
        let e = err(&common::TINY.replace(from, to));
        assert!(e.contains(key), "{to}: {e}");
    }
}

#[test]
fn hfov_of_180_or_more_is_refused() {
    for v in ["180.0", "200.0", "0.0", "-5.0"] {
        let e = err(&common::TINY.replace("hfov_deg = 90.0", &format!("hfov_deg = {v}")));
        assert!(e.contains("camera.hfov_deg"), "{v}: {e}");
    }
    assert!(PipelineConfig::parse(&common::TINY.replace("hfov_deg = 90.0", "hfov_deg = 179.0"), "ok").is_ok());
}

#[test]
fn unknown_stage_is_refused() {
    let e = err(&common::TINY.replace("\"project\"", "\"projekt\""));
    assert!(e.contains("projekt"), "{e}");
}

#[test]
fn the_cli_exits_non_zero_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let p =
        common::write_pipeline(dir.path(), "bad.toml", &common::TINY.replace("hfov_deg = 90.0", "hfov_deg = 180.0"));
    let out = dir.path().join("out");
    let o = common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("camera.hfov_deg") && stderr.contains("bad.toml"), "{stderr}");
    assert!(!out.exists(), "no output for a refused pipeline");
}

#[test]
fn shard_argument_is_checked() {
    assert!(unitedvln::pipeline::parse_shard("3/2").is_err());
    assert!(unitedvln::pipeline::parse_shard("1").is_err());
    assert_eq!(unitedvln::pipeline::parse_shard("1/4").unwrap(), (1, 4));
}

#[test]
fn every_shipped_pipeline_parses_and_names_its_world() {
    use unitedvln::pipeline::WorldKind;
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines");
    let mut kinds = Vec::new();
    for name in ["default.toml", "r2r_ce.toml", "capture.toml"] {
        let path = std::path::Path::new(dir).join(name);
        let cfg = PipelineConfig::load(&path).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        kinds.push(cfg.world.kind);
    }
    assert_eq!(kinds, [WorldKind::Simulator, WorldKind::Mesh, WorldKind::Capture]);
}

#[test]
fn world_settings_are_checked() {
    let e = err(&format!("{}\n[capture]\nholdout_every = 1\n", common::TINY));
    assert!(e.contains("capture.holdout_every"), "{e}");
    let e = err(&format!("{}\n[capture]\nintrinsics = [1.0, 2.0]\n", common::TINY));
    assert!(e.contains("capture.intrinsics"), "{e}");
    let e = err(&format!("{}\n[world]\nkind = \"mesh\"\nmax_slope_deg = 95.0\n", common::TINY));
    assert!(e.contains("world.max_slope_deg"), "{e}");
    let e = err(&format!("{}\n[world]\nkind = \"habitat\"\n", common::TINY));
    assert!(e.contains("habitat"), "{e}");
}
