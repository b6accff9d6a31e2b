//! Wall-clock time as every event and batch key stamps it.

/// Nanoseconds since the Unix epoch (0 on a clock before it).
pub fn now_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}
