//! A deterministic software z-buffer rasteriser for the endoscope views: RGB from the centre
//! eye (`rgb`) or either stereo eye (`left`, `right`), and metric depth from the centre eye
//! (`depth`), at any requested size.
//!
//! The scene is rebuilt as a world-space triangle mesh once per simulator state (tissue grid
//! with its dents, pad walls and table, targets as discs on the surface, needle as a tube
//! along its arc, jaws as boxes, shaft as a prism), flat-shaded with one fixed light (so dents
//! show through their slopes), then projected per camera and filled with edge functions at
//! sample centres, keeping the nearest `1/z`. Below 256 px a side each pixel is the mean of a
//! grid of up to 4 × 4 samples (`samples_per_side`), as a camera's pixel integrates the light
//! over its area, so that objects a few pixels wide move the image smoothly. No threads, no
//! randomness: the same state always gives the same bytes. Depth is the camera-frame `z` in mm
//! of the sample nearest each pixel's centre, written as little-endian `f32`,
//! [`BACKGROUND_DEPTH_MM`] where nothing is hit.

use rapier3d::glamx::{DQuat, DVec3};

use super::geometry::{
    BACKGROUND_DEPTH_MM, Camera, Eye, NEEDLE_SPAN_RAD, NEEDLE_WIRE_RADIUS_MM, PAD_HALF_MM,
    SHAFT_LENGTH_MM, SHAFT_RADIUS_MM, TISSUE_THICKNESS_MM, WRIST_MM, arc_tangent_local, grasp_phi,
    shaft_dir,
};
use super::scene::{JAW_HALF_MM, JAW_OFFSET_MM, NeedlePose};
use super::tissue::Tissue;

/// RGB colours of the scene (the targets' follow the paper's figure 1).
pub const TISSUE_RGB: [u8; 3] = [214, 128, 122];
pub const INGRESS_RGB: [u8; 3] = [30, 90, 255];
pub const INGRESS_ENTERED_RGB: [u8; 3] = [40, 200, 70];
pub const EGRESS_RGB: [u8; 3] = [230, 30, 30];
pub const NEEDLE_RGB: [u8; 3] = [215, 215, 225];
pub const TOOL_RGB: [u8; 3] = [95, 95, 105];
pub const TABLE_RGB: [u8; 3] = [45, 55, 70];
pub const BACKGROUND_RGB: [u8; 3] = [20, 24, 30];
/// Radius of a target disc, mm.
pub const TARGET_RADIUS_MM: f64 = 1.2;

/// What the renderer draws.
pub struct SceneView<'a> {
    pub tissue: &'a Tissue,
    pub needle: NeedlePose,
    pub jaws_mm: DVec3,
    pub jaws_rotation: DQuat,
    /// Target discs: centre on the rest surface and colour.
    pub targets: &'a [([f64; 3], [u8; 3])],
}

#[derive(Debug, Default)]
struct Mesh {
    verts: Vec<DVec3>,
    tris: Vec<[u32; 3]>,
    colours: Vec<[u8; 3]>,
}

impl Mesh {
    fn clear(&mut self) {
        self.verts.clear();
        self.tris.clear();
        self.colours.clear();
    }

    fn vert(&mut self, p: DVec3) -> u32 {
        self.verts.push(p);
        (self.verts.len() - 1) as u32
    }

    /// A flat-shaded triangle.
    fn tri(&mut self, a: u32, b: u32, c: u32, base: [u8; 3]) {
        let (pa, pb, pc) = (
            self.verts[a as usize],
            self.verts[b as usize],
            self.verts[c as usize],
        );
        let n = (pb - pa).cross(pc - pa);
        let len = n.length();
        let light = DVec3::new(-0.3, -0.6, 1.0).normalize();
        let lambert = if len > 1e-12 {
            (n / len).dot(light).abs()
        } else {
            1.0
        };
        let k = 0.3 + 0.7 * lambert;
        let shade = |c: u8| (f64::from(c) * k).round().clamp(0.0, 255.0) as u8;
        self.tris.push([a, b, c]);
        self.colours
            .push([shade(base[0]), shade(base[1]), shade(base[2])]);
    }

    fn quad(&mut self, a: DVec3, b: DVec3, c: DVec3, d: DVec3, base: [u8; 3]) {
        let (ia, ib, ic, id) = (self.vert(a), self.vert(b), self.vert(c), self.vert(d));
        self.tri(ia, ib, ic, base);
        self.tri(ia, ic, id, base);
    }

    /// A prism of `sides` sides around the segment `a → b`.
    fn tube(&mut self, a: DVec3, b: DVec3, radius: f64, sides: usize, base: [u8; 3]) {
        let axis = (b - a).normalize_or_zero();
        if axis == DVec3::ZERO {
            return;
        }
        let u = axis.any_orthonormal_vector();
        let w = axis.cross(u);
        let ring = |c: DVec3, k: usize| {
            let t = std::f64::consts::TAU * k as f64 / sides as f64;
            c + (u * t.cos() + w * t.sin()) * radius
        };
        for k in 0..sides {
            self.quad(ring(a, k), ring(a, k + 1), ring(b, k + 1), ring(b, k), base);
        }
    }

    fn cuboid(&mut self, centre: DVec3, rot: DQuat, half: [f64; 3], base: [u8; 3]) {
        let corner = |sx: f64, sy: f64, sz: f64| {
            centre + rot * DVec3::new(sx * half[0], sy * half[1], sz * half[2])
        };
        let faces = [
            [
                (-1., -1., -1.),
                (1., -1., -1.),
                (1., 1., -1.),
                (-1., 1., -1.),
            ],
            [(-1., -1., 1.), (1., -1., 1.), (1., 1., 1.), (-1., 1., 1.)],
            [
                (-1., -1., -1.),
                (1., -1., -1.),
                (1., -1., 1.),
                (-1., -1., 1.),
            ],
            [(-1., 1., -1.), (1., 1., -1.), (1., 1., 1.), (-1., 1., 1.)],
            [
                (-1., -1., -1.),
                (-1., 1., -1.),
                (-1., 1., 1.),
                (-1., -1., 1.),
            ],
            [(1., -1., -1.), (1., 1., -1.), (1., 1., 1.), (1., -1., 1.)],
        ];
        for f in faces {
            let p = f.map(|(x, y, z)| corner(x, y, z));
            self.quad(p[0], p[1], p[2], p[3], base);
        }
    }
}

fn build(mesh: &mut Mesh, view: &SceneView<'_>) {
    mesh.clear();
    // Table and the pad's walls.
    let h = PAD_HALF_MM;
    let z0 = -TISSUE_THICKNESS_MM;
    let big = 400.0;
    mesh.quad(
        DVec3::new(-big, -big, z0),
        DVec3::new(big, -big, z0),
        DVec3::new(big, big, z0),
        DVec3::new(-big, big, z0),
        TABLE_RGB,
    );
    let wall = [170, 96, 92];
    let c = |x: f64, y: f64, z: f64| DVec3::new(x, y, z);
    mesh.quad(
        c(-h, -h, z0),
        c(h, -h, z0),
        c(h, -h, 0.0),
        c(-h, -h, 0.0),
        wall,
    );
    mesh.quad(
        c(-h, -h, z0),
        c(-h, h, z0),
        c(-h, h, 0.0),
        c(-h, -h, 0.0),
        wall,
    );
    mesh.quad(c(h, -h, z0), c(h, h, z0), c(h, h, 0.0), c(h, -h, 0.0), wall);
    // Tissue surface.
    let t = view.tissue;
    let n = t.nodes();
    let first = mesh.verts.len() as u32;
    for j in 0..n {
        for i in 0..n {
            mesh.vert(t.node_mm(i, j));
        }
    }
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let a = first + (j * n + i) as u32;
            let (b, d) = (a + 1, a + n as u32);
            mesh.tri(a, b, d + 1, TISSUE_RGB);
            mesh.tri(a, d + 1, d, TISSUE_RGB);
        }
    }
    // Targets: discs lying on the (dented) surface.
    for &(p, colour) in view.targets {
        let segments = 12;
        let lift = 0.05;
        let at = |x: f64, y: f64| DVec3::new(x, y, t.height_at(x, y) + lift);
        let centre = mesh.vert(at(p[0], p[1]));
        let ring: Vec<u32> = (0..segments)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / segments as f64;
                at(
                    p[0] + TARGET_RADIUS_MM * a.cos(),
                    p[1] + TARGET_RADIUS_MM * a.sin(),
                )
            })
            .map(|q| mesh.vert(q))
            .collect();
        for k in 0..segments {
            let (a, b) = (ring[k], ring[(k + 1) % segments]);
            mesh.tris.push([centre, a, b]);
            mesh.colours.push(colour);
        }
    }
    // Needle.
    let segments = 24;
    for k in 0..segments {
        let a = -NEEDLE_SPAN_RAD * k as f64 / segments as f64;
        let b = -NEEDLE_SPAN_RAD * (k + 1) as f64 / segments as f64;
        mesh.tube(
            view.needle.point(a),
            view.needle.point(b),
            NEEDLE_WIRE_RADIUS_MM,
            4,
            NEEDLE_RGB,
        );
    }
    // Jaws.
    let tangent = arc_tangent_local(grasp_phi());
    let normal = DVec3::Y.cross(tangent);
    let jaw_rot = view.jaws_rotation
        * DQuat::from_mat3(&rapier3d::glamx::DMat3::from_cols(
            tangent,
            DVec3::Y,
            normal,
        ));
    for side in [-1.0, 1.0] {
        let centre = view.jaws_mm + view.jaws_rotation * (DVec3::Y * (side * JAW_OFFSET_MM));
        mesh.cuboid(centre, jaw_rot, JAW_HALF_MM, TOOL_RGB);
    }
    // Wrist and shaft.
    let d = shaft_dir();
    mesh.tube(view.jaws_mm, view.jaws_mm + d * WRIST_MM, 0.8, 6, TOOL_RGB);
    mesh.tube(
        view.jaws_mm + d * WRIST_MM,
        view.jaws_mm + d * (WRIST_MM + SHAFT_LENGTH_MM),
        SHAFT_RADIUS_MM,
        8,
        TOOL_RGB,
    );
}

/// Tolerance of the inside test, px² of edge function.
const EDGE_EPS: f32 = 0.01;

/// Which output a render fills.
pub enum Output<'a> {
    Rgb(&'a mut [u8]),
    Depth(&'a mut [u8]),
}

/// Samples per pixel side for an image of `width_px × height_px`: a camera's pixel integrates
/// the light over its area, so a small object (a 1.2 mm target is about two pixels wide at
/// 64 px) shifts the image smoothly as it moves, where one sample at the pixel centre would
/// snap it to whole pixels and hide where in the pixel it is. Up to 4 × 4 samples below
/// 256 px a side, one from 256 px up.
pub fn samples_per_side(width_px: usize, height_px: usize) -> usize {
    (256 / width_px.max(height_px).max(1)).clamp(1, 4)
}

/// The rasteriser and its buffers (one size). It rasterises `samples_per_side`² samples per
/// pixel; a pixel's colour is their mean, its depth that of the sample nearest its centre.
#[derive(Debug)]
pub struct Renderer {
    /// The output image's size, px.
    width: usize,
    height: usize,
    /// Samples per pixel side (`samples_per_side`); the buffers below are per sample.
    samples: usize,
    /// `1/z` of the nearest surface per sample (0 for none).
    inv_z: Vec<f32>,
    colour: Vec<[u8; 3]>,
    screen: Vec<[f32; 3]>,
    mesh: Mesh,
    mesh_version: Option<u64>,
    /// The state version and eye whose buffers are filled.
    filled: Option<(u64, Eye)>,
}

impl Renderer {
    pub fn new(width_px: u32, height_px: u32) -> Renderer {
        let (w, h) = (width_px as usize, height_px as usize);
        let samples = samples_per_side(w, h);
        let n = w * h * samples * samples;
        Renderer {
            width: w,
            height: h,
            samples,
            inv_z: vec![0.0; n],
            colour: vec![BACKGROUND_RGB; n],
            screen: Vec::new(),
            mesh: Mesh::default(),
            mesh_version: None,
            filled: None,
        }
    }

    /// Draws `view` (the state numbered `version`; equal versions are equal states) from `eye`.
    pub fn render(&mut self, view: &SceneView<'_>, version: u64, eye: Eye, out: Output<'_>) {
        if self.mesh_version != Some(version) {
            build(&mut self.mesh, view);
            self.mesh_version = Some(version);
            self.filled = None;
        }
        if self.filled != Some((version, eye)) {
            self.rasterise(eye);
            self.filled = Some((version, eye));
        }
        let (k, w) = (self.samples, self.width);
        let row = w * k;
        // The first sample of pixel i's k × k block.
        let block = |i: usize| (i / w) * k * row + (i % w) * k;
        match out {
            Output::Rgb(buf) if k == 1 => {
                for (px, c) in buf.chunks_exact_mut(3).zip(&self.colour) {
                    px.copy_from_slice(c);
                }
            }
            Output::Rgb(buf) => {
                let n = (k * k) as u32;
                for (i, px) in buf.chunks_exact_mut(3).enumerate() {
                    let first = block(i);
                    let mut sum = [0u32; 3];
                    for sy in 0..k {
                        let start = first + sy * row;
                        for c in &self.colour[start..start + k] {
                            for (s, &v) in sum.iter_mut().zip(c) {
                                *s += u32::from(v);
                            }
                        }
                    }
                    for (p, s) in px.iter_mut().zip(sum) {
                        *p = ((s + n / 2) / n) as u8;
                    }
                }
            }
            Output::Depth(buf) => {
                for (i, px) in buf.chunks_exact_mut(4).enumerate() {
                    let iz = self.inv_z[block(i) + (k / 2) * row + k / 2];
                    let d = if iz > 0.0 {
                        1.0 / iz
                    } else {
                        BACKGROUND_DEPTH_MM
                    };
                    px.copy_from_slice(&d.to_le_bytes());
                }
            }
        }
    }

    /// Fills the per-sample buffers: the scene as a camera of `samples` times the output's
    /// size sees it.
    fn rasterise(&mut self, eye: Eye) {
        let (width, height) = (self.width * self.samples, self.height * self.samples);
        let cam = Camera::endoscope(eye, width as u32, height as u32);
        self.inv_z.fill(0.0);
        self.colour.fill(BACKGROUND_RGB);
        self.screen.clear();
        let near = 1.0;
        for &p in &self.mesh.verts {
            let c = cam.to_camera(p);
            let s = if c.z > near {
                let (x, y, z) = cam.project_camera(c).unwrap_or((0.0, 0.0, 1.0));
                [x as f32, y as f32, (1.0 / z) as f32]
            } else {
                [0.0, 0.0, -1.0]
            };
            self.screen.push(s);
        }
        let (w, h) = (width as f32, height as f32);
        for (tri, &colour) in self.mesh.tris.iter().zip(&self.mesh.colours) {
            let [a, b, c] = tri.map(|i| self.screen[i as usize]);
            if a[2] <= 0.0 || b[2] <= 0.0 || c[2] <= 0.0 {
                continue;
            }
            let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let min_x = a[0].min(b[0]).min(c[0]).max(0.0);
            let max_x = a[0].max(b[0]).max(c[0]).min(w);
            let min_y = a[1].min(b[1]).min(c[1]).max(0.0);
            let max_y = a[1].max(b[1]).max(c[1]).min(h);
            if min_x >= max_x || min_y >= max_y {
                continue;
            }
            let x0 = (min_x - 0.5).ceil().max(0.0) as usize;
            let x1 = ((max_x - 0.5).floor() as isize).min(width as isize - 1);
            let y0 = (min_y - 0.5).ceil().max(0.0) as usize;
            let y1 = ((max_y - 0.5).floor() as isize).min(height as isize - 1);
            if x1 < x0 as isize || y1 < y0 as isize {
                continue;
            }
            let (x1, y1) = (x1 as usize, y1 as usize);
            let sign = if area > 0.0 { 1.0 } else { -1.0 };
            let inv_area = 1.0 / (area * sign);
            // Edge function of p→q at r: (q − p) × (r − p), oriented so inside is ≥ 0.
            let edge = |p: [f32; 3], q: [f32; 3]| {
                let ex = (q[0] - p[0]) * sign;
                let ey = (q[1] - p[1]) * sign;
                // e(r) = ex·(r.y − p.y) − ey·(r.x − p.x) = A·r.x + B·r.y + C
                (-ey, ex, ey * p[0] - ex * p[1])
            };
            let (a0, b0, c0) = edge(b, c);
            let (a1, b1, c1) = edge(c, a);
            let (a2, b2, c2) = edge(a, b);
            for y in y0..=y1 {
                let py = y as f32 + 0.5;
                let px0 = x0 as f32 + 0.5;
                let mut e0 = a0 * px0 + b0 * py + c0;
                let mut e1 = a1 * px0 + b1 * py + c1;
                let mut e2 = a2 * px0 + b2 * py + c2;
                let row = y * width;
                for x in x0..=x1 {
                    // A hair of overlap, so that rounding never opens a crack between
                    // neighbours (the z test settles the shared pixels).
                    if e0 >= -EDGE_EPS && e1 >= -EDGE_EPS && e2 >= -EDGE_EPS {
                        let iz = (e0 * a[2] + e1 * b[2] + e2 * c[2]) * inv_area;
                        let slot = row + x;
                        if iz > self.inv_z[slot] {
                            self.inv_z[slot] = iz;
                            self.colour[slot] = colour;
                        }
                    }
                    e0 += a0;
                    e1 += a1;
                    e2 += a2;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tissue::{Tissue, TissueParams};
    use super::*;

    /// The mean x (px) of the image weighted by how much each pixel differs from `base`: with
    /// pixels the mean of their samples, linear in the share of a pixel an object covers.
    fn change_centroid_x(rgb: &[u8], base: &[u8], width: usize) -> f64 {
        let (mut sum, mut mass) = (0.0, 0.0);
        for (i, (px, b)) in rgb.chunks_exact(3).zip(base.chunks_exact(3)).enumerate() {
            let w: f64 = px
                .iter()
                .zip(b)
                .map(|(&p, &q)| f64::from(p.abs_diff(q)))
                .sum();
            sum += w * (i % width) as f64;
            mass += w;
        }
        sum / mass
    }

    #[test]
    fn a_target_moved_by_a_fraction_of_a_pixel_moves_the_image() {
        let tissue = Tissue::new(TissueParams::default());
        let size = 64;
        assert_eq!(samples_per_side(size, size), 4);
        assert_eq!(samples_per_side(224, 224), 1);
        let mut renderer = Renderer::new(size as u32, size as u32);
        // The needle far to the side; the target stepped by 0.3 mm, about a quarter of a pixel.
        let needle = NeedlePose {
            centre_mm: DVec3::new(400.0, 0.0, 100.0),
            rotation: DQuat::IDENTITY,
        };
        let mut draw = |version: u64, targets: &[([f64; 3], [u8; 3])]| {
            let view = SceneView {
                tissue: &tissue,
                needle,
                jaws_mm: needle.centre_mm,
                jaws_rotation: DQuat::IDENTITY,
                targets,
            };
            let mut rgb = vec![0u8; size * size * 3];
            renderer.render(&view, version, Eye::Centre, Output::Rgb(&mut rgb));
            rgb
        };
        let base = draw(0, &[]);
        let centroids: Vec<f64> = (0..8)
            .map(|step| {
                let rgb = draw(1 + step, &[([0.3 * step as f64, 0.0, 0.0], INGRESS_RGB)]);
                change_centroid_x(&rgb, &base, size)
            })
            .collect();
        let direction = (centroids[7] - centroids[0]).signum();
        for pair in centroids.windows(2) {
            let moved = (pair[1] - pair[0]) * direction;
            assert!(
                moved > 0.1 && moved < 0.4,
                "the target's image moves by {moved:.3} px for 0.3 mm: {centroids:?}"
            );
        }
    }
}
