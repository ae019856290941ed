//! Fixed geometry of the surgery scene, in millimetres and radians: the tissue pad, the
//! curved suture needle (a half circle of radius 5 mm whose bite through the tissue enters and
//! leaves 8 mm apart when its centre is 3 mm above the surface), the tool's grasp and shaft,
//! and the endoscope cameras (mono, stereo pair, depth) with their projections.
//!
//! World frame: `z` up, the tissue's rest surface is the plane `z = 0`, the pad spans
//! `|x|, |y| <= PAD_HALF_MM`. Camera frame (state vector, auxiliary target, rasteriser): `x`
//! right, `y` down, `z` forward along the optical axis (OpenCV convention). This file holds
//! no state and no physics.

use rapier3d::glamx::{DQuat, DVec3};

/// Half side of the square tissue pad, mm.
pub const PAD_HALF_MM: f64 = 25.0;
/// Depth of the rigid bed under the tissue (its top is at `z = -TISSUE_THICKNESS_MM`).
pub const TISSUE_THICKNESS_MM: f64 = 8.0;
/// Radius of the needle's arc, mm.
pub const NEEDLE_RADIUS_MM: f64 = 5.0;
/// Angular span of the needle (a half circle), rad.
pub const NEEDLE_SPAN_RAD: f64 = std::f64::consts::PI;
/// The grasp point, measured from the needle's back end along the arc, rad.
pub const GRASP_FROM_END_RAD: f64 = 20.0 * std::f64::consts::PI / 180.0;
/// Radius of the needle wire, mm.
pub const NEEDLE_WIRE_RADIUS_MM: f64 = 0.3;
/// Height of the arc centre above the surface for the nominal bite, mm.
pub const NOMINAL_CENTRE_HEIGHT_MM: f64 = 3.0;
/// Distance between ingress and egress of the nominal bite, mm (`2·sqrt(5² − 3²)`).
pub const BITE_MM: f64 = 8.0;
/// Number of points sampled along the needle for tissue contact (index 0 is the tip).
pub const NEEDLE_SAMPLES: usize = 13;
/// Unit direction of the tool shaft from the wrist, world frame (fixed: the wrist rolls).
pub const SHAFT_DIR: [f64; 3] = [0.3, 1.0, 0.7];
/// Length and radius of the tool shaft, mm.
pub const SHAFT_LENGTH_MM: f64 = 40.0;
pub const SHAFT_RADIUS_MM: f64 = 1.5;
/// Offset of the shaft's start from the grasp point along the shaft, mm (the jaws fill it).
pub const WRIST_MM: f64 = 4.0;

/// Endoscope eye (between the stereo eyes), world mm, and the point it looks at.
pub const CAMERA_EYE_MM: [f64; 3] = [0.0, -70.0, 90.0];
pub const CAMERA_LOOK_AT_MM: [f64; 3] = [0.0, 0.0, 0.0];
/// Vertical (and horizontal: cameras are square) field of view, rad.
pub const CAMERA_FOV_RAD: f64 = 40.0 * std::f64::consts::PI / 180.0;
/// Distance between the stereo eyes, mm.
pub const STEREO_BASELINE_MM: f64 = 5.0;
/// Depth written where no surface is hit, mm.
pub const BACKGROUND_DEPTH_MM: f32 = 1000.0;
/// Range of the depth camera's `u8` image observations (`CameraSpec::depth_range_mm`), mm:
/// the scene seen by the endoscope lies within it — the tissue pad at 99..129 mm, the table to
/// 173 mm in the image corners, the needle starting at 96 mm with room for the tool to rise
/// toward the lens — so one code is 120/255 ≈ 0.47 mm and only the background saturates.
pub const DEPTH_IMAGE_NEAR_MM: u32 = 60;
pub const DEPTH_IMAGE_FAR_MM: u32 = 180;

pub fn v(a: [f64; 3]) -> DVec3 {
    DVec3::new(a[0], a[1], a[2])
}

/// Rotation of the needle about its arc axis (world `y`) by `angle_rad`.
pub fn roll(angle_rad: f64) -> DQuat {
    DQuat::from_axis_angle(DVec3::Y, angle_rad)
}

/// A point of the needle arc in the needle frame: `phi = 0` is the tip, `phi = -span` the
/// back end; the frame's origin is the arc centre and its `y` axis the arc axis. Rotating the
/// needle by `+a` about `y` moves the tip forward along the arc.
pub fn arc_point_local(phi: f64) -> DVec3 {
    DVec3::new(
        NEEDLE_RADIUS_MM * phi.cos(),
        0.0,
        -NEEDLE_RADIUS_MM * phi.sin(),
    )
}

/// The forward unit tangent (direction the point moves when the tip advances), needle frame.
pub fn arc_tangent_local(phi: f64) -> DVec3 {
    DVec3::new(-phi.sin(), 0.0, -phi.cos())
}

/// Needle-frame angle of sample `k` (0 = tip).
pub fn sample_phi(k: usize) -> f64 {
    -NEEDLE_SPAN_RAD * k as f64 / (NEEDLE_SAMPLES - 1) as f64
}

/// Needle-frame angle of the grasp point.
pub fn grasp_phi() -> f64 {
    -NEEDLE_SPAN_RAD + GRASP_FROM_END_RAD
}

/// Roll of the needle at which its tip enters the nominal bite (`asin(3/5)`), rad.
pub fn entry_roll_rad() -> f64 {
    (NOMINAL_CENTRE_HEIGHT_MM / NEEDLE_RADIUS_MM).asin()
}

pub fn shaft_dir() -> DVec3 {
    v(SHAFT_DIR).normalize()
}

/// A pinhole camera with square pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub eye: DVec3,
    pub right: DVec3,
    pub down: DVec3,
    pub forward: DVec3,
    /// Focal length, px.
    pub focal_px: f64,
    pub width_px: u32,
    pub height_px: u32,
}

/// Which eye a camera is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Eye {
    Centre,
    Left,
    Right,
}

impl Camera {
    /// The endoscope camera of `eye` at a size.
    pub fn endoscope(eye: Eye, width_px: u32, height_px: u32) -> Camera {
        let centre = v(CAMERA_EYE_MM);
        let forward = (v(CAMERA_LOOK_AT_MM) - centre).normalize();
        let right = forward.cross(DVec3::Z).normalize();
        let down = forward.cross(right);
        let offset = match eye {
            Eye::Centre => 0.0,
            Eye::Left => -0.5 * STEREO_BASELINE_MM,
            Eye::Right => 0.5 * STEREO_BASELINE_MM,
        };
        let focal_px = 0.5 * f64::from(height_px) / (0.5 * CAMERA_FOV_RAD).tan();
        Camera {
            eye: centre + right * offset,
            right,
            down,
            forward,
            focal_px,
            width_px,
            height_px,
        }
    }

    /// World point to camera frame (x right, y down, z forward), mm.
    pub fn to_camera(&self, p: DVec3) -> DVec3 {
        let d = p - self.eye;
        DVec3::new(d.dot(self.right), d.dot(self.down), d.dot(self.forward))
    }

    /// World direction to camera frame.
    pub fn dir_to_camera(&self, d: DVec3) -> DVec3 {
        DVec3::new(d.dot(self.right), d.dot(self.down), d.dot(self.forward))
    }

    /// Camera-frame direction to world.
    pub fn dir_to_world(&self, d: DVec3) -> DVec3 {
        self.right * d.x + self.down * d.y + self.forward * d.z
    }

    /// Pixel coordinates (x right, y down; pixel `i` spans `[i, i+1)`) and depth of a
    /// camera-frame point, or `None` behind the camera.
    pub fn project_camera(&self, c: DVec3) -> Option<(f64, f64, f64)> {
        if c.z <= 1e-6 {
            return None;
        }
        let x = 0.5 * f64::from(self.width_px) + self.focal_px * c.x / c.z;
        let y = 0.5 * f64::from(self.height_px) + self.focal_px * c.y / c.z;
        Some((x, y, c.z))
    }

    /// Whether a world point projects inside the image.
    pub fn sees(&self, p: DVec3) -> bool {
        match self.project_camera(self.to_camera(p)) {
            Some((x, y, _)) => {
                x >= 0.0
                    && y >= 0.0
                    && x <= f64::from(self.width_px)
                    && y <= f64::from(self.height_px)
            }
            None => false,
        }
    }

    /// The world ray (origin, unit direction) through pixel coordinates `(x, y)`.
    pub fn ray(&self, x: f64, y: f64) -> (DVec3, DVec3) {
        let cx = (x - 0.5 * f64::from(self.width_px)) / self.focal_px;
        let cy = (y - 0.5 * f64::from(self.height_px)) / self.focal_px;
        (
            self.eye,
            self.dir_to_world(DVec3::new(cx, cy, 1.0)).normalize(),
        )
    }

    /// Camera-frame depth (`z`) at which the ray through pixel `(x, y)` meets the plane
    /// `z_world = height_mm`, or `None` when it does not.
    pub fn depth_to_plane(&self, x: f64, y: f64, height_mm: f64) -> Option<f64> {
        let (o, d) = self.ray(x, y);
        if d.z.abs() < 1e-12 {
            return None;
        }
        let t = (height_mm - o.z) / d.z;
        (t > 0.0).then(|| (d * t).dot(self.forward))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_bite_is_eight_mm() {
        let c = DVec3::new(0.0, 0.0, NOMINAL_CENTRE_HEIGHT_MM);
        let r = roll(entry_roll_rad());
        let tip = c + r * arc_point_local(0.0);
        assert!(
            (tip.z).abs() < 1e-12 && (tip.x - 4.0).abs() < 1e-12,
            "{tip:?}"
        );
        let exit = c + roll(std::f64::consts::PI - entry_roll_rad()) * arc_point_local(0.0);
        assert!(((tip - exit).length() - BITE_MM).abs() < 1e-9);
        // The tip moves down into the tissue as the roll grows.
        let t = r * arc_tangent_local(0.0);
        assert!(t.z < -0.5);
        let a = c + roll(entry_roll_rad() + 1e-6) * arc_point_local(0.0);
        assert!(((a - tip) / 1e-6 - t * NEEDLE_RADIUS_MM).length() < 1e-4);
    }

    #[test]
    fn stereo_eyes_see_positive_disparity() {
        let l = Camera::endoscope(Eye::Left, 224, 224);
        let r = Camera::endoscope(Eye::Right, 224, 224);
        let p = DVec3::new(3.0, 2.0, 1.0);
        let (xl, yl, _) = l.project_camera(l.to_camera(p)).expect("in front");
        let (xr, yr, _) = r.project_camera(r.to_camera(p)).expect("in front");
        assert!(xl > xr && (yl - yr).abs() < 1e-9);
        let c = Camera::endoscope(Eye::Centre, 224, 224);
        assert!(c.sees(DVec3::new(20.0, -20.0, 0.0)) && c.sees(DVec3::new(-20.0, 20.0, 0.0)));
        let d = c.depth_to_plane(112.0, 112.0, 0.0).expect("hits");
        assert!((d - (70f64.hypot(90.0))).abs() < 1e-9);
    }
}
