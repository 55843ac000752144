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

/// Two runs' episodes paired by seed: how often they agree, and the exact McNemar test on the
/// discordant pairs — how the docs compare two policies or two deployments on the same seeds.
#[derive(Debug, Clone, PartialEq)]
pub struct Paired {
    /// Seeds both runs finished.
    pub n: usize,
    /// Of those, episodes with the same success.
    pub same_outcome: usize,
    /// Of those, episodes with the same success *and* the same number of steps.
    pub identical: usize,
    /// Solved only by the first run, only by the second.
    pub only_a: usize,
    /// Solved only by the second run.
    pub only_b: usize,
    /// Solved by each run, of the `n` paired episodes.
    pub solved: (usize, usize),
    /// Two-sided exact McNemar p-value (binomial on the discordant pairs; 1 when there are none).
    pub p: f64,
    /// Seeds only one of the runs finished.
    pub unpaired: usize,
    /// The first paired seed whose episodes differ (success or steps), with both outcomes.
    pub first_difference: Option<(EpisodeOutcome, EpisodeOutcome)>,
}

/// Pairs `a` and `b` by seed (a seed twice in one run: its first episode counts).
pub fn pair(a: &[EpisodeOutcome], b: &[EpisodeOutcome]) -> Paired {
    use std::collections::BTreeMap;
    let index = |v: &[EpisodeOutcome]| {
        let mut m = BTreeMap::new();
        for e in v {
            m.entry(e.seed).or_insert_with(|| e.clone());
        }
        m
    };
    let (a, b) = (index(a), index(b));
    let mut p = Paired {
        n: 0,
        same_outcome: 0,
        identical: 0,
        only_a: 0,
        only_b: 0,
        solved: (0, 0),
        p: 1.0,
        unpaired: a.keys().filter(|s| !b.contains_key(s)).count()
            + b.keys().filter(|s| !a.contains_key(s)).count(),
        first_difference: None,
    };
    for (seed, x) in &a {
        let Some(y) = b.get(seed) else { continue };
        p.n += 1;
        p.solved.0 += usize::from(x.success);
        p.solved.1 += usize::from(y.success);
        match (x.success, y.success) {
            (true, false) => p.only_a += 1,
            (false, true) => p.only_b += 1,
            _ => p.same_outcome += 1,
        }
        if x == y {
            p.identical += 1;
        } else if p.first_difference.is_none() {
            p.first_difference = Some((x.clone(), y.clone()));
        }
    }
    p.p = mcnemar_exact(p.only_a, p.only_b);
    p
}

/// Two-sided exact McNemar p-value for `b` and `c` discordant pairs: `2·P(X ≤ min(b, c))` for
/// `X ~ Binomial(b + c, ½)`, capped at 1.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    // ln C(n, i) − n ln 2, summed in linear space (n is at most a few hundred episodes).
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_c = 0.0f64; // ln C(n, 0)
    let mut tail = 0.0;
    for i in 0..=b.min(c) {
        if i > 0 {
            ln_c += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_c + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

impl std::fmt::Display for Paired {
    /// `"100 seeds paired: 100 same outcome (100 identical: success and steps); solved 84 / 84;
    /// only the first 0, only the second 0; exact McNemar p = 1.000"`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} seeds paired: {} same outcome ({} identical: success and steps); solved {} / {}; \
             only the first {}, only the second {}; exact McNemar p = {:.3}",
            self.n,
            self.same_outcome,
            self.identical,
            self.solved.0,
            self.solved.1,
            self.only_a,
            self.only_b,
            self.p
        )?;
        if self.unpaired > 0 {
            write!(f, "; {} seeds in one run only", self.unpaired)?;
        }
        if let Some((x, y)) = &self.first_difference {
            write!(
                f,
                "; first difference: seed {} ({} in {} steps vs {} in {} steps)",
                x.seed,
                if x.success { "solved" } else { "failed" },
                x.steps,
                if y.success { "solved" } else { "failed" },
                y.steps
            )?;
        }
        Ok(())
    }
}

/// The episodes of a run's file: a live run's `episodes.json` (`{"episodes": [...]}`) or
/// `r3dp eval policy`'s `eval_info.json` (`{"per_episode": [...]}`); `Err` says what is wrong.
pub fn parse_outcomes(text: &str) -> Result<Vec<EpisodeOutcome>, String> {
    #[derive(Deserialize)]
    struct Either {
        episodes: Option<Vec<EpisodeOutcome>>,
        per_episode: Option<Vec<EpisodeOutcome>>,
    }
    let e: Either = serde_json::from_str(text).map_err(|e| e.to_string())?;
    match (e.episodes, e.per_episode) {
        (Some(v), None) | (None, Some(v)) => Ok(v),
        (Some(_), Some(_)) => Err("both \"episodes\" and \"per_episode\"; expected one".into()),
        (None, None) => Err(
            "no \"episodes\" (a live run's episodes.json) or \"per_episode\" \
             (eval_info.json) list"
                .into(),
        ),
    }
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
    fn ep(seed: u64, success: bool, steps: u32) -> EpisodeOutcome {
        EpisodeOutcome {
            seed,
            success,
            steps,
        }
    }

    #[test]
    fn mcnemar_matches_the_binomial_tail() {
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // 15 vs 6 discordant pairs (EVAL.md's R3DP vs DP+VGGT+MVFF): 2·P(X ≤ 6), X ~ B(21, ½).
        let tail: f64 = [1.0, 21.0, 210.0, 1330.0, 5985.0, 20349.0, 54264.0]
            .iter()
            .sum::<f64>()
            / 2f64.powi(21);
        assert!((mcnemar_exact(15, 6) - 2.0 * tail).abs() < 1e-12);
        assert!((mcnemar_exact(6, 15) - 0.0784).abs() < 1e-4);
        assert_eq!(mcnemar_exact(5, 5), 1.0);
        assert!((mcnemar_exact(0, 6) - 2.0 / 64.0).abs() < 1e-12);
    }

    #[test]
    fn runs_pair_by_seed_and_name_their_first_difference() {
        let a = [
            ep(1, true, 20),
            ep(2, false, 120),
            ep(3, true, 30),
            ep(9, true, 5),
        ];
        let b = [
            ep(3, true, 31),
            ep(2, true, 60),
            ep(1, true, 20),
            ep(4, true, 9),
        ];
        let p = pair(&a, &b);
        assert_eq!((p.n, p.same_outcome, p.identical), (3, 2, 1));
        assert_eq!(
            (p.only_a, p.only_b, p.solved, p.unpaired),
            (0, 1, (2, 3), 2)
        );
        assert_eq!(
            p.first_difference,
            Some((ep(2, false, 120), ep(2, true, 60)))
        );
        let line = p.to_string();
        assert!(
            line.starts_with("3 seeds paired: 2 same outcome (1 identical"),
            "{line}"
        );
        assert!(line.contains("first difference: seed 2 (failed in 120 steps vs solved in 60"));
        let same = pair(&a, &a);
        assert_eq!(
            (same.identical, same.p, same.first_difference),
            (4, 1.0, None)
        );
    }

    #[test]
    fn both_result_files_parse_and_others_are_refused() {
        let live = r#"{"task":"pick-place","episodes":[{"seed":5,"success":true,"steps":14}],"unfinished":null}"#;
        assert_eq!(parse_outcomes(live).unwrap(), vec![ep(5, true, 14)]);
        let eval = r#"{"policy":"p","per_episode":[{"episode_ix":0,"seed":5,"success":false,"steps":120,"inferences":30}]}"#;
        assert_eq!(parse_outcomes(eval).unwrap(), vec![ep(5, false, 120)]);
        assert!(parse_outcomes("{}").unwrap_err().contains("per_episode"));
        assert!(parse_outcomes("[1]").is_err());
    }
}
