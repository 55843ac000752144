//! The five pipeline services as library loops — [`camera`], [`slow_encoder`], [`fast_encoder`],
//! [`fuser`], [`policy`] — run as subcommands of the one `r3dp` binary (`r3dp camera --config FILE
//! --node ID`), which the supervisor starts.
//!
//! Every service: loads the resolved config it was started with ([`ServiceArgs`]), builds its
//! models ([`models`]: CPU presets with a trained [`bundle`]'s weights, or seeded ones), opens its ports, prints
//! `ready` on stdout, runs until its input ends or SIGINT/SIGTERM, records per-stage HDR latencies and
//! heartbeats ([`monitor`]) and writes the histograms to `<out>/<node>/<stage>.json` on exit.
//!
//! Modes (`design.md` §2), each serving the features of the one AFSC core (`r3dp_models::afsc`):
//! **realtime** — the fast encoder never waits for the slow one (but at an episode start) and
//! replays the trained chain from a late S3DF when it arrives; **lockstep** — every stream is lossless, key frames are exactly
//! the ids ≡ 0 (mod τ), the fast encoder waits for their S3DF and a simulator camera runs on simulated
//! time (deterministic on any machine); **naive** — VGGT on every frame and no TFPNet (the DP+VGGT
//! baseline); **inline** — VGGT inside the fast encoder on the key frames (the paper's measurement).

pub mod bundle;
pub mod camera;
pub mod fast_encoder;
pub mod frame;
pub mod fuser;
pub mod inbox;
pub mod models;
pub mod monitor;
pub mod policy;
mod service;
pub mod slow_encoder;
pub mod wire;

pub use r3dp_settings::{Mode, Pipeline};
pub use service::{Service, ServiceArgs, has_capability};
