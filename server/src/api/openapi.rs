//! The REST contract as an OpenAPI 3.1 document, served at `GET /openapi.json`. Nothing
//! in it is written twice: the operations come from the route table in `http.rs` (the
//! table the router itself is built from), the schemas of the proto bodies from the
//! descriptor set the proto crate exports (`openapi/proto.rs`), and the error answers from
//! the one status mapping `http.rs` answers with. Only the few hand-made JSON wrappers
//! (`{"maps": [MapInfo]}`, ...) carry a schema written next to their type.

mod proto;

use super::Code;
use proto::Protos;
use serde_json::{json, Map, Value};
use std::collections::{BTreeMap, BTreeSet};

pub use proto::{reference, Dir};

/// A request or response body as the contract describes it.
#[derive(Clone)]
pub enum Body {
    /// A placedb.v1 message in proto3 JSON: the `NameInput` schema in a request, `Name` in
    /// a response.
    Proto(&'static str),
    /// A hand-made JSON object: its component name and schema.
    Json(&'static str, fn() -> Value),
    /// Any other content type, with its schema.
    Raw(&'static str, fn() -> Value),
}

impl Body {
    /// The proto message `T` (a prost type of `placedb_proto::v1`, named as in the proto).
    pub fn proto<T: prost::Message>() -> Body {
        let name = std::any::type_name::<T>();
        assert!(name.starts_with("placedb_proto::v1::"), "{name} is not a placedb.v1 message");
        Body::Proto(name.rsplit("::").next().expect("a type name"))
    }

    fn content(&self, dir: Dir) -> (&'static str, Value) {
        match self {
            Body::Proto(m) if dir == Dir::In => ("application/json", reference(&format!("{m}{}", proto::INPUT))),
            Body::Proto(m) => ("application/json", reference(m)),
            Body::Json(name, _) => ("application/json", reference(name)),
            Body::Raw(ct, schema) => (ct, schema()),
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum In {
    Path,
    Query,
}

/// A path or query parameter.
#[derive(Clone)]
pub struct Param {
    pub name: &'static str,
    pub location: In,
    pub schema: Value,
    pub description: &'static str,
    /// An example value (schemathesis's examples phase uses it).
    pub example: Option<Value>,
}

/// The documented half of one route.
#[derive(Clone)]
pub struct Operation {
    pub method: http::Method,
    pub path: &'static str,
    pub id: &'static str,
    pub summary: &'static str,
    /// Needs the admin token when auth is on.
    pub admin: bool,
    /// Subject to admission control (may answer 429).
    pub gated: bool,
    pub params: Vec<Param>,
    pub request: Option<Body>,
    /// An example request body.
    pub example: Option<Value>,
    pub ok: (u16, &'static str, Body),
    /// Error statuses besides the ones every route of its kind has (see [`Operation::statuses`]).
    pub errors: Vec<u16>,
}

impl Operation {
    /// Every error status the route may answer.
    pub fn statuses(&self) -> BTreeSet<u16> {
        let mut s: BTreeSet<u16> = self.errors.iter().copied().collect();
        if self.gated {
            // Overload, and an engine or storage failure.
            s.extend([429, 500, 503]);
        }
        if self.admin {
            s.extend([401, 403]);
        }
        if self.request.is_some() {
            // Unreadable or malformed body; larger than max_request_bytes.
            s.extend([400, 413]);
        }
        if self.params.iter().any(|p| p.location == In::Query) {
            s.insert(400);
        }
        s
    }
}

/// The gRPC codes answered with `status` (see `http::status`).
pub(crate) fn codes_for(status: u16) -> Vec<&'static str> {
    let mut codes: Vec<&str> =
        ALL_CODES.iter().filter(|c| super::error::status(**c).as_u16() == status).map(|c| c.name()).collect();
    if status == 429 {
        codes.push(Code::ResourceExhausted.name());
    }
    codes
}

const ALL_CODES: [Code; 15] = [
    Code::Ok,
    Code::InvalidArgument,
    Code::NotFound,
    Code::AlreadyExists,
    Code::FailedPrecondition,
    Code::PermissionDenied,
    Code::Unauthenticated,
    Code::ResourceExhausted,
    Code::Unimplemented,
    Code::OutOfRange,
    Code::DeadlineExceeded,
    Code::Cancelled,
    Code::Internal,
    Code::Unavailable,
    Code::Aborted,
];

// Fails to compile when a code is added to [`Code`] but not to [`ALL_CODES`].
const _: () = {
    let mut i = 0;
    while i < ALL_CODES.len() {
        assert!(code_index(ALL_CODES[i]) == i, "ALL_CODES lists every Code once, in order");
        i += 1;
    }
};

const fn code_index(c: Code) -> usize {
    match c {
        Code::Ok => 0,
        Code::InvalidArgument => 1,
        Code::NotFound => 2,
        Code::AlreadyExists => 3,
        Code::FailedPrecondition => 4,
        Code::PermissionDenied => 5,
        Code::Unauthenticated => 6,
        Code::ResourceExhausted => 7,
        Code::Unimplemented => 8,
        Code::OutOfRange => 9,
        Code::DeadlineExceeded => 10,
        Code::Cancelled => 11,
        Code::Internal => 12,
        Code::Unavailable => 13,
        Code::Aborted => 14,
    }
}

fn error_text(status: u16) -> &'static str {
    match status {
        400 => "The request is invalid; the message names the field and the rule.",
        401 => "Auth is on and the admin token is missing, unknown or revoked.",
        403 => "The token is not the admin token.",
        404 => "No such map, place, robot or route.",
        408 => "The client went away before the answer.",
        409 => "The name or id is taken.",
        413 => "The body is larger than max_request_bytes, or the request is over a size limit (the message names it).",
        429 => "Overloaded: max_concurrent_requests were in flight for queue_wait_ms. Retry after the `Retry-After` seconds, with backoff.",
        500 => "The server failed; the message gives an error id that the server log has the details under.",
        501 => "Not implemented.",
        503 => "The shared database (PostgreSQL) is unreachable for now; retry with backoff.",
        504 => "The query ran past the server's query_timeout_s and was stopped.",
        _ => "Error.",
    }
}

fn error_schema(status: u16) -> Value {
    json!({
        "type": "object",
        "required": ["error"],
        "additionalProperties": false,
        "properties": {"error": {
            "type": "object",
            "required": ["code", "message"],
            "additionalProperties": false,
            "properties": {
                "code": {"type": "string", "enum": codes_for(status), "description": "The gRPC status name."},
                "message": {"type": "string"},
            },
        }},
    })
}

/// The whole document for `ops`.
pub fn document(ops: &[Operation]) -> Value {
    let mut paths: BTreeMap<&str, Map<String, Value>> = BTreeMap::new();
    let mut wrappers = Map::new();
    let mut error_statuses = BTreeSet::new();
    for op in ops {
        let params: Vec<Value> = op
            .params
            .iter()
            .map(|p| {
                let mut v = json!({
                    "name": p.name,
                    "in": match p.location { In::Path => "path", In::Query => "query" },
                    "required": p.location == In::Path,
                    "description": p.description,
                    "schema": p.schema,
                });
                if let Some(e) = &p.example {
                    v["example"] = e.clone();
                }
                v
            })
            .collect();
        let mut responses = Map::new();
        let (status, text, body) = &op.ok;
        let (ct, schema) = body.content(Dir::Out);
        responses.insert(status.to_string(), json!({"description": text, "content": {ct: {"schema": schema}}}));
        for s in op.statuses() {
            error_statuses.insert(s);
            let mut r = json!({
                "description": error_text(s),
                "content": {"application/json": {"schema": reference(&format!("Error{s}"))}},
            });
            if s == 429 {
                r["headers"] =
                    json!({"Retry-After": {"schema": {"type": "integer"}, "description": "Seconds to wait."}});
            }
            responses.insert(s.to_string(), r);
        }
        let mut o = json!({
            "operationId": op.id,
            "summary": op.summary,
            "parameters": params,
            "responses": responses,
        });
        if op.admin {
            // With auth off (no admin token configured) nothing is needed.
            o["security"] = json!([{"admin": []}, {}]);
        }
        if let Some(b) = &op.request {
            let (ct, schema) = b.content(Dir::In);
            let mut media = json!({"schema": schema});
            if let Some(e) = &op.example {
                media["example"] = e.clone();
            }
            o["requestBody"] = json!({"required": true, "content": {ct: media}});
        }
        for b in op.request.iter().chain([body]) {
            if let Body::Json(name, schema) = b {
                wrappers.insert(name.to_string(), schema());
            }
        }
        paths.entry(op.path).or_default().insert(op.method.as_str().to_lowercase(), o);
    }
    let mut schemas: Map<String, Value> = wrappers;
    for s in error_statuses {
        schemas.insert(format!("Error{s}"), error_schema(s));
    }
    let paths = serde_json::to_value(paths).expect("JSON");
    add_messages(&mut schemas, &paths);
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "placedb REST API",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "The REST face of placedb (the gRPC service placedb.v1.PlaceDb is the other). Bodies are \
                proto3 JSON as pbjson writes and reads it, with the proto field names: 64-bit integers are strings in \
                answers (numbers or strings in requests), enums are value names, fields at their default are left out \
                of answers. Every error is `{\"error\": {\"code\", \"message\"}}` with the gRPC status name as code.",
        },
        "paths": paths,
        "components": {
            "schemas": schemas,
            "securitySchemes": {"admin": {
                "type": "http",
                "scheme": "bearer",
                "description": "The admin token (`admin_token`), when auth is on.",
            }},
        },
    })
}

/// Adds the schema of every message referenced from `root` or from the schemas already
/// there, transitively.
fn add_messages(schemas: &mut Map<String, Value>, root: &Value) {
    let protos = Protos::load();
    let mut todo = Vec::new();
    refs(root, &mut todo);
    for s in schemas.values() {
        refs(s, &mut todo);
    }
    while let Some(name) = todo.pop() {
        if schemas.contains_key(&name) {
            continue;
        }
        let s = protos.component(&name).unwrap_or_else(|| panic!("schema {name} is referenced but not defined"));
        refs(&s, &mut todo);
        schemas.insert(name, s);
    }
}

pub(crate) fn refs(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(o) => {
            if let Some(r) = o.get("$ref").and_then(Value::as_str) {
                out.extend(r.strip_prefix("#/components/schemas/").map(str::to_string));
            }
            o.values().for_each(|v| refs(v, out));
        }
        Value::Array(a) => a.iter().for_each(|v| refs(v, out)),
        _ => {}
    }
}

// Building blocks for the hand-made wrappers' schemas.

/// An object with exactly these fields, all present.
pub fn object(fields: &[(&str, Value)]) -> Value {
    let props: Map<String, Value> = fields.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
    let required: Vec<&str> = fields.iter().map(|(k, _)| *k).collect();
    json!({"type": "object", "properties": props, "required": required, "additionalProperties": false})
}

pub fn array(items: Value) -> Value {
    json!({"type": "array", "items": items})
}

/// A JSON number holding an unsigned 64-bit integer (the hand-made wrappers write numbers).
pub fn uint() -> Value {
    json!({"type": "integer", "minimum": 0, "maximum": u64::MAX})
}

pub fn int() -> Value {
    json!({"type": "integer", "minimum": i64::MIN, "maximum": i64::MAX})
}

pub fn string() -> Value {
    json!({"type": "string"})
}

pub fn nullable(s: Value) -> Value {
    json!({"anyOf": [s, {"type": "null"}]})
}

pub fn with_text(mut s: Value, text: &str) -> Value {
    proto::describe(&mut s, text);
    s
}
