//! ResNet-18 with every BatchNorm replaced by GroupNorm(C/16, C), as Diffusion Policy builds its image
//! encoder (`model/vision/model_getter.py` + `replace_submodules`): torchvision's key names (`conv1`,
//! `bn1`, `layer{1..4}.{0,1}.{conv1,bn1,conv2,bn2,downsample.{0,1}}`), no `fc`. R3DP's fuser needs
//! the *unpooled* last feature map, returned here as tokens `(b, h/32 · w/32, 512)` in row-major grid
//! order (token `i` is at row `i / w'`, column `i % w'`).
//!
//! Input: RGB in [0, 1]. `Normalization::ImageNet` applies the ImageNet mean/std;
//! `Normalization::DiffusionPolicy` reproduces DP's quirk of mapping to [−1, 1] *first* (needed to
//! load DP checkpoints).
//!
//! Trained through `r3dp_nn` for pooling; candle's conv2d gradient is correct, but its backward errors
//! when a stride-2 convolution sees an odd height and even width (or the reverse), so training inputs
//! should keep H and W of equal parity at every stage (e.g. multiples of 32).

use crate::{Error, Result};
use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};
use r3dp_nn::conv::conv2d;
use r3dp_nn::conv::max_pool2d_k3s2p1;
use r3dp_nn::norm::GroupNorm;
use r3dp_nn::ops::relu;

/// How images in [0, 1] are normalised before the stem.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Normalization {
    /// `(x − mean) / std` with the ImageNet constants.
    ImageNet,
    /// `(2x − 1 − mean) / std`: Diffusion Policy's double normalisation.
    DiffusionPolicy,
}

const MEAN: [f64; 3] = [0.485, 0.456, 0.406];
const STD: [f64; 3] = [0.229, 0.224, 0.225];

fn conv(c_in: usize, c_out: usize, k: usize, vb: VarBuilder) -> candle_core::Result<Tensor> {
    // torchvision: kaiming_normal_(fan_out, relu).
    let std = (2.0 / (c_out * k * k) as f64).sqrt();
    vb.get_with_hints(
        (c_out, c_in, k, k),
        "weight",
        Init::Randn {
            mean: 0.0,
            stdev: std,
        },
    )
}

fn gn(c: usize, vb: VarBuilder) -> candle_core::Result<GroupNorm> {
    GroupNorm::new(c / 16, c, 1e-5, vb)
}

struct BasicBlock {
    conv1: Tensor,
    bn1: GroupNorm,
    conv2: Tensor,
    bn2: GroupNorm,
    downsample: Option<(Tensor, GroupNorm)>,
    stride: usize,
}

impl BasicBlock {
    fn new(c_in: usize, c_out: usize, stride: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let downsample = if stride != 1 || c_in != c_out {
            Some((
                conv(c_in, c_out, 1, vb.pp("downsample").pp("0"))?,
                gn(c_out, vb.pp("downsample").pp("1"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(c_in, c_out, 3, vb.pp("conv1"))?,
            bn1: gn(c_out, vb.pp("bn1"))?,
            conv2: conv(c_out, c_out, 3, vb.pp("conv2"))?,
            bn2: gn(c_out, vb.pp("bn2"))?,
            downsample,
            stride,
        })
    }
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = relu(
            &self
                .bn1
                .forward(&conv2d(x, &self.conv1, None, self.stride, 1)?)?,
        )?;
        let h = self.bn2.forward(&conv2d(&h, &self.conv2, None, 1, 1)?)?;
        let identity = match &self.downsample {
            Some((w, norm)) => norm.forward(&conv2d(x, w, None, self.stride, 0)?)?,
            None => x.clone(),
        };
        relu(&(h + identity)?)
    }
}

/// ResNet-18-GN up to `layer4`.
pub struct ResNet18Gn {
    width: usize,
    conv1: Tensor,
    bn1: GroupNorm,
    layers: Vec<BasicBlock>,
    norm: Normalization,
}

/// Channels of the last feature map of the standard (width 64) network.
pub const FEATURE_DIM: usize = 512;

/// torchvision's base width.
pub const STANDARD_WIDTH: usize = 64;

impl ResNet18Gn {
    /// Builds the network from `vb` (torchvision key names). `width` is the stem's channel count
    /// (64 in torchvision; the stages have 1, 2, 4, 8 × width). Narrower networks keep the structure
    /// and key names but not the checkpoint shapes: the CPU preset uses 16 to fit the 10 Hz budget on one core.
    pub fn new(norm: Normalization, width: usize, vb: VarBuilder) -> Result<Self> {
        if width == 0 || !width.is_multiple_of(16) {
            return Err(Error::Config {
                model: "resnet18_gn",
                field: "width",
                value: width.to_string(),
                expected: "a positive multiple of 16 (GroupNorm uses C/16 groups)".into(),
            });
        }
        let mut layers = Vec::new();
        let mut c_in = width;
        for (l, c) in [width, 2 * width, 4 * width, 8 * width]
            .into_iter()
            .enumerate()
        {
            let vb = vb.pp(format!("layer{}", l + 1));
            layers.push(BasicBlock::new(
                c_in,
                c,
                if l == 0 { 1 } else { 2 },
                vb.pp("0"),
            )?);
            layers.push(BasicBlock::new(c, c, 1, vb.pp("1"))?);
            c_in = c;
        }
        Ok(Self {
            width,
            conv1: conv(3, width, 7, vb.pp("conv1"))?,
            bn1: gn(width, vb.pp("bn1"))?,
            layers,
            norm,
        })
    }

    /// Channels of the last feature map (8 × width).
    pub fn feature_dim(&self) -> usize {
        8 * self.width
    }

    /// Output grid `(h', w')` for an `h × w` input.
    pub fn grid(h: usize, w: usize) -> (usize, usize) {
        let mut s = (h, w);
        for _ in 0..5 {
            s = (s.0.div_ceil(2), s.1.div_ceil(2));
        }
        s
    }

    /// Last feature map `(b, 512, h', w')` of images `(b, 3, h, w)` in [0, 1].
    pub fn feature_map(&self, images: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = images.dims4()?;
        if c != 3 || h < 32 || w < 32 {
            return Err(Error::Shape {
                model: "resnet18_gn",
                input: "images",
                actual: images.dims().to_vec(),
                expected: "(b, 3, h, w) with h, w >= 32".into(),
            });
        }
        let dev = images.device();
        let dt = images.dtype();
        let x = match self.norm {
            Normalization::ImageNet => images.clone(),
            Normalization::DiffusionPolicy => images.affine(2.0, -1.0)?,
        };
        let mean = Tensor::new(&MEAN, dev)?
            .to_dtype(dt)?
            .reshape((1, 3, 1, 1))?;
        let std = Tensor::new(&STD, dev)?
            .to_dtype(dt)?
            .reshape((1, 3, 1, 1))?;
        let x = x.broadcast_sub(&mean)?.broadcast_div(&std)?;
        let x = relu(&self.bn1.forward(&conv2d(&x, &self.conv1, None, 2, 3)?)?)?;
        let mut x = max_pool2d_k3s2p1(&x)?;
        for b in &self.layers {
            x = b.forward(&x)?;
        }
        Ok(x)
    }

    /// The last feature map as tokens `(b, h'·w', 512)`, row-major.
    pub fn tokens(&self, images: &Tensor) -> Result<Tensor> {
        let f = self.feature_map(images)?;
        Ok(f.flatten_from(2)?.transpose(1, 2)?.contiguous()?)
    }

    /// Globally pooled features `(b, 512)` (DP's image-workspace encoder output; the policy encoder
    /// pools its own map so that it can add keypoints).
    pub fn pooled(&self, images: &Tensor) -> Result<Tensor> {
        Ok(r3dp_nn::conv::global_avg_pool2d(
            &self.feature_map(images)?,
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    #[test]
    fn token_grid_and_torchvision_key_names() {
        let vm = VarMap::new();
        let net = ResNet18Gn::new(
            Normalization::ImageNet,
            STANDARD_WIDTH,
            r3dp_nn::seeded_vars(0, &vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let x = Tensor::full(0.5f32, (2, 3, 126, 224), &Device::Cpu).unwrap();
        let t = net.tokens(&x).unwrap();
        assert_eq!(ResNet18Gn::grid(126, 224), (4, 7));
        assert_eq!(t.dims(), &[2, 28, 512]);
        assert_eq!(ResNet18Gn::grid(168, 308), (6, 10));
        let keys: std::collections::HashSet<String> =
            vm.data().lock().unwrap().keys().cloned().collect();
        for k in [
            "conv1.weight",
            "bn1.weight",
            "layer1.0.conv1.weight",
            "layer2.0.downsample.0.weight",
            "layer4.1.bn2.bias",
        ] {
            assert!(keys.contains(k), "{k}");
        }
        assert!(!keys.iter().any(|k| k.starts_with("fc")));
        let params: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
        assert_eq!(
            params, 11_176_512,
            "ResNet-18 without fc (GroupNorm has as many parameters as BatchNorm)"
        );
    }

    fn var64(seed: u64, shape: &[usize]) -> Var {
        r3dp_nn::gradcheck::randn_var_f64(seed, shape)
    }

    #[test]
    fn basic_block_with_downsample_gradients_match_finite_differences() {
        let vm = VarMap::new();
        let block = BasicBlock::new(
            16,
            32,
            2,
            r3dp_nn::seeded_vars(1, &vm, DType::F64, &Device::Cpu).pp("b"),
        )
        .unwrap();
        let mut vars = vec![var64(2, &[2, 16, 6, 6])];
        vars.extend(vm.all_vars());
        let r = r3dp_nn::gradcheck::check(|t| block.forward(&t[0]), &vars, 8).unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }

    /// Backward at every size class the forward accepts: odd and even heights and widths, so each
    /// stride-2 layer sees both parities (84×154 failed with candle's conv2d backward).
    #[test]
    fn backward_works_on_a_grid_of_odd_and_even_sizes() {
        let vm = VarMap::new();
        let net = ResNet18Gn::new(
            Normalization::DiffusionPolicy,
            16,
            r3dp_nn::seeded_vars(4, &vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        for h in [32, 33, 45, 84, 126] {
            for w in [32, 39, 61, 154, 155] {
                let x = Var::from_tensor(
                    &Tensor::from_vec(
                        r3dp_nn::init::randn_f32(5, 3 * h * w),
                        (1, 3, h, w),
                        &Device::Cpu,
                    )
                    .unwrap(),
                )
                .unwrap();
                let g = net
                    .pooled(x.as_tensor())
                    .and_then(|p| Ok(p.sqr()?.sum_all()?.backward()?))
                    .unwrap_or_else(|e| panic!("{h}×{w}: {e}"));
                assert_eq!(g.get(&x).unwrap().dims(), &[1, 3, h, w], "{h}×{w}");
                for v in vm.all_vars() {
                    assert!(g.get(&v).is_some(), "{h}×{w}: a parameter got no gradient");
                }
            }
        }
    }

    #[test]
    fn every_parameter_of_the_full_network_receives_a_gradient() {
        let vm = VarMap::new();
        let net = ResNet18Gn::new(
            Normalization::DiffusionPolicy,
            32,
            r3dp_nn::seeded_vars(0, &vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let x = Tensor::from_vec(
            r3dp_nn::init::randn_f32(3, 2 * 3 * 64 * 64),
            (2, 3, 64, 64),
            &Device::Cpu,
        )
        .unwrap();
        let g = net
            .tokens(&x)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let missing = r3dp_nn::gradcheck::missing_grads(&vm, &g);
        assert!(missing.is_empty(), "no gradient for {missing:?}");
    }

    #[test]
    fn small_or_gray_images_are_rejected() {
        let net = ResNet18Gn::new(
            Normalization::ImageNet,
            STANDARD_WIDTH,
            r3dp_nn::seeded_var_builder(0, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let e = net
            .tokens(&Tensor::zeros((1, 1, 64, 64), DType::F32, &Device::Cpu).unwrap())
            .unwrap_err();
        assert!(e.to_string().contains("(b, 3, h, w)"), "{e}");
        assert!(
            ResNet18Gn::new(
                Normalization::ImageNet,
                24,
                r3dp_nn::seeded_var_builder(0, DType::F32, &Device::Cpu)
            )
            .is_err()
        );
    }
}
