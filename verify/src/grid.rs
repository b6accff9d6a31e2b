//! Points hashed into cubes of one size, for radius and nearest-point queries (FPFH's
//! neighbourhoods, ICP's correspondences).

use std::collections::HashMap as StdMap;
use std::hash::{BuildHasherDefault, Hasher};

/// Cell keys are three small integers: a multiply-rotate hash (as rustc's FxHash) costs
/// a few cycles where SipHash costs ~20 ns, and the grids do 27 lookups per point.
#[derive(Default)]
pub struct CellHasher(u64);

impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        bytes.iter().for_each(|&b| self.write_u64(b as u64));
    }
    fn write_i64(&mut self, v: i64) {
        self.write_u64(v as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

pub type HashMap<K, V> = StdMap<K, V, BuildHasherDefault<CellHasher>>;

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]) * (a[i] - b[i])).sum()
}

/// The cell next to `c`; wrapping, so a saturated key (a point at 1e20 m) cannot overflow.
fn neighbour(c: [i64; 3], dx: i64, dy: i64, dz: i64) -> [i64; 3] {
    [c[0].wrapping_add(dx), c[1].wrapping_add(dy), c[2].wrapping_add(dz)]
}

/// `points` hashed into cubes of side `cell`; queries reach one cell around theirs, so a
/// radius must be at most `cell`.
pub struct Grid<'a> {
    points: &'a [[f64; 3]],
    cell: f64,
    cells: HashMap<[i64; 3], Vec<usize>>,
}

impl<'a> Grid<'a> {
    pub fn new(points: &'a [[f64; 3]], cell: f64) -> Self {
        let mut cells: HashMap<[i64; 3], Vec<usize>> = HashMap::default();
        for (i, p) in points.iter().enumerate() {
            cells.entry(p.map(|c| (c / cell).floor() as i64)).or_default().push(i);
        }
        Grid { points, cell, cells }
    }

    pub fn points(&self) -> &'a [[f64; 3]] {
        self.points
    }

    /// Indices of the points within `radius` (≤ the cell size) of `q`, `q` itself included.
    pub fn within(&self, q: [f64; 3], radius: f64, out: &mut Vec<usize>) {
        out.clear();
        let c = q.map(|v| (v / self.cell).floor() as i64);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(ids) = self.cells.get(&neighbour(c, dx, dy, dz)) else { continue };
                    out.extend(ids.iter().copied().filter(|&i| dist2(self.points[i], q) <= radius * radius));
                }
            }
        }
    }

    /// The point nearest `q` within `radius` (≤ the cell size), if any.
    pub fn nearest(&self, q: [f64; 3], radius: f64) -> Option<usize> {
        let c = q.map(|v| (v / self.cell).floor() as i64);
        let mut best: Option<(f64, usize)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(ids) = self.cells.get(&neighbour(c, dx, dy, dz)) else { continue };
                    for &i in ids {
                        let d = dist2(self.points[i], q);
                        if d <= radius * radius && best.is_none_or(|(b, _)| d < b) {
                            best = Some((d, i));
                        }
                    }
                }
            }
        }
        best.map(|(_, i)| i)
    }
}
