//! Camera video for the episode store: encoding frames into one compressed video file per
//! camera and episode, decoding them back (sequentially or at random by frame number), and the
//! per-frame packet index (presentation number, PTS/DTS, keyframe flag, byte offset, size) that
//! makes random access exact and cheap. Everything here talks to FFmpeg through `ffmpeg-next`.
//!
//! This module does not own the manifest, checksums, the step table or where files live: it
//! writes and reads the one file it is given, and returns the [`CodecProfile`],
//! [`EncoderSettings`] and [`FrameIndexEntry`] values for the caller to store.
//!
//! Formats. RGB cameras use H.264 (libx264, the default) or AV1 (libsvtav1) in MP4, or lossless
//! FFV1 (`bgr0`) in Matroska. Depth cameras always use lossless FFV1 `gray16le` in Matroska, the
//! depth in millimetres quantised to `u16` with a step of [`CodecProfile::depth_step_mm`] (see
//! [`quantize_depth_mm`] for the error bound, saturation and non-finite values). No stream has
//! B-frames, so decode order equals presentation order, and frame `k` has PTS `k` in the
//! encoder's time base `1/fps` (integer time only; the container may rescale it, and the index
//! records what the container holds).

use std::cell::RefCell;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ffmpeg::codec::threading;
use ffmpeg::format::Pixel;
use ffmpeg::software::scaling;
use ffmpeg::util::error::EAGAIN;
use ffmpeg::{
    Dictionary, Packet, Rational, Rescale, codec, decoder, encoder, format, frame, media,
};
use ffmpeg_next as ffmpeg;
use serde::{Deserialize, Serialize};

use crate::spec::{CameraKind, CameraSpec};

#[cfg(test)]
mod tests;

/// Stream metadata key (Matroska tag) that records the depth quantisation step of a depth file.
pub const DEPTH_STEP_TAG: &str = "HBL_DEPTH_STEP_MM";

/// Default GOP (keyframe interval) of the lossy codecs, in frames.
pub const DEFAULT_GOP: u32 = 10;

/// Default depth quantisation step in millimetres (range 0..=3276.75 mm).
pub const DEFAULT_DEPTH_STEP_MM: f64 = 0.05;

/// The largest quantised depth value.
pub const DEPTH_MAX_CODE: u16 = u16::MAX;

// ---------------------------------------------------------------------------------------------
// Codec profile
// ---------------------------------------------------------------------------------------------

/// The compression codec of a camera stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VideoCodec {
    /// H.264 through libx264 (lossy, fast, the default for RGB).
    H264,
    /// AV1 through libsvtav1 (lossy, smaller, slower to encode).
    Av1,
    /// FFV1 (lossless); the only codec for depth cameras.
    Ffv1,
}

impl VideoCodec {
    /// The codec's short name as FFmpeg spells it.
    pub fn name(self) -> &'static str {
        match self {
            VideoCodec::H264 => "h264",
            VideoCodec::Av1 => "av1",
            VideoCodec::Ffv1 => "ffv1",
        }
    }

    /// The FFmpeg encoder this crate uses for the codec.
    pub fn encoder_name(self) -> &'static str {
        match self {
            VideoCodec::H264 => "libx264",
            VideoCodec::Av1 => "libsvtav1",
            VideoCodec::Ffv1 => "ffv1",
        }
    }

    /// Whether the linked FFmpeg has this codec's encoder.
    pub fn is_available(self) -> bool {
        init().is_ok() && encoder::find_by_name(self.encoder_name()).is_some()
    }

    fn missing_hint(self) -> &'static str {
        match self {
            VideoCodec::H264 => {
                "install an FFmpeg built with libx264 (Debian: libavcodec59 from the main archive)"
            }
            VideoCodec::Av1 => {
                "install an FFmpeg built with libsvtav1 (Debian 12: libavcodec59 with libsvtav1enc1), or record with --codec h264"
            }
            VideoCodec::Ffv1 => {
                "FFV1 is part of every FFmpeg build; this FFmpeg is unusually trimmed"
            }
        }
    }
}

impl fmt::Display for VideoCodec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for VideoCodec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "h264" => Ok(VideoCodec::H264),
            "av1" => Ok(VideoCodec::Av1),
            "ffv1" => Ok(VideoCodec::Ffv1),
            other => Err(format!(
                "unknown video codec {other:?}; known: h264, av1, ffv1"
            )),
        }
    }
}

/// The container format of a video file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Container {
    /// ISO MP4 (`.mp4`), for H.264 and AV1.
    Mp4,
    /// Matroska (`.mkv`), for FFV1.
    Matroska,
}

impl Container {
    /// FFmpeg's muxer name.
    pub fn muxer_name(self) -> &'static str {
        match self {
            Container::Mp4 => "mp4",
            Container::Matroska => "matroska",
        }
    }

    /// File extension without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            Container::Mp4 => "mp4",
            Container::Matroska => "mkv",
        }
    }
}

/// How a camera stream is compressed: every setting that decides the bytes of the file, fully
/// spelled out so the dataset manifest can record it. Build one with [`CodecProfile::h264`],
/// [`CodecProfile::av1`], [`CodecProfile::ffv1`], [`CodecProfile::depth`] or
/// [`CodecProfile::for_camera`], adjust with the `with_*` methods, and check with
/// [`CodecProfile::validate`]. The derived fields (`encoder`, `pix_fmt`, `container`, `bframes`)
/// are fixed by the codec; `validate` rejects a profile whose fields disagree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CodecProfile {
    pub codec: VideoCodec,
    /// FFmpeg encoder name (`libx264`, `libsvtav1`, `ffv1`).
    pub encoder: String,
    /// Pixel format of the coded stream (`yuv420p`, `bgr0`, `gray16le`).
    pub pix_fmt: String,
    pub container: Container,
    /// Keyframe interval in frames; keyframes fall exactly on frames `0, gop, 2·gop, …`. FFV1
    /// profiles use 1 (every frame is a keyframe).
    pub gop: u32,
    /// B-frames; always 0, so decode order equals presentation order.
    pub bframes: u32,
    /// Constant rate factor of the lossy codecs (libx264 0..=51, libsvtav1 1..=63); `None` for FFV1.
    pub crf: Option<u32>,
    /// Encoder speed preset (libx264: `ultrafast`…`placebo`; libsvtav1: `0`…`13`); `None` for FFV1.
    pub preset: Option<String>,
    /// libx264 `tune` (e.g. `animation`), or `None`.
    pub tune: Option<String>,
    /// Depth quantisation step in millimetres; `Some` exactly for depth (`gray16le`) profiles.
    pub depth_step_mm: Option<f64>,
}

impl Default for CodecProfile {
    fn default() -> Self {
        Self::h264()
    }
}

const X264_PRESETS: [&str; 10] = [
    "ultrafast",
    "superfast",
    "veryfast",
    "faster",
    "fast",
    "medium",
    "slow",
    "slower",
    "veryslow",
    "placebo",
];
const X264_TUNES: [&str; 8] = [
    "film",
    "animation",
    "grain",
    "stillimage",
    "psnr",
    "ssim",
    "fastdecode",
    "zerolatency",
];

impl CodecProfile {
    /// H.264 (libx264 veryfast, crf 23, yuv420p, no B-frames, GOP 10) in MP4: the default.
    pub fn h264() -> Self {
        CodecProfile {
            codec: VideoCodec::H264,
            encoder: "libx264".into(),
            pix_fmt: "yuv420p".into(),
            container: Container::Mp4,
            gop: DEFAULT_GOP,
            bframes: 0,
            crf: Some(23),
            preset: Some("veryfast".into()),
            tune: None,
            depth_step_mm: None,
        }
    }

    /// AV1 (libsvtav1 preset 10, crf 30, yuv420p, low-delay prediction, GOP 10) in MP4.
    pub fn av1() -> Self {
        CodecProfile {
            codec: VideoCodec::Av1,
            encoder: "libsvtav1".into(),
            pix_fmt: "yuv420p".into(),
            container: Container::Mp4,
            gop: DEFAULT_GOP,
            bframes: 0,
            crf: Some(30),
            preset: Some("10".into()),
            tune: None,
            depth_step_mm: None,
        }
    }

    /// Lossless RGB: FFV1 `bgr0` in Matroska, every frame a keyframe.
    pub fn ffv1() -> Self {
        CodecProfile {
            codec: VideoCodec::Ffv1,
            encoder: "ffv1".into(),
            pix_fmt: "bgr0".into(),
            container: Container::Matroska,
            gop: 1,
            bframes: 0,
            crf: None,
            preset: None,
            tune: None,
            depth_step_mm: None,
        }
    }

    /// Depth: FFV1 `gray16le` in Matroska, quantised with the default step of 0.05 mm.
    pub fn depth() -> Self {
        Self::depth_with_step(DEFAULT_DEPTH_STEP_MM)
    }

    /// Depth with a chosen quantisation step (range `0..=65535·step` mm).
    pub fn depth_with_step(step_mm: f64) -> Self {
        CodecProfile {
            pix_fmt: "gray16le".into(),
            depth_step_mm: Some(step_mm),
            ..Self::ffv1()
        }
    }

    /// The profile for a camera: depth cameras always get [`CodecProfile::depth`]; RGB cameras get
    /// the default profile of `codec`.
    pub fn for_camera(kind: CameraKind, codec: VideoCodec) -> Self {
        match (kind, codec) {
            (CameraKind::Depth, _) => Self::depth(),
            (CameraKind::Rgb, VideoCodec::H264) => Self::h264(),
            (CameraKind::Rgb, VideoCodec::Av1) => Self::av1(),
            (CameraKind::Rgb, VideoCodec::Ffv1) => Self::ffv1(),
        }
    }

    /// Sets the keyframe interval (lossy codecs only; FFV1 stays at 1).
    pub fn with_gop(mut self, gop: u32) -> Self {
        self.gop = gop;
        self
    }

    /// Sets the constant rate factor (lossy codecs only).
    pub fn with_crf(mut self, crf: u32) -> Self {
        self.crf = Some(crf);
        self
    }

    /// Sets the encoder preset (lossy codecs only).
    pub fn with_preset(mut self, preset: &str) -> Self {
        self.preset = Some(preset.to_string());
        self
    }

    /// Sets the libx264 tune.
    pub fn with_tune(mut self, tune: Option<&str>) -> Self {
        self.tune = tune.map(str::to_string);
        self
    }

    /// The file extension (without dot) of this profile's container.
    pub fn file_extension(&self) -> &'static str {
        self.container.extension()
    }

    /// One line for humans, e.g. `h264 (libx264 veryfast crf 23, yuv420p, gop 10, mp4)`.
    pub fn summary(&self) -> String {
        let mut knobs = vec![self.encoder.clone()];
        if let Some(p) = &self.preset {
            knobs.push(format!("preset {p}"));
        }
        if let Some(c) = self.crf {
            knobs.push(format!("crf {c}"));
        }
        if let Some(t) = &self.tune {
            knobs.push(format!("tune {t}"));
        }
        let step = self
            .depth_step_mm
            .map(|s| format!(", step {s} mm"))
            .unwrap_or_default();
        format!(
            "{} ({}, {}, gop {}{step}, {})",
            self.codec,
            knobs.join(" "),
            self.pix_fmt,
            self.gop,
            self.container.muxer_name()
        )
    }

    /// Whether this is a depth (`gray16le`) profile.
    pub fn is_depth(&self) -> bool {
        self.depth_step_mm.is_some()
    }

    /// Checks that the fields are consistent and in range. Does not look at FFmpeg.
    pub fn validate(&self) -> Result<(), ProfileError> {
        let bad = |reason: String| {
            Err(ProfileError::Invalid {
                codec: self.codec,
                reason,
            })
        };
        let (encoder, container) = (self.codec.encoder_name(), self.expected_container());
        if self.encoder != encoder {
            return bad(format!(
                "encoder is {:?}, codec {} uses {encoder:?}",
                self.encoder, self.codec
            ));
        }
        if self.container != container {
            return bad(format!(
                "container is {:?}, codec {} uses {container:?}",
                self.container, self.codec
            ));
        }
        if self.bframes != 0 {
            return bad(format!(
                "bframes is {}; hbl streams never have B-frames",
                self.bframes
            ));
        }
        match self.codec {
            VideoCodec::H264 | VideoCodec::Av1 => {
                if self.pix_fmt != "yuv420p" {
                    return bad(format!(
                        "pix_fmt is {:?}; {} profiles use yuv420p",
                        self.pix_fmt, self.codec
                    ));
                }
                if self.depth_step_mm.is_some() {
                    return bad("depth_step_mm is set; depth streams use ffv1 gray16le".into());
                }
                if self.gop == 0 || self.gop > 1000 {
                    return bad(format!("gop is {}; use 1..=1000 frames", self.gop));
                }
                let Some(crf) = self.crf else {
                    return bad("crf is missing".into());
                };
                let Some(preset) = self.preset.as_deref() else {
                    return bad("preset is missing".into());
                };
                if self.codec == VideoCodec::H264 {
                    if crf > 51 {
                        return bad(format!("crf {crf} is outside libx264's 0..=51"));
                    }
                    if !X264_PRESETS.contains(&preset) {
                        return bad(format!(
                            "preset {preset:?} is not a libx264 preset ({})",
                            X264_PRESETS.join(", ")
                        ));
                    }
                    if let Some(tune) = self.tune.as_deref() {
                        if !X264_TUNES.contains(&tune) {
                            return bad(format!(
                                "tune {tune:?} is not a libx264 tune ({})",
                                X264_TUNES.join(", ")
                            ));
                        }
                    }
                } else {
                    if !(1..=63).contains(&crf) {
                        return bad(format!("crf {crf} is outside libsvtav1's 1..=63"));
                    }
                    if !preset.parse::<i32>().is_ok_and(|p| (0..=13).contains(&p)) {
                        return bad(format!(
                            "preset {preset:?} is not a libsvtav1 preset (0..=13)"
                        ));
                    }
                    if self.tune.is_some() {
                        return bad("tune applies to libx264 only".into());
                    }
                }
            }
            VideoCodec::Ffv1 => {
                if self.crf.is_some() || self.preset.is_some() || self.tune.is_some() {
                    return bad("crf, preset and tune do not apply to lossless ffv1".into());
                }
                if self.gop != 1 {
                    return bad(format!(
                        "gop is {}; ffv1 profiles make every frame a keyframe (gop 1)",
                        self.gop
                    ));
                }
                match (self.pix_fmt.as_str(), self.depth_step_mm) {
                    ("bgr0", None) => {}
                    ("gray16le", Some(step)) => {
                        if !(step.is_finite() && (1e-6..=1000.0).contains(&step)) {
                            return bad(format!("depth_step_mm {step} is outside 1e-6..=1000"));
                        }
                    }
                    (pix, step) => {
                        return bad(format!(
                            "pix_fmt {pix:?} with depth_step_mm {step:?}; ffv1 uses bgr0 (RGB, no step) or gray16le (depth, with a step)"
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Validates the profile and checks that the linked FFmpeg has its encoder. Call at start-up
    /// to fail (or let the CLI choose another codec) before any recording starts.
    pub fn probe(&self) -> Result<(), ProfileError> {
        self.validate()?;
        init().map_err(|source| ProfileError::Init { source })?;
        if encoder::find_by_name(self.codec.encoder_name()).is_none() {
            return Err(ProfileError::EncoderMissing {
                codec: self.codec,
                encoder: self.codec.encoder_name(),
                hint: self.codec.missing_hint(),
            });
        }
        Ok(())
    }

    /// The full encoder configuration this profile gives for `camera` at `fps`.
    pub fn settings(
        &self,
        camera: &CameraSpec,
        fps: (u32, u32),
    ) -> Result<EncoderSettings, ProfileError> {
        self.validate()?;
        let bad = |reason: String| {
            Err(ProfileError::Invalid {
                codec: self.codec,
                reason,
            })
        };
        let is_depth_camera = camera.kind == CameraKind::Depth;
        if is_depth_camera != self.is_depth() {
            return bad(format!(
                "camera {} is {:?} but the profile is for {}; use CodecProfile::for_camera",
                camera.name,
                camera.kind,
                if self.is_depth() { "depth" } else { "RGB" }
            ));
        }
        camera.validate().map_err(|reason| ProfileError::Invalid {
            codec: self.codec,
            reason,
        })?;
        let (num, den) = fps;
        if num == 0
            || den == 0
            || num > i32::MAX as u32
            || den > i32::MAX as u32
            || num / den > 1000
        {
            return bad(format!(
                "fps {num}/{den} must be a positive rational of at most 1000"
            ));
        }
        if self.codec == VideoCodec::Av1 && (camera.width_px < 64 || camera.height_px < 64) {
            return bad(format!(
                "libsvtav1 needs frames of at least 64x64, camera {} is {}x{}",
                camera.name, camera.width_px, camera.height_px
            ));
        }
        let gop = self.gop.to_string();
        let mut options = Vec::new();
        match self.codec {
            VideoCodec::H264 => {
                options.push((
                    "preset".to_string(),
                    self.preset.clone().unwrap_or_default(),
                ));
                options.push(("crf".to_string(), self.crf.unwrap_or_default().to_string()));
                if let Some(tune) = &self.tune {
                    options.push(("tune".to_string(), tune.clone()));
                }
                // Keyframes exactly every `gop` frames: no scene-cut keyframes, closed GOPs, no
                // B-frames. (x264 clamps min-keyint to gop/2+1 by itself; with scenecut=0 that
                // changes nothing.)
                options.push((
                    "x264-params".to_string(),
                    format!("keyint={gop}:min-keyint={gop}:scenecut=0:bframes=0:open-gop=0"),
                ));
            }
            VideoCodec::Av1 => {
                options.push((
                    "preset".to_string(),
                    self.preset.clone().unwrap_or_default(),
                ));
                options.push(("crf".to_string(), self.crf.unwrap_or_default().to_string()));
                // pred-struct=1: low-delay prediction (no frames held back for later display,
                // the AV1 analogue of "no B-frames"); irefresh-type=2: closed-GOP key frames.
                options.push((
                    "svtav1-params".to_string(),
                    "pred-struct=1:irefresh-type=2:scd=0".to_string(),
                ));
            }
            VideoCodec::Ffv1 => {
                options.push(("level".to_string(), "3".to_string()));
                options.push(("slicecrc".to_string(), "1".to_string()));
                options.push(("slices".to_string(), "4".to_string()));
            }
        }
        Ok(EncoderSettings {
            codec: self.codec,
            encoder: self.codec.encoder_name().to_string(),
            pix_fmt: self.pix_fmt.clone(),
            container: self.container,
            width_px: camera.width_px,
            height_px: camera.height_px,
            fps,
            time_base: (den, num),
            stream_time_base: None,
            gop: self.gop,
            bframes: 0,
            crf: self.crf,
            preset: self.preset.clone(),
            tune: self.tune.clone(),
            threads: "auto".to_string(),
            options,
            depth_step_mm: self.depth_step_mm,
        })
    }

    fn expected_container(&self) -> Container {
        match self.codec {
            VideoCodec::H264 | VideoCodec::Av1 => Container::Mp4,
            VideoCodec::Ffv1 => Container::Matroska,
        }
    }
}

/// Everything an encoder was (or will be) opened with, for the manifest: the profile's settings
/// plus the camera size, frame rate, time bases and the exact FFmpeg option dictionary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderSettings {
    pub codec: VideoCodec,
    pub encoder: String,
    pub pix_fmt: String,
    pub container: Container,
    pub width_px: u32,
    pub height_px: u32,
    /// Frames per second, as a rational (numerator, denominator).
    pub fps: (u32, u32),
    /// The encoder's time base (numerator, denominator) = 1/fps: frame `k` has PTS `k`.
    pub time_base: (u32, u32),
    /// The container stream's time base after the header was written (MP4 picks a finer one,
    /// Matroska uses 1/1000); `None` before a file exists. Index PTS/DTS are in this time base.
    pub stream_time_base: Option<(i32, i32)>,
    pub gop: u32,
    pub bframes: u32,
    pub crf: Option<u32>,
    pub preset: Option<String>,
    pub tune: Option<String>,
    /// Encoder threads (`auto` = FFmpeg picks one per core).
    pub threads: String,
    /// The private options passed to the encoder, in order.
    pub options: Vec<(String, String)>,
    pub depth_step_mm: Option<f64>,
}

/// What is wrong with a codec profile, or with the FFmpeg it would run on.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    #[error("video codec {codec}: invalid profile: {reason}")]
    Invalid { codec: VideoCodec, reason: String },
    #[error(
        "video codec {codec} needs the FFmpeg encoder {encoder}, which the linked FFmpeg lacks; hint: {hint}"
    )]
    EncoderMissing {
        codec: VideoCodec,
        encoder: &'static str,
        hint: &'static str,
    },
    #[error("FFmpeg failed to initialise: {source}")]
    Init {
        #[source]
        source: ffmpeg::Error,
    },
}

// ---------------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------------

/// Anything that goes wrong writing or reading a video file. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{path}: {source}")]
    Profile {
        path: PathBuf,
        #[source]
        source: ProfileError,
    },
    #[error("{context} in {path}: {source}")]
    Ffmpeg {
        path: PathBuf,
        context: String,
        #[source]
        source: ffmpeg::Error,
    },
    #[error("frame {frame} of camera {camera} in {path}: expected {expected} {unit}, got {got}")]
    FrameLength {
        path: PathBuf,
        camera: String,
        frame: u64,
        expected: usize,
        got: usize,
        unit: &'static str,
    },
    #[error("camera {camera} in {path} is {actual:?}; {operation} needs a {expected:?} camera")]
    WrongKind {
        path: PathBuf,
        camera: String,
        actual: CameraKind,
        expected: CameraKind,
        operation: &'static str,
    },
    #[error("camera {camera}: {path} does not match the camera: {reason}")]
    Mismatch {
        path: PathBuf,
        camera: String,
        reason: String,
    },
    #[error("frame {frame} requested from {path}, whose index has {len} frames")]
    FrameOutOfRange {
        path: PathBuf,
        frame: u32,
        len: usize,
    },
    #[error("{path} is damaged or inconsistent: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("{path}: FFmpeg needs a UTF-8 path without NUL bytes")]
    UnusablePath { path: PathBuf },
    #[error("{path}: no frame was pushed; a video needs at least one frame")]
    NoFrames { path: PathBuf },
    #[error("{path}: the writer failed earlier ({reason}) and accepts no more frames")]
    Poisoned { path: PathBuf, reason: String },
}

impl VideoError {
    fn ffmpeg(path: &Path, context: impl Into<String>, source: ffmpeg::Error) -> Self {
        VideoError::Ffmpeg {
            path: path.to_path_buf(),
            context: context.into(),
            source,
        }
    }

    fn corrupt(path: &Path, reason: impl Into<String>) -> Self {
        VideoError::Corrupt {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }

    /// The file this error is about.
    pub fn path(&self) -> &Path {
        match self {
            VideoError::Profile { path, .. }
            | VideoError::Ffmpeg { path, .. }
            | VideoError::FrameLength { path, .. }
            | VideoError::WrongKind { path, .. }
            | VideoError::Mismatch { path, .. }
            | VideoError::FrameOutOfRange { path, .. }
            | VideoError::Corrupt { path, .. }
            | VideoError::NoFrames { path }
            | VideoError::UnusablePath { path }
            | VideoError::Poisoned { path, .. } => path,
        }
    }
}

type Result<T, E = VideoError> = std::result::Result<T, E>;

// ---------------------------------------------------------------------------------------------
// FFmpeg set-up and small helpers
// ---------------------------------------------------------------------------------------------

/// Initialises FFmpeg once per process and silences its own logging (errors reach the caller as
/// values; FFmpeg's stderr chatter would only duplicate them).
fn init() -> std::result::Result<(), ffmpeg::Error> {
    static INIT: OnceLock<std::result::Result<(), ffmpeg::Error>> = OnceLock::new();
    *INIT.get_or_init(|| {
        let result = ffmpeg::init();
        ffmpeg::log::set_level(ffmpeg::log::Level::Quiet);
        if result.is_ok() {
            tracing::debug!(version = ffmpeg::format::version(), "FFmpeg initialised");
        }
        result
    })
}

/// FFmpeg takes C strings: a path must be UTF-8 without NUL bytes (`ffmpeg-next` would panic).
fn check_path(path: &Path) -> Result<()> {
    match path.to_str() {
        Some(s) if !s.contains('\0') => Ok(()),
        _ => Err(VideoError::UnusablePath {
            path: path.to_path_buf(),
        }),
    }
}

fn init_for(path: &Path) -> Result<()> {
    check_path(path)?;
    init().map_err(|source| VideoError::Profile {
        path: path.to_path_buf(),
        source: ProfileError::Init { source },
    })
}

/// Threads: FFmpeg's automatic count (one per core), with the given threading kind.
fn auto_threads(kind: threading::Type) -> threading::Config {
    let mut config = threading::Config::count(0);
    config.kind = kind;
    config
}

fn is_again(e: &ffmpeg::Error) -> bool {
    matches!(e, ffmpeg::Error::Other { errno } if *errno == EAGAIN)
}

/// The shape of a pixel conversion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct ScaleKey {
    src: Pixel,
    src_w: u32,
    src_h: u32,
    dst: Pixel,
    dst_w: u32,
    dst_h: u32,
}

/// How many converters each thread keeps.
const SCALER_CACHE: usize = 8;

thread_local! {
    /// swscale contexts are not `Send`. Keeping them per thread, rather than inside writers and
    /// readers, lets a `VideoWriter` or `VideoReader` move between threads; each thread builds
    /// the converter it needs once and reuses it.
    static SCALERS: RefCell<Vec<(ScaleKey, scaling::Context)>> = const { RefCell::new(Vec::new()) };
}

fn new_scaler(key: ScaleKey) -> std::result::Result<scaling::Context, ffmpeg::Error> {
    scaling::Context::get(
        key.src,
        key.src_w,
        key.src_h,
        key.dst,
        key.dst_w,
        key.dst_h,
        scaling::Flags::BILINEAR,
    )
}

/// Converts `input` into `output` (allocated to the key's destination shape) with swscale.
fn scale(
    key: ScaleKey,
    input: &frame::Video,
    output: &mut frame::Video,
) -> std::result::Result<(), ffmpeg::Error> {
    SCALERS.with(|cell| {
        let Ok(mut cache) = cell.try_borrow_mut() else {
            return new_scaler(key)?.run(input, output);
        };
        let pos = match cache.iter().position(|(k, _)| *k == key) {
            Some(pos) => pos,
            None => {
                let scaler = new_scaler(key)?;
                if cache.len() >= SCALER_CACHE {
                    cache.remove(0);
                }
                cache.push((key, scaler));
                cache.len() - 1
            }
        };
        cache[pos].1.run(input, output)
    })
}

fn pixel_of(pix_fmt: &str) -> Option<Pixel> {
    match pix_fmt {
        "yuv420p" => Some(Pixel::YUV420P),
        "bgr0" => Some(Pixel::BGRZ),
        "gray16le" => Some(Pixel::GRAY16LE),
        _ => None,
    }
}

/// Quantises one depth value in millimetres to its `u16` code with step `step_mm`:
/// `code = round(mm / step)`, so decoding ([`dequantize_depth_mm`]) is within `step/2` of the
/// original for every finite value in `0..=65535·step` mm (plus the `f32` rounding of the
/// result, at most 2⁻¹² mm below 4 m). Values outside the range saturate: negative values and
/// `-inf` become 0, values above `65535·step` and `+inf` become 65535. `NaN` ("no depth")
/// becomes 0, so a decoded 0.0 means "at the camera, or no reading".
pub fn quantize_depth_mm(mm: f32, step_mm: f64) -> u16 {
    if mm.is_nan() {
        return 0;
    }
    let q = (f64::from(mm) / step_mm).round();
    if q <= 0.0 {
        0
    } else if q >= f64::from(DEPTH_MAX_CODE) {
        DEPTH_MAX_CODE
    } else {
        q as u16
    }
}

/// The depth in millimetres a code stands for: `code · step_mm`.
pub fn dequantize_depth_mm(code: u16, step_mm: f64) -> f32 {
    (f64::from(code) * step_mm) as f32
}

// ---------------------------------------------------------------------------------------------
// Frame index
// ---------------------------------------------------------------------------------------------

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
struct StreamInfo {
    index: usize,
    time_base: Rational,
}

fn video_stream(path: &Path, input: &format::context::Input) -> Result<StreamInfo> {
    let stream = input
        .streams()
        .best(media::Type::Video)
        .ok_or_else(|| VideoError::corrupt(path, "the file has no video stream"))?;
    Ok(StreamInfo {
        index: stream.index(),
        time_base: stream.time_base(),
    })
}

fn open_input(path: &Path) -> Result<format::context::Input> {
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

// ---------------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------------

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
    encoder: encoder::Video,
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
        enc.set_threading(auto_threads(thread_kind));
        if global_header {
            enc.set_flags(codec::Flags::GLOBAL_HEADER);
        }
        let mut options = Dictionary::new();
        for (k, v) in &settings.options {
            options.set(k, v);
        }
        let encoder = enc
            .open_with(options)
            .map_err(|e| ff(&format!("opening encoder {}", settings.encoder), e))?;

        let stream_index = {
            let mut stream = output
                .add_stream(codec)
                .map_err(|e| ff("adding the video stream", e))?;
            stream.set_parameters(&encoder);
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
        output
            .write_header()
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
        state.encoder.send_eof().map_err(|e| {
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
            match self.encoder.receive_packet(&mut packet) {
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

// ---------------------------------------------------------------------------------------------
// Reader
// ---------------------------------------------------------------------------------------------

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
        ctx.set_threading(auto_threads(threading::Type::Frame));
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
