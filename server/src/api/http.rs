//! The REST admin face (JSON following proto3's JSON mapping), for operators and scripts.
//! [`routes`] is its one table: per route the method, path, parameters, bodies and error
//! statuses. The router is built from it, and so is the OpenAPI document
//! (`GET /openapi.json`, see `openapi.rs`), so neither can name a route the other lacks.

mod closures;
mod extract;
mod handlers;

use super::openapi::{self, Body, In, Operation, Param};
use super::{status, ApiError, Code, Shared};
use axum::extract::{DefaultBodyLimit, State};
use axum::http::Method;
use axum::response::{IntoResponse, Response};
use axum::routing::{on, MethodFilter, MethodRouter};
use axum::{Json, Router};
use handlers as h;
use placedb_proto::v1 as pb;
use serde::de::DeserializeOwned;
use serde_json::{json, Value};

/// One row of the table: what the OpenAPI document says, and the handler that does it
/// (`None`: a route of the admin page, `page.rs`, which serves it itself).
pub struct Route {
    pub op: Operation,
    handler: Option<MethodRouter<Shared>>,
}

/// Every REST route (the admin page's `GET /` aside: `page.rs`).
pub fn routes() -> Vec<Route> {
    use Method as M;
    let text = |ct| Body::Raw(ct, || json!({"type": "string"}));
    let file = || Body::Raw("application/octet-stream", || json!({"type": "string", "format": "binary"}));
    vec![
        route(M::GET, "/healthz", "healthz", "Liveness: answers `ok`.", || async { "ok\n" })
            .ok(200, "`ok`", text("text/plain; charset=utf-8"))
            .ungated(),
        route(M::GET, "/metrics", "metrics", "Prometheus metrics.", h::metrics)
            .ok(200, "Prometheus text format", text("text/plain; version=0.0.4"))
            .ungated(),
        route(M::GET, "/openapi.json", "openapi", "This document.", openapi_json).ok(
            200,
            "OpenAPI 3.1",
            Body::Raw("application/json", || json!({"type": "object"})),
        ),
        route(M::GET, "/v1/maps", "listMaps", "All maps.", h::list_maps).ok(200, "The maps", h::MapList::BODY),
        route(M::POST, "/v1/maps", "createMap", "Creates a map with its schema.", h::create_map)
            .body(Body::proto::<pb::CreateMapRequest>())
            .example(json!({"name": "etna", "schema": {
                "channels": [{"name": "umf", "dim": 4, "metric": "METRIC_COSINE"}],
                "vision": {"descriptor_dim": 8},
            }}))
            .ok(201, "The new map", Body::proto::<pb::MapInfo>())
            .errors(&[409]),
        route(M::GET, "/v1/maps/{map}", "getMap", "One map.", h::get_map).map().ok(
            200,
            "The map",
            Body::proto::<pb::MapInfo>(),
        ),
        route(M::DELETE, "/v1/maps/{map}", "deleteMap", "Deletes a map and all its places.", h::delete_map).map().ok(
            200,
            "Deleted",
            h::MapDeleted::BODY,
        ),
        route(M::GET, "/v1/maps/{map}/stats", "mapStats", "Counts per robot and session, size on disk.", h::stats)
            .map()
            .ok(200, "The counts", h::Stats::BODY),
        route(
            M::GET,
            "/v1/maps/{map}/places",
            "listPlaces",
            "Places in seq order, without local features.",
            h::list_places,
        )
        .map()
        .query::<h::ListParams>(vec![
            query("robot", openapi::string(), "Only this robot's places."),
            query("session", openapi::string(), "Only this session's places."),
            query("after_seq", openapi::uint(), "Only places added after this seq (resume from `next_after_seq`)."),
            query(
                "limit",
                json!({"type": "integer", "minimum": 1, "maximum": h::MAX_PAGE, "default": h::DEFAULT_PAGE}),
                "Page size.",
            ),
        ])
        .ok(200, "One page", h::PlacePage::BODY),
        route(
            M::DELETE,
            "/v1/maps/{map}/places",
            "deletePlacesWhere",
            "Deletes the places that match every condition given (at least one).",
            h::delete_where,
        )
        .map()
        .query::<h::DeleteParams>(vec![
            query("robot", openapi::string(), "This robot's places."),
            query("session", openapi::string(), "This session's places."),
            query("stamp_min_ns", openapi::int(), "Places stamped at or after this time."),
            query("stamp_max_ns", openapi::int(), "Places stamped at or before this time."),
        ])
        .ok(200, "How many were deleted", h::PlacesDeleted::BODY),
        route(
            M::POST,
            "/v1/maps/{map}/places",
            "addPlaces",
            "Adds places (gRPC AddPlaces in JSON); a place may carry a base64 PNG/JPEG `image` for the map's encoders.",
            h::add_places,
        )
        .map()
        .body(Body::proto::<pb::AddPlacesRequest>())
        .example(json!({"places": [{"robot_id": "rover-a", "global_descriptors": {"umf": {"values": [1, 0, 0, 0]}}}]}))
        .ok(201, "The ids assigned, in order", Body::proto::<pb::AddPlacesResponse>())
        .errors(&[409]),
        route(M::GET, "/v1/maps/{map}/places/{id}", "getPlace", "One place, with its local features.", h::get_place)
            .map()
            .path("id", openapi::uint(), "The place id.", json!(1))
            .ok(200, "The place", Body::proto::<pb::Place>()),
        route(M::DELETE, "/v1/maps/{map}/places/{id}", "deletePlace", "Deletes one place.", h::delete_place)
            .map()
            .path("id", openapi::uint(), "The place id.", json!(1))
            .ok(200, "Deleted", h::PlacesDeleted::BODY),
        route(
            M::POST,
            "/v1/maps/{map}/query",
            "query",
            "Global retrieval, optionally re-ranked by local features.",
            h::query,
        )
        .map()
        .body(Body::proto::<pb::QueryRequest>())
        .example(json!({"global_descriptor": [1, 0, 0, 0], "k": 2, "filter": {"robots": ["rover-b"]}}))
        .ok(200, "The hits, best first", Body::proto::<pb::QueryResponse>())
        .errors(&[504]),
        route(M::GET, "/v1/maps/{map}/closures", "listClosures", "The map's loop closures by seq (gRPC ListClosures).", closures::list_closures)
            .map()
            .query::<closures::ClosureParams>(vec![
                query("robot", openapi::string(), "Only closures with a place of this robot."),
                query("state", openapi::string(), "pending, accepted, rejected or revoked."),
                query("after_seq", openapi::uint(), "Only closures whose latest change is after this seq."),
                query("limit", openapi::uint(), "Page size (default and most: 1000)."),
            ])
            .ok(200, "One page", Body::proto::<pb::ListClosuresResponse>()),
        route(
            M::POST,
            "/v1/maps/{map}/closures",
            "addClosures",
            "Adds loop closures (gRPC AddClosures in JSON); each is checked and comes back with its state.",
            closures::add_closures,
        )
        .map()
        .body(Body::proto::<pb::AddClosuresRequest>())
        .example(json!({"closures": [{"from_place": 1, "to_place": 2, "transform": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1], "source": "pnp"}]}))
        .ok(201, "The ids and states, in order", Body::proto::<pb::AddClosuresResponse>())
        .errors(&[404]),
        route(M::GET, "/v1/maps/{map}/alignment", "getAlignment", "A robot's trajectory frame in the map frame (gRPC GetAlignment).", closures::alignment)
            .map()
            .query::<closures::AlignmentParams>(vec![
                query("robot", openapi::string(), "The robot."),
                query("session", openapi::string(), "Its session (default: its first)."),
                query("near_place", openapi::uint(), "The alignment local to this place of the trajectory."),
            ])
            .ok(200, "The alignment", Body::proto::<pb::Alignment>()),
        route(M::GET, "/v1/maps/{map}/robots", "listRobots", "The robots registered on a map.", h::list_robots)
            .map()
            .ok(200, "The robots", h::RobotList::BODY),
        route(
            M::POST,
            "/v1/maps/{map}/robots",
            "registerRobot",
            "Registers a robot; its token is shown once.",
            h::register_robot,
        )
        .map()
        .body(h::RegisterRobot::BODY)
        .example(json!({"robot_id": "rover-c"}))
        .ok(201, "The robot and its token", h::RobotToken::BODY)
        .errors(&[409]),
        route(M::DELETE, "/v1/maps/{map}/robots/{robot}", "revokeRobot", "Revokes a robot's token.", h::revoke_robot)
            .map()
            .path("robot", openapi::string(), "The robot id.", json!("rover-a"))
            .ok(200, "Revoked", h::Revoked::BODY),
        page_route(M::GET, "/v1/maps/{map}/events", "mapEvents", "The map's changes as server-sent events, for the admin page: every change after `after_seq` from the log, then live ones (the gRPC Watch stream).")
            .map()
            .query_read_elsewhere(vec![query("after_seq", openapi::uint(), "Only changes after this seq.")])
            .ok(200, "An event stream that stays open", Body::Raw("text/event-stream", || json!({
                "type": "string",
                "description": "`change` events (`id:` the seq, `data:` a MapEvent in proto3 JSON, global descriptors left out), then one `error` event (`data:` `{\"code\", \"message\"}`) when the stream ends.",
                "x-event-data": openapi::reference("MapEvent"),
            }))),
        route(
            M::GET,
            "/v1/maps/{map}/snapshot",
            "exportSnapshot",
            "A consistent snapshot file of the map (docs/snapshots.md), streamed.",
            h::export_snapshot,
        )
        .map()
        .ok(200, "The snapshot file", file()),
        route(
            M::POST,
            "/v1/maps/{map}/snapshot",
            "importSnapshot",
            "Creates `map` from a snapshot file, streamed to the import spool (at most --max-snapshot-bytes; the spool disk full is 413 RESOURCE_EXHAUSTED).",
            h::import_snapshot,
        )
        .map()
        .body(file())
        .ok(201, "The new map", Body::proto::<pb::MapInfo>())
        .errors(&[409]),
    ]
}

fn route<H, T>(method: Method, path: &'static str, id: &'static str, summary: &'static str, handler: H) -> Route
where
    H: axum::handler::Handler<T, Shared>,
    T: 'static,
{
    let filter = MethodFilter::try_from(method.clone()).expect("a method the router can serve");
    let op = Operation {
        method,
        path,
        id,
        summary,
        // Everything under /v1 is administration: it needs the admin token when auth is on.
        admin: path.starts_with("/v1/"),
        gated: true,
        params: Vec::new(),
        request: None,
        example: None,
        ok: (200, "", Body::Raw("application/json", || json!({}))),
        errors: Vec::new(),
    };
    Route { op, handler: Some(on(filter, handler)) }
}

/// A `/v1` route the admin page (`page.rs`) serves; documented here with the others
/// (the router test checks that it is served).
fn page_route(method: Method, path: &'static str, id: &'static str, summary: &'static str) -> Route {
    let mut r = route(method, path, id, summary, || async {});
    r.handler = None;
    r
}

fn query(name: &'static str, schema: Value, description: &'static str) -> Param {
    Param { name, location: In::Query, schema, description, example: None }
}

impl Route {
    fn path(mut self, name: &'static str, schema: Value, description: &'static str, example: Value) -> Route {
        assert!(self.op.path.contains(&format!("{{{name}}}")), "{}: no {{{name}}} in the path", self.op.path);
        self.op.params.push(Param { name, location: In::Path, schema, description, example: Some(example) });
        // Every path names something that may not exist.
        self.errors(&[400, 404])
    }

    fn map(self) -> Route {
        self.path("map", openapi::string(), "The map name.", json!("etna"))
    }

    /// Query parameters, read into `P`: the table must name exactly `P`'s fields.
    fn query<P: DeserializeOwned>(self, params: Vec<Param>) -> Route {
        let mut documented: Vec<&str> = params.iter().map(|p| p.name).collect();
        let mut read = fields_of::<P>().to_vec();
        documented.sort();
        read.sort();
        assert_eq!(documented, read, "{}: the documented query parameters are not the ones read", self.op.path);
        self.query_read_elsewhere(params)
    }

    /// Query parameters of a route whose handler is not in this module.
    fn query_read_elsewhere(mut self, params: Vec<Param>) -> Route {
        self.op.params.extend(params);
        self
    }

    fn body(mut self, b: Body) -> Route {
        self.op.request = Some(b);
        self
    }

    fn example(mut self, body: Value) -> Route {
        self.op.example = Some(body);
        self
    }

    fn ok(mut self, status: u16, text: &'static str, b: Body) -> Route {
        self.op.ok = (status, text, b);
        self
    }

    fn errors(mut self, statuses: &[u16]) -> Route {
        self.op.errors.extend(statuses);
        self
    }

    /// Never refused for overload (see `admission::exempt`).
    fn ungated(mut self) -> Route {
        self.op.gated = false;
        self
    }
}

/// The field names serde's derive gives a struct (what a query string can set).
fn fields_of<P: DeserializeOwned>() -> &'static [&'static str] {
    use serde::de::{self, Visitor};
    struct Capture<'a>(&'a mut &'static [&'static str]);
    impl<'de> de::Deserializer<'de> for Capture<'_> {
        type Error = de::value::Error;
        fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Self::Error> {
            Err(de::Error::custom("not a struct"))
        }
        fn deserialize_struct<V: Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Self::Error> {
            *self.0 = fields;
            Err(de::Error::custom("fields captured"))
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf option unit
            unit_struct newtype_struct seq tuple tuple_struct map enum identifier ignored_any
        }
    }
    let mut fields: &'static [&'static str] = &[];
    let _ = P::deserialize(Capture(&mut fields));
    fields
}

pub fn router(shared: Shared, max_request_bytes: usize) -> Router {
    let (mut admin, mut public) = (Router::new(), Router::new());
    for r in routes() {
        match (r.handler, r.op.admin) {
            (None, _) => {}
            (Some(h), true) => admin = admin.route(r.op.path, h),
            (Some(h), false) => public = public.route(r.op.path, h),
        }
    }
    let admin = admin
        .merge(super::page::admin_routes())
        .route_layer(axum::middleware::from_fn_with_state(shared.clone(), admin_only));
    public
        .merge(super::page::public_routes())
        .merge(admin)
        .fallback(|| async { ApiError::new(Code::NotFound, "no such route; see GET /openapi.json") })
        .layer(DefaultBodyLimit::max(max_request_bytes))
        .with_state(shared)
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (status(self.code), Json(json!({"error": {"code": self.code.name(), "message": self.message}}))).into_response()
    }
}

/// The served document, built once.
pub fn json_text() -> &'static str {
    static DOC: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DOC.get_or_init(|| {
        let ops: Vec<Operation> = routes().into_iter().map(|r| r.op).collect();
        serde_json::to_string_pretty(&openapi::document(&ops)).expect("JSON")
    })
}

/// `GET /openapi.json`: the document of the routes above.
async fn openapi_json() -> impl IntoResponse {
    ([(axum::http::header::CONTENT_TYPE, "application/json")], json_text())
}

async fn admin_only(State(s): State<Shared>, req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let header = req.headers().get(axum::http::header::AUTHORIZATION).and_then(|v| v.to_str().ok());
    match s.identify(header).await.and_then(|who| who.require_admin().map_err(ApiError::from)) {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

#[cfg(test)]
mod tests;
