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

use crate::common::{
    CAM_PX, create, flip_bit, frame, hbl, obs, rgb_camera, sim, synthetic_spec, write_episode,
};

/// A synthetic dataset of episodes with these lengths (odd ones truncated) and one H.264 camera.
fn dataset(dir: &Path, lengths: &[usize]) {
    let w = create(dir, vec![rgb_camera(CodecProfile::h264())]);
    for (i, &len) in lengths.iter().enumerate() {
        write_episode(&w, None, len, i % 2 == 0);
    }
}

/// Runs a Python script with arguments; panics with its output unless it succeeds.
fn python(script: &str, args: &[&str]) -> String {
    crate::common::python_with(&[], script, args)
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
    assert!(
        stderr.contains("\"nope\"") && stderr.contains("pick --reward from those"),
        "{stderr}"
    );
    assert!(!out.exists());
    // So is an episode list that does not parse, naming the flag.
    let (code, _, stderr) = hbl(&[
        "export",
        "--format",
        "lerobot",
        "--episodes",
        "3-1",
        good.to_str().unwrap(),
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("--episodes") && stderr.contains("\"3-1\""),
        "{stderr}"
    );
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

// ---------------------------------------------------------------------------------------------
// Depth cameras and AV1
// ---------------------------------------------------------------------------------------------

/// A depth camera of the synthetic spec (the store's FFV1 gray16 profile, step 0.05 mm).
fn depth_camera(name: &str) -> hbl::store::CameraConfig {
    hbl::store::CameraConfig {
        spec: hbl::spec::CameraSpec {
            kind: hbl::spec::CameraKind::Depth,
            ..hbl::spec::CameraSpec::rgb(name, CAM_PX, CAM_PX)
        },
        profile: CodecProfile::depth(),
    }
}

/// Depth of camera `near` (80..110 mm, one pixel with no reading) or `far` (the same with a
/// 1000 mm background on the right, so its stored codes span more than 12 bits) at a step.
fn depth_frame(camera: &str, step: usize) -> Vec<f32> {
    let n = CAM_PX as usize;
    (0..n * n)
        .map(|i| {
            let (x, y) = ((i % n) as f32, (i / n) as f32);
            if i == 5 {
                f32::NAN
            } else if camera == "far" && x >= 24.0 {
                1000.0
            } else {
                80.0 + 0.37 * x + 0.21 * y + 0.5 * step as f32
            }
        })
        .collect()
}

/// A dataset with an H.264 camera `rgb` and depth cameras `near` and `far`.
fn depth_dataset(dir: &Path, lengths: &[usize]) {
    use hbl::store::{EpisodeMeta, Frame, StepInput};
    let w = create(
        dir,
        vec![
            rgb_camera(CodecProfile::h264()),
            depth_camera("near"),
            depth_camera("far"),
        ],
    );
    let spec = synthetic_spec();
    for (i, &len) in lengths.iter().enumerate() {
        let terminated = i % 2 == 0;
        let mut ep = w
            .begin_episode(
                EpisodeMeta {
                    seed: 3,
                    policy: "test".into(),
                },
                None,
            )
            .unwrap();
        let eid = ep.id();
        let (f0, n0, d0) = (frame(0), depth_frame("near", 0), depth_frame("far", 0));
        ep.reset(
            &obs(eid, 0),
            &sim(eid, 0),
            &[Frame::Rgb(&f0), Frame::Depth(&n0), Frame::Depth(&d0)],
        )
        .unwrap();
        for k in 1..=len {
            let (fk, nk, dk) = (frame(k), depth_frame("near", k), depth_frame("far", k));
            let a = (k % 15) as u32;
            ep.step(StepInput {
                action_index: a,
                action: &spec.action.values(a).unwrap(),
                reward: k as f64 * 0.01,
                observation: &obs(eid, k),
                sim_state: &sim(eid, k),
                frames: &[Frame::Rgb(&fk), Frame::Depth(&nk), Frame::Depth(&dk)],
                terminated: k == len && terminated,
                truncated: k == len && !terminated,
            })
            .unwrap();
        }
        ep.commit(terminated).unwrap();
    }
}

/// Every stored depth frame of `camera` (mm), episodes in order, as little-endian f32.
fn stored_depth(ds: &Dataset, camera: &str) -> Vec<Vec<f32>> {
    let spec = &ds.camera(camera).unwrap().spec;
    let mut out = Vec::new();
    for e in ds.episodes() {
        let mut r = ds.frames(e.episode_id, camera).unwrap();
        let mut buf = vec![0f32; (spec.width_px * spec.height_px) as usize];
        while r.next_depth(&mut buf).unwrap() {
            out.push(buf.clone());
        }
    }
    out
}

fn write_f32(path: &Path, frames: &[Vec<f32>]) {
    let bytes: Vec<u8> = frames
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::write(path, bytes).unwrap();
}

/// LeRobot's side of a depth export: the feature's info block, ffprobe's view of the video, and
/// the frames decoded by the ffmpeg CLI (gray12le samples) and dequantised with LeRobot's own
/// linear formula (`depth_min + v/qmax·(depth_max − depth_min)`, metres) compared with the
/// stored millimetres in argv[3]; prints `KEY FRAMES MAX_ERROR_MM STATED_MM`.
const LEROBOT_DEPTH_CHECK: &str = r#"
import json, sys, pathlib, subprocess, struct, math
root, key, expected = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]
info = json.loads((root / "meta/info.json").read_text())
f = info["features"][key]
vi = f["info"]
assert f["dtype"] == "video" and f["shape"][2] == 1, f
assert vi["is_depth_map"] is True and vi["video.is_depth_map"] is True
assert vi["video.codec"] == "hevc" and vi["video.pix_fmt"] == "gray12le" and vi["video.use_log"] is False
h, w = f["shape"][0], f["shape"][1]
eps = __import__("pyarrow.parquet", fromlist=["x"]).read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
paths = []
for e in eps:
    p = root / info["video_path"].format(video_key=key, chunk_index=e[f"videos/{key}/chunk_index"], file_index=e[f"videos/{key}/file_index"])
    if p not in paths:
        paths.append(p)
values = []
for p in paths:
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries", "stream=codec_name,pix_fmt,nb_read_frames", "-of", "csv=p=0", str(p)], check=True, capture_output=True, text=True).stdout.strip()
    codec, pix, n = probe.split(",")
    assert (codec, pix) == ("hevc", "gray12le"), probe
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(p), "-f", "rawvideo", "-pix_fmt", "gray12le", "-"], check=True, capture_output=True).stdout
    assert len(raw) == int(n) * h * w * 2
    values += struct.unpack(f"<{len(raw) // 2}H", raw)
want = pathlib.Path(expected).read_bytes()
want = struct.unpack(f"<{len(want) // 4}f", want)
assert len(want) == len(values), (len(want), len(values))
lo, hi, q = vi["video.depth_min"], vi["video.depth_max"], vi["video.qmax"]
worst = 0.0
for v, mm in zip(values, want):
    got = 1000.0 * min(max(lo + v / q * (hi - lo), lo), hi)
    # A stored 0 ("no reading") lies below the range only when the range does not start at 0.
    if not (mm == 0.0 and lo > 0):
        worst = max(worst, abs(got - mm))
print(key, len(values) // (h * w), f"{worst:.6f}", vi["hbl.depth_max_error_mm"])
"#;

/// The Python `mcap` library's view of the depth channels: per topic the schema, message count,
/// RawImage encoding/size, the channel's depth step, whether its log times equal the RGB
/// channel's, and the decoded 16-bit values written to argv[2] (topic order: argv[3:]).
const MCAP_DEPTH_CHECK: &str = r#"
import json, sys, struct
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
topics = sys.argv[3:]
with open(sys.argv[1], "rb") as f:
    r = make_reader(f, decoder_factories=[DecoderFactory()])
    s = r.get_summary()
    stats = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
    times, out, values = {}, {}, b""
    for schema, channel, message, decoded in r.iter_decoded_messages(topics=["/camera/rgb"] + topics):
        times.setdefault(channel.topic, []).append(message.log_time)
        if channel.topic == "/camera/rgb":
            continue
        o = out.setdefault(channel.topic, {"schema": schema.name, "encodings": set(), "sizes": set(), "meta": dict(channel.metadata)})
        o["encodings"].add(decoded.encoding)
        o["sizes"].add((decoded.width, decoded.height, decoded.step, len(decoded.data)))
        assert decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos == message.log_time
    for t in topics:
        for schema, channel, message, decoded in r.iter_decoded_messages(topics=[t]):
            values += decoded.data
for t, o in out.items():
    o["count"] = stats[t]
    o["encodings"] = sorted(o["encodings"]); o["sizes"] = sorted(o["sizes"])
    o["same_times_as_rgb"] = times[t] == times["/camera/rgb"]
open(sys.argv[2], "wb").write(values)
print(json.dumps(out))
"#;

#[test]
fn depth_cameras_export_to_lerobot_and_mcap_and_import_back_within_the_stated_precision() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    depth_dataset(&src, &[5, 8, 3]);
    let frames = 6 + 9 + 4;
    let ds = Dataset::open(&src).unwrap();
    let stored: Vec<(&str, Vec<Vec<f32>>)> = ["near", "far"]
        .iter()
        .map(|c| (*c, stored_depth(&ds, c)))
        .collect();

    // LeRobot, through the CLI: the output says what precision depth keeps.
    let le = tmp.path().join("le");
    let (code, stdout, stderr) = hbl(&[
        "export",
        "--format",
        "lerobot",
        src.to_str().unwrap(),
        le.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(
        stdout.contains("no place in LeRobot: depth camera near")
            && stdout.contains("depth kept exact"),
        "{stdout}"
    );
    assert!(
        stdout.contains("no place in LeRobot: depth camera far")
            && stdout.contains("depth kept within 0.1 mm"),
        "{stdout}"
    );
    assert!(stdout.contains("camera   far: depth -> observation.images.far"));
    // pyarrow reads every table, ffprobe counts every video's frames (three cameras).
    assert_eq!(
        python(LEROBOT_CHECK, &[le.to_str().unwrap()]).trim(),
        format!("ok {frames} 3")
    );
    for (camera, mm) in &stored {
        let expected = tmp.path().join(format!("{camera}.f32"));
        write_f32(&expected, mm);
        let line = python(
            LEROBOT_DEPTH_CHECK,
            &[
                le.to_str().unwrap(),
                &format!("observation.images.{camera}"),
                expected.to_str().unwrap(),
            ],
        );
        let parts: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(parts[1], frames.to_string(), "{line}");
        let (worst, stated): (f64, f64) = (parts[2].parse().unwrap(), parts[3].parse().unwrap());
        assert_eq!(stated, if *camera == "near" { 0.0 } else { 0.1 }, "{line}");
        // LeRobot's formula in floating point: within the stated error plus rounding.
        assert!(worst <= stated + 1e-3, "{line}");
    }

    // Import: depth comes back into depth cameras, exact for `near`, within 0.1 mm for `far`.
    let back = tmp.path().join("back");
    let s = export::import_lerobot(&le, &back, &ImportOptions::default()).expect("import");
    assert_eq!((s.source.as_str(), s.frames), ("hbl", frames as u64));
    assert!(verify(&back).unwrap().is_ok());
    let b = Dataset::open(&back).unwrap();
    assert_eq!(ds.manifest().cameras, b.manifest().cameras);
    for (ea, eb) in ds.episodes().iter().zip(b.episodes()) {
        assert_eq!(
            ds.read_step_columns(ea.episode_id).unwrap(),
            b.read_step_columns(eb.episode_id).unwrap()
        );
    }
    for (camera, mm) in &stored {
        let got = stored_depth(&b, camera);
        assert_eq!(got.len(), frames);
        let worst = mm
            .iter()
            .flatten()
            .zip(got.iter().flatten())
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        if *camera == "near" {
            assert_eq!(&got, mm, "near depth must come back exactly");
        } else {
            assert!(worst > 0.0 && worst <= 0.1 + 1e-4, "far: worst {worst} mm");
        }
    }

    // MCAP: one RawImage 16UC1 channel per depth camera, at the RGB frames' times.
    let file = tmp.path().join("d.mcap");
    let (code, stdout, stderr) = hbl(&[
        "export",
        "--format",
        "mcap",
        src.to_str().unwrap(),
        file.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(
        stdout.contains("camera   far -> /camera/far (raw, 16UC1)"),
        "{stdout}"
    );
    let raw = tmp.path().join("depth.u16");
    let v: serde_json::Value = serde_json::from_str(&python(
        MCAP_DEPTH_CHECK,
        &[
            file.to_str().unwrap(),
            raw.to_str().unwrap(),
            "/camera/near",
            "/camera/far",
        ],
    ))
    .unwrap();
    let px = (CAM_PX * CAM_PX) as usize;
    for topic in ["/camera/near", "/camera/far"] {
        let o = &v[topic];
        assert_eq!(o["schema"], "foxglove.RawImage", "{v}");
        assert_eq!(o["count"], frames, "{v}");
        assert_eq!(o["encodings"], serde_json::json!(["16UC1"]));
        assert_eq!(
            o["sizes"],
            serde_json::json!([[CAM_PX, CAM_PX, CAM_PX * 2, px * 2]])
        );
        assert_eq!(o["meta"]["hbl.depth_step_mm"], "0.05");
        assert_eq!(o["same_times_as_rgb"], true, "{v}");
    }
    // The messages carry the stored codes: code × 0.05 mm is the stored depth, exactly.
    let bytes = std::fs::read(&raw).unwrap();
    let codes: Vec<u16> = bytes
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .collect();
    let want: Vec<f32> = stored
        .iter()
        .flat_map(|(_, f)| f.iter().flatten())
        .copied()
        .collect();
    assert_eq!(codes.len(), want.len());
    for (c, mm) in codes.iter().zip(&want) {
        assert_eq!(hbl::store::video::dequantize_depth_mm(*c, 0.05), *mm);
    }
}

#[test]
fn a_recorded_surgery_dataset_with_depth_round_trips_through_lerobot_and_mcap() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("surgery");
    let (code, _, stderr) = hbl(&[
        "record",
        "--env",
        "surgery:reach",
        "--cameras",
        "mono,depth",
        "--size",
        "32",
        "--episodes",
        "2",
        "--workers",
        "1",
        "--out",
        src.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let ds = Dataset::open(&src).unwrap();
    let frames: usize = ds.episodes().iter().map(|e| e.length as usize + 1).sum();
    let le = tmp.path().join("le");
    let s = export::export_lerobot(&src, &le, &LeRobotOptions::default()).expect("export");
    let cam = s.cameras.iter().find(|c| c.camera == "depth").unwrap();
    assert_eq!((cam.mode.as_str(), cam.files), ("depth", 1));
    assert_eq!(
        python(LEROBOT_CHECK, &[le.to_str().unwrap()]).trim(),
        format!("ok {frames} 2")
    );
    // The stated precision holds for what hbl's import gives back.
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(le.join("meta/info.json")).unwrap()).unwrap();
    let stated = info["features"]["observation.images.depth"]["info"]["hbl.depth_max_error_mm"]
        .as_f64()
        .unwrap();
    let back = tmp.path().join("back");
    export::import_lerobot(&le, &back, &ImportOptions::default()).expect("import");
    assert!(verify(&back).unwrap().is_ok());
    let b = Dataset::open(&back).unwrap();
    let (a, z) = (stored_depth(&ds, "depth"), stored_depth(&b, "depth"));
    assert_eq!(a.len(), frames);
    let worst = a
        .iter()
        .flatten()
        .zip(z.iter().flatten())
        .map(|(x, y)| f64::from((x - y).abs()))
        .fold(0f64, f64::max);
    assert!(
        worst <= stated + 1e-4,
        "worst {worst} mm, stated {stated} mm"
    );
    let file = tmp.path().join("s.mcap");
    let m = export::export_mcap(&src, &file, &export::McapOptions::default()).expect("mcap");
    assert_eq!(m.messages["/camera/depth"], frames as u64);
    assert_eq!(m.messages["/camera/rgb"], frames as u64);
}

/// The MCAP video channel of an AV1 dataset: its format(s) and message count, and the carried
/// temporal units concatenated into argv[2] (a low-overhead `.obu` stream).
const MCAP_AV1_CHECK: &str = r#"
import json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
with open(sys.argv[1], "rb") as f:
    r = make_reader(f, decoder_factories=[DecoderFactory()])
    s = r.get_summary()
    stats = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
    data, formats, n = b"", set(), 0
    for schema, channel, message, decoded in r.iter_decoded_messages(topics=["/camera/rgb"]):
        assert schema.name == "foxglove.CompressedVideo"
        assert decoded.data[:2] == b"\x12\x00", "each message opens with a temporal delimiter"
        formats.add(decoded.format); data += decoded.data; n += 1
open(sys.argv[2], "wb").write(data)
print(json.dumps({"count": stats["/camera/rgb"], "decoded": n, "formats": sorted(formats)}))
"#;

fn ffprobe_stream(path: &Path, format: Option<&str>) -> String {
    let mut cmd = Command::new("ffprobe");
    cmd.args(["-v", "error"]);
    if let Some(f) = format {
        cmd.args(["-f", f]);
    }
    let out = cmd
        .args([
            "-count_frames",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=codec_name,nb_read_frames",
            "-of",
            "csv=p=0",
        ])
        .arg(path)
        .output()
        .expect("ffprobe");
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn an_av1_recorded_dataset_exports_without_reencoding_and_imports_back() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("av1");
    let (code, _, stderr) = hbl(&[
        "record",
        "--env",
        "needle:two-gates",
        "--codec",
        "av1",
        "--size",
        "64",
        "--episodes",
        "3",
        "--workers",
        "2",
        "--out",
        src.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let ds = Dataset::open(&src).unwrap();
    assert_eq!(ds.camera("rgb").unwrap().profile.codec.name(), "av1");
    let frames: u64 = ds.episodes().iter().map(|e| u64::from(e.length) + 1).sum();

    // LeRobot: packets copied into one AV1 MP4 (LeRobot's default codec), read by pyarrow and
    // ffprobe.
    let le = tmp.path().join("le");
    let s = export::export_lerobot(&src, &le, &LeRobotOptions::default()).expect("export");
    assert_eq!(s.cameras[0].mode, "remux", "{:?}", s.cameras);
    assert_eq!(
        python(LEROBOT_CHECK, &[le.to_str().unwrap()]).trim(),
        format!("ok {frames} 1")
    );
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(le.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(
        info["features"]["observation.images.rgb"]["info"]["video.codec"],
        "av1"
    );
    let mp4 = le.join("videos/observation.images.rgb/chunk-000/file-000.mp4");
    assert_eq!(ffprobe_stream(&mp4, None), format!("av1,{frames}"));
    // The copied packets are the stored ones, byte for byte.
    let stored: u64 = ds
        .episodes()
        .iter()
        .map(|e| {
            ds.frame_index(e.episode_id, "rgb")
                .unwrap()
                .iter()
                .map(|f| u64::from(f.size_bytes))
                .sum::<u64>()
        })
        .sum();
    let copied = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-select_streams",
            "v:0",
            "-show_entries",
            "packet=size",
            "-of",
            "csv=p=0",
        ])
        .arg(&mp4)
        .output()
        .unwrap();
    let copied: u64 = String::from_utf8_lossy(&copied.stdout)
        .split_whitespace()
        .map(|x| x.parse::<u64>().unwrap())
        .sum();
    assert_eq!(copied, stored);

    // Import: the same steps, frames within AV1's tolerance (re-encoded once more on import).
    let back = tmp.path().join("back");
    let imp = export::import_lerobot(&le, &back, &ImportOptions::default()).expect("import");
    assert_eq!(imp.frames, frames);
    assert!(verify(&back).unwrap().is_ok());
    let b = Dataset::open(&back).unwrap();
    assert_eq!(b.camera("rgb").unwrap().profile.codec.name(), "av1");
    let n = ds.camera("rgb").unwrap().spec.frame_bytes();
    for (ea, eb) in ds.episodes().iter().zip(b.episodes()) {
        assert_eq!(
            ds.read_step_columns(ea.episode_id).unwrap(),
            b.read_step_columns(eb.episode_id).unwrap()
        );
        let (mut fa, mut fb) = (
            ds.frames(ea.episode_id, "rgb").unwrap(),
            b.frames(eb.episode_id, "rgb").unwrap(),
        );
        let (mut xa, mut xb) = (vec![0u8; n], vec![0u8; n]);
        while fa.next_rgb(&mut xa).unwrap() {
            assert!(fb.next_rgb(&mut xb).unwrap());
            assert!(mad(&xa, &xb) < 6.0, "mean abs diff {}", mad(&xa, &xb));
        }
    }

    // MCAP: CompressedVideo format av1, one temporal unit per frame, copied (not re-encoded);
    // the carried stream decodes with ffprobe.
    let file = tmp.path().join("av1.mcap");
    let m = export::export_mcap(&src, &file, &export::McapOptions::default()).expect("mcap");
    assert_eq!(
        (m.cameras[0].mode.as_str(), m.cameras[0].format.as_str()),
        ("copy", "av1")
    );
    let obu = tmp.path().join("rgb.obu");
    let v: serde_json::Value = serde_json::from_str(&python(
        MCAP_AV1_CHECK,
        &[file.to_str().unwrap(), obu.to_str().unwrap()],
    ))
    .unwrap();
    assert_eq!(
        v,
        serde_json::json!({"count": frames, "decoded": frames, "formats": ["av1"]})
    );
    assert_eq!(ffprobe_stream(&obu, Some("obu")), format!("av1,{frames}"));
}

/// Adds a depth map to a dataset `FOREIGN` wrote, the way LeRobot's `DepthEncoderConfig` lays
/// it out (12-bit codes, logarithmic between 0.01 m and 10 m with shift 3.5 m — LeRobot's
/// defaults — HEVC gray12le in MP4), and writes the millimetres LeRobot's `dequantize_depth`
/// gives each of the 12 frames to argv[2] (little-endian f32).
const FOREIGN_DEPTH: &str = r#"
import json, sys, pathlib, subprocess, struct, math
import pyarrow as pa, pyarrow.parquet as pq
root, expected = pathlib.Path(sys.argv[1]), sys.argv[2]
key, n, fps = "observation.images.front_depth", 12, 10
lo, hi, shift = 0.01, 10.0, 3.5
codes = [[(x * 97 + y * 13 + k * 7) % 4096 for y in range(32) for x in range(32)] for k in range(n)]
d = root / f"videos/{key}/chunk-000"; d.mkdir(parents=True)
raw = b"".join(struct.pack("<1024H", *c) for c in codes)
subprocess.run(["ffmpeg", "-v", "error", "-f", "rawvideo", "-pix_fmt", "gray12le", "-s", "32x32", "-r", str(fps), "-i", "-",
    "-c:v", "libx265", "-pix_fmt", "gray12le", "-x265-params", "lossless=1:keyint=1:info=0:log-level=error", str(d / "file-000.mp4")],
    input=raw, check=True)
mm = []
for c in codes:
    for v in c:
        m = math.exp(math.log(lo + shift) + v / 4095 * (math.log(hi + shift) - math.log(lo + shift))) - shift
        mm.append(min(max(m, lo), hi) * 1000.0)
pathlib.Path(expected).write_bytes(struct.pack(f"<{len(mm)}f", *mm))
info = json.loads((root / "meta/info.json").read_text())
info["features"][key] = {"dtype": "video", "shape": [32, 32, 1], "names": ["height", "width", "channels"],
    "info": {"is_depth_map": True, "video.codec": "hevc", "video.pix_fmt": "gray12le", "video.fps": fps,
             "video.depth_min": lo, "video.depth_max": hi, "video.shift": shift, "video.use_log": True}}
(root / "meta/info.json").write_text(json.dumps(info))
p = root / "meta/episodes/chunk-000/file-000.parquet"
t = pq.read_table(p)
for col, v in [("chunk_index", [0, 0]), ("file_index", [0, 0]), ("from_timestamp", [0.0, 0.5]), ("to_timestamp", [0.5, 1.2])]:
    t = t.append_column(f"videos/{key}/{col}", pa.array(v))
pq.write_table(t, p)
print("ok")
"#;

#[test]
fn a_lerobot_depth_map_hbl_did_not_write_imports_through_lerobots_dequantisation() {
    let tmp = tempfile::tempdir().unwrap();
    let le = tmp.path().join("foreign");
    assert_eq!(python(FOREIGN, &[le.to_str().unwrap(), "12"]).trim(), "ok");
    let expected = tmp.path().join("depth.f32");
    assert_eq!(
        python(
            FOREIGN_DEPTH,
            &[le.to_str().unwrap(), expected.to_str().unwrap()]
        )
        .trim(),
        "ok"
    );
    let out = tmp.path().join("imported");
    let (code, stdout, stderr) = hbl(&[
        "import",
        "--format",
        "lerobot",
        le.to_str().unwrap(),
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(
        stdout.contains("depth camera front_depth: LeRobot's logarithmic dequantisation"),
        "{stdout}"
    );
    assert!(verify(&out).unwrap().is_ok());
    let ds = Dataset::open(&out).unwrap();
    let cam = ds.camera("front_depth").unwrap();
    assert_eq!(cam.spec.kind, hbl::spec::CameraKind::Depth);
    // 10 m does not fit 16 bits of 0.05 mm: the imported camera quantises with 0.2 mm.
    assert_eq!(cam.profile.depth_step_mm, Some(0.2));
    let want: Vec<f32> = std::fs::read(&expected)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let px = 32 * 32;
    let mut video_frame = 0;
    for (e, len) in ds.episodes().iter().zip([5usize, 7]) {
        let mut r = ds.frames(e.episode_id, "front_depth").unwrap();
        let mut buf = vec![0f32; px];
        for k in 0..=len {
            assert!(r.next_depth(&mut buf).unwrap());
            // The last frame repeats the final observation LeRobot has no separate place for.
            let f = video_frame + k.min(len - 1);
            let worst = buf
                .iter()
                .zip(&want[f * px..(f + 1) * px])
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst <= 0.1 + 1e-3, "episode frame {k}: {worst} mm");
        }
        video_frame += len;
    }
}
