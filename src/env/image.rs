//! Image observations made of several cameras: the camera-stack choice `ImageInput` (`mono`,
//! `stereo`, `mono,depth` — the words of `hbl record --cameras`), the one depth-to-`u8`
//! quantisation every producer of image observations uses (`depth_to_u8`), and the pixel
//! helpers that build a stack (`interleave`), resize one (`resize_hwc`) and write an RGB
//! picture as PNG (`write_png_rgb8`, for `hbl env render` and the learning-curve plots).
//!
//! Layout of a stacked image (`Frame`): `u8`, row-major, channels interleaved per pixel (HWC),
//! the cameras in the order `ImageInput::select` returns them — mono `[r, g, b]`, stereo
//! `[left r, g, b, right r, g, b]`, mono + depth `[r, g, b, depth]`. Depth enters as
//! `depth_to_u8` of the camera-frame depth in mm over the depth camera's
//! `CameraSpec::depth_range_mm`, which the simulator chooses for its scene and the store keeps
//! with the dataset, so live environments and playback quantise alike.

use std::fmt;
use std::fs::File;
use std::io::{self, BufWriter};
use std::path::Path;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::EnvError;
use crate::spec::{CameraKind, CameraSpec, DepthRange};

/// Which cameras an image observation stacks (`--cameras` of `hbl train`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum ImageInput {
    /// The first RGB camera: 3 channels.
    #[default]
    #[serde(rename = "mono")]
    Mono,
    /// The `left` and `right` RGB cameras: 6 channels.
    #[serde(rename = "stereo")]
    Stereo,
    /// The first RGB camera and the first depth camera: 4 channels.
    #[serde(rename = "mono,depth")]
    MonoDepth,
}

impl ImageInput {
    /// Every choice, for messages and tests.
    pub const ALL: [ImageInput; 3] = [ImageInput::Mono, ImageInput::Stereo, ImageInput::MonoDepth];

    /// Channels of a stacked image.
    pub fn channels(self) -> u32 {
        match self {
            ImageInput::Mono => 3,
            ImageInput::Stereo => 6,
            ImageInput::MonoDepth => 4,
        }
    }

    /// The `--cameras` words (also those `hbl record --cameras` stores the cameras with).
    pub fn as_str(self) -> &'static str {
        match self {
            ImageInput::Mono => "mono",
            ImageInput::Stereo => "stereo",
            ImageInput::MonoDepth => "mono,depth",
        }
    }

    /// The cameras of `available` the stack reads, in channel order. `source` names who
    /// offers the cameras (an environment, a dataset) in the error, which also names the
    /// option and lists the cameras there are. A depth camera must carry its depth range.
    pub fn select(
        self,
        available: &[CameraSpec],
        source: &str,
    ) -> Result<Vec<CameraSpec>, EnvError> {
        let missing = |what: &'static str| EnvError::MissingCamera {
            input: self,
            source_name: source.to_string(),
            missing: what,
            known: available
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        };
        let mono = || {
            available
                .iter()
                .find(|c| c.kind == CameraKind::Rgb)
                .cloned()
                .ok_or_else(|| missing("RGB"))
        };
        let named = |name: &str| {
            available
                .iter()
                .find(|c| c.kind == CameraKind::Rgb && c.name == name)
                .cloned()
        };
        match self {
            ImageInput::Mono => Ok(vec![mono()?]),
            ImageInput::Stereo => match (named("left"), named("right")) {
                (Some(l), Some(r)) => Ok(vec![l, r]),
                _ => Err(missing("left and right RGB")),
            },
            ImageInput::MonoDepth => {
                let rgb = mono()?;
                let depth = available
                    .iter()
                    .find(|c| c.kind == CameraKind::Depth)
                    .cloned()
                    .ok_or_else(|| missing("depth"))?;
                if depth.depth_range_mm.is_none() {
                    return Err(EnvError::NoDepthRange {
                        input: self,
                        camera: depth.name,
                        source_name: source.to_string(),
                    });
                }
                Ok(vec![rgb, depth])
            }
        }
    }
}

impl fmt::Display for ImageInput {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ImageInput {
    type Err = EnvError;

    /// `mono`, `stereo` or `mono,depth` (the parts in any order, spaces allowed).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut parts: Vec<&str> = s.split(',').map(str::trim).collect();
        parts.sort_unstable();
        match parts.as_slice() {
            ["mono"] => Ok(ImageInput::Mono),
            ["stereo"] => Ok(ImageInput::Stereo),
            ["depth", "mono"] => Ok(ImageInput::MonoDepth),
            _ => Err(EnvError::UnknownCameraStack {
                text: s.to_string(),
            }),
        }
    }
}

/// The `u8` code of a depth in mm for image observations: clipped to `range` and scaled
/// linearly, `near_mm` → 0 and `far_mm` → 255, rounded to nearest. No surface (`NaN`,
/// `+inf`, the renderer's background depth beyond `far_mm`) reads as 255; `-inf` as 0. One
/// code spans `(far − near) / 255` mm.
pub fn depth_to_u8(mm: f32, range: DepthRange) -> u8 {
    if mm.is_nan() {
        return 255;
    }
    let near = range.near_mm as f32;
    let far = range.far_mm as f32;
    let span = (far - near).max(f32::MIN_POSITIVE);
    let t = (mm.clamp(near, far) - near) / span;
    (t * 255.0).round().clamp(0.0, 255.0) as u8
}

/// Quantises a frame of depths (`f32` mm) into one `u8` plane with `depth_to_u8`.
pub fn depth_plane_to_u8(mm: &[f32], range: DepthRange, out: &mut Vec<u8>) {
    out.clear();
    out.extend(mm.iter().map(|&d| depth_to_u8(d, range)));
}

/// Quantises a rendered depth frame (little-endian `f32` mm per pixel, as `Env::render` of a
/// depth camera writes it) into one `u8` plane with `depth_to_u8`.
pub fn depth_bytes_to_u8(le_f32: &[u8], range: DepthRange, out: &mut Vec<u8>) {
    out.clear();
    out.extend(
        le_f32
            .chunks_exact(4)
            .map(|b| depth_to_u8(f32::from_le_bytes([b[0], b[1], b[2], b[3]]), range)),
    );
}

/// Interleaves per-camera images of `pixels` pixels each (`(bytes, channels)`, each HWC) into
/// one HWC stack in `out` (resized to `pixels · Σ channels`).
pub fn interleave(parts: &[(&[u8], usize)], pixels: usize, out: &mut Vec<u8>) {
    let total: usize = parts.iter().map(|p| p.1).sum();
    out.clear();
    out.resize(pixels * total, 0);
    let mut offset = 0;
    for &(src, c) in parts {
        for (dst, px) in out.chunks_exact_mut(total).zip(src.chunks_exact(c)) {
            dst[offset..offset + c].copy_from_slice(px);
        }
        offset += c;
    }
}

/// Resizes an HWC image of `channels` `u8` channels from w×h into `out` (W×H): copied when the
/// sizes agree, else area-averaged (box filter) when shrinking and nearest-neighbour when
/// growing, each channel alike.
pub fn resize_hwc(
    src: &[u8],
    channels: usize,
    (w, h): (u32, u32),
    (out_w, out_h): (u32, u32),
    out: &mut Vec<u8>,
) {
    out.clear();
    if (w, h) == (out_w, out_h) {
        out.extend_from_slice(src);
        return;
    }
    let c = channels.max(1);
    let (w, h, ow, oh) = (w as usize, h as usize, out_w as usize, out_h as usize);
    out.resize(ow * oh * c, 0);
    let mut acc = vec![0u32; c];
    for oy in 0..oh {
        let y0 = oy * h / oh;
        let y1 = ((oy + 1) * h / oh).max(y0 + 1).min(h);
        for ox in 0..ow {
            let x0 = ox * w / ow;
            let x1 = ((ox + 1) * w / ow).max(x0 + 1).min(w);
            acc.fill(0);
            for y in y0..y1 {
                for x in x0..x1 {
                    let p = (y * w + x) * c;
                    for (a, &v) in acc.iter_mut().zip(&src[p..p + c]) {
                        *a += u32::from(v);
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            let q = (oy * ow + ox) * c;
            for (o, a) in out[q..q + c].iter_mut().zip(&acc) {
                *o = ((a + n / 2) / n) as u8;
            }
        }
    }
}

/// Writes `rgb` (RGB24, row-major, `width_px` × `height_px`) to `path` as an 8-bit RGB PNG.
pub fn write_png_rgb8(path: &Path, rgb: &[u8], width_px: u32, height_px: u32) -> io::Result<()> {
    let expected = width_px as usize * height_px as usize * 3;
    if rgb.len() != expected {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "an RGB picture of {width_px}x{height_px} px has {expected} bytes, not {}",
                rgb.len()
            ),
        ));
    }
    let mut encoder = png::Encoder::new(BufWriter::new(File::create(path)?), width_px, height_px);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(io::Error::other)?;
    writer.write_image_data(rgb).map_err(io::Error::other)?;
    writer.finish().map_err(io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn surgery_like() -> Vec<CameraSpec> {
        let range = DepthRange {
            near_mm: 60,
            far_mm: 180,
        };
        vec![
            CameraSpec::rgb("rgb", 32, 32),
            CameraSpec::rgb("left", 32, 32),
            CameraSpec::rgb("right", 32, 32),
            CameraSpec::depth("depth", 32, 32, range),
        ]
    }

    #[test]
    fn choices_parse_print_and_count_channels() {
        for input in ImageInput::ALL {
            assert_eq!(input.as_str().parse::<ImageInput>().ok(), Some(input));
            let json = serde_json::to_string(&input).unwrap_or_default();
            assert_eq!(json, format!("\"{input}\""));
        }
        assert_eq!(
            " depth , mono".parse::<ImageInput>().ok(),
            Some(ImageInput::MonoDepth)
        );
        let counts: Vec<u32> = ImageInput::ALL.iter().map(|i| i.channels()).collect();
        assert_eq!(counts, vec![3, 6, 4]);
        for bad in ["", "depth", "mono,stereo", "rgb"] {
            let e = bad.parse::<ImageInput>().err().map(|e| e.to_string());
            let e = e.unwrap_or_default();
            assert!(
                e.contains("camera stack") && e.contains(bad),
                "{bad:?}: {e}"
            );
        }
    }

    #[test]
    fn selection_orders_cameras_and_refuses_missing_ones() {
        let cams = surgery_like();
        let names = |i: ImageInput| -> Vec<String> {
            i.select(&cams, "surgery:reach")
                .map(|v| v.into_iter().map(|c| c.name).collect())
                .unwrap_or_default()
        };
        assert_eq!(names(ImageInput::Mono), ["rgb"]);
        assert_eq!(names(ImageInput::Stereo), ["left", "right"]);
        assert_eq!(names(ImageInput::MonoDepth), ["rgb", "depth"]);
        let needle = [CameraSpec::rgb("rgb", 32, 32)];
        let e = ImageInput::Stereo
            .select(&needle, "needle:two-gates")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains("camera stack stereo")
                && e.contains("needle:two-gates")
                && e.contains("rgb"),
            "{e}"
        );
        let mut old = cams.clone();
        old[3].depth_range_mm = None;
        assert!(ImageInput::MonoDepth.select(&old, "old").is_err());
    }

    #[test]
    fn depth_quantisation_clips_scales_and_rounds() {
        let r = DepthRange {
            near_mm: 60,
            far_mm: 180,
        };
        assert_eq!(depth_to_u8(10.0, r), 0);
        assert_eq!(depth_to_u8(60.0, r), 0);
        assert_eq!(depth_to_u8(120.0, r), 128); // 127.5 rounds up
        assert_eq!(depth_to_u8(180.0, r), 255);
        assert_eq!(depth_to_u8(1000.0, r), 255);
        assert_eq!(depth_to_u8(f32::NAN, r), 255);
        assert_eq!(depth_to_u8(f32::INFINITY, r), 255);
        assert_eq!(depth_to_u8(f32::NEG_INFINITY, r), 0);
        let mut plane = Vec::new();
        let bytes: Vec<u8> = [60.0f32, 180.0]
            .iter()
            .flat_map(|d| d.to_le_bytes())
            .collect();
        depth_bytes_to_u8(&bytes, r, &mut plane);
        assert_eq!(plane, [0, 255]);
    }

    #[test]
    fn interleave_and_resize_keep_channels_apart() {
        let a = [1u8, 2, 3, 4, 5, 6];
        let d = [9u8, 8];
        let mut out = Vec::new();
        interleave(&[(&a, 3), (&d, 1)], 2, &mut out);
        assert_eq!(out, [1, 2, 3, 9, 4, 5, 6, 8]);
        // 2×2 of 2 channels → 1×1: the mean of each channel.
        let src = [0u8, 100, 10, 100, 20, 100, 31, 100];
        resize_hwc(&src, 2, (2, 2), (1, 1), &mut out);
        assert_eq!(out, [15, 100]);
        resize_hwc(&src, 2, (2, 2), (2, 2), &mut out);
        assert_eq!(out, src);
        resize_hwc(&src, 2, (2, 2), (4, 4), &mut out);
        assert_eq!(out.len(), 32);
        assert_eq!(&out[0..4], &[0, 100, 0, 100]);
    }

    #[test]
    fn write_png_rgb8_round_trips_and_refuses_a_buffer_of_the_wrong_size() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a.png");
        let rgb: Vec<u8> = (0..3 * 2 * 3).map(|v| v as u8 * 10).collect();
        write_png_rgb8(&path, &rgb, 3, 2).expect("write");
        let decoder = png::Decoder::new(std::io::BufReader::new(File::open(&path).expect("open")));
        let mut reader = decoder.read_info().expect("png header");
        let mut back = vec![0u8; reader.output_buffer_size().expect("size")];
        let frame = reader.next_frame(&mut back).expect("png data");
        assert_eq!(
            (frame.width, frame.height, frame.color_type, frame.bit_depth),
            (3, 2, png::ColorType::Rgb, png::BitDepth::Eight)
        );
        assert_eq!(&back[..frame.buffer_size()], &rgb[..]);

        let short = dir.path().join("short.png");
        let err = write_png_rgb8(&short, &rgb[1..], 3, 2).expect_err("one byte short");
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
        assert_eq!(
            err.to_string(),
            "an RGB picture of 3x2 px has 18 bytes, not 17"
        );
        assert!(!short.exists(), "nothing is written for a refused buffer");
    }
}
