//! A minimal protobuf encoder for the two message types MCAP export writes,
//! `foxglove.CompressedVideo` (RGB cameras) and `foxglove.RawImage` (depth cameras), and the
//! `FileDescriptorSet`s that describe them (the MCAP schema data of a `protobuf` channel).
//! Hand-written: a handful of fields do not justify a code generator.

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(out: &mut Vec<u8>, field: u32, wire: u8) {
    varint(out, (u64::from(field) << 3) | u64::from(wire));
}

fn bytes_field(out: &mut Vec<u8>, field: u32, data: &[u8]) {
    key(out, field, 2);
    varint(out, data.len() as u64);
    out.extend_from_slice(data);
}

fn varint_field(out: &mut Vec<u8>, field: u32, v: u64) {
    key(out, field, 0);
    varint(out, v);
}

fn fixed32_field(out: &mut Vec<u8>, field: u32, v: u32) {
    key(out, field, 5);
    out.extend_from_slice(&v.to_le_bytes());
}

/// `google.protobuf.Timestamp { seconds, nanos }` of integer nanoseconds.
fn timestamp(timestamp_ns: u64) -> Vec<u8> {
    let mut ts = Vec::with_capacity(12);
    let (secs, nanos) = (timestamp_ns / 1_000_000_000, timestamp_ns % 1_000_000_000);
    if secs != 0 {
        varint_field(&mut ts, 1, secs);
    }
    if nanos != 0 {
        varint_field(&mut ts, 2, nanos);
    }
    ts
}

/// Encodes `foxglove.CompressedVideo { timestamp, frame_id, data, format }`.
pub fn compressed_video(timestamp_ns: u64, frame_id: &str, data: &[u8], format: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + 32);
    bytes_field(&mut out, 1, &timestamp(timestamp_ns));
    bytes_field(&mut out, 2, frame_id.as_bytes());
    bytes_field(&mut out, 3, data);
    bytes_field(&mut out, 4, format.as_bytes());
    out
}

/// The fields of `foxglove.RawImage` after its timestamp: image size, pixel encoding
/// (`16UC1`, `mono8`, ...), row length in bytes and the pixels.
#[derive(Debug, Clone, Copy)]
pub struct RawImage<'a> {
    pub frame_id: &'a str,
    pub width: u32,
    pub height: u32,
    pub encoding: &'a str,
    pub step: u32,
    pub data: &'a [u8],
}

/// Encodes `foxglove.RawImage { timestamp = 1, frame_id = 7, width = 2, height = 3,
/// encoding = 4, step = 5, data = 6 }` (width, height and step are `fixed32`).
pub fn raw_image(timestamp_ns: u64, image: &RawImage<'_>) -> Vec<u8> {
    let mut out = Vec::with_capacity(image.data.len() + 48);
    bytes_field(&mut out, 1, &timestamp(timestamp_ns));
    fixed32_field(&mut out, 2, image.width);
    fixed32_field(&mut out, 3, image.height);
    bytes_field(&mut out, 4, image.encoding.as_bytes());
    fixed32_field(&mut out, 5, image.step);
    bytes_field(&mut out, 6, image.data);
    bytes_field(&mut out, 7, image.frame_id.as_bytes());
    out
}

/// `FieldDescriptorProto` type numbers.
const TYPE_INT64: u64 = 3;
const TYPE_INT32: u64 = 5;
const TYPE_FIXED32: u64 = 7;
const TYPE_STRING: u64 = 9;
const TYPE_MESSAGE: u64 = 11;
const TYPE_BYTES: u64 = 12;
const LABEL_OPTIONAL: u64 = 1;

fn field_descriptor(
    name: &str,
    number: u64,
    kind: u64,
    type_name: Option<&str>,
    json_name: &str,
) -> Vec<u8> {
    let mut f = Vec::new();
    bytes_field(&mut f, 1, name.as_bytes());
    varint_field(&mut f, 3, number);
    varint_field(&mut f, 4, LABEL_OPTIONAL);
    varint_field(&mut f, 5, kind);
    if let Some(t) = type_name {
        bytes_field(&mut f, 6, t.as_bytes());
    }
    bytes_field(&mut f, 10, json_name.as_bytes());
    f
}

fn message_descriptor(name: &str, fields: &[Vec<u8>]) -> Vec<u8> {
    let mut m = Vec::new();
    bytes_field(&mut m, 1, name.as_bytes());
    for f in fields {
        bytes_field(&mut m, 2, f);
    }
    m
}

fn file_descriptor(name: &str, package: &str, deps: &[&str], message: &[u8]) -> Vec<u8> {
    let mut f = Vec::new();
    bytes_field(&mut f, 1, name.as_bytes());
    bytes_field(&mut f, 2, package.as_bytes());
    for d in deps {
        bytes_field(&mut f, 3, d.as_bytes());
    }
    bytes_field(&mut f, 4, message);
    bytes_field(&mut f, 12, b"proto3");
    f
}

fn timestamp_descriptor() -> Vec<u8> {
    message_descriptor(
        "Timestamp",
        &[
            field_descriptor("seconds", 1, TYPE_INT64, None, "seconds"),
            field_descriptor("nanos", 2, TYPE_INT32, None, "nanos"),
        ],
    )
}

/// A `FileDescriptorSet` of `google.protobuf.Timestamp` and one `foxglove` message that uses it.
fn descriptor_set(file: &str, message: &[u8]) -> Vec<u8> {
    let mut set = Vec::new();
    bytes_field(
        &mut set,
        1,
        &file_descriptor(
            "google/protobuf/timestamp.proto",
            "google.protobuf",
            &[],
            &timestamp_descriptor(),
        ),
    );
    bytes_field(
        &mut set,
        1,
        &file_descriptor(
            file,
            "foxglove",
            &["google/protobuf/timestamp.proto"],
            message,
        ),
    );
    set
}

/// The serialized `FileDescriptorSet` of `foxglove.RawImage` and its dependency
/// `google.protobuf.Timestamp`, dependencies first.
pub fn raw_image_descriptor_set() -> Vec<u8> {
    let image = message_descriptor(
        "RawImage",
        &[
            field_descriptor(
                "timestamp",
                1,
                TYPE_MESSAGE,
                Some(".google.protobuf.Timestamp"),
                "timestamp",
            ),
            field_descriptor("frame_id", 7, TYPE_STRING, None, "frameId"),
            field_descriptor("width", 2, TYPE_FIXED32, None, "width"),
            field_descriptor("height", 3, TYPE_FIXED32, None, "height"),
            field_descriptor("encoding", 4, TYPE_STRING, None, "encoding"),
            field_descriptor("step", 5, TYPE_FIXED32, None, "step"),
            field_descriptor("data", 6, TYPE_BYTES, None, "data"),
        ],
    );
    descriptor_set("foxglove/RawImage.proto", &image)
}

/// The serialized `FileDescriptorSet` of `foxglove.CompressedVideo` and its dependency
/// `google.protobuf.Timestamp`, dependencies first.
pub fn compressed_video_descriptor_set() -> Vec<u8> {
    let video = message_descriptor(
        "CompressedVideo",
        &[
            field_descriptor(
                "timestamp",
                1,
                TYPE_MESSAGE,
                Some(".google.protobuf.Timestamp"),
                "timestamp",
            ),
            field_descriptor("frame_id", 2, TYPE_STRING, None, "frameId"),
            field_descriptor("data", 3, TYPE_BYTES, None, "data"),
            field_descriptor("format", 4, TYPE_STRING, None, "format"),
        ],
    );
    descriptor_set("foxglove/CompressedVideo.proto", &video)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_encode_little_endian_base_128() {
        let mut v = Vec::new();
        varint(&mut v, 300);
        assert_eq!(v, vec![0xac, 0x02]);
    }

    #[test]
    fn compressed_video_has_the_four_fields() {
        let m = compressed_video(1_500_000_000, "rgb", &[1, 2, 3], "h264");
        // timestamp {seconds: 1, nanos: 500000000}
        assert_eq!(&m[..2], &[0x0a, 8]);
        assert!(m.ends_with(&[0x22, 4, b'h', b'2', b'6', b'4']));
    }

    #[test]
    fn raw_image_fixed32_fields_are_little_endian() {
        let m = raw_image(
            7,
            &RawImage {
                frame_id: "d",
                width: 2,
                height: 1,
                encoding: "16UC1",
                step: 4,
                data: &[1, 0, 2, 0],
            },
        );
        // timestamp {nanos: 7}, width (field 2, wire 5) = 2.
        assert_eq!(&m[..9], &[0x0a, 2, 0x10, 7, 0x15, 2, 0, 0, 0]);
        assert!(m.ends_with(&[0x3a, 1, b'd']));
    }
}
