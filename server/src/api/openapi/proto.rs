//! JSON Schemas of the proto messages, read from the descriptor set the proto crate
//! exports, following proto3's JSON mapping exactly as pbjson writes and reads it
//! (`proto/build.rs`: proto field names preserved). pbjson is asymmetric, so each message
//! has two schemas:
//!
//! - `Name`, what the server **emits**: fields at their default value are left out (so
//!   none is required), 64-bit integers are decimal strings, enums are value names, floats
//!   are numbers (or `"NaN"`, `"Infinity"`, `"-Infinity"`), and no other field appears.
//! - `NameInput`, what the server **accepts**: the same fields, of which any may be left
//!   out; 64-bit integers as numbers or decimal strings, 32-bit integers and floats also as
//!   strings (`"NaN"`, `"Infinity"` included), enums by name or number, `null` for a
//!   message field or an `optional` scalar. Unknown fields are refused (400). pbjson also
//!   accepts the lowerCamelCase JSON names; the schema names only the proto names.
//!
//! Each string form is narrowed to what is sure to parse (e.g. at most 19 digits for a
//! uint64), so every value these schemas allow is read without a syntax error.

use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, EnumDescriptorProto, FieldDescriptorProto, FileDescriptorSet};
use serde_json::{json, Map, Value};
use std::collections::HashMap;

/// The proto package the REST bodies come from.
const PACKAGE: &str = "placedb.v1";
/// Suffix of the request-side schema of a message.
pub const INPUT: &str = "Input";

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Dir {
    /// A request body: what pbjson accepts.
    In,
    /// A response body: what pbjson emits.
    Out,
}

/// The messages and enums of [`PACKAGE`], by name relative to it (`"Place"`,
/// `"Place.GlobalDescriptorsEntry"`), with their source paths for comments.
pub struct Protos {
    messages: HashMap<String, (DescriptorProto, Vec<i32>)>,
    enums: HashMap<String, (EnumDescriptorProto, Vec<i32>)>,
    comments: HashMap<Vec<i32>, String>,
}

impl Protos {
    pub fn load() -> Protos {
        let fds = FileDescriptorSet::decode(placedb_proto::v1::FILE_DESCRIPTOR_SET)
            .expect("the proto crate's descriptor set decodes");
        let mut p = Protos { messages: HashMap::new(), enums: HashMap::new(), comments: HashMap::new() };
        let file = fds.file.into_iter().find(|f| f.package() == PACKAGE).expect("the placedb.v1 file is in the set");
        for loc in file.source_code_info.iter().flat_map(|s| &s.location) {
            let text = loc.leading_comments.as_deref().or(loc.trailing_comments.as_deref()).unwrap_or("");
            let text = text.lines().map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join(" ");
            if !text.is_empty() {
                p.comments.insert(loc.path.clone(), text);
            }
        }
        for (i, e) in file.enum_type.into_iter().enumerate() {
            p.enums.insert(e.name().to_string(), (e, vec![5, i as i32]));
        }
        for (i, m) in file.message_type.into_iter().enumerate() {
            p.add_message("", m, vec![4, i as i32]);
        }
        p
    }

    fn add_message(&mut self, prefix: &str, m: DescriptorProto, path: Vec<i32>) {
        let name = format!("{prefix}{}", m.name());
        for (i, n) in m.nested_type.iter().enumerate() {
            self.add_message(&format!("{name}."), n.clone(), [&path[..], &[3, i as i32]].concat());
        }
        for (i, e) in m.enum_type.iter().enumerate() {
            self.enums.insert(format!("{name}.{}", e.name()), (e.clone(), [&path[..], &[4, i as i32]].concat()));
        }
        self.messages.insert(name, (m, path));
    }

    /// The schema of component `name` (`"Place"` or `"PlaceInput"`), if it is a message.
    pub fn component(&self, name: &str) -> Option<Value> {
        let (msg, dir) = match name.strip_suffix(INPUT) {
            Some(m) if self.messages.contains_key(m) => (m, Dir::In),
            _ => (name, Dir::Out),
        };
        let (m, path) = self.messages.get(msg)?;
        let mut props = Map::new();
        for (i, f) in m.field.iter().enumerate() {
            let mut s = self.field(f, dir);
            if let Some(c) = self.comments.get(&[&path[..], &[2, i as i32]].concat()) {
                describe(&mut s, c);
            }
            props.insert(f.name().to_string(), s);
        }
        let mut s = json!({"type": "object", "properties": props, "additionalProperties": false});
        let side = match dir {
            Dir::In => "As a request body (proto3 JSON as accepted).",
            Dir::Out => "As emitted (proto3 JSON; fields at their default value are left out).",
        };
        let text = match self.comments.get(path) {
            Some(c) => format!("placedb.v1.{msg}: {c} {side}"),
            None => format!("placedb.v1.{msg}. {side}"),
        };
        describe(&mut s, &text);
        Some(s)
    }

    /// A component name for a message type name as the descriptor spells it.
    fn message_ref(&self, type_name: &str, dir: Dir) -> Value {
        let name = relative(type_name);
        assert!(self.messages.contains_key(name), "unknown message {type_name}");
        reference(&match dir {
            Dir::In => format!("{name}{INPUT}"),
            Dir::Out => name.to_string(),
        })
    }

    fn map_entry(&self, f: &FieldDescriptorProto) -> Option<&DescriptorProto> {
        if f.r#type() != Type::Message || f.label() != Label::Repeated {
            return None;
        }
        let (m, _) = self.messages.get(relative(f.type_name()))?;
        m.options.as_ref().is_some_and(|o| o.map_entry()).then_some(m)
    }

    fn field(&self, f: &FieldDescriptorProto, dir: Dir) -> Value {
        if let Some(entry) = self.map_entry(f) {
            let (key, value) = (&entry.field[0], &entry.field[1]);
            assert_eq!(key.r#type(), Type::String, "map keys other than strings are not described: {}", f.name());
            return json!({"type": "object", "additionalProperties": self.value(value, dir)});
        }
        if f.label() == Label::Repeated {
            return json!({"type": "array", "items": self.value(f, dir)});
        }
        let s = self.value(f, dir);
        // pbjson reads `null` as "not set" for message fields and `optional` scalars only.
        let nullable = f.r#type() == Type::Message || f.proto3_optional();
        if dir == Dir::In && nullable {
            json!({"anyOf": [s, {"type": "null"}]})
        } else {
            s
        }
    }

    /// One value of the field's type (an element, for a repeated field).
    fn value(&self, f: &FieldDescriptorProto, dir: Dir) -> Value {
        let int = |min: i64, max: u64, digits: &str| match dir {
            Dir::Out => json!({"type": "integer", "minimum": min, "maximum": max}),
            Dir::In => json!({"anyOf": [
                {"type": "integer", "minimum": min, "maximum": max},
                {"type": "string", "pattern": digits},
            ]}),
        };
        let wide = |min: i64, max: u64, digits: &str, emitted: &str| match dir {
            Dir::Out => json!({"type": "string", "pattern": emitted}),
            Dir::In => int(min, max, digits),
        };
        let float = |max: f64| match dir {
            // Not finite: proto3 JSON's strings (see `api/http/handlers.rs`, `query_json`).
            Dir::Out => {
                json!({"anyOf": [{"type": "number"}, {"type": "string", "enum": ["NaN", "Infinity", "-Infinity"]}]})
            }
            Dir::In => json!({"anyOf": [
                {"type": "number", "minimum": -max, "maximum": max},
                {"type": "string", "pattern": "^(NaN|-?Infinity|-?[0-9]{1,9}(\\.[0-9]{1,9})?([eE][+-]?[0-9]{1,2})?)$"},
            ]}),
        };
        match f.r#type() {
            Type::String => json!({"type": "string"}),
            Type::Bool => json!({"type": "boolean"}),
            Type::Bytes => json!({"type": "string", "contentEncoding": "base64"}),
            Type::Int32 | Type::Sint32 | Type::Sfixed32 => int(i32::MIN.into(), i32::MAX as u64, "^-?[0-9]{1,9}$"),
            Type::Uint32 | Type::Fixed32 => int(0, u32::MAX.into(), "^[0-9]{1,9}$"),
            Type::Int64 | Type::Sint64 | Type::Sfixed64 => {
                wide(i64::MIN, i64::MAX as u64, "^-?[0-9]{1,18}$", "^(0|-?[1-9][0-9]*)$")
            }
            Type::Uint64 | Type::Fixed64 => wide(0, u64::MAX, "^[0-9]{1,19}$", "^(0|[1-9][0-9]*)$"),
            Type::Float => float(f32::MAX.into()),
            Type::Double => float(f64::MAX),
            Type::Enum => self.enumeration(f.type_name(), dir),
            Type::Message | Type::Group => self.message_ref(f.type_name(), dir),
        }
    }

    fn enumeration(&self, type_name: &str, dir: Dir) -> Value {
        let (e, path) = &self.enums[relative(type_name)];
        let names: Vec<&str> = e.value.iter().map(|v| v.name()).collect();
        let mut text = format!("placedb.v1.{}", e.name());
        for (i, v) in e.value.iter().enumerate() {
            if let Some(c) = self.comments.get(&[&path[..], &[2, i as i32]].concat()) {
                text.push_str(&format!("; {}: {c}", v.name()));
            }
        }
        let mut s = match dir {
            Dir::Out => json!({"type": "string", "enum": names}),
            Dir::In => {
                let numbers: Vec<i32> = e.value.iter().map(|v| v.number()).collect();
                json!({"anyOf": [{"type": "string", "enum": names}, {"type": "integer", "enum": numbers}]})
            }
        };
        describe(&mut s, &text);
        s
    }
}

/// A type name as the descriptor spells it (`.placedb.v1.Place`), relative to [`PACKAGE`].
fn relative(type_name: &str) -> &str {
    type_name.strip_prefix(&format!(".{PACKAGE}.")).unwrap_or_else(|| panic!("{type_name} is outside {PACKAGE}"))
}

pub fn reference(component: &str) -> Value {
    json!({ "$ref": format!("#/components/schemas/{component}") })
}

/// Adds (or extends) a schema's description.
pub fn describe(s: &mut Value, text: &str) {
    if let Some(o) = s.as_object_mut() {
        let full = match o.get("description").and_then(Value::as_str) {
            Some(d) => format!("{d} {text}"),
            None => text.to_string(),
        };
        o.insert("description".into(), full.into());
    }
}
