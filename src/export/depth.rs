//! Depth cameras outside hbl. The store keeps depth as `u16` codes (`millimetres / step`, FFV1
//! `gray16le` in Matroska); other tools want something else:
//!
//! - LeRobot reads MP4 through PyAV/torchcodec and, for features marked `is_depth_map`, 12-bit
//!   codes mapped linearly (or logarithmically) onto `[depth_min, depth_max]` metres. Export maps
//!   the stored codes onto 12-bit values with a [`DepthMapping`] chosen from the data — value
//!   `v` stands for stored code `min_code + v·k` — and encodes them losslessly as HEVC Rext
//!   `gray12le` in MP4 ([`DepthVideoWriter`]: libx265 `lossless=1`, every frame intra). When a
//!   camera's codes span at most 4096 values, `k = 1` and the export is exact; otherwise every
//!   12-bit step is `k` stored steps and depth is kept to within `⌊k/2⌋·step` mm, which the
//!   export states. The mapping is described in LeRobot's own terms (`video.depth_min/max`,
//!   `use_log: false`) and exactly in the sidecar.
//!   Every file is decoded again after writing and compared value for value with what was
//!   encoded ([`check_lossless`]): libx265's inter-coded lossless mode is not always lossless
//!   (seen with x265 3.5 at small sizes), which is why every frame is intra.
//! - Foxglove takes depth as `foxglove.RawImage` with encoding `16UC1`: the stored codes as they
//!   are (see `mcap`).
//!
//! [`DepthVideoReader`] decodes any single-plane or YUV video into the integer samples of its
//! first plane, for import.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ffmpeg::format::Pixel;
use ffmpeg::util::error::EAGAIN;
use ffmpeg::{Dictionary, Packet, Rational, codec, decoder, encoder, format, frame};
use ffmpeg_next as ffmpeg;
use serde::{Deserialize, Serialize};

use super::{ExportError, Result};
use crate::store::Dataset;
use crate::store::video::quantize_depth_mm;

/// The largest 12-bit value (LeRobot's `DEPTH_QMAX`).
pub const QMAX: u16 = 4095;
/// The encoder depth videos are written with.
pub const ENCODER: &str = "libx265";
/// The pixel format of exported depth videos.
pub const PIX_FMT: &str = "gray12le";

/// How a depth camera's stored codes map to the 12-bit values of an exported video: value `v`
/// stands for stored code `min_code + v·codes_per_value`, i.e. `(min_code + v·k)·step_mm` mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthMapping {
    /// The store's quantisation step (mm per code).
    pub step_mm: f64,
    /// The stored code of value 0.
    pub min_code: u16,
    /// Stored codes per 12-bit value (`k`, at least 1).
    pub codes_per_value: u16,
}

impl DepthMapping {
    /// The mapping for codes in `min_code..=max_code`: the smallest `k` that fits them in 12 bits.
    pub fn for_range(step_mm: f64, min_code: u16, max_code: u16) -> Self {
        let span = u32::from(max_code.saturating_sub(min_code));
        let k = span.div_ceil(u32::from(QMAX)).max(1);
        DepthMapping {
            step_mm,
            min_code,
            codes_per_value: u16::try_from(k).unwrap_or(u16::MAX),
        }
    }

    /// The 12-bit value of a stored code (nearest; saturating at both ends).
    pub fn value(&self, code: u16) -> u16 {
        let off = u32::from(code.saturating_sub(self.min_code));
        let k = u32::from(self.codes_per_value.max(1));
        let v = (off + k / 2) / k;
        u16::try_from(v.min(u32::from(QMAX))).unwrap_or(QMAX)
    }

    /// The stored code a 12-bit value stands for.
    pub fn code(&self, value: u16) -> u16 {
        let c = u32::from(self.min_code)
            + u32::from(value.min(QMAX)) * u32::from(self.codes_per_value.max(1));
        u16::try_from(c).unwrap_or(u16::MAX)
    }

    /// Millimetres of a 12-bit value.
    pub fn mm(&self, value: u16) -> f32 {
        (f64::from(self.code(value)) * self.step_mm) as f32
    }

    /// Whether every stored code survives exactly.
    pub fn is_exact(&self) -> bool {
        self.codes_per_value <= 1
    }

    /// Millimetres per 12-bit step.
    pub fn quantum_mm(&self) -> f64 {
        f64::from(self.codes_per_value.max(1)) * self.step_mm
    }

    /// The largest difference (mm) between a stored depth and the one the video gives back.
    pub fn max_error_mm(&self) -> f64 {
        f64::from(self.codes_per_value.max(1) / 2) * self.step_mm
    }

    /// Depth of value 0, in metres (LeRobot's `video.depth_min`).
    pub fn depth_min_m(&self) -> f64 {
        f64::from(self.min_code) * self.step_mm / 1000.0
    }

    /// Depth of value [`QMAX`], in metres (LeRobot's `video.depth_max`).
    pub fn depth_max_m(&self) -> f64 {
        (f64::from(self.min_code) + f64::from(QMAX) * f64::from(self.codes_per_value.max(1)))
            * self.step_mm
            / 1000.0
    }

    /// One line for humans: what precision the export keeps.
    pub fn precision(&self) -> String {
        if self.is_exact() {
            format!(
                "exact (one 12-bit step per stored step of {} mm)",
                self.step_mm
            )
        } else {
            format!(
                "within {} mm (one 12-bit step is {} stored steps = {} mm)",
                self.max_error_mm(),
                self.codes_per_value,
                self.quantum_mm()
            )
        }
    }
}

/// LeRobot's own depth quantisation (`lerobot.datasets.depth_utils.dequantize_depth`): a
/// 12-bit value `v` is `depth_min + v/qmax·(depth_max − depth_min)` metres, or with `use_log`
/// `exp(log(depth_min+shift) + v/qmax·(log(depth_max+shift) − log(depth_min+shift))) − shift`,
/// clamped to `[depth_min, depth_max]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeRobotDepth {
    pub depth_min_m: f64,
    pub depth_max_m: f64,
    pub shift_m: f64,
    pub use_log: bool,
    pub qmax: f64,
}

impl Default for LeRobotDepth {
    /// LeRobot's defaults (`DEFAULT_DEPTH_MIN/MAX/SHIFT/USE_LOG`).
    fn default() -> Self {
        LeRobotDepth {
            depth_min_m: 0.01,
            depth_max_m: 10.0,
            shift_m: 3.5,
            use_log: true,
            qmax: f64::from(QMAX),
        }
    }
}

impl LeRobotDepth {
    /// Reads the parameters of a depth feature's `info` block (LeRobot's defaults where absent).
    pub fn from_info(info: &serde_json::Value) -> Self {
        let d = LeRobotDepth::default();
        let num = |k: &str, default: f64| {
            info.get(k)
                .and_then(|v| {
                    v.as_f64()
                        .or_else(|| v.as_str().and_then(|s| s.trim().parse().ok()))
                })
                .filter(|x| x.is_finite())
                .unwrap_or(default)
        };
        let use_log = match info.get("video.use_log") {
            Some(serde_json::Value::Bool(b)) => *b,
            Some(serde_json::Value::String(s)) => s.trim().eq_ignore_ascii_case("true"),
            _ => d.use_log,
        };
        LeRobotDepth {
            depth_min_m: num("video.depth_min", d.depth_min_m),
            depth_max_m: num("video.depth_max", d.depth_max_m),
            shift_m: num("video.shift", d.shift_m),
            use_log,
            qmax: num("video.qmax", d.qmax).max(1.0),
        }
    }

    /// Millimetres of a decoded value.
    pub fn mm(&self, value: u16) -> f32 {
        let t = f64::from(value) / self.qmax;
        let m = if self.use_log {
            let lo = (self.depth_min_m + self.shift_m).ln();
            let hi = (self.depth_max_m + self.shift_m).ln();
            (lo + t * (hi - lo)).exp() - self.shift_m
        } else {
            self.depth_min_m + t * (self.depth_max_m - self.depth_min_m)
        };
        let (lo, hi) = (
            self.depth_min_m.min(self.depth_max_m),
            self.depth_max_m.max(self.depth_min_m),
        );
        (m.clamp(lo, hi) * 1000.0) as f32
    }

    /// Whether the parameters can be used (`depth_min + shift > 0` in log mode, a range).
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.depth_max_m <= self.depth_min_m {
            return Err(format!(
                "video.depth_max {} is not above video.depth_min {}",
                self.depth_max_m, self.depth_min_m
            ));
        }
        if self.use_log && self.depth_min_m + self.shift_m <= 0.0 {
            return Err(format!(
                "video.depth_min + video.shift = {} must be positive for logarithmic depth",
                self.depth_min_m + self.shift_m
            ));
        }
        Ok(())
    }
}

fn init(path: &Path) -> Result<()> {
    static INIT: OnceLock<std::result::Result<(), ffmpeg::Error>> = OnceLock::new();
    let r = *INIT.get_or_init(|| {
        let r = ffmpeg::init();
        ffmpeg::log::set_level(ffmpeg::log::Level::Quiet);
        r
    });
    r.map_err(|e| ExportError::ffmpeg(path, "initialising FFmpeg", e))?;
    match path.to_str() {
        Some(s) if !s.contains('\0') => Ok(()),
        _ => Err(ExportError::bad(
            path,
            "FFmpeg needs a UTF-8 path without NUL bytes",
        )),
    }
}

/// Whether the linked FFmpeg can write depth videos (has libx265).
pub fn encoder_available() -> bool {
    ffmpeg::init().is_ok() && encoder::find_by_name(ENCODER).is_some()
}

fn is_again(e: &ffmpeg::Error) -> bool {
    matches!(e, ffmpeg::Error::Other { errno } if *errno == EAGAIN)
}

/// Writes 12-bit depth frames as lossless HEVC `gray12le` in MP4, every frame a keyframe, frame
/// `k` at PTS `k` in a 1/fps time base.
pub struct DepthVideoWriter {
    path: PathBuf,
    width: u32,
    height: u32,
    output: format::context::Output,
    encoder: encoder::Video,
    stream_index: usize,
    encoder_tb: Rational,
    stream_tb: Rational,
    pushed: u64,
    packets: u64,
}

impl DepthVideoWriter {
    /// The libx265 options: lossless, intra only, no B-frames, quiet, no per-frame info SEI.
    pub const X265_PARAMS: &'static str = "lossless=1:keyint=1:min-keyint=1:bframes=0:scenecut=0:info=0:repeat-headers=0:log-level=error";

    /// Creates `path` (overwriting it) for `width`×`height` frames at `fps`.
    pub fn create(path: &Path, width: u32, height: u32, fps: (u32, u32)) -> Result<Self> {
        init(path)?;
        let ff = |context: &str, e: ffmpeg::Error| ExportError::ffmpeg(path, context, e);
        let codec = encoder::find_by_name(ENCODER).ok_or_else(|| {
            ExportError::Plan(format!(
                "this FFmpeg has no {ENCODER} encoder, which depth export to LeRobot needs; hint: install an FFmpeg built with libx265 (Debian: libavcodec59)"
            ))
        })?;
        let mut output =
            format::output_as(path, "mp4").map_err(|e| ff("creating the depth video", e))?;
        let global_header = output
            .format()
            .flags()
            .contains(format::Flags::GLOBAL_HEADER);
        let (num, den) = (
            i32::try_from(fps.0).unwrap_or(i32::MAX),
            i32::try_from(fps.1).unwrap_or(1),
        );
        let encoder_tb = Rational::new(den, num);
        let rate = Rational::new(num, den);
        let mut enc = codec::context::Context::new_with_codec(codec)
            .encoder()
            .video()
            .map_err(|e| ff("allocating the depth encoder", e))?;
        enc.set_width(width);
        enc.set_height(height);
        enc.set_format(Pixel::GRAY12LE);
        enc.set_time_base(encoder_tb);
        enc.set_frame_rate(Some(rate));
        enc.set_gop(1);
        enc.set_max_b_frames(0);
        if global_header {
            enc.set_flags(codec::Flags::GLOBAL_HEADER);
        }
        let mut options = Dictionary::new();
        options.set("preset", "fast");
        options.set("x265-params", Self::X265_PARAMS);
        let encoder = enc
            .open_with(options)
            .map_err(|e| ff("opening libx265 (lossless gray12le)", e))?;
        let stream_index = {
            let mut stream = output
                .add_stream(codec)
                .map_err(|e| ff("adding the depth stream", e))?;
            stream.set_parameters(&encoder);
            stream.set_time_base(encoder_tb);
            stream.set_avg_frame_rate(rate);
            stream.set_rate(rate);
            stream.index()
        };
        output
            .write_header()
            .map_err(|e| ff("writing the MP4 header", e))?;
        let stream_tb = output
            .stream(stream_index)
            .map(|s| s.time_base())
            .ok_or_else(|| ExportError::bad(path, "the depth stream vanished"))?;
        Ok(DepthVideoWriter {
            path: path.to_path_buf(),
            width,
            height,
            output,
            encoder,
            stream_index,
            encoder_tb,
            stream_tb,
            pushed: 0,
            packets: 0,
        })
    }

    /// Encodes one frame of `width·height` 12-bit values (row-major).
    pub fn push(&mut self, values: &[u16]) -> Result<()> {
        let (w, h) = (self.width as usize, self.height as usize);
        if values.len() != w * h {
            return Err(ExportError::bad(
                &self.path,
                format!(
                    "depth frame {} has {} values, expected {}",
                    self.pushed,
                    values.len(),
                    w * h
                ),
            ));
        }
        let mut f = frame::Video::new(Pixel::GRAY12LE, self.width, self.height);
        let stride = f.stride(0);
        for (src, dst) in values.chunks_exact(w).zip(f.data_mut(0).chunks_mut(stride)) {
            for (&v, d) in src.iter().zip(dst.chunks_exact_mut(2)) {
                d.copy_from_slice(&v.min(QMAX).to_le_bytes());
            }
        }
        let pts = i64::try_from(self.pushed)
            .map_err(|_| ExportError::bad(&self.path, "too many frames"))?;
        f.set_pts(Some(pts));
        self.encoder.send_frame(&f).map_err(|e| {
            ExportError::ffmpeg(&self.path, format!("encoding depth frame {pts}"), e)
        })?;
        self.pushed += 1;
        self.drain()
    }

    fn drain(&mut self) -> Result<()> {
        loop {
            let mut packet = Packet::empty();
            match self.encoder.receive_packet(&mut packet) {
                Ok(()) => {}
                Err(ffmpeg::Error::Eof) => return Ok(()),
                Err(e) if is_again(&e) => return Ok(()),
                Err(e) => {
                    return Err(ExportError::ffmpeg(
                        &self.path,
                        format!("encoding depth frame {}", self.packets),
                        e,
                    ));
                }
            }
            packet.set_stream(self.stream_index);
            if packet.duration() == 0 {
                packet.set_duration(1);
            }
            packet.rescale_ts(self.encoder_tb, self.stream_tb);
            packet.write_interleaved(&mut self.output).map_err(|e| {
                ExportError::ffmpeg(
                    &self.path,
                    format!("writing depth packet {}", self.packets),
                    e,
                )
            })?;
            self.packets += 1;
        }
    }

    /// Bytes written so far (what the file holds now).
    pub fn bytes(&self) -> u64 {
        std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0)
    }

    /// Flushes the encoder and closes the file; returns the number of frames.
    pub fn finish(mut self) -> Result<u64> {
        self.encoder
            .send_eof()
            .map_err(|e| ExportError::ffmpeg(&self.path, "flushing the depth encoder", e))?;
        self.drain()?;
        self.output
            .write_trailer()
            .map_err(|e| ExportError::ffmpeg(&self.path, "writing the MP4 trailer", e))?;
        if self.packets != self.pushed {
            return Err(ExportError::bad(
                &self.path,
                format!(
                    "the depth encoder returned {} packets for {} frames",
                    self.packets, self.pushed
                ),
            ));
        }
        Ok(self.pushed)
    }
}

/// How the integer samples of a decoded plane are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sample {
    U8,
    U16Le,
    U16Be,
}

fn sample_of(p: Pixel) -> Option<Sample> {
    use Pixel::*;
    match p {
        GRAY8 | YUV420P | YUVJ420P | YUV422P | YUVJ422P | YUV444P | YUVJ444P | NV12 => {
            Some(Sample::U8)
        }
        GRAY9LE | GRAY10LE | GRAY12LE | GRAY14LE | GRAY16LE | YUV420P9LE | YUV420P10LE
        | YUV420P12LE | YUV420P14LE | YUV420P16LE | YUV422P10LE | YUV422P12LE | YUV444P10LE
        | YUV444P12LE | YUV444P16LE => Some(Sample::U16Le),
        GRAY9BE | GRAY10BE | GRAY12BE | GRAY14BE | GRAY16BE | YUV420P10BE | YUV420P12BE
        | YUV444P12BE | YUV444P16BE => Some(Sample::U16Be),
        // `Pixel` has a `None` variant of its own.
        _ => Option::None,
    }
}

/// Decodes a video into the integer samples of its first plane (the grey or luma values),
/// sequentially or by frame number (forward within the file; backwards reopens it).
pub struct DepthVideoReader {
    path: PathBuf,
    width: u32,
    height: u32,
    input: format::context::Input,
    stream_index: usize,
    stream_tb: Rational,
    decoder: decoder::Video,
    frame: frame::Video,
    demux_eof: bool,
    /// The number of the next frame `next` returns.
    position: u32,
}

impl DepthVideoReader {
    /// Opens `path`; its frames must be `width`×`height`.
    pub fn open(path: &Path, width: u32, height: u32) -> Result<Self> {
        init(path)?;
        let ff = |context: &str, e: ffmpeg::Error| ExportError::ffmpeg(path, context, e);
        let input = format::input(path).map_err(|e| ff("opening a depth video", e))?;
        let (stream_index, parameters, tb) = {
            let s = input
                .streams()
                .best(ffmpeg::media::Type::Video)
                .ok_or_else(|| ExportError::bad(path, "the file has no video stream"))?;
            (s.index(), s.parameters(), s.time_base())
        };
        let ctx = codec::context::Context::from_parameters(parameters)
            .map_err(|e| ff("reading the depth stream's parameters", e))?;
        let mut dec = ctx.decoder();
        dec.set_packet_time_base(tb);
        let decoder = dec
            .video()
            .map_err(|e| ff("opening the depth decoder", e))?;
        if decoder.width() != width || decoder.height() != height {
            return Err(ExportError::bad(
                path,
                format!(
                    "the depth video is {}x{}, the feature says {width}x{height}",
                    decoder.width(),
                    decoder.height()
                ),
            ));
        }
        if sample_of(decoder.format()).is_none() && decoder.format() != Pixel::None {
            return Err(ExportError::bad(
                path,
                format!(
                    "depth video pixel format {:?} is not a grey or planar YUV format",
                    decoder.format()
                ),
            ));
        }
        Ok(DepthVideoReader {
            path: path.to_path_buf(),
            width,
            height,
            input,
            stream_index,
            stream_tb: tb,
            decoder,
            frame: frame::Video::empty(),
            demux_eof: false,
            position: 0,
        })
    }

    /// The container stream's time base (the unit of the file's packet timestamps).
    pub fn stream_time_base(&self) -> (i32, i32) {
        (self.stream_tb.numerator(), self.stream_tb.denominator())
    }

    /// Decodes the next frame's first plane into `out` (`width·height` values); `false` at the
    /// end of the stream.
    pub fn next(&mut self, out: &mut [u16]) -> Result<bool> {
        loop {
            match self.decoder.receive_frame(&mut self.frame) {
                Ok(()) => {
                    self.copy_plane(out)?;
                    self.position += 1;
                    return Ok(true);
                }
                Err(ffmpeg::Error::Eof) => return Ok(false),
                Err(e) if is_again(&e) => {}
                Err(e) => {
                    return Err(ExportError::ffmpeg(
                        &self.path,
                        format!("decoding depth frame {}", self.position),
                        e,
                    ));
                }
            }
            if self.demux_eof {
                return Ok(false);
            }
            let mut packet = Packet::empty();
            match packet.read(&mut self.input) {
                Ok(()) => {
                    if packet.stream() == self.stream_index {
                        self.decoder.send_packet(&packet).map_err(|e| {
                            ExportError::ffmpeg(
                                &self.path,
                                format!("decoding depth frame {}", self.position),
                                e,
                            )
                        })?;
                    }
                }
                Err(ffmpeg::Error::Eof) => {
                    self.demux_eof = true;
                    self.decoder.send_eof().map_err(|e| {
                        ExportError::ffmpeg(&self.path, "flushing the depth decoder", e)
                    })?;
                }
                Err(e) => {
                    return Err(ExportError::ffmpeg(
                        &self.path,
                        format!("demuxing depth frame {}", self.position),
                        e,
                    ));
                }
            }
        }
    }

    /// Decodes frame `k` (in presentation order) into `out`.
    pub fn read(&mut self, k: u32, out: &mut [u16]) -> Result<()> {
        if k < self.position {
            *self = DepthVideoReader::open(&self.path, self.width, self.height)?;
        }
        while self.position <= k {
            if !self.next(out)? {
                return Err(ExportError::bad(
                    &self.path,
                    format!("the depth video ends before frame {k}"),
                ));
            }
        }
        Ok(())
    }

    fn copy_plane(&self, out: &mut [u16]) -> Result<()> {
        let (w, h) = (self.width as usize, self.height as usize);
        let f = &self.frame;
        if f.width() != self.width || f.height() != self.height || out.len() != w * h {
            return Err(ExportError::bad(
                &self.path,
                format!(
                    "decoded a {}x{} depth frame, expected {}x{}",
                    f.width(),
                    f.height(),
                    self.width,
                    self.height
                ),
            ));
        }
        let sample = sample_of(f.format()).ok_or_else(|| {
            ExportError::bad(
                &self.path,
                format!(
                    "depth video pixel format {:?} is not a grey or planar YUV format",
                    f.format()
                ),
            )
        })?;
        let stride = f.stride(0);
        let data = f.data(0);
        for (y, row) in out.chunks_exact_mut(w).enumerate() {
            let src = data
                .get(y * stride..)
                .ok_or_else(|| ExportError::bad(&self.path, "decoded depth plane is too short"))?;
            match sample {
                Sample::U8 => {
                    for (d, &s) in row.iter_mut().zip(src) {
                        *d = u16::from(s);
                    }
                }
                Sample::U16Le => {
                    for (d, s) in row.iter_mut().zip(src.chunks_exact(2)) {
                        *d = u16::from_le_bytes([s[0], s[1]]);
                    }
                }
                Sample::U16Be => {
                    for (d, s) in row.iter_mut().zip(src.chunks_exact(2)) {
                        *d = u16::from_be_bytes([s[0], s[1]]);
                    }
                }
            }
        }
        Ok(())
    }
}

/// Reads every frame of a depth camera of one episode as stored codes, calling `each(k, codes)`.
pub(crate) fn for_each_code_frame(
    ds: &Dataset,
    id: u64,
    camera: &str,
    mut each: impl FnMut(usize, &[u16]) -> Result<()>,
) -> Result<usize> {
    let cfg = ds.camera(camera)?;
    let step = cfg
        .profile
        .depth_step_mm
        .unwrap_or(crate::store::video::DEFAULT_DEPTH_STEP_MM);
    let px = cfg.spec.width_px as usize * cfg.spec.height_px as usize;
    let mut reader = ds.frames(id, camera)?;
    let mut mm = vec![0f32; px];
    let mut codes = vec![0u16; px];
    let mut k = 0usize;
    while reader.next_depth(&mut mm)? {
        for (c, &m) in codes.iter_mut().zip(&mm) {
            *c = quantize_depth_mm(m, step);
        }
        each(k, &codes)?;
        k += 1;
    }
    Ok(k)
}

/// The smallest and largest stored code of a depth camera over some episodes.
pub(crate) fn code_range(ds: &Dataset, ids: &[u64], camera: &str) -> Result<(u16, u16)> {
    let (mut lo, mut hi) = (u16::MAX, 0u16);
    for &id in ids {
        for_each_code_frame(ds, id, camera, |_, codes| {
            for &c in codes {
                lo = lo.min(c);
                hi = hi.max(c);
            }
            Ok(())
        })?;
    }
    if lo > hi {
        return Ok((0, 0));
    }
    Ok((lo, hi))
}

/// Decodes the finished depth video at `path` (the episodes `ids` of `camera`, in order) and
/// checks that every value is the one `mapping` gives the stored code; an encoder that is not
/// lossless is an error naming the first differing frame.
pub(crate) fn check_lossless(
    ds: &Dataset,
    ids: &[u64],
    camera: &str,
    mapping: &DepthMapping,
    path: &Path,
) -> Result<u64> {
    let spec = ds.camera(camera)?.spec.clone();
    let px = spec.width_px as usize * spec.height_px as usize;
    let mut reader = DepthVideoReader::open(path, spec.width_px, spec.height_px)?;
    let mut decoded = vec![0u16; px];
    let mut frame = 0u64;
    for &id in ids {
        for_each_code_frame(ds, id, camera, |k, codes| {
            if !reader.next(&mut decoded)? {
                return Err(ExportError::bad(
                    path,
                    format!("the depth video ends at frame {frame} (episode {id} frame {k})"),
                ));
            }
            if let Some(i) = codes
                .iter()
                .zip(&decoded)
                .position(|(&c, &d)| mapping.value(c) != d)
            {
                return Err(ExportError::bad(
                    path,
                    format!(
                        "depth frame {frame} (episode {id} frame {k}) pixel {i} decodes to {} instead of {}: {ENCODER} was not lossless; hint: report this with the FFmpeg and x265 versions",
                        decoded[i],
                        mapping.value(codes[i])
                    ),
                ));
            }
            frame += 1;
            Ok(())
        })?;
    }
    if reader.next(&mut decoded)? {
        return Err(ExportError::bad(
            path,
            format!("the depth video has more than the {frame} frames written"),
        ));
    }
    Ok(frame)
}

/// A quantisation step (mm) whose 16-bit range reaches `max_mm`: 0.05 mm (the store's default)
/// or the next of 0.1, 0.2, 0.25, 0.5, 1, 2, 5, 10 mm that does.
pub fn step_for_max_mm(max_mm: f64) -> f64 {
    const STEPS: [f64; 9] = [0.05, 0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0];
    STEPS
        .iter()
        .copied()
        .find(|s| s * f64::from(u16::MAX) >= max_mm)
        .unwrap_or(10.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn narrow_ranges_map_exactly_and_wide_ones_within_half_a_quantum() {
        let m = DepthMapping::for_range(0.05, 1000, 5000);
        assert!(m.is_exact());
        for c in [1000u16, 1001, 4321, 5000] {
            assert_eq!(m.code(m.value(c)), c);
        }
        assert_eq!(m.max_error_mm(), 0.0);
        let w = DepthMapping::for_range(0.05, 1777, 20000);
        assert_eq!(w.codes_per_value, 5);
        for c in 1777u16..20000 {
            let back = w.code(w.value(c));
            assert!(back.abs_diff(c) <= 2, "{c} -> {back}");
        }
        assert!((w.max_error_mm() - 0.1).abs() < 1e-12);
        assert!((w.depth_min_m() - 0.08885).abs() < 1e-12);
        // Saturation below the range and above it.
        assert_eq!(w.value(0), 0);
        assert_eq!(w.value(u16::MAX), QMAX);
        let full = DepthMapping::for_range(0.05, 0, u16::MAX);
        assert_eq!(full.codes_per_value, 17);
        assert_eq!(full.code(QMAX), u16::MAX);
    }

    #[test]
    fn lerobots_dequantisation_matches_its_formula() {
        let lin = LeRobotDepth {
            depth_min_m: 0.1,
            depth_max_m: 0.5,
            shift_m: 0.0,
            use_log: false,
            qmax: 4095.0,
        };
        assert!((lin.mm(0) - 100.0).abs() < 1e-4);
        assert!((lin.mm(4095) - 500.0).abs() < 1e-3);
        let log = LeRobotDepth::default();
        assert!((log.mm(0) - 10.0).abs() < 1e-3);
        assert!((log.mm(4095) - 10_000.0).abs() < 1e-2);
        assert!(log.mm(2048) > 10.0 && log.mm(2048) < 10_000.0);
        assert!(
            LeRobotDepth {
                depth_max_m: 0.0,
                ..lin
            }
            .validate()
            .is_err()
        );
        assert_eq!(step_for_max_mm(3000.0), 0.05);
        assert_eq!(step_for_max_mm(10_000.0), 0.2);
    }
}
