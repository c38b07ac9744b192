//! SAC's replay memory: a ring of transitions in f32, sampled uniformly.

use rand::Rng;

#[derive(Clone, Debug, PartialEq)]
pub struct Replay {
    pub capacity: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Rows filled (≤ capacity) and the next row written.
    pub len: usize,
    pub pos: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub done: Vec<f32>,
}

/// Sampled rows, laid out for [`crate::sac::agent::Batch`].
#[derive(Default)]
pub struct Sampled {
    pub n: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub done: Vec<f32>,
}

impl Sampled {
    pub fn batch(&self) -> crate::sac::agent::Batch<'_> {
        crate::sac::agent::Batch {
            n: self.n,
            obs: &self.obs,
            act: &self.act,
            rew: &self.rew,
            next_obs: &self.next_obs,
            done: &self.done,
        }
    }
}

impl Replay {
    /// An empty ring; its rows grow as they are written, so a short run holds only what it saw.
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        assert!(capacity > 0);
        Self {
            capacity,
            obs_dim,
            act_dim,
            len: 0,
            pos: 0,
            obs: Vec::new(),
            act: Vec::new(),
            rew: Vec::new(),
            next_obs: Vec::new(),
            done: Vec::new(),
        }
    }

    pub fn push(&mut self, obs: &[f32], act: &[f32], rew: f32, next_obs: &[f32], done: bool) {
        let (od, ad, p) = (self.obs_dim, self.act_dim, self.pos);
        assert!(obs.len() == od && next_obs.len() == od && act.len() == ad);
        if self.len < self.capacity && p == self.len {
            self.obs.extend_from_slice(obs);
            self.act.extend_from_slice(act);
            self.rew.push(rew);
            self.next_obs.extend_from_slice(next_obs);
            self.done.push(done as u8 as f32);
            self.len += 1;
        } else {
            self.obs[p * od..(p + 1) * od].copy_from_slice(obs);
            self.act[p * ad..(p + 1) * ad].copy_from_slice(act);
            self.rew[p] = rew;
            self.next_obs[p * od..(p + 1) * od].copy_from_slice(next_obs);
            self.done[p] = done as u8 as f32;
        }
        self.pos = (p + 1) % self.capacity;
    }

    /// `n` rows drawn uniformly with replacement into `out`.
    pub fn sample(&self, n: usize, rng: &mut impl Rng, out: &mut Sampled) {
        out.n = 0;
        for v in [
            &mut out.obs,
            &mut out.act,
            &mut out.rew,
            &mut out.next_obs,
            &mut out.done,
        ] {
            v.clear();
        }
        self.sample_more(n, rng, out);
    }

    /// `n` more rows drawn uniformly with replacement, appended to those already in `out`
    /// (a batch drawn from two memories).
    pub fn sample_more(&self, n: usize, rng: &mut impl Rng, out: &mut Sampled) {
        assert!(self.len > 0, "sampling an empty replay");
        let (od, ad) = (self.obs_dim, self.act_dim);
        out.n += n;
        for _ in 0..n {
            let i = rng.random_range(0..self.len);
            out.obs.extend_from_slice(&self.obs[i * od..(i + 1) * od]);
            out.act.extend_from_slice(&self.act[i * ad..(i + 1) * ad]);
            out.rew.push(self.rew[i]);
            out.next_obs
                .extend_from_slice(&self.next_obs[i * od..(i + 1) * od]);
            out.done.push(self.done[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ring_overwrites_oldest() {
        let mut r = Replay::new(3, 1, 1);
        for k in 0..5 {
            let v = k as f32;
            r.push(&[v], &[v], v, &[v], k % 2 == 0);
        }
        assert_eq!((r.len, r.pos), (3, 2));
        assert_eq!(r.rew, vec![3.0, 4.0, 2.0]);
        assert_eq!(r.done, vec![0.0, 1.0, 1.0]);
    }

    #[test]
    fn a_batch_from_two_memories_holds_rows_of_each_in_order() {
        let (mut a, mut b) = (Replay::new(4, 1, 1), Replay::new(4, 1, 1));
        a.push(&[1.0], &[1.0], 1.0, &[1.0], false);
        b.push(&[2.0], &[2.0], 2.0, &[2.0], true);
        let (mut rng, mut out) = (
            rand_chacha::ChaCha8Rng::seed_from_u64(0),
            Sampled::default(),
        );
        a.sample(3, &mut rng, &mut out);
        b.sample_more(2, &mut rng, &mut out);
        assert_eq!(out.n, 5);
        assert_eq!(out.rew, vec![1.0, 1.0, 1.0, 2.0, 2.0]);
        assert_eq!(out.done, vec![0.0, 0.0, 0.0, 1.0, 1.0]);
        assert_eq!(out.obs.len(), 5);
        // A second batch starts afresh.
        a.sample(2, &mut rng, &mut out);
        assert_eq!((out.n, out.rew.len()), (2, 2));
    }
}
