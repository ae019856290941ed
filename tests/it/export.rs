//! Dataset sharing with real clients: pyarrow reads every exported Parquet file, ffprobe counts
//! every exported video's frames and finds each LeRobot frame at `from_timestamp + timestamp`
//! (LeRobot's lookup rule and tolerance), the Python `mcap` library (with its protobuf decoder)
//! reads the MCAP file, and ffprobe decodes the Annex B stream carried in it. Round trips
//! (export → import, pack → unpack) give back the same steps and frames; bad input is refused
//! with a non-zero exit and leaves nothing behind.

use std::path::Path;
use std::process::Command;

use hbl::export::{self, ImportOptions, LeRobotOptions};
use hbl::store::video::CodecProfile;
use hbl::store::{Dataset, verify};

use crate::common::{create, flip_bit, hbl, rgb_camera, write_episode};

/// A synthetic dataset of episodes with these lengths (odd ones truncated) and one H.264 camera.
fn dataset(dir: &Path, lengths: &[usize]) {
    let w = create(dir, vec![rgb_camera(CodecProfile::h264())]);
    for (i, &len) in lengths.iter().enumerate() {
        write_episode(&w, None, len, i % 2 == 0);
    }
}

/// Runs a Python script with arguments; panics with its output unless it succeeds.
fn python(script: &str, args: &[&str]) -> String {
    let out = Command::new("python3")
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("run python3 (scripts/setup.sh installs it)");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "python failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// pyarrow + ffprobe check of a LeRobot v3 directory; prints `ok FRAMES`.
const LEROBOT_CHECK: &str = r#"
import json, sys, pathlib, subprocess
import pyarrow.parquet as pq, pyarrow as pa
root = pathlib.Path(sys.argv[1])
info = json.loads((root / "meta/info.json").read_text())
assert info["codebase_version"] == "v3.0"
feats = info["features"]
plain = {k for k, f in feats.items() if f["dtype"] != "video"}
vkeys = [k for k, f in feats.items() if f["dtype"] == "video"]
for p in sorted(root.rglob("*.parquet")):
    pq.read_table(p)  # every Parquet file reads
data = pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet"))])
assert set(data.column_names) == plain, (set(data.column_names) ^ plain)
assert data.num_rows == info["total_frames"]
for k, f in feats.items():
    if f["dtype"] != "video" and f["shape"] != [1]:
        assert pa.types.is_fixed_size_list(data.schema.field(k).type), k
eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
assert len(eps) == info["total_episodes"]
tasks = pq.read_table(root / "meta/tasks.parquet")
assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
assert tasks.column("task_index").to_pylist() == [0] and tasks.column("__index_level_0__").to_pylist()[0]
ts = data.column("timestamp").to_pylist()
fi = data.column("frame_index").to_pylist()
ei = data.column("episode_index").to_pylist()
frames_per_file = {}
times = {}
for e in eps:
    assert e["dataset_to_index"] - e["dataset_from_index"] == e["length"]
    rows = range(e["dataset_from_index"], e["dataset_to_index"])
    assert all(ei[r] == e["episode_index"] for r in rows)
    assert [fi[r] for r in rows] == list(range(e["length"]))
    for r in rows:
        assert abs(ts[r] - fi[r] / info["fps"]) < 1e-6
    for k in vkeys:
        path = root / info["video_path"].format(video_key=k, chunk_index=e[f"videos/{k}/chunk_index"], file_index=e[f"videos/{k}/file_index"])
        if path not in times:
            out = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "packet=pts_time", "-of", "csv=p=0", str(path)], check=True, capture_output=True, text=True).stdout
            times[path] = [float(x) for x in out.split()]
        frames_per_file[path] = frames_per_file.get(path, 0) + e["length"]
        start = e[f"videos/{k}/from_timestamp"]
        assert abs(e[f"videos/{k}/to_timestamp"] - start - e["length"] / info["fps"]) < 1e-9
        for r in rows:
            q = start + ts[r]
            assert min(abs(t - q) for t in times[path]) < 1e-4, (path, r, q)
for path, n in frames_per_file.items():
    count = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries", "stream=nb_read_frames", "-of", "csv=p=0", str(path)], check=True, capture_output=True, text=True).stdout.strip()
    assert int(count) == n, (path, count, n)
stats = json.loads((root / "meta/stats.json").read_text())
assert "observation.state" in stats and all(k in stats for k in vkeys)
print("ok", data.num_rows, len(frames_per_file))
"#;

#[test]
fn lerobot_export_is_read_by_pyarrow_and_ffprobe_with_lerobots_timestamp_rule() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    dataset(&src, &[5, 8, 3, 6]);
    // One file per episode (tiny size caps), through the library.
    let small = tmp.path().join("le-small");
    let opts = LeRobotOptions {
        data_file_bytes: 1,
        video_file_bytes: 1,
        ..LeRobotOptions::default()
    };
    let s = export::export_lerobot(&src, &small, &opts).expect("export");
    assert_eq!(
        (s.episodes, s.frames, s.steps, s.data_files),
        (4, 26, 22, 4)
    );
    assert_eq!(s.cameras[0].mode, "remux");
    assert!(
        s.unmapped.iter().any(|n| n.field.contains("sim_state"))
            && s.unmapped.iter().any(|n| n.field.contains("truncated"))
    );
    assert_eq!(
        python(LEROBOT_CHECK, &[small.to_str().unwrap()]).trim(),
        "ok 26 4"
    );
    // Defaults (many episodes per file), through the CLI; re-encoding gives the same layout.
    for (name, extra) in [("le", None), ("le-reencode", Some("--reencode"))] {
        let out = tmp.path().join(name);
        let mut args = vec![
            "export",
            "--format",
            "lerobot",
            src.to_str().unwrap(),
            out.to_str().unwrap(),
        ];
        args.extend(extra);
        let (code, stdout, stderr) = hbl(&args);
        assert_eq!(code, 0, "{stdout}{stderr}");
        assert!(
            stdout.contains("no place in LeRobot: sim_state"),
            "{stdout}"
        );
        assert_eq!(
            python(LEROBOT_CHECK, &[out.to_str().unwrap()]).trim(),
            "ok 26 1"
        );
    }
}

/// Reads the MCAP with the Python `mcap` library and its protobuf decoder; prints a JSON summary
/// and writes the camera's Annex B stream to argv[2].
const MCAP_CHECK: &str = r#"
import json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
with open(sys.argv[1], "rb") as f:
    r = make_reader(f, decoder_factories=[DecoderFactory()])
    s = r.get_summary()
    stats = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
    counted, video, formats = {}, b"", set()
    last = {}
    for schema, channel, message in r.iter_messages(log_time_order=False):
        counted[channel.topic] = counted.get(channel.topic, 0) + 1
        assert message.log_time >= last.get(channel.topic, 0)
        last[channel.topic] = message.log_time
        if channel.message_encoding == "json":
            assert json.loads(message.data)["episode_id"] >= 0
    for schema, channel, message, decoded in r.iter_decoded_messages(topics=["/camera/rgb"]):
        assert schema.name == "foxglove.CompressedVideo"
        video += decoded.data
        formats.add(decoded.format)
        assert decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos == message.log_time
    metadata = [m.name for m in r.iter_metadata()]
    out = {
        "topics": sorted(c.topic for c in s.channels.values()),
        "schemas": sorted((x.name, x.encoding) for x in s.schemas.values()),
        "stats": stats, "counted": counted, "formats": sorted(formats),
        "metadata": metadata, "chunks": len(s.chunk_indexes),
        "compression": sorted({c.compression for c in s.chunk_indexes}),
    }
open(sys.argv[2], "wb").write(video)
print(json.dumps(out))
"#;

#[test]
fn mcap_export_is_read_by_the_python_mcap_library_and_its_video_by_ffprobe() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    dataset(&src, &[5, 8, 3]);
    let file = tmp.path().join("out.mcap");
    let (code, stdout, stderr) = hbl(&[
        "export",
        "--format",
        "mcap",
        src.to_str().unwrap(),
        file.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    let h264 = tmp.path().join("rgb.h264");
    let v: serde_json::Value = serde_json::from_str(&python(
        MCAP_CHECK,
        &[file.to_str().unwrap(), h264.to_str().unwrap()],
    ))
    .unwrap();
    let frames = 6 + 9 + 4;
    let steps = 5 + 8 + 3;
    let expected = serde_json::json!({"/camera/rgb": frames, "/state": frames, "/action": steps, "/reward/v1": steps});
    assert_eq!(v["stats"], expected);
    assert_eq!(v["counted"], expected);
    assert_eq!(
        v["topics"],
        serde_json::json!(["/action", "/camera/rgb", "/reward/v1", "/state"])
    );
    assert!(
        v["schemas"]
            .as_array()
            .unwrap()
            .contains(&serde_json::json!(["foxglove.CompressedVideo", "protobuf"]))
    );
    assert_eq!(v["formats"], serde_json::json!(["h264"]));
    let meta: Vec<&str> = v["metadata"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap())
        .collect();
    assert_eq!(meta.iter().filter(|m| **m == "hbl.episode").count(), 3);
    assert!(meta.contains(&"hbl.dataset"));
    assert!(v["chunks"].as_u64().unwrap() >= 1);
    assert_eq!(v["compression"], serde_json::json!(["zstd"]));
    // The carried bitstream is plain Annex B H.264: ffprobe decodes every frame.
    let out = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-count_frames",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=nb_read_frames,codec_name",
            "-of",
            "csv=p=0",
        ])
        .arg(&h264)
        .output()
        .expect("ffprobe");
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        format!("h264,{frames}")
    );
    // Only some episodes.
    let part = tmp.path().join("part.mcap");
    let (code, stdout, _) = hbl(&[
        "export",
        "--format",
        "mcap",
        "--episodes",
        "1-2",
        src.to_str().unwrap(),
        part.to_str().unwrap(),
    ]);
    assert_eq!(code, 0);
    assert!(stdout.contains("/camera/rgb: 13 messages"), "{stdout}");
}

/// Mean absolute difference of two RGB frames.
fn mad(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (f64::from(*x) - f64::from(*y)).abs())
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn lerobot_round_trip_gives_back_the_same_steps_and_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    dataset(&src, &[5, 8, 3]);
    let le = tmp.path().join("le");
    export::export_lerobot(&src, &le, &LeRobotOptions::default()).expect("export");
    let back = tmp.path().join("back");
    let s = export::import_lerobot(&le, &back, &ImportOptions::default()).expect("import");
    assert_eq!(
        (s.source.as_str(), s.episodes, s.steps, s.frames),
        ("hbl", 3, 16, 19)
    );
    assert!(verify(&back).unwrap().is_ok());
    let (a, b) = (Dataset::open(&src).unwrap(), Dataset::open(&back).unwrap());
    assert_eq!(a.manifest().env, b.manifest().env);
    assert_eq!(a.manifest().cameras, b.manifest().cameras);
    for (ea, eb) in a.episodes().iter().zip(b.episodes()) {
        assert_eq!(
            (ea.episode_id, ea.seed, &ea.policy, ea.length),
            (eb.episode_id, eb.seed, &eb.policy, eb.length)
        );
        assert_eq!(
            (ea.terminated, ea.truncated, ea.success),
            (eb.terminated, eb.truncated, eb.success)
        );
        let id = ea.episode_id;
        assert_eq!(
            a.read_step_columns(id).unwrap(),
            b.read_step_columns(id).unwrap(),
            "episode {id}"
        );
        assert_eq!(
            a.read_rewards(id, "v1").unwrap(),
            b.read_rewards(id, "v1").unwrap()
        );
        let (mut fa, mut fb) = (a.frames(id, "rgb").unwrap(), b.frames(id, "rgb").unwrap());
        let n = a.camera("rgb").unwrap().spec.frame_bytes();
        let (mut xa, mut xb) = (vec![0u8; n], vec![0u8; n]);
        let mut count = 0;
        while fa.next_rgb(&mut xa).unwrap() {
            assert!(fb.next_rgb(&mut xb).unwrap());
            assert!(
                mad(&xa, &xb) < 6.0,
                "episode {id} frame {count}: mean abs diff {}",
                mad(&xa, &xb)
            );
            count += 1;
        }
        assert_eq!(count, ea.length + 1);
    }
}

/// Writes a LeRobot v3.0 dataset the way LeRobot lays it out, with pyarrow and the ffmpeg CLI
/// (hbl writes none of it): 2 episodes of 5 and 7 frames, 3-d state, 2-d continuous actions,
/// one 32x32 H.264 camera concatenated in one MP4.
const FOREIGN: &str = r#"
import json, sys, pathlib, subprocess
import pyarrow as pa, pyarrow.parquet as pq
root = pathlib.Path(sys.argv[1]); video_frames = int(sys.argv[2])
fps, lengths = 10, [5, 7]
(root / "data/chunk-000").mkdir(parents=True); (root / "meta/episodes/chunk-000").mkdir(parents=True)
(root / "videos/observation.images.front/chunk-000").mkdir(parents=True)
rows = {k: [] for k in ["observation.state", "action", "next.reward", "next.done", "timestamp", "frame_index", "episode_index", "index", "task_index"]}
g = 0
for e, n in enumerate(lengths):
    for k in range(n):
        rows["observation.state"].append([e + 0.5 * k, -k * 0.25, 1.0])
        rows["action"].append([0.1 * k - 0.2, 0.75 if k % 2 else -0.75])
        rows["next.reward"].append(1.0 if k == n - 1 else 0.0)
        rows["next.done"].append(k == n - 1 and e == 0)
        rows["timestamp"].append(k / fps); rows["frame_index"].append(k); rows["episode_index"].append(e)
        rows["index"].append(g); rows["task_index"].append(0); g += 1
schema = pa.schema([("observation.state", pa.list_(pa.float32(), 3)), ("action", pa.list_(pa.float32(), 2)),
    ("next.reward", pa.float32()), ("next.done", pa.bool_()), ("timestamp", pa.float32()), ("frame_index", pa.int64()),
    ("episode_index", pa.int64()), ("index", pa.int64()), ("task_index", pa.int64())])
pq.write_table(pa.table(rows, schema=schema), root / "data/chunk-000/file-000.parquet")
ep = {"episode_index": [0, 1], "tasks": [["reach"], ["reach"]], "length": lengths, "data/chunk_index": [0, 0], "data/file_index": [0, 0],
      "dataset_from_index": [0, 5], "dataset_to_index": [5, 12],
      "videos/observation.images.front/chunk_index": [0, 0], "videos/observation.images.front/file_index": [0, 0],
      "videos/observation.images.front/from_timestamp": [0.0, 0.5], "videos/observation.images.front/to_timestamp": [0.5, 1.2],
      "meta/episodes/chunk_index": [0, 0], "meta/episodes/file_index": [0, 0]}
pq.write_table(pa.table(ep), root / "meta/episodes/chunk-000/file-000.parquet")
pq.write_table(pa.table({"task_index": [0], "__index_level_0__": ["reach"]}), root / "meta/tasks.parquet")
subprocess.run(["ffmpeg", "-v", "error", "-f", "lavfi", "-i", f"testsrc=size=32x32:rate={fps}", "-frames:v", str(video_frames),
    "-c:v", "libx264", "-pix_fmt", "yuv420p", "-g", "2", "-bf", "0", str(root / "videos/observation.images.front/chunk-000/file-000.mp4")], check=True)
feat = lambda d, n, names=None: {"dtype": d, "shape": [n], "names": names}
info = {"codebase_version": "v3.0", "robot_type": "toy_arm", "total_episodes": 2, "total_frames": 12, "total_tasks": 1,
    "chunks_size": 1000, "fps": fps, "splits": {"train": "0:2"},
    "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
    "features": {"observation.state": feat("float32", 3, ["x", "y", "z"]), "action": feat("float32", 2, {"motors": ["m0", "m1"]}),
        "next.reward": feat("float32", 1), "next.done": feat("bool", 1), "timestamp": feat("float32", 1),
        "frame_index": feat("int64", 1), "episode_index": feat("int64", 1), "index": feat("int64", 1), "task_index": feat("int64", 1),
        "observation.images.front": {"dtype": "video", "shape": [32, 32, 3], "names": ["height", "width", "channels"],
            "info": {"video.codec": "h264", "video.fps": fps}}}}
(root / "meta/info.json").write_text(json.dumps(info))
print("ok")
"#;

#[test]
fn a_lerobot_dataset_hbl_did_not_write_imports_and_bad_ones_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let le = tmp.path().join("foreign");
    let script = FOREIGN;
    assert_eq!(python(script, &[le.to_str().unwrap(), "12"]).trim(), "ok");
    let out = tmp.path().join("imported");
    let (code, stdout, stderr) = hbl(&[
        "import",
        "--format",
        "lerobot",
        le.to_str().unwrap(),
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(stdout.contains("final observation"), "{stdout}");
    assert!(verify(&out).unwrap().is_ok());
    let ds = Dataset::open(&out).unwrap();
    let env = &ds.manifest().env;
    assert_eq!(env.name, "lerobot:toy_arm");
    assert_eq!(
        (env.state_dim, env.action.dim(), env.control_period_ns),
        (3, 2, 100_000_000)
    );
    assert_eq!(env.action.dims[1].name, "m1");
    let eps = ds.episodes();
    assert_eq!(eps.iter().map(|e| e.length).collect::<Vec<_>>(), vec![5, 7]);
    assert!(eps[0].terminated && eps[1].truncated);
    let rows = ds.read_step_rows(eps[1].episode_id).unwrap();
    assert_eq!(rows.len(), 8);
    assert_eq!(
        rows[3].action,
        Some(vec![f64::from((0.1f64 * 3.0 - 0.2) as f32), 0.75])
    );
    let repeated = |r: &hbl::store::StepRow| r.sim_state[2];
    assert_eq!(repeated(&rows[7]), 1.0);
    assert_eq!(repeated(&rows[6]), 0.0);
    assert_eq!(rows[7].observation, rows[6].observation);
    assert_eq!(
        ds.read_rewards(eps[1].episode_id, "lerobot").unwrap()[6],
        1.0
    );
    assert_eq!(ds.frame_index(eps[1].episode_id, "front").unwrap().len(), 8);
    assert!(out.join("README.md").exists());

    // Mismatched frame counts: the video holds 10 frames where the table promises 12.
    let short = tmp.path().join("short");
    python(script, &[short.to_str().unwrap(), "10"]);
    let out2 = tmp.path().join("imported-short");
    let (code, _, stderr) = hbl(&[
        "import",
        "--format",
        "lerobot",
        short.to_str().unwrap(),
        out2.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(stderr.contains("video frames between"), "{stderr}");
    assert!(!out2.exists(), "nothing may be written for refused input");
    // Missing video.
    std::fs::remove_file(le.join("videos/observation.images.front/chunk-000/file-000.mp4"))
        .unwrap();
    let out3 = tmp.path().join("imported-missing");
    let (code, _, stderr) = hbl(&[
        "import",
        "--format",
        "lerobot",
        le.to_str().unwrap(),
        out3.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(stderr.contains("missing"), "{stderr}");
    assert!(!out3.exists());
}

#[test]
fn exports_of_a_damaged_dataset_are_refused_and_write_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    dataset(&src, &[4, 4]);
    flip_bit(&src.join("episodes/ep-000000000001/steps.parquet"));
    for (format, out) in [
        ("lerobot", tmp.path().join("le")),
        ("mcap", tmp.path().join("x.mcap")),
    ] {
        let (code, _, stderr) = hbl(&[
            "export",
            "--format",
            format,
            src.to_str().unwrap(),
            out.to_str().unwrap(),
        ]);
        assert_eq!(code, 2, "{format}: {stderr}");
        assert!(stderr.contains("fails verification"), "{stderr}");
        assert!(!out.exists(), "{format} wrote {}", out.display());
    }
    let tar = tmp.path().join("x.tar");
    let (code, _, _) = hbl(&[
        "store",
        "pack",
        src.to_str().unwrap(),
        tar.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(!tar.exists());
    // An unknown reward version is refused before anything is written.
    let good = tmp.path().join("good");
    dataset(&good, &[3]);
    let out = tmp.path().join("le2");
    let (code, _, stderr) = hbl(&[
        "export",
        "--format",
        "lerobot",
        "--reward",
        "nope",
        good.to_str().unwrap(),
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(stderr.contains("\"nope\""), "{stderr}");
    assert!(!out.exists());
}

/// Rewrites a tar: argv[3] is `tamper` (flip a byte of the first steps.parquet), `escape` (add
/// `../escaped.txt`) or `symlink` (add a link to /etc/passwd).
const TAR_EDIT: &str = r#"
import sys, tarfile, io
src, dst, mode = sys.argv[1:4]
with tarfile.open(src) as a, tarfile.open(dst, "w") as b:
    done = False
    for m in a.getmembers():
        data = a.extractfile(m).read() if m.isfile() else None
        if mode == "tamper" and not done and m.name.endswith("steps.parquet"):
            data = bytearray(data); data[len(data) // 2] ^= 0x10; data = bytes(data); done = True
        b.addfile(m, io.BytesIO(data) if data is not None else None)
    if mode == "escape":
        info = tarfile.TarInfo("../escaped.txt"); payload = b"outside"; info.size = len(payload)
        b.addfile(info, io.BytesIO(payload))
    if mode == "symlink":
        info = tarfile.TarInfo("episodes/link"); info.type = tarfile.SYMTYPE; info.linkname = "/etc/passwd"
        b.addfile(info)
"#;

#[test]
fn pack_and_unpack_round_trip_and_refuse_bad_archives() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    dataset(&src, &[4, 6]);
    hbl::store::write_card(&src).unwrap();
    let tar = tmp.path().join("ds.tar");
    let (code, stdout, stderr) = hbl(&[
        "store",
        "pack",
        src.to_str().unwrap(),
        tar.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    // Deterministic: packing again gives the same bytes.
    let tar2 = tmp.path().join("ds2.tar");
    export::pack(&src, &tar2).unwrap();
    assert_eq!(std::fs::read(&tar).unwrap(), std::fs::read(&tar2).unwrap());
    let out = tmp.path().join("unpacked");
    let (code, stdout, stderr) = hbl(&[
        "store",
        "unpack",
        tar.to_str().unwrap(),
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(verify(&out).unwrap().is_ok());
    assert!(out.join("README.md").exists());
    let (a, b) = (Dataset::open(&src).unwrap(), Dataset::open(&out).unwrap());
    assert_eq!(a.manifest(), b.manifest());
    assert_eq!(a.episodes(), b.episodes());

    let sandbox = tmp.path().join("sandbox");
    std::fs::create_dir(&sandbox).unwrap();
    for (mode, needle) in [
        ("tamper", "checksum mismatch"),
        ("escape", "escapes the target"),
        ("symlink", "Symlink"),
    ] {
        let bad = tmp.path().join(format!("{mode}.tar"));
        python(
            TAR_EDIT,
            &[tar.to_str().unwrap(), bad.to_str().unwrap(), mode],
        );
        let target = sandbox.join(mode);
        let (code, _, stderr) = hbl(&[
            "store",
            "unpack",
            bad.to_str().unwrap(),
            target.to_str().unwrap(),
        ]);
        assert_eq!(code, 2, "{mode}: {stderr}");
        assert!(stderr.contains(needle), "{mode}: {stderr}");
        assert!(
            !target.exists(),
            "{mode}: the target must not be left behind"
        );
        assert!(!sandbox.join("escaped.txt").exists() && !tmp.path().join("escaped.txt").exists());
    }
    assert_eq!(std::fs::read_dir(&sandbox).unwrap().count(), 0);
}

#[test]
fn the_dataset_card_follows_record_reshape_and_merge_and_verify_ignores_it() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n).to_string_lossy().into_owned();
    let base = [
        "record",
        "--env",
        "needle:two-gates",
        "--episodes",
        "4",
        "--size",
        "32",
        "--workers",
        "1",
    ];
    let (code, _, stderr) = hbl(&[&base[..], &["--out", &d("full")]].concat());
    assert_eq!(code, 0, "{stderr}");
    let card = std::fs::read_to_string(tmp.path().join("full/README.md")).unwrap();
    for needle in [
        "license: unspecified",
        "needle:two-gates",
        "episodes: 4",
        "`v1` (live)",
        "cam",
        "record --env needle:two-gates",
    ] {
        assert!(card.contains(needle), "card lacks {needle:?}:\n{card}");
    }
    // A license set by hand survives a rewrite; reshape adds its version.
    std::fs::write(
        tmp.path().join("full/README.md"),
        card.replace("license: unspecified", "license: cc-by-4.0"),
    )
    .unwrap();
    let (code, _, stderr) = hbl(&["reshape", "--reward", "v2", &d("full")]);
    assert_eq!(code, 0, "{stderr}");
    let card = std::fs::read_to_string(tmp.path().join("full/README.md")).unwrap();
    assert!(
        card.contains("license: cc-by-4.0")
            && card.contains("| `v2` |")
            && card.contains("reshape --reward v2"),
        "{card}"
    );
    assert!(
        verify(&tmp.path().join("full")).unwrap().is_ok(),
        "verify must not flag README.md"
    );
    for k in 0..2 {
        let (code, _, stderr) = hbl(&[
            &base[..],
            &["--shard", &format!("{k}/2"), "--out", &d(&format!("s{k}"))],
        ]
        .concat());
        assert_eq!(code, 0, "{stderr}");
    }
    let (code, _, stderr) = hbl(&["store", "merge", &d("s0"), &d("s1"), &d("merged")]);
    assert_eq!(code, 0, "{stderr}");
    let card = std::fs::read_to_string(tmp.path().join("merged/README.md")).unwrap();
    assert!(
        card.contains("episodes: 4") && card.contains("--shard 1/2"),
        "{card}"
    );
}
