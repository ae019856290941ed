//! `hbl env list|run|render` run as the built binary: output shapes, action files, images,
//! and clear errors with exit code 2 for bad input.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

fn hbl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hbl"))
        .args(args)
        .output()
        .expect("hbl runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn json_lines(o: &Output) -> Vec<Value> {
    stdout(o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

fn fails_with(o: &Output, needles: &[&str]) {
    assert_eq!(
        o.status.code(),
        Some(2),
        "stdout {} stderr {}",
        stdout(o),
        stderr(o)
    );
    let err = stderr(o);
    assert!(err.contains("error:"), "{err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks {n:?}: {err}");
    }
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn list_names_environments_and_policies() {
    let o = hbl(&["env", "list"]);
    assert!(o.status.success());
    let out = stdout(&o);
    for name in [
        "needle:two-gates",
        "needle:random",
        "needle:file=PATH",
        "expert",
        "ou",
    ] {
        assert!(out.contains(name), "{out}");
    }
}

#[test]
fn run_json_prints_steps_and_a_summary() {
    let o = hbl(&[
        "env",
        "run",
        "--env",
        "needle:two-gates",
        "--policy",
        "expert",
        "--json",
        "--seed",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines = json_lines(&o);
    let (summary, steps) = lines.split_last().expect("lines");
    assert_eq!(summary["success"], Value::Bool(true));
    assert_eq!(summary["length"].as_u64(), Some(steps.len() as u64));
    let mut total = 0.0;
    for (i, s) in steps.iter().enumerate() {
        for key in [
            "episode",
            "step",
            "action",
            "executed_action",
            "observation",
            "sim_state",
            "reward",
            "terminated",
            "truncated",
        ] {
            assert!(s.get(key).is_some(), "step line lacks {key}: {s}");
        }
        assert_eq!(s["step"].as_u64(), Some(i as u64 + 1));
        assert_eq!(s["observation"].as_array().map(Vec::len), Some(6));
        assert!(s["sim_state"]["tip_x_px"].is_f64());
        assert!(s["sim_state"]["gate_status"].is_array());
        assert!(s["sim_state"]["in_tissue"].is_boolean());
        total += s["reward"].as_f64().expect("reward");
    }
    assert!((total - summary["return"].as_f64().expect("return")).abs() < 1e-9);
    assert_eq!(
        steps.last().expect("a step")["terminated"],
        Value::Bool(true)
    );
}

#[test]
fn run_with_an_action_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("actions.txt");
    std::fs::write(&path, "25\n# a comment\n50  # full right\n\n0\n").expect("write");
    let p = path.display().to_string();
    let o = hbl(&[
        "env",
        "run",
        "--env",
        "needle:two-gates",
        "--actions",
        &p,
        "--json",
        "--episodes",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines = json_lines(&o);
    assert_eq!(
        lines.len(),
        4,
        "3 steps, then the summary of the unfinished episode"
    );
    let executed: Vec<f64> = lines[..3]
        .iter()
        .map(|l| l["executed_action"][0].as_f64().expect("value"))
        .collect();
    assert_eq!(executed, vec![0.0, 1.0, -1.0]);
    assert_eq!(lines[0]["sim_state"]["tip_x_px"].as_f64(), Some(146.0));
    assert_eq!(lines[0]["observation"][1].as_f64(), Some(0.9));
    assert_eq!(lines[3]["complete"], Value::Bool(false));
    assert_eq!(lines[3]["length"].as_u64(), Some(3));

    // Out of range and non-numeric entries name the file and line.
    std::fs::write(&path, "25\n51\n").expect("write");
    fails_with(
        &hbl(&["env", "run", "--env", "needle:two-gates", "--actions", &p]),
        &[&format!("{p}:2"), "out of range"],
    );
    std::fs::write(&path, "25\n\nleft\n").expect("write");
    fails_with(
        &hbl(&["env", "run", "--env", "needle:two-gates", "--actions", &p]),
        &[&format!("{p}:3"), "\"left\""],
    );
}

#[test]
fn run_table_modes_and_episodes() {
    let o = hbl(&[
        "env",
        "run",
        "--env",
        "needle:random",
        "--policy",
        "ou:expert",
        "--episodes",
        "2",
        "--mode",
        "mixed",
        "--size",
        "64",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("episode 0: return") && out.contains("episode 1: return"),
        "{out}"
    );
    assert!(
        out.lines().next().is_some_and(|h| h.contains("reward")),
        "{out}"
    );

    let o = hbl(&[
        "env",
        "run",
        "--env",
        "needle:two-gates",
        "--policy",
        "random",
        "--episodes",
        "2",
        "--json",
    ]);
    let summaries: Vec<Value> = json_lines(&o)
        .into_iter()
        .filter(|l| l.get("return").is_some())
        .collect();
    assert_eq!(summaries.len(), 2);
    assert_ne!(summaries[0]["seed"], summaries[1]["seed"]);
}

#[test]
fn run_rejects_bad_arguments() {
    fails_with(
        &hbl(&["env", "run", "--env", "needle:nope", "--policy", "random"]),
        &["needle:nope", "needle:two-gates"],
    );
    fails_with(
        &hbl(&[
            "env",
            "run",
            "--env",
            "needle:two-gates",
            "--policy",
            "greedy",
        ]),
        &["greedy"],
    );
    fails_with(
        &hbl(&[
            "env",
            "run",
            "--env",
            "needle:two-gates",
            "--policy",
            "random",
            "--mode",
            "rgb",
        ]),
        &["rgb"],
    );
    fails_with(
        &hbl(&[
            "env",
            "run",
            "--env",
            "needle:two-gates",
            "--policy",
            "random",
            "--mode",
            "image",
            "--size",
            "15",
        ]),
        &["15"],
    );
    let o = hbl(&["env", "run", "--env", "needle:two-gates"]);
    assert_eq!(o.status.code(), Some(2), "needs --actions or --policy");

    let dir = tempfile::tempdir().expect("tempdir");
    let level = dir.path().join("level.txt");
    std::fs::write(
        &level,
        "Dimensions: 1920,1080\nGates: 1\nGatePos: 0.4,0.5,1.57\nGateX: 1,2,3\nGateY: 1,2,3\n",
    )
    .expect("write");
    let env = format!("needle:file={}", level.display());
    fails_with(
        &hbl(&["env", "run", "--env", &env, "--policy", "random"]),
        &[&format!("{}:4", level.display()), "4"],
    );
}

#[test]
fn render_writes_png_and_gif() {
    let dir = tempfile::tempdir().expect("tempdir");
    let png = dir.path().join("start.png");
    let o = hbl(&[
        "env",
        "render",
        "--env",
        "needle:two-gates",
        "--out",
        &png.display().to_string(),
        "--size",
        "64",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Pillow reads what hbl wrote: the size, the mode and a known pixel.
    let png_read = crate::common::python_with(
        &[],
        "import sys; from PIL import Image; im = Image.open(sys.argv[1]); \
         print(im.format, im.mode, im.size, im.getpixel((0, 63)))",
        &[&png.display().to_string()],
    );
    assert_eq!(
        png_read.trim(),
        "PNG RGB (64, 64) (99, 153, 174)",
        "a 64 px RGB PNG whose bottom-left corner is the background"
    );

    let gif = dir.path().join("episode.gif");
    let o = hbl(&[
        "env",
        "render",
        "--env",
        "needle:random",
        "--seed",
        "2",
        "--out",
        &gif.display().to_string(),
        "--size",
        "32",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Several frames, each shown for the control period (needle: 200 ms), looping for ever.
    let gif_read = crate::common::python_with(
        &[],
        "import sys; from PIL import Image; im = Image.open(sys.argv[1]); \
         print(im.format, im.size, im.n_frames > 1, im.info['duration'], im.info['loop'])",
        &[&gif.display().to_string()],
    );
    assert_eq!(gif_read.trim(), "GIF (32, 32) True 200 0");

    let bad = dir.path().join("x.bmp").display().to_string();
    fails_with(
        &hbl(&["env", "render", "--env", "needle:two-gates", "--out", &bad]),
        &[".png or .gif"],
    );
    assert!(!Path::new(&bad).exists());
}
