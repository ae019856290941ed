//! Draws a Needle Master state with tiny-skia, directly at the camera's size, with the
//! reference's anisotropic squash of the canvas (x scaled by width/W, y by height/H) and its
//! colours and draw order: background, tissue, gates (frame, green outline on the next gate,
//! caps), thread, needle.
//!
//! Speed comes from a cached layer holding the static scene plus the thread drawn so far: a
//! frame copies the layer, adds the needle and converts to RGB24. The layer is redrawn only
//! when something static changes (a new episode, a gate status, a tissue colour); the thread
//! is always drawn one segment at a time in order, so a frame's pixels never depend on when
//! earlier frames were rendered. This file knows nothing of rewards or records.

use tiny_skia::{
    Color, FillRule, LineCap, LineJoin, Paint, PathBuilder, Pixmap, Stroke, Transform,
};

use super::dynamics::NeedleSim;
use super::geometry::{Point, Polygon};
use super::record::GateStatus;

type Rgb = [u8; 3];

const BACKGROUND: Rgb = [99, 153, 174];
const LIGHT_TISSUE: Rgb = [232, 146, 124];
const DEEP_TISSUE: Rgb = [207, 69, 32];
const GATE: Rgb = [251, 216, 114];
const TOP_CAP: Rgb = [255, 50, 12];
const BOTTOM_CAP: Rgb = [255, 12, 150];
const NEXT_OUTLINE: Rgb = [0, 255, 0];
const PASSED: Rgb = [100, 175, 100];
const FAILED: Rgb = [175, 100, 100];
const THREAD: Rgb = [167, 188, 214];
const NEEDLE: Rgb = [0, 0, 0];

/// Width of the next gate's outline, canvas px.
const NEXT_OUTLINE_WIDTH_PX: f32 = 20.0;
/// Width of the thread, canvas px.
const THREAD_WIDTH_PX: f32 = 10.0;
/// Needle length and half base width as fractions of the canvas diagonal.
const NEEDLE_LENGTH_OF_DIAGONAL: f64 = 0.12;
const NEEDLE_HALF_BASE_OF_DIAGONAL: f64 = 0.03;

/// What the static layer was drawn from.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
struct LayerKey {
    episode_generation: u64,
    next_gate: usize,
    gate_status: Vec<GateStatus>,
    tissue_colours: Vec<Rgb>,
}

/// A renderer for one camera size.
pub struct Renderer {
    width_px: u32,
    height_px: u32,
    layer: Pixmap,
    frame: Pixmap,
    key: Option<LayerKey>,
    scratch_key: LayerKey,
    segments_drawn: usize,
}

fn paint(rgb: Rgb) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(Color::from_rgba8(rgb[0], rgb[1], rgb[2], 255));
    p.anti_alias = true;
    p
}

fn polygon_path(poly: &Polygon) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    let mut vertices = poly.vertices().iter();
    let first = vertices.next()?;
    pb.move_to(first.x as f32, first.y as f32);
    for v in vertices {
        pb.line_to(v.x as f32, v.y as f32);
    }
    pb.close();
    pb.finish()
}

fn tissue_colour(deep: bool, damage: f64) -> Rgb {
    if deep {
        return DEEP_TISSUE;
    }
    let alpha = (damage / 100.0).clamp(0.0, 1.0);
    let mut out = [0u8; 3];
    for ((o, &l), &d) in out.iter_mut().zip(&LIGHT_TISSUE).zip(&DEEP_TISSUE) {
        // Truncation, as the reference's integer colours.
        *o = ((1.0 - alpha) * f64::from(l) + alpha * f64::from(d)) as u8;
    }
    out
}

impl Renderer {
    /// A renderer drawing `width_px` × `height_px` frames; `None` for a zero size.
    pub fn new(width_px: u32, height_px: u32) -> Option<Self> {
        Some(Self {
            width_px,
            height_px,
            layer: Pixmap::new(width_px, height_px)?,
            frame: Pixmap::new(width_px, height_px)?,
            key: None,
            scratch_key: LayerKey::default(),
            segments_drawn: 0,
        })
    }

    pub fn size(&self) -> (u32, u32) {
        (self.width_px, self.height_px)
    }

    fn transform(&self, sim: &NeedleSim) -> Transform {
        let level = sim.level();
        Transform::from_scale(
            (f64::from(self.width_px) / level.width()) as f32,
            (f64::from(self.height_px) / level.height()) as f32,
        )
    }

    fn fill_key(&mut self, sim: &NeedleSim) {
        let key = &mut self.scratch_key;
        key.episode_generation = sim.episode_generation();
        key.next_gate = sim.next_gate();
        key.gate_status.clear();
        key.gate_status.extend_from_slice(sim.gate_status());
        key.tissue_colours.clear();
        let level = sim.level();
        key.tissue_colours.extend(
            level
                .surfaces
                .iter()
                .zip(sim.surface_damage())
                .map(|(s, &d)| tissue_colour(s.deep, d)),
        );
    }

    fn draw_static(&mut self, sim: &NeedleSim) {
        let transform = self.transform(sim);
        let level = sim.level();
        let layer = &mut self.layer;
        layer.fill(Color::from_rgba8(
            BACKGROUND[0],
            BACKGROUND[1],
            BACKGROUND[2],
            255,
        ));
        for (surface, &colour) in level.surfaces.iter().zip(&self.scratch_key.tissue_colours) {
            if let Some(path) = polygon_path(&surface.outline) {
                layer.fill_path(&path, &paint(colour), FillRule::EvenOdd, transform, None);
            }
        }
        let outline = Stroke {
            width: NEXT_OUTLINE_WIDTH_PX,
            line_join: LineJoin::Miter,
            ..Stroke::default()
        };
        for (gate, &status) in level.gates.iter().zip(sim.gate_status()) {
            let (frame, top, bottom) = match status {
                GateStatus::Passed => (PASSED, PASSED, PASSED),
                GateStatus::Failed => (FAILED, FAILED, FAILED),
                _ => (GATE, TOP_CAP, BOTTOM_CAP),
            };
            if let Some(path) = polygon_path(&gate.frame) {
                layer.fill_path(&path, &paint(frame), FillRule::Winding, transform, None);
                if status == GateStatus::Next {
                    layer.stroke_path(&path, &paint(NEXT_OUTLINE), &outline, transform, None);
                }
            }
            for (poly, colour) in [(&gate.top_cap, top), (&gate.bottom_cap, bottom)] {
                if let Some(path) = polygon_path(poly) {
                    layer.fill_path(&path, &paint(colour), FillRule::Winding, transform, None);
                }
            }
        }
    }

    fn draw_thread(&mut self, sim: &NeedleSim) {
        let thread = sim.thread();
        let segments = thread.len().saturating_sub(1);
        if self.segments_drawn >= segments {
            return;
        }
        let transform = self.transform(sim);
        let stroke = Stroke {
            width: THREAD_WIDTH_PX,
            line_cap: LineCap::Round,
            ..Stroke::default()
        };
        let thread_paint = paint(THREAD);
        for pair in thread[self.segments_drawn..].windows(2) {
            let mut pb = PathBuilder::new();
            pb.move_to(pair[0].x as f32, pair[0].y as f32);
            pb.line_to(pair[1].x as f32, pair[1].y as f32);
            if let Some(path) = pb.finish() {
                self.layer
                    .stroke_path(&path, &thread_paint, &stroke, transform, None);
            }
        }
        self.segments_drawn = segments;
    }

    /// The needle triangle in canvas px (screen y): tip, then the two base corners.
    fn needle_triangle(sim: &NeedleSim) -> [Point; 3] {
        let level = sim.level();
        let (x, y_up, w) = sim.pose();
        let tip = Point::new(x, level.height() - y_up);
        let diagonal = level.width().hypot(level.height());
        let length = NEEDLE_LENGTH_OF_DIAGONAL * diagonal;
        let half_base = NEEDLE_HALF_BASE_OF_DIAGONAL * diagonal;
        // The base centre trails the tip by `length` along (cos w, sin w) in screen space.
        let (s, c) = w.sin_cos();
        let base = Point::new(tip.x + length * c, tip.y + length * s);
        // (cos(w ∓ π/2), sin(w ∓ π/2)) = (±sin w, ∓cos w).
        let top = Point::new(base.x - half_base * s, base.y + half_base * c);
        let bottom = Point::new(base.x + half_base * s, base.y - half_base * c);
        [tip, top, bottom]
    }

    /// Draws the current state into `out` (RGB24, `3·width·height` bytes, checked by the
    /// caller).
    pub fn render(&mut self, sim: &NeedleSim, out: &mut [u8]) {
        self.fill_key(sim);
        if self.key.as_ref() != Some(&self.scratch_key) {
            self.draw_static(sim);
            self.segments_drawn = 0;
            match &mut self.key {
                Some(key) => key.clone_from(&self.scratch_key),
                None => self.key = Some(self.scratch_key.clone()),
            }
        }
        self.draw_thread(sim);
        rgba_to_rgb(self.layer.data(), out);

        // The needle is composited over the layer only within its bounding box (plus a pixel
        // of anti-aliasing), so the layer is neither copied whole nor disturbed.
        let transform = self.transform(sim);
        let corners = Self::needle_triangle(sim);
        let (sx, sy) = (f64::from(transform.sx), f64::from(transform.sy));
        let (w, h) = (self.width_px as usize, self.height_px as usize);
        let px = |v: f64, limit: usize| (v.max(0.0) as usize).min(limit);
        let x0 = px(
            corners
                .iter()
                .map(|p| p.x * sx)
                .fold(f64::INFINITY, f64::min)
                - 2.0,
            w,
        );
        let x1 = px(
            corners
                .iter()
                .map(|p| p.x * sx)
                .fold(f64::NEG_INFINITY, f64::max)
                + 3.0,
            w,
        );
        let y0 = px(
            corners
                .iter()
                .map(|p| p.y * sy)
                .fold(f64::INFINITY, f64::min)
                - 2.0,
            h,
        );
        let y1 = px(
            corners
                .iter()
                .map(|p| p.y * sy)
                .fold(f64::NEG_INFINITY, f64::max)
                + 3.0,
            h,
        );
        if x0 >= x1 || y0 >= y1 {
            return;
        }
        {
            let layer = self.layer.data();
            let frame = self.frame.data_mut();
            for y in y0..y1 {
                let row = (y * w + x0) * 4..(y * w + x1) * 4;
                frame[row.clone()].copy_from_slice(&layer[row]);
            }
        }
        let mut pb = PathBuilder::new();
        pb.move_to(corners[0].x as f32, corners[0].y as f32);
        pb.line_to(corners[1].x as f32, corners[1].y as f32);
        pb.line_to(corners[2].x as f32, corners[2].y as f32);
        pb.close();
        if let Some(path) = pb.finish() {
            self.frame
                .fill_path(&path, &paint(NEEDLE), FillRule::Winding, transform, None);
        }
        let frame = self.frame.data();
        for y in y0..y1 {
            rgba_to_rgb(
                &frame[(y * w + x0) * 4..(y * w + x1) * 4],
                &mut out[(y * w + x0) * 3..(y * w + x1) * 3],
            );
        }
    }
}

/// Drops the alpha byte of opaque RGBA pixels (every colour drawn is opaque, so
/// premultiplied RGBA is plain RGBA).
fn rgba_to_rgb(rgba: &[u8], rgb: &mut [u8]) {
    let mut src = rgba.chunks_exact(16);
    let mut dst = rgb.chunks_exact_mut(12);
    for (d, s) in dst.by_ref().zip(src.by_ref()) {
        d[0..3].copy_from_slice(&s[0..3]);
        d[3..6].copy_from_slice(&s[4..7]);
        d[6..9].copy_from_slice(&s[8..11]);
        d[9..12].copy_from_slice(&s[12..15]);
    }
    for (d, s) in dst
        .into_remainder()
        .chunks_exact_mut(3)
        .zip(src.remainder().chunks_exact(4))
    {
        d.copy_from_slice(&s[..3]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tissue_colour_blends_and_truncates() {
        assert_eq!(tissue_colour(false, 0.0), LIGHT_TISSUE);
        assert_eq!(tissue_colour(false, 100.0), DEEP_TISSUE);
        assert_eq!(tissue_colour(false, 500.0), DEEP_TISSUE);
        assert_eq!(tissue_colour(false, 50.0), [219, 107, 78]);
        assert_eq!(tissue_colour(true, 0.0), DEEP_TISSUE);
    }
}
