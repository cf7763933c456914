//! Large buffers backed by transparent huge pages where the kernel offers them.
//!
//! Indexing a full NGSIM window touches a few hundred MB of fresh memory; with 4 KiB pages the
//! page faults alone cost a third of the time. Linux's transparent huge pages (in `madvise`
//! mode on many systems) take one fault per 2 MiB instead, once asked with `madvise`.

/// A vector with room for `capacity` elements, whose buffer is marked for huge pages.
pub fn huge_vec<T>(capacity: usize) -> Vec<T> {
    let v: Vec<T> = Vec::with_capacity(capacity);
    advise_huge(v.as_ptr().cast(), capacity * std::mem::size_of::<T>());
    v
}

/// Asks the kernel to back `[ptr, ptr + len)` with huge pages (the 2 MiB-aligned part of it).
/// Advice only: failure or an unsupported kernel changes nothing but speed.
#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
fn advise_huge(ptr: *const u8, len: usize) {
    const HUGE: usize = 2 << 20;
    if len < 2 * HUGE {
        return;
    }
    let start = (ptr as usize).div_ceil(HUGE) * HUGE;
    let end = (ptr as usize + len) / HUGE * HUGE;
    if end > start {
        // SAFETY: madvise only changes how the kernel backs pages of this process's own
        // allocation (a range inside a live Vec buffer); it neither reads nor writes memory.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge(_ptr: *const u8, _len: usize) {}
