//! Per-dimension limits normaliser (Diffuser's LimitsNormalizer): x ↦ 2(x − min)/(max − min) − 1,
//! fitted on expert data, stored with the weights. States are always normalised; actions
//! (already in [-1, 1] here) only when asked.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Per dimension of a transition [state, action]; identity dimensions have min −1, max 1.
    pub mins: Vec<f32>,
    pub maxs: Vec<f32>,
}

/// Ranges narrower than this are treated as constant (maps them to 0 without dividing by ~0).
const EPS: f32 = 1e-7;

impl Normalizer {
    pub fn identity(dim: usize) -> Self {
        Self {
            mins: vec![-1.0; dim],
            maxs: vec![1.0; dim],
        }
    }

    /// Fits on rows of transitions `[state, action]` (row-major, `dim` wide).
    pub fn fit(rows: &[f32], dim: usize, obs_dim: usize, normalize_actions: bool) -> Self {
        let mut n = Self {
            mins: vec![f32::INFINITY; dim],
            maxs: vec![f32::NEG_INFINITY; dim],
        };
        for row in rows.chunks_exact(dim) {
            for (k, &v) in row.iter().enumerate() {
                n.mins[k] = n.mins[k].min(v);
                n.maxs[k] = n.maxs[k].max(v);
            }
        }
        for k in 0..dim {
            if (k >= obs_dim && !normalize_actions) || !n.mins[k].is_finite() {
                n.mins[k] = -1.0;
                n.maxs[k] = 1.0;
            }
        }
        n
    }

    pub fn dim(&self) -> usize {
        self.mins.len()
    }

    /// Whether a normaliser read from outside (a policy file, the learner's registration
    /// reply) is one this type could have made for `dim` dimensions: as many maxima as minima,
    /// all finite, none below its minimum. Normalising reads both vectors at every index.
    pub fn check(&self, dim: usize) -> Result<(), String> {
        if self.mins.len() != dim || self.maxs.len() != dim {
            return Err(format!(
                "the normaliser has {} minima and {} maxima for {dim} dimensions",
                self.mins.len(),
                self.maxs.len()
            ));
        }
        match self
            .mins
            .iter()
            .zip(&self.maxs)
            .position(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo <= hi))
        {
            Some(k) => Err(format!(
                "the normaliser's range of dimension {k} is [{}, {}]",
                self.mins[k], self.maxs[k]
            )),
            None => Ok(()),
        }
    }

    /// Normalises rows in place; `offset` is the dimension the rows start at (0 for
    /// transitions, 0 for states alone since states come first).
    pub fn normalize(&self, rows: &mut [f32], width: usize) {
        for row in rows.chunks_exact_mut(width) {
            for (k, v) in row.iter_mut().enumerate() {
                *v = self.normalized(k, *v);
            }
        }
    }

    /// States alone (rows of `obs_dim`, the transitions' first entries), normalised: what a
    /// policy conditions on.
    pub fn normalize_states(&self, states: &[f32], obs_dim: usize) -> Vec<f32> {
        states
            .chunks_exact(obs_dim)
            .flat_map(|row| row.iter().enumerate().map(|(k, &v)| self.normalized(k, v)))
            .collect()
    }

    fn normalized(&self, k: usize, v: f32) -> f32 {
        let (lo, hi) = (self.mins[k], self.maxs[k]);
        if hi - lo < EPS {
            0.0
        } else {
            2.0 * (v - lo) / (hi - lo) - 1.0
        }
    }

    /// The inverse, clipping to [-1, 1] first as Diffuser does.
    pub fn unnormalize(&self, rows: &mut [f32], width: usize) {
        for row in rows.chunks_exact_mut(width) {
            for (k, v) in row.iter_mut().enumerate() {
                let (lo, hi) = (self.mins[k], self.maxs[k]);
                *v = (v.clamp(-1.0, 1.0) + 1.0) / 2.0 * (hi - lo) + lo;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_refuses_what_normalising_cannot_use() {
        assert_eq!(Normalizer::identity(3).check(3), Ok(()));
        assert!(Normalizer::identity(3).check(4).is_err());
        let short = Normalizer {
            mins: vec![0.0; 3],
            maxs: vec![1.0; 2],
        };
        assert!(short.check(3).is_err());
        for (lo, hi) in [(f32::NAN, 1.0), (0.0, f32::INFINITY), (2.0, 1.0)] {
            let n = Normalizer {
                mins: vec![0.0, lo],
                maxs: vec![1.0, hi],
            };
            assert!(n.check(2).unwrap_err().contains("dimension 1"));
        }
    }

    #[test]
    fn round_trip_and_identity_actions() {
        let rows = vec![0.0, 10.0, 0.5, 2.0, 20.0, -0.5, 1.0, 15.0, 0.0];
        let n = Normalizer::fit(&rows, 3, 2, false);
        assert_eq!(
            (n.mins[0], n.maxs[0], n.mins[2], n.maxs[2]),
            (0.0, 2.0, -1.0, 1.0)
        );
        let mut r = rows.clone();
        n.normalize(&mut r, 3);
        assert_eq!(&r[..3], &[-1.0, -1.0, 0.5]);
        n.unnormalize(&mut r, 3);
        for (a, b) in r.iter().zip(&rows) {
            assert!((a - b).abs() < 1e-6);
        }
    }
}
