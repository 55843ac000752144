//! AFSC, the asynchronous fast–slow collaboration (R §3.3, Eq. fastsystem): which feature each
//! observation gets from the slow system's S3DFs and the fast system `G` (TFPNet). This file is the
//! one definition of that schedule: the training features, `r3dp eval policy` in process and the fast
//! encoder in every mode (lockstep, inline, realtime, naive) all drive an [`Afsc`], so the feature a
//! policy is served is the one it trained on wherever the slow system's S3DF is on time, and the one
//! of the trained chain again as soon as a late S3DF arrives.
//!
//! The core is pure: it is told each observation (its id and its episode's first id), each S3DF
//! that arrives (for which observation), and runs `G` through a [`FastStep`] it is handed. It never
//! waits, reads a clock or does I/O; whether to wait for an S3DF is the caller's choice, asked with
//! [`Afsc::wants`].
//!
//! # The rules
//!
//! Observation indices count from the episode's first observation (`index = id − episode_start`);
//! key observations are those of the [`Schedule`] (index 0 and every τ-th from a phase; the
//! deployment phase is 0).
//!
//! - **On time**: an observation whose own S3DF is held gets `G(S3DF, I)`, the chain's root.
//! - **Between**: any other observation gets `G(F̂_prev, I)`, `F̂_prev` the previous feature of the
//!   chain (also for a key observation whose S3DF is late: realtime never waits).
//! - **Late** (realtime): when the S3DF of observation `k` has arrived by observation `j > k`, the
//!   core rebases onto the chain the policy trained on by replaying it, `G(S3DF_k, I_k)` and then
//!   every hop to `I_j` from the images it kept since `k` (`j − k + 1` passes of `G`). So the feature
//!   served at `j` is exactly the one the in-process chain has at `j`. The shorter
//!   `G(G(S3DF_k, I_k), I_j)` (two passes) skips the observations between, a chain the policy never
//!   saw; it is kept as [`Rebase::Shortest`] for comparison (`r3dp-perf afsc` measures both).
//! - **Too old**: an S3DF of an observation more than `max_age` observations back is not rebased
//!   onto (counted in [`Counts::too_old`]); the chain goes on from `F̂_prev`. `max_age` bounds the
//!   replay's cost and the images kept.
//! - **Early**: an S3DF of an observation not seen yet (the fast path's queue behind the slow one)
//!   is held, at most [`MAX_HELD`], until that observation comes.
//! - **Episode start without its own S3DF**: the newest held S3DF of a later observation of the same
//!   episode, at most [`MAX_START_AHEAD`] ahead, is its base (it beats a previous episode's feature);
//!   without one, `F̂_prev` (the previous episode's, or the zero feature) is, counted in
//!   [`Counts::starts_without_s3df`].
//! - **Out of order, duplicate, other episode**: an S3DF not newer than the chain's root, one already
//!   held, or one of an observation before the current episode is dropped and counted.
//! - **Restarts**: a new episode start, or ids that go back (a camera restarted without a start
//!   count), drops the kept images and the held S3DFs of earlier observations.

use std::collections::{BTreeMap, VecDeque};

/// S3DFs of observations not served yet that are held at most (each a feature map).
pub const MAX_HELD: usize = 8;

/// How far past an episode's first observation an S3DF may be to serve as that start's base.
pub const MAX_START_AHEAD: u64 = 16;

/// The fast system `G` and what is served of its output.
pub trait FastStep {
    type Feature: Clone;
    type Image: Clone;
    type Error;
    /// `G(base, image)`.
    fn step(&self, base: &Self::Feature, image: &Self::Image)
    -> Result<Self::Feature, Self::Error>;
    /// The feature as served to the policy from the chain's (full-precision) feature.
    fn serve(&self, chain: &Self::Feature) -> Result<Self::Feature, Self::Error> {
        Ok(chain.clone())
    }
}

/// Which observations are key observations: index 0 of each episode and every `tau`-th from
/// `phase` (deployment: `phase = 0`; the training chains of other residues start elsewhere).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    pub tau: u64,
    pub phase: u64,
}

impl Schedule {
    /// The deployment schedule: indices ≡ 0 (mod τ).
    pub fn every(tau: u64) -> Self {
        Self {
            tau: tau.max(1),
            phase: 0,
        }
    }

    /// Whether the observation at `index` of its episode is a key observation.
    pub fn is_key(&self, index: u64) -> bool {
        index == 0 || (index >= self.phase && (index - self.phase).is_multiple_of(self.tau.max(1)))
    }
}

/// How a late S3DF is rebased onto (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Rebase {
    /// Replay the chain from the S3DF's observation: the trained chain's feature.
    #[default]
    Replay,
    /// `G(G(S3DF_k, I_k), I_j)`: two passes, a chain the policy never saw.
    Shortest,
}

/// The core's settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Config {
    pub schedule: Schedule,
    /// Observations an S3DF may be behind and still be rebased onto.
    pub max_age: u64,
    pub rebase: Rebase,
}

impl Config {
    /// The deployment schedule at `tau` with a bound of `max_age` observations, replaying.
    pub fn deploy(tau: u64, max_age: u64) -> Self {
        Self {
            schedule: Schedule::every(tau),
            max_age,
            rebase: Rebase::Replay,
        }
    }
}

/// One observation as the core sees it: its id (increasing within a camera start) and its
/// episode's first id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Obs {
    pub id: u64,
    pub episode_start: u64,
}

impl Obs {
    /// Position in its episode.
    pub fn index(&self) -> u64 {
        self.id.saturating_sub(self.episode_start)
    }
}

/// How the served feature was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Made {
    /// `G(S3DF, I)` of this observation's own S3DF.
    OnTime,
    /// Rebased onto the S3DF of an earlier observation (`hops` passes of `G`).
    Late { s3df: u64 },
    /// An episode start on the S3DF of a later observation of its episode.
    StartFromLater { s3df: u64 },
    /// `G(F̂_prev, I)`.
    Chained,
}

/// One observation's feature.
#[derive(Debug, Clone)]
pub struct Served<F> {
    pub feature: F,
    /// The observation whose S3DF the chain derives from (`None`: none of this episode yet).
    pub key: Option<u64>,
    pub made: Made,
    /// Passes of `G` run for this observation.
    pub passes: u64,
}

/// What the core did, counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    pub observations: u64,
    pub episodes: u64,
    /// Chains rooted on an S3DF (on time, late or at a start).
    pub rebases: u64,
    pub late_rebases: u64,
    /// Late S3DFs past `max_age`, not rebased onto.
    pub too_old: u64,
    /// S3DFs not newer than the chain's root.
    pub out_of_order: u64,
    pub duplicates: u64,
    /// S3DFs of observations before the current episode, or pushed out of the held ones.
    pub dropped: u64,
    /// Held S3DFs passed over for a newer one of a reached observation.
    pub superseded: u64,
    pub starts_without_s3df: u64,
    /// Ids went back: a restart without a start count.
    pub restarts: u64,
    pub passes: u64,
}

/// The AFSC core (see the module doc).
pub struct Afsc<F, I> {
    cfg: Config,
    /// The current episode's first id, and the last observation served.
    episode: Option<u64>,
    last: Option<u64>,
    /// `F̂_prev`: the chain's last feature (full precision).
    prev: F,
    /// The observation whose S3DF the chain derives from, this episode.
    key: Option<u64>,
    /// This episode's last `max_age` observations' images (for a replay).
    kept: VecDeque<(u64, I)>,
    /// S3DFs not used yet, by observation id.
    held: BTreeMap<u64, F>,
    counts: Counts,
}

impl<F: Clone, I: Clone> Afsc<F, I> {
    /// A core whose first base, before any S3DF, is `zero`.
    pub fn new(cfg: Config, zero: F) -> Self {
        Self {
            cfg,
            episode: None,
            last: None,
            prev: zero,
            key: None,
            kept: VecDeque::new(),
            held: BTreeMap::new(),
            counts: Counts::default(),
        }
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn counts(&self) -> Counts {
        self.counts
    }

    /// Whether `obs` is a key observation whose own S3DF is not held: lockstep and inline get it
    /// (wait for it, compute it) before [`observe`](Self::observe); realtime waits only at an
    /// episode start (see [`start_base_held`](Self::start_base_held)).
    pub fn wants(&self, obs: &Obs) -> bool {
        self.cfg.schedule.is_key(obs.index()) && !self.held.contains_key(&obs.id)
    }

    /// Whether an episode start `obs` has a held S3DF to start from: its own, or one of a later
    /// observation up to [`MAX_START_AHEAD`] on.
    pub fn start_base_held(&self, obs: &Obs) -> bool {
        self.held
            .range(obs.id..=obs.id.saturating_add(MAX_START_AHEAD))
            .next()
            .is_some()
    }

    /// An S3DF of observation `id` has arrived.
    pub fn s3df(&mut self, id: u64, feature: F) {
        if self.episode.is_some_and(|e| id < e) {
            self.counts.dropped += 1;
        } else if self.key.is_some_and(|k| id <= k) {
            if self.key == Some(id) {
                self.counts.duplicates += 1;
            } else {
                self.counts.out_of_order += 1;
            }
        } else if let std::collections::btree_map::Entry::Vacant(e) = self.held.entry(id) {
            e.insert(feature);
            while self.held.len() > MAX_HELD {
                self.held.pop_first();
                self.counts.dropped += 1;
            }
        } else {
            self.counts.duplicates += 1;
        }
    }

    /// Forgets the episode: the kept images, the chain's root and the S3DFs before `start`.
    fn begin_episode(&mut self, start: u64) {
        self.counts.episodes += 1;
        self.episode = Some(start);
        self.key = None;
        self.kept.clear();
        let before = self.held.len();
        self.held = self.held.split_off(&start);
        self.counts.dropped += (before - self.held.len()) as u64;
    }

    /// The feature of observation `obs` with images `image`, running `g`.
    pub fn observe<G>(&mut self, obs: Obs, image: I, g: &G) -> Result<Served<F>, G::Error>
    where
        G: FastStep<Feature = F, Image = I>,
    {
        if self.last.is_some_and(|l| obs.id <= l) {
            self.counts.restarts += 1;
            // Ids went back: whatever was held belongs to the old start.
            self.held.clear();
            self.begin_episode(obs.episode_start);
        } else if self.episode != Some(obs.episode_start) {
            self.begin_episode(obs.episode_start);
        }
        self.last = Some(obs.id);
        self.counts.observations += 1;
        let (chain, made, passes) = match self.take_reached(obs.id) {
            Some((k, s3df)) if k == obs.id => (g.step(&s3df, &image)?, Made::OnTime, 1),
            Some((k, s3df)) => {
                let hops: Vec<&I> = self
                    .kept
                    .iter()
                    .filter(|(id, _)| *id > k)
                    .map(|(_, i)| i)
                    .collect();
                let first = self.kept.iter().find(|(id, _)| *id == k).map(|(_, i)| i);
                let mut f = g.step(&s3df, first.expect("take_reached keeps k's image"))?;
                let mut passes = 1;
                match self.cfg.rebase {
                    Rebase::Replay => {
                        for i in hops {
                            f = g.step(&f, i)?;
                            passes += 1;
                        }
                    }
                    Rebase::Shortest => {}
                }
                (g.step(&f, &image)?, Made::Late { s3df: k }, passes + 1)
            }
            None if obs.index() == 0 => match self.take_start_ahead(obs.id) {
                Some((k, s3df)) => (g.step(&s3df, &image)?, Made::StartFromLater { s3df: k }, 1),
                None => {
                    self.counts.starts_without_s3df += 1;
                    (g.step(&self.prev, &image)?, Made::Chained, 1)
                }
            },
            None => (g.step(&self.prev, &image)?, Made::Chained, 1),
        };
        match made {
            Made::OnTime => self.key = Some(obs.id),
            Made::Late { s3df } | Made::StartFromLater { s3df } => self.key = Some(s3df),
            Made::Chained => {}
        }
        if made != Made::Chained {
            self.counts.rebases += 1;
        }
        if matches!(made, Made::Late { .. }) {
            self.counts.late_rebases += 1;
        }
        self.counts.passes += passes;
        let feature = g.serve(&chain)?;
        self.prev = chain;
        if self.cfg.max_age > 0 {
            self.kept.push_back((obs.id, image));
            while self.kept.len() as u64 > self.cfg.max_age {
                self.kept.pop_front();
            }
        }
        Ok(Served {
            feature,
            key: self.key,
            made,
            passes,
        })
    }

    /// The newest held S3DF of an observation up to `id` that can be used now (its own, or a late
    /// one within `max_age` whose images are kept); older held ones are superseded, too-old ones
    /// counted.
    fn take_reached(&mut self, id: u64) -> Option<(u64, F)> {
        let ahead = self.held.split_off(&(id + 1));
        let reached = std::mem::replace(&mut self.held, ahead);
        let mut newest = reached.into_iter().rev();
        let (k, s3df) = newest.next()?;
        self.counts.superseded += newest.count() as u64;
        if k == id {
            return Some((k, s3df));
        }
        let kept = self.kept.iter().any(|(i, _)| *i == k);
        if id - k > self.cfg.max_age || !kept {
            self.counts.too_old += 1;
            return None;
        }
        Some((k, s3df))
    }

    /// At an episode start: the newest held S3DF of a later observation within
    /// [`MAX_START_AHEAD`], and the ones before it dropped.
    fn take_start_ahead(&mut self, id: u64) -> Option<(u64, F)> {
        let k = *self
            .held
            .range(id..=id.saturating_add(MAX_START_AHEAD))
            .next_back()?
            .0;
        let rest = self.held.split_off(&(k + 1));
        let mut upto = std::mem::replace(&mut self.held, rest);
        let s3df = upto.remove(&k).expect("k is held");
        self.counts.superseded += upto.len() as u64;
        Some((k, s3df))
    }
}

/// The fast system of a deployment: TFPNet (R3DP), or none (DP+VGGT, naive mode: every
/// observation is served the S3DF of its chain's root, which is its own when each is a key
/// observation). The feature served is rounded to f16, as the policy trainer's feature cache stores
/// it; the chain itself stays f32, as there.
#[derive(Clone, Copy)]
pub enum Fast<'a> {
    Tfpnet(&'a crate::tfpnet::Tfpnet),
    Identity,
}

impl FastStep for Fast<'_> {
    type Feature = candle_core::Tensor;
    type Image = candle_core::Tensor;
    type Error = crate::Error;
    fn step(
        &self,
        base: &candle_core::Tensor,
        image: &candle_core::Tensor,
    ) -> crate::Result<candle_core::Tensor> {
        match self {
            Self::Tfpnet(m) => m.forward(base, image),
            Self::Identity => Ok(base.clone()),
        }
    }
    fn serve(&self, chain: &candle_core::Tensor) -> crate::Result<candle_core::Tensor> {
        as_trained(chain)
    }
}

/// A feature as the policy trainer stores it: rounded to f16, served as f32.
pub fn as_trained(t: &candle_core::Tensor) -> crate::Result<candle_core::Tensor> {
    use candle_core::DType;
    Ok(t.to_dtype(DType::F16)?.to_dtype(DType::F32)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `G` on expressions: a feature is the formula that made it, so a test reads which chain
    /// was computed.
    struct Sym;
    impl FastStep for Sym {
        type Feature = String;
        type Image = u64;
        type Error = std::convert::Infallible;
        fn step(&self, base: &String, image: &u64) -> Result<String, Self::Error> {
            Ok(format!("G({base},I{image})"))
        }
    }

    fn s(id: u64) -> String {
        format!("S{id}")
    }

    /// The chain the policy trained on at `j` with key observations every τ from `start`, every
    /// S3DF on time: what lockstep and in process compute.
    fn trained(start: u64, j: u64, tau: u64) -> String {
        let k = start + (j - start) / tau * tau;
        let mut f = format!("G({},I{k})", s(k));
        for i in k + 1..=j {
            f = format!("G({f},I{i})");
        }
        f
    }

    fn core(tau: u64, max_age: u64) -> Afsc<String, u64> {
        Afsc::new(Config::deploy(tau, max_age), "Z".into())
    }

    fn obs(id: u64, start: u64) -> Obs {
        Obs {
            id,
            episode_start: start,
        }
    }

    /// Runs ids `start..end` of one episode; S3DFs of key observations arrive `delay` observations
    /// late (delivered before the observation at which they arrive); `None`: never.
    fn run(a: &mut Afsc<String, u64>, start: u64, end: u64, delay: Option<u64>) -> Vec<String> {
        let tau = a.config().schedule.tau;
        let mut due: Vec<u64> = Vec::new();
        let mut out = Vec::new();
        for id in start..end {
            let o = obs(id, start);
            if (id - start).is_multiple_of(tau) {
                due.push(id);
            }
            if let Some(d) = delay {
                due.retain(|&k| {
                    let arrived = k + d <= id;
                    if arrived {
                        a.s3df(k, s(k));
                    }
                    !arrived
                });
            }
            out.push(a.observe(o, id, &Sym).unwrap().feature);
        }
        out
    }

    #[test]
    fn on_time_s3dfs_give_the_trained_chain() {
        let mut a = core(4, 8);
        let got = run(&mut a, 0, 13, Some(0));
        for (j, f) in got.iter().enumerate() {
            assert_eq!(f, &trained(0, j as u64, 4), "observation {j}");
        }
        let c = a.counts();
        assert_eq!((c.rebases, c.late_rebases, c.passes), (4, 0, 13));
    }

    #[test]
    fn a_late_s3df_is_replayed_onto_the_trained_chain() {
        for delay in 1..=3 {
            let mut a = core(4, 8);
            let got = run(&mut a, 10, 23, Some(delay));
            for (n, f) in got.iter().enumerate() {
                let j = 10 + n as u64;
                let k = 10 + (n as u64) / 4 * 4;
                if j - k >= delay {
                    assert_eq!(f, &trained(10, j, 4), "delay {delay}, observation {j}");
                } else {
                    // Before the key observation's S3DF arrives: the previous chain goes on.
                    assert!(!f.contains(&s(k)), "delay {delay} obs {j}: {f}");
                    assert!(f.ends_with(&format!("I{j})")), "{f}");
                }
            }
            let c = a.counts();
            assert_eq!(c.late_rebases, 3, "delay {delay}: the 3 later key frames");
            // The start waited for nothing here: it chained from the zero feature.
            assert_eq!(c.starts_without_s3df, 1, "delay {delay}");
            assert!(got[0].starts_with("G(Z,"), "{}", got[0]);
        }
    }

    #[test]
    fn the_shortest_rebase_skips_the_observations_between() {
        let mut a = Afsc::new(
            Config {
                rebase: Rebase::Shortest,
                ..Config::deploy(4, 8)
            },
            "Z".to_string(),
        );
        a.observe(obs(0, 0), 0, &Sym).unwrap();
        for id in 1..=4 {
            a.observe(obs(id, 0), id, &Sym).unwrap();
        }
        a.s3df(4, s(4));
        let r = a.observe(obs(7, 0), 7, &Sym).unwrap();
        assert_eq!(r.feature, "G(G(S4,I4),I7)");
        assert_eq!(
            (r.made, r.passes, r.key),
            (Made::Late { s3df: 4 }, 2, Some(4))
        );
    }

    #[test]
    fn an_s3df_older_than_the_bound_is_not_rebased_onto() {
        let mut a = core(4, 2);
        a.s3df(0, s(0));
        for id in 0..7 {
            a.observe(obs(id, 0), id, &Sym).unwrap();
        }
        // S3DF of 4 arrives at 7: three back, the bound is 2.
        a.s3df(4, s(4));
        let r = a.observe(obs(7, 0), 7, &Sym).unwrap();
        assert_eq!((r.made, r.key), (Made::Chained, Some(0)));
        assert_eq!(r.feature, trained(0, 7, 8));
        assert_eq!(a.counts().too_old, 1);
        // Within the bound it is: S3DF of 8 at 10.
        a.observe(obs(8, 0), 8, &Sym).unwrap();
        a.observe(obs(9, 0), 9, &Sym).unwrap();
        a.s3df(8, s(8));
        let r = a.observe(obs(10, 0), 10, &Sym).unwrap();
        assert_eq!(r.feature, trained(0, 10, 4));
        assert_eq!((r.made, r.passes), (Made::Late { s3df: 8 }, 3));
    }

    #[test]
    fn max_age_zero_uses_on_time_s3dfs_only() {
        let mut a = core(2, 0);
        a.s3df(0, s(0));
        a.observe(obs(0, 0), 0, &Sym).unwrap();
        a.observe(obs(1, 0), 1, &Sym).unwrap();
        a.observe(obs(2, 0), 2, &Sym).unwrap();
        a.s3df(2, s(2));
        let r = a.observe(obs(3, 0), 3, &Sym).unwrap();
        assert_eq!(r.made, Made::Chained);
        assert_eq!(a.counts().too_old, 1);
    }

    #[test]
    fn early_s3dfs_wait_for_their_observation() {
        let mut a = core(4, 8);
        // The slow path is ahead: S3DFs of 0 and 4 arrive before observation 0.
        a.s3df(0, s(0));
        a.s3df(4, s(4));
        assert!(!a.wants(&obs(0, 0)) && !a.wants(&obs(4, 0)) && a.wants(&obs(8, 0)));
        let got = run(&mut a, 0, 6, None);
        for (j, f) in got.iter().enumerate() {
            assert_eq!(f, &trained(0, j as u64, 4), "observation {j}");
        }
        assert_eq!(a.counts().superseded, 0);
    }

    #[test]
    fn out_of_order_duplicate_and_other_episode_s3dfs_are_dropped_and_counted() {
        let mut a = core(4, 8);
        a.s3df(0, s(0));
        a.s3df(0, s(0));
        assert_eq!(a.counts().duplicates, 1);
        for id in 0..6 {
            if id == 5 {
                a.s3df(4, s(4));
            }
            a.observe(obs(id, 0), id, &Sym).unwrap();
        }
        // 4 is the root now: an S3DF of 0 (or 4 again) is stale.
        a.s3df(0, s(0));
        a.s3df(4, s(4));
        let c = a.counts();
        assert_eq!((c.out_of_order, c.duplicates), (1, 2));
        // A new episode from 100: an S3DF of the old one is dropped.
        a.s3df(100, s(100));
        a.observe(obs(100, 100), 100, &Sym).unwrap();
        a.s3df(5, s(5));
        assert_eq!(a.counts().dropped, 1);
        // Two S3DFs held for reached observations: the older one is superseded.
        a.observe(obs(101, 100), 101, &Sym).unwrap();
        a.s3df(102, s(102));
        a.s3df(103, s(103));
        a.observe(obs(102, 100), 102, &Sym).unwrap();
        let r = a.observe(obs(103, 100), 103, &Sym).unwrap();
        assert_eq!(r.made, Made::OnTime);
        // 102's was used at 102; nothing was superseded there.
        assert_eq!(a.counts().superseded, 0);
        a.s3df(104, s(104));
        a.s3df(105, s(105));
        a.observe(obs(104, 100), 104, &Sym).unwrap();
        let c = a.counts();
        assert_eq!(c.superseded, 0, "105 is ahead of 104: held");
        // 105's frame never came (dropped before the fast path): no image to replay from.
        let r = a.observe(obs(106, 100), 106, &Sym).unwrap();
        assert_eq!(r.made, Made::Chained);
        assert_eq!(a.counts().too_old, 1);
    }

    #[test]
    fn each_episode_starts_from_its_own_s3df_and_never_from_the_last_episode() {
        let mut a = core(4, 8);
        let first = run(&mut a, 0, 6, Some(0));
        assert_eq!(first[5], trained(0, 5, 4));
        // The next episode from 6: its own S3DF (every key observation counts from its start).
        let second = run(&mut a, 6, 12, Some(0));
        for (n, f) in second.iter().enumerate() {
            assert_eq!(f, &trained(6, 6 + n as u64, 4), "observation {}", 6 + n);
        }
        // Late at a start (realtime after the start wait gave up): the previous episode's feature
        // for one observation, then the replay.
        let third = run(&mut a, 12, 15, Some(1));
        assert!(third[0].contains("I11)"), "{}", third[0]);
        assert_eq!(third[1], trained(12, 13, 4));
        assert_eq!(a.counts().starts_without_s3df, 1);
        assert_eq!(a.counts().episodes, 3);
    }

    #[test]
    fn a_start_without_its_own_s3df_takes_a_later_one_of_its_episode() {
        let mut a = core(4, 8);
        a.s3df(20, s(20));
        assert!(a.start_base_held(&obs(18, 18)));
        let r = a.observe(obs(18, 18), 18, &Sym).unwrap();
        assert_eq!(r.feature, "G(S20,I18)");
        assert_eq!(r.made, Made::StartFromLater { s3df: 20 });
        assert_eq!(a.counts().starts_without_s3df, 0);
        // Too far ahead is not taken.
        let mut b = core(4, 8);
        b.s3df(18 + MAX_START_AHEAD + 1, s(0));
        assert!(!b.start_base_held(&obs(18, 18)));
    }

    #[test]
    fn ids_going_back_restart_the_chain() {
        let mut a = core(4, 8);
        run(&mut a, 0, 10, Some(0));
        a.s3df(9, s(9));
        // The camera restarted without a start count: ids from 0 again. The held S3DF of the old
        // 9 is not the new 9's.
        let r = a.observe(obs(0, 0), 0, &Sym).unwrap();
        assert_eq!(r.made, Made::Chained);
        a.s3df(0, s(0));
        let r = a.observe(obs(1, 0), 1, &Sym).unwrap();
        assert_eq!(r.feature, "G(G(S0,I0),I1)");
        let c = a.counts();
        assert_eq!((c.restarts, c.episodes, c.starts_without_s3df), (1, 2, 1));
        for id in 2..10 {
            let r = a.observe(obs(id, 0), id, &Sym).unwrap();
            assert_ne!(r.made, Made::Late { s3df: 9 }, "observation {id}");
        }
    }

    #[test]
    fn a_phase_gives_the_training_chains_of_other_residues() {
        let sch = Schedule { tau: 4, phase: 3 };
        let keys: Vec<u64> = (0..12).filter(|&i| sch.is_key(i)).collect();
        assert_eq!(keys, [0, 3, 7, 11]);
        assert_eq!((0..9).filter(|&i| Schedule::every(4).is_key(i)).count(), 3);
    }

    #[test]
    fn many_held_s3dfs_are_bounded() {
        let mut a = core(1, 8);
        for id in 0..(MAX_HELD as u64 + 3) {
            a.s3df(id, s(id));
        }
        assert_eq!(a.counts().dropped, 3);
        assert!(a.wants(&obs(0, 0)), "the oldest were pushed out");
    }
}
