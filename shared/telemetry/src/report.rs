//! Tables, CSV, and atomic file writes.

use crate::{Error, Summary, Unit};
use std::io::Write;
use std::path::Path;

/// Formats nanoseconds with a unit that keeps 3–4 significant digits.
fn fmt_ns(ns: f64) -> String {
    if ns < 1e3 {
        format!("{ns:.0} ns")
    } else if ns < 1e6 {
        format!("{:.1} µs", ns / 1e3)
    } else if ns < 1e9 {
        format!("{:.2} ms", ns / 1e6)
    } else {
        format!("{:.2} s", ns / 1e9)
    }
}

/// One cell of a table row: times with a unit that fits, counts as plain numbers.
fn fmt_value(unit: Unit, v: f64, integral: bool) -> String {
    match unit {
        Unit::Nanoseconds => fmt_ns(v),
        Unit::Count if integral => format!("{v:.0}"),
        Unit::Count => format!("{v:.2}"),
    }
}

/// An aligned text table: stage, unit ("time": each cell carries its ns/µs/ms/s suffix; "count":
/// plain numbers), samples (count), p50, p90, p99, p99.9, max, mean.
pub fn render_table(rows: &[Summary]) -> String {
    let header = [
        "stage", "unit", "count", "p50", "p90", "p99", "p99.9", "max", "mean",
    ];
    let cells: Vec<[String; 9]> = rows
        .iter()
        .map(|r| {
            let v = |x: u64| fmt_value(r.unit, x as f64, true);
            [
                r.stage.clone(),
                match r.unit {
                    Unit::Nanoseconds => "time".into(),
                    Unit::Count => "count".into(),
                },
                r.count.to_string(),
                v(r.p50_ns),
                v(r.p90_ns),
                v(r.p99_ns),
                v(r.p999_ns),
                v(r.max_ns),
                fmt_value(r.unit, r.mean_ns, false),
            ]
        })
        .collect();
    let mut width = header.map(|h| h.chars().count());
    for row in &cells {
        for (w, c) in width.iter_mut().zip(row) {
            *w = (*w).max(c.chars().count());
        }
    }
    let line = |row: &[String]| {
        let mut s = String::new();
        for (i, (c, w)) in row.iter().zip(width).enumerate() {
            let pad = w - c.chars().count();
            if i == 0 {
                s.push_str(c);
                s.push_str(&" ".repeat(pad));
            } else {
                s.push_str("  ");
                s.push_str(&" ".repeat(pad));
                s.push_str(c);
            }
        }
        s.trim_end().to_owned() + "\n"
    };
    let mut out = line(&header.map(String::from));
    out.push_str(&line(&width.map(|w| "-".repeat(w))));
    for row in &cells {
        out.push_str(&line(row));
    }
    out
}

/// CSV with a header line: `stage,unit,count,p50,p90,p99,p999,max,mean`, the values raw in the
/// row's `unit` (`ns` or `count`); `count` is the number of samples.
pub fn to_csv(rows: &[Summary]) -> String {
    let mut out = String::from("stage,unit,count,p50,p90,p99,p999,max,mean\n");
    for r in rows {
        // Stage names are ours (no commas), but quote defensively.
        let stage = if r.stage.contains([',', '"']) {
            format!("\"{}\"", r.stage.replace('"', "\"\""))
        } else {
            r.stage.clone()
        };
        let mean = match r.unit {
            Unit::Nanoseconds => format!("{:.1}", r.mean_ns),
            Unit::Count => format!("{:.3}", r.mean_ns),
        };
        out.push_str(&format!(
            "{stage},{},{},{},{},{},{},{},{mean}\n",
            r.unit, r.count, r.p50_ns, r.p90_ns, r.p99_ns, r.p999_ns, r.max_ns
        ));
    }
    out
}

/// Writes `bytes` to `path` so that a reader never sees a partial file: write a temporary file in the
/// same directory, fsync it, then rename over the target.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    let err = |source| Error::Write {
        path: path.display().to_string(),
        source,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(err)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(stage: &str, p50: u64) -> Summary {
        Summary {
            stage: stage.into(),
            unit: Unit::Nanoseconds,
            count: 3,
            p50_ns: p50,
            p90_ns: p50 * 2,
            p99_ns: p50 * 3,
            p999_ns: p50 * 4,
            max_ns: p50 * 5,
            mean_ns: p50 as f64,
        }
    }

    #[test]
    fn table_has_units_and_aligned_columns() {
        let t = render_table(&[row("camera", 900), row("fast-encoder.compute", 45_000_000)]);
        let lines: Vec<_> = t.lines().collect();
        assert_eq!(lines.len(), 4);
        assert!(lines[2].contains("900 ns"));
        assert!(lines[3].contains("45.00 ms"));
        assert!(lines[0].starts_with("stage"));
    }

    #[test]
    fn csv_round_numbers() {
        let c = to_csv(&[row("a", 10)]);
        assert_eq!(
            c.lines().next().unwrap(),
            "stage,unit,count,p50,p90,p99,p999,max,mean"
        );
        assert_eq!(c.lines().nth(1).unwrap(), "a,ns,3,10,20,30,40,50,10.0");
    }

    #[test]
    fn count_rows_are_plain_numbers_without_a_time_unit() {
        let mut h = crate::Histograms::new();
        for n in [6u64, 6, 6, 7] {
            h.record_count("fast_encoder.gap_frames", n);
        }
        h.record_ns("policy.compute", 900);
        let rows = h.summaries();
        let t = render_table(&rows);
        let lines: Vec<_> = t.lines().collect();
        assert!(lines[0].contains("unit"), "{t}");
        let count: Vec<_> = lines[2].split_whitespace().collect();
        assert_eq!(
            count,
            [
                "fast_encoder.gap_frames",
                "count",
                "4",
                "6",
                "7",
                "7",
                "7",
                "7",
                "6.25"
            ],
            "{t}"
        );
        for unit in ["ns", "µs", "ms", " s"] {
            assert!(!lines[2].contains(unit), "{t}");
        }
        assert!(
            lines[3].contains("time") && lines[3].contains("900 ns"),
            "{t}"
        );
        let c = to_csv(&rows);
        assert_eq!(
            c.lines().nth(1).unwrap(),
            "fast_encoder.gap_frames,count,4,6,7,7,7,7,6.250"
        );
        assert_eq!(
            c.lines().nth(2).unwrap(),
            "policy.compute,ns,1,900,900,900,900,900,900.0"
        );
    }

    #[test]
    fn atomic_write_replaces_whole_file() {
        let dir = std::env::temp_dir().join(format!("r3dp-telemetry-{}", std::process::id()));
        let p = dir.join("out.csv");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        let leftovers = std::fs::read_dir(&dir).unwrap().count();
        assert_eq!(leftovers, 1, "temporary file left behind");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
