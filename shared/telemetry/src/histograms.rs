//! Per-stage HDR histograms, mergeable across processes.

use crate::Error;
use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::{Deserializer, Serializer, V2DeflateSerializer};
use std::collections::BTreeMap;
use std::time::Duration;

/// Highest recordable value: 10 minutes in ns (or that many counts); larger values saturate to it.
const MAX_NS: u64 = 600 * 1_000_000_000;
/// Significant decimal digits kept (0.1 % relative error).
const SIGFIG: u8 = 3;

fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_NS, SIGFIG).expect("static bounds are valid")
}

/// What the values of one histogram are.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
pub enum Unit {
    /// Durations in nanoseconds ([`Histograms::record_ns`], [`Histograms::record`]).
    #[default]
    #[serde(rename = "ns")]
    Nanoseconds,
    /// Plain counts, e.g. frames skipped ([`Histograms::record_count`]).
    #[serde(rename = "count")]
    Count,
}

impl Unit {
    /// `"ns"` or `"count"`, as stored in JSON and CSV.
    pub fn as_str(self) -> &'static str {
        match self {
            Unit::Nanoseconds => "ns",
            Unit::Count => "count",
        }
    }
}

impl std::fmt::Display for Unit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone)]
struct Stage {
    unit: Unit,
    h: Histogram<u64>,
}

/// One HDR histogram per name, each with its [`Unit`] (nanoseconds or counts), kept sorted by name.
#[derive(Debug, Clone, Default)]
pub struct Histograms {
    stages: BTreeMap<String, Stage>,
}

/// Percentiles of one histogram.
///
/// The `*_ns` fields hold raw values in the histogram's [`Summary::unit`]: nanoseconds for
/// [`Unit::Nanoseconds`], plain counts for [`Unit::Count`] (the names predate counts).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Stage name.
    pub stage: String,
    /// What the values are.
    pub unit: Unit,
    /// Samples recorded.
    pub count: u64,
    /// Median.
    pub p50_ns: u64,
    /// 90th percentile.
    pub p90_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p999_ns: u64,
    /// Largest value.
    pub max_ns: u64,
    /// Arithmetic mean (what the paper reports).
    pub mean_ns: f64,
}

/// Version 1: every stage in ns, `stages` maps names to base64 histograms.
#[derive(serde::Deserialize)]
struct WireV1 {
    unit: String,
    stages: BTreeMap<String, String>,
}

/// Version 2: the unit per stage.
#[derive(serde::Serialize, serde::Deserialize)]
struct WireV2 {
    format: String,
    stages: BTreeMap<String, WireStage>,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct WireStage {
    unit: Unit,
    /// base64 of the V2-deflate HdrHistogram encoding.
    hdr: String,
}

#[derive(serde::Deserialize)]
struct WireFormat {
    format: String,
}

const FORMAT_V1: &str = "r3dp.histograms.v1";
const FORMAT: &str = "r3dp.histograms.v2";

fn decode_hdr(name: &str, b64: &str) -> Result<Histogram<u64>, Error> {
    let bytes = B64
        .decode(b64.as_bytes())
        .map_err(|e| Error::Decode(format!("stage {name:?}: base64: {e}")))?;
    Deserializer::new()
        .deserialize(&mut bytes.as_slice())
        .map_err(|e| Error::Decode(format!("stage {name:?}: {e:?}")))
}

impl Histograms {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// The histogram `name` for values of `unit`, created on first use. Asking for an existing
    /// histogram in another unit is a programming error: it panics in debug builds and, in release
    /// builds, keeps the histogram's first unit (the value is recorded into it as it is).
    fn slot(&mut self, name: &str, unit: Unit) -> &mut Histogram<u64> {
        if !self.stages.contains_key(name) {
            self.stages.insert(
                name.to_owned(),
                Stage {
                    unit,
                    h: new_histogram(),
                },
            );
        }
        let s = self.stages.get_mut(name).expect("inserted above");
        debug_assert_eq!(
            s.unit, unit,
            "histogram {name:?} holds {} values; recording {} into it",
            s.unit, unit
        );
        &mut s.h
    }

    /// Records `ns` for `stage` (0 counts as 1 ns; values past 10 min saturate).
    pub fn record_ns(&mut self, stage: &str, ns: u64) {
        self.slot(stage, Unit::Nanoseconds)
            .saturating_record(ns.clamp(1, MAX_NS));
    }

    /// Records a duration for `stage`.
    pub fn record(&mut self, stage: &str, d: Duration) {
        self.record_ns(stage, u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
    }

    /// Records the count `n` (0 included) for `name`, a [`Unit::Count`] histogram.
    pub fn record_count(&mut self, name: &str, n: u64) {
        self.slot(name, Unit::Count)
            .saturating_record(n.min(MAX_NS));
    }

    /// The histogram of `stage`, if anything was recorded.
    pub fn get(&self, stage: &str) -> Option<&Histogram<u64>> {
        self.stages.get(stage).map(|s| &s.h)
    }

    /// The unit of `stage`, if anything was recorded.
    pub fn unit(&self, stage: &str) -> Option<Unit> {
        self.stages.get(stage).map(|s| s.unit)
    }

    /// Stage names, sorted.
    pub fn stages(&self) -> impl Iterator<Item = &str> {
        self.stages.keys().map(String::as_str)
    }

    /// Adds every stage of `other` into this set (stages with the same name are summed). Two
    /// histograms of the same name in different units do not merge: the set is left unchanged.
    pub fn merge(&mut self, other: &Histograms) -> Result<(), Error> {
        for (name, theirs) in &other.stages {
            if let Some(mine) = self.stages.get(name)
                && mine.unit != theirs.unit
            {
                return Err(Error::Merge {
                    stage: name.clone(),
                    why: format!(
                        "units differ ({} here, {} in the other set)",
                        mine.unit, theirs.unit
                    ),
                });
            }
        }
        for (name, theirs) in &other.stages {
            let mine = self.stages.entry(name.clone()).or_insert_with(|| Stage {
                unit: theirs.unit,
                h: new_histogram(),
            });
            mine.h.add(&theirs.h).map_err(|e| Error::Merge {
                stage: name.clone(),
                why: format!("{e:?}"),
            })?;
        }
        Ok(())
    }

    /// Merges `other` with every stage name prefixed by `prefix` (e.g. the service id).
    pub fn merge_prefixed(&mut self, prefix: &str, other: &Histograms) -> Result<(), Error> {
        let mut renamed = Histograms::new();
        for (name, s) in &other.stages {
            renamed.stages.insert(format!("{prefix}{name}"), s.clone());
        }
        self.merge(&renamed)
    }

    /// One summary row per stage, sorted by name.
    pub fn summaries(&self) -> Vec<Summary> {
        self.stages
            .iter()
            .map(|(name, Stage { unit, h })| Summary {
                stage: name.clone(),
                unit: *unit,
                count: h.len(),
                p50_ns: h.value_at_quantile(0.50),
                p90_ns: h.value_at_quantile(0.90),
                p99_ns: h.value_at_quantile(0.99),
                p999_ns: h.value_at_quantile(0.999),
                max_ns: h.max(),
                mean_ns: h.mean(),
            })
            .collect()
    }

    /// JSON: `{"format": "r3dp.histograms.v2", "stages": {name: {"unit": "ns" | "count",
    /// "hdr": base64(V2 deflate)}}}`.
    pub fn to_json(&self) -> String {
        let mut stages = BTreeMap::new();
        for (name, s) in &self.stages {
            let mut buf = Vec::new();
            V2DeflateSerializer::new()
                .serialize(&s.h, &mut buf)
                .expect("serialising into a Vec cannot fail");
            stages.insert(
                name.clone(),
                WireStage {
                    unit: s.unit,
                    hdr: B64.encode(&buf),
                },
            );
        }
        serde_json::to_string(&WireV2 {
            format: FORMAT.into(),
            stages,
        })
        .expect("plain strings serialise")
    }

    /// Parses what [`Histograms::to_json`] wrote, or a version-1 file (`"unit": "ns"` for all).
    pub fn from_json(text: &str) -> Result<Self, Error> {
        let bad = |e: serde_json::Error| Error::Decode(e.to_string());
        let format = serde_json::from_str::<WireFormat>(text)
            .map_err(bad)?
            .format;
        let mut stages = BTreeMap::new();
        match format.as_str() {
            FORMAT => {
                let wire: WireV2 = serde_json::from_str(text).map_err(bad)?;
                for (name, s) in wire.stages {
                    let h = decode_hdr(&name, &s.hdr)?;
                    stages.insert(name, Stage { unit: s.unit, h });
                }
            }
            FORMAT_V1 => {
                let wire: WireV1 = serde_json::from_str(text).map_err(bad)?;
                if wire.unit != "ns" {
                    return Err(Error::Decode(format!(
                        "format {FORMAT_V1:?} with unit {:?}, expected \"ns\"",
                        wire.unit
                    )));
                }
                for (name, b64) in wire.stages {
                    let h = decode_hdr(&name, &b64)?;
                    stages.insert(
                        name,
                        Stage {
                            unit: Unit::Nanoseconds,
                            h,
                        },
                    );
                }
            }
            other => {
                return Err(Error::Decode(format!(
                    "format {other:?}, expected {FORMAT:?} or {FORMAT_V1:?}"
                )));
            }
        }
        Ok(Self { stages })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_distribution() {
        let mut h = Histograms::new();
        for v in 1..=1000u64 {
            h.record_ns("s", v * 1000);
        }
        let s = &h.summaries()[0];
        assert_eq!(s.count, 1000);
        let near = |a: u64, b: u64| a.abs_diff(b) * 1000 <= b; // 0.1 %
        assert!(near(s.p50_ns, 500_000), "{}", s.p50_ns);
        assert!(near(s.p90_ns, 900_000), "{}", s.p90_ns);
        assert!(near(s.p99_ns, 990_000), "{}", s.p99_ns);
        assert!(near(s.max_ns, 1_000_000), "{}", s.max_ns);
        assert!((s.mean_ns - 500_500.0).abs() < 1_000.0);
    }

    #[test]
    fn merge_of_serialised_sets_equals_recording_everything_in_one() {
        let (mut a, mut b, mut all) = (Histograms::new(), Histograms::new(), Histograms::new());
        for v in 0..500u64 {
            a.record_ns("x", 1000 + v * 7);
            all.record_ns("x", 1000 + v * 7);
            b.record_ns("x", 90_000 + v * 13);
            b.record_ns("y", v + 1);
            all.record_ns("x", 90_000 + v * 13);
            all.record_ns("y", v + 1);
        }
        let mut merged = Histograms::from_json(&a.to_json()).unwrap();
        merged
            .merge(&Histograms::from_json(&b.to_json()).unwrap())
            .unwrap();
        assert_eq!(merged.summaries(), all.summaries());
    }

    #[test]
    fn out_of_range_values_saturate_instead_of_failing() {
        let mut h = Histograms::new();
        h.record_ns("s", 0);
        h.record("s", Duration::from_secs(3600));
        let s = &h.summaries()[0];
        assert_eq!(s.count, 2);
        assert!(s.max_ns >= MAX_NS - MAX_NS / 1000);
    }

    #[test]
    fn corrupt_json_is_an_error_not_a_panic() {
        assert!(Histograms::from_json("{").is_err());
        let bad = r#"{"format":"r3dp.histograms.v1","unit":"ns","stages":{"a":"!!!"}}"#;
        let e = Histograms::from_json(bad).unwrap_err().to_string();
        assert!(e.contains("stage \"a\""), "{e}");
        let wrong = r#"{"format":"other","unit":"ns","stages":{}}"#;
        assert!(Histograms::from_json(wrong).is_err());
        let bad = r#"{"format":"r3dp.histograms.v2","stages":{"b":{"unit":"ns","hdr":"!!!"}}}"#;
        let e = Histograms::from_json(bad).unwrap_err().to_string();
        assert!(e.contains("stage \"b\""), "{e}");
        let unit = r#"{"format":"r3dp.histograms.v2","stages":{"b":{"unit":"furlongs","hdr":""}}}"#;
        assert!(Histograms::from_json(unit).is_err());
    }

    /// A version-1 file (as written before units were stored): every stage reads as ns.
    #[test]
    fn version_1_files_still_read_as_nanoseconds() {
        let mut h = Histograms::new();
        for v in 1..=100u64 {
            h.record_ns("camera.action_latency", v * 1_000);
        }
        let mut stages = BTreeMap::new();
        let mut buf = Vec::new();
        V2DeflateSerializer::new()
            .serialize(h.get("camera.action_latency").unwrap(), &mut buf)
            .unwrap();
        stages.insert("camera.action_latency", B64.encode(&buf));
        let v1 =
            serde_json::json!({"format": FORMAT_V1, "unit": "ns", "stages": stages}).to_string();
        let back = Histograms::from_json(&v1).unwrap();
        assert_eq!(back.unit("camera.action_latency"), Some(Unit::Nanoseconds));
        assert_eq!(back.summaries(), h.summaries());
        let wrong_unit = v1.replace(r#""unit":"ns""#, r#""unit":"us""#);
        assert!(Histograms::from_json(&wrong_unit).is_err(), "{wrong_unit}");
    }

    #[test]
    fn counts_keep_their_unit_and_zero_through_json() {
        let mut h = Histograms::new();
        for n in [0u64, 1, 1, 2, 6] {
            h.record_count("fast_encoder.gap_frames", n);
        }
        h.record_ns("policy.compute", 5_000);
        let back = Histograms::from_json(&h.to_json()).unwrap();
        assert!(h.to_json().contains(FORMAT), "{}", h.to_json());
        let s = back.summaries();
        assert_eq!(s[0].stage, "fast_encoder.gap_frames");
        assert_eq!((s[0].unit, s[0].count), (Unit::Count, 5));
        assert_eq!((s[0].p50_ns, s[0].max_ns), (1, 6));
        assert!((s[0].mean_ns - 2.0).abs() < 1e-9, "{}", s[0].mean_ns);
        assert_eq!(s[1].unit, Unit::Nanoseconds);
        assert_eq!(s, h.summaries());
    }

    #[test]
    fn merging_a_count_into_a_time_histogram_of_the_same_name_is_refused() {
        let (mut a, mut b) = (Histograms::new(), Histograms::new());
        a.record_ns("x", 1_000);
        a.record_ns("y", 1_000);
        b.record_count("x", 3);
        b.record_count("z", 3);
        let before = a.summaries();
        let e = a.merge(&b).unwrap_err();
        assert!(
            matches!(&e, Error::Merge { stage, .. } if stage == "x"),
            "{e}"
        );
        assert!(e.to_string().contains("units differ"), "{e}");
        assert_eq!(a.summaries(), before, "a refused merge changes nothing");
        // Same units merge, including under a prefix.
        let mut c = Histograms::new();
        c.record_count("z", 5);
        c.merge(&b).unwrap();
        assert_eq!(c.unit("z"), Some(Unit::Count));
        assert_eq!(c.get("z").unwrap().len(), 2);
        let mut all = Histograms::new();
        all.merge_prefixed("fast-encoder/", &b).unwrap();
        assert_eq!(all.unit("fast-encoder/x"), Some(Unit::Count));
    }

    #[test]
    fn recording_in_the_wrong_unit_keeps_the_first_unit() {
        let r = std::panic::catch_unwind(|| {
            let mut h = Histograms::new();
            h.record_ns("x", 1_000);
            h.record_count("x", 3);
            h
        });
        if cfg!(debug_assertions) {
            assert!(r.is_err(), "a debug build catches the mix-up");
        } else {
            let h = r.unwrap();
            assert_eq!(h.unit("x"), Some(Unit::Nanoseconds));
            assert_eq!(h.get("x").unwrap().len(), 2);
        }
    }
}
