//! Diffusion Policy's `LinearNormalizer` in "limits" mode: each dimension mapped from [min, max] to
//! [−1, 1], the box DDIM's `clip_sample` clamps to. Dimensions whose range is below `range_eps` map
//! their constant value to 0 (scale 1, offset −min), as the original does.

use crate::{Error, Result};

/// Per-dimension affine map `y = x·scale + offset`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MinMaxNormalizer {
    /// Per-dimension scale.
    pub scale: Vec<f32>,
    /// Per-dimension offset.
    pub offset: Vec<f32>,
}

/// diffusion_policy's default `range_eps`.
pub const RANGE_EPS: f32 = 1e-4;

impl MinMaxNormalizer {
    /// Fits to the per-dimension `min` and `max` (same lengths).
    pub fn from_limits(min: &[f32], max: &[f32]) -> Result<Self> {
        if min.len() != max.len() || min.is_empty() {
            return Err(Error::Config {
                model: "normalizer",
                field: "limits",
                value: format!("{} mins, {} maxes", min.len(), max.len()),
                expected: "the same non-zero number of each".into(),
            });
        }
        let (mut scale, mut offset) = (Vec::new(), Vec::new());
        for (i, (&lo, &hi)) in min.iter().zip(max).enumerate() {
            if !(lo.is_finite() && hi.is_finite()) || hi < lo {
                return Err(Error::Config {
                    model: "normalizer",
                    field: "limits",
                    value: format!("dim {i}: [{lo}, {hi}]"),
                    expected: "finite min <= max".into(),
                });
            }
            if hi - lo < RANGE_EPS {
                scale.push(1.0);
                offset.push(-lo);
            } else {
                let s = 2.0 / (hi - lo);
                scale.push(s);
                offset.push(-1.0 - s * lo);
            }
        }
        Ok(Self { scale, offset })
    }

    /// Fits to the rows of `data` (each of length `dim`).
    pub fn fit(data: &[f32], dim: usize) -> Result<Self> {
        if dim == 0 || data.is_empty() || !data.len().is_multiple_of(dim) {
            return Err(Error::Config {
                model: "normalizer",
                field: "data",
                value: format!("{} values", data.len()),
                expected: format!("a non-empty multiple of dim {dim}"),
            });
        }
        let mut lo = vec![f32::INFINITY; dim];
        let mut hi = vec![f32::NEG_INFINITY; dim];
        for row in data.chunks_exact(dim) {
            for (j, &v) in row.iter().enumerate() {
                lo[j] = lo[j].min(v);
                hi[j] = hi[j].max(v);
            }
        }
        Self::from_limits(&lo, &hi)
    }

    /// Normalises rows in place.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.scale.len();
        for row in x.chunks_exact_mut(d) {
            for (j, v) in row.iter_mut().enumerate() {
                *v = *v * self.scale[j] + self.offset[j];
            }
        }
    }

    /// Inverts [`MinMaxNormalizer::normalize`] in place.
    pub fn unnormalize(&self, y: &mut [f32]) {
        let d = self.scale.len();
        for row in y.chunks_exact_mut(d) {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (*v - self.offset[j]) / self.scale[j];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_map_to_the_unit_box_and_back() {
        let n = MinMaxNormalizer::fit(&[0.0, 5.0, 2.0, 5.0, 4.0, 5.0], 2).unwrap();
        let mut x = vec![0.0, 5.0, 4.0, 5.0, 2.0, 5.0];
        n.normalize(&mut x);
        assert_eq!(x, vec![-1.0, 0.0, 1.0, 0.0, 0.0, 0.0]); // constant dim → 0
        n.unnormalize(&mut x);
        assert_eq!(x, vec![0.0, 5.0, 4.0, 5.0, 2.0, 5.0]);
    }

    /// Diffusion Policy's `_fit(mode="limits", output_max=1, output_min=-1, range_eps=1e-4)` on a
    /// fixture of three action rows and of proprio rows with a constant dimension:
    /// `scale = 2 / (max − min)`, `offset = −1 − scale·min`; a dimension whose range is below
    /// `range_eps` gets `scale = 1`, `offset = −min` (`(output_max + output_min) / 2 − min`).
    #[test]
    fn limits_match_diffusion_policy_on_a_fixture() {
        // Actions: x in [−0.1, 0.3], grip in {0, 1}.
        let actions = [0.3, 1.0, -0.1, 0.0, 0.1, 1.0];
        let n = MinMaxNormalizer::fit(&actions, 2).unwrap();
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        assert!(close(&n.scale, &[5.0, 2.0]), "{:?}", n.scale);
        assert!(close(&n.offset, &[-0.5, -1.0]), "{:?}", n.offset);
        let mut x = actions.to_vec();
        n.normalize(&mut x);
        assert!(close(&x, &[1.0, 1.0, -1.0, -1.0, 0.0, 1.0]), "{x:?}");
        n.unnormalize(&mut x);
        assert!(close(&x, &actions), "{x:?}");
        // Proprio: z constant at 0.12 (range 0 < 1e-4), gap in [0.2, 1.0].
        let proprio = [0.12, 0.2, 0.12, 1.0, 0.12 + 5e-5, 0.6];
        let p = MinMaxNormalizer::fit(&proprio, 2).unwrap();
        assert!(
            close(&p.scale, &[1.0, 2.5]) && close(&p.offset, &[-0.12, -1.5]),
            "{p:?}"
        );
        let mut y = proprio.to_vec();
        p.normalize(&mut y);
        assert!(close(&y, &[0.0, -1.0, 0.0, 1.0, 5e-5, 0.0]), "{y:?}");
        p.unnormalize(&mut y);
        assert!(close(&y, &proprio), "{y:?}");
    }

    #[test]
    fn bad_limits_are_errors() {
        assert!(MinMaxNormalizer::from_limits(&[1.0], &[0.0]).is_err());
        assert!(MinMaxNormalizer::from_limits(&[f32::NAN], &[0.0]).is_err());
        assert!(MinMaxNormalizer::fit(&[1.0, 2.0, 3.0], 2).is_err());
    }
}
