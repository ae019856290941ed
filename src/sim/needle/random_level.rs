//! The seeded random-level generator behind `needle:random` (spec §2.7): gates placed from
//! (x, y, w) uniform in [0, 1]³ with w scaled by π/2, drawn again until no two gate frames
//! overlap, on a 1920 × 1080 canvas without tissue.
//!
//! The geometry is built in normalised y-up units and scaled anisotropically by the canvas,
//! as in the reference, but with the reference's y-convention bug fixed: polygons are flipped
//! to screen y exactly like the centres, so a gate's polygons sit around its centre. The gate
//! angle follows the importer's convention (direction of the way through, 0 for a vertical
//! gate). It draws only from the RNG it is handed; it owns no stream of its own.

use std::f64::consts::FRAC_PI_2;

use rand::Rng;

use super::geometry::{Point, Polygon};
use super::level::{Gate, Level, MAX_GATES};

/// Parameters of the generator (defaults: the reference's).
#[derive(Debug, Clone, PartialEq)]
pub struct RandomLevelConfig {
    pub width_px: u32,
    pub height_px: u32,
    pub gates: usize,
    /// Gate length along its long axis, in normalised canvas units (reference 0.25).
    pub gate_length: f64,
    /// Draws per gate before the generator gives up on placing it.
    pub max_tries_per_gate: u32,
}

impl Default for RandomLevelConfig {
    fn default() -> Self {
        Self {
            width_px: 1920,
            height_px: 1080,
            gates: 3,
            gate_length: 0.25,
            max_tries_per_gate: 10_000,
        }
    }
}

impl RandomLevelConfig {
    /// A level with this canvas and no gates (what a policy may know before the draw).
    pub fn empty_level(&self) -> Level {
        Level {
            name: "random".into(),
            width_px: self.width_px,
            height_px: self.height_px,
            start: Level::default_start(self.height_px),
            gates: Vec::new(),
            surfaces: Vec::new(),
        }
    }
}

/// One gate from normalised parameters (x, y, w) ∈ [0, 1]³, with y measured from the bottom.
pub fn gate_from_params(config: &RandomLevelConfig, x: f64, y: f64, w: f64) -> Gate {
    let w = w * FRAC_PI_2;
    let half_length = config.gate_length / 2.0;
    let half_width = config.gate_length / 3.0 / 2.0;
    // The reference makes each cap half of a fifth of the gate length deep.
    let cap_depth = config.gate_length / 5.0 / 2.0;
    let (s, c) = w.sin_cos();
    // Corners TR, BR, BL, TL in normalised y-up units, as the reference orders them.
    let corners = [
        (
            x + half_length * c - half_width * s,
            y + half_length * s + half_width * c,
        ),
        (
            x + half_length * c + half_width * s,
            y + half_length * s - half_width * c,
        ),
        (
            x - half_length * c + half_width * s,
            y - half_length * s - half_width * c,
        ),
        (
            x - half_length * c - half_width * s,
            y - half_length * s + half_width * c,
        ),
    ];
    let inward = (cap_depth * c, cap_depth * s);
    let top = [
        corners[0],
        corners[1],
        (corners[1].0 - inward.0, corners[1].1 - inward.1),
        (corners[0].0 - inward.0, corners[0].1 - inward.1),
    ];
    let bottom = [
        (corners[3].0 + inward.0, corners[3].1 + inward.1),
        (corners[2].0 + inward.0, corners[2].1 + inward.1),
        corners[2],
        corners[3],
    ];
    let width = f64::from(config.width_px);
    let height = f64::from(config.height_px);
    // Scale anisotropically and flip y to screen, for polygons and centre alike.
    let to_screen = |pts: [(f64, f64); 4]| {
        Polygon::new(
            pts.iter()
                .map(|&(px, py)| Point::new(px * width, height - py * height))
                .collect(),
        )
    };
    let mut top_cap = to_screen(top);
    let mut bottom_cap = to_screen(bottom);
    if top_cap.centroid_of_vertices().y < bottom_cap.centroid_of_vertices().y {
        std::mem::swap(&mut top_cap, &mut bottom_cap);
    }
    Gate {
        centre_x_px: x * width,
        centre_y_up_px: y * height,
        angle_rad: w - FRAC_PI_2,
        frame: to_screen(corners),
        top_cap,
        bottom_cap,
    }
}

/// Draws a level. Gates that cannot be placed without overlap within the try budget are left
/// out (with a warning), so generation always ends.
pub fn random_level<R: Rng>(config: &RandomLevelConfig, rng: &mut R) -> Level {
    let mut level = config.empty_level();
    for i in 0..config.gates.min(MAX_GATES) {
        let mut placed = None;
        for _ in 0..config.max_tries_per_gate {
            let (x, y, w): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
            let gate = gate_from_params(config, x, y, w);
            if level.gates.iter().all(|g| !g.frame.intersects(&gate.frame)) {
                placed = Some(gate);
                break;
            }
        }
        match placed {
            Some(gate) => level.gates.push(gate),
            None => tracing::warn!(
                gate = i,
                "random level: no room for another gate; placing fewer"
            ),
        }
    }
    level
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn gates_surround_their_centres_and_do_not_overlap() {
        let config = RandomLevelConfig::default();
        for seed in 0..50 {
            let level = random_level(&config, &mut ChaCha8Rng::seed_from_u64(seed));
            assert_eq!(level.gates.len(), 3);
            for (i, g) in level.gates.iter().enumerate() {
                let centre_screen = Point::new(g.centre_x_px, 1080.0 - g.centre_y_up_px);
                assert!(
                    g.frame.contains(centre_screen),
                    "seed {seed}: gate {i} frame must hold its centre"
                );
                for h in &level.gates[..i] {
                    assert!(!g.frame.intersects(&h.frame));
                }
                assert!(g.angle_rad <= 0.0 && g.angle_rad >= -FRAC_PI_2);
            }
        }
    }

    #[test]
    fn same_seed_same_level() {
        let config = RandomLevelConfig::default();
        let a = random_level(&config, &mut ChaCha8Rng::seed_from_u64(9));
        let b = random_level(&config, &mut ChaCha8Rng::seed_from_u64(9));
        let c = random_level(&config, &mut ChaCha8Rng::seed_from_u64(10));
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn vertical_gate_has_caps_at_its_ends() {
        let g = gate_from_params(&RandomLevelConfig::default(), 0.5, 0.5, 1.0);
        assert!(g.angle_rad.abs() < 1e-12);
        let top = g.top_cap.centroid_of_vertices();
        let bottom = g.bottom_cap.centroid_of_vertices();
        assert!((top.x - 960.0).abs() < 1e-9 && (bottom.x - 960.0).abs() < 1e-9);
        assert!(top.y > bottom.y);
    }
}
