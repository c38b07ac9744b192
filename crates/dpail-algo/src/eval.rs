//! Evaluation as the paper does it (section 5.2): roll the policy out from fresh resets, label
//! each episode with its mode, and report the score, the entropy of the modes and the
//! state–action MMD to the expert demonstrations.

use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use dpail_env::{EnvError, make};
use dpail_model::Policy;

/// Natural-log entropy of the mode labels' empirical distribution (0 for ≤ 1 label).
pub fn mode_entropy(labels: &[usize]) -> f64 {
    if labels.len() <= 1 {
        return 0.0;
    }
    let mut counts = std::collections::BTreeMap::<usize, usize>::new();
    for &l in labels {
        *counts.entry(l).or_default() += 1;
    }
    let n = labels.len() as f64;
    let h: f64 = counts
        .values()
        .map(|&c| {
            let p = c as f64 / n;
            -p * p.ln()
        })
        .sum();
    // One mode sums to −1 · ln 1 = −0.0, which tables would print as "-0.00".
    h + 0.0
}

/// The RBF bandwidths σ of the MMD kernel k(a, b) = Σ_σ exp(−‖a − b‖² / (2σ²)): 20 values
/// spaced geometrically from 0.01 to 10 (data are normalised to [−1, 1] per dimension, so
/// this spans sub-cell detail to the whole maze).
pub fn mmd_bandwidths() -> Vec<f64> {
    (0..20)
        .map(|k| 0.01 * 1000f64.powf(k as f64 / 19.0))
        .collect()
}

/// Squared MMD (the biased V-statistic: exactly 0 for a set against itself) between point sets
/// `x` and `y` (rows of `dim`), with the summed RBF kernel over `bandwidths`.
pub fn mmd2(x: &[f32], y: &[f32], dim: usize, bandwidths: &[f64]) -> f64 {
    let gammas: Vec<f64> = bandwidths.iter().map(|s| 1.0 / (2.0 * s * s)).collect();
    let k = |a: &[f32], b: &[f32]| {
        let d2: f64 = a
            .iter()
            .zip(b)
            .map(|(p, q)| {
                let d = (*p - *q) as f64;
                d * d
            })
            .sum();
        gammas.iter().map(|g| (-g * d2).exp()).sum::<f64>()
    };
    let mean_k = |p: &[f32], q: &[f32]| {
        let (np, nq) = (p.len() / dim, q.len() / dim);
        if np == 0 || nq == 0 {
            return 0.0;
        }
        let mut s = 0.0;
        for a in p.chunks_exact(dim) {
            for b in q.chunks_exact(dim) {
                s += k(a, b);
            }
        }
        s / (np * nq) as f64
    };
    (mean_k(x, x) + mean_k(y, y) - 2.0 * mean_k(x, y)).max(0.0)
}

/// At most `n` rows of `rows` (width `dim`), drawn without replacement with `rng`.
pub fn subsample(rows: &[f32], dim: usize, n: usize, rng: &mut impl Rng) -> Vec<f32> {
    let total = rows.len() / dim;
    if total <= n {
        return rows.to_vec();
    }
    let mut idx = sample(rng, total, n).into_vec();
    idx.sort_unstable();
    idx.iter()
        .flat_map(|&i| rows[i * dim..(i + 1) * dim].iter().copied())
        .collect()
}

/// Mean and standard error of the mean (0 for one value).
pub fn mean_stderr(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, 0.0);
    }
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, (var / n).sqrt())
}

/// One evaluation episode.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeRecord {
    /// Mazes: the goal closest to the final position; locomotion: the mode (of
    /// [`RolloutSpec::modes`]) with the most progress, as the authors' evaluation labels it.
    pub mode: usize,
    /// Mazes: a goal was reached; locomotion: always true.
    pub success: bool,
    /// Return under each mode (locomotion) or the episode's return (mazes: one entry).
    pub mode_returns: Vec<f64>,
    /// Locomotion: Σ of each mode's progress term (`info.mode_progress`: velocity along the
    /// mode's direction, AntGoal's 10·Δdistance to each goal), the measure of the paper's
    /// score; empty for the mazes.
    pub mode_progress: Vec<f64>,
    pub length: usize,
    /// A latent-conditioned policy's code for the episode (None for other policies).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub code: Option<usize>,
    /// x–y path, for trajectory pictures.
    pub xy: Vec<[f32; 2]>,
    /// T × obs_dim and T × act_dim, raw.
    #[serde(skip)]
    pub states: Vec<f32>,
    #[serde(skip)]
    pub actions: Vec<f32>,
}

/// How episodes are rolled out (the same sampler as the actors').
#[derive(Clone, Debug)]
pub struct RolloutSpec {
    pub env: String,
    pub execute: usize,
    pub temperature: f64,
    /// Environments stepped (and planned) together.
    pub batch: usize,
    /// Locomotion: the modes an episode may be labelled with, those the expert data holds
    /// (the authors mask the rest); empty: every mode.
    pub modes: Vec<usize>,
    /// A latent-conditioned policy's code for every episode; None: each episode's drawn from
    /// the uniform prior (seeded by the episode's reset seed). Other policies ignore it.
    pub latent: Option<usize>,
}

/// The code of the episode reset with `seed` for a policy with `k` codes: `fixed`, or one
/// draw from the uniform prior seeded by the episode's own reset seed, so an episode's code
/// does not depend on how episodes are batched.
pub fn episode_code(k: usize, fixed: Option<usize>, seed: u64) -> Option<usize> {
    (k > 0).then(|| {
        fixed.unwrap_or_else(|| ChaCha8Rng::seed_from_u64(seed ^ 0xc0de_c0de).random_range(0..k))
    })
}

/// `episodes` episodes from resets seeded `seed`, `seed + 1`, …
pub fn run_episodes(
    policy: &Policy,
    spec: &RolloutSpec,
    episodes: usize,
    seed: u64,
    mut progress: impl FnMut(usize),
) -> Result<Vec<EpisodeRecord>, EnvError> {
    let (o, h) = (policy.obs_dim(), policy.horizon());
    let execute = spec.execute.clamp(1, h);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e7a1);
    let mut out = Vec::with_capacity(episodes);
    let mut next = 0usize;
    while next < episodes {
        let n = spec.batch.max(1).min(episodes - next);
        let mut envs = (0..n)
            .map(|_| make(&spec.env, None))
            .collect::<Result<Vec<_>, _>>()?;
        let mut obs: Vec<Vec<f64>> = envs
            .iter_mut()
            .enumerate()
            .map(|(i, e)| e.reset(Some(seed + (next + i) as u64)))
            .collect();
        let maze = envs[0].spec().name.starts_with("maze2d");
        let modes = envs[0].spec().num_modes.max(1);
        let k = policy.latent_codes();
        let codes: Vec<Option<usize>> = (0..n)
            .map(|i| episode_code(k, spec.latent, seed + (next + i) as u64))
            .collect();
        // Every episode's code, or None for a policy without codes.
        let plan_codes: Option<Vec<usize>> = codes.iter().copied().collect();
        let mut recs: Vec<EpisodeRecord> = (0..n)
            .map(|i| EpisodeRecord {
                code: codes[i],
                mode: 0,
                success: false,
                mode_returns: vec![0.0; if maze { 1 } else { modes }],
                mode_progress: vec![0.0; if maze { 0 } else { modes }],
                length: 0,
                xy: Vec::new(),
                states: Vec::new(),
                actions: Vec::new(),
            })
            .collect();
        let mut plans: Vec<std::collections::VecDeque<Vec<f64>>> = vec![Default::default(); n];
        let mut done = vec![false; n];
        let mut last_dist: Vec<Vec<f64>> = vec![Vec::new(); n];
        while done.iter().any(|d| !d) {
            let need: Vec<usize> = (0..n)
                .filter(|&i| !done[i] && plans[i].is_empty())
                .collect();
            if !need.is_empty() {
                let fresh = policy.plan(
                    &obs,
                    &need,
                    plan_codes.as_deref(),
                    execute,
                    spec.temperature,
                    &mut rng,
                );
                for (&i, plan) in need.iter().zip(fresh) {
                    plans[i] = plan;
                }
            }
            for i in 0..n {
                if done[i] {
                    continue;
                }
                let act = plans[i].pop_front().expect("planned above");
                let r = &mut recs[i];
                r.states.extend(obs[i].iter().take(o).map(|&x| x as f32));
                r.actions.extend(act.iter().map(|&x| x as f32));
                let step = envs[i].step(&act)?;
                r.length += 1;
                r.xy.push([step.info.xy[0] as f32, step.info.xy[1] as f32]);
                if maze {
                    r.mode_returns[0] += step.reward;
                    r.success |= step.info.success;
                } else {
                    for (m, v) in step.info.mode_rewards.iter().enumerate() {
                        r.mode_returns[m] += v;
                    }
                    for (m, v) in step.info.mode_progress.iter().enumerate() {
                        r.mode_progress[m] += v;
                    }
                }
                last_dist[i] = step.info.goal_distances.clone();
                obs[i] = step.obs.clone();
                if step.done() {
                    done[i] = true;
                    progress(1);
                }
            }
        }
        for (i, mut r) in recs.into_iter().enumerate() {
            r.mode = if maze {
                argmin(&last_dist[i])
            } else {
                r.success = true;
                best_mode(&r.mode_progress, &spec.modes)
            };
            out.push(r);
        }
        next += n;
    }
    Ok(out)
}

fn argmin(v: &[f64]) -> usize {
    (0..v.len())
        .min_by(|&a, &b| v[a].total_cmp(&v[b]))
        .unwrap_or(0)
}

/// The mode of `allowed` (every mode when empty) with the largest `v`.
fn best_mode(v: &[f64], allowed: &[usize]) -> usize {
    let all: Vec<usize> = (0..v.len()).collect();
    let among = if allowed.is_empty() { &all } else { allowed };
    among
        .iter()
        .copied()
        .filter(|&m| m < v.len())
        .max_by(|&a, &b| v[a].total_cmp(&v[b]))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_mode_is_chosen_among_the_allowed_ones() {
        let progress = [10.0, 50.0, 30.0, -5.0];
        assert_eq!(best_mode(&progress, &[]), 1);
        assert_eq!(best_mode(&progress, &[0, 2, 3]), 2);
        assert_eq!(best_mode(&progress, &[3]), 3);
        // A mode the episode has no entry for is never chosen.
        assert_eq!(best_mode(&progress, &[0, 9]), 0);
    }

    #[test]
    fn entropy_of_hand_made_labels() {
        assert!((mode_entropy(&[0, 1, 2, 0, 1, 2]) - 3f64.ln()).abs() < 1e-12);
        assert_eq!(mode_entropy(&[2, 2, 2]), 0.0);
        assert!(mode_entropy(&[2, 2, 2]).is_sign_positive());
        assert_eq!(mode_entropy(&[1]), 0.0);
        assert!((mode_entropy(&[0, 1]) - 2f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn mmd_is_zero_on_itself_and_grows_with_a_shift() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let x: Vec<f32> = (0..400).map(|_| rng.random_range(-0.5..0.5)).collect();
        let bw = mmd_bandwidths();
        assert_eq!(bw.len(), 20);
        assert!(mmd2(&x, &x, 2, &bw).abs() < 1e-9);
        let shifted = |s: f32| x.iter().map(|v| v + s).collect::<Vec<_>>();
        let (m1, m2, m3) = (
            mmd2(&x, &shifted(0.1), 2, &bw),
            mmd2(&x, &shifted(0.3), 2, &bw),
            mmd2(&x, &shifted(1.0), 2, &bw),
        );
        assert!(0.0 < m1 && m1 < m2 && m2 < m3, "{m1} {m2} {m3}");
    }

    #[test]
    fn mean_and_standard_error() {
        let (m, se) = mean_stderr(&[1.0, 2.0, 3.0, 4.0]);
        assert!((m - 2.5).abs() < 1e-12);
        assert!((se - (1.666_666_666_666_7f64 / 4.0).sqrt()).abs() < 1e-9);
        assert_eq!(mean_stderr(&[0.7]), (0.7, 0.0));
    }
}
