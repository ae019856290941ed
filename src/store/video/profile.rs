//! Codec profiles: which codec, container, GOP, CRF, preset and tune a camera is encoded with
//! ([`CodecProfile`]), their validation against what this FFmpeg build offers, and the exact
//! encoder settings ([`EncoderSettings`]) a profile turns into for the manifest. Used by the
//! dataset configuration, the writer and the manifest; touches FFmpeg only to probe encoders.

use std::fmt;

use ffmpeg::encoder;
use ffmpeg_next as ffmpeg;
use serde::{Deserialize, Serialize};

use super::ffmpeg::init;
use super::{DEFAULT_DEPTH_STEP_MM, DEFAULT_GOP};
use crate::spec::{CameraKind, CameraSpec};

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

    pub(super) fn missing_hint(self) -> &'static str {
        match self {
            VideoCodec::H264 => {
                "install an FFmpeg built with libx264 (Debian: libavcodec59 from the main archive)"
            }
            VideoCodec::Av1 => {
                "install an FFmpeg built with libsvtav1 (Debian 12: libavcodec59 with libsvtav1enc1), or use the h264 codec"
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
            threads: match self.codec {
                VideoCodec::H264 => 1,
                VideoCodec::Av1 | VideoCodec::Ffv1 => 0,
            },
            options,
            depth_step_mm: self.depth_step_mm,
        })
    }

    pub(super) fn expected_container(&self) -> Container {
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
    /// Encoder threads; 0 lets FFmpeg pick one per core. libx264 gets 1: its output depends on
    /// its thread count (1 and 2 cores wrote other bytes of the same frames), and a seed fixes
    /// a recording's files whatever machine records it. One thread was also as fast (224 px
    /// frames, `--workers` 1 and 2 on two cores); AV1 and FFV1 (fixed slices) write the same
    /// bytes for any count.
    pub threads: u32,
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
