//! α, the share of playback transitions, as a direct knob (the reference only reached it
//! indirectly, through sleeps and env counts). `AlphaMixer` says, step after step, whether the
//! next transition should come from playback or from a live environment so that after any
//! number of transitions the playback share is within one transition of α — deterministic,
//! with no randomness and no dependence on how fast either kind of environment is.

/// Where the next transition comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Playback,
    Live,
}

/// How playback and live transitions reach the learner's minibatches.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case", tag = "mix")]
pub enum MixMode {
    /// The paper's HBL: both kinds go into one replay ring and minibatches are drawn
    /// uniformly from it, so their composition follows the ring's (α when it holds the run).
    Transitions,
    /// RLPD-style: playback transitions go to an offline ring, live ones to an online ring,
    /// and every minibatch takes `offline_share` of its transitions from the offline ring.
    Batch { offline_share: f64 },
}

/// A deficit counter that interleaves playback and live transitions at ratio α.
#[derive(Debug, Clone, PartialEq)]
pub struct AlphaMixer {
    alpha: f64,
    playback: u64,
    live: u64,
}

impl AlphaMixer {
    /// α in [0, 1]: 0 is live only, 1 is playback only, 0.96 the paper's curriculum setting.
    pub fn new(alpha: f64) -> Result<Self, String> {
        if !(0.0..=1.0).contains(&alpha) || !alpha.is_finite() {
            return Err(format!("α {alpha} is not in [0, 1]"));
        }
        Ok(AlphaMixer {
            alpha,
            playback: 0,
            live: 0,
        })
    }

    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    /// The source of the next transition, chosen to keep the realised share closest to α.
    pub fn next(&self) -> Source {
        let total = (self.playback + self.live + 1) as f64;
        let share_if_playback = (self.playback + 1) as f64 / total;
        let share_if_live = self.playback as f64 / total;
        if (share_if_playback - self.alpha).abs() <= (share_if_live - self.alpha).abs()
            && self.alpha > 0.0
        {
            Source::Playback
        } else {
            Source::Live
        }
    }

    /// Counts a transition taken from `source`.
    pub fn record(&mut self, source: Source) {
        match source {
            Source::Playback => self.playback += 1,
            Source::Live => self.live += 1,
        }
    }

    /// The realised playback share so far.
    pub fn realised(&self) -> f64 {
        let total = self.playback + self.live;
        if total == 0 {
            0.0
        } else {
            self.playback as f64 / total as f64
        }
    }

    pub fn counts(&self) -> (u64, u64) {
        (self.playback, self.live)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn realised_share_tracks_alpha_within_one_transition() {
        for alpha in [0.0, 0.25, 0.5, 0.9, 0.96, 1.0] {
            let mut m = AlphaMixer::new(alpha).unwrap();
            for n in 1..=1000u64 {
                let s = m.next();
                m.record(s);
                let (p, _) = m.counts();
                assert!(
                    (p as f64 - alpha * n as f64).abs() <= 1.0,
                    "alpha {alpha} after {n}: {p} playback"
                );
            }
        }
    }

    #[test]
    fn alpha_out_of_range_is_refused() {
        assert!(AlphaMixer::new(1.5).is_err());
        assert!(AlphaMixer::new(-0.1).is_err());
        assert!(AlphaMixer::new(f64::NAN).is_err());
    }
}
