//! Deformable tissue: a mass–spring surface grid over the pad that dents where it is pressed,
//! and the channel a pierced needle cuts through it.
//!
//! The surface is an `n × n` grid of nodes displaced vertically (`w ≤ 0`, mm). Each step the
//! points pressing into the tissue (needle samples, jaw tips) set per-node limits shaped like
//! a round indenter; a few Jacobi sweeps of the spring network (each node pulled towards the
//! mean of its four neighbours and, through an anchor spring, back to rest) then spread and
//! relax the dent, warm-started from the previous step, so dents grow and fade over steps.
//! The border is fixed. After a pierce, the needle's circle at that moment becomes the
//! channel; inserted needle points are held to it by lateral springs, and deviation beyond a
//! yield tears the tissue (recorded as damage, mm) and drags the channel along.
//!
//! Pure deterministic `f64` arithmetic in a fixed order; no randomness, no allocation per step.

use rapier3d::glamx::DVec3;

use super::geometry::PAD_HALF_MM;

/// Tuning of the tissue.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TissueParams {
    /// Nodes per side of the surface grid (≥ 3).
    pub nodes: usize,
    /// Jacobi sweeps per step.
    pub sweeps: usize,
    /// Share of the neighbour mean a node keeps each sweep (the rest is the anchor to rest).
    pub coupling: f64,
    /// Curvature of the indenter shape around a pressing point, 1/mm.
    pub indenter_curvature_per_mm: f64,
    /// Radius around a pressing point within which nodes are limited, mm.
    pub indenter_radius_mm: f64,
}

impl Default for TissueParams {
    fn default() -> Self {
        Self {
            nodes: 33,
            sweeps: 3,
            coupling: 0.9,
            indenter_curvature_per_mm: 0.35,
            indenter_radius_mm: 4.0,
        }
    }
}

/// The channel of a pierced needle: the needle circle at the pierce, dragged by tearing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Channel {
    pub centre_mm: DVec3,
    /// Unit arc axis.
    pub axis: DVec3,
    pub radius_mm: f64,
    /// Where the tip entered the surface.
    pub entry_mm: DVec3,
}

impl Channel {
    /// The deviation of `p` from the channel circle (the vector from its nearest point).
    pub fn deviation(&self, p: DVec3) -> DVec3 {
        let q = p - self.centre_mm;
        let radial = q - self.axis * q.dot(self.axis);
        let len = radial.length();
        let nearest = if len > 1e-9 {
            self.centre_mm + radial * (self.radius_mm / len)
        } else {
            self.centre_mm
        };
        p - nearest
    }
}

/// The surface grid.
#[derive(Debug, Clone)]
pub struct Tissue {
    params: TissueParams,
    spacing_mm: f64,
    /// Vertical displacement of each node, row-major (`y` rows, `x` columns), mm.
    w: Vec<f64>,
    next: Vec<f64>,
    limit: Vec<f64>,
    pressed: bool,
    resting: bool,
}

impl Tissue {
    pub fn new(params: TissueParams) -> Tissue {
        let n = params.nodes.max(3);
        let params = TissueParams { nodes: n, ..params };
        Tissue {
            params,
            spacing_mm: 2.0 * PAD_HALF_MM / (n - 1) as f64,
            w: vec![0.0; n * n],
            next: vec![0.0; n * n],
            limit: vec![f64::INFINITY; n * n],
            pressed: false,
            resting: true,
        }
    }

    pub fn params(&self) -> &TissueParams {
        &self.params
    }

    pub fn nodes(&self) -> usize {
        self.params.nodes
    }

    /// Back to rest.
    pub fn reset(&mut self) {
        self.w.fill(0.0);
        self.limit.fill(f64::INFINITY);
        self.pressed = false;
        self.resting = true;
    }

    /// World position of node `(i, j)` (column, row).
    pub fn node_mm(&self, i: usize, j: usize) -> DVec3 {
        let n = self.params.nodes;
        DVec3::new(
            -PAD_HALF_MM + i as f64 * self.spacing_mm,
            -PAD_HALF_MM + j as f64 * self.spacing_mm,
            self.w[j * n + i],
        )
    }

    /// Whether `(x, y)` is over the pad.
    pub fn covers(x: f64, y: f64) -> bool {
        x.abs() <= PAD_HALF_MM && y.abs() <= PAD_HALF_MM
    }

    /// Surface height at `(x, y)` (bilinear over the grid; 0 off the pad), mm.
    pub fn height_at(&self, x: f64, y: f64) -> f64 {
        if !Self::covers(x, y) || self.resting {
            return 0.0;
        }
        let n = self.params.nodes;
        let fx = ((x + PAD_HALF_MM) / self.spacing_mm).clamp(0.0, (n - 1) as f64);
        let fy = ((y + PAD_HALF_MM) / self.spacing_mm).clamp(0.0, (n - 1) as f64);
        let i = (fx.floor() as usize).min(n - 2);
        let j = (fy.floor() as usize).min(n - 2);
        let (tx, ty) = (fx - i as f64, fy - j as f64);
        let at = |i: usize, j: usize| self.w[j * n + i];
        let a = at(i, j) * (1.0 - tx) + at(i + 1, j) * tx;
        let b = at(i, j + 1) * (1.0 - tx) + at(i + 1, j + 1) * tx;
        a * (1.0 - ty) + b * ty
    }

    /// Deepest dent now (≥ 0), mm.
    pub fn max_dent_mm(&self) -> f64 {
        self.w.iter().fold(0.0f64, |m, &w| m.max(-w))
    }

    /// A point at `p` presses the surface if it is below rest: nodes around it may not rise
    /// above a round indenter through `p` this step.
    pub fn press(&mut self, p: DVec3) {
        if p.z >= 0.0 || !Self::covers(p.x, p.y) {
            return;
        }
        let n = self.params.nodes;
        let r = self.params.indenter_radius_mm;
        let k = self.params.indenter_curvature_per_mm;
        let lo = |c: f64| (((c - r + PAD_HALF_MM) / self.spacing_mm).ceil().max(1.0)) as usize;
        let hi = |c: f64| {
            (((c + r + PAD_HALF_MM) / self.spacing_mm)
                .floor()
                .min((n - 2) as f64)) as usize
        };
        let (i0, i1, j0, j1) = (lo(p.x), hi(p.x), lo(p.y), hi(p.y));
        for j in j0..=j1 {
            for i in i0..=i1 {
                let q = self.node_mm(i, j);
                let d2 = (q.x - p.x).powi(2) + (q.y - p.y).powi(2);
                if d2 <= r * r {
                    let cap = (p.z + k * d2).min(0.0);
                    let slot = &mut self.limit[j * n + i];
                    *slot = slot.min(cap);
                    self.pressed = true;
                }
            }
        }
    }

    /// Relaxes the spring network under this step's presses, then clears them.
    pub fn relax(&mut self) {
        if !self.pressed && self.resting {
            return;
        }
        let n = self.params.nodes;
        let c = 0.25 * self.params.coupling;
        for _ in 0..self.params.sweeps {
            for j in 1..n - 1 {
                for i in 1..n - 1 {
                    let at = j * n + i;
                    let mean = self.w[at - 1] + self.w[at + 1] + self.w[at - n] + self.w[at + n];
                    self.next[at] = (c * mean).min(self.limit[at]);
                }
            }
            std::mem::swap(&mut self.w, &mut self.next);
        }
        self.limit.fill(f64::INFINITY);
        let was_pressed = self.pressed;
        self.pressed = false;
        if !was_pressed && self.max_dent_mm() < 1e-4 {
            self.w.fill(0.0);
            self.next.fill(0.0);
            self.resting = true;
        } else {
            self.resting = false;
        }
    }

    /// Node displacements, row-major, mm.
    pub fn displacements(&self) -> &[f64] {
        &self.w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pressing_dents_and_the_dent_fades() {
        let mut t = Tissue::new(TissueParams::default());
        for _ in 0..5 {
            t.press(DVec3::new(1.0, 2.0, -1.5));
            t.relax();
        }
        assert!((t.max_dent_mm() - 1.5).abs() < 0.2, "{}", t.max_dent_mm());
        assert!(t.height_at(1.0, 2.0) < -1.0);
        assert!(t.height_at(1.0, 2.0) < t.height_at(4.0, 2.0));
        assert!(t.height_at(-20.0, -20.0).abs() < 1e-3);
        for _ in 0..60 {
            t.relax();
        }
        assert_eq!(t.max_dent_mm(), 0.0);
        assert_eq!(t.height_at(1.0, 2.0), 0.0);
    }

    #[test]
    fn channel_deviation_is_radial_and_axial() {
        let ch = Channel {
            centre_mm: DVec3::ZERO,
            axis: DVec3::Y,
            radius_mm: 5.0,
            entry_mm: DVec3::ZERO,
        };
        let d = ch.deviation(DVec3::new(6.0, 0.5, 0.0));
        assert!((d - DVec3::new(1.0, 0.5, 0.0)).length() < 1e-12);
    }
}
