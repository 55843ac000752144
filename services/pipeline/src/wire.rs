//! Tensors on the wire: candle tensors into and out of loaned shared-memory samples, and the send
//! outcome a stage loop acts on.

use anyhow::Result;
use candle_core::{Device, Tensor};
use r3dp_schemas::{FrameHeader, Stage, TensorHeader, TensorKind};
use r3dp_transport::{Publisher, Received, SendReport};

/// Sends `t` (f32) with `header` (its kind, frame ids and stage times set by the caller).
pub fn send_tensor(
    publisher: &mut Publisher<TensorHeader>,
    mut header: TensorHeader,
    t: &Tensor,
) -> Result<()> {
    header.dtype = r3dp_schemas::DType::F32 as u32;
    header.set_shape(t.dims());
    let data = t.flatten_all()?.to_vec1::<f32>()?;
    let mut loan = publisher.loan(data.len() * 4)?;
    // One copy from candle's storage into shared memory; the consumer reads it in place.
    loan.payload_f32_mut()?.copy_from_slice(&data);
    *loan.header_mut() = header;
    sent(loan.send())
}

/// A send's outcome for a stage loop: a lossless send abandoned because shutdown was requested is
/// not an error — the loop sees the request next and exits through its normal path, so it still
/// writes its histograms and exits 0.
pub fn sent(r: r3dp_transport::Result<SendReport>) -> Result<()> {
    match r {
        Ok(_) => Ok(()),
        Err(r3dp_transport::Error::Interrupted { service }) => {
            tracing::debug!(%service, "send abandoned at shutdown");
            Ok(())
        }
        Err(e) => Err(e.into()),
    }
}

/// A received tensor as a candle tensor (one copy out of shared memory into candle's storage).
pub fn read_tensor(r: &Received<TensorHeader>) -> Result<Tensor> {
    let dims: Vec<usize> = r.header().dims().iter().map(|&d| d as usize).collect();
    Ok(Tensor::from_slice(r.payload_f32()?, dims, &Device::Cpu)?)
}

/// The header of a feature tensor (S3DF, R3DF) computed for `frame`: its ids, episode seed and frame,
/// capture time, taps and the camera's send time as the camera stage's done time.
pub fn feature_header(
    kind: TensorKind,
    frame: &FrameHeader,
    key: u64,
    taps: &[u32],
) -> TensorHeader {
    let mut h = TensorHeader {
        kind: kind as u32,
        source_frame_id: frame.frame_id,
        keyframe_id: key,
        t_capture_ns: frame.t_capture_ns,
        episode_seed: frame.episode_seed,
        episode_frame: frame.episode_frame,
        ..Default::default()
    };
    h.set_taps(taps);
    h.stage_done_ns[Stage::Camera as usize] = frame.meta.t_send_ns;
    h
}

/// Marks stage `s` done at `now` in a tensor header.
pub fn stamp(h: &mut TensorHeader, s: Stage, now: u64) {
    h.stage_done_ns[s as usize] = now;
}

#[cfg(test)]
mod tests {
    use super::*;
    use r3dp_schemas::{Delivery, Namespace, Stream};
    use r3dp_transport::{PortOptions, ReadMode, Transport};

    #[test]
    fn a_tensor_sent_is_read_back_with_its_shape_values_and_header() {
        let ns = Namespace::unique("wire-unit");
        let tp = Transport::new(&ns, "wire-test").unwrap();
        let lossless =
            PortOptions::new(4 * 2 * 3 * 5 * 4).delivery(Delivery::Lossless { depth: 4 });
        let mut publisher = tp
            .publisher::<TensorHeader>(Stream::R3df, lossless)
            .unwrap();
        let mut subscriber = tp
            .subscriber::<TensorHeader>(
                Stream::R3df,
                ReadMode::Queue,
                PortOptions::default().delivery(Delivery::Lossless { depth: 4 }),
            )
            .unwrap();
        publisher.update_connections().unwrap();
        let values: Vec<f32> = (0..120).map(|i| i as f32 * 0.25 - 7.0).collect();
        let t = Tensor::from_vec(values.clone(), (4, 2, 3, 5), &Device::Cpu).unwrap();
        let mut h = TensorHeader {
            kind: TensorKind::R3df as u32,
            source_frame_id: 11,
            keyframe_id: 8,
            ..Default::default()
        };
        stamp(&mut h, Stage::FastEncoder, 42);
        send_tensor(&mut publisher, h, &t).unwrap();
        let got = subscriber
            .wait_next(std::time::Duration::from_secs(5))
            .unwrap()
            .expect("the tensor arrives");
        assert_eq!(
            (got.header().source_frame_id, got.header().keyframe_id),
            (11, 8)
        );
        assert_eq!(got.header().stage_done_ns[Stage::FastEncoder as usize], 42);
        let back = read_tensor(&got).unwrap();
        assert_eq!(back.dims(), [4, 2, 3, 5]);
        assert_eq!(
            back.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            values
        );
    }
}

/// Steps of chunk `h` that are stale at `now_ns`: already past when it arrives. Receding
/// execution: step `k` is due at `t_obs + k·dt` (step 0, due at the observation itself, always is).
/// Chunk execution (`chunk_steps` = `n_action_steps`): step `k` drives the period after its due
/// time, as in training, so it is stale once `t_obs + (k+1)·dt` has passed; only the first
/// `chunk_steps` count, the ones that are executed.
pub fn stale_steps(
    h: &r3dp_schemas::ActionChunkHeader,
    now_ns: u64,
    chunk_steps: Option<u32>,
) -> u64 {
    match chunk_steps {
        Some(n) => (0..n.min(h.horizon))
            .filter(|&k| h.step_time_ns(k + 1) <= now_ns)
            .count() as u64,
        None => (0..h.horizon)
            .filter(|&k| h.step_time_ns(k) <= now_ns)
            .count() as u64,
    }
}

#[cfg(test)]
mod stale_tests {
    use super::*;

    #[test]
    fn a_step_is_stale_once_the_period_it_drives_has_begun_or_passed() {
        let h = r3dp_schemas::ActionChunkHeader {
            t_obs_ns: 1_000,
            dt_ns: 100,
            horizon: 8,
            ..Default::default()
        };
        // Receding: step 0 is due at the observation itself.
        assert_eq!(stale_steps(&h, 1_000, None), 1);
        assert_eq!(stale_steps(&h, 1_250, None), 3);
        // Chunk execution: step k drives [t_obs + k·dt, t_obs + (k+1)·dt); a chunk back within
        // the first period loses nothing, one 250 ns late loses steps 0 and 1.
        assert_eq!(stale_steps(&h, 1_050, Some(8)), 0);
        assert_eq!(stale_steps(&h, 1_250, Some(8)), 2);
        // Only the executed steps count.
        assert_eq!(stale_steps(&h, 9_000, Some(4)), 4);
    }
}
