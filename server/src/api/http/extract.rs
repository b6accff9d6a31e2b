//! What every REST handler does with its request: the JSON body read into a proto message
//! (size and syntax errors as our JSON errors), the query string, and the engine call
//! run with metrics under the route's name.

use crate::api::{ApiError, Code, Shared};
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::Query;
use axum::http::StatusCode;
use serde::de::DeserializeOwned;
use serde_json::Value;

/// Largest body re-parsed to rewrite integral floats (see [`body`]).
pub(super) const REPARSE_MAX_BYTES: usize = 1 << 20;

/// Reads a JSON body into a proto message; size and syntax errors become our JSON errors.
pub(super) fn body<T: DeserializeOwned>(body: Result<Bytes, BytesRejection>) -> Result<T, ApiError> {
    let bytes = read(body, |limit| format!("request body is too large: {limit}"))?;
    if bytes.is_empty() {
        return Err(ApiError::new(Code::InvalidArgument, "request body is empty; expected a JSON object"));
    }
    serde_json::from_slice(&bytes).or_else(|e| {
        // proto3 JSON lets integers be written as integral floats (`5.0`, `1e2`) and
        // pbjson does not: retry with those rewritten. Only for a value of the wrong type
        // in a body small enough to hold as a `Value` tree (~10x its size): a syntax error
        // or a large body is answered from the first parse.
        let retry = e.classify() == serde_json::error::Category::Data && bytes.len() <= REPARSE_MAX_BYTES;
        let retried = retry
            .then(|| serde_json::from_slice::<Value>(&bytes).ok())
            .flatten()
            .and_then(|mut v| integral_floats_to_integers(&mut v).then(|| serde_json::from_value(v)));
        retried.unwrap_or(Err(e)).map_err(|e| ApiError::new(Code::InvalidArgument, format!("malformed JSON body: {e}")))
    })
}

/// Rewrites every number written as a float with no fraction (within 64 bits) as an
/// integer; true if any was. Float fields read integers as well, so this changes no value.
pub(super) fn integral_floats_to_integers(v: &mut Value) -> bool {
    match v {
        Value::Number(n) if n.is_f64() => {
            let f = n.as_f64().unwrap_or(f64::NAN);
            let int = if f.fract() != 0.0 || !f.is_finite() {
                None
            } else if (0.0..18_446_744_073_709_551_616.0).contains(&f) {
                Some(Value::from(f as u64))
            } else if (-9_223_372_036_854_775_808.0..0.0).contains(&f) {
                Some(Value::from(f as i64))
            } else {
                None
            };
            int.map(|i| *v = i).is_some()
        }
        Value::Array(a) => a.iter_mut().fold(false, |any, v| integral_floats_to_integers(v) | any),
        Value::Object(o) => o.values_mut().fold(false, |any, v| integral_floats_to_integers(v) | any),
        _ => false,
    }
}

/// The body's bytes; `too_large` words the error for one over the limit.
pub(super) fn read(body: Result<Bytes, BytesRejection>, too_large: fn(String) -> String) -> Result<Bytes, ApiError> {
    body.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(Code::ResourceExhausted, too_large(r.body_text()))
        } else {
            ApiError::new(Code::InvalidArgument, format!("cannot read request body: {}", r.body_text()))
        }
    })
}

/// Query-string parameters; a malformed one is a 400 in our JSON error shape.
pub(super) fn query_params<T>(params: Result<Query<T>, QueryRejection>) -> Result<T, ApiError> {
    params.map(|Query(p)| p).map_err(|r| ApiError::new(Code::InvalidArgument, r.body_text()))
}

/// Runs an engine call with metrics under the matched route name.
pub(super) async fn call<T, F>(s: &Shared, route: &str, f: F) -> Result<T, ApiError>
where
    T: Send + 'static,
    F: FnOnce(&crate::engine::Engine) -> Result<T, ApiError> + Send + 'static,
{
    s.call("http", route, f).await
}
