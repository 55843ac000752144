//! Room in `/dev/shm`: a new publisher's data segment is reserved in full as it is created.
//!
//! iceoryx2 sizes a publisher's segment for its worst case (every chunk any subscriber could hold)
//! and tmpfs allocates pages on first touch. A `/dev/shm` too small for the pipeline therefore does
//! not fail at start-up: it kills the service with SIGBUS the first time a chunk beyond the room is
//! written (seen with a 64 KiB `/dev/shm`: the camera printed `ready`, then died of a bus error).
//! `posix_fallocate` on the new segment turns that into an error while the publisher is created,
//! naming the stream and the room it needs. The price: the segments' full size is committed in tmpfs
//! (52 MiB for the default pipeline, `perf/results/memory.md`), not only the chunks touched.

use crate::Error;
use std::os::fd::AsRawFd as _;
use std::path::{Path, PathBuf};

/// Where iceoryx2 (POSIX `shm_open`) keeps its segments on Linux.
pub(crate) const SHM_DIR: &str = "/dev/shm";

/// The data segments (`*.data`) of a namespace's shared-memory prefix now.
pub(crate) fn data_segments(prefix: &str) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            name.starts_with(prefix) && name.ends_with(".data")
        })
        .map(|e| e.path())
        .collect()
}

/// Bytes an unprivileged writer can still allocate in `dir`'s file system.
pub(crate) fn free_bytes(dir: &Path) -> u64 {
    let Ok(c) = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()) else {
        return 0;
    };
    // SAFETY: statvfs writes into the zeroed struct we own; the path is a valid C string.
    unsafe {
        let mut s: libc::statvfs = std::mem::zeroed();
        if libc::statvfs(c.as_ptr(), &mut s) != 0 {
            return 0;
        }
        (s.f_bavail as u64).saturating_mul(s.f_frsize as u64)
    }
}

/// Allocates every page of the data segments that appeared since `before` (the publisher of
/// `service` just created them), or says how much room they need.
pub(crate) fn reserve_new(service: &str, prefix: &str, before: &[PathBuf]) -> Result<(), Error> {
    for path in data_segments(prefix) {
        if before.contains(&path) {
            continue;
        }
        let file = match std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&path)
        {
            Ok(f) => f,
            // Removed meanwhile (a dying process's segment): nothing to reserve.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(Error::io(service, "open its shared-memory segment", e)),
        };
        let len = file
            .metadata()
            .map_err(|e| Error::io(service, "stat its shared-memory segment", e))?
            .len();
        if len == 0 {
            // Another process's segment, created but not sized yet (iceoryx2 creates, then
            // truncates): its own publisher reserves it.
            continue;
        }
        let free = free_bytes(Path::new(SHM_DIR));
        // SAFETY: fallocate on a file descriptor we own, within the file's length.
        let rc = unsafe { libc::posix_fallocate(file.as_raw_fd(), 0, len as libc::off_t) };
        if rc != 0 && rc != libc::ENOSPC && rc != libc::EFBIG {
            return Err(Error::io(
                service,
                "reserve its shared-memory segment",
                std::io::Error::from_raw_os_error(rc),
            ));
        }
        if rc != 0 {
            return Err(Error::ShmTooSmall {
                service: service.to_owned(),
                segment: path.display().to_string(),
                needed: len,
                free,
                source: std::io::Error::from_raw_os_error(rc),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dev_shm_reports_free_room_and_a_missing_folder_none() {
        assert!(free_bytes(Path::new(SHM_DIR)) > 0);
        assert_eq!(free_bytes(Path::new("/nonexistent-r3dp-dir")), 0);
    }

    #[test]
    fn a_segment_that_existed_before_is_left_alone() {
        let prefix = format!("r3dptest{}_", std::process::id());
        let path = Path::new(SHM_DIR).join(format!("{prefix}x.data"));
        std::fs::write(&path, b"").unwrap();
        let before = data_segments(&prefix);
        assert_eq!(before, vec![path.clone()]);
        reserve_new("test", &prefix, &before).unwrap();
        // A new sparse file is allocated in full.
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(1 << 20).unwrap();
        drop(f);
        reserve_new("test", &prefix, &[]).unwrap();
        use std::os::unix::fs::MetadataExt as _;
        let blocks = std::fs::metadata(&path).unwrap().blocks();
        std::fs::remove_file(&path).unwrap();
        assert!(blocks * 512 >= 1 << 20, "{blocks} blocks allocated");
    }
}
