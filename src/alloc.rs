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

/// Returns freed heap memory to the system (glibc's `malloc_trim`; nothing elsewhere). With
/// [`tune_allocator`] freed buffers stay in the process, so code that is about to make one large
/// allocation after many small ones (Sinkhorn's matrix after the network) calls this first, and
/// the peak memory is the larger of the two phases instead of their sum.
pub fn release_free_memory() {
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

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_accepts_the_settings() {
        assert!(super::tune_allocator());
    }
}
