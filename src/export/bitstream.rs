//! Compressed-video bitstream plumbing without re-encoding: finding the codec configuration
//! box (`avcC`, `av1C`) of an MP4 file, and turning MP4 samples (length-prefixed H.264 NAL
//! units, AV1 low-overhead OBUs) into the self-contained frames Foxglove's `CompressedVideo`
//! wants — H.264 in Annex B with SPS/PPS before every keyframe, AV1 as whole temporal units
//! (a temporal delimiter first, the sequence header on every keyframe).

use std::path::Path;

use super::{ExportError, Result};

/// The decoder configuration of an MP4 video track.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CodecConfig {
    /// H.264: NAL length size (1, 2 or 4 bytes) and the parameter sets, SPS then PPS.
    Avc {
        length_size: usize,
        parameter_sets: Vec<Vec<u8>>,
    },
    /// AV1: the configuration OBUs (usually one sequence header).
    Av1 { config_obus: Vec<u8> },
}

/// Finds the first box named `fourcc` anywhere in `bytes` (walking the box tree of the MP4
/// containers that can hold a sample description) and returns its payload.
pub fn find_box<'a>(bytes: &'a [u8], fourcc: &[u8; 4]) -> Option<&'a [u8]> {
    walk_boxes(bytes, fourcc, 0)
}

fn walk_boxes<'a>(bytes: &'a [u8], fourcc: &[u8; 4], depth: u32) -> Option<&'a [u8]> {
    const CONTAINERS: [&[u8; 4]; 7] = [
        b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts", b"dinf",
    ];
    if depth > 12 {
        return None;
    }
    let mut pos = 0usize;
    while pos + 8 <= bytes.len() {
        let size32 =
            u32::from_be_bytes([bytes[pos], bytes[pos + 1], bytes[pos + 2], bytes[pos + 3]]) as u64;
        let kind: [u8; 4] = [
            bytes[pos + 4],
            bytes[pos + 5],
            bytes[pos + 6],
            bytes[pos + 7],
        ];
        let (header, size) = match size32 {
            0 => (8usize, (bytes.len() - pos) as u64),
            1 => {
                if pos + 16 > bytes.len() {
                    return None;
                }
                let mut b = [0u8; 8];
                b.copy_from_slice(&bytes[pos + 8..pos + 16]);
                (16, u64::from_be_bytes(b))
            }
            s => (8, s),
        };
        let end = pos.checked_add(usize::try_from(size).ok()?)?;
        if size < header as u64 || end > bytes.len() {
            return None;
        }
        let payload = &bytes[pos + header..end];
        if &kind == fourcc {
            return Some(payload);
        }
        if CONTAINERS.contains(&&kind) {
            if let Some(found) = walk_boxes(payload, fourcc, depth + 1) {
                return Some(found);
            }
        } else if &kind == b"stsd" && payload.len() >= 8 {
            // Full box header (4) + entry count (4), then sample entries.
            if let Some(found) = walk_boxes(&payload[8..], fourcc, depth + 1) {
                return Some(found);
            }
        } else if (&kind == b"avc1" || &kind == b"av01") && payload.len() >= 78 {
            // A visual sample entry: 78 bytes of fixed fields, then child boxes.
            if let Some(found) = walk_boxes(&payload[78..], fourcc, depth + 1) {
                return Some(found);
            }
        }
        pos = end;
    }
    None
}

/// Reads the codec configuration of an MP4 file (H.264 `avcC` or AV1 `av1C`).
pub fn codec_config(path: &Path, bytes: &[u8]) -> Result<CodecConfig> {
    if let Some(avcc) = find_box(bytes, b"avcC") {
        return parse_avcc(avcc).ok_or_else(|| {
            ExportError::bad(path, "malformed avcC box (H.264 decoder configuration)")
        });
    }
    if let Some(av1c) = find_box(bytes, b"av1C") {
        if av1c.len() < 4 || av1c[0] & 0x7f != 1 {
            return Err(ExportError::bad(
                path,
                "malformed av1C box (AV1 decoder configuration)",
            ));
        }
        return Ok(CodecConfig::Av1 {
            config_obus: av1c[4..].to_vec(),
        });
    }
    Err(ExportError::bad(
        path,
        "no avcC or av1C box: the video is neither H.264 nor AV1 in MP4",
    ))
}

fn parse_avcc(b: &[u8]) -> Option<CodecConfig> {
    if b.len() < 7 || b[0] != 1 {
        return None;
    }
    let length_size = usize::from(b[4] & 0x03) + 1;
    if length_size == 3 {
        return None;
    }
    let mut pos = 5;
    let mut sets = Vec::new();
    let n_sps = usize::from(b[pos] & 0x1f);
    pos += 1;
    for _ in 0..n_sps {
        let len = usize::from(u16::from_be_bytes([*b.get(pos)?, *b.get(pos + 1)?]));
        pos += 2;
        sets.push(b.get(pos..pos + len)?.to_vec());
        pos += len;
    }
    let n_pps = usize::from(*b.get(pos)?);
    pos += 1;
    for _ in 0..n_pps {
        let len = usize::from(u16::from_be_bytes([*b.get(pos)?, *b.get(pos + 1)?]));
        pos += 2;
        sets.push(b.get(pos..pos + len)?.to_vec());
        pos += len;
    }
    if sets.is_empty() {
        return None;
    }
    Some(CodecConfig::Avc {
        length_size,
        parameter_sets: sets,
    })
}

const START_CODE: [u8; 4] = [0, 0, 0, 1];

/// Converts one MP4 sample to a self-contained frame: Annex B H.264 (parameter sets prepended
/// to keyframes that lack them) or AV1 OBUs (sequence header prepended to keyframes that lack
/// one). `frame` names the frame in errors.
pub fn to_foxglove_frame(
    path: &Path,
    config: &CodecConfig,
    sample: &[u8],
    keyframe: bool,
    frame: u32,
) -> Result<Vec<u8>> {
    match config {
        CodecConfig::Avc {
            length_size,
            parameter_sets,
        } => {
            let mut nals: Vec<&[u8]> = Vec::new();
            let mut pos = 0usize;
            while pos < sample.len() {
                if pos + length_size > sample.len() {
                    return Err(ExportError::bad(
                        path,
                        format!("frame {frame}: truncated NAL length"),
                    ));
                }
                let mut len = 0usize;
                for &b in &sample[pos..pos + length_size] {
                    len = (len << 8) | usize::from(b);
                }
                pos += length_size;
                let end = pos
                    .checked_add(len)
                    .filter(|&e| e <= sample.len())
                    .ok_or_else(|| {
                        ExportError::bad(
                            path,
                            format!("frame {frame}: NAL of {len} bytes runs past the sample"),
                        )
                    })?;
                if len > 0 {
                    nals.push(&sample[pos..end]);
                }
                pos = end;
            }
            let has_sps = nals.iter().any(|n| n[0] & 0x1f == 7);
            let mut out = Vec::with_capacity(sample.len() + 64);
            let mut wrote_sets = false;
            for nal in nals {
                let kind = nal[0] & 0x1f;
                // Parameter sets open the access unit (after an access unit delimiter, if any).
                if keyframe && !has_sps && !wrote_sets && kind != 9 {
                    for set in parameter_sets {
                        out.extend_from_slice(&START_CODE);
                        out.extend_from_slice(set);
                    }
                    wrote_sets = true;
                }
                out.extend_from_slice(&START_CODE);
                out.extend_from_slice(nal);
            }
            Ok(out)
        }
        CodecConfig::Av1 { config_obus } => {
            // A temporal unit opens with a temporal delimiter (AV1 §7.5); MP4 samples drop it
            // (AV1-ISOBMFF §2.4), so it is put back: each message is then a whole temporal
            // unit in the low-overhead format, and the channel's messages concatenated form
            // a valid `.obu` stream.
            let td = av1_leading_temporal_delimiter(sample);
            let mut out = Vec::with_capacity(sample.len() + config_obus.len() + 2);
            if td == 0 {
                out.extend_from_slice(&AV1_TEMPORAL_DELIMITER);
            } else {
                out.extend_from_slice(&sample[..td]);
            }
            if keyframe && !config_obus.is_empty() && !av1_has_sequence_header(sample) {
                out.extend_from_slice(config_obus);
            }
            out.extend_from_slice(&sample[td..]);
            Ok(out)
        }
    }
}

/// A temporal delimiter OBU: type 2, `obu_has_size_field`, size 0.
const AV1_TEMPORAL_DELIMITER: [u8; 2] = [0x12, 0x00];

/// (OBU type, total OBU length) of the OBU at the start of `b`, for OBUs with a size field.
fn av1_obu(b: &[u8]) -> Option<(u8, usize)> {
    let header = *b.first()?;
    let kind = (header >> 3) & 0x0f;
    let has_ext = header & 0x04 != 0;
    let has_size = header & 0x02 != 0;
    let mut pos = 1 + usize::from(has_ext);
    if !has_size {
        return Some((kind, b.len()));
    }
    let mut size = 0usize;
    for i in 0..8 {
        let byte = *b.get(pos)?;
        pos += 1;
        size |= usize::from(byte & 0x7f) << (7 * i);
        if byte & 0x80 == 0 {
            break;
        }
    }
    Some((kind, pos.checked_add(size)?))
}

fn av1_has_sequence_header(sample: &[u8]) -> bool {
    let mut pos = 0;
    while pos < sample.len() {
        match av1_obu(&sample[pos..]) {
            Some((1, _)) => return true,
            Some((_, len)) if len > 0 => pos += len,
            _ => return false,
        }
    }
    false
}

fn av1_leading_temporal_delimiter(sample: &[u8]) -> usize {
    match av1_obu(sample) {
        Some((2, len)) if len <= sample.len() => len,
        _ => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn avcc_samples_become_annex_b_with_parameter_sets_on_keyframes() {
        let config = CodecConfig::Avc {
            length_size: 4,
            parameter_sets: vec![vec![0x67, 1, 2], vec![0x68, 3]],
        };
        let sample = [0, 0, 0, 2, 0x06, 9, 0, 0, 0, 3, 0x65, 7, 8];
        let key = to_foxglove_frame(Path::new("x"), &config, &sample, true, 0).unwrap();
        assert_eq!(
            key,
            vec![
                0, 0, 0, 1, 0x67, 1, 2, 0, 0, 0, 1, 0x68, 3, 0, 0, 0, 1, 0x06, 9, 0, 0, 0, 1, 0x65,
                7, 8
            ]
        );
        let delta =
            to_foxglove_frame(Path::new("x"), &config, &[0, 0, 0, 2, 0x41, 5], false, 1).unwrap();
        assert_eq!(delta, vec![0, 0, 0, 1, 0x41, 5]);
        assert!(to_foxglove_frame(Path::new("x"), &config, &[0, 0, 0, 9, 0x41], false, 1).is_err());
    }

    #[test]
    fn av1_samples_get_a_temporal_delimiter_and_keyframes_the_sequence_header() {
        let seq = vec![0x0a, 1, 0xaa];
        let config = CodecConfig::Av1 {
            config_obus: seq.clone(),
        };
        let frame_obu = [0x32, 2, 7, 8];
        let key = to_foxglove_frame(Path::new("x"), &config, &frame_obu, true, 0).unwrap();
        assert_eq!(key, vec![0x12, 0, 0x0a, 1, 0xaa, 0x32, 2, 7, 8]);
        let delta = to_foxglove_frame(Path::new("x"), &config, &frame_obu, false, 1).unwrap();
        assert_eq!(delta, vec![0x12, 0, 0x32, 2, 7, 8]);
        // A sample that already has both keeps them where they are.
        let full = [0x12, 0, 0x0a, 1, 0xbb, 0x32, 2, 7, 8];
        assert_eq!(
            to_foxglove_frame(Path::new("x"), &config, &full, true, 2).unwrap(),
            full.to_vec()
        );
    }

    #[test]
    fn avcc_box_parses() {
        let b = [1, 0x64, 0, 0x1e, 0xff, 0xe1, 0, 2, 0x67, 1, 1, 0, 1, 0x68];
        assert_eq!(
            parse_avcc(&b),
            Some(CodecConfig::Avc {
                length_size: 4,
                parameter_sets: vec![vec![0x67, 1], vec![0x68]]
            })
        );
    }
}
