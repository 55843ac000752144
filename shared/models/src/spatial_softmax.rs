//! Spatial softmax keypoints (Levine et al., 2016; robomimic's `SpatialSoftmax`, the pooling of
//! Diffusion Policy's hybrid image encoder, `train_diffusion_unet_hybrid_workspace`): a 1×1
//! convolution maps each token of a feature grid to `K` logits, a softmax over the grid turns each
//! into an attention map, and the map's expected image coordinates in `[−1, 1]²` are the keypoint.
//!
//! Why it is here: global mean pooling keeps *what* is in the image but discards *where*, and our
//! tasks fail on where (a grasp misses by more than the gripper's 1.4 cm capture box). The keypoints
//! are concatenated to the mean-pooled features by the observation encoder (Diffusion Policy's
//! hybrid encoder uses them *instead of* mean pooling, with one network per camera); robomimic's
//! optional learnable temperature and training-time keypoint noise are not used (its defaults:
//! temperature 1, no noise), and its trailing `Linear(2K → 64)` is left to the policy's own
//! conditioning layers.
//!
//! Keys: `nets.weight` `(K, C, 1, 1)` and `nets.bias` `(K)`, robomimic's 1×1 convolution.

use crate::{Error, Result};
use candle_core::{D, Tensor};
use candle_nn::{Init, VarBuilder};
use r3dp_nn::ops::softmax_last_dim;

/// `K` keypoints of a `C`-channel token grid.
pub struct SpatialSoftmax {
    weight: Tensor,
    bias: Tensor,
    keypoints: usize,
}

impl SpatialSoftmax {
    /// Loads (or initialises, as PyTorch's `Conv2d` does) the 1×1 convolution `channels → keypoints`.
    pub fn new(channels: usize, keypoints: usize, vb: VarBuilder) -> Result<Self> {
        if channels == 0 || keypoints == 0 {
            return Err(Error::Config {
                model: "spatial_softmax",
                field: "keypoints",
                value: format!("{keypoints} keypoints of {channels} channels"),
                expected: "at least one keypoint and one channel".into(),
            });
        }
        let bound = 1.0 / (channels as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let vb = vb.pp("nets");
        Ok(Self {
            weight: vb.get_with_hints((keypoints, channels, 1, 1), "weight", init)?,
            bias: vb.get_with_hints(keypoints, "bias", init)?,
            keypoints,
        })
    }

    /// Output width: `(x, y)` per keypoint.
    pub fn output_dim(&self) -> usize {
        2 * self.keypoints
    }

    /// `tokens` `(B, h·w, C)`, row-major on an `h × w` grid → `(B, 2K)`, keypoint-major `x, y`.
    /// Coordinates follow robomimic: `x` spans `[−1, 1]` over the columns, `y` over the rows
    /// (a single column or row sits at −1, as `numpy.linspace(−1, 1, 1)` does).
    pub fn forward(&self, tokens: &Tensor, grid: (usize, usize)) -> Result<Tensor> {
        let (b, n, c) = tokens.dims3()?;
        let (h, w) = grid;
        let k = self.keypoints;
        if n != h * w || c != self.weight.dim(1)? {
            return Err(Error::Shape {
                model: "spatial_softmax",
                input: "tokens",
                actual: tokens.dims().to_vec(),
                expected: format!("(B, {h}·{w}, {})", self.weight.dim(1)?),
            });
        }
        let lin = |m: usize, i: usize| {
            if m <= 1 {
                -1.0
            } else {
                -1.0 + 2.0 * i as f64 / (m - 1) as f64
            }
        };
        let pos: Vec<f64> = (0..n)
            .flat_map(|i| [lin(w, i % w), lin(h, i / w)])
            .collect();
        let pos = Tensor::from_vec(pos, (n, 2), tokens.device())?.to_dtype(tokens.dtype())?;
        let wt = self.weight.reshape((k, c))?.t()?;
        let logits = tokens
            .reshape((b * n, c))?
            .matmul(&wt)?
            .broadcast_add(&self.bias)?
            .reshape((b, n, k))?
            .transpose(1, 2)?
            .contiguous()?; // (B, K, n)
        let attn = softmax_last_dim(&logits)?;
        let xy = attn
            .reshape((b * k, n))?
            .matmul(&pos)?
            .reshape((b, k * 2))?;
        debug_assert_eq!(xy.dim(D::Minus1)?, self.output_dim());
        Ok(xy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn var64(seed: u64, shape: &[usize]) -> candle_core::Var {
        r3dp_nn::gradcheck::randn_var_f64(seed, shape)
    }

    /// A layer with the given 1×1 weights `(K, C)` row-major and zero bias.
    fn fixed(weights: Vec<f64>, keypoints: usize, channels: usize) -> SpatialSoftmax {
        let dev = Device::Cpu;
        SpatialSoftmax {
            weight: Tensor::from_vec(weights, (keypoints, channels, 1, 1), &dev).unwrap(),
            bias: Tensor::zeros(keypoints, DType::F64, &dev).unwrap(),
            keypoints,
        }
    }

    /// `forward` flattened to a vector.
    fn coords(ss: &SpatialSoftmax, t: &Tensor, grid: (usize, usize)) -> Vec<f64> {
        ss.forward(t, grid)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    /// One hot token per keypoint: its coordinate is that token's grid position.
    #[test]
    fn a_peaked_map_gives_its_grid_position() {
        let dev = Device::Cpu;
        let ss = fixed(vec![1.0], 1, 1);
        // A 3 × 5 grid, peak at row 2, column 1: x = −1 + 2·1/4 = −0.5, y = 1.
        let mut v = vec![-50.0f64; 15];
        v[2 * 5 + 1] = 50.0;
        let t = Tensor::from_vec(v, (1, 15, 1), &dev).unwrap();
        let xy = coords(&ss, &t, (3, 5));
        assert!(
            (xy[0] + 0.5).abs() < 1e-9 && (xy[1] - 1.0).abs() < 1e-9,
            "{xy:?}"
        );
        // Uniform logits: the grid's centre.
        let t = Tensor::zeros((1, 15, 1), DType::F64, &dev).unwrap();
        let xy = coords(&ss, &t, (3, 5));
        assert!(xy.iter().all(|c| c.abs() < 1e-9), "{xy:?}");
        // A grid that does not match the tokens is an error.
        assert!(ss.forward(&t, (4, 4)).is_err());
    }

    /// Two keypoints, two batch rows, each with its own peak: the output is keypoint-major
    /// `x0, y0, x1, y1` per row, rows in batch order.
    #[test]
    fn the_layout_is_keypoint_major_per_batch_row() {
        // Keypoint k reads channel k alone.
        let ss = fixed(vec![1.0, 0.0, 0.0, 1.0], 2, 2);
        // 2 × 3 grid. Row 0: channel 0 peaks at (r0, c2), channel 1 at (r1, c0);
        // row 1: channel 0 at (r1, c1), channel 1 at (r0, c0).
        let mut v = vec![-50.0f64; 2 * 6 * 2];
        for (b, tok, ch) in [(0, 2, 0), (0, 3, 1), (1, 4, 0), (1, 0, 1)] {
            v[(b * 6 + tok) * 2 + ch] = 50.0;
        }
        let t = Tensor::from_vec(v, (2, 6, 2), &Device::Cpu).unwrap();
        let got = coords(&ss, &t, (2, 3));
        let want = [1.0, -1.0, -1.0, 1.0, 0.0, 1.0, -1.0, -1.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-9, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn gradients_match_finite_differences_on_odd_and_even_grids() {
        for (h, w) in [(2, 4), (3, 5), (1, 3)] {
            let vm = VarMap::new();
            let ss =
                SpatialSoftmax::new(6, 3, r3dp_nn::seeded_vars(7, &vm, DType::F64, &Device::Cpu))
                    .unwrap();
            let mut vars = vec![var64(8, &[2, h * w, 6])];
            vars.extend(vm.all_vars());
            let r = r3dp_nn::gradcheck::check(
                |t| ss.forward(&t[0], (h, w)).map_err(candle_core::Error::wrap),
                &vars,
                12,
            )
            .unwrap();
            assert!(r.max_rel_err < 1e-4, "{h}×{w}: {r:?}");
        }
    }
}
