//! Gives freed heap back to the operating system.
//!
//! glibc keeps what a thread frees in that thread's arena for reuse, and returns pages
//! to the kernel only from the top of the main heap. An ingest decodes every AddPlaces
//! message into per-place vectors on whichever threads ran the calls, copies them into
//! the index and frees them, so the process keeps the high-water mark of those buffers
//! as RSS long after the load ends (measured on a 200k map: 661 MiB, 609 MiB after one
//! `malloc_trim`). The server's once-a-minute housekeeping calls [`trim`].

/// Returns free heap pages in every arena to the kernel; true if any went back.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub fn trim() -> bool {
    // SAFETY: malloc_trim only walks the allocator's own free lists (under each arena's
    // lock) and advises the kernel about pages no live allocation uses.
    unsafe { libc::malloc_trim(0) == 1 }
}

/// Other allocators and platforms return memory on their own terms.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn trim() -> bool {
    false
}
