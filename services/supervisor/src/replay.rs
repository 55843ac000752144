//! `r3dp replay SESSION --check`: re-run the recorded pipeline in lockstep from the session's camera
//! messages and compare every stage's outputs with the recorded ones.

use crate::config::{self, Camera, Config, Mode, Resolver, Source};
use crate::session::{self, Comparison, Recorder, Session, SessionInfo, Tolerance};
use crate::{Outcome, Supervisor};
use r3dp_schemas::Stage;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

/// Replay errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Session(#[from] session::Error),
    /// Not `#[from]`: the message already carries the config error, and as a source too it would
    /// print twice in an `anyhow` chain.
    #[error("the session's embedded config: {0}")]
    Config(config::ConfigError),
    #[error(transparent)]
    Run(#[from] crate::Error),
    #[error(
        "{path}: recorded in {mode} mode; only lockstep and naive sessions replay deterministically"
    )]
    NotDeterministic { path: PathBuf, mode: String },
    #[error("the replayed pipeline did not finish: {0}")]
    Failed(String),
    #[error(transparent)]
    Schema(#[from] r3dp_schemas::SchemaError),
}

impl From<config::ConfigError> for Error {
    fn from(e: config::ConfigError) -> Self {
        Self::Config(e)
    }
}

/// Changes to the recorded pipeline (to show that a check catches them).
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub tau: Option<u64>,
    pub seed: Option<u64>,
    /// The folder that relative paths in the embedded config (the model bundle, teacher, TFPNet)
    /// resolve against, as the recording resolved them against its config's folder; `None`: the
    /// session's own folder, so a session kept beside its config (the goldens) replays from any
    /// working directory.
    pub config_dir: Option<PathBuf>,
}

/// A finished replay: its own session file and the comparison.
pub struct Replayed {
    pub session: PathBuf,
    pub comparison: Comparison,
    pub frames: usize,
}

/// The config a session embeds, rebuilt to replay it: camera from the session itself, as fast as the
/// pipeline takes frames, in a fresh namespace, writing under `out` — every change an override, so
/// every check runs again (the replay geometry against the session's frames included).
pub fn replay_config(s: &Session, out: &Path, o: &Overrides) -> Result<Config, Error> {
    let base = match &o.config_dir {
        Some(d) => d.clone(),
        None => std::path::absolute(&s.path)
            .unwrap_or_else(|_| s.path.clone())
            .parent()
            .map_or_else(|| PathBuf::from("."), Path::to_owned),
    };
    let mut c = config::parse(
        &format!("{} (embedded config)", s.path.display()),
        &s.config,
        &Resolver::standard(&base),
    )?;
    if !c.pipeline.mode.is_deterministic() {
        return Err(Error::NotDeterministic {
            path: s.path.clone(),
            mode: s.mode.clone(),
        });
    }
    let replay = Camera {
        source: Source::Replay,
        task: c.pipeline.camera.task.clone(),
        sim_seed: 0,
        replay: Some(std::path::absolute(&s.path).unwrap_or_else(|_| s.path.clone())),
        speed: 0.0,
        ..Camera::default()
    };
    c.apply(&config::Overrides {
        namespace: Some(r3dp_schemas::Namespace::unique("replay").to_string()),
        out: Some(out.to_owned()),
        duration: Some(900.0),
        camera: Some(replay),
        tau: o.tau,
        seed: o.seed,
        ..config::Overrides::default()
    })?;
    c.extra_frame_readers = 1;
    // The recording run may have bounded the camera; the replay plays the whole session.
    for n in &mut c.nodes {
        if n.stage == Some(Stage::Camera) {
            strip_flag(&mut n.args, "--frames");
        }
    }
    Ok(c)
}

fn strip_flag(args: &mut Vec<String>, flag: &str) {
    if let Some(i) = args.iter().position(|a| a == flag) {
        args.drain(i..(i + 2).min(args.len()));
    }
}

/// Records `config`'s run to `path` while it runs; the run ends when the camera is done and every
/// frame it sent has its action chunk recorded.
pub fn run_recorded(
    config: &Config,
    path: &Path,
    digests: bool,
) -> Result<(crate::RunReport, PathBuf), Error> {
    let ns = r3dp_schemas::Namespace::new(&config.pipeline.namespace)?;
    let lossless = config.pipeline.mode != Mode::Realtime;
    let rec = Recorder::start(
        &ns,
        path,
        SessionInfo {
            config: config.text.clone(),
            mode: config.pipeline.mode.as_str().to_owned(),
            tau: config.pipeline.tau,
            digests,
        },
        lossless,
    )?;
    let progress = rec.progress.clone();
    let run = Supervisor::new(config.clone()).run_until(|st| {
        let frames = progress.frames.load(Ordering::Relaxed);
        st.camera_finished && frames > 0 && progress.actions.load(Ordering::Relaxed) >= frames
    });
    let file = rec.finish()?;
    Ok((run?, file))
}

/// Replays `session` and compares.
pub fn check(
    session: &Path,
    work: &Path,
    o: &Overrides,
    tolerance: &BTreeMap<String, Tolerance>,
) -> Result<Replayed, Error> {
    let recorded = Session::read(session)?;
    let config = replay_config(&recorded, &work.join("run"), o)?;
    let new_path = work.join("replay.mcap");
    // The replay's own session embeds the *recorded* config text, so blessing it keeps the recipe.
    let (run, file) = run_recorded(&config, &new_path, recorded.digests)?;
    if let Outcome::Failed(why) = run.outcome {
        return Err(Error::Failed(why));
    }
    let replay = Session::read(&file)?;
    let comparison = session::compare(&recorded, &replay, tolerance)?;
    Ok(Replayed {
        session: file,
        comparison,
        frames: recorded.frame_count(),
    })
}
