//! The policy: DDIM sampling of an action chunk from the fused embedding + proprio; publishes the chunk
//! with step `k` due at `t_obs + k·dt`. The noise is seeded by the frame id, so lockstep runs repeat
//! bit for bit.

use crate::config::PipelineArgs;
use crate::stage::{self, Latency};
use anyhow::Result;
use r3dp_models::policy::HORIZON;
use r3dp_schemas::{ActionChunkHeader, Stage, Stream, TensorHeader, clock};
use r3dp_transport::{PortOptions, ReadMode, Transport, shutdown};
use std::time::Duration;

/// Runs until SIGTERM.
pub fn run(c: PipelineArgs) -> Result<()> {
    c.validate()?;
    let embedding_dim = stage::encoder(&c)?.embedding_dim();
    let head = stage::policy(&c, embedding_dim)?;
    let tp = Transport::new(&c.ns()?, "policy")?;
    let mut fused = tp.subscriber::<TensorHeader>(
        Stream::Fused,
        ReadMode::Queue,
        PortOptions::default().delivery(c.delivery(Stream::Fused)),
    )?;
    let chunk_bytes = HORIZON * c.action_dim as usize * 4;
    let mut out = tp.publisher::<ActionChunkHeader>(
        Stream::Actions,
        PortOptions::new(chunk_bytes).delivery(c.delivery(Stream::Actions)),
    )?;
    println!("ready");
    let mut lat = Latency::new("policy", &c);
    let dt_ns = (1e9 / c.rate_hz) as u64;
    while !shutdown::requested() {
        lat.tick();
        lat.dropped = fused.stats().dropped;
        let Some(r) = fused.wait_next(Duration::from_millis(100))? else {
            continue;
        };
        let fh = *r.header();
        lat.received(&fh);
        let t0 = clock::monotonic_ns();
        let cond = stage::read_tensor(&r)?;
        drop(r);
        let chunk = head.act(
            &cond,
            c.seed ^ fh.source_frame_id.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        )?;
        let now = lat.done(t0, fh.t_capture_ns);
        let mut h = ActionChunkHeader {
            obs_frame_id: fh.source_frame_id,
            t_obs_ns: fh.t_capture_ns,
            dt_ns,
            horizon: HORIZON as u32,
            action_dim: c.action_dim,
            stage_done_ns: fh.stage_done_ns,
            ..Default::default()
        };
        h.stage_done_ns[Stage::Policy as usize] = now;
        let stale = (0..h.horizon).filter(|&k| h.step_time_ns(k) <= now).count();
        lat.hist
            .record_ns("policy.stale_steps_plus_one", stale as u64 + 1);
        // 448 bytes per chunk: a copy into shared memory is cheaper than managing a loan here.
        stage::sent(out.send_copy(h, bytemuck::cast_slice(&chunk)))?;
    }
    lat.finish(&c)?;
    Ok(())
}
