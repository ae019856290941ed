//! Workarounds for the encoder libraries' own defects, applied where an encoder is opened,
//! used and closed, and kept out of the recorded settings (a dataset's manifest names the
//! options hbl chose, not these).
//!
//! - **SVT-AV1** (1.4, Debian 12's) keeps process-wide state that every encoder's
//!   initialisation writes and every teardown frees (the CPU topology, the instance count,
//!   lookup tables) without a lock of its own. Recording workers opening and closing AV1
//!   encoders at the same moment crashed the process (SIGSEGV or abort in 2 of 20 runs of
//!   `hbl record --codec av1 --workers 8`, and in every run of the test
//!   `av1_writers_opened_and_closed_on_many_threads_at_once_all_finish`). Openings and
//!   closings of AV1 encoders take turns ([`SvtAv1Turn`]); encoding runs concurrently.
//! - **x264** (0.164) on a CPU with AVX-512 reads memory it never wrote: the same frames
//!   encoded to other bytes depending on what the heap held before (an output path one
//!   character longer changed an episode's video; with glibc's malloc perturbation on, every
//!   run agreed). Its AVX-512 functions are therefore left out (`asm=AVX2`, which keeps
//!   every other extension it detects here; its SSE4.2 and AVX2 functions wrote the same
//!   bytes, so this costs speed only: about 3% of a 224 px recording).

use std::borrow::Cow;
use std::sync::{Condvar, Mutex, PoisonError};

use ffmpeg_next::{Dictionary, encoder};

use super::profile::VideoCodec;

/// Whether a libsvtav1 encoder is being opened or closed.
static SVT_AV1_BUSY: Mutex<bool> = Mutex::new(false);
static SVT_AV1_FREED: Condvar = Condvar::new();

/// One turn at opening or closing a libsvtav1 encoder, held until dropped. (A flag under a
/// mutex rather than the mutex's guard, so that a writer holding its closing turn stays
/// `Send`.)
struct SvtAv1Turn;

impl SvtAv1Turn {
    /// Waits for the turn when `codec` is AV1; `None` for the other codecs, which need none.
    fn take(codec: VideoCodec) -> Option<Self> {
        if codec != VideoCodec::Av1 {
            return None;
        }
        // A panic elsewhere while the flag's mutex was held leaves the flag itself valid.
        let mut busy = SVT_AV1_BUSY.lock().unwrap_or_else(PoisonError::into_inner);
        while *busy {
            busy = SVT_AV1_FREED
                .wait(busy)
                .unwrap_or_else(PoisonError::into_inner);
        }
        *busy = true;
        Some(SvtAv1Turn)
    }
}

impl Drop for SvtAv1Turn {
    fn drop(&mut self) {
        *SVT_AV1_BUSY.lock().unwrap_or_else(PoisonError::into_inner) = false;
        SVT_AV1_FREED.notify_one();
    }
}

/// An opened encoder whose opening and closing, for the codecs that need it, take an
/// [`SvtAv1Turn`]: `drop` takes the turn into `closing`, and the fields are then dropped in
/// order, the encoder (closing it) before the turn.
pub(super) struct OpenEncoder {
    pub(super) encoder: encoder::Video,
    codec: VideoCodec,
    closing: Option<SvtAv1Turn>,
}

impl OpenEncoder {
    /// Opens `encoder` (of `codec`) with `options`, on its turn where the codec needs one; a
    /// failed opening closes it again within the same turn.
    pub(super) fn open(
        encoder: encoder::video::Video,
        codec: VideoCodec,
        options: Dictionary,
    ) -> Result<Self, ffmpeg_next::Error> {
        let turn = SvtAv1Turn::take(codec);
        let opened = encoder.open_with(options);
        drop(turn);
        Ok(Self {
            encoder: opened?,
            codec,
            closing: None,
        })
    }
}

impl Drop for OpenEncoder {
    fn drop(&mut self) {
        self.closing = SvtAv1Turn::take(self.codec);
    }
}

/// The value FFmpeg is given for the encoder option `key` of `codec` that hbl's settings set
/// to `value`: x264's parameters leave its AVX-512 functions out on a CPU that has them.
pub(super) fn encoder_option<'a>(codec: VideoCodec, key: &str, value: &'a str) -> Cow<'a, str> {
    if codec == VideoCodec::H264 && key == "x264-params" && x264_would_use_avx512() {
        Cow::Owned(format!("{value}:asm=AVX2"))
    } else {
        Cow::Borrowed(value)
    }
}

/// Whether x264 would pick its AVX-512 functions here (it needs F, CD, BW, DQ and VL, with the
/// operating system saving their registers, as `is_x86_feature_detected!` checks); such a CPU
/// has every extension x264's AVX2 set names.
fn x264_would_use_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512cd")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && std::arch::is_x86_feature_detected!("bmi2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
