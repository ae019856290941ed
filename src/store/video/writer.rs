//! [`VideoWriter`]: encodes one camera's frames of one episode into one video file and
//! returns its frame index. Used by the episode writer.

use std::path::{Path, PathBuf};

use ffmpeg::codec::threading;
use ffmpeg::format::Pixel;
use ffmpeg::{Dictionary, Packet, Rational, Rescale, codec, encoder, format, frame};
use ffmpeg_next as ffmpeg;

use super::ffmpeg::{ScaleKey, encoder_threads, init_for, is_again, new_scaler, pixel_of, scale};
use super::index::{FrameIndexEntry, index_file};
use super::profile::{CodecProfile, EncoderSettings, ProfileError, VideoCodec};
use super::quirks::{OpenEncoder, encoder_option};
use super::{DEFAULT_DEPTH_STEP_MM, DEPTH_STEP_TAG, Result, VideoError, quantize_depth_mm};
use crate::spec::{CameraKind, CameraSpec};

/// Encodes one camera's frames of one episode into one video file. Push every frame in order,
/// then call [`VideoWriter::finish`]; a writer dropped without `finish` leaves an unfinished
/// file (logged as a warning) that the store must discard.
pub struct VideoWriter {
    path: PathBuf,
    camera: CameraSpec,
    settings: EncoderSettings,
    state: Option<WriterState>,
    pushed: u64,
    poisoned: Option<String>,
}

struct WriterState {
    output: format::context::Output,
    encoder: OpenEncoder,
    stream_index: usize,
    encoder_tb: Rational,
    stream_tb: Rational,
    /// The RGB24 staging frame swscale reads for the lossy codecs (reused; never sent to the
    /// encoder).
    rgb: Option<frame::Video>,
    pixel: Pixel,
    packets: u64,
}

impl VideoWriter {
    /// Creates `path` (overwriting it) and opens an encoder for `camera` with `profile` at `fps`
    /// (a rational: numerator, denominator).
    pub fn create(
        path: &Path,
        camera: &CameraSpec,
        profile: &CodecProfile,
        fps: (u32, u32),
    ) -> Result<Self> {
        let perr = |source| VideoError::Profile {
            path: path.to_path_buf(),
            source,
        };
        init_for(path)?;
        profile.probe().map_err(perr)?;
        let mut settings = profile.settings(camera, fps).map_err(perr)?;
        let pixel = pixel_of(&settings.pix_fmt).ok_or_else(|| {
            perr(ProfileError::Invalid {
                codec: profile.codec,
                reason: format!("unknown pix_fmt {}", settings.pix_fmt),
            })
        })?;
        let ff = |context: &str, e| {
            VideoError::ffmpeg(path, format!("{context} for camera {}", camera.name), e)
        };

        let codec = encoder::find_by_name(&settings.encoder).ok_or_else(|| {
            perr(ProfileError::EncoderMissing {
                codec: profile.codec,
                encoder: profile.codec.encoder_name(),
                hint: profile.codec.missing_hint(),
            })
        })?;
        let mut output = format::output_as(path, profile.container.muxer_name())
            .map_err(|e| ff("creating the output file", e))?;
        let global_header = output
            .format()
            .flags()
            .contains(format::Flags::GLOBAL_HEADER);

        let encoder_tb = Rational::new(fps.1 as i32, fps.0 as i32);
        let frame_rate = Rational::new(fps.0 as i32, fps.1 as i32);
        let mut enc = codec::context::Context::new_with_codec(codec)
            .encoder()
            .video()
            .map_err(|e| ff("allocating the encoder", e))?;
        enc.set_width(camera.width_px);
        enc.set_height(camera.height_px);
        enc.set_format(pixel);
        enc.set_time_base(encoder_tb);
        enc.set_frame_rate(Some(frame_rate));
        enc.set_gop(settings.gop);
        enc.set_max_b_frames(0);
        if pixel == Pixel::YUV420P {
            // swscale's RGB→YUV is BT.601 limited range; say so in the stream.
            enc.set_colorspace(ffmpeg::color::Space::SMPTE170M);
            enc.set_color_range(ffmpeg::color::Range::MPEG);
        }
        let thread_kind = if profile.codec == VideoCodec::Ffv1 {
            threading::Type::Slice
        } else {
            threading::Type::Frame
        };
        enc.set_threading(encoder_threads(thread_kind, settings.threads));
        if global_header {
            enc.set_flags(codec::Flags::GLOBAL_HEADER);
        }
        let mut options = Dictionary::new();
        for (k, v) in &settings.options {
            options.set(k, &encoder_option(profile.codec, k, v));
        }
        let encoder = OpenEncoder::open(enc, profile.codec, options)
            .map_err(|e| ff(&format!("opening encoder {}", settings.encoder), e))?;

        let stream_index = {
            let mut stream = output
                .add_stream(codec)
                .map_err(|e| ff("adding the video stream", e))?;
            stream.set_parameters(&encoder.encoder);
            stream.set_time_base(encoder_tb);
            stream.set_avg_frame_rate(frame_rate);
            stream.set_rate(frame_rate);
            if let Some(step) = settings.depth_step_mm {
                let mut meta = Dictionary::new();
                meta.set(DEPTH_STEP_TAG, &step.to_string());
                stream.set_metadata(meta);
            }
            stream.index()
        };
        // Bit-exact muxing: Matroska's segment and track UIDs from a fixed seed instead of a
        // random one (every FFV1 file differed between two identical runs), and no FFmpeg
        // version string in the header, so a seed fixes the container bytes as well.
        let mut muxer_options = Dictionary::new();
        muxer_options.set("fflags", "+bitexact");
        output
            .write_header_with(muxer_options)
            .map_err(|e| ff("writing the container header", e))?;
        let stream_tb = output
            .stream(stream_index)
            .map(|s| s.time_base())
            .ok_or_else(|| {
                VideoError::corrupt(path, "the video stream vanished after the header")
            })?;
        settings.stream_time_base = Some((stream_tb.numerator(), stream_tb.denominator()));

        let rgb = if pixel == Pixel::YUV420P {
            let key = ScaleKey {
                src: Pixel::RGB24,
                src_w: camera.width_px,
                src_h: camera.height_px,
                dst: Pixel::YUV420P,
                dst_w: camera.width_px,
                dst_h: camera.height_px,
            };
            // Fail now, not at the first frame, if swscale cannot do this conversion.
            new_scaler(key).map_err(|e| ff("creating the RGB to YUV converter", e))?;
            Some(frame::Video::new(
                Pixel::RGB24,
                camera.width_px,
                camera.height_px,
            ))
        } else {
            None
        };
        tracing::debug!(path = %path.display(), camera = %camera.name, codec = %profile.codec, "video writer opened");
        Ok(VideoWriter {
            path: path.to_path_buf(),
            camera: camera.clone(),
            settings,
            state: Some(WriterState {
                output,
                encoder,
                stream_index,
                encoder_tb,
                stream_tb,
                rgb,
                pixel,
                packets: 0,
            }),
            pushed: 0,
            poisoned: None,
        })
    }

    /// The settings the encoder was opened with (for the manifest), including the stream's
    /// time base.
    pub fn settings(&self) -> &EncoderSettings {
        &self.settings
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Frames pushed so far.
    pub fn frames_pushed(&self) -> u64 {
        self.pushed
    }

    /// Encodes one RGB frame: RGB24, row-major, `width·height·3` bytes.
    pub fn push_rgb(&mut self, frame: &[u8]) -> Result<()> {
        self.check_push(CameraKind::Rgb, "push_rgb", frame.len(), "bytes")?;
        let (w, h) = (
            self.camera.width_px as usize,
            self.camera.height_px as usize,
        );
        let n = self.pushed;
        let path = self.path.clone();
        let camera = self.camera.name.clone();
        let state = self.state_mut()?;
        let out = match state.pixel {
            Pixel::BGRZ => {
                let mut f = frame::Video::new(Pixel::BGRZ, w as u32, h as u32);
                let stride = f.stride(0);
                let data = f.data_mut(0);
                for (src, dst) in frame.chunks_exact(w * 3).zip(data.chunks_mut(stride)) {
                    for (s, d) in src.chunks_exact(3).zip(dst.chunks_exact_mut(4)) {
                        d[0] = s[2];
                        d[1] = s[1];
                        d[2] = s[0];
                        d[3] = 0;
                    }
                }
                f
            }
            _ => {
                let Some(rgb) = state.rgb.as_mut() else {
                    return Err(VideoError::corrupt(
                        &path,
                        "writer has no RGB staging frame",
                    ));
                };
                let stride = rgb.stride(0);
                for (src, dst) in frame
                    .chunks_exact(w * 3)
                    .zip(rgb.data_mut(0).chunks_mut(stride))
                {
                    dst[..w * 3].copy_from_slice(src);
                }
                let mut f = frame::Video::new(state.pixel, w as u32, h as u32);
                let key = ScaleKey {
                    src: Pixel::RGB24,
                    src_w: w as u32,
                    src_h: h as u32,
                    dst: state.pixel,
                    dst_w: w as u32,
                    dst_h: h as u32,
                };
                scale(key, rgb, &mut f).map_err(|e| {
                    VideoError::ffmpeg(
                        &path,
                        format!("converting frame {n} of camera {camera} to YUV"),
                        e,
                    )
                })?;
                f.set_color_space(ffmpeg::color::Space::SMPTE170M);
                f.set_color_range(ffmpeg::color::Range::MPEG);
                f
            }
        };
        self.send(out)
    }

    /// Encodes one depth frame: `width·height` values in millimetres, row-major, quantised as
    /// described at [`quantize_depth_mm`].
    pub fn push_depth(&mut self, frame_mm: &[f32]) -> Result<()> {
        self.check_push(
            CameraKind::Depth,
            "push_depth",
            frame_mm.len(),
            "depth values",
        )?;
        let (w, h) = (
            self.camera.width_px as usize,
            self.camera.height_px as usize,
        );
        let step = self.settings.depth_step_mm.unwrap_or(DEFAULT_DEPTH_STEP_MM);
        let mut f = frame::Video::new(Pixel::GRAY16LE, w as u32, h as u32);
        let stride = f.stride(0);
        for (src, dst) in frame_mm
            .chunks_exact(w)
            .zip(f.data_mut(0).chunks_mut(stride))
        {
            for (&mm, d) in src.iter().zip(dst.chunks_exact_mut(2)) {
                d.copy_from_slice(&quantize_depth_mm(mm, step).to_le_bytes());
            }
        }
        self.send(f)
    }

    /// Flushes the encoder, writes the trailer, closes the file and returns its frame index,
    /// built by demuxing the finished file. Fails unless exactly as many frames came back as
    /// were pushed, each at the timestamp it was given.
    pub fn finish(mut self) -> Result<Vec<FrameIndexEntry>> {
        if let Some(reason) = self.poisoned.clone() {
            return Err(VideoError::Poisoned {
                path: self.path.clone(),
                reason,
            });
        }
        let path = self.path.clone();
        let camera = self.camera.name.clone();
        let pushed = self.pushed;
        let mut state = self
            .state
            .take()
            .ok_or_else(|| VideoError::corrupt(&path, "writer already finished"))?;
        state.encoder.encoder.send_eof().map_err(|e| {
            VideoError::ffmpeg(&path, format!("flushing the encoder of camera {camera}"), e)
        })?;
        state.drain(&path, &camera, pushed)?;
        state.output.write_trailer().map_err(|e| {
            VideoError::ffmpeg(&path, format!("writing the trailer of camera {camera}"), e)
        })?;
        let (encoder_tb, stream_tb, packets) = (state.encoder_tb, state.stream_tb, state.packets);
        drop(state); // closes the file
        if pushed == 0 {
            return Err(VideoError::NoFrames { path });
        }
        if packets != pushed {
            return Err(VideoError::corrupt(
                &path,
                format!("the encoder returned {packets} packets for {pushed} frames"),
            ));
        }

        let index = index_file(&path)?;
        if index.len() as u64 != pushed {
            return Err(VideoError::corrupt(
                &path,
                format!(
                    "{} frames read back from the finished file, {pushed} pushed",
                    index.len()
                ),
            ));
        }
        for e in &index {
            let expected = i64::from(e.frame).rescale(encoder_tb, stream_tb);
            if e.pts != expected {
                return Err(VideoError::corrupt(
                    &path,
                    format!(
                        "frame {} has pts {} in the file, expected {expected}",
                        e.frame, e.pts
                    ),
                ));
            }
        }
        if index.first().is_some_and(|e| !e.keyframe) {
            return Err(VideoError::corrupt(
                &path,
                "the first frame is not a keyframe",
            ));
        }
        tracing::debug!(path = %path.display(), camera = %camera, frames = pushed, "video finished");
        Ok(index)
    }

    fn check_push(
        &self,
        kind: CameraKind,
        operation: &'static str,
        got: usize,
        unit: &'static str,
    ) -> Result<()> {
        if let Some(reason) = &self.poisoned {
            return Err(VideoError::Poisoned {
                path: self.path.clone(),
                reason: reason.clone(),
            });
        }
        if self.camera.kind != kind {
            return Err(VideoError::WrongKind {
                path: self.path.clone(),
                camera: self.camera.name.clone(),
                actual: self.camera.kind,
                expected: kind,
                operation,
            });
        }
        let px = self.camera.width_px as usize * self.camera.height_px as usize;
        let expected = if kind == CameraKind::Rgb { px * 3 } else { px };
        if got != expected {
            return Err(VideoError::FrameLength {
                path: self.path.clone(),
                camera: self.camera.name.clone(),
                frame: self.pushed,
                expected,
                got,
                unit,
            });
        }
        Ok(())
    }

    fn state_mut(&mut self) -> Result<&mut WriterState> {
        let path = &self.path;
        self.state
            .as_mut()
            .ok_or_else(|| VideoError::corrupt(path, "writer already finished"))
    }

    fn send(&mut self, mut frame: frame::Video) -> Result<()> {
        let n = self.pushed;
        let pts =
            i64::try_from(n).map_err(|_| VideoError::corrupt(&self.path, "too many frames"))?;
        frame.set_pts(Some(pts));
        let path = self.path.clone();
        let camera = self.camera.name.clone();
        let state = self.state_mut()?;
        let result = state
            .encoder
            .encoder
            .send_frame(&frame)
            .map_err(|e| {
                VideoError::ffmpeg(&path, format!("encoding frame {n} of camera {camera}"), e)
            })
            .and_then(|()| state.drain(&path, &camera, n));
        match result {
            Ok(()) => {
                self.pushed += 1;
                Ok(())
            }
            Err(e) => {
                self.poisoned = Some(e.to_string());
                Err(e)
            }
        }
    }
}

impl WriterState {
    /// Moves every packet the encoder has ready into the file.
    fn drain(&mut self, path: &Path, camera: &str, frame: u64) -> Result<()> {
        loop {
            let mut packet = Packet::empty();
            match self.encoder.encoder.receive_packet(&mut packet) {
                Ok(()) => {}
                Err(ffmpeg::Error::Eof) => return Ok(()),
                Err(e) if is_again(&e) => return Ok(()),
                Err(e) => {
                    return Err(VideoError::ffmpeg(
                        path,
                        format!("encoding frame {frame} of camera {camera}"),
                        e,
                    ));
                }
            }
            packet.set_stream(self.stream_index);
            if packet.duration() == 0 {
                // MP4 derives the last sample's duration from this; without it the last frame
                // is dropped.
                packet.set_duration(1);
            }
            packet.rescale_ts(self.encoder_tb, self.stream_tb);
            packet.write_interleaved(&mut self.output).map_err(|e| {
                VideoError::ffmpeg(
                    path,
                    format!("writing packet {} of camera {camera}", self.packets),
                    e,
                )
            })?;
            self.packets += 1;
        }
    }
}

impl VideoWriter {
    /// Drops an unfinished stream on purpose (its episode is being discarded), without the
    /// warning an accidental drop gets.
    pub fn abandon(mut self) {
        self.state = None;
    }
}

impl Drop for VideoWriter {
    fn drop(&mut self) {
        if self.state.is_some() {
            tracing::warn!(path = %self.path.display(), frames = self.pushed, "video writer dropped without finish; the file is incomplete");
        }
    }
}
