//! A process's memory as the kernel accounts it, for heartbeats and the perf report.
//!
//! Resident set from `/proc/self/status`; shared memory both as the kernel's `RssShmem` (resident
//! shmem pages, iceoryx2's segments included) and, from `/proc/self/smaps`, the size and residency of
//! the `/dev/shm` mappings whose name starts with a given prefix — the iceoryx2 segments of one
//! namespace. Linux only: elsewhere [`Memory::sample`] returns `None`.

/// One sample, KiB. Serialises as a flat object of its fields (`rss_kib`, …).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Memory {
    /// Resident set now (`VmRSS`).
    pub rss_kib: u64,
    /// Peak resident set since start (`VmHWM`).
    pub peak_rss_kib: u64,
    /// Private anonymous pages (`RssAnon`): heap, stacks, model weights.
    pub anon_kib: u64,
    /// Resident shared-memory pages (`RssShmem`).
    pub shmem_kib: u64,
    /// Total size of the mapped `/dev/shm/<prefix>*` segments.
    pub shm_mapped_kib: u64,
    /// Resident part of those mappings.
    pub shm_resident_kib: u64,
}

impl Memory {
    /// Samples this process; `shm_prefix` selects the `/dev/shm` segments counted in
    /// [`Memory::shm_mapped_kib`] (empty: none).
    pub fn sample(shm_prefix: &str) -> Option<Self> {
        let status = std::fs::read_to_string("/proc/self/status").ok()?;
        let mut m = Self::from_status(&status)?;
        if !shm_prefix.is_empty()
            && let Ok(smaps) = std::fs::read_to_string("/proc/self/smaps")
        {
            (m.shm_mapped_kib, m.shm_resident_kib) = shm_mappings(&smaps, shm_prefix);
        }
        Some(m)
    }

    /// Parses the `Vm*`/`Rss*` lines of a `/proc/<pid>/status` text.
    fn from_status(text: &str) -> Option<Self> {
        let field = |name: &str| {
            text.lines()
                .find_map(|l| l.strip_prefix(name)?.strip_prefix(':'))
                .and_then(kib)
        };
        Some(Self {
            rss_kib: field("VmRSS")?,
            peak_rss_kib: field("VmHWM")?,
            anon_kib: field("RssAnon").unwrap_or(0),
            shmem_kib: field("RssShmem").unwrap_or(0),
            shm_mapped_kib: 0,
            shm_resident_kib: 0,
        })
    }
}

/// `"   1234 kB"` → 1234.
fn kib(v: &str) -> Option<u64> {
    v.trim().strip_suffix("kB")?.trim().parse().ok()
}

/// Sums `Size` and `Rss` of the smaps entries mapping `/dev/shm/<prefix>*`.
fn shm_mappings(smaps: &str, prefix: &str) -> (u64, u64) {
    let want = format!("/dev/shm/{prefix}");
    let (mut size, mut rss, mut inside) = (0, 0, false);
    for line in smaps.lines() {
        // A mapping header: `start-end perms offset dev inode [path]`; its first field has a '-'
        // and no ':' (the `Key: value` lines that follow all have one).
        let first = line.split_whitespace().next().unwrap_or_default();
        if first.contains('-') && !first.contains(':') {
            inside = line
                .split_whitespace()
                .nth(5)
                .is_some_and(|p| p.starts_with(&want));
        } else if inside {
            if let Some(v) = line.strip_prefix("Size:") {
                size += kib(v).unwrap_or(0);
            } else if let Some(v) = line.strip_prefix("Rss:") {
                rss += kib(v).unwrap_or(0);
            }
        }
    }
    (size, rss)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_fields_are_read_in_kib() {
        let text = "Name:\tx\nVmHWM:\t  2048 kB\nVmRSS:\t  1024 kB\nRssAnon:\t 900 kB\nRssFile:\t 100 kB\nRssShmem:\t  24 kB\n";
        let m = Memory::from_status(text).unwrap();
        assert_eq!(
            (m.rss_kib, m.peak_rss_kib, m.anon_kib, m.shmem_kib),
            (1024, 2048, 900, 24)
        );
        assert!(Memory::from_status("Name:\tx\n").is_none());
    }

    #[test]
    fn only_the_prefixed_shm_mappings_count() {
        let smaps = "\
7f00-7f10 rw-s 00000000 00:1a 12 /dev/shm/r3dpabc_frames.data
Size:               4096 kB
Rss:                1024 kB
7f10-7f20 rw-s 00000000 00:1a 13 /dev/shm/other_segment
Size:               8192 kB
Rss:                8192 kB
7f20-7f30 r-xp 00000000 08:01 14 /usr/lib/libc.so
Size:                100 kB
Rss:                 100 kB
7f30-7f40 rw-s 00000000 00:1a 15 /dev/shm/r3dpabc_r3df.data
Size:                 64 kB
Rss:                  64 kB
";
        assert_eq!(shm_mappings(smaps, "r3dpabc_"), (4160, 1088));
    }

    #[test]
    fn this_process_can_be_sampled() {
        let m = Memory::sample("").expect("Linux /proc");
        assert!(m.rss_kib > 0 && m.peak_rss_kib >= m.rss_kib);
    }
}
