//! The protobuf messages of a bag (Foxglove's `RawImage` and `PoseInFrame`)
//! and the `FileDescriptorSet`s that describe them.
//!
//! The structs are prost derives with the field numbers and wire types of
//! Foxglove's published `.proto` files (foxglove-sdk `schemas/proto/foxglove/`,
//! checked against them; the newer optional `uuid`/`lineage` fields 100-101
//! are left out, which protobuf allows):
//!
//! ```text
//! RawImage    { Timestamp timestamp = 1; string frame_id = 7; fixed32 width = 2;
//!               fixed32 height = 3; string encoding = 4; fixed32 step = 5; bytes data = 6; }
//! PoseInFrame { Timestamp timestamp = 1; string frame_id = 2; Pose pose = 3; }
//! Pose        { Vector3 position = 1; Quaternion orientation = 2; }
//! Vector3     { double x = 1; double y = 2; double z = 3; }
//! Quaternion  { double x = 1; double y = 2; double z = 3; double w = 4; }
//! google.protobuf.Timestamp { int64 seconds = 1; int32 nanos = 2; }
//! ```
//!
//! The descriptors are built from one table ([`MessageSpec`]s) that also
//! checks a bag's schemas on reading, so writer, reader and schema cannot
//! drift apart. Each channel's schema data is a `FileDescriptorSet` holding the
//! message's file and every file it imports (with `google/protobuf/timestamp.proto`),
//! which is what Foxglove Studio and `mcap-protobuf-support` build their
//! descriptor pool from.

use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

pub use prost_types::Timestamp;

/// Schema name (fully qualified protobuf message name) of the image channels.
pub const RAW_IMAGE_SCHEMA: &str = "foxglove.RawImage";
/// Schema name of the ground-truth channel.
pub const POSE_IN_FRAME_SCHEMA: &str = "foxglove.PoseInFrame";

/// `foxglove.RawImage`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct RawImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "7")]
    pub frame_id: String,
    #[prost(fixed32, tag = "2")]
    pub width: u32,
    #[prost(fixed32, tag = "3")]
    pub height: u32,
    #[prost(string, tag = "4")]
    pub encoding: String,
    #[prost(fixed32, tag = "5")]
    pub step: u32,
    #[prost(bytes = "vec", tag = "6")]
    pub data: Vec<u8>,
}

/// `foxglove.Vector3`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Vector3 {
    #[prost(double, tag = "1")]
    pub x: f64,
    #[prost(double, tag = "2")]
    pub y: f64,
    #[prost(double, tag = "3")]
    pub z: f64,
}

/// `foxglove.Quaternion` (note the field order x, y, z, w).
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Quaternion {
    #[prost(double, tag = "1")]
    pub x: f64,
    #[prost(double, tag = "2")]
    pub y: f64,
    #[prost(double, tag = "3")]
    pub z: f64,
    #[prost(double, tag = "4")]
    pub w: f64,
}

/// `foxglove.Pose`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Pose {
    #[prost(message, optional, tag = "1")]
    pub position: Option<Vector3>,
    #[prost(message, optional, tag = "2")]
    pub orientation: Option<Quaternion>,
}

/// `foxglove.PoseInFrame`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct PoseInFrame {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "2")]
    pub frame_id: String,
    #[prost(message, optional, tag = "3")]
    pub pose: Option<Pose>,
}

/// Nanoseconds to a protobuf timestamp (`u64` ns always fits: < 2^64 / 1e9 s).
pub fn timestamp_from_ns(ns: u64) -> Timestamp {
    Timestamp {
        seconds: (ns / 1_000_000_000) as i64,
        nanos: (ns % 1_000_000_000) as i32,
    }
}

/// A protobuf timestamp to nanoseconds; `None` if negative, denormal
/// (`nanos` outside `0..1e9`) or beyond `u64`.
pub fn timestamp_to_ns(t: &Timestamp) -> Option<u64> {
    if t.seconds < 0 || !(0..1_000_000_000).contains(&t.nanos) {
        return None;
    }
    (t.seconds as u64)
        .checked_mul(1_000_000_000)?
        .checked_add(t.nanos as u64)
}

/// One field of a message: name, number, type, and for message fields the
/// fully qualified type name (with the leading dot, as descriptors write it).
struct FieldSpec {
    name: &'static str,
    number: i32,
    ty: Type,
    type_name: Option<&'static str>,
}

/// One message and the `.proto` file that declares it.
struct MessageSpec {
    file: &'static str,
    package: &'static str,
    name: &'static str,
    /// Files this one imports.
    deps: &'static [&'static str],
    fields: &'static [FieldSpec],
}

const fn f(name: &'static str, number: i32, ty: Type) -> FieldSpec {
    FieldSpec {
        name,
        number,
        ty,
        type_name: None,
    }
}

const fn m(name: &'static str, number: i32, type_name: &'static str) -> FieldSpec {
    FieldSpec {
        name,
        number,
        ty: Type::Message,
        type_name: Some(type_name),
    }
}

const TIMESTAMP_FILE: &str = "google/protobuf/timestamp.proto";

const TIMESTAMP: MessageSpec = MessageSpec {
    file: TIMESTAMP_FILE,
    package: "google.protobuf",
    name: "Timestamp",
    deps: &[],
    fields: &[f("seconds", 1, Type::Int64), f("nanos", 2, Type::Int32)],
};

const VECTOR3: MessageSpec = MessageSpec {
    file: "foxglove/Vector3.proto",
    package: "foxglove",
    name: "Vector3",
    deps: &[],
    fields: &[
        f("x", 1, Type::Double),
        f("y", 2, Type::Double),
        f("z", 3, Type::Double),
    ],
};

const QUATERNION: MessageSpec = MessageSpec {
    file: "foxglove/Quaternion.proto",
    package: "foxglove",
    name: "Quaternion",
    deps: &[],
    fields: &[
        f("x", 1, Type::Double),
        f("y", 2, Type::Double),
        f("z", 3, Type::Double),
        f("w", 4, Type::Double),
    ],
};

const POSE: MessageSpec = MessageSpec {
    file: "foxglove/Pose.proto",
    package: "foxglove",
    name: "Pose",
    deps: &["foxglove/Quaternion.proto", "foxglove/Vector3.proto"],
    fields: &[
        m("position", 1, ".foxglove.Vector3"),
        m("orientation", 2, ".foxglove.Quaternion"),
    ],
};

const POSE_IN_FRAME: MessageSpec = MessageSpec {
    file: "foxglove/PoseInFrame.proto",
    package: "foxglove",
    name: "PoseInFrame",
    deps: &["foxglove/Pose.proto", TIMESTAMP_FILE],
    fields: &[
        m("timestamp", 1, ".google.protobuf.Timestamp"),
        f("frame_id", 2, Type::String),
        m("pose", 3, ".foxglove.Pose"),
    ],
};

const RAW_IMAGE: MessageSpec = MessageSpec {
    file: "foxglove/RawImage.proto",
    package: "foxglove",
    name: "RawImage",
    deps: &[TIMESTAMP_FILE],
    fields: &[
        m("timestamp", 1, ".google.protobuf.Timestamp"),
        f("frame_id", 7, Type::String),
        f("width", 2, Type::Fixed32),
        f("height", 3, Type::Fixed32),
        f("encoding", 4, Type::String),
        f("step", 5, Type::Fixed32),
        f("data", 6, Type::Bytes),
    ],
};

/// The files of each schema, dependencies first.
const RAW_IMAGE_FILES: &[&MessageSpec] = &[&TIMESTAMP, &RAW_IMAGE];
const POSE_IN_FRAME_FILES: &[&MessageSpec] =
    &[&TIMESTAMP, &VECTOR3, &QUATERNION, &POSE, &POSE_IN_FRAME];

/// `frame_id` -> `frameId`, as protoc fills `json_name`.
fn json_name(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    let mut upper = false;
    for c in name.chars() {
        if c == '_' {
            upper = true;
        } else if upper {
            out.extend(c.to_uppercase());
            upper = false;
        } else {
            out.push(c);
        }
    }
    out
}

fn file_descriptor(spec: &MessageSpec) -> FileDescriptorProto {
    let fields = spec
        .fields
        .iter()
        .map(|fs| FieldDescriptorProto {
            name: Some(fs.name.to_string()),
            number: Some(fs.number),
            label: Some(Label::Optional as i32),
            r#type: Some(fs.ty as i32),
            type_name: fs.type_name.map(str::to_string),
            json_name: Some(json_name(fs.name)),
            ..Default::default()
        })
        .collect();
    FileDescriptorProto {
        name: Some(spec.file.to_string()),
        package: Some(spec.package.to_string()),
        dependency: spec.deps.iter().map(|d| d.to_string()).collect(),
        message_type: vec![DescriptorProto {
            name: Some(spec.name.to_string()),
            field: fields,
            ..Default::default()
        }],
        syntax: Some("proto3".to_string()),
        ..Default::default()
    }
}

fn descriptor_set(files: &[&MessageSpec]) -> Vec<u8> {
    FileDescriptorSet {
        file: files.iter().map(|s| file_descriptor(s)).collect(),
    }
    .encode_to_vec()
}

/// Serialized `FileDescriptorSet` of `foxglove.RawImage` (schema data of `/cam{i}/image`).
pub fn raw_image_descriptor_set() -> Vec<u8> {
    descriptor_set(RAW_IMAGE_FILES)
}

/// Serialized `FileDescriptorSet` of `foxglove.PoseInFrame` (schema data of `/rig/ground_truth`).
pub fn pose_in_frame_descriptor_set() -> Vec<u8> {
    descriptor_set(POSE_IN_FRAME_FILES)
}

/// Checks that a schema's `FileDescriptorSet` declares `schema_name` (one of
/// [`RAW_IMAGE_SCHEMA`], [`POSE_IN_FRAME_SCHEMA`]) and every message it uses
/// with the field numbers and types this module encodes. Extra fields are
/// allowed (protobuf skips unknown fields). Returns a description of the first
/// mismatch.
pub fn check_schema(schema_name: &str, data: &[u8]) -> Result<(), String> {
    let files = match schema_name {
        RAW_IMAGE_SCHEMA => RAW_IMAGE_FILES,
        POSE_IN_FRAME_SCHEMA => POSE_IN_FRAME_FILES,
        other => return Err(format!("unknown schema `{other}`")),
    };
    let set = FileDescriptorSet::decode(data)
        .map_err(|e| format!("schema data is not a protobuf FileDescriptorSet: {e}"))?;
    for spec in files {
        let full = format!("{}.{}", spec.package, spec.name);
        let message = set
            .file
            .iter()
            .filter(|file| file.package() == spec.package)
            .flat_map(|file| file.message_type.iter())
            .find(|msg| msg.name() == spec.name)
            .ok_or_else(|| format!("schema does not declare message `{full}`"))?;
        for fs in spec.fields {
            let field = message
                .field
                .iter()
                .find(|fd| fd.name() == fs.name)
                .ok_or_else(|| format!("`{full}` has no field `{}`", fs.name))?;
            if field.number() != fs.number {
                return Err(format!(
                    "`{full}.{}` is field {}, expected {}",
                    fs.name,
                    field.number(),
                    fs.number
                ));
            }
            if field.r#type() != fs.ty {
                return Err(format!(
                    "`{full}.{}` has type {:?}, expected {:?}",
                    fs.name,
                    field.r#type(),
                    fs.ty
                ));
            }
            if let Some(type_name) = fs.type_name {
                if field.type_name() != type_name {
                    return Err(format!(
                        "`{full}.{}` has type `{}`, expected `{type_name}`",
                        fs.name,
                        field.type_name()
                    ));
                }
            }
            if field.label() == Label::Repeated {
                return Err(format!("`{full}.{}` is repeated", fs.name));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptor_sets_pass_their_own_check() {
        assert_eq!(
            check_schema(RAW_IMAGE_SCHEMA, &raw_image_descriptor_set()),
            Ok(())
        );
        assert_eq!(
            check_schema(POSE_IN_FRAME_SCHEMA, &pose_in_frame_descriptor_set()),
            Ok(())
        );
        // The image schema does not declare the pose messages.
        let e = check_schema(POSE_IN_FRAME_SCHEMA, &raw_image_descriptor_set()).unwrap_err();
        assert!(e.contains("foxglove."), "{e}");
        assert!(check_schema(RAW_IMAGE_SCHEMA, b"\xff\xff garbage").is_err());
        assert!(check_schema("foxglove.CompressedImage", &raw_image_descriptor_set()).is_err());
    }

    #[test]
    fn check_catches_a_wrong_field_number_and_type() {
        let mut set = FileDescriptorSet::decode(raw_image_descriptor_set().as_slice()).unwrap();
        let raw = &mut set.file[1].message_type[0];
        let step = raw.field.iter_mut().find(|f| f.name() == "step").unwrap();
        step.number = Some(9);
        let e = check_schema(RAW_IMAGE_SCHEMA, &set.encode_to_vec()).unwrap_err();
        assert!(e.contains("step") && e.contains("expected 5"), "{e}");

        let mut set = FileDescriptorSet::decode(raw_image_descriptor_set().as_slice()).unwrap();
        let raw = &mut set.file[1].message_type[0];
        let width = raw.field.iter_mut().find(|f| f.name() == "width").unwrap();
        width.r#type = Some(Type::Uint32 as i32);
        let e = check_schema(RAW_IMAGE_SCHEMA, &set.encode_to_vec()).unwrap_err();
        assert!(e.contains("width") && e.contains("Fixed32"), "{e}");
    }

    #[test]
    fn descriptor_files_have_names_imports_and_json_names() {
        let set = FileDescriptorSet::decode(pose_in_frame_descriptor_set().as_slice()).unwrap();
        let names: Vec<&str> = set.file.iter().map(|f| f.name()).collect();
        assert_eq!(
            names,
            [
                "google/protobuf/timestamp.proto",
                "foxglove/Vector3.proto",
                "foxglove/Quaternion.proto",
                "foxglove/Pose.proto",
                "foxglove/PoseInFrame.proto"
            ]
        );
        // Every import is in the set, before its importer.
        for (i, file) in set.file.iter().enumerate() {
            for dep in &file.dependency {
                let j = set.file.iter().position(|f| f.name() == dep).unwrap();
                assert!(j < i, "{dep} after {}", file.name());
            }
            assert_eq!(file.syntax(), "proto3");
        }
        assert_eq!(json_name("frame_id"), "frameId");
        assert_eq!(json_name("x"), "x");
    }

    /// The wire bytes, written out by hand from the field numbers and wire
    /// types (tag = number << 3 | wire type; 5 = 32-bit, 2 = length-delimited,
    /// 1 = 64-bit): independent of the derive attributes above.
    #[test]
    fn wire_format_matches_foxglove_field_numbers() {
        let img = RawImage {
            timestamp: Some(Timestamp {
                seconds: 1,
                nanos: 2,
            }),
            frame_id: "a".into(),
            width: 3,
            height: 4,
            encoding: "m".into(),
            step: 5,
            data: vec![9],
        };
        let bytes = img.encode_to_vec();
        #[rustfmt::skip]
        let expected: Vec<u8> = vec![
            0x0A, 4, 0x08, 1, 0x10, 2, // 1: timestamp {seconds=1, nanos=2}
            0x15, 3, 0, 0, 0, // 2: width fixed32
            0x1D, 4, 0, 0, 0, // 3: height fixed32
            0x22, 1, b'm', // 4: encoding
            0x2D, 5, 0, 0, 0, // 5: step fixed32
            0x32, 1, 9, // 6: data
            0x3A, 1, b'a', // 7: frame_id
        ];
        assert_eq!(bytes, expected);

        let pose = PoseInFrame {
            timestamp: None,
            frame_id: "w".into(),
            pose: Some(Pose {
                position: Some(Vector3 {
                    x: 0.0,
                    y: 0.0,
                    z: 1.0,
                }),
                orientation: Some(Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
            }),
        };
        let one = 1.0f64.to_le_bytes();
        let mut expected = vec![0x12, 1, b'w', 0x1A, 22, 0x0A, 9, 0x19];
        expected.extend_from_slice(&one); // position.z = field 3, 64-bit
        expected.extend_from_slice(&[0x12, 9, 0x21]); // orientation.w = field 4, 64-bit
        expected.extend_from_slice(&one);
        assert_eq!(pose.encode_to_vec(), expected);
        assert_eq!(PoseInFrame::decode(expected.as_slice()).unwrap(), pose);
    }

    #[test]
    fn timestamps_round_trip_and_reject_bad_values() {
        for ns in [
            0u64,
            1,
            999_999_999,
            1_000_000_000,
            1_700_000_000_123_456_789,
            u64::MAX,
        ] {
            assert_eq!(timestamp_to_ns(&timestamp_from_ns(ns)), Some(ns));
        }
        let bad = [
            Timestamp {
                seconds: -1,
                nanos: 0,
            },
            Timestamp {
                seconds: 0,
                nanos: 1_000_000_000,
            },
            Timestamp {
                seconds: 0,
                nanos: -1,
            },
            Timestamp {
                seconds: i64::MAX,
                nanos: 0,
            },
        ];
        for t in bad {
            assert_eq!(timestamp_to_ns(&t), None, "{t:?}");
        }
    }
}
