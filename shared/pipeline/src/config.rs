//! Pipeline settings shared by every stage (the supervisor will pass the same values to each).

use r3dp_schemas::{Delivery, Namespace, Stream};
use std::path::PathBuf;

/// How the fast and slow systems cooperate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Deployment: the fast encoder never waits; it rebases on every newer S3DF.
    Realtime,
    /// Deterministic: key frames are ids ≡ 0 (mod τ), the fast encoder waits for their S3DF.
    Lockstep,
    /// VGGT on every frame, no TFPNet (DP+VGGT).
    Naive,
    /// The paper's measurement setup: one process runs VGGT on the key frames (ids ≡ 0 mod τ) in
    /// line with TFPNet on the others, so a key frame's latency includes the VGGT encode. No
    /// slow-encoder process.
    Inline,
}

/// Settings every stage takes (one flag set, so one config drives all processes).
#[derive(Debug, Clone, clap::Args)]
pub struct PipelineArgs {
    /// Pipeline namespace (isolates iceoryx2 resources).
    #[arg(long)]
    pub namespace: String,
    /// Cooperation mode.
    #[arg(long, value_enum, default_value = "realtime")]
    pub mode: Mode,
    /// Key-frame period τ in frames (ignored in naive mode, where every frame is a key frame).
    #[arg(long, default_value_t = 8)]
    pub tau: u64,
    /// Views per frame.
    #[arg(long, default_value_t = 2)]
    pub views: u32,
    /// Image height (a multiple of 14, at least 32).
    #[arg(long, default_value_t = 126)]
    pub height: u32,
    /// Image width (a multiple of 14, at least 32).
    #[arg(long, default_value_t = 224)]
    pub width: u32,
    /// Proprioception values per frame (the simulator's: x, y, z, yaw, opening per arm).
    #[arg(long, default_value_t = 10)]
    pub proprio_dim: u32,
    /// Action values per step (the simulator's: x, y, z, yaw, grip per arm).
    #[arg(long, default_value_t = 10)]
    pub action_dim: u32,
    /// Seed of the random weights and the diffusion noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Camera rate, Hz (also the action step period).
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Folder for the stage's histogram file.
    #[arg(long, default_value = "runs/pipeline")]
    pub out: PathBuf,
    /// Fault injection (supervisor tests): exit with status 3 after producing this many outputs.
    #[arg(long, hide = true)]
    pub fault_crash_after: Option<u64>,
    /// Fault injection (supervisor tests): stop working and heartbeating after this many outputs.
    #[arg(long, hide = true)]
    pub fault_hang_after: Option<u64>,
}

impl PipelineArgs {
    /// Validated namespace.
    pub fn ns(&self) -> anyhow::Result<Namespace> {
        Ok(Namespace::new(&self.namespace)?)
    }

    /// Checks the settings every stage relies on.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.tau >= 1, "--tau must be at least 1, got {}", self.tau);
        anyhow::ensure!(
            self.height.is_multiple_of(14)
                && self.width.is_multiple_of(14)
                && self.height >= 32
                && self.width >= 32,
            "--height {} / --width {}: expected multiples of 14, at least 32",
            self.height,
            self.width
        );
        anyhow::ensure!(
            (1..=4).contains(&self.views),
            "--views must be 1..=4, got {}",
            self.views
        );
        anyhow::ensure!(
            self.rate_hz > 0.0 && self.rate_hz.is_finite(),
            "--rate-hz must be positive, got {}",
            self.rate_hz
        );
        Ok(())
    }

    /// τ as used: 1 in naive mode.
    pub fn key_period(&self) -> u64 {
        if self.mode == Mode::Naive {
            1
        } else {
            self.tau
        }
    }

    /// Delivery of `stream` in this mode: lockstep and naive are lossless end to end.
    pub fn delivery(&self, stream: Stream) -> Delivery {
        match self.mode {
            Mode::Realtime | Mode::Inline => stream.realtime_delivery(),
            Mode::Lockstep | Mode::Naive => Delivery::Lossless { depth: 4 },
        }
    }
}
