//! The command line for people: every subcommand and argument has help text, no Rust debug
//! formatting in help, and `splat` renders a recorded step of a pipeline's output with one
//! command.

mod common;

const SUBCOMMANDS: &[&str] = &[
    "run",
    "export-scene",
    "episodes",
    "simulate",
    "project",
    "stq",
    "gaussians",
    "render",
    "quality",
    "encode",
    "targets",
    "fuse",
    "pretrain",
    "splat",
    "embed",
    "report",
    "verify",
    "release",
    "slurm",
    "inspect",
    "schema list",
    "schema show",
    "schema validate",
];

#[test]
fn every_argument_has_help_text_and_no_debug_formatting() {
    for sub in SUBCOMMANDS {
        let mut args: Vec<&str> = sub.split(' ').collect();
        args.push("--help");
        let out = common::unitedvln(&args);
        common::ok(&out);
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        for bad in ["Some(", "None", "[\"", "[`", "`]"] {
            assert!(!text.contains(bad), "`{sub} --help` shows {bad}: {text}");
        }
        // In long help each argument is a line `  --name <V>` or `  <NAME>` followed by an
        // indented description line; possible values come as `- value: text`.
        let lines: Vec<&str> = text.lines().collect();
        for (i, l) in lines.iter().enumerate() {
            let t = l.trim_start();
            let is_arg = (t.starts_with("--") || t.starts_with('<') || t.starts_with("-h")) && l.starts_with("  ");
            if is_arg && !t.contains("  ") {
                let next = lines.get(i + 1).map(|n| n.trim()).unwrap_or("");
                assert!(!next.is_empty(), "`{sub}`: {t} has no help text:\n{text}");
            }
            if let Some(v) = t.strip_prefix("- ") {
                assert!(v.contains(':'), "`{sub}`: value {v} has no help text:\n{text}");
            }
        }
    }
}

#[test]
fn splat_renders_a_recorded_step_from_a_dataset_directory() {
    let dir = tempfile::tempdir().unwrap();
    let cfg =
        common::TINY.replace("shards = 1", "shards = 2").replace("episodes_per_scene = 1", "episodes_per_scene = 2");
    let p = common::write_pipeline(dir.path(), "tiny.toml", &cfg);
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    let stages = ["episodes", "simulate", "project", "stq", "gaussians"];
    for s in stages {
        common::ok(&common::unitedvln(&[s, p.to_str().unwrap(), "--out", o]));
    }
    let g = out.join("gaussians");
    let gs = g.to_str().unwrap();
    let views = dir.path().join("views");
    // Without an episode, the error lists some.
    let r = common::unitedvln(&["splat", "--gaussians", gs, "--out", views.to_str().unwrap()]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr).to_string();
    assert!(err.contains("--episode") && err.contains("simhouse-1-000-ep00"), "{err}");
    let episode = "simhouse-1-000-ep001";
    // Without a step, the part's every step would be drawn on top of each other: refused.
    let r = common::unitedvln(&["splat", "--gaussians", gs, "--episode", episode, "--out", views.to_str().unwrap()]);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stderr).contains("--step"), "{}", String::from_utf8_lossy(&r.stderr));
    // Step 1 of the episode on the CPU, with the given cameras (default: the candidates).
    let splat_step = |cameras: &[&str], out: &std::path::Path| {
        let mut args = vec!["splat", "--gaussians", gs, "--episode", episode, "--step", "1", "--device", "cpu"];
        args.extend_from_slice(cameras);
        args.extend_from_slice(&["--out", out.to_str().unwrap()]);
        common::unitedvln(&args)
    };
    let ok = splat_step(&["--cameras", "recorded"], &views);
    common::ok(&ok);
    let listing = String::from_utf8_lossy(&ok.stdout).to_string();
    assert!(listing.contains("view-011.png: recorded view 11"), "{listing}");
    // The recorded views of a step are well covered by its own Gaussians: not one flat colour.
    let (rgb, w, h) = unitedvln::encoder::files::read_png(&views.join("view-000.png")).unwrap();
    assert_eq!((w, h), (32, 32));
    let distinct: std::collections::BTreeSet<[u8; 3]> = rgb.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    assert!(distinct.len() > 50, "a meaningful view, not one colour: {} colours", distinct.len());
    let ok = splat_step(&[], &dir.path().join("cands"));
    common::ok(&ok);
    assert!(String::from_utf8_lossy(&ok.stdout).contains("candidate 0"), "default cameras are the candidates");
}

/// A run says where it computes once, not once for each stage and shard that asks for a
/// device ("1 row", not "1 rows"), and on a machine with no desktop session (no
/// `XDG_RUNTIME_DIR`: a cluster node, CI) Mesa's device-select layer prints no
/// "error: XDG_RUNTIME_DIR is invalid" lines.
#[test]
fn a_run_says_where_it_computes_once() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = include_str!("../data_samples/tiny_fuse.toml")
        .replace("shards = 1", "shards = 3")
        .replace("scenes = 1", "scenes = 2");
    let p = common::write_pipeline(dir.path(), "tiny_fuse.toml", &cfg);
    let out = dir.path().join("out");
    let mut run = common::command(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    for k in ["XDG_RUNTIME_DIR", "NODEVICE_SELECT", "MESA_VK_DEVICE_SELECT", "DRI_PRIME"] {
        run.env_remove(k);
    }
    let err = common::ok(&run.output().unwrap());
    assert!(!err.contains("XDG_RUNTIME_DIR"), "{err}");
    // Two houses of one episode each over three shards: shards 0 and 2 get one, said as such.
    assert!(err.contains("episodes/part-00000-of-00003.parquet (1 row, ") && !err.contains(" 1 rows"), "{err}");
    // encode, targets and fuse load the encoder, render and fuse open a splatter: three shards each.
    for what in ["encoding on ", "splatting on "] {
        let said = err.lines().filter(|l| l.contains(what)).count();
        assert_eq!(said, 1, "'{what}…' once a run, said {said} times:\n{err}");
    }
}
