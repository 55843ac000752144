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

    #[test]
    fn bad_limits_are_errors() {
        assert!(MinMaxNormalizer::from_limits(&[1.0], &[0.0]).is_err());
        assert!(MinMaxNormalizer::from_limits(&[f32::NAN], &[0.0]).is_err());
        assert!(MinMaxNormalizer::fit(&[1.0, 2.0, 3.0], 2).is_err());
    }
}
