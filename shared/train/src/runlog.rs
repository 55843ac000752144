//! A run's log: `metrics.csv` (every logged step, train and validation) and `loss.svg` (the curves).
//!
//! Both are rewritten whole through a temporary file at every log, so they are never half-written;
//! on `--resume` the rows after the checkpoint's step are dropped, so the log matches the weights.

use crate::{Error, Result, io_err, write_atomic};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// One logged row.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub step: u64,
    /// `train` or `val`.
    pub split: String,
    pub loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
    pub samples_per_s: f64,
    /// The job's loss terms, in the order of [`RunLog::new`]'s `terms`.
    pub terms: Vec<f64>,
}

/// The log of one run directory.
pub struct RunLog {
    dir: PathBuf,
    terms: Vec<String>,
    rows: Vec<Row>,
}

const FIXED: [&str; 6] = ["step", "split", "loss", "lr", "grad_norm", "samples_per_s"];

impl RunLog {
    /// A new log, or with `resume_step` the existing one cut after that step.
    pub fn new(dir: &Path, terms: &[&str], resume_step: Option<u64>) -> Result<Self> {
        let mut log = Self {
            dir: dir.to_owned(),
            terms: terms.iter().map(|s| (*s).to_owned()).collect(),
            rows: Vec::new(),
        };
        if let Some(step) = resume_step {
            let path = dir.join("metrics.csv");
            if path.exists() {
                let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
                log.rows = log
                    .parse(&path, &text)?
                    .into_iter()
                    .filter(|r| r.step <= step)
                    .collect();
            }
        }
        Ok(log)
    }

    fn header(&self) -> String {
        FIXED
            .iter()
            .map(|s| s.to_string())
            .chain(self.terms.iter().cloned())
            .collect::<Vec<_>>()
            .join(",")
    }

    fn parse(&self, path: &Path, text: &str) -> Result<Vec<Row>> {
        let mut lines = text.lines();
        let bad = |line: usize, why: String| Error::Data {
            path: path.to_owned(),
            why: format!("line {line}: {why}"),
        };
        if lines.next() != Some(self.header().as_str()) {
            return Err(bad(1, format!("header is not {:?}", self.header())));
        }
        let mut rows = Vec::new();
        for (i, line) in lines.enumerate() {
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != FIXED.len() + self.terms.len() {
                return Err(bad(
                    i + 2,
                    format!(
                        "{} fields, expected {}",
                        f.len(),
                        FIXED.len() + self.terms.len()
                    ),
                ));
            }
            let num = |s: &str| {
                s.parse::<f64>()
                    .map_err(|_| bad(i + 2, format!("{s:?} is not a number")))
            };
            rows.push(Row {
                step: f[0]
                    .parse()
                    .map_err(|_| bad(i + 2, format!("step {:?}", f[0])))?,
                split: f[1].to_owned(),
                loss: num(f[2])?,
                lr: num(f[3])?,
                grad_norm: num(f[4])?,
                samples_per_s: num(f[5])?,
                terms: f[6..].iter().map(|s| num(s)).collect::<Result<_>>()?,
            });
        }
        Ok(rows)
    }

    /// The rows so far.
    pub fn rows(&self) -> &[Row] {
        &self.rows
    }

    /// Appends `row` and rewrites `metrics.csv` and `loss.svg`.
    pub fn push(&mut self, row: Row) -> Result<()> {
        self.rows.push(row);
        let mut csv = self.header();
        csv.push('\n');
        for r in &self.rows {
            csv.push_str(&format!(
                "{},{},{},{},{},{}",
                r.step, r.split, r.loss, r.lr, r.grad_norm, r.samples_per_s
            ));
            for t in &r.terms {
                csv.push_str(&format!(",{t}"));
            }
            csv.push('\n');
        }
        write_atomic(&self.dir.join("metrics.csv"), csv.as_bytes())?;
        self.plot()
    }

    fn plot(&self) -> Result<()> {
        let path = self.dir.join("loss.svg");
        let tmp = self.dir.join("loss.svg.partial");
        let series = |split: &str| -> Vec<(f64, f64)> {
            self.rows
                .iter()
                .filter(|r| r.split == split && r.loss.is_finite())
                .map(|r| (r.step as f64, r.loss))
                .collect()
        };
        let (train, val) = (series("train"), series("val"));
        let all = train.iter().chain(&val);
        let x_max = all.clone().map(|p| p.0).fold(1.0f64, f64::max);
        let y_min = all.clone().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let y_max = all.map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        if !y_min.is_finite() {
            return Ok(());
        }
        let (lo, hi) = if y_max > y_min {
            (
                y_min - 0.05 * (y_max - y_min),
                y_max + 0.05 * (y_max - y_min),
            )
        } else {
            (y_min - 1.0, y_max + 1.0)
        };
        {
            let root = SVGBackend::new(&tmp, (720, 420)).into_drawing_area();
            let e = |e: DrawingAreaErrorKind<_>| {
                Error::Invalid(format!("drawing {}: {e:?}", path.display()))
            };
            root.fill(&WHITE).map_err(e)?;
            let mut chart = ChartBuilder::on(&root)
                .caption("loss", ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(56)
                .build_cartesian_2d(0.0..x_max, lo..hi)
                .map_err(e)?;
            chart
                .configure_mesh()
                .x_desc("step")
                .y_desc("loss")
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(e)?;
            let blue = RGBColor(0, 114, 178);
            let orange = RGBColor(213, 94, 0);
            chart
                .draw_series(LineSeries::new(train, blue.stroke_width(1)))
                .map_err(e)?
                .label("train")
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], blue.stroke_width(2))
                });
            chart
                .draw_series(LineSeries::new(val, orange.stroke_width(2)))
                .map_err(e)?
                .label("validation")
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], orange.stroke_width(2))
                });
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(e)?;
            root.present().map_err(e)?;
        }
        std::fs::rename(&tmp, &path).map_err(io_err(&path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(step: u64, split: &str, loss: f64) -> Row {
        Row {
            step,
            split: split.into(),
            loss,
            lr: 1e-3,
            grad_norm: 0.5,
            samples_per_s: 2.0,
            terms: vec![loss / 2.0],
        }
    }

    #[test]
    fn resume_cuts_the_log_at_the_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = RunLog::new(dir.path(), &["depth"], None).unwrap();
        for s in [10, 20, 30] {
            log.push(row(s, "train", 1.0 / s as f64)).unwrap();
        }
        log.push(row(20, "val", 0.2)).unwrap();
        assert!(dir.path().join("loss.svg").exists());
        let log = RunLog::new(dir.path(), &["depth"], Some(20)).unwrap();
        let steps: Vec<u64> = log.rows().iter().map(|r| r.step).collect();
        assert_eq!(steps, vec![10, 20, 20]);
        assert_eq!(log.rows()[0], row(10, "train", 0.1));
        // A log of another job's columns is refused, naming the file and line.
        let e = RunLog::new(dir.path(), &["points"], Some(20))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("metrics.csv") && e.contains("line 1"), "{e}");
    }
}
