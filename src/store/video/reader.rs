//! [`VideoReader`]: decodes one camera's video file sequentially or by frame number with the
//! file's index. Used by the dataset reader and the exporters.

use std::path::{Path, PathBuf};

use ffmpeg::codec::threading;
use ffmpeg::format::Pixel;
use ffmpeg::{Packet, Rational, Rescale, codec, decoder, format, frame};
use ffmpeg_next as ffmpeg;

use super::ffmpeg::{ScaleKey, auto_threads, is_again, scale};
use super::index::{FrameIndexEntry, open_input, video_stream};
use super::{DEPTH_STEP_TAG, Result, VideoError, dequantize_depth_mm};
use crate::spec::{CameraKind, CameraSpec};

/// How decoded frames become caller frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// Any YUV/RGB format, through swscale to RGB24.
    Scaled,
    /// FFV1 `bgr0`, copied byte for byte (exact).
    Bgr0,
    /// FFV1 `gray16le`, dequantised to millimetres.
    Gray16,
}

/// Decodes one camera's video file, sequentially ([`VideoReader::next_rgb`]) or by frame number
/// with the file's index ([`VideoReader::read_frame_rgb`]). One decoder stays open across calls:
/// reading forward within a GOP never seeks, and memory stays bounded (a few decoded frames,
/// never the episode).
pub struct VideoReader {
    path: PathBuf,
    camera: CameraSpec,
    input: format::context::Input,
    stream_index: usize,
    stream_tb: Rational,
    decoder: decoder::Video,
    layout: Layout,
    depth_step_mm: f64,
    rgb: frame::Video,
    /// The last frame returned.
    decoded: frame::Video,
    /// Where the decoder receives into; swapped with `decoded` on success.
    scratch: frame::Video,
    /// PTS (stream time base) of `decoded`, or `None` after a seek or at the start.
    last_pts: Option<i64>,
    demux_eof: bool,
    frames_decoded: u64,
}

impl VideoReader {
    /// Opens `path` for `camera`: checks that the file's video stream has the camera's size and
    /// kind (a depth camera needs a `gray16le` stream with a recorded quantisation step).
    pub fn open(path: &Path, camera: &CameraSpec) -> Result<Self> {
        Self::open_with(path, camera, auto_threads(threading::Type::Frame))
    }

    /// Opens `path` as `open` does with a single-threaded decoder, which reads no packet past
    /// the one of the frame it returns (frame threads read one more per thread): for a file of
    /// which only some parts are present (`store::ranged`).
    pub fn open_single_threaded(path: &Path, camera: &CameraSpec) -> Result<Self> {
        Self::open_with(path, camera, threading::Config::count(1))
    }

    fn open_with(path: &Path, camera: &CameraSpec, threads: threading::Config) -> Result<Self> {
        let input = open_input(path)?;
        let stream = video_stream(path, &input)?;
        let mismatch = |reason: String| VideoError::Mismatch {
            path: path.to_path_buf(),
            camera: camera.name.clone(),
            reason,
        };
        let (parameters, step_tag) = {
            let s = input
                .stream(stream.index)
                .ok_or_else(|| VideoError::corrupt(path, "video stream vanished"))?;
            (
                s.parameters(),
                s.metadata().get(DEPTH_STEP_TAG).map(str::to_string),
            )
        };
        let mut ctx = codec::context::Context::from_parameters(parameters)
            .map_err(|e| VideoError::ffmpeg(path, "reading the stream's codec parameters", e))?;
        ctx.set_threading(threads);
        let mut dec = ctx.decoder();
        dec.set_packet_time_base(stream.time_base);
        let decoder = dec
            .video()
            .map_err(|e| VideoError::ffmpeg(path, "opening the video decoder", e))?;
        if decoder.width() != camera.width_px || decoder.height() != camera.height_px {
            return Err(mismatch(format!(
                "the video is {}x{}, the camera {}x{}",
                decoder.width(),
                decoder.height(),
                camera.width_px,
                camera.height_px
            )));
        }
        let format = decoder.format();
        let (layout, depth_step_mm) = match camera.kind {
            CameraKind::Depth => {
                if format != Pixel::GRAY16LE {
                    return Err(mismatch(format!(
                        "a depth camera needs a gray16le stream, the file has {format:?}"
                    )));
                }
                let tag = step_tag.ok_or_else(|| {
                    mismatch(format!("the depth stream has no {DEPTH_STEP_TAG} tag"))
                })?;
                let step: f64 = tag
                    .trim()
                    .parse()
                    .ok()
                    .filter(|s: &f64| s.is_finite() && *s > 0.0)
                    .ok_or_else(|| {
                        VideoError::corrupt(
                            path,
                            format!("{DEPTH_STEP_TAG} is {tag:?}, not a positive number"),
                        )
                    })?;
                (Layout::Gray16, step)
            }
            CameraKind::Rgb => match format {
                Pixel::GRAY16LE => {
                    return Err(mismatch(
                        "an RGB camera cannot read a gray16le depth stream".into(),
                    ));
                }
                Pixel::BGRZ => (Layout::Bgr0, 0.0),
                _ => (Layout::Scaled, 0.0),
            },
        };
        Ok(VideoReader {
            path: path.to_path_buf(),
            camera: camera.clone(),
            input,
            stream_index: stream.index,
            stream_tb: stream.time_base,
            decoder,
            layout,
            depth_step_mm,
            rgb: frame::Video::new(Pixel::RGB24, camera.width_px, camera.height_px),
            decoded: frame::Video::empty(),
            scratch: frame::Video::empty(),
            last_pts: None,
            demux_eof: false,
            frames_decoded: 0,
        })
    }

    /// The container stream's time base (the unit of the index's PTS/DTS).
    pub fn stream_time_base(&self) -> (i32, i32) {
        (self.stream_tb.numerator(), self.stream_tb.denominator())
    }

    /// The depth quantisation step recorded in a depth file (0 for RGB).
    pub fn depth_step_mm(&self) -> f64 {
        self.depth_step_mm
    }

    /// Decodes the next frame in order into `out` (RGB24, `width·height·3` bytes). Returns
    /// `false` at the end of the stream. After a random read this continues after that frame.
    pub fn next_rgb(&mut self, out: &mut [u8]) -> Result<bool> {
        self.check_out(CameraKind::Rgb, "next_rgb", out.len())?;
        if !self.decode_next()? {
            return Ok(false);
        }
        self.convert_rgb(out)?;
        Ok(true)
    }

    /// Decodes the next depth frame in order into `out` (`width·height` millimetres). Returns
    /// `false` at the end of the stream.
    pub fn next_depth(&mut self, out: &mut [f32]) -> Result<bool> {
        self.check_out(CameraKind::Depth, "next_depth", out.len())?;
        if !self.decode_next()? {
            return Ok(false);
        }
        self.convert_depth(out)?;
        Ok(true)
    }

    /// Decodes frame `k` into `out` (RGB24) using the file's `index`: seeks to the keyframe at or
    /// before `k` (unless the decoder is already between it and `k`), then decodes forward to
    /// the frame whose PTS is exactly the index's PTS for `k`.
    pub fn read_frame_rgb(
        &mut self,
        index: &[FrameIndexEntry],
        k: u32,
        out: &mut [u8],
    ) -> Result<()> {
        self.check_out(CameraKind::Rgb, "read_frame_rgb", out.len())?;
        self.seek_decode(index, k)?;
        self.convert_rgb(out)
    }

    /// Decodes depth frame `k` into `out` (millimetres); see [`VideoReader::read_frame_rgb`].
    pub fn read_frame_depth(
        &mut self,
        index: &[FrameIndexEntry],
        k: u32,
        out: &mut [f32],
    ) -> Result<()> {
        self.check_out(CameraKind::Depth, "read_frame_depth", out.len())?;
        self.seek_decode(index, k)?;
        self.convert_depth(out)
    }

    fn check_out(&self, kind: CameraKind, operation: &'static str, got: usize) -> Result<()> {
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
        let (expected, unit) = if kind == CameraKind::Rgb {
            (px * 3, "bytes")
        } else {
            (px, "depth values")
        };
        if got != expected {
            return Err(VideoError::FrameLength {
                path: self.path.clone(),
                camera: self.camera.name.clone(),
                frame: self.frames_decoded,
                expected,
                got,
                unit,
            });
        }
        Ok(())
    }

    /// Decodes the next frame into `self.decoded`; `false` at the end of the stream.
    fn decode_next(&mut self) -> Result<bool> {
        loop {
            match self.decoder.receive_frame(&mut self.scratch) {
                Ok(()) => {
                    std::mem::swap(&mut self.decoded, &mut self.scratch);
                    let pts = self
                        .decoded
                        .pts()
                        .or(self.decoded.timestamp())
                        .ok_or_else(|| {
                            VideoError::corrupt(
                                &self.path,
                                format!("decoded frame {} has no timestamp", self.frames_decoded),
                            )
                        })?;
                    self.last_pts = Some(pts);
                    self.frames_decoded += 1;
                    return Ok(true);
                }
                Err(ffmpeg::Error::Eof) => {
                    self.last_pts = None;
                    return Ok(false);
                }
                Err(e) if is_again(&e) => {}
                Err(e) => return Err(self.decode_error(e)),
            }
            if self.demux_eof {
                // The decoder was told the stream ended and still asks for input: nothing left.
                self.last_pts = None;
                return Ok(false);
            }
            let mut packet = Packet::empty();
            match packet.read(&mut self.input) {
                Ok(()) => {
                    if packet.stream() == self.stream_index {
                        self.decoder
                            .send_packet(&packet)
                            .map_err(|e| self.decode_error(e))?;
                    }
                }
                Err(ffmpeg::Error::Eof) => {
                    self.demux_eof = true;
                    self.decoder.send_eof().map_err(|e| self.decode_error(e))?;
                }
                Err(e) => {
                    let after = self
                        .last_pts
                        .map_or("the start".to_string(), |p| format!("pts {p}"));
                    return Err(VideoError::ffmpeg(
                        &self.path,
                        format!("demuxing camera {} after {after}", self.camera.name),
                        e,
                    ));
                }
            }
        }
    }

    fn decode_error(&self, e: ffmpeg::Error) -> VideoError {
        let after = self
            .last_pts
            .map_or("the start".to_string(), |p| format!("pts {p}"));
        VideoError::ffmpeg(
            &self.path,
            format!("decoding camera {} after {after}", self.camera.name),
            e,
        )
    }

    /// Repositions the demuxer at the keyframe at or before `pts` and resets the decoder.
    ///
    /// `Input::seek` is `avformat_seek_file` on stream -1, so the target is in AV_TIME_BASE
    /// microseconds; with `max_ts = ts` the demuxer picks the last keyframe at or before it.
    /// Both containers' time bases are coarser than 1 µs, so the round trip pts → µs → pts is
    /// exact. Which frame the decoder then lands on is checked by PTS, never assumed.
    fn seek_to(&mut self, pts: i64) -> Result<()> {
        let ts = pts.rescale(self.stream_tb, ffmpeg::rescale::TIME_BASE);
        self.input.seek(ts, ..ts).map_err(|e| {
            VideoError::ffmpeg(
                &self.path,
                format!("seeking camera {} to pts {pts}", self.camera.name),
                e,
            )
        })?;
        self.decoder.flush();
        self.demux_eof = false;
        self.last_pts = None;
        Ok(())
    }

    fn seek_decode(&mut self, index: &[FrameIndexEntry], k: u32) -> Result<()> {
        let entry = index.get(k as usize).ok_or(VideoError::FrameOutOfRange {
            path: self.path.clone(),
            frame: k,
            len: index.len(),
        })?;
        if entry.frame != k {
            return Err(VideoError::corrupt(
                &self.path,
                format!("index row {k} holds frame {}", entry.frame),
            ));
        }
        let target = entry.pts;
        if self.last_pts == Some(target) {
            return Ok(()); // the frame is still in hand
        }
        let keyframe = index[..=k as usize]
            .iter()
            .rposition(|e| e.keyframe)
            .ok_or_else(|| {
                VideoError::corrupt(
                    &self.path,
                    format!("the index has no keyframe at or before frame {k}"),
                )
            })?;
        // Decoding on is cheaper than seeking when the decoder sits inside k's GOP, before k.
        let position = self
            .last_pts
            .filter(|&p| p < target)
            .and_then(|p| index.binary_search_by_key(&p, |e| e.pts).ok());
        let forward = position.is_some_and(|i| keyframe <= i + 1);
        if !forward {
            self.seek_to(index[keyframe].pts)?;
        }
        let mut restarted = false;
        loop {
            if !self.decode_next()? {
                return Err(VideoError::corrupt(
                    &self.path,
                    format!(
                        "frame {k} (pts {target}) is in the index but the stream ended before it"
                    ),
                ));
            }
            let pts = self.last_pts.unwrap_or(i64::MIN);
            if pts == target {
                return Ok(());
            }
            if pts > target {
                if restarted {
                    return Err(VideoError::corrupt(
                        &self.path,
                        format!(
                            "frame {k} (pts {target}) is in the index but the decoder went from below it to pts {pts}"
                        ),
                    ));
                }
                // The demuxer landed past the keyframe: start over from the first frame.
                tracing::debug!(path = %self.path.display(), k, pts, target, "seek overshot; decoding from the start");
                restarted = true;
                self.seek_to(index[0].pts)?;
            }
        }
    }

    fn convert_rgb(&mut self, out: &mut [u8]) -> Result<()> {
        let (w, h) = (self.camera.width_px, self.camera.height_px);
        let row = w as usize * 3;
        let (fw, fh, format) = (
            self.decoded.width(),
            self.decoded.height(),
            self.decoded.format(),
        );
        if self.layout == Layout::Bgr0 && format == Pixel::BGRZ && fw == w && fh == h {
            let stride = self.decoded.stride(0);
            for (src, dst) in self
                .decoded
                .data(0)
                .chunks(stride)
                .zip(out.chunks_exact_mut(row))
            {
                for (s, d) in src.chunks_exact(4).zip(dst.chunks_exact_mut(3)) {
                    d[0] = s[2];
                    d[1] = s[1];
                    d[2] = s[0];
                }
            }
            return Ok(());
        }
        if format == Pixel::None || fw == 0 || fh == 0 {
            return Err(VideoError::corrupt(
                &self.path,
                "the decoder returned an empty frame",
            ));
        }
        let key = ScaleKey {
            src: format,
            src_w: fw,
            src_h: fh,
            dst: Pixel::RGB24,
            dst_w: w,
            dst_h: h,
        };
        scale(key, &self.decoded, &mut self.rgb).map_err(|e| {
            VideoError::ffmpeg(
                &self.path,
                format!(
                    "converting camera {} from {format:?} to RGB",
                    self.camera.name
                ),
                e,
            )
        })?;
        let stride = self.rgb.stride(0);
        for (src, dst) in self
            .rgb
            .data(0)
            .chunks(stride)
            .zip(out.chunks_exact_mut(row))
        {
            dst.copy_from_slice(&src[..row]);
        }
        Ok(())
    }

    fn convert_depth(&mut self, out: &mut [f32]) -> Result<()> {
        let (w, h) = (self.camera.width_px, self.camera.height_px);
        let f = &self.decoded;
        if f.format() != Pixel::GRAY16LE || f.width() != w || f.height() != h {
            return Err(VideoError::corrupt(
                &self.path,
                format!(
                    "decoded a {:?} {}x{} frame, expected gray16le {w}x{h}",
                    f.format(),
                    f.width(),
                    f.height()
                ),
            ));
        }
        let stride = f.stride(0);
        let step = self.depth_step_mm;
        for (src, dst) in f
            .data(0)
            .chunks(stride)
            .zip(out.chunks_exact_mut(w as usize))
        {
            for (s, d) in src.chunks_exact(2).zip(dst.iter_mut()) {
                *d = dequantize_depth_mm(u16::from_le_bytes([s[0], s[1]]), step);
            }
        }
        Ok(())
    }
}
