//! Concatenating many episodes' camera videos into one MP4 without re-encoding: packets are
//! copied as they are and given new timestamps (frame `k` of the output has PTS `k` in a 1/fps
//! time base), which is valid because hbl's streams have no B-frames and every episode starts
//! with a keyframe. When a stream cannot be copied (FFV1, or episodes whose codec
//! configurations differ) the caller decodes and re-encodes through `store::video` instead.

use std::path::{Path, PathBuf};

use ffmpeg::{Packet, Rational, Rescale, codec, encoder, format, media};
use ffmpeg_next as ffmpeg;

use super::{ExportError, Result};

/// One output MP4 being filled with copied packets.
pub struct RemuxWriter {
    path: PathBuf,
    fps: (u32, u32),
    output: Option<(format::context::Output, Rational)>,
    frames: u64,
    bytes: u64,
}

impl RemuxWriter {
    /// Prepares `path`; the file is created when the first episode is appended (its stream
    /// parameters become the output's).
    pub fn new(path: &Path, fps: (u32, u32)) -> Self {
        RemuxWriter {
            path: path.to_path_buf(),
            fps,
            output: None,
            frames: 0,
            bytes: 0,
        }
    }

    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Appends every video packet of `episode` (an MP4 written by the store); returns the number
    /// of frames copied.
    pub fn append(&mut self, episode: &Path) -> Result<u64> {
        ffmpeg::init().map_err(|e| ExportError::ffmpeg(episode, "initialising FFmpeg", e))?;
        let mut input = format::input(episode)
            .map_err(|e| ExportError::ffmpeg(episode, "opening an episode video", e))?;
        let (index, params) = {
            let stream = input
                .streams()
                .best(media::Type::Video)
                .ok_or_else(|| ExportError::bad(episode, "the file has no video stream"))?;
            (stream.index(), stream.parameters())
        };
        let frame_tb = Rational::new(self.fps.1 as i32, self.fps.0 as i32);
        if self.output.is_none() {
            let mut out = format::output_as(&self.path, "mp4")
                .map_err(|e| ExportError::ffmpeg(&self.path, "creating the output video", e))?;
            {
                let mut stream = out
                    .add_stream(encoder::find(codec::Id::None))
                    .map_err(|e| ExportError::ffmpeg(&self.path, "adding the video stream", e))?;
                stream.set_parameters(params);
                stream.set_time_base(frame_tb);
                let rate = Rational::new(self.fps.0 as i32, self.fps.1 as i32);
                stream.set_avg_frame_rate(rate);
                stream.set_rate(rate);
            }
            out.write_header()
                .map_err(|e| ExportError::ffmpeg(&self.path, "writing the MP4 header", e))?;
            let tb = out
                .stream(0)
                .map(|s| s.time_base())
                .ok_or_else(|| ExportError::bad(&self.path, "the output stream vanished"))?;
            self.output = Some((out, tb));
        }
        let Some((out, out_tb)) = self.output.as_mut() else {
            return Err(ExportError::bad(&self.path, "the output is not open"));
        };
        let mut copied = 0u64;
        loop {
            let mut packet = Packet::empty();
            match packet.read(&mut input) {
                Ok(()) => {}
                Err(ffmpeg::Error::Eof) => break,
                Err(e) => {
                    return Err(ExportError::ffmpeg(
                        episode,
                        format!("demuxing after frame {copied}"),
                        e,
                    ));
                }
            }
            if packet.stream() != index {
                continue;
            }
            let n = i64::try_from(self.frames + copied)
                .map_err(|_| ExportError::bad(&self.path, "too many frames"))?;
            let pts = n.rescale(frame_tb, *out_tb);
            self.bytes += packet.size() as u64;
            packet.set_stream(0);
            packet.set_pts(Some(pts));
            packet.set_dts(Some(pts));
            packet.set_duration(1i64.rescale(frame_tb, *out_tb));
            packet.set_position(-1);
            packet
                .write_interleaved(out)
                .map_err(|e| ExportError::ffmpeg(&self.path, format!("writing frame {n}"), e))?;
            copied += 1;
        }
        self.frames += copied;
        Ok(copied)
    }

    /// Writes the trailer and closes the file.
    pub fn finish(mut self) -> Result<()> {
        if let Some((mut out, _)) = self.output.take() {
            out.write_trailer()
                .map_err(|e| ExportError::ffmpeg(&self.path, "writing the MP4 trailer", e))?;
        }
        Ok(())
    }
}
