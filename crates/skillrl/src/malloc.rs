//! The C allocator's settings for skillrl's processes: training allocates and frees buffers of
//! megabytes every step, which glibc's defaults hand back to the kernel and fault in again.
//!
//! # Why
//!
//! glibc serves a large request with a fresh `mmap` (above its dynamic threshold, 128 KiB to
//! 32 MiB) and trims the heap's free top back to the kernel, so each training step pays page
//! faults for the same sizes as the last one: `perf record` of the VAE step puts the kernel's
//! fault path at about 12% of it. Serving those requests from the heap and keeping what is
//! freed there took the step from 919/942/1005 ms to 796/819/811 ms (`scripts/bench/ab.sh 3`,
//! medians of 6 calls per round), for 8% more peak memory (287 against 265 MB); the other
//! stages of `benches/stages.rs` did not change beyond this VM's noise. Raising only the trim
//! threshold made the step slower (1171–1236 ms against 950–1123, through `GLIBC_TUNABLES`).

/// Largest request served from the heap rather than by its own `mmap`.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: i32 = 1 << 30;

/// Makes glibc keep freed memory for the next allocation (see the module docs). Call it first
/// thing in `main`. Returns whether the allocator took both settings: false elsewhere than glibc
/// on Linux, where it does nothing.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters (under the allocator's own lock); glibc
    // rejects, and leaves unchanged, a value it does not accept.
    unsafe {
        let mmap = libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        let trim = libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        mmap == 1 && trim == 1
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}

#[cfg(test)]
mod tests {
    /// glibc caps the mmap threshold in some versions; a rejected value would make the setting
    /// silently do nothing.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn glibc_takes_both_settings() {
        assert!(super::keep_freed_memory());
    }
}
