//! The image input of `r3dp vggt run`: a safetensors file with one `images` tensor `[S, 3, H, W]`,
//! f32 RGB in `[0, 1]`, H and W multiples of the 14-pixel patch. Checked here, in the library, so
//! the fuzz suite drives the same checks the command runs (`tests/tests/fuzz.rs`).

use candle_core::{DType, Tensor};
use std::collections::HashMap;

/// VGGT's patch size: both image sides must be multiples of it.
const PATCH: usize = 14;

/// Takes `images` out of a loaded safetensors file and checks it. `Err` says what is wrong (the
/// caller adds the file name). Values outside `[0, 1]` are allowed (VGGT's own demo clamps
/// nothing); the caller may warn with [`value_range`].
pub fn take_images(mut tensors: HashMap<String, Tensor>) -> Result<Tensor, String> {
    let Some(images) = tensors.remove("images") else {
        let mut keys: Vec<String> = tensors.into_keys().collect();
        keys.sort();
        return Err(format!(
            "no tensor `images` (found: {})",
            if keys.is_empty() {
                "none".into()
            } else {
                keys.join(", ")
            }
        ));
    };
    let dims = images.dims().to_vec();
    if dims.len() != 4 {
        return Err(format!(
            "`images` has shape {dims:?}, expected [S, 3, H, W]"
        ));
    }
    if dims[0] == 0 {
        return Err("`images` holds no frames (S = 0), expected at least one".into());
    }
    if dims[1] != 3 {
        return Err(format!(
            "`images` has {} channels, expected 3 (RGB)",
            dims[1]
        ));
    }
    if dims[2] == 0 || dims[3] == 0 || dims[2] % PATCH != 0 || dims[3] % PATCH != 0 {
        return Err(format!(
            "image size {}×{} (H×W) is not a multiple of {PATCH} in both sides (e.g. 126×224 or \
             168×308)",
            dims[2], dims[3]
        ));
    }
    if images.dtype() != DType::F32 {
        return Err(format!("`images` is {:?}, expected f32", images.dtype()));
    }
    let v = images
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| format!("`images` cannot be read: {e}"))?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(format!(
            "`images` holds a non-finite value ({}) at flat index {i}",
            v[i]
        ));
    }
    Ok(images)
}

/// The smallest and largest value of checked images.
pub fn value_range(images: &Tensor) -> (f32, f32) {
    images
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map(|v| {
            v.iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)))
        })
        .unwrap_or((0.0, 0.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn with(t: Tensor) -> HashMap<String, Tensor> {
        HashMap::from([("images".to_string(), t)])
    }

    #[test]
    fn good_images_pass_and_each_fault_is_named() {
        let ok = Tensor::zeros((2, 3, 14, 28), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(take_images(with(ok)).unwrap().dims(), &[2, 3, 14, 28]);
        let err = |t: Tensor| take_images(with(t)).unwrap_err();
        let z = |s: &[usize], d| Tensor::zeros(s, d, &Device::Cpu).unwrap();
        assert!(err(z(&[0, 3, 14, 14], DType::F32)).contains("S = 0"));
        assert!(err(z(&[1, 4, 14, 14], DType::F32)).contains("4 channels"));
        assert!(err(z(&[1, 3, 15, 14], DType::F32)).contains("multiple of 14"));
        assert!(err(z(&[3, 14, 14], DType::F32)).contains("expected [S, 3, H, W]"));
        assert!(err(z(&[1, 3, 14, 14], DType::F16)).contains("expected f32"));
        let nan = Tensor::new(&[f32::NAN; 588], &Device::Cpu)
            .unwrap()
            .reshape((1, 3, 14, 14))
            .unwrap();
        assert!(err(nan).contains("non-finite"));
        let other = HashMap::from([("x".to_string(), z(&[1], DType::F32))]);
        assert!(take_images(other).unwrap_err().contains("found: x"));
    }
}
