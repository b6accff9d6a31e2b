//! Domain types and their validation. Nothing here knows about transport or storage:
//! the adapters in `api/` convert wire messages into these types, and `store/` has its
//! own on-disk records.

#[cfg(test)]
pub mod arbitrary;
mod closure;
mod invalid;
mod lidar;
mod limits;
mod place;
mod query;
mod resolved;
mod schema;
mod validate;

pub use closure::{Alignment, AlignmentState, Closure, ClosureConfig, ClosureState, RobotDrift, MAX_CLOSURES_PER_CALL};
pub use invalid::Invalid;
pub use lidar::{LidarEncoder, LidarEncoderKind, LidarSurface, PointCloud};
pub use limits::Limits;
pub use place::*;
pub use query::{ExcludeRecent, Filter, Hit, Modality, Near, PlaceKey, Query, QueryResult, Timing};
pub use resolved::{Resolved, Tuning};
pub use schema::*;
pub use validate::encoders::model_path;
pub use validate::validate_map_name;
