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

/// `v.reserve(extra)` (amortised doubling), then asks for huge pages over the capacity.
pub fn reserve<T>(v: &mut Vec<T>, extra: usize) {
    if v.capacity() - v.len() >= extra {
        return;
    }
    v.reserve(extra);
    advise(v.as_ptr().cast(), v.capacity() * std::mem::size_of::<T>());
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
