//! Memory for bulk data: buffers backed by transparent huge pages, and read-only file maps.
//!
//! Indexing a full NGSIM window touches a few hundred MB of fresh memory; with 4 KiB pages the
//! page faults alone cost a third of the time. Linux's transparent huge pages (in `madvise`
//! mode on many systems) take one fault per 2 MiB instead, once asked with `madvise`.
//! [`Mapped`] lets the parser read a plain file from the page cache in place.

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

/// A read-only memory map of a whole regular file, so that a parser reads the page cache in
/// place instead of copying it into buffers first.
///
/// The mapping shows the file as it is on disk: a file changed while mapped changes the bytes
/// under the reader, and one truncated while mapped ends the process with `SIGBUS`, so only
/// inputs that nobody writes meanwhile (recorded data sets) should be mapped.
#[cfg(unix)]
pub struct Mapped {
    ptr: *mut libc::c_void,
    len: usize,
}

// SAFETY: the mapping is read-only and owned by this value; shared reads from several threads
// are reads of plain memory.
#[cfg(unix)]
#[allow(unsafe_code)]
unsafe impl Send for Mapped {}
// SAFETY: as above, nothing mutates the mapped bytes through this value.
#[cfg(unix)]
#[allow(unsafe_code)]
unsafe impl Sync for Mapped {}

#[cfg(unix)]
#[allow(unsafe_code)]
impl Mapped {
    /// Maps `file`, or `None` where it cannot be (not a regular file, empty, or `mmap`
    /// refused): the caller then reads the file instead.
    pub fn of(file: &std::fs::File) -> Option<Mapped> {
        use std::os::fd::AsRawFd;
        let meta = file.metadata().ok()?;
        let len = usize::try_from(meta.len()).ok()?;
        if !meta.is_file() || len == 0 {
            return None;
        }
        // SAFETY: a fresh private read-only mapping of an open descriptor; the kernel picks the
        // address, and the result is checked before use.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_PRIVATE,
                file.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return None;
        }
        // SAFETY: advice on this process's own mapping; it changes read-ahead only.
        unsafe {
            libc::madvise(ptr, len, libc::MADV_SEQUENTIAL);
        }
        Some(Mapped { ptr, len })
    }

    /// The file's bytes.
    pub fn bytes(&self) -> &[u8] {
        // SAFETY: `ptr .. ptr + len` is a live read-only mapping owned by `self` (see the type's
        // note on files changed while mapped).
        unsafe { std::slice::from_raw_parts(self.ptr.cast::<u8>(), self.len) }
    }

    /// Lets the kernel take back the pages wholly inside `range`, which the caller has read:
    /// a long file then costs resident memory for the part being parsed only. The bytes stay
    /// readable (a later read faults them in again from the page cache).
    pub fn release(&self, range: std::ops::Range<usize>) {
        const PAGE: usize = 4096;
        let start = range.start.div_ceil(PAGE) * PAGE;
        let end = range.end.min(self.len) / PAGE * PAGE;
        if end > start {
            // SAFETY: the range lies inside this mapping (page-aligned, as the mapping is).
            // For a private read-only file mapping MADV_DONTNEED only drops page-table entries;
            // the content is unchanged and refetched on access.
            unsafe {
                libc::madvise(
                    self.ptr.cast::<u8>().add(start).cast(),
                    end - start,
                    libc::MADV_DONTNEED,
                );
            }
        }
    }
}

#[cfg(unix)]
#[allow(unsafe_code)]
impl Drop for Mapped {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the mapping created in `of`; no borrow of it outlives `self`.
        unsafe {
            libc::munmap(self.ptr, self.len);
        }
    }
}

/// Where memory maps are unavailable, nothing is mapped and files are read instead.
#[cfg(not(unix))]
pub struct Mapped(std::convert::Infallible);

#[cfg(not(unix))]
impl Mapped {
    /// Always `None`: the caller reads the file.
    pub fn of(_file: &std::fs::File) -> Option<Mapped> {
        None
    }

    /// The file's bytes.
    pub fn bytes(&self) -> &[u8] {
        match self.0 {}
    }

    /// Nothing to release.
    pub fn release(&self, _range: std::ops::Range<usize>) {}
}
