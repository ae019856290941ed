//! The per-frame packet index ([`FrameIndexEntry`]) built by demuxing a finished file without
//! decoding, and frame counting for `store verify`.

use std::path::Path;

use ffmpeg::{Packet, Rational, format, media};
use ffmpeg_next as ffmpeg;
use serde::{Deserialize, Serialize};

use super::ffmpeg::init_for;
use super::{Result, VideoError};

/// One packet of a video file, as the demuxer reports it. With no B-frames a packet is a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameIndexEntry {
    /// Presentation number (0-based); equals the position in the index.
    pub frame: u32,
    /// Presentation timestamp in the container stream's time base.
    pub pts: i64,
    /// Decoding timestamp in the container stream's time base (equal to `pts` here).
    pub dts: i64,
    pub keyframe: bool,
    /// Byte offset of the packet in the file.
    pub byte_offset: u64,
    pub size_bytes: u32,
}

/// The video stream of an open input: index, time base, frame rate.
pub(super) struct StreamInfo {
    pub(super) index: usize,
    pub(super) time_base: Rational,
}

pub(super) fn video_stream(path: &Path, input: &format::context::Input) -> Result<StreamInfo> {
    let stream = input
        .streams()
        .best(media::Type::Video)
        .ok_or_else(|| VideoError::corrupt(path, "the file has no video stream"))?;
    Ok(StreamInfo {
        index: stream.index(),
        time_base: stream.time_base(),
    })
}

pub(super) fn open_input(path: &Path) -> Result<format::context::Input> {
    init_for(path)?;
    format::input(path).map_err(|e| VideoError::ffmpeg(path, "opening video for reading", e))
}

/// Builds the frame index of a finished file by demuxing it (no decoding): one entry per packet
/// of its video stream, in decode order, which must also be presentation order (strictly
/// increasing PTS, DTS equal to PTS). Any demuxing error is an error, not an early end.
pub fn index_file(path: &Path) -> Result<Vec<FrameIndexEntry>> {
    let mut input = open_input(path)?;
    let stream = video_stream(path, &input)?;
    let mut index: Vec<FrameIndexEntry> = Vec::new();
    loop {
        let mut packet = Packet::empty();
        match packet.read(&mut input) {
            Ok(()) => {}
            Err(ffmpeg::Error::Eof) => break,
            Err(e) => {
                return Err(VideoError::ffmpeg(
                    path,
                    format!("demuxing packet after frame {}", index.len()),
                    e,
                ));
            }
        }
        if packet.stream() != stream.index {
            continue;
        }
        let frame = u32::try_from(index.len())
            .map_err(|_| VideoError::corrupt(path, "more than 2^32 frames in one stream"))?;
        let pts = packet.pts().ok_or_else(|| {
            VideoError::corrupt(path, format!("packet of frame {frame} has no timestamp"))
        })?;
        let dts = packet.dts().unwrap_or(pts);
        if dts != pts {
            return Err(VideoError::corrupt(
                path,
                format!(
                    "frame {frame} has dts {dts} != pts {pts}: the stream reorders frames (B-frames?)"
                ),
            ));
        }
        if let Some(prev) = index.last() {
            if pts <= prev.pts {
                return Err(VideoError::corrupt(
                    path,
                    format!(
                        "frame {frame}: pts {pts} after {}; decode order is not presentation order",
                        prev.pts
                    ),
                ));
            }
        }
        let byte_offset = u64::try_from(packet.position()).map_err(|_| {
            VideoError::corrupt(
                path,
                format!("packet of frame {frame} has no byte position"),
            )
        })?;
        let size_bytes = u32::try_from(packet.size()).map_err(|_| {
            VideoError::corrupt(path, format!("packet of frame {frame} is over 4 GiB"))
        })?;
        index.push(FrameIndexEntry {
            frame,
            pts,
            dts,
            keyframe: packet.is_key(),
            byte_offset,
            size_bytes,
        });
    }
    Ok(index)
}

/// Counts the frames (video packets) of a file by demuxing only, for `store verify`. A demuxing
/// error (a truncated or damaged container) is an error.
pub fn count_frames(path: &Path) -> Result<u64> {
    let mut input = open_input(path)?;
    let stream = video_stream(path, &input)?;
    let mut count = 0u64;
    loop {
        let mut packet = Packet::empty();
        match packet.read(&mut input) {
            Ok(()) => {
                if packet.stream() == stream.index {
                    count += 1;
                }
            }
            Err(ffmpeg::Error::Eof) => return Ok(count),
            Err(e) => {
                return Err(VideoError::ffmpeg(
                    path,
                    format!("demuxing packet after frame {count}"),
                    e,
                ));
            }
        }
    }
}
