//! Process settings for the CPU tensor work: the allocator, and how long idle candle workers
//! spin.
//!
//! candle allocates a fresh buffer for every operation's output. With glibc's default dynamic
//! thresholds, buffers of a few hundred KB to a few MB are mapped and unmapped again and again:
//! each new page is a page fault plus zeroing, and each unmap with several threads a TLB
//! shootdown. Measured on one self-attention layer (d = 256, 2048 tokens, `clustergnn
//! dev bench-layer`, alternating): forward 7-11 % and forward + backward 15-30 % faster with the
//! settings below, for 6-8 MB more peak memory.

/// Keeps freed memory in the process (no trimming) and serves allocations up to 32 MB from the
/// heap, so that the buffers of one forward pass are reused by the next operations. Call it once,
/// early, before threads start (the binary does). Returns whether the settings were applied
/// (false on platforms other than Linux with glibc, where it does nothing).
pub fn tune_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn mallopt(param: std::ffi::c_int, value: std::ffi::c_int) -> std::ffi::c_int;
        }
        const M_TRIM_THRESHOLD: std::ffi::c_int = -1;
        const M_MMAP_THRESHOLD: std::ffi::c_int = -3;
        // SAFETY: mallopt takes two ints and only changes the allocator's parameters.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, 32 << 20) == 1 && mallopt(M_TRIM_THRESHOLD, i32::MAX) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// How many times an idle worker of candle's element-wise thread pool spins before it sleeps,
/// unless `CANDLE_BARRIER_POOL_SPIN_LIMIT` is set (candle's default: 25 000).
pub const CANDLE_SPIN_LIMIT: u32 = 100;

/// Makes candle's element-wise workers sleep soon after their work instead of spinning. With
/// as many threads as cores, a spinning candle worker takes a core from the rayon workers of
/// the next matrix product or attention call: perf on one attention layer (2048 tokens, 2
/// threads) put 6 % of the samples in that spin loop, and the layer's forward ran 8-10 % faster
/// with the limit (medians of six alternating runs at 1024 and 2048 tokens). Nothing changes
/// with one thread (the pool then has no workers). It sets an environment variable that candle
/// reads once.
///
/// # Safety
/// Call it first thing in `main`, before any other thread exists: setting an environment
/// variable while another thread reads or writes the environment is undefined behaviour (the
/// contract of [`std::env::set_var`]).
pub unsafe fn quiet_idle_workers() {
    const VAR: &str = "CANDLE_BARRIER_POOL_SPIN_LIMIT";
    if std::env::var_os(VAR).is_none() {
        // SAFETY: the caller guarantees that no other thread exists yet.
        unsafe { std::env::set_var(VAR, CANDLE_SPIN_LIMIT.to_string()) };
    }
}

/// Returns freed memory to the system: glibc's heaps (`malloc_trim`) and [`BigBlocks`]' free
/// pages. With [`tune_allocator`] freed buffers stay in the process, so code that is about to
/// make one large allocation after many small ones (Sinkhorn's matrix after the network) calls
/// this first, and the peak memory is the larger of the two phases instead of their sum.
pub fn release_free_memory() {
    #[cfg(target_os = "linux")]
    arena::release();
    trim_heaps();
}

/// Returns glibc's free heap memory to the system (`malloc_trim`; nothing elsewhere), keeping
/// [`BigBlocks`]' free pages for the big buffers that come next.
pub fn trim_heaps() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> std::ffi::c_int;
        }
        // SAFETY: malloc_trim has no preconditions.
        unsafe {
            malloc_trim(0);
        }
    }
}

/// Allocations of at least this many bytes are served by [`BigBlocks`]' arena.
pub const BIG_BLOCK: usize = 1 << 20;

/// A global allocator that serves big allocations ([`BIG_BLOCK`] bytes or more) from one
/// arena of reserved address space, reusing the pages that freed blocks leave (best fit, freed
/// neighbours merged), instead of mapping them afresh; smaller allocations go to the system
/// allocator.
///
/// Every freshly mapped page costs a page fault plus the kernel's zeroing, the first time it is
/// written. The convolution networks and the decoder make and drop buffers of 10-50 MB per
/// layer, which glibc maps and unmaps every time (above its threshold, at most 32 MB) or keeps
/// in one heap per thread (below it). On `match` of two 8 Mpx photos that was 142 000 faults and
/// 0.3-0.5 s of system time (docs/speed.md). In the arena the pages stay resident between
/// blocks, so the resident size is the arena's high-water mark: the peak of the live big
/// blocks plus what best fit leaves between them. A block asked for zeroed is cleared by
/// `memset` only where its pages were used before.
///
/// [`release_free_memory`] gives the free pages back (`MADV_DONTNEED`; they read as zero after).
/// Linux only; elsewhere, when the reservation fails (strict overcommit), and for alignments
/// above a page, it is the system allocator.
pub struct BigBlocks;

#[cfg(target_os = "linux")]
mod arena {
    use std::sync::Mutex;

    unsafe extern "C" {
        fn mmap(
            addr: *mut u8,
            len: usize,
            prot: std::ffi::c_int,
            flags: std::ffi::c_int,
            fd: std::ffi::c_int,
            off: i64,
        ) -> *mut u8;
        fn madvise(addr: *mut u8, len: usize, advice: std::ffi::c_int) -> std::ffi::c_int;
    }
    const PROT_READ_WRITE: std::ffi::c_int = 0x1 | 0x2;
    /// MAP_PRIVATE | MAP_ANONYMOUS | MAP_NORESERVE.
    const MAP_FLAGS: std::ffi::c_int = 0x02 | 0x20 | 0x4000;
    const MADV_DONTNEED: std::ffi::c_int = 4;
    const MADV_POPULATE_WRITE: std::ffi::c_int = 23;
    pub(super) const PAGE: usize = 4096;
    /// The address space reserved (not memory: pages are backed when first written).
    const RESERVE: usize = 1 << 40;
    /// Free ranges held at most. Between two live blocks there is at most one free range, so
    /// the arena serves at most this many live blocks less one (the rest go to the system).
    const RANGES: usize = 1024;

    #[derive(Clone, Copy)]
    struct Range {
        start: usize,
        len: usize,
        /// Not written since it was mapped or given back: reads as zero.
        clean: bool,
    }

    struct Arena {
        /// 0 before the first big allocation; 1 when the reservation failed.
        base: usize,
        /// Offsets below `top` are live blocks or free ranges; above it, the unused rest.
        top: usize,
        /// Offsets at or above it read as zero.
        clean_from: usize,
        /// Free ranges below `top`, by address, never adjacent to each other or to `top`.
        free: [Range; RANGES],
        nfree: usize,
        live: usize,
    }

    static ARENA: Mutex<Arena> = Mutex::new(Arena {
        base: 0,
        top: 0,
        clean_from: 0,
        free: [Range {
            start: 0,
            len: 0,
            clean: true,
        }; RANGES],
        nfree: 0,
        live: 0,
    });

    fn lock() -> std::sync::MutexGuard<'static, Arena> {
        ARENA.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(super) fn pages(size: usize) -> usize {
        size.div_ceil(PAGE) * PAGE
    }

    impl Arena {
        fn reserved(&mut self) -> bool {
            if self.base == 0 {
                // SAFETY: an anonymous private mapping without swap reservation; the kernel
                // picks the address. Nothing is backed until written.
                let p = unsafe {
                    mmap(
                        std::ptr::null_mut(),
                        RESERVE,
                        PROT_READ_WRITE,
                        MAP_FLAGS,
                        -1,
                        0,
                    )
                };
                self.base = if p as isize == -1 { 1 } else { p as usize };
            }
            self.base > 1
        }

        fn contains(&self, p: usize) -> bool {
            self.base > 1 && p >= self.base && p < self.base + RESERVE
        }

        /// The offset of a new block of `len` bytes (page multiple), and how many of its first
        /// bytes may not read as zero (the rest do); None when the arena cannot serve it.
        fn take(&mut self, len: usize) -> Option<(usize, usize)> {
            if !self.reserved() || self.live + 1 >= RANGES {
                return None;
            }
            let best = (0..self.nfree)
                .filter(|&i| self.free[i].len >= len)
                .min_by_key(|&i| self.free[i].len);
            let (off, clean) = match best {
                Some(i) => {
                    let r = self.free[i];
                    if r.len == len {
                        self.free.copy_within(i + 1..self.nfree, i);
                        self.nfree -= 1;
                    } else {
                        self.free[i].start += len;
                        self.free[i].len -= len;
                    }
                    (r.start, r.clean)
                }
                None => {
                    if self.top + len > RESERVE {
                        return None;
                    }
                    let off = self.top;
                    self.top += len;
                    (off, false)
                }
            };
            // Below clean_from a block taken from the top was used before.
            let dirty = match clean {
                true => 0,
                false => self.clean_from.saturating_sub(off).min(len),
            };
            self.clean_from = self.clean_from.max(off + len);
            self.live += 1;
            Some((off, dirty))
        }

        /// Frees the block at offset `off` of `len` bytes.
        fn put(&mut self, off: usize, len: usize) {
            self.live -= 1;
            let i = self.free[..self.nfree].partition_point(|r| r.start < off);
            let mut r = Range {
                start: off,
                len,
                clean: false,
            };
            let mut remove = i..i;
            if i > 0 && self.free[i - 1].start + self.free[i - 1].len == off {
                let prev = self.free[i - 1];
                r = Range {
                    start: prev.start,
                    len: prev.len + r.len,
                    clean: false,
                };
                remove.start = i - 1;
            }
            if i < self.nfree && self.free[i].start == off + len {
                r.len += self.free[i].len;
                remove.end = i + 1;
            }
            if r.start + r.len == self.top {
                // The top shrinks; what lay above stays dirty below clean_from.
                self.top = r.start;
                self.free.copy_within(remove.end..self.nfree, remove.start);
                self.nfree -= remove.len();
                return;
            }
            // Replace the merged ranges by r. Every free range is followed by a live block, so
            // there are fewer ranges than live blocks, and `take` keeps those under RANGES.
            let tail = self.nfree - remove.end;
            let new_end = remove.start + 1;
            self.free.copy_within(remove.end..self.nfree, new_end);
            self.free[remove.start] = r;
            self.nfree = new_end + tail;
        }

        /// Gives the free pages back to the system.
        fn release(&mut self) {
            if self.base <= 1 {
                return;
            }
            for r in &mut self.free[..self.nfree] {
                if !r.clean {
                    // SAFETY: a free range inside the reservation, used by nobody.
                    unsafe { madvise((self.base + r.start) as *mut u8, r.len, MADV_DONTNEED) };
                    r.clean = true;
                }
            }
            if self.clean_from > self.top {
                // SAFETY: the unused part above top, inside the reservation.
                unsafe {
                    madvise(
                        (self.base + self.top) as *mut u8,
                        self.clean_from - self.top,
                        MADV_DONTNEED,
                    )
                };
                self.clean_from = self.top;
            }
        }
    }

    /// `size` bytes, page-aligned, zeroed when `zero`; null when the arena cannot serve it.
    pub(super) fn alloc(size: usize, zero: bool) -> *mut u8 {
        let len = pages(size);
        let (p, dirty) = {
            let mut a = lock();
            match a.take(len) {
                Some((off, dirty)) => ((a.base + off) as *mut u8, dirty),
                None => return std::ptr::null_mut(),
            }
        };
        if zero && dirty > 0 {
            // SAFETY: the block is ours, len >= size bytes.
            unsafe { std::ptr::write_bytes(p, 0, dirty.min(size)) };
        }
        if dirty < len {
            // The rest is not backed yet: back it now, in one call (kernels before 5.14 refuse,
            // and the pages are then backed by faults as they are written). A page faulted by
            // a read first is the shared zero page, and the write after it a copy plus a TLB
            // flush on every core the process runs on.
            // SAFETY: the block's own pages, inside the reservation.
            unsafe { madvise(p.add(dirty), len - dirty, MADV_POPULATE_WRITE) };
        }
        p
    }

    /// Frees `p` (`size` bytes) when it is an arena block; false when it is not.
    pub(super) fn free(p: *mut u8, size: usize) -> bool {
        let mut a = lock();
        if !a.contains(p as usize) {
            return false;
        }
        let off = p as usize - a.base;
        a.put(off, pages(size));
        true
    }

    /// Whether `p` is an arena block.
    pub(super) fn owns(p: *mut u8) -> bool {
        lock().contains(p as usize)
    }

    pub(super) fn release() {
        lock().release();
    }

    /// The arena's resident bound (bytes up to its high-water mark), its live blocks and its
    /// free ranges.
    pub(super) fn stats() -> (usize, usize, usize) {
        let a = lock();
        (a.top.max(a.clean_from), a.live, a.nfree)
    }
}

impl BigBlocks {
    #[cfg(target_os = "linux")]
    fn handles(layout: std::alloc::Layout) -> bool {
        layout.size() >= BIG_BLOCK && layout.align() <= arena::PAGE
    }

    /// A block of `layout` (zeroed when `zero`): the arena's when it is big and the arena can
    /// serve it, else the system allocator's.
    ///
    /// # Safety
    /// `GlobalAlloc::alloc`'s contract: `layout` has a non-zero size.
    unsafe fn alloc_with(layout: std::alloc::Layout, zero: bool) -> *mut u8 {
        #[cfg(target_os = "linux")]
        if Self::handles(layout) {
            let p = arena::alloc(layout.size(), zero);
            if !p.is_null() {
                return p;
            }
        }
        // SAFETY: the caller's contract, passed on.
        unsafe {
            match zero {
                true => std::alloc::GlobalAlloc::alloc_zeroed(&std::alloc::System, layout),
                false => std::alloc::GlobalAlloc::alloc(&std::alloc::System, layout),
            }
        }
    }

    /// The arena's bytes up to its high-water mark (what it can hold resident at most), its
    /// live blocks and its free ranges.
    pub fn stats() -> (usize, usize, usize) {
        #[cfg(target_os = "linux")]
        return arena::stats();
        #[cfg(not(target_os = "linux"))]
        (0, 0, 0)
    }
}

// SAFETY: arena blocks are disjoint page-aligned pieces of one private mapping (aligned for
// every layout they serve, align <= a page), each handed to one owner until freed (the arena's
// bookkeeping is behind a mutex); everything else is the system allocator's, and a pointer is
// told apart by its address.
unsafe impl std::alloc::GlobalAlloc for BigBlocks {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: the caller's contract, passed on.
        unsafe { Self::alloc_with(layout, false) }
    }

    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: the caller's contract, passed on.
        unsafe { Self::alloc_with(layout, true) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        #[cfg(target_os = "linux")]
        if Self::handles(layout) && arena::free(ptr, layout.size()) {
            return;
        }
        // SAFETY: the caller's contract, passed on: not an arena block, so the system's.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new: usize) -> *mut u8 {
        #[cfg(target_os = "linux")]
        {
            // SAFETY: the caller guarantees that the new layout is valid.
            let to = unsafe { std::alloc::Layout::from_size_align_unchecked(new, layout.align()) };
            let from_arena = Self::handles(layout) && arena::owns(ptr);
            if from_arena || Self::handles(to) {
                if from_arena && arena::pages(layout.size()) == arena::pages(new) {
                    return ptr;
                }
                // SAFETY: a new block of the new layout; the old one holds layout.size() valid
                // bytes and is freed after the copy (by the allocator that made it).
                unsafe {
                    let q = self.alloc(to);
                    if !q.is_null() {
                        std::ptr::copy_nonoverlapping(ptr, q, layout.size().min(new));
                        self.dealloc(ptr, layout);
                    }
                    return q;
                }
            }
        }
        // SAFETY: the caller's contract, passed on (neither block is the arena's).
        unsafe { std::alloc::System.realloc(ptr, layout, new) }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_accepts_the_settings() {
        assert!(super::tune_allocator());
    }

    /// The arena's behaviour, in one test: the test binary's own allocator is the system's, so
    /// only this test uses the arena, and its addresses are predictable.
    #[test]
    #[cfg(target_os = "linux")]
    fn the_arena_reuses_merges_zeroes_and_keeps_blocks_apart() {
        use super::{BigBlocks, arena};
        use std::alloc::{GlobalAlloc, Layout};
        let a = BigBlocks;
        let mb = 1usize << 20;
        let l = |n: usize| Layout::from_size_align(n, 64).unwrap();
        let bytes = |p: *mut u8, n: usize| unsafe { std::slice::from_raw_parts(p, n) };
        unsafe {
            let p = a.alloc(l(3 * mb));
            let q = a.alloc(l(2 * mb));
            assert!(arena::owns(p) && arena::owns(q));
            assert_eq!(p as usize % 4096, 0);
            assert_eq!(
                q as usize - p as usize,
                3 * mb,
                "blocks are laid end to end"
            );
            std::ptr::write_bytes(p, 0xab, 3 * mb);
            std::ptr::write_bytes(q, 0xcd, 2 * mb);
            a.dealloc(p, l(3 * mb));
            // A smaller block asked for zeroed fits in p's pages: the same address, cleared.
            let r = a.alloc_zeroed(l(2 * mb + 5));
            assert_eq!(r, p);
            assert!(bytes(r, 2 * mb + 5).iter().all(|&b| b == 0));
            assert!(bytes(q, 2 * mb).iter().all(|&b| b == 0xcd), "q untouched");
            // r and q freed merge with the rest of p's range: 5 MB fit at p, and the arena's
            // high-water mark has not moved.
            a.dealloc(r, l(2 * mb + 5));
            a.dealloc(q, l(2 * mb));
            let high = BigBlocks::stats().0;
            let s = a.alloc(l(5 * mb));
            assert_eq!(s, p);
            assert_eq!(BigBlocks::stats().0, high);
            // Best fit: of two free ranges, the smaller one that holds the block.
            let t = a.alloc(l(mb));
            let u = a.alloc(l(2 * mb));
            let v = a.alloc(l(mb));
            a.dealloc(s, l(5 * mb));
            a.dealloc(u, l(2 * mb));
            let w = a.alloc(l(2 * mb));
            assert_eq!(w, u, "the 2 MB range, not the 5 MB one");
            // realloc keeps the contents, to and from the system allocator too.
            std::ptr::write_bytes(w, 7, 2 * mb);
            let w = a.realloc(w, l(2 * mb), 6 * mb);
            assert!(bytes(w, 2 * mb).iter().all(|&b| b == 7));
            let small = a.realloc(w, l(6 * mb), 100);
            assert!(!arena::owns(small), "small blocks are the system's");
            assert!(bytes(small, 100).iter().all(|&b| b == 7));
            let big = a.realloc(small, l(100), 3 * mb);
            assert!(arena::owns(big) && bytes(big, 100).iter().all(|&b| b == 7));
            // Given back, free pages read as zero; a block on them is not cleared again.
            std::ptr::write_bytes(big, 9, 3 * mb);
            a.dealloc(big, l(3 * mb));
            super::release_free_memory();
            let z = a.alloc(l(3 * mb));
            assert!(bytes(z, 3 * mb).iter().all(|&b| b == 0));
            for (p, n) in [(z, 3 * mb), (t, mb), (v, mb)] {
                a.dealloc(p, l(n));
            }
            assert_eq!(BigBlocks::stats().1, 0, "no live block left");
            assert_eq!(BigBlocks::stats().2, 0, "all merged into the top");

            // A seeded random sequence: live blocks never overlap and keep their contents.
            let mut seed = 0x2545_f491_4f6c_dd1du64;
            let mut next = |m: u64| {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                seed % m
            };
            let mut live: Vec<(*mut u8, usize, u8)> = Vec::new();
            for step in 0..2000 {
                if live.len() < 24 && (live.is_empty() || next(3) > 0) {
                    let n = mb + next(7 * mb as u64) as usize;
                    let zero = next(2) == 0;
                    let p = if zero {
                        a.alloc_zeroed(l(n))
                    } else {
                        a.alloc(l(n))
                    };
                    assert!(!p.is_null());
                    if zero {
                        assert!(bytes(p, n).iter().all(|&b| b == 0), "step {step}: zeroed");
                    }
                    let tag = (step % 251) as u8;
                    std::ptr::write_bytes(p, tag, n);
                    for &(o, m, _) in &live {
                        let (a0, a1, b0, b1) =
                            (p as usize, p as usize + n, o as usize, o as usize + m);
                        assert!(a1 <= b0 || b1 <= a0, "step {step}: blocks overlap");
                    }
                    live.push((p, n, tag));
                } else {
                    let (p, n, tag) = live.swap_remove(next(live.len() as u64) as usize);
                    let b = bytes(p, n);
                    assert!(
                        b[0] == tag && b[n / 2] == tag && b[n - 1] == tag,
                        "step {step}"
                    );
                    a.dealloc(p, l(n));
                }
                if step % 500 == 499 {
                    super::release_free_memory();
                }
            }
            for (p, n, _) in live {
                a.dealloc(p, l(n));
            }
            assert_eq!(BigBlocks::stats().1, 0);
        }
    }
}
