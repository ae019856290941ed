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
//!
//! Layout: `profile` (codec profiles and encoder settings, for the configuration and the
//! manifest), `index` (the frame index, for the writer and `verify`), `writer` (encoding, for
//! the episode writer), `reader` (decoding, for the dataset reader and the exporters) and
//! `ffmpeg` (set-up and helpers they share); this file holds the error type, the format's
//! constants and depth quantisation, and re-exports everything callers use.

use std::path::{Path, PathBuf};

use crate::spec::CameraKind;

mod ffmpeg;
mod index;
mod profile;
mod quirks;
mod reader;
mod writer;

pub use index::{FrameIndexEntry, count_frames, index_file};
pub use profile::{CodecProfile, Container, EncoderSettings, ProfileError, VideoCodec};
pub use reader::VideoReader;
pub use writer::VideoWriter;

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

/// Anything that goes wrong writing or reading a video file. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{source} ({path})")]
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
        source: ffmpeg_next::Error,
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
    #[error("damaged or inconsistent: {reason} ({path})")]
    Corrupt { path: PathBuf, reason: String },
    #[error("FFmpeg needs a UTF-8 path without NUL bytes: {path}")]
    UnusablePath { path: PathBuf },
    #[error("no frame was pushed; a video needs at least one frame ({path})")]
    NoFrames { path: PathBuf },
    #[error("the writer failed earlier ({reason}) and accepts no more frames ({path})")]
    Poisoned { path: PathBuf, reason: String },
}

impl VideoError {
    fn ffmpeg(path: &Path, context: impl Into<String>, source: ffmpeg_next::Error) -> Self {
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
