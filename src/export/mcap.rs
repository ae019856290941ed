//! MCAP export: one file that Foxglove opens. Each RGB camera becomes a `foxglove.CompressedVideo`
//! channel (protobuf; one message per frame; H.264 converted from MP4's length-prefixed packets
//! to Annex B with SPS/PPS before every keyframe, AV1 as one temporal unit per message — a
//! temporal delimiter, the sequence header on keyframes, then the frame's OBUs — so packets are
//! copied, never re-encoded, when the stored stream is H.264 or AV1; FFV1 streams are re-encoded
//! to H.264 first). Each depth camera becomes a `foxglove.RawImage` channel with encoding
//! `16UC1`: the stored 16-bit codes as they are, one message per frame at the same log times as
//! the RGB frames, with the millimetres per code (`hbl.depth_step_mm`) in the channel metadata.
//! State, action and every reward version are JSON channels.
//! Episodes are laid end to end on one timeline (integer nanoseconds, one control period apart)
//! and each is described by an `hbl.episode` Metadata record. Chunks are zstd-compressed, with
//! message, chunk and metadata indexes and statistics in the summary.

use std::collections::BTreeMap;
use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::Instant;

use ::mcap::records::{MessageHeader, Metadata};
use ::mcap::{Compression, WriteOptions};
use serde::Serialize;
use serde_json::json;

use super::{ExportError, Result, bitstream, depth, protobuf};
use crate::spec::CameraKind;
use crate::store::video::{CodecProfile, Container, FrameIndexEntry, VideoCodec, VideoWriter};
use crate::store::{Dataset, manifest};

/// What to export.
#[derive(Debug, Clone, Default)]
pub struct McapOptions {
    /// Only these episode ids (all when `None`).
    pub episodes: Option<crate::export::EpisodeList>,
    /// Reward versions to write as channels; every version all chosen episodes hold when `None`.
    pub reward_versions: Option<Vec<String>>,
}

/// How one camera went into the file.
#[derive(Debug, Clone, Serialize)]
pub struct McapCamera {
    pub camera: String,
    pub topic: String,
    /// `copy` (packets converted to Annex B / OBUs), `reencode` or `raw` (depth as RawImage).
    pub mode: String,
    /// The CompressedVideo format (`h264`, `av1`) or RawImage encoding (`16UC1`).
    pub format: String,
}

/// What an MCAP export did.
#[derive(Debug, Clone, Serialize)]
pub struct McapSummary {
    pub out: PathBuf,
    pub episodes: usize,
    pub steps: u64,
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    pub cameras: Vec<McapCamera>,
    pub metadata_records: u64,
    pub bytes: u64,
    /// Bytes of the exported episodes' files in the dataset, for comparison.
    pub dataset_bytes: u64,
    pub elapsed_s: f64,
}

fn mcap_err(path: &Path, e: impl std::fmt::Display) -> ExportError {
    ExportError::Mcap {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

const STATE_SCHEMA: &str = r#"{"type":"object","title":"hbl.State","properties":{"episode_id":{"type":"integer"},"step":{"type":"integer"},"time_ns":{"type":"integer"},"observation":{"type":"array","items":{"type":"number"}},"sim_state":{"type":"object"}}}"#;
const ACTION_SCHEMA: &str = r#"{"type":"object","title":"hbl.Action","properties":{"episode_id":{"type":"integer"},"step":{"type":"integer"},"action_index":{"type":"integer"},"action":{"type":"array","items":{"type":"number"}}}}"#;
const REWARD_SCHEMA: &str = r#"{"type":"object","title":"hbl.Reward","properties":{"episode_id":{"type":"integer"},"step":{"type":"integer"},"reward":{"type":"number"},"terminated":{"type":"boolean"},"truncated":{"type":"boolean"}}}"#;

/// Exports `src` (or some of its episodes) to one MCAP file at `out`, which must not exist. On
/// failure the partial file is removed.
pub fn export_mcap(src: &Path, out: &Path, opts: &McapOptions) -> Result<McapSummary> {
    let started = Instant::now();
    let (ds, episodes) = super::open_episodes(src, opts.episodes.as_ref())?;
    let rewards: Vec<String> = match &opts.reward_versions {
        Some(v) => v.clone(),
        None => {
            let mut common: Vec<String> = episodes[0].returns.keys().cloned().collect();
            common.retain(|r| episodes.iter().all(|e| e.returns.contains_key(r)));
            common
        }
    };
    for r in &rewards {
        if let Some(e) = episodes.iter().find(|e| !e.returns.contains_key(r)) {
            return Err(ExportError::Plan(format!(
                "reward version {r:?} is missing from episode {}",
                e.episode_id
            )));
        }
    }
    if out.exists() {
        return Err(ExportError::Plan(format!(
            "{} already exists; hint: choose a new file name",
            out.display()
        )));
    }
    let file =
        fs::File::create(out).map_err(|e| ExportError::io("creating the MCAP file", out, e))?;
    let result = write_file(&ds, &episodes, &rewards, out, file);
    match result {
        Ok(mut s) => {
            s.bytes = fs::metadata(out).map(|m| m.len()).unwrap_or(0);
            s.dataset_bytes = super::exported_bytes(&ds, &episodes)?;
            s.elapsed_s = started.elapsed().as_secs_f64();
            Ok(s)
        }
        Err(e) => {
            let _ = fs::remove_file(out);
            Err(e)
        }
    }
}

struct CameraPlan {
    name: String,
    topic: String,
    channel: u16,
    reencode: bool,
    file_name: String,
    format: &'static str,
    sequence: u32,
    /// `Some((width, height))` for a depth camera (RawImage messages).
    depth: Option<(u32, u32)>,
}

/// The MCAP writer of one export.
type McapWriter = ::mcap::Writer<BufWriter<fs::File>>;

/// The RawImage encoding of depth frames: 16-bit unsigned, one channel, little-endian.
const DEPTH_ENCODING: &str = "16UC1";

fn write_file(
    ds: &Dataset,
    episodes: &[crate::store::CommitRecord],
    rewards: &[String],
    out: &Path,
    file: fs::File,
) -> Result<McapSummary> {
    let m = ds.manifest();
    let env = &m.env;
    let mut w = WriteOptions::new()
        .compression(Some(Compression::Zstd))
        .profile("")
        .library(format!("hbl {}", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(|e| mcap_err(out, e))?;
    let (mut cameras, reports) = add_camera_channels(&mut w, m, out)?;
    let no_meta = BTreeMap::new();
    let state_schema = w
        .add_schema("hbl.State", "jsonschema", STATE_SCHEMA.as_bytes())
        .map_err(|e| mcap_err(out, e))?;
    let action_schema = w
        .add_schema("hbl.Action", "jsonschema", ACTION_SCHEMA.as_bytes())
        .map_err(|e| mcap_err(out, e))?;
    let reward_schema = w
        .add_schema("hbl.Reward", "jsonschema", REWARD_SCHEMA.as_bytes())
        .map_err(|e| mcap_err(out, e))?;
    let state_ch = w
        .add_channel(state_schema, "/state", "json", &no_meta)
        .map_err(|e| mcap_err(out, e))?;
    let action_ch = w
        .add_channel(action_schema, "/action", "json", &no_meta)
        .map_err(|e| mcap_err(out, e))?;
    let mut reward_chs = Vec::new();
    for r in rewards {
        reward_chs.push((
            r.clone(),
            w.add_channel(reward_schema, &format!("/reward/{r}"), "json", &no_meta)
                .map_err(|e| mcap_err(out, e))?,
        ));
    }
    w.write_metadata(&Metadata {
        name: "hbl.dataset".into(),
        metadata: dataset_metadata(m, episodes.len(), rewards),
    })
    .map_err(|e| mcap_err(out, e))?;

    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut seq = (0u32, 0u32, vec![0u32; reward_chs.len()]);
    let mut start_ns: u64 = 0;
    let period = env.control_period_ns;
    let mut steps = 0u64;
    let mut metadata_records = 1u64;
    let sim_fields = &env.sim_state_fields;
    let (s_dim, a_dim, w_dim) = (
        env.state_dim as usize,
        env.action.dim(),
        env.sim_state_len(),
    );
    for record in episodes {
        let id = record.episode_id;
        let cols = ds.read_step_columns(id)?;
        let reward_values: Vec<Vec<f64>> = rewards
            .iter()
            .map(|r| ds.read_rewards(id, r))
            .collect::<std::result::Result<_, _>>()?;
        let rows = cols.rows();
        let t = rows - 1;
        // Each camera's frames as self-contained CompressedVideo payloads.
        let mut camera_frames: Vec<Vec<Vec<u8>>> = Vec::with_capacity(cameras.len());
        for cam in &cameras {
            camera_frames.push(episode_frames(ds, record, cam, rows, out)?);
        }
        let end_ns = start_ns + cols.time_ns[t] as u64;
        w.write_metadata(&Metadata {
            name: "hbl.episode".into(),
            metadata: episode_metadata(record, start_ns, end_ns),
        })
        .map_err(|e| mcap_err(out, e))?;
        metadata_records += 1;
        for k in 0..rows {
            let time = start_ns + cols.time_ns[k] as u64;
            for (cam, frames) in cameras.iter_mut().zip(&camera_frames) {
                let data = match cam.depth {
                    Some((width, height)) => protobuf::raw_image(
                        time,
                        &protobuf::RawImage {
                            frame_id: &cam.name,
                            width,
                            height,
                            encoding: DEPTH_ENCODING,
                            step: width * 2,
                            data: &frames[k],
                        },
                    ),
                    None => protobuf::compressed_video(time, &cam.name, &frames[k], cam.format),
                };
                w.write_to_known_channel(
                    &MessageHeader {
                        channel_id: cam.channel,
                        sequence: cam.sequence,
                        log_time: time,
                        publish_time: time,
                    },
                    &data,
                )
                .map_err(|e| mcap_err(out, e))?;
                cam.sequence += 1;
                *counts.entry(cam.topic.clone()).or_default() += 1;
            }
            let sim = sim_state_json(sim_fields, &cols.sim_state[k * w_dim..(k + 1) * w_dim]);
            let state = json!({
                "episode_id": id, "step": k, "time_ns": cols.time_ns[k],
                "observation": &cols.observation[k * s_dim..(k + 1) * s_dim], "sim_state": sim,
            });
            write_json(&mut w, out, state_ch, &mut seq.0, time, &state)?;
            *counts.entry("/state".into()).or_default() += 1;
            if k < t {
                let action = json!({
                    "episode_id": id, "step": k, "action_index": cols.action_index[k],
                    "action": &cols.action[k * a_dim..(k + 1) * a_dim],
                });
                write_json(&mut w, out, action_ch, &mut seq.1, time, &action)?;
                *counts.entry("/action".into()).or_default() += 1;
                for (j, (name, ch)) in reward_chs.iter().enumerate() {
                    let msg = json!({
                        "episode_id": id, "step": k, "reward": reward_values[j][k],
                        "terminated": k + 1 == t && cols.terminated, "truncated": k + 1 == t && cols.truncated,
                    });
                    write_json(&mut w, out, *ch, &mut seq.2[j], time, &msg)?;
                    *counts.entry(format!("/reward/{name}")).or_default() += 1;
                }
            }
        }
        steps += t as u64;
        start_ns = end_ns + period;
    }
    w.finish().map_err(|e| mcap_err(out, e))?;
    drop(w);
    Ok(McapSummary {
        out: out.to_path_buf(),
        episodes: episodes.len(),
        steps,
        messages: counts,
        cameras: reports,
        metadata_records,
        bytes: 0,
        dataset_bytes: 0,
        elapsed_s: 0.0,
    })
}

/// One channel per camera (schemas added on first use, the compressed-video one first):
/// depth cameras as RawImage, RGB as CompressedVideo copied when the stored stream is H.264 or
/// AV1 in MP4 and re-encoded to H.264 otherwise. Returns the cameras' plans and reports.
fn add_camera_channels(
    w: &mut McapWriter,
    m: &manifest::Manifest,
    out: &Path,
) -> Result<(Vec<CameraPlan>, Vec<McapCamera>)> {
    let video_schema = w
        .add_schema(
            "foxglove.CompressedVideo",
            "protobuf",
            &protobuf::compressed_video_descriptor_set(),
        )
        .map_err(|e| mcap_err(out, e))?;
    let mut cameras = Vec::new();
    let mut reports = Vec::new();
    let mut image_schema = None;
    for c in &m.cameras {
        let topic = format!("/camera/{}", c.spec.name);
        if c.spec.kind == CameraKind::Depth {
            let schema = match image_schema {
                Some(id) => id,
                None => {
                    let id = w
                        .add_schema(
                            "foxglove.RawImage",
                            "protobuf",
                            &protobuf::raw_image_descriptor_set(),
                        )
                        .map_err(|e| mcap_err(out, e))?;
                    image_schema = Some(id);
                    id
                }
            };
            let step = c
                .profile
                .depth_step_mm
                .unwrap_or(crate::store::video::DEFAULT_DEPTH_STEP_MM);
            let mut meta = BTreeMap::new();
            meta.insert("hbl.camera".to_string(), c.spec.name.clone());
            meta.insert("hbl.kind".to_string(), "depth".to_string());
            meta.insert("hbl.depth_step_mm".to_string(), step.to_string());
            meta.insert(
                "hbl.depth_unit".to_string(),
                format!("{DEPTH_ENCODING} value x {step} = millimetres (0: no reading)"),
            );
            meta.insert("hbl.codec".to_string(), c.profile.summary());
            let channel = w
                .add_channel(schema, &topic, "protobuf", &meta)
                .map_err(|e| mcap_err(out, e))?;
            reports.push(McapCamera {
                camera: c.spec.name.clone(),
                topic: topic.clone(),
                mode: "raw".into(),
                format: DEPTH_ENCODING.into(),
            });
            cameras.push(CameraPlan {
                name: c.spec.name.clone(),
                topic,
                channel,
                reencode: false,
                file_name: manifest::video_file(&c.spec.name, c.profile.file_extension()),
                format: DEPTH_ENCODING,
                sequence: 0,
                depth: Some((c.spec.width_px, c.spec.height_px)),
            });
            continue;
        }
        let copyable = c.profile.container == Container::Mp4
            && matches!(c.profile.codec, VideoCodec::H264 | VideoCodec::Av1);
        let format = if copyable && c.profile.codec == VideoCodec::Av1 {
            "av1"
        } else {
            "h264"
        };
        let mut meta = BTreeMap::new();
        meta.insert("hbl.camera".to_string(), c.spec.name.clone());
        meta.insert(
            "hbl.codec".to_string(),
            if copyable {
                c.profile.summary()
            } else {
                CodecProfile::h264().summary()
            },
        );
        let channel = w
            .add_channel(video_schema, &topic, "protobuf", &meta)
            .map_err(|e| mcap_err(out, e))?;
        reports.push(McapCamera {
            camera: c.spec.name.clone(),
            topic: topic.clone(),
            mode: if copyable { "copy" } else { "reencode" }.into(),
            format: format.into(),
        });
        cameras.push(CameraPlan {
            name: c.spec.name.clone(),
            topic,
            channel,
            reencode: !copyable,
            file_name: manifest::video_file(&c.spec.name, c.profile.file_extension()),
            format,
            sequence: 0,
            depth: None,
        });
    }
    Ok((cameras, reports))
}

/// The `hbl.dataset` Metadata record: the dataset's identity, timing, counts and manifest.
fn dataset_metadata(
    m: &manifest::Manifest,
    episodes: usize,
    rewards: &[String],
) -> BTreeMap<String, String> {
    let env = &m.env;
    let mut dataset_meta = BTreeMap::new();
    dataset_meta.insert("dataset_id".to_string(), m.dataset_id.clone());
    dataset_meta.insert("env".to_string(), env.name.clone());
    dataset_meta.insert("env_version".to_string(), env.version.to_string());
    dataset_meta.insert("fps".to_string(), format!("{}/{}", m.fps.0, m.fps.1));
    dataset_meta.insert(
        "control_period_ns".to_string(),
        env.control_period_ns.to_string(),
    );
    dataset_meta.insert("episodes".to_string(), episodes.to_string());
    dataset_meta.insert("reward_versions".to_string(), rewards.join(","));
    dataset_meta.insert(
        "manifest".to_string(),
        serde_json::to_string(m).unwrap_or_default(),
    );
    dataset_meta
}

/// Camera `cam`'s frames of one episode as message payloads: depth frames as their 16-bit
/// codes, video frames as self-contained CompressedVideo samples; one per step.
fn episode_frames(
    ds: &Dataset,
    record: &crate::store::CommitRecord,
    cam: &CameraPlan,
    rows: usize,
    out: &Path,
) -> Result<Vec<Vec<u8>>> {
    let id = record.episode_id;
    if cam.depth.is_some() {
        let mut frames = Vec::with_capacity(rows);
        depth::for_each_code_frame(ds, id, &cam.name, |_, codes| {
            let mut bytes = Vec::with_capacity(codes.len() * 2);
            for c in codes {
                bytes.extend_from_slice(&c.to_le_bytes());
            }
            frames.push(bytes);
            Ok(())
        })?;
        if frames.len() != rows {
            return Err(ExportError::bad(
                ds.episode_dir(id).join(&cam.file_name),
                format!("{} depth frames for {rows} steps", frames.len()),
            ));
        }
        return Ok(frames);
    }
    let (bytes, index, path) = if cam.reencode {
        reencode_episode(ds, id, &cam.name, out)?
    } else {
        let path = ds.episode_dir(id).join(&cam.file_name);
        let entry = record
            .file(&cam.file_name)
            .ok_or_else(|| ExportError::bad(&path, "not listed in the commit record"))?;
        let bytes = manifest::read_checked(&path, entry)?;
        (bytes, ds.frame_index(id, &cam.name)?, path)
    };
    let config = bitstream::codec_config(&path, &bytes)?;
    let mut frames = Vec::with_capacity(index.len());
    for e in &index {
        let start = usize::try_from(e.byte_offset)
            .map_err(|_| ExportError::bad(&path, "offset overflow"))?;
        let end = start + e.size_bytes as usize;
        let sample = bytes.get(start..end).ok_or_else(|| {
            ExportError::bad(
                &path,
                format!("frame {} lies past the end of the file", e.frame),
            )
        })?;
        frames.push(bitstream::to_foxglove_frame(
            &path, &config, sample, e.keyframe, e.frame,
        )?);
    }
    if frames.len() != rows {
        return Err(ExportError::bad(
            &path,
            format!("{} frames for {rows} steps", frames.len()),
        ));
    }
    Ok(frames)
}

/// The `hbl.episode` Metadata record: the commit record's facts and the episode's span on the
/// file's timeline.
fn episode_metadata(
    record: &crate::store::CommitRecord,
    start_ns: u64,
    end_ns: u64,
) -> BTreeMap<String, String> {
    let mut meta = BTreeMap::new();
    meta.insert("episode_id".to_string(), record.episode_id.to_string());
    meta.insert("seed".to_string(), record.seed.to_string());
    meta.insert("policy".to_string(), record.policy.clone());
    meta.insert("length".to_string(), record.length.to_string());
    meta.insert("terminated".to_string(), record.terminated.to_string());
    meta.insert("truncated".to_string(), record.truncated.to_string());
    meta.insert("success".to_string(), record.success.to_string());
    meta.insert("start_time_ns".to_string(), start_ns.to_string());
    meta.insert("end_time_ns".to_string(), end_ns.to_string());
    for (r, ret) in &record.returns {
        meta.insert(format!("return.{r}"), ret.to_string());
    }
    meta
}

/// One step's simulator state as a JSON object of its fields (scalars unwrapped).
fn sim_state_json(
    fields: &[crate::spec::FieldSpec],
    values: &[f64],
) -> serde_json::Map<String, serde_json::Value> {
    let mut sim = serde_json::Map::new();
    let mut off = 0;
    for f in fields {
        let vals = &values[off..off + f.len as usize];
        sim.insert(
            f.name.clone(),
            if f.len == 1 {
                json!(vals[0])
            } else {
                json!(vals)
            },
        );
        off += f.len as usize;
    }
    sim
}

fn write_json<W: std::io::Write + std::io::Seek>(
    w: &mut ::mcap::Writer<W>,
    out: &Path,
    channel: u16,
    sequence: &mut u32,
    time: u64,
    value: &serde_json::Value,
) -> Result<()> {
    let data = serde_json::to_vec(value).map_err(|e| mcap_err(out, e))?;
    w.write_to_known_channel(
        &MessageHeader {
            channel_id: channel,
            sequence: *sequence,
            log_time: time,
            publish_time: time,
        },
        &data,
    )
    .map_err(|e| mcap_err(out, e))?;
    *sequence += 1;
    Ok(())
}

/// Decodes one camera of one episode and encodes it as H.264 (for streams Foxglove cannot
/// take as stored), into a temporary file next to the output that is removed again.
fn reencode_episode(
    ds: &Dataset,
    id: u64,
    camera: &str,
    out: &Path,
) -> Result<(Vec<u8>, Vec<FrameIndexEntry>, PathBuf)> {
    let spec = ds.camera(camera)?.spec.clone();
    let tmp = out.with_extension(format!("tmp-{}-{camera}.mp4", std::process::id()));
    let result = (|| {
        let mut writer =
            VideoWriter::create(&tmp, &spec, &CodecProfile::h264(), ds.manifest().fps)?;
        let mut reader = ds.frames(id, camera)?;
        let mut buf = vec![0u8; spec.frame_bytes()];
        while reader.next_rgb(&mut buf)? {
            writer.push_rgb(&buf)?;
        }
        let index = writer.finish()?;
        let bytes =
            fs::read(&tmp).map_err(|e| ExportError::io("reading a re-encoded video", &tmp, e))?;
        Ok((bytes, index, ds.episode_dir(id).join(camera)))
    })();
    let _ = fs::remove_file(&tmp);
    result
}
