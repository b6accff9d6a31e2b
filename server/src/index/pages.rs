//! Transparent huge pages for an index's large arrays (rows, f16 codes, graph links).
//!
//! A graph walk touches rows at random: with 4 KiB pages nearly every row it scores costs
//! a page-table walk before the cache miss (1M × 256-d rows span 262 144 pages, far past
//! the TLB), and the prefetch that should hide the miss waits on the walk. 2 MiB pages
//! cover the same gigabyte with 512 entries. Linux gives them only to memory that asks
//! (`madvise`, the common default of `transparent_hugepage`), so every growth of such an
//! array asks for its new capacity before the pages are first touched. Elsewhere, or
//! where the kernel refuses, this is a plain `reserve`.

/// Arrays smaller than this keep 4 KiB pages (a huge page would be mostly empty).
const MIN_BYTES: usize = 4 << 20;

/// Makes room for `extra` more elements (capacity at least doubles), with huge pages
/// asked for over the capacity before any of it is touched.
///
/// Past `MIN_BYTES` this never lets the allocator grow the array in place: glibc grows a
/// large block with `mremap`, which moves the pages already touched and splits their
/// huge pages, and advice given after a copy comes too late for the copied pages. So the
/// array moves into a fresh allocation that is advised first (measured on 400 000 rows
/// of 256 f32: 134 of 390 MiB on huge pages with `reserve` then `madvise`, 390 of 390
/// this way). The copy is the one a doubling realloc would make at worst; both arrays are
/// live during it.
pub fn reserve<T>(v: &mut Vec<T>, extra: usize) {
    if v.capacity() - v.len() >= extra {
        return;
    }
    let want = (v.len() + extra).max(v.capacity().saturating_mul(2));
    if want.saturating_mul(std::mem::size_of::<T>()) < MIN_BYTES {
        v.reserve(extra);
        return;
    }
    let mut grown: Vec<T> = Vec::with_capacity(want);
    advise(grown.as_ptr().cast(), want * std::mem::size_of::<T>());
    grown.append(v);
    *v = grown;
}

#[cfg(target_os = "linux")]
fn advise(ptr: *const u8, len: usize) {
    const HUGE: usize = 2 << 20;
    if len < MIN_BYTES {
        return;
    }
    // The whole 2 MiB pages inside the allocation: madvise wants an aligned start, and
    // advice past the allocation would touch a neighbour's memory.
    let start = (ptr as usize).next_multiple_of(HUGE);
    let end = (ptr as usize + len) / HUGE * HUGE;
    if end > start {
        // SAFETY: [start, end) lies inside the vector's own allocation; MADV_HUGEPAGE
        // changes only how the kernel backs those pages, never their contents. A refusal
        // (an old kernel, THP off) leaves 4 KiB pages, which is correct, only slower.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise(_ptr: *const u8, _len: usize) {}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    /// (bytes of `[start, end)` resident, bytes of it on huge pages), from this process's
    /// smaps: the advice splits the allocation into several mappings, so all that overlap.
    fn resident(start: usize, end: usize) -> (usize, usize) {
        let smaps = std::fs::read_to_string("/proc/self/smaps").unwrap();
        let (mut inside, mut rss, mut huge) = (false, 0, 0);
        for line in smaps.lines() {
            let first = line.split_whitespace().next().unwrap_or("");
            if let Some((a, b)) = first.split_once('-') {
                if let (Ok(a), Ok(b)) = (usize::from_str_radix(a, 16), usize::from_str_radix(b, 16)) {
                    inside = a < end && start < b;
                    continue;
                }
            }
            let kib = || line.split_whitespace().nth(1).and_then(|k| k.parse::<usize>().ok()).unwrap_or(0) << 10;
            match first {
                "Rss:" if inside => rss += kib(),
                "AnonHugePages:" if inside => huge += kib(),
                _ => {}
            }
        }
        (rss, huge)
    }

    #[test]
    fn a_grown_array_sits_on_huge_pages_when_the_kernel_offers_them() {
        let thp = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled").unwrap_or_default();
        if !thp.contains("[madvise]") && !thp.contains("[always]") {
            eprintln!("skipped: transparent huge pages are off here ({})", thp.trim());
            return;
        }
        // Rows of 256 f32 up to 60 MiB, inside a 64 MiB capacity: with `reserve` and the
        // advice after it, the 32 MiB moved at the last doubling lost their huge pages.
        let rows = (60 << 20) / 1024;
        let mut v: Vec<f32> = Vec::new();
        for r in 0..rows {
            reserve(&mut v, 256);
            v.extend_from_slice(&[r as f32; 256]);
        }
        let start = v.as_ptr() as usize;
        let (rss, huge) = resident(start, start + v.len() * 4);
        assert!(rss >= 60 << 20, "rows resident: {rss} bytes");
        assert!(huge * 4 >= rss * 3, "only {} of {} MiB on huge pages", huge >> 20, rss >> 20);
        assert_eq!(v.len(), rows * 256);
        assert!(
            v.chunks_exact(256).enumerate().all(|(r, row)| row.iter().all(|&x| x == r as f32)),
            "rows kept in order"
        );
    }
}
