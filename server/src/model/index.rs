//! A channel's index declaration (the proto's `Index`), validated in `validate.rs`.

/// The proto's `IndexKind`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum IndexKind {
    /// Every query scans the rows: exact, linear in the map.
    #[default]
    Exact,
    /// An HNSW graph (`index/hnsw.rs`) answers unfiltered and broadly filtered queries.
    Hnsw,
}

/// A channel's index. For HNSW, zeros are filled with the defaults when the map is
/// created (`MapSchema::validate`), so a stored schema always says what it runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IndexSpec {
    pub kind: IndexKind,
    /// Links per node on the upper layers (layer 0 has twice as many).
    pub m: u32,
    /// Candidates kept while linking a node: larger builds slower and recalls more.
    pub ef_construction: u32,
    /// Candidates a query keeps unless it sets its own `ef_search`.
    pub ef_search: u32,
}
