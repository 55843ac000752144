//! The five pipeline stages as library loops, each run by a thin binary under `services/`:
//! [`camera`], [`slow_encoder`], [`fast_encoder`], [`fuser`], [`policy`].
//!
//! Every stage: builds its models (CPU presets, seeded weights — checkpoints come later), opens its
//! ports, prints `ready` on stdout, runs until its input ends or SIGINT/SIGTERM, records per-stage HDR
//! latencies (queue wait = send → receive, compute, end-to-end = capture → done) and writes them to
//! `<out>/<stage>.json` on exit.
//!
//! Modes (`design.md` §2): **realtime** — the fast encoder never waits for the slow one and rebases
//! whenever a newer S3DF has arrived; **lockstep** — every stream is lossless, key frames are exactly
//! the ids ≡ 0 (mod τ) and the fast encoder waits for their S3DF (deterministic); **naive** — VGGT on
//! every frame and no TFPNet (the DP+VGGT baseline).

pub mod camera;
pub mod config;
pub mod fast_encoder;
pub mod fuser;
pub mod policy;
pub mod slow_encoder;
mod stage;

pub use config::{Mode, PipelineArgs};
