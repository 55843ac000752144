//! Datasets from the MCAP episodes that `r3dp record` writes.
//!
//! The split is by episode seed (`seed % validation_seed_modulo == 0` → validation), never by
//! frame: consecutive frames of one episode are nearly identical, so a frame split would leak.
//! Held-out evaluation episodes are recorded with other seeds into another folder.

use crate::{Error, Result, io_err, stream};
use candle_core::{Device, Tensor};
use r3dp_sim::Episode;
use r3dp_sim::episode::DEPTH_UNIT_M;
use rand::Rng;
use std::path::{Path, PathBuf};

/// The `*.mcap` files of `dir`, sorted by name.
pub fn list_episodes(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::Data {
        path: dir.to_owned(),
        why: format!("cannot list the episode folder: {e}"),
    })?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::Data {
            path: dir.to_owned(),
            why: "no *.mcap episodes (record some with `r3dp record`)".into(),
        });
    }
    Ok(files)
}

/// CRC-32 over the files' names and bytes, in order: the sidecar's `data_hash`.
pub fn hash_files(files: &[PathBuf]) -> Result<String> {
    let mut h = crc32fast::Hasher::new();
    for f in files {
        h.update(f.file_name().map_or(&[][..], |n| n.as_encoded_bytes()));
        h.update(&std::fs::read(f).map_err(io_err(f))?);
    }
    Ok(format!("{:08x}", h.finalize()))
}

/// One multi-view frame with its geometry ground truth.
#[derive(Debug, Clone)]
pub struct GeoFrame {
    pub task: String,
    pub episode_seed: u64,
    pub frame: usize,
    /// Planar RGB8 `[V, 3, H, W]`.
    pub rgb: Vec<u8>,
    /// `[V, H, W]` depth in metres, 0 where nothing was hit.
    pub depth: Vec<f32>,
    /// `[V, H, W]` object ids.
    pub ids: Vec<u8>,
    /// Per view `K` (row-major 3×3) and `T_cw` (row-major 4×4).
    pub k: Vec<[f64; 9]>,
    pub t_cw: Vec<[f64; 16]>,
}

/// Frames of a set of episodes, all at one resolution.
#[derive(Debug, Clone)]
pub struct GeoSet {
    pub views: usize,
    pub height: usize,
    pub width: usize,
    pub frames: Vec<GeoFrame>,
    /// Episodes read, `(task, seed)`, in file order.
    pub episodes: Vec<(String, u64)>,
    /// Their files, in the same order.
    pub files: Vec<PathBuf>,
}

impl GeoSet {
    /// Each episode's frames as a range of [`Self::frames`] (frames of one episode are contiguous
    /// and in time order), in the order of [`Self::episodes`].
    pub fn episode_ranges(&self) -> Vec<std::ops::Range<usize>> {
        let mut out: Vec<std::ops::Range<usize>> = Vec::with_capacity(self.episodes.len());
        for (i, f) in self.frames.iter().enumerate() {
            match out.last_mut() {
                Some(r)
                    if {
                        let p = &self.frames[r.start];
                        p.task == f.task && p.episode_seed == f.episode_seed
                    } =>
                {
                    r.end = i + 1
                }
                _ => out.push(i..i + 1),
            }
        }
        out
    }
}

/// Which episodes to take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    Train,
    Validation,
    All,
}

impl Split {
    fn keeps(self, seed: u64, modulo: u64) -> bool {
        match self {
            Self::All => true,
            Self::Validation => modulo > 0 && seed.is_multiple_of(modulo),
            Self::Train => modulo == 0 || !seed.is_multiple_of(modulo),
        }
    }
}

/// Reads every `stride`-th frame of the episodes in `files` that fall in `split`; each must carry
/// depth and the id mask (episodes recorded since #15).
pub fn load_geo(files: &[PathBuf], split: Split, modulo: u64, stride: usize) -> Result<GeoSet> {
    let stride = stride.max(1);
    let mut set: Option<GeoSet> = None;
    for path in files {
        let ep = Episode::read(path)?;
        if !split.keeps(ep.meta.seed, modulo) {
            continue;
        }
        if ep.depth.is_empty() || ep.ids.is_empty() {
            return Err(Error::Data {
                path: path.clone(),
                why: "has no /depth or /ids channel (recorded before #15?); record it again with \
                      `r3dp record`"
                    .into(),
            });
        }
        let (v, h, w) = (
            ep.meta.views.len(),
            ep.meta.height as usize,
            ep.meta.width as usize,
        );
        let s = set.get_or_insert_with(|| GeoSet {
            views: v,
            height: h,
            width: w,
            frames: Vec::new(),
            episodes: Vec::new(),
            files: Vec::new(),
        });
        if (s.views, s.height, s.width) != (v, h, w) {
            return Err(Error::Data {
                path: path.clone(),
                why: format!(
                    "{v} views of {w}×{h}; the other episodes have {} views of {}×{}",
                    s.views, s.width, s.height
                ),
            });
        }
        s.episodes
            .push((ep.meta.task.name().to_owned(), ep.meta.seed));
        s.files.push(path.clone());
        let px = v * 3 * h * w;
        for (i, ((_, hdr, payload), (depth, ids))) in ep
            .frames
            .iter()
            .zip(ep.depth.iter().zip(&ep.ids))
            .enumerate()
        {
            if i % stride != 0 {
                continue;
            }
            s.frames.push(GeoFrame {
                task: ep.meta.task.name().to_owned(),
                episode_seed: ep.meta.seed,
                frame: i,
                rgb: payload[..px].to_vec(),
                depth: depth.iter().map(|&d| f32::from(d) * DEPTH_UNIT_M).collect(),
                ids: ids.clone(),
                k: hdr.intrinsics[..v].to_vec(),
                t_cw: hdr.extrinsics[..v].to_vec(),
            });
        }
    }
    set.ok_or_else(|| Error::Data {
        path: files
            .first()
            .and_then(|f| f.parent())
            .map_or_else(PathBuf::new, Path::to_owned),
        why: format!("no episode in the {split:?} split (seed % {modulo})"),
    })
}

impl GeoFrame {
    /// World points of every pixel in view 0's camera frame, `[V, H, W, 3]` (0 where invalid).
    /// Pixel centres at `u + ½` (the renderer's convention).
    pub fn points_in_view0(&self, h: usize, w: usize) -> Vec<f32> {
        let views = self.k.len();
        let mut out = vec![0.0f32; views * h * w * 3];
        let t0 = &self.t_cw[0];
        for v in 0..views {
            let k = &self.k[v];
            let t = &self.t_cw[v];
            let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
            for y in 0..h {
                for x in 0..w {
                    let i = (v * h + y) * w + x;
                    let d = f64::from(self.depth[i]);
                    if d <= 0.0 {
                        continue;
                    }
                    let pc = [
                        (x as f64 + 0.5 - cx) / fx * d,
                        (y as f64 + 0.5 - cy) / fy * d,
                        d,
                    ];
                    // World point: R_cwᵀ (p_c − t_cw).
                    let q = [pc[0] - t[3], pc[1] - t[7], pc[2] - t[11]];
                    let pw = [
                        t[0] * q[0] + t[4] * q[1] + t[8] * q[2],
                        t[1] * q[0] + t[5] * q[1] + t[9] * q[2],
                        t[2] * q[0] + t[6] * q[1] + t[10] * q[2],
                    ];
                    for r in 0..3 {
                        out[i * 3 + r] = (t0[4 * r] * pw[0]
                            + t0[4 * r + 1] * pw[1]
                            + t0[4 * r + 2] * pw[2]
                            + t0[4 * r + 3]) as f32;
                    }
                }
            }
        }
        out
    }
}

/// Colour jitter (VGGT's and torchvision's brightness / contrast / saturation, one draw shared by
/// all views of a frame, as VGGT's co-jitter), applied with `probability`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColorJitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub probability: f64,
}

impl Default for ColorJitter {
    fn default() -> Self {
        Self {
            brightness: 0.3,
            contrast: 0.3,
            saturation: 0.3,
            probability: 0.8,
        }
    }
}

impl ColorJitter {
    /// `rgb` planar `[V, 3, H, W]` u8 → `[V, 3, H, W]` f32 in [0, 1], jittered when `rng` is given.
    pub fn apply(&self, rgb: &[u8], views: usize, rng: Option<&mut impl Rng>) -> Vec<f32> {
        let mut x: Vec<f32> = rgb.iter().map(|&b| f32::from(b) / 255.0).collect();
        let Some(rng) = rng else { return x };
        if !rng.random_bool(self.probability.clamp(0.0, 1.0)) {
            return x;
        }
        let mut factor = |j: f32| {
            if j > 0.0 {
                rng.random_range(1.0 - j..1.0 + j).max(0.0)
            } else {
                1.0
            }
        };
        let (b, c, s) = (
            factor(self.brightness),
            factor(self.contrast),
            factor(self.saturation),
        );
        let plane = x.len() / (3 * views.max(1));
        for v in 0..views {
            let img = &mut x[v * 3 * plane..(v + 1) * 3 * plane];
            let gray = |img: &[f32], i: usize| {
                0.299 * img[i] + 0.587 * img[plane + i] + 0.114 * img[2 * plane + i]
            };
            for p in img.iter_mut() {
                *p = (*p * b).clamp(0.0, 1.0);
            }
            let mean = (0..plane).map(|i| gray(img, i)).sum::<f32>() / plane as f32;
            for p in img.iter_mut() {
                *p = ((*p - mean) * c + mean).clamp(0.0, 1.0);
            }
            for i in 0..plane {
                let g = gray(img, i);
                for ch in 0..3 {
                    let p = &mut img[ch * plane + i];
                    *p = ((*p - g) * s + g).clamp(0.0, 1.0);
                }
            }
        }
        x
    }
}

/// Seeded epoch-wise shuffling: the sample of global draw `i` is `perm(i / n)[i % n]`, so any step
/// of any run can be regenerated without saved RNG state.
pub struct Shuffler {
    seed: u64,
    n: usize,
    epoch: Option<(u64, Vec<usize>)>,
}

impl Shuffler {
    pub fn new(seed: u64, n: usize) -> Self {
        Self {
            seed,
            n,
            epoch: None,
        }
    }

    /// The sample index of global draw `i`.
    pub fn get(&mut self, i: u64) -> usize {
        let n = self.n.max(1) as u64;
        let (e, pos) = (i / n, (i % n) as usize);
        if self.epoch.as_ref().is_none_or(|(k, _)| *k != e) {
            let mut perm: Vec<usize> = (0..self.n).collect();
            let mut rng = stream(self.seed, "shuffle", e);
            for j in (1..perm.len()).rev() {
                perm.swap(j, rng.random_range(0..=j));
            }
            self.epoch = Some((e, perm));
        }
        self.epoch.as_ref().map_or(0, |(_, p)| p[pos])
    }
}

/// `[n, …]` f32 tensor from a flat vector.
pub(crate) fn tensor(data: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
    Ok(Tensor::from_vec(data, shape, &Device::Cpu)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shuffler_is_a_seeded_permutation_per_epoch() {
        let mut a = Shuffler::new(3, 7);
        let first: Vec<usize> = (0..7).map(|i| a.get(i)).collect();
        let mut sorted = first.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..7).collect::<Vec<_>>());
        let second: Vec<usize> = (7..14).map(|i| a.get(i)).collect();
        assert_ne!(first, second, "each epoch reshuffles");
        // A fresh shuffler asked for a late draw first gives the same sample (resume).
        let mut b = Shuffler::new(3, 7);
        assert_eq!(b.get(10), second[3]);
        assert_eq!(b.get(2), first[2]);
    }

    #[test]
    fn jitter_is_off_without_a_generator_and_stays_in_range() {
        let rgb: Vec<u8> = (0..2 * 3 * 4).map(|i| (i * 10) as u8).collect();
        let j = ColorJitter::default();
        let plain = j.apply(&rgb, 2, None::<&mut rand_chacha::ChaCha8Rng>);
        assert_eq!(plain[5], 50.0 / 255.0);
        let mut rng = stream(1, "jitter", 0);
        let mut changed = false;
        for _ in 0..5 {
            let x = j.apply(&rgb, 2, Some(&mut rng));
            assert!(x.iter().all(|v| (0.0..=1.0).contains(v)));
            changed |= x != plain;
        }
        assert!(changed);
    }
}
