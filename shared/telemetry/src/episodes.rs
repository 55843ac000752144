//! Closed-loop episode outcomes: what a simulator camera reports at the end of a run
//! (`<out>/<node>/episodes.json`, merged by the supervisor into `<out>/episodes.json` and
//! `summary.txt`), and the success rate with its Wilson 95 % interval — one definition for the live
//! pipeline and `r3dp eval policy`.

use serde::{Deserialize, Serialize};

/// The file a camera writes into its node folder.
pub const FILE: &str = "episodes.json";

/// One finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub seed: u64,
    pub success: bool,
    /// Control steps it took (the task's limit when it timed out).
    pub steps: u32,
}

/// The episodes of one run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Episodes {
    pub task: String,
    /// Finished episodes, in order.
    pub episodes: Vec<EpisodeOutcome>,
    /// The seed of the episode still running when the camera stopped (not counted).
    pub unfinished: Option<u64>,
}

impl Episodes {
    /// Solved episodes.
    pub fn solved(&self) -> usize {
        self.episodes.iter().filter(|e| e.success).count()
    }

    /// `"pick-place: 5 episodes finished, 4 solved — 80 % [37.6, 96.4] (Wilson 95 %); 1 unfinished"`.
    pub fn line(&self) -> String {
        let (n, k) = (self.episodes.len(), self.solved());
        let rate = if n == 0 {
            "no finished episode".to_owned()
        } else {
            let (lo, hi) = wilson(k, n, 1.96);
            format!(
                "{:.0} % [{:.1}, {:.1}] (Wilson 95 %)",
                100.0 * k as f64 / n as f64,
                100.0 * lo,
                100.0 * hi
            )
        };
        format!(
            "{}: {n} episodes finished, {k} solved — {rate}{}",
            self.task,
            self.unfinished
                .map_or(String::new(), |s| format!("; 1 unfinished (seed {s})"))
        )
    }
}

/// The Wilson score interval of `k` successes in `n` trials at `z` (1.96: 95 %), as fractions.
pub fn wilson(k: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p) = (n as f64, k as f64 / n as f64);
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_hand_computed_intervals() {
        // 8 / 10: centre (0.8 + 0.19208) / 1.38416, half 1.96·√(0.016 + 0.0009604) / 1.38416.
        let (lo, hi) = wilson(8, 10, 1.96);
        assert!(
            (lo - 0.4901).abs() < 1e-4 && (hi - 0.9433).abs() < 1e-4,
            "{lo} {hi}"
        );
        // 0 / 100 and 100 / 100 stay inside [0, 1] and are not degenerate.
        let (lo, hi) = wilson(0, 100, 1.96);
        assert!(lo.abs() < 1e-12 && (hi - 0.0370).abs() < 1e-4, "{lo} {hi}");
        let (lo, hi) = wilson(100, 100, 1.96);
        assert!(
            (lo - 0.9630).abs() < 1e-4 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert_eq!(wilson(0, 0, 1.96), (0.0, 1.0));
    }

    #[test]
    fn the_line_counts_finished_episodes_only() {
        let mut e = Episodes {
            task: "pick-place".into(),
            episodes: vec![],
            unfinished: Some(7),
        };
        assert_eq!(
            e.line(),
            "pick-place: 0 episodes finished, 0 solved — no finished episode; 1 unfinished (seed 7)"
        );
        for (seed, success) in [(3, true), (4, false), (5, true), (6, true)] {
            e.episodes.push(EpisodeOutcome {
                seed,
                success,
                steps: 40,
            });
        }
        let back: Episodes = serde_json::from_str(&serde_json::to_string(&e).unwrap()).unwrap();
        assert_eq!(back, e);
        assert!(
            e.line()
                .starts_with("pick-place: 4 episodes finished, 3 solved — 75 % [30.1, 95.4]"),
            "{}",
            e.line()
        );
    }
}
