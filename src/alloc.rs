//! The fc4dfs binaries' allocator: the system allocator, with large allocations on a cache
//! line.
//!
//! glibc's `malloc` returns large blocks 16 bytes past a page boundary, so a buffer of 16-float
//! rows (the level-0 decoder output the output conv gathers, 64 bytes a row) had every row
//! across two cache lines, and each gathered row cost two line fetches instead of one. A decode
//! with every allocation of [`LINE_ALIGNED_FROM`] bytes or more aligned to 64 bytes took 1.8 to
//! 2.5% less time per frame at batch 8 (paired calls in one process, docs/performance.md). Small
//! allocations are left as they are.

use std::alloc::{GlobalAlloc, Layout, System};

/// Allocations of at least this many bytes start on a 64-byte boundary.
pub const LINE_ALIGNED_FROM: usize = 64 << 10;

/// A cache line, the alignment large allocations get.
const LINE: usize = 64;

/// Bytes a large block is made longer by: room to move its start up to the next line with
/// the offset stored in the 8 bytes before it.
const ROOM: usize = LINE + 8;

/// [`System`] with allocations of [`LINE_ALIGNED_FROM`] bytes or more aligned to 64 bytes;
/// install it with `#[global_allocator]`.
///
/// A large block is a plain `malloc` block [`ROOM`] bytes longer, handed out from its first
/// 64-byte boundary at least 8 bytes in, the distance stored just before it. Asking `System`
/// for 64-byte alignment instead (`posix_memalign`) made the decode slower than with no
/// alignment at all: glibc served those blocks without reusing freed memory as `malloc` does.
#[derive(Debug, Default, Clone, Copy)]
pub struct LineAligned;

/// The layout of the `System` block behind a large block of `layout`; `None` for a block that
/// is passed through (small, or asking more than `malloc`'s 16-byte alignment).
fn padded(layout: Layout) -> Option<Layout> {
    match layout.size() >= LINE_ALIGNED_FROM && layout.align() <= 16 {
        true => Layout::from_size_align(layout.size().checked_add(ROOM)?, layout.align()).ok(),
        false => None,
    }
}

/// Hands out `base`'s block from its first line boundary at least 8 bytes in, the distance
/// written just before it.
///
/// # Safety
/// `base` is a live, 8-byte aligned block of at least `ROOM` bytes more than will be used.
unsafe fn line_start(base: *mut u8) -> *mut u8 {
    let offset = (base.wrapping_add(8).align_offset(LINE) + 8).min(ROOM);
    // SAFETY: `offset <= ROOM` stays inside the block; the distance lands 8 bytes before an
    // address that is 8-aligned (a line boundary), inside the block (offset >= 8)
    unsafe {
        let start = base.add(offset);
        start.sub(8).cast::<usize>().write(offset);
        start
    }
}

/// The `System` block behind a large block handed out at `start`.
///
/// # Safety
/// `start` came from [`line_start`].
unsafe fn block_base(start: *mut u8) -> *mut u8 {
    // SAFETY: `line_start` wrote the distance 8 bytes before `start`, inside the block
    unsafe { start.sub(start.sub(8).cast::<usize>().read()) }
}

/// A block of `layout` from `system` (`System`'s `alloc` or `alloc_zeroed`): its own block, or
/// for a large one a longer block handed out from a line (`line_start`).
///
/// # Safety
/// `layout` has a non-zero size, and `system` allocates a block of the layout it is given.
unsafe fn allocate(layout: Layout, system: impl FnOnce(Layout) -> *mut u8) -> *mut u8 {
    let Some(outer) = padded(layout) else {
        return system(layout);
    };
    let base = system(outer);
    match base.is_null() {
        true => base,
        // SAFETY: a live block ROOM bytes longer than the caller will use, 16-byte aligned
        false => unsafe { line_start(base) },
    }
}

// SAFETY: a small block is `System`'s own, freed with its own layout; a large one lies inside
// a `System` block `ROOM` bytes longer (`padded`, a function of the caller's layout, which the
// caller passes unchanged when it frees), starts on a line and has the caller's size after it
unsafe impl GlobalAlloc for LineAligned {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: `System.alloc` with a non-zero layout (the caller's, or longer)
        unsafe { allocate(layout, |l| System.alloc(l)) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as `alloc`; a zeroed block stays zero past the distance's 8 bytes
        unsafe { allocate(layout, |l| System.alloc_zeroed(l)) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        match padded(layout) {
            // SAFETY: `ptr` came from `alloc` with this layout, so from `line_start`
            Some(outer) => unsafe { System.dealloc(block_base(ptr), outer) },
            // SAFETY: `System`'s own block
            None => unsafe { System.dealloc(ptr, layout) },
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let Ok(new) = Layout::from_size_align(new_size, layout.align()) else {
            return std::ptr::null_mut();
        };
        if padded(layout).is_none() && padded(new).is_none() {
            // SAFETY: `System`'s own block, and it stays one
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        // SAFETY: a fresh block of the new layout; the copy covers the smaller of two live,
        // distinct blocks; the old one is freed with the layout it came with
        unsafe {
            let moved = self.alloc(new);
            if !moved.is_null() {
                std::ptr::copy_nonoverlapping(ptr, moved, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
            moved
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(size: usize) -> Layout {
        Layout::from_size_align(size, 4).unwrap()
    }

    #[test]
    fn large_blocks_start_on_a_cache_line_and_small_ones_keep_their_layout() {
        assert_eq!(padded(layout(100)), None);
        assert_eq!(padded(layout(LINE_ALIGNED_FROM - 1)), None);
        assert_eq!(
            padded(layout(LINE_ALIGNED_FROM)),
            Some(layout(LINE_ALIGNED_FROM + ROOM))
        );
        let wider = Layout::from_size_align(LINE_ALIGNED_FROM, 4096).unwrap();
        assert_eq!(
            padded(wider),
            None,
            "a stricter alignment goes to System as asked"
        );
        // every start offset a 16-aligned base can have lands on a line, inside the block
        for misalign in (0..LINE).step_by(8) {
            let mut block = vec![0u64; (LINE + ROOM) / 8 + 16];
            let base = block.as_mut_ptr().cast::<u8>();
            let base = base.wrapping_add(base.align_offset(LINE) + misalign);
            // SAFETY: `base` leaves more than ROOM bytes of `block` after it
            unsafe {
                let start = line_start(base);
                assert_eq!(start.align_offset(LINE), 0);
                let offset = start.offset_from(base) as usize;
                assert!((8..=ROOM).contains(&offset), "offset {offset}");
                assert_eq!(block_base(start), base);
            }
        }
        for size in [LINE_ALIGNED_FROM, 3 << 20, 40 << 20] {
            // SAFETY: a non-zero layout, freed with the same layout
            unsafe {
                let p = LineAligned.alloc(layout(size));
                assert!(!p.is_null());
                assert_eq!(p.align_offset(LINE), 0, "{size} bytes");
                LineAligned.dealloc(p, layout(size));
                let z = LineAligned.alloc_zeroed(layout(size));
                assert_eq!(z.align_offset(LINE), 0);
                assert!(std::slice::from_raw_parts(z, size).iter().all(|&b| b == 0));
                LineAligned.dealloc(z, layout(size));
            }
        }
    }

    #[test]
    fn realloc_keeps_the_contents_across_the_threshold_both_ways() {
        let small = 1000;
        let large = LINE_ALIGNED_FROM * 3;
        // SAFETY: every block is freed once, with the layout it has at that point
        unsafe {
            let p = LineAligned.alloc(layout(small));
            for i in 0..small {
                *p.add(i) = (i % 251) as u8;
            }
            let grown = LineAligned.realloc(p, layout(small), large);
            assert_eq!(grown.align_offset(LINE), 0);
            assert!((0..small).all(|i| *grown.add(i) == (i % 251) as u8));
            let larger = LineAligned.realloc(grown, layout(large), large * 2);
            assert_eq!(larger.align_offset(LINE), 0);
            assert!((0..small).all(|i| *larger.add(i) == (i % 251) as u8));
            let shrunk = LineAligned.realloc(larger, layout(large * 2), 10);
            assert!((0..10).all(|i| *shrunk.add(i) == (i % 251) as u8));
            LineAligned.dealloc(shrunk, layout(10));
        }
    }
}
