//! Per-stage HDR histograms, mergeable across processes.

use crate::Error;
use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::{Deserializer, Serializer, V2DeflateSerializer};
use std::collections::BTreeMap;
use std::time::Duration;

/// Highest recordable latency: 10 minutes in ns; larger values saturate to it.
const MAX_NS: u64 = 600 * 1_000_000_000;
/// Significant decimal digits kept (0.1 % relative error).
const SIGFIG: u8 = 3;

fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_NS, SIGFIG).expect("static bounds are valid")
}

/// One HDR histogram (ns) per stage name, kept sorted by name.
#[derive(Debug, Clone, Default)]
pub struct Histograms {
    stages: BTreeMap<String, Histogram<u64>>,
}

/// Percentiles of one stage, nanoseconds.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Stage name.
    pub stage: String,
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

#[derive(serde::Serialize, serde::Deserialize)]
struct Wire {
    format: String,
    unit: String,
    stages: BTreeMap<String, String>,
}

const FORMAT: &str = "r3dp.histograms.v1";

impl Histograms {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records `ns` for `stage` (0 counts as 1 ns; values past 10 min saturate).
    pub fn record_ns(&mut self, stage: &str, ns: u64) {
        if !self.stages.contains_key(stage) {
            self.stages.insert(stage.to_owned(), new_histogram());
        }
        let h = self.stages.get_mut(stage).expect("inserted above");
        h.saturating_record(ns.clamp(1, MAX_NS));
    }

    /// Records a duration for `stage`.
    pub fn record(&mut self, stage: &str, d: Duration) {
        self.record_ns(stage, u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
    }

    /// The histogram of `stage`, if anything was recorded.
    pub fn get(&self, stage: &str) -> Option<&Histogram<u64>> {
        self.stages.get(stage)
    }

    /// Stage names, sorted.
    pub fn stages(&self) -> impl Iterator<Item = &str> {
        self.stages.keys().map(String::as_str)
    }

    /// Adds every stage of `other` into this set (stages with the same name are summed).
    pub fn merge(&mut self, other: &Histograms) -> Result<(), Error> {
        for (name, h) in &other.stages {
            let mine = self
                .stages
                .entry(name.clone())
                .or_insert_with(new_histogram);
            mine.add(h).map_err(|e| Error::Merge {
                stage: name.clone(),
                why: format!("{e:?}"),
            })?;
        }
        Ok(())
    }

    /// Merges `other` with every stage name prefixed by `prefix` (e.g. the service id).
    pub fn merge_prefixed(&mut self, prefix: &str, other: &Histograms) -> Result<(), Error> {
        let mut renamed = Histograms::new();
        for (name, h) in &other.stages {
            renamed.stages.insert(format!("{prefix}{name}"), h.clone());
        }
        self.merge(&renamed)
    }

    /// One summary row per stage, sorted by name.
    pub fn summaries(&self) -> Vec<Summary> {
        self.stages
            .iter()
            .map(|(name, h)| Summary {
                stage: name.clone(),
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

    /// JSON: `{"format": "r3dp.histograms.v1", "unit": "ns", "stages": {name: base64(V2 deflate)}}`.
    pub fn to_json(&self) -> String {
        let mut stages = BTreeMap::new();
        for (name, h) in &self.stages {
            let mut buf = Vec::new();
            V2DeflateSerializer::new()
                .serialize(h, &mut buf)
                .expect("serialising into a Vec cannot fail");
            stages.insert(name.clone(), B64.encode(&buf));
        }
        serde_json::to_string(&Wire {
            format: FORMAT.into(),
            unit: "ns".into(),
            stages,
        })
        .expect("plain strings serialise")
    }

    /// Parses what [`Histograms::to_json`] wrote.
    pub fn from_json(text: &str) -> Result<Self, Error> {
        let wire: Wire = serde_json::from_str(text).map_err(|e| Error::Decode(e.to_string()))?;
        if wire.format != FORMAT || wire.unit != "ns" {
            return Err(Error::Decode(format!(
                "format {:?} unit {:?}, expected {FORMAT:?} in ns",
                wire.format, wire.unit
            )));
        }
        let mut stages = BTreeMap::new();
        for (name, b64) in wire.stages {
            let bytes = B64
                .decode(b64.as_bytes())
                .map_err(|e| Error::Decode(format!("stage {name:?}: base64: {e}")))?;
            let h: Histogram<u64> = Deserializer::new()
                .deserialize(&mut bytes.as_slice())
                .map_err(|e| Error::Decode(format!("stage {name:?}: {e:?}")))?;
            stages.insert(name, h);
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
    }
}
