//! Who may touch a pipeline's files: its owner only, by default.
//!
//! iceoryx2 0.10 (without its `dev_permissions` feature) creates a namespace's shared-memory segments
//! (frames, features, action chunks; their management and connection segments) and event sockets
//! mode `0600`, its static service and node files `0400`, and its folders `0750` — except one: the
//! 16-byte node counter `<prefix>node.<version>.global_mgmt` in `/dev/shm`, which it opens with
//! global access (`0666`) so that every user's nodes can count on it. Two gaps remain for a user who
//! shares the machine, and this module closes them:
//!
//! - **The runtime folder** (`$R3DP_RUNTIME_DIR`, default `<tmp>/r3dp-<uid>`) holds the event sockets and
//!   service files. If another user created it, or it is writable by group or others, that user
//!   could replace sockets and service descriptions: [`check_private_dir`] refuses it at start-up
//!   with a clear error, and [`create_private_dir`] creates missing folders `0700`.
//! - **The node counter** carries no data, but a writable one lets another user disturb node ids:
//!   [`restrict_node_counter`] makes it `0600` once our node exists (another user who opened it
//!   before keeps that handle; the counter still carries no frames).
//!
//! A deliberate multi-user set-up (several users' processes in one pipeline) builds with the
//! `shared-access` feature of this crate: iceoryx2's `dev_permissions` then opens every resource to
//! every user, and these checks are off.

use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::Path;

/// Whether this build lets other users into a pipeline (the `shared-access` feature).
pub const SHARED_ACCESS: bool = cfg!(feature = "shared-access");

/// Why a runtime folder is not private: `None` if it is a real folder owned by this user and not
/// writable by group or others.
pub fn check_private_dir(dir: &Path) -> Option<String> {
    let m = match std::fs::symlink_metadata(dir) {
        Ok(m) => m,
        Err(e) => return Some(format!("{}: {e}", dir.display())),
    };
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    if m.file_type().is_symlink() {
        Some(format!(
            "{} is a symbolic link; the runtime folder must be a real folder",
            dir.display()
        ))
    } else if !m.is_dir() {
        Some(format!("{} is not a folder", dir.display()))
    } else if m.uid() != me {
        Some(format!(
            "{} belongs to uid {}, not to this user (uid {me}): that user could replace the \
             pipeline's sockets",
            dir.display(),
            m.uid()
        ))
    } else if m.mode() & 0o022 != 0 {
        Some(format!(
            "{} is writable by group or others (mode {:03o}): they could replace the pipeline's \
             sockets",
            dir.display(),
            m.mode() & 0o777
        ))
    } else {
        None
    }
}

/// Creates `dir` and its missing parents mode `0700`, then checks that `dir` and the runtime folder
/// above it (`base`) are private ([`check_private_dir`]). The error says what to do.
pub fn create_private_dir(base: &Path, dir: &Path) -> Result<(), String> {
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .map_err(|e| {
            format!(
                "cannot create the runtime folder {}: {e} (set R3DP_RUNTIME_DIR to a writable \
                 folder)",
                dir.display()
            )
        })?;
    if SHARED_ACCESS {
        return Ok(());
    }
    // A sticky shared parent (R3DP_RUNTIME_DIR=/tmp) is fine: no one else can rename or remove
    // our folder in it, and our own folder is checked.
    let sticky = std::fs::symlink_metadata(base)
        .is_ok_and(|m| m.is_dir() && !m.file_type().is_symlink() && m.mode() & 0o1000 != 0);
    let checked: &[&Path] = if sticky { &[dir] } else { &[base, dir] };
    for d in checked {
        if let Some(why) = check_private_dir(d) {
            return Err(format!(
                "{why}; remove it, or set R3DP_RUNTIME_DIR to a folder only you can write \
                 (a multi-user pipeline is the `shared-access` build, README § Security)"
            ));
        }
    }
    Ok(())
}

/// Makes the namespace's node counter (`/dev/shm/<prefix>node.*.global_mgmt`) owner-only if this
/// user owns it; returns the counters owned by another user (a warning for the caller).
pub fn restrict_node_counter(shm_prefix: &str) -> Vec<String> {
    let mut foreign = Vec::new();
    if SHARED_ACCESS {
        return foreign;
    }
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return foreign;
    };
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if !(name.starts_with(shm_prefix) && name.ends_with(".global_mgmt")) {
            continue;
        }
        let Ok(m) = std::fs::symlink_metadata(e.path()) else {
            continue;
        };
        if m.uid() != me {
            foreign.push(format!("{} (uid {})", e.path().display(), m.uid()));
        } else if m.mode() & 0o077 != 0 {
            let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
        }
    }
    foreign
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_runtime_folder_others_can_write_or_a_link_is_refused() {
        let t = std::env::temp_dir().join(format!("r3dp-access-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&t);
        let dir = t.join("ns");
        create_private_dir(&t, &dir).unwrap();
        assert_eq!(
            std::fs::metadata(&dir).unwrap().mode() & 0o777,
            0o700,
            "created owner-only"
        );
        assert_eq!(check_private_dir(&dir), None);
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
        let why = check_private_dir(&dir).unwrap();
        assert!(
            why.contains("writable by group or others (mode 777)"),
            "{why}"
        );
        if !SHARED_ACCESS {
            let e = create_private_dir(&t, &dir).unwrap_err();
            assert!(e.contains("R3DP_RUNTIME_DIR"), "{e}");
        }
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o750)).unwrap();
        assert_eq!(
            check_private_dir(&dir),
            None,
            "group may read names, not write"
        );
        // A sticky, world-writable parent (like /tmp) is accepted; our folder in it is checked.
        std::fs::set_permissions(&t, std::fs::Permissions::from_mode(0o1777)).unwrap();
        create_private_dir(&t, &dir).unwrap();
        std::fs::set_permissions(&t, std::fs::Permissions::from_mode(0o777)).unwrap();
        if !SHARED_ACCESS {
            assert!(
                create_private_dir(&t, &dir).is_err(),
                "a writable, non-sticky parent"
            );
        }
        std::fs::set_permissions(&t, std::fs::Permissions::from_mode(0o700)).unwrap();
        let link = t.join("link");
        std::os::unix::fs::symlink(&dir, &link).unwrap();
        assert!(check_private_dir(&link).unwrap().contains("symbolic link"));
        assert!(check_private_dir(&t.join("missing")).is_some());
        let _ = std::fs::remove_dir_all(&t);
    }
}
