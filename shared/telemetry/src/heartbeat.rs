//! The service heartbeat: what every stage writes to `<out>/health/<stage>.json` about twice a second,
//! and what the supervisor (hang detection, run report) and the perf tools read back.
//!
//! The file is one flat JSON object:
//!
//! ```json
//! {"stage":"policy","pid":4242,"t_ns":123456789,"uptime_s":12.5,"produced":100,"rejected":0,
//!  "deadline_misses":1,"dropped":0,
//!  "rss_kib":1024,"peak_rss_kib":2048,"anon_kib":900,"shmem_kib":24,"shm_mapped_kib":0,"shm_resident_kib":0,
//!  "start_rss_kib":…, "warm_rss_kib":…}
//! ```
//!
//! The three memory samples are flattened with the prefixes `""` (now), `start_` and `warm_`; a sample
//! that is absent (not Linux, not warm yet) leaves its keys out. Unknown keys are ignored, so a newer
//! writer stays readable by an older reader; the identity and counter fields are required.

use crate::{Error, Memory};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One heartbeat of a service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// Stage name (the file's stem).
    pub stage: String,
    /// Process id of the service.
    pub pid: u32,
    /// When it was written, CLOCK_MONOTONIC ns.
    pub t_ns: u64,
    /// Seconds since the service started.
    pub uptime_s: f64,
    /// Outputs published.
    pub produced: u64,
    /// Inputs rejected (invalid or mismatched).
    pub rejected: u64,
    /// Outputs that missed their deadline.
    pub deadline_misses: u64,
    /// Inputs dropped (overwritten before they were read).
    pub dropped: u64,
    /// Memory now (keys `rss_kib`, …).
    #[serde(flatten)]
    pub memory: Option<Memory>,
    /// Memory once the service was ready (keys `start_rss_kib`, …).
    #[serde(flatten, with = "start")]
    pub memory_start: Option<Memory>,
    /// Memory after the warm-up (keys `warm_rss_kib`, …).
    #[serde(flatten, with = "warm")]
    pub memory_warm: Option<Memory>,
}

impl Heartbeat {
    /// Writes the heartbeat to `path` atomically (a reader never sees a partial file).
    pub fn write(&self, path: &Path) -> Result<(), Error> {
        let json = serde_json::to_string(self).expect("a heartbeat always serialises");
        crate::write_atomic(path, json.as_bytes())
    }

    /// Reads a heartbeat file; the error names the file.
    pub fn read(path: &Path) -> Result<Self, Error> {
        let err = |why: String| Error::Read {
            path: path.display().to_string(),
            why,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        serde_json::from_str(&text).map_err(|e| err(format!("not a heartbeat: {e}")))
    }

    /// The heartbeat in `health_dir` (the first `*.json` file, in directory order), if one is
    /// there and readable.
    pub fn read_dir(health_dir: &Path) -> Option<Self> {
        std::fs::read_dir(health_dir)
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .find(|p| p.extension().is_some_and(|x| x == "json"))
            .and_then(|p| Self::read(&p).ok())
    }
}

/// A [`Memory`] with prefixed keys, for flattening into the heartbeat object.
macro_rules! prefixed_memory {
    ($module:ident, $wire:ident { $($field:ident: $key:literal),* $(,)? }) => {
        #[derive(Serialize, Deserialize)]
        struct $wire {
            $(#[serde(rename = $key)] $field: u64,)*
        }

        mod $module {
            use super::{$wire, Memory};
            use serde::{Deserialize, Deserializer, Serialize, Serializer};

            pub fn serialize<S: Serializer>(m: &Option<Memory>, s: S) -> Result<S::Ok, S::Error> {
                m.map(|m| $wire { $($field: m.$field,)* }).serialize(s)
            }

            pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Memory>, D::Error> {
                Ok(Option::<$wire>::deserialize(d)?.map(|w| Memory { $($field: w.$field,)* }))
            }
        }
    };
}

prefixed_memory!(
    start,
    StartMemory {
        rss_kib: "start_rss_kib",
        peak_rss_kib: "start_peak_rss_kib",
        anon_kib: "start_anon_kib",
        shmem_kib: "start_shmem_kib",
        shm_mapped_kib: "start_shm_mapped_kib",
        shm_resident_kib: "start_shm_resident_kib",
    }
);

prefixed_memory!(
    warm,
    WarmMemory {
        rss_kib: "warm_rss_kib",
        peak_rss_kib: "warm_peak_rss_kib",
        anon_kib: "warm_anon_kib",
        shmem_kib: "warm_shmem_kib",
        shm_mapped_kib: "warm_shm_mapped_kib",
        shm_resident_kib: "warm_shm_resident_kib",
    }
);

#[cfg(test)]
mod tests {
    use super::*;

    fn mem(base: u64) -> Memory {
        Memory {
            rss_kib: base,
            peak_rss_kib: base + 1,
            anon_kib: base + 2,
            shmem_kib: base + 3,
            shm_mapped_kib: base + 4,
            shm_resident_kib: base + 5,
        }
    }

    fn beat() -> Heartbeat {
        Heartbeat {
            stage: "fast_encoder".into(),
            pid: 4242,
            t_ns: 123_456_789_012,
            uptime_s: 12.5,
            produced: 100,
            rejected: 2,
            deadline_misses: 3,
            dropped: 4,
            memory: Some(mem(1000)),
            memory_start: Some(mem(500)),
            memory_warm: None,
        }
    }

    #[test]
    fn round_trip_through_a_file() {
        let dir = std::env::temp_dir().join(format!("r3dp-heartbeat-rt-{}", std::process::id()));
        let health = dir.join("health");
        let path = health.join("fast_encoder.json");
        let b = beat();
        b.write(&path).unwrap();
        assert_eq!(Heartbeat::read(&path).unwrap(), b);
        assert_eq!(Heartbeat::read_dir(&health), Some(b.clone()));
        // The flat keys the supervisor and perf tools read.
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(v["t_ns"], 123_456_789_012u64);
        assert_eq!(v["rss_kib"], 1000);
        assert_eq!(v["start_rss_kib"], 500);
        assert_eq!(v["start_shm_resident_kib"], 505);
        assert!(v.get("warm_rss_kib").is_none(), "{v}");
        assert!(Heartbeat::read_dir(&dir.join("nothing-here")).is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_format_written_by_the_stages_today_reads() {
        let text = r#"{"stage":"policy","pid":7,"t_ns":99,"uptime_s":0.5,"produced":1,"rejected":0,"deadline_misses":0,"dropped":0,"rss_kib":10,"peak_rss_kib":11,"anon_kib":1,"shmem_kib":2,"shm_mapped_kib":3,"shm_resident_kib":4,"warm_rss_kib":20,"warm_peak_rss_kib":21,"warm_anon_kib":1,"warm_shmem_kib":2,"warm_shm_mapped_kib":3,"warm_shm_resident_kib":4,"a_future_field":true}"#;
        let b: Heartbeat = serde_json::from_str(text).unwrap();
        assert_eq!((b.pid, b.t_ns, b.produced), (7, 99, 1));
        assert_eq!(b.memory.map(|m| m.peak_rss_kib), Some(11));
        assert_eq!(b.memory_start, None);
        assert_eq!(b.memory_warm.map(|m| m.rss_kib), Some(20));
    }

    #[test]
    fn a_missing_counter_is_an_error_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("r3dp-heartbeat-bad-{}", std::process::id()));
        let path = dir.join("policy.json");
        let mut v = serde_json::to_value(beat()).unwrap();
        v.as_object_mut().unwrap().remove("dropped");
        crate::write_atomic(&path, v.to_string().as_bytes()).unwrap();
        let e = Heartbeat::read(&path).unwrap_err().to_string();
        assert!(
            e.contains(&path.display().to_string()) && e.contains("dropped"),
            "{e}"
        );
        // A folder whose only heartbeat is unreadable has none.
        assert!(Heartbeat::read_dir(&dir).is_none());
        let missing = dir.join("gone.json");
        let e = Heartbeat::read(&missing).unwrap_err().to_string();
        assert!(e.contains("gone.json"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
