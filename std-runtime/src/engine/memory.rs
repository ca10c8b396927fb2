//! Arena buffers: the preallocated bytes that the core's arenas are carved from.
//!
//! The hash-grid and TSDF gathers read tens of megabytes at random. On 4 KiB
//! pages nearly every one of them also misses the TLB, so on Linux the buffers
//! ask for transparent huge pages (`madvise(MADV_HUGEPAGE)`, which takes effect
//! when `/sys/kernel/mm/transparent_hugepage/enabled` is `madvise` or
//! `always`). Contents and results are unaffected: only how the kernel backs
//! the memory changes. Setting `QQSLAM_NO_HUGE_PAGES` skips the advice, to
//! measure what it is worth with one binary.

/// Buffers smaller than one huge page gain nothing from the advice.
const HUGE_PAGE_BYTES: usize = 2 << 20;

/// Environment variable that turns the huge-page advice off.
pub const NO_HUGE_PAGES_VAR: &str = "QQSLAM_NO_HUGE_PAGES";

/// A zeroed buffer of `bytes` bytes for an arena, backed by huge pages where the
/// kernel offers them.
#[must_use]
pub fn arena_buffer(bytes: usize) -> Vec<u8> {
    // Zeroed by the allocator without touching it (fresh pages from mmap), so
    // the first write faults the pages in after the advice below.
    let buf = vec![0u8; bytes];
    if buf.len() >= HUGE_PAGE_BYTES && std::env::var_os(NO_HUGE_PAGES_VAR).is_none() {
        advise_huge_pages(&buf);
    }
    buf
}

#[cfg(target_os = "linux")]
fn advise_huge_pages(buf: &[u8]) {
    const PAGE: usize = 4096;
    let first = buf.as_ptr() as usize;
    let start = first.next_multiple_of(PAGE);
    let end = (first + buf.len()) & !(PAGE - 1);
    if end > start {
        // SAFETY: `start..end` lies inside `buf`'s allocation, and page-aligned
        // as madvise requires. MADV_HUGEPAGE changes how the kernel backs the
        // range, never its contents; a refusal (an error return) is harmless.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages(_buf: &[u8]) {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_are_zeroed_and_exactly_sized_on_either_side_of_the_advice_threshold() {
        for bytes in [
            0,
            1,
            4095,
            HUGE_PAGE_BYTES - 1,
            HUGE_PAGE_BYTES,
            3 * HUGE_PAGE_BYTES + 17,
        ] {
            let mut buf = arena_buffer(bytes);
            assert_eq!(buf.len(), bytes);
            assert!(buf.iter().all(|&b| b == 0), "{bytes} bytes not zeroed");
            // Writable everywhere, and the writes read back.
            for (i, b) in buf.iter_mut().enumerate() {
                *b = (i % 251) as u8;
            }
            assert!(buf.iter().enumerate().all(|(i, &b)| b == (i % 251) as u8));
        }
    }
}
