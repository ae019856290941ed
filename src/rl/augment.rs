//! DrQ's random shifts of image observations (`DdqnConfig::augment_shift_px`).
//!
//! Kostrikov, Yarats and Fergus (2020, "Image Augmentation Is All You Need") pad each frame by
//! `pad` pixels, repeating the edge pixels, and crop it back to its size at a random offset:
//! the frame moves by up to `pad` pixels in each direction, a fresh offset for every
//! observation of every minibatch. [`draw`] draws the offsets (serially, from the learner's
//! seeded stream, before any parallel work, so a seed fixes them whatever the thread count) and
//! [`shift_replicate`] applies one to a `u8` frame (HWC) before it becomes the network's input.
//! The replay ring applies them in `ReplayBuffer::frames_of_shifted`; the learner uses them in
//! encoder pre-training and, where the encoder learns along with Q (no fixed encoder), on the
//! frames of s and s′ of every Q update, each with its own offset.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The largest shift the config takes: 8 px is an eighth of a 64 px frame and half of a 16 px
/// one (DrQ's 4 px was chosen for 84 px frames).
pub const MAX_SHIFT_PX: usize = 8;

/// A frame's offset in pixels (rows down, columns right): the output's pixel (y, x) is the
/// input's (y + dy, x + dx), clamped into the frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Shift {
    pub dy: i32,
    pub dx: i32,
}

/// `n` offsets, each coordinate uniform in `-pad..=pad` (DrQ's crop of the padded frame at
/// `0..=2·pad`), from `rng`; none when `pad` is 0 (so nothing is drawn and the stream is left
/// as it was).
pub fn draw(n: usize, pad_px: usize, rng: &mut ChaCha8Rng) -> Vec<Shift> {
    if pad_px == 0 {
        return Vec::new();
    }
    let pad = pad_px.min(MAX_SHIFT_PX) as i32;
    (0..n)
        .map(|_| Shift {
            dy: rng.random_range(-pad..=pad),
            dx: rng.random_range(-pad..=pad),
        })
        .collect()
}

/// Writes `frame` (`height_px × width_px × channels` bytes, HWC) moved by `shift` into `out`,
/// the edge pixels repeated where the shift uncovers the frame's outside (DrQ's replicate
/// padding).
pub fn shift_replicate(
    frame: &[u8],
    channels: usize,
    (height_px, width_px): (usize, usize),
    shift: Shift,
    out: &mut Vec<u8>,
) {
    let c = channels.max(1);
    out.clear();
    out.resize(height_px * width_px * c, 0);
    if height_px == 0 || width_px == 0 {
        return;
    }
    let clamp = |v: usize, d: i32, side: usize| {
        (v as i64 + i64::from(d)).clamp(0, side as i64 - 1) as usize
    };
    for y in 0..height_px {
        let sy = clamp(y, shift.dy, height_px);
        for x in 0..width_px {
            let sx = clamp(x, shift.dx, width_px);
            let src = (sy * width_px + sx) * c;
            let dst = (y * width_px + x) * c;
            if let (Some(from), Some(to)) = (frame.get(src..src + c), out.get_mut(dst..dst + c)) {
                to.copy_from_slice(from);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A 4×3 two-channel frame whose pixel (y, x) holds (10y + x, 100 + 10y + x).
    fn frame() -> Vec<u8> {
        let mut f = Vec::new();
        for y in 0..4u8 {
            for x in 0..3u8 {
                f.extend([10 * y + x, 100 + 10 * y + x]);
            }
        }
        f
    }

    #[test]
    fn no_shift_is_the_frame_itself() {
        let mut out = Vec::new();
        shift_replicate(&frame(), 2, (4, 3), Shift::default(), &mut out);
        assert_eq!(out, frame());
    }

    #[test]
    fn a_shift_moves_the_pixels_and_repeats_the_edge() {
        let mut out = Vec::new();
        // Output (y, x) reads input (y + 1, x − 2), clamped.
        shift_replicate(&frame(), 2, (4, 3), Shift { dy: 1, dx: -2 }, &mut out);
        let at = |y: usize, x: usize| out[(y * 3 + x) * 2];
        assert_eq!(at(0, 2), 10); // input (1, 0)
        assert_eq!(at(0, 0), 10); // input (1, −2) → column 0 repeated
        assert_eq!(at(2, 2), 30); // input (3, 0)
        assert_eq!(at(3, 2), 30); // input (4, 0) → row 3 repeated
        assert_eq!(
            out[(3 * 3 + 2) * 2 + 1],
            130,
            "the second channel moves with the first"
        );
    }

    #[test]
    fn draws_cover_the_range_are_seeded_and_none_at_zero() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let a = draw(2000, 4, &mut rng);
        assert!(
            a.iter()
                .all(|s| (-4..=4).contains(&s.dy) && (-4..=4).contains(&s.dx))
        );
        for v in -4..=4 {
            assert!(
                a.iter().any(|s| s.dy == v) && a.iter().any(|s| s.dx == v),
                "{v}"
            );
        }
        assert_eq!(a, draw(2000, 4, &mut ChaCha8Rng::seed_from_u64(3)));
        let before = rng.clone();
        assert!(draw(64, 0, &mut rng).is_empty());
        assert_eq!(rng, before, "a pad of 0 draws nothing");
    }
}
