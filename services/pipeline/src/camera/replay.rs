//! The replay source: frames of one or more MCAP recordings in file order — bit-exact pixels,
//! calibration and proprio; ids renumbered consecutively across files, capture time stamped live.

use anyhow::{Result, ensure};
use r3dp_schemas::{FrameHeader, clock};
use r3dp_settings::Pipeline;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Frames of one or more recordings, in file order.
pub struct ReplaySource {
    files: Vec<PathBuf>,
    file: usize,
    frames: std::vec::IntoIter<(u64, FrameHeader, Vec<u8>)>,
    /// Log time of the previous frame of the current file, for pacing.
    prev_log: Option<u64>,
    due: Option<Instant>,
    speed: f64,
    period: Duration,
}

impl ReplaySource {
    /// The recordings `camera.replay` names, the first one loaded.
    pub fn open(p: &Pipeline) -> Result<Self> {
        let Some(path) = &p.camera.replay else {
            anyhow::bail!("camera source replay needs pipeline.camera.replay = FILE|DIR");
        };
        let files = r3dp_settings::replay_files(path).map_err(anyhow::Error::msg)?;
        let mut r = Self {
            files,
            file: 0,
            frames: Vec::new().into_iter(),
            prev_log: None,
            due: None,
            speed: p.camera.speed,
            period: p.period(),
        };
        r.load(0, p)?;
        Ok(r)
    }

    fn load(&mut self, file: usize, p: &Pipeline) -> Result<()> {
        let path = &self.files[file];
        let rec = r3dp_recording::Recording::read(path)?;
        // An episode file is one episode (its headers predate the episode counter; the seed is in
        // its metadata, which files of schema v1 lack in their headers); a session's frames keep
        // the counters the live camera stamped.
        let episode = r3dp_sim::episode::is_episode(&rec)
            .then(|| r3dp_sim::episode::meta_of(path, &rec).map(|m| m.seed))
            .transpose()?;
        let mut frames = Vec::new();
        for (i, m) in rec.on("/frames").enumerate() {
            let (mut h, payload) = r3dp_sim::episode::decode_frame(path, i, &m.data)?;
            if let Some(seed) = episode {
                h.episode_frame = i as u32;
                h.episode_seed = seed;
            }
            ensure!(
                (h.num_views, h.height, h.width, h.proprio_len)
                    == (p.views, p.height, p.width, p.proprio_dim),
                "{}: frame {i} has {} views of {}×{} and {} proprio values; the pipeline is configured \
                 for {} views of {}×{} and {} proprio values",
                path.display(),
                h.num_views,
                h.width,
                h.height,
                h.proprio_len,
                p.views,
                p.width,
                p.height,
                p.proprio_dim
            );
            frames.push((m.log_time, h, payload));
        }
        ensure!(
            !frames.is_empty(),
            "{}: no /frames messages",
            path.display()
        );
        tracing::info!(file = %path.display(), frames = frames.len(), "replaying");
        self.file = file;
        self.frames = frames.into_iter();
        self.prev_log = None;
        Ok(())
    }

    /// The next recorded frame as frame `id`, paced by the recording's log times over `speed`;
    /// `None` when every file is played.
    pub fn next(
        &mut self,
        p: &Pipeline,
        id: u64,
        payload: &mut [u8],
    ) -> Result<Option<FrameHeader>> {
        let (log, mut h, data) = loop {
            match self.frames.next() {
                Some(f) => break f,
                None if self.file + 1 < self.files.len() => self.load(self.file + 1, p)?,
                None => return Ok(None),
            }
        };
        if self.speed > 0.0 {
            let gap = self
                .prev_log
                .map_or(self.period, |p| Duration::from_nanos(log.saturating_sub(p)));
            let due = self
                .due
                .map_or_else(Instant::now, |d| d + gap.div_f64(self.speed));
            super::sleep_until(due);
            self.due = Some(due);
        }
        self.prev_log = Some(log);
        ensure!(
            data.len() == payload.len(),
            "recorded frame payload has {} bytes, the pipeline's frames have {}",
            data.len(),
            payload.len()
        );
        payload.copy_from_slice(&data);
        h.frame_id = id;
        h.t_capture_ns = clock::monotonic_ns();
        Ok(Some(h))
    }

    /// The end-of-run line.
    pub fn report(&self) -> String {
        format!("; replayed {} file(s)", self.file + 1)
    }
}
