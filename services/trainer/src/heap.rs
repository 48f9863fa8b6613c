//! The process's heap, kept between training steps.
//!
//! glibc's malloc serves a large block (over a threshold that starts at 128 KiB and grows to at
//! most 32 MiB) with a fresh `mmap`, and hands freed memory at the top of its heap back to the
//! kernel once more than 128 KiB of it is free. A training step allocates and frees the same
//! megabytes of activations and gradients every step, so by default each step gets them as
//! fresh pages, zero-filled and faulted in one by one — in a virtual machine, where a page fault
//! is expensive, a large part of the step (docs/benchmarks.md, "The stem on LibTorch, and the
//! heap between steps").
//! [`keep_freed_memory`] raises both thresholds, so that the step reuses what the last one freed;
//! the process keeps its peak heap, as PyTorch's GPU caching allocator keeps its peak.

/// Blocks up to this size come from the heap rather than their own `mmap` (glibc's largest
/// heap-served size on 64-bit machines).
pub const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory at the top of the heap is handed back to the kernel only beyond this.
pub const TRIM_THRESHOLD: i32 = 1 << 30;
/// Set to `default` to leave glibc's thresholds as they are (measurements, a small RSS).
pub const ENV: &str = "MILES_TRAINER_HEAP";

/// The same settings as `GLIBC_TUNABLES`, for a child process (the PyTorch peer of `bench
/// --compare` runs with the allocator this process runs with).
pub fn glibc_tunables() -> String {
    format!(
        "glibc.malloc.mmap_threshold={MMAP_THRESHOLD}:glibc.malloc.trim_threshold={TRIM_THRESHOLD}"
    )
}

/// Whether [`ENV`] leaves the thresholds to [`keep_freed_memory`].
pub fn enabled() -> bool {
    std::env::var(ENV).map_or(true, |v| !v.eq_ignore_ascii_case("default"))
}

/// Raises glibc's mmap and trim thresholds (see the module's doc) unless [`ENV`] says
/// `default`; returns whether they were set. Call first in `main`, before threads start and
/// before the large allocations it is for. Elsewhere than glibc, a no-op that returns false.
pub fn keep_freed_memory() -> bool {
    if !enabled() {
        return false;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: `mallopt` changes two of the allocator's parameters; it takes its own lock.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// glibc accepts both thresholds (it refuses an mmap threshold above its largest
    /// heap-served size), and a child process is given the same two.
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_both_thresholds() {
        if !enabled() {
            return; // MILES_TRAINER_HEAP=default in this environment: nothing to set.
        }
        assert!(keep_freed_memory());
        let t = glibc_tunables();
        assert!(t.contains("mmap_threshold=33554432") && t.contains("trim_threshold=1073741824"));
    }
}
