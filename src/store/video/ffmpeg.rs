//! FFmpeg set-up and small helpers shared by the writer, reader and index: one-time
//! initialisation, path checks, threading, the per-thread swscale cache and pixel formats.

use std::cell::RefCell;
use std::path::Path;
use std::sync::OnceLock;

use ffmpeg::codec::threading;
use ffmpeg::format::Pixel;
use ffmpeg::frame;
use ffmpeg::software::scaling;
use ffmpeg::util::error::EAGAIN;
use ffmpeg_next as ffmpeg;

use super::{ProfileError, Result, VideoError};

/// Initialises FFmpeg once per process and silences its own logging (errors reach the caller as
/// values; FFmpeg's stderr chatter would only duplicate them).
pub(super) fn init() -> std::result::Result<(), ffmpeg::Error> {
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
pub(super) fn check_path(path: &Path) -> Result<()> {
    match path.to_str() {
        Some(s) if !s.contains('\0') => Ok(()),
        _ => Err(VideoError::UnusablePath {
            path: path.to_path_buf(),
        }),
    }
}

pub(super) fn init_for(path: &Path) -> Result<()> {
    check_path(path)?;
    init().map_err(|source| VideoError::Profile {
        path: path.to_path_buf(),
        source: ProfileError::Init { source },
    })
}

/// Threads: FFmpeg's automatic count (one per core), with the given threading kind.
pub(super) fn auto_threads(kind: threading::Type) -> threading::Config {
    encoder_threads(kind, 0)
}

/// Threads: `count` of the given kind, or FFmpeg's automatic count for 0.
pub(super) fn encoder_threads(kind: threading::Type, count: u32) -> threading::Config {
    let mut config = threading::Config::count(count as usize);
    config.kind = kind;
    config
}

pub(super) fn is_again(e: &ffmpeg::Error) -> bool {
    matches!(e, ffmpeg::Error::Other { errno } if *errno == EAGAIN)
}

/// The shape of a pixel conversion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct ScaleKey {
    pub(super) src: Pixel,
    pub(super) src_w: u32,
    pub(super) src_h: u32,
    pub(super) dst: Pixel,
    pub(super) dst_w: u32,
    pub(super) dst_h: u32,
}

/// How many converters each thread keeps.
const SCALER_CACHE: usize = 8;

thread_local! {
    /// swscale contexts are not `Send`. Keeping them per thread, rather than inside writers and
    /// readers, lets a `VideoWriter` or `VideoReader` move between threads; each thread builds
    /// the converter it needs once and reuses it.
    static SCALERS: RefCell<Vec<(ScaleKey, scaling::Context)>> = const { RefCell::new(Vec::new()) };
}

pub(super) fn new_scaler(key: ScaleKey) -> std::result::Result<scaling::Context, ffmpeg::Error> {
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
pub(super) fn scale(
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

pub(super) fn pixel_of(pix_fmt: &str) -> Option<Pixel> {
    match pix_fmt {
        "yuv420p" => Some(Pixel::YUV420P),
        "bgr0" => Some(Pixel::BGRZ),
        "gray16le" => Some(Pixel::GRAY16LE),
        _ => None,
    }
}
