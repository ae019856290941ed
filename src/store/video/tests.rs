//! Tests of the video layer: round trips per codec, random access against sequential decode,
//! the index against the GOP, damaged files, and frame counts checked by ffprobe.

#![allow(
    clippy::unwrap_used,
    reason = "a test fails loudly where its fixture breaks"
)]

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use super::*;
use crate::spec::CameraSpec;

const BG: [u8; 3] = [99, 153, 174];
const YELLOW: [u8; 3] = [236, 214, 58];

fn cam(w: u32, h: u32) -> CameraSpec {
    CameraSpec::rgb("rgb", w, h)
}

fn depth_cam(w: u32, h: u32) -> CameraSpec {
    CameraSpec {
        name: "depth".into(),
        kind: CameraKind::Depth,
        width_px: w,
        height_px: h,
        depth_range_mm: None,
    }
}

/// Whether `p` is inside the convex polygon `poly` (either winding).
fn inside(poly: &[(f32, f32)], p: (f32, f32)) -> bool {
    let mut sign = 0i32;
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        let cross = (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0);
        let s = if cross > 0.0 {
            1
        } else if cross < 0.0 {
            -1
        } else {
            0
        };
        if s != 0 {
            if sign != 0 && s != sign {
                return false;
            }
            sign = s;
        }
    }
    true
}

/// Needle-Master-like frame `t`: flat background, a fixed yellow quad, a moving black triangle.
fn needle_frame(w: u32, h: u32, t: u32) -> Vec<u8> {
    let (wf, hf) = (w as f32, h as f32);
    let quad = [
        (0.62 * wf, 0.20 * hf),
        (0.80 * wf, 0.24 * hf),
        (0.78 * wf, 0.42 * hf),
        (0.60 * wf, 0.38 * hf),
    ];
    let angle = t as f32 * 0.07;
    let (cx, cy) = (
        0.2 * wf + (t as f32 * 1.3) % (0.6 * wf),
        0.6 * hf + 0.1 * hf * (t as f32 * 0.05).sin(),
    );
    let r = 0.08 * wf;
    let tri: Vec<(f32, f32)> = (0..3)
        .map(|i| {
            let a = angle + i as f32 * std::f32::consts::TAU / 3.0;
            (cx + r * a.cos(), cy + r * a.sin())
        })
        .collect();
    let mut out = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            let p = (x as f32 + 0.5, y as f32 + 0.5);
            let c = if inside(&tri, p) {
                [0, 0, 0]
            } else if inside(&quad, p) {
                YELLOW
            } else {
                BG
            };
            out.extend_from_slice(&c);
        }
    }
    out
}

/// Frames of pseudo-random noise (a stress for lossless codecs).
fn noise_frame(w: u32, h: u32, t: u32) -> Vec<u8> {
    let mut s = 0x9E37_79B9_7F4A_7C15u64 ^ u64::from(t).wrapping_mul(0x2545_F491_4F6C_DD1D);
    (0..w * h * 3)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 24) as u8
        })
        .collect()
}

fn write_rgb(
    path: &Path,
    camera: &CameraSpec,
    profile: &CodecProfile,
    frames: &[Vec<u8>],
) -> Vec<FrameIndexEntry> {
    let mut w = VideoWriter::create(path, camera, profile, (30, 1)).unwrap();
    for f in frames {
        w.push_rgb(f).unwrap();
    }
    w.finish().unwrap()
}

fn decode_all_rgb(path: &Path, camera: &CameraSpec) -> Vec<Vec<u8>> {
    let mut r = VideoReader::open(path, camera).unwrap();
    let mut out = Vec::new();
    let mut buf = vec![0u8; camera.frame_bytes()];
    while r.next_rgb(&mut buf).unwrap() {
        out.push(buf.clone());
    }
    out
}

fn psnr(a: &[u8], b: &[u8]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0 * 255.0 / mse).log10()
    }
}

fn mean_abs(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs())
        .sum::<f64>()
        / a.len() as f64
}

/// Frames ffprobe decodes from `path`. ffprobe is a test client `scripts/setup.sh` installs:
/// a missing or failing one fails the test, never stands in for a count.
fn ffprobe_frames(path: &Path) -> u64 {
    let out = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-count_frames",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=nb_read_frames",
        ])
        .args(["-of", "csv=p=0"])
        .arg(path)
        .output()
        .expect("ffprobe runs (scripts/setup.sh installs it)");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "ffprobe {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    text.trim()
        .parse()
        .unwrap_or_else(|_| panic!("ffprobe {}: not a frame count: {text:?}", path.display()))
}

/// AV1 is part of the set-up (`scripts/setup.sh` installs an FFmpeg with libsvtav1): a build
/// without it fails the AV1 tests instead of skipping them.
fn require_av1() {
    assert!(
        VideoCodec::Av1.is_available(),
        "libsvtav1 is not in the linked FFmpeg; run scripts/setup.sh"
    );
}

fn check_index_shape(index: &[FrameIndexEntry], n: usize, gop: u32) {
    assert_eq!(index.len(), n);
    for (k, e) in index.iter().enumerate() {
        assert_eq!(e.frame as usize, k);
        assert_eq!(e.dts, e.pts);
        assert!(e.size_bytes > 0);
        assert_eq!(
            e.keyframe,
            k as u32 % gop == 0,
            "frame {k}: keyframe flag with gop {gop}"
        );
    }
    for w in index.windows(2) {
        assert!(w[1].pts > w[0].pts);
        assert!(w[1].byte_offset > w[0].byte_offset);
    }
}

#[test]
fn h264_round_trip_keeps_every_frame_within_quality_bound() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mp4");
    let camera = cam(224, 224);
    let frames: Vec<_> = (0..37).map(|t| needle_frame(224, 224, t)).collect();
    let index = write_rgb(&path, &camera, &CodecProfile::h264(), &frames);
    check_index_shape(&index, 37, DEFAULT_GOP);
    let back = decode_all_rgb(&path, &camera);
    assert_eq!(back.len(), 37, "every frame, the last included");
    assert_eq!(count_frames(&path).unwrap(), 37);
    for (k, (a, b)) in frames.iter().zip(&back).enumerate() {
        let (p, m) = (psnr(a, b), mean_abs(a, b));
        assert!(p > 30.0, "frame {k}: PSNR {p:.1} dB");
        assert!(m < 2.5, "frame {k}: mean abs error {m:.2}");
    }
    // The last frame is the last pushed one, not a repeat of an earlier one.
    assert!(psnr(&frames[36], &back[36]) > psnr(&frames[35], &back[36]));
}

#[test]
fn ffv1_round_trip_is_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mkv");
    let camera = cam(64, 48);
    let mut frames: Vec<_> = (0..12).map(|t| noise_frame(64, 48, t)).collect();
    frames.push(needle_frame(64, 48, 3));
    let profile = CodecProfile::ffv1();
    assert_eq!(profile.file_extension(), "mkv");
    let index = write_rgb(&path, &camera, &profile, &frames);
    check_index_shape(&index, frames.len(), 1);
    let back = decode_all_rgb(&path, &camera);
    assert_eq!(back, frames);
}

#[test]
fn depth_round_trip_is_within_half_a_step_and_saturates() {
    let dir = tempfile::tempdir().unwrap();
    let camera = depth_cam(32, 16);
    for step in [DEFAULT_DEPTH_STEP_MM, 0.25] {
        let path = dir.path().join(format!("depth-{step}.mkv"));
        let profile = CodecProfile::depth_with_step(step);
        let top = 65535.0 * step;
        let n = 32 * 16;
        let frames: Vec<Vec<f32>> = (0..5)
            .map(|t| {
                (0..n)
                    .map(|i| match (i + t) % 50 {
                        0 => f32::NAN,
                        1 => f32::INFINITY,
                        2 => f32::NEG_INFINITY,
                        3 => -12.5,
                        4 => (top + 100.0) as f32,
                        5 => 0.0,
                        _ => ((i as f64 * 7.31 + t as f64 * 113.7) % top) as f32,
                    })
                    .collect()
            })
            .collect();
        let mut w = VideoWriter::create(&path, &camera, &profile, (15, 1)).unwrap();
        for f in &frames {
            w.push_depth(f).unwrap();
        }
        let index = w.finish().unwrap();
        check_index_shape(&index, 5, 1);
        let mut r = VideoReader::open(&path, &camera).unwrap();
        assert_eq!(r.depth_step_mm(), step);
        let mut buf = vec![0f32; n];
        let mut k = 0;
        while r.next_depth(&mut buf).unwrap() {
            for (i, (&orig, &got)) in frames[k].iter().zip(&buf).enumerate() {
                let expected = if orig.is_nan() || orig <= 0.0 {
                    0.0
                } else if f64::from(orig) >= top {
                    top as f32
                } else {
                    let err = (f64::from(got) - f64::from(orig)).abs();
                    let bound = step / 2.0 + f64::from(orig).abs() * f64::from(f32::EPSILON);
                    assert!(
                        err <= bound,
                        "frame {k} px {i}: {orig} -> {got} (error {err}, bound {bound})"
                    );
                    continue;
                };
                assert_eq!(
                    got, expected,
                    "frame {k} px {i}: {orig} saturates to {expected}"
                );
            }
            k += 1;
        }
        assert_eq!(k, 5);
    }
}

#[test]
fn writers_and_readers_are_send() {
    fn assert_send<T: Send>() {}
    assert_send::<VideoWriter>();
    assert_send::<VideoReader>();
}

#[test]
fn unusable_paths_are_errors_not_panics() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let bad = dir
        .path()
        .join(std::ffi::OsStr::from_bytes(b"cam-\xff.mp4"));
    let err = VideoWriter::create(&bad, &cam(32, 32), &CodecProfile::h264(), (30, 1))
        .err()
        .unwrap();
    assert!(matches!(err, VideoError::UnusablePath { .. }), "{err}");
    assert!(matches!(
        count_frames(&bad),
        Err(VideoError::UnusablePath { .. })
    ));
    // A missing file is an error naming it.
    let missing = dir.path().join("missing.mp4");
    let err = VideoReader::open(&missing, &cam(32, 32)).err().unwrap();
    assert!(err.to_string().contains("missing.mp4"), "{err}");
}

/// A reader moved to another thread keeps decoding (its converter is rebuilt there).
#[test]
fn reader_moves_between_threads() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mp4");
    let camera = cam(64, 64);
    let frames: Vec<_> = (0..12).map(|t| needle_frame(64, 64, t)).collect();
    let index = write_rgb(&path, &camera, &CodecProfile::h264(), &frames);
    let seq = decode_all_rgb(&path, &camera);
    let mut r = VideoReader::open(&path, &camera).unwrap();
    let mut buf = vec![0u8; camera.frame_bytes()];
    r.read_frame_rgb(&index, 3, &mut buf).unwrap();
    let (r, buf) = std::thread::spawn(move || {
        let mut r = r;
        let mut buf = buf;
        r.read_frame_rgb(&index, 9, &mut buf).unwrap();
        (r, buf)
    })
    .join()
    .unwrap();
    assert!(buf == seq[9]);
    drop(r);
}

#[test]
fn smallest_cameras_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let camera = cam(16, 16);
    let frames: Vec<_> = (0..11).map(|t| noise_frame(16, 16, t)).collect();
    let path = dir.path().join("small.mkv");
    write_rgb(&path, &camera, &CodecProfile::ffv1(), &frames);
    assert_eq!(decode_all_rgb(&path, &camera), frames);
    let path = dir.path().join("small.mp4");
    let frames: Vec<_> = (0..11).map(|t| needle_frame(16, 16, t)).collect();
    let index = write_rgb(&path, &camera, &CodecProfile::h264(), &frames);
    check_random_access(&path, &camera, &index);
    let path = dir.path().join("small-depth.mkv");
    let dcam = depth_cam(16, 16);
    let mut w = VideoWriter::create(&path, &dcam, &CodecProfile::depth(), (30, 1)).unwrap();
    w.push_depth(&[1234.5; 256]).unwrap();
    assert_eq!(w.finish().unwrap().len(), 1);
    let mut r = VideoReader::open(&path, &dcam).unwrap();
    let mut buf = [0f32; 256];
    assert!(r.next_depth(&mut buf).unwrap());
    assert!(buf.iter().all(|&v| (v - 1234.5).abs() <= 0.025));
    assert!(!r.next_depth(&mut buf).unwrap());
}

#[test]
fn quantize_depth_handles_edges() {
    let s = DEFAULT_DEPTH_STEP_MM;
    assert_eq!(quantize_depth_mm(f32::NAN, s), 0);
    assert_eq!(quantize_depth_mm(-1.0, s), 0);
    assert_eq!(quantize_depth_mm(f32::NEG_INFINITY, s), 0);
    assert_eq!(quantize_depth_mm(f32::INFINITY, s), u16::MAX);
    assert_eq!(quantize_depth_mm(1e9, s), u16::MAX);
    assert_eq!(quantize_depth_mm(0.024, s), 0);
    assert_eq!(quantize_depth_mm(0.026, s), 1);
    assert_eq!(quantize_depth_mm(100.0, s), 2000);
    assert!((dequantize_depth_mm(u16::MAX, s) - 3276.75).abs() < 1e-3);
}

#[test]
fn av1_round_trip() {
    require_av1();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mp4");
    let camera = cam(128, 96);
    let frames: Vec<_> = (0..23).map(|t| needle_frame(128, 96, t)).collect();
    let index = write_rgb(&path, &camera, &CodecProfile::av1(), &frames);
    check_index_shape(&index, 23, DEFAULT_GOP);
    let back = decode_all_rgb(&path, &camera);
    assert_eq!(back.len(), 23);
    for (k, (a, b)) in frames.iter().zip(&back).enumerate() {
        let p = psnr(a, b);
        assert!(p > 28.0, "frame {k}: PSNR {p:.1} dB");
    }
    assert_eq!(ffprobe_frames(&path), 23);
}

/// SVT-AV1 keeps process-wide state that its encoders' openings and closings write without a
/// lock: 8 threads opening and closing AV1 writers at once crashed the process (SIGSEGV) before
/// their openings and closings took turns. Each file holds its frames afterwards.
#[test]
fn av1_writers_opened_and_closed_on_many_threads_at_once_all_finish() {
    require_av1();
    let dir = tempfile::tempdir().unwrap();
    let camera = cam(64, 64);
    let frames: Vec<_> = (0..3).map(|t| needle_frame(64, 64, t)).collect();
    std::thread::scope(|s| {
        for thread in 0..8 {
            let (dir, camera, frames) = (dir.path(), &camera, &frames);
            s.spawn(move || {
                for k in 0..12 {
                    let path = dir.join(format!("t{thread}-{k}.mp4"));
                    let index = write_rgb(&path, camera, &CodecProfile::av1(), frames);
                    assert_eq!(index.len(), 3, "{}", path.display());
                }
            });
        }
    });
    assert_eq!(ffprobe_frames(&dir.path().join("t7-11.mp4")), 3);
}

/// Reads every frame at random (shuffled, backwards, forwards, repeated) and compares with the
/// sequential decode of the same file.
fn check_random_access(path: &Path, camera: &CameraSpec, index: &[FrameIndexEntry]) {
    let seq = decode_all_rgb(path, camera);
    assert_eq!(seq.len(), index.len());
    let n = index.len() as u32;
    let mut order: Vec<u32> = (0..n).rev().collect();
    order.extend(0..n);
    let mut s = 12345u64;
    for _ in 0..n {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        order.push((s >> 33) as u32 % n);
    }
    order.extend([5, 5, 6, 4, 4, n - 1, 0]);
    let mut r = VideoReader::open(path, camera).unwrap();
    let mut buf = vec![0u8; camera.frame_bytes()];
    for &k in &order {
        let k = k.min(n - 1);
        r.read_frame_rgb(index, k, &mut buf).unwrap();
        assert!(
            buf == seq[k as usize],
            "random read of frame {k} differs from sequential decode"
        );
    }
    // Sequential reading continues after the last random read.
    r.read_frame_rgb(index, 2, &mut buf).unwrap();
    assert!(r.next_rgb(&mut buf).unwrap());
    assert!(buf == seq[3]);
    let err = r.read_frame_rgb(index, n, &mut buf).unwrap_err();
    assert!(matches!(err, VideoError::FrameOutOfRange { .. }), "{err}");
}

#[test]
fn random_access_equals_sequential_decode_h264() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mp4");
    let camera = cam(96, 64);
    let frames: Vec<_> = (0..33).map(|t| needle_frame(96, 64, t)).collect();
    let index = write_rgb(&path, &camera, &CodecProfile::h264(), &frames);
    check_random_access(&path, &camera, &index);
}

#[test]
fn random_access_equals_sequential_decode_ffv1_and_depth() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mkv");
    let camera = cam(48, 32);
    let frames: Vec<_> = (0..17).map(|t| noise_frame(48, 32, t)).collect();
    let index = write_rgb(&path, &camera, &CodecProfile::ffv1(), &frames);
    check_random_access(&path, &camera, &index);

    let dpath = dir.path().join("depth.mkv");
    let dcam = depth_cam(32, 32);
    let dframes: Vec<Vec<f32>> = (0..14)
        .map(|t| (0..1024).map(|i| (i * 3 + t * 50) as f32 * 0.37).collect())
        .collect();
    let mut w = VideoWriter::create(&dpath, &dcam, &CodecProfile::depth(), (30, 1)).unwrap();
    for f in &dframes {
        w.push_depth(f).unwrap();
    }
    let dindex = w.finish().unwrap();
    let mut seq = Vec::new();
    let mut r = VideoReader::open(&dpath, &dcam).unwrap();
    let mut buf = vec![0f32; 1024];
    while r.next_depth(&mut buf).unwrap() {
        seq.push(buf.clone());
    }
    assert_eq!(seq.len(), 14);
    for k in [13u32, 0, 7, 7, 8, 2, 12] {
        r.read_frame_depth(&dindex, k, &mut buf).unwrap();
        assert!(buf == seq[k as usize], "depth frame {k}");
    }
}

#[test]
fn random_access_with_fractional_frame_rate() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mp4");
    let camera = cam(64, 64);
    let mut w = VideoWriter::create(
        &path,
        &camera,
        &CodecProfile::h264().with_gop(4),
        (30000, 1001),
    )
    .unwrap();
    let frames: Vec<_> = (0..19).map(|t| needle_frame(64, 64, t)).collect();
    for f in &frames {
        w.push_rgb(f).unwrap();
    }
    assert_eq!(w.settings().time_base, (1001, 30000));
    let index = w.finish().unwrap();
    check_index_shape(&index, 19, 4);
    check_random_access(&path, &camera, &index);
}

#[test]
fn index_keyframes_follow_the_gop() {
    let dir = tempfile::tempdir().unwrap();
    let camera = cam(64, 64);
    let frames: Vec<_> = (0..41).map(|t| needle_frame(64, 64, t)).collect();
    for gop in [1, 4, 10, 25] {
        let path = dir.path().join(format!("gop{gop}.mp4"));
        let index = write_rgb(&path, &camera, &CodecProfile::h264().with_gop(gop), &frames);
        check_index_shape(&index, 41, gop);
    }
    require_av1();
    let path = dir.path().join("av1.mp4");
    let camera = cam(64, 64);
    let index = write_rgb(&path, &camera, &CodecProfile::av1().with_gop(8), &frames);
    check_index_shape(&index, 41, 8);
}

#[test]
fn truncated_files_give_errors() {
    let dir = tempfile::tempdir().unwrap();
    let camera = cam(64, 64);
    let frames: Vec<_> = (0..30).map(|t| noise_frame(64, 64, t)).collect();
    // MP4 keeps its sample table at the end: a cut file does not open.
    let mp4 = dir.path().join("cam.mp4");
    let index = write_rgb(&mp4, &camera, &CodecProfile::h264(), &frames);
    let bytes = std::fs::read(&mp4).unwrap();
    std::fs::write(&mp4, &bytes[..bytes.len() / 2]).unwrap();
    assert!(count_frames(&mp4).is_err());
    assert!(VideoReader::open(&mp4, &camera).is_err());
    assert!(index_file(&mp4).is_err());
    // Matroska streams: a cut file opens, but holds fewer frames, and the missing ones fail.
    let mkv = dir.path().join("cam.mkv");
    let index_mkv = write_rgb(&mkv, &camera, &CodecProfile::ffv1(), &frames);
    let bytes = std::fs::read(&mkv).unwrap();
    let cut = index_mkv[20].byte_offset as usize + 10;
    std::fs::write(&mkv, &bytes[..cut]).unwrap();
    match count_frames(&mkv) {
        Ok(n) => assert!(n < 30, "{n} frames counted in a cut file"),
        Err(e) => assert!(e.to_string().contains("cam.mkv"), "{e}"),
    }
    if let Ok(mut r) = VideoReader::open(&mkv, &camera) {
        let mut buf = vec![0u8; camera.frame_bytes()];
        let err = r.read_frame_rgb(&index_mkv, 29, &mut buf).unwrap_err();
        assert!(err.to_string().contains("cam.mkv"), "{err}");
    }
    let _ = index;
}

#[test]
fn bit_flips_give_errors_or_decode_without_panicking() {
    let dir = tempfile::tempdir().unwrap();
    let camera = cam(64, 64);
    let frames: Vec<_> = (0..20).map(|t| needle_frame(64, 64, t)).collect();
    for profile in [CodecProfile::h264(), CodecProfile::ffv1()] {
        let clean = dir
            .path()
            .join(format!("clean.{}", profile.file_extension()));
        let index = write_rgb(&clean, &camera, &profile, &frames);
        let bytes = std::fs::read(&clean).unwrap();
        // Flips inside packet payloads, in the container header, and near the end.
        let mut spots: Vec<usize> = index
            .iter()
            .map(|e| e.byte_offset as usize + e.size_bytes as usize / 2)
            .collect();
        spots.extend([8, 40, 100, bytes.len() - 20, bytes.len() - 200]);
        for (i, &spot) in spots.iter().enumerate() {
            let mut bad = bytes.clone();
            bad[spot] ^= 0x5A;
            let second = (spot + 3).min(bad.len() - 1);
            bad[second] ^= 0xFF;
            let path = dir
                .path()
                .join(format!("flip{i}.{}", profile.file_extension()));
            std::fs::write(&path, &bad).unwrap();
            let _ = count_frames(&path);
            let _ = index_file(&path);
            let Ok(mut r) = VideoReader::open(&path, &camera) else {
                continue;
            };
            let mut buf = vec![0u8; camera.frame_bytes()];
            let mut n = 0;
            while let Ok(true) = r.next_rgb(&mut buf) {
                n += 1;
                if n > 100 {
                    break;
                }
            }
            for k in [19, 0, 11] {
                let _ = r.read_frame_rgb(&index, k, &mut buf);
            }
        }
    }
}

#[test]
fn wrong_frame_length_and_kind_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mp4");
    let camera = cam(32, 32);
    let mut w = VideoWriter::create(&path, &camera, &CodecProfile::h264(), (30, 1)).unwrap();
    let err = w.push_rgb(&[0u8; 100]).unwrap_err();
    assert!(
        matches!(
            err,
            VideoError::FrameLength {
                expected: 3072,
                got: 100,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("cam.mp4"));
    let err = w.push_depth(&[0f32; 1024]).unwrap_err();
    assert!(matches!(err, VideoError::WrongKind { .. }), "{err}");
    w.push_rgb(&needle_frame(32, 32, 0)).unwrap();
    let index = w.finish().unwrap();
    assert_eq!(index.len(), 1);

    let mut r = VideoReader::open(&path, &camera).unwrap();
    assert!(matches!(
        r.next_rgb(&mut [0u8; 5]).unwrap_err(),
        VideoError::FrameLength { .. }
    ));
    assert!(matches!(
        r.next_depth(&mut [0f32; 1024]).unwrap_err(),
        VideoError::WrongKind { .. }
    ));
    // The file is 32x32; a 64x32 camera or a depth camera does not match it.
    assert!(matches!(
        VideoReader::open(&path, &cam(64, 32)),
        Err(VideoError::Mismatch { .. })
    ));
    assert!(matches!(
        VideoReader::open(&path, &depth_cam(32, 32)),
        Err(VideoError::Mismatch { .. })
    ));
    // A depth camera with an RGB profile (or the reverse) is refused up front.
    let err = VideoWriter::create(
        &dir.path().join("d.mp4"),
        &depth_cam(32, 32),
        &CodecProfile::h264(),
        (30, 1),
    );
    assert!(matches!(err, Err(VideoError::Profile { .. })));
    let err = VideoWriter::create(
        &dir.path().join("c.mkv"),
        &camera,
        &CodecProfile::depth(),
        (30, 1),
    );
    assert!(matches!(err, Err(VideoError::Profile { .. })));
    let err = VideoWriter::create(
        &dir.path().join("e.mp4"),
        &camera,
        &CodecProfile::h264(),
        (0, 1),
    );
    assert!(matches!(err, Err(VideoError::Profile { .. })));
}

#[test]
fn ffprobe_counts_the_frames_pushed() {
    require_av1();
    let dir = tempfile::tempdir().unwrap();
    let camera = cam(64, 64);
    let frames: Vec<_> = (0..27).map(|t| needle_frame(64, 64, t)).collect();
    let profiles = [
        CodecProfile::h264(),
        CodecProfile::ffv1(),
        CodecProfile::av1(),
    ];
    for (i, profile) in profiles.iter().enumerate() {
        let path = dir
            .path()
            .join(format!("v{i}.{}", profile.file_extension()));
        write_rgb(&path, &camera, profile, &frames);
        assert_eq!(ffprobe_frames(&path), 27, "{}", profile.summary());
        assert_eq!(count_frames(&path).unwrap(), 27);
    }
    let dpath = dir.path().join("depth.mkv");
    let dcam = depth_cam(64, 48);
    let mut w = VideoWriter::create(&dpath, &dcam, &CodecProfile::depth(), (30, 1)).unwrap();
    for t in 0..27 {
        w.push_depth(&vec![t as f32 * 10.0; 64 * 48]).unwrap();
    }
    w.finish().unwrap();
    assert_eq!(ffprobe_frames(&dpath), 27);
}

#[test]
fn empty_video_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    for profile in [CodecProfile::ffv1(), CodecProfile::h264()] {
        let path = dir
            .path()
            .join(format!("empty.{}", profile.file_extension()));
        let w = VideoWriter::create(&path, &cam(32, 32), &profile, (30, 1)).unwrap();
        let err = w.finish().unwrap_err();
        assert!(matches!(err, VideoError::NoFrames { .. }), "{err}");
    }
}

#[test]
fn profiles_validate_serialise_and_describe_themselves() {
    for p in [
        CodecProfile::h264(),
        CodecProfile::av1(),
        CodecProfile::ffv1(),
        CodecProfile::depth(),
    ] {
        p.validate().unwrap();
        let json = serde_json::to_string(&p).unwrap();
        let back: CodecProfile = serde_json::from_str(&json).unwrap();
        assert_eq!(back, p);
        assert!(p.summary().starts_with(p.codec.name()));
    }
    assert_eq!(CodecProfile::default(), CodecProfile::h264());
    assert_eq!(CodecProfile::h264().file_extension(), "mp4");
    assert_eq!(CodecProfile::depth().file_extension(), "mkv");
    assert_eq!(
        CodecProfile::for_camera(CameraKind::Depth, VideoCodec::H264),
        CodecProfile::depth()
    );
    assert!(CodecProfile::h264().with_crf(60).validate().is_err());
    assert!(CodecProfile::h264().with_gop(0).validate().is_err());
    assert!(CodecProfile::h264().with_preset("warp").validate().is_err());
    assert!(
        CodecProfile::av1()
            .with_preset("veryfast")
            .validate()
            .is_err()
    );
    assert!(
        CodecProfile {
            bframes: 2,
            ..CodecProfile::h264()
        }
        .validate()
        .is_err()
    );
    assert!(
        CodecProfile {
            pix_fmt: "gbrp".into(),
            ..CodecProfile::ffv1()
        }
        .validate()
        .is_err()
    );
    assert!(CodecProfile::depth_with_step(0.0).validate().is_err());
    CodecProfile::h264().probe().unwrap();
    CodecProfile::ffv1().probe().unwrap();
    let s = CodecProfile::h264()
        .settings(&cam(224, 224), (30, 1))
        .unwrap();
    assert_eq!(
        (s.encoder.as_str(), s.pix_fmt.as_str(), s.gop, s.bframes),
        ("libx264", "yuv420p", 10, 0)
    );
    assert_eq!(s.time_base, (1, 30));
    let json = serde_json::to_string(&s).unwrap();
    assert!(json.contains("keyint=10"), "{json}");
    let missing = ProfileError::EncoderMissing {
        codec: VideoCodec::Av1,
        encoder: "libsvtav1",
        hint: VideoCodec::Av1.missing_hint(),
    };
    let text = missing.to_string();
    assert!(
        text.contains("av1") && text.contains("libsvtav1") && text.contains("hint"),
        "{text}"
    );
}

/// Speed and size on Needle-Master-like content at 224×224. Run with `--ignored`; the report
/// goes to the file named by `HBL_BENCH_OUT` (and to tracing). `HBL_BENCH_VARIANTS=1` adds
/// other settings for comparison.
#[test]
#[ignore = "benchmark; run explicitly"]
fn bench_h264_needle_like() {
    let dir = tempfile::tempdir().unwrap();
    let camera = cam(224, 224);
    let n = 600u32;
    let frames: Vec<_> = (0..n).map(|t| needle_frame(224, 224, t)).collect();
    let variants: Vec<(String, CodecProfile)> = std::env::var("HBL_BENCH_VARIANTS")
        .ok()
        .map(|_| {
            vec![
                ("default".to_string(), CodecProfile::h264()),
                (
                    "tune animation".to_string(),
                    CodecProfile::h264().with_tune(Some("animation")),
                ),
                (
                    "tune zerolatency".to_string(),
                    CodecProfile::h264().with_tune(Some("zerolatency")),
                ),
                ("gop 30".to_string(), CodecProfile::h264().with_gop(30)),
                ("crf 28".to_string(), CodecProfile::h264().with_crf(28)),
                ("ffv1".to_string(), CodecProfile::ffv1()),
                ("av1".to_string(), CodecProfile::av1()),
            ]
        })
        .unwrap_or_else(|| vec![("default".to_string(), CodecProfile::h264())]);
    let mut report = String::new();
    for (name, profile) in variants {
        if !profile.codec.is_available() {
            continue;
        }
        let path = dir
            .path()
            .join(format!("bench.{}", profile.file_extension()));
        let t0 = Instant::now();
        let index = write_rgb(&path, &camera, &profile, &frames);
        let enc = t0.elapsed().as_secs_f64();
        let bytes = std::fs::metadata(&path).unwrap().len();
        let t1 = Instant::now();
        let mut r = VideoReader::open(&path, &camera).unwrap();
        let mut buf = vec![0u8; camera.frame_bytes()];
        let mut got = 0;
        let mut worst = f64::INFINITY;
        while r.next_rgb(&mut buf).unwrap() {
            got += 1;
            if got % 50 == 0 {
                worst = worst.min(psnr(&buf, &frames[got - 1]));
            }
        }
        let dec = t1.elapsed().as_secs_f64();
        assert_eq!(got, n as usize);
        let t2 = Instant::now();
        let mut s = 7u64;
        for _ in 0..200 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            r.read_frame_rgb(&index, (s >> 33) as u32 % n, &mut buf)
                .unwrap();
        }
        let rnd = t2.elapsed().as_secs_f64();
        let payload: u64 = index.iter().map(|e| u64::from(e.size_bytes)).sum();
        let key: Vec<u32> = index
            .iter()
            .filter(|e| e.keyframe)
            .map(|e| e.size_bytes)
            .collect();
        let line = format!(
            "{name:>18}: encode {:7.0} fps, decode {:7.0} fps, random {:6.0} reads/s, {:6.0} B/frame file ({:.0} payload, keyframe avg {:.0}), worst sampled PSNR {worst:.1} dB",
            f64::from(n) / enc,
            f64::from(n) / dec,
            200.0 / rnd,
            bytes as f64 / f64::from(n),
            payload as f64 / f64::from(n),
            key.iter().map(|&k| f64::from(k)).sum::<f64>() / key.len().max(1) as f64,
        );
        tracing::info!("{line}");
        report.push_str(&line);
        report.push('\n');
    }
    if let Ok(out) = std::env::var("HBL_BENCH_OUT") {
        std::fs::write(out, report).unwrap();
    }
}
