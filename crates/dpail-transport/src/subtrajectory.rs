use serde::{Deserialize, Serialize};

/// Consecutive transitions an actor executed with one snapshot version, possibly spanning
/// episode boundaries. `states[t]` is the state the action `actions[t]` was taken in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Subtrajectory {
    pub actor_id: u32,
    /// The snapshot version that produced the actions.
    pub version: u64,
    /// The seed of the actor's environments, for reproducing the run.
    pub seed: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// T × obs_dim, row-major.
    pub states: Vec<f32>,
    /// T × act_dim, row-major.
    pub actions: Vec<f32>,
    /// Indices t (ascending, 0 < t < T) where a new episode starts: transitions t−1 and t
    /// belong to different episodes.
    pub episode_starts: Vec<u32>,
    /// Indices t (ascending, 0 < t ≤ T) where an episode ended by termination (a fall, a goal
    /// reached), not by the time limit or the piece's end: transition t−1 was its last, so
    /// nothing follows its state (GAIL's returns stop there instead of bootstrapping). Each is
    /// an episode start or T.
    #[serde(default)]
    pub terminal_ends: Vec<u32>,
    /// The latent code of each episode piece (one per piece, in order: the first piece's, then
    /// one per episode start), for a policy conditioned on codes drawn per episode (InfoGAIL);
    /// empty for other policies.
    #[serde(default)]
    pub episode_codes: Vec<u32>,
}

/// Why a subtrajectory was refused: one stable name per reason, for counters and status.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reject {
    /// obs/act sizes differ from the run's environment.
    WrongDimensions,
    /// Array lengths disagree with each other or with T.
    Malformed,
    /// A NaN or infinite value.
    NonFinite,
    /// No transitions.
    Empty,
    /// More transitions than one message may carry.
    TooLong,
    /// Episode boundaries (or terminal ends) out of range or out of order.
    BadBoundaries,
    /// From a snapshot version the learner does not accept now.
    StaleVersion,
    /// From a snapshot version the learner never published.
    UnknownVersion,
    /// Bigger than the learner's message limit.
    Oversized,
    /// From an actor that did not register.
    UnknownActor,
    /// Episode codes missing for a policy with latent codes, present for one without, or not
    /// one of its codes.
    BadCodes,
}

impl Reject {
    pub fn name(self) -> &'static str {
        match self {
            Self::WrongDimensions => "wrong_dimensions",
            Self::Malformed => "malformed",
            Self::NonFinite => "non_finite",
            Self::Empty => "empty",
            Self::TooLong => "too_long",
            Self::BadBoundaries => "bad_boundaries",
            Self::StaleVersion => "stale_version",
            Self::UnknownVersion => "unknown_version",
            Self::Oversized => "oversized",
            Self::UnknownActor => "unknown_actor",
            Self::BadCodes => "bad_codes",
        }
    }
}

impl std::fmt::Display for Reject {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Marks the start of an encoded subtrajectory ("DPA3" as a little-endian u32, stored in f32
/// bits) so a misrouted slice is refused rather than misread; each layout is a new word
/// ("DPAS" had no terminal ends, "DPA2" no episode codes), so a slice of an old layout is
/// refused too.
const MAGIC: u32 = 0x3341_5044;
const HEADER: usize = 12;

impl Subtrajectory {
    pub fn len(&self) -> usize {
        self.states.len().checked_div(self.obs_dim).unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The checks every received subtrajectory passes before it may reach a batch: sizes
    /// against the run's environment and against each other, finite values, boundaries in
    /// order, at most `max_len` transitions. Version and actor are the learner's to check.
    pub fn validate(&self, obs_dim: usize, act_dim: usize, max_len: usize) -> Result<(), Reject> {
        if self.obs_dim != obs_dim || self.act_dim != act_dim {
            return Err(Reject::WrongDimensions);
        }
        let t = self.len();
        if self.states.len() != t * obs_dim || self.actions.len() != t * act_dim {
            return Err(Reject::Malformed);
        }
        if t == 0 {
            return Err(Reject::Empty);
        }
        if t > max_len {
            return Err(Reject::TooLong);
        }
        if self
            .states
            .iter()
            .chain(&self.actions)
            .any(|v| !v.is_finite())
        {
            return Err(Reject::NonFinite);
        }
        let in_order = self.episode_starts.windows(2).all(|w| w[0] < w[1]);
        let in_range = self
            .episode_starts
            .iter()
            .all(|&s| s > 0 && (s as usize) < t);
        if !in_order || !in_range {
            return Err(Reject::BadBoundaries);
        }
        // Every terminal end closes a piece: it is an episode start or T.
        let ends_in_order = self.terminal_ends.windows(2).all(|w| w[0] < w[1]);
        let ends_close_pieces = self
            .terminal_ends
            .iter()
            .all(|&e| e as usize == t || self.episode_starts.binary_search(&e).is_ok());
        if !ends_in_order || !ends_close_pieces {
            return Err(Reject::BadBoundaries);
        }
        if !self.episode_codes.is_empty()
            && self.episode_codes.len() != self.episode_starts.len() + 1
        {
            return Err(Reject::Malformed);
        }
        Ok(())
    }

    /// The check of the episode codes against the run's policy, which has `codes` latent codes
    /// (0: none): one code below `codes` per piece, or none at all for a policy without them.
    pub fn validate_codes(&self, codes: usize) -> Result<(), Reject> {
        let fits = if codes == 0 {
            self.episode_codes.is_empty()
        } else {
            self.episode_codes.len() == self.episode_starts.len() + 1
                && self.episode_codes.iter().all(|&c| (c as usize) < codes)
        };
        if fits { Ok(()) } else { Err(Reject::BadCodes) }
    }

    /// The episode pieces as (start, end) transition ranges.
    pub fn segments(&self) -> Vec<(usize, usize)> {
        self.pieces().into_iter().map(|(s, e, _)| (s, e)).collect()
    }

    /// The episode pieces as (start, end, whether the episode ended by termination at end).
    pub fn pieces(&self) -> Vec<(usize, usize, bool)> {
        let mut out = Vec::with_capacity(self.episode_starts.len() + 1);
        let mut start = 0;
        let ends = |e: usize| self.terminal_ends.binary_search(&(e as u32)).is_ok();
        for &s in &self.episode_starts {
            out.push((start, s as usize, ends(s as usize)));
            start = s as usize;
        }
        out.push((start, self.len(), ends(self.len())));
        out
    }

    /// Piece `i`'s latent code (0 where the policy has none).
    pub fn piece_code(&self, i: usize) -> u32 {
        self.episode_codes.get(i).copied().unwrap_or(0)
    }

    /// Flat f32 encoding for a shared-memory slice: a header (magic, ids and sizes as exact
    /// f32-bit-cast u32 words), then states, actions, boundaries and terminal ends.
    pub fn encode(&self) -> Vec<f32> {
        let word = |v: u32| f32::from_bits(v);
        let mut out = Vec::with_capacity(
            HEADER
                + self.states.len()
                + self.actions.len()
                + self.episode_starts.len()
                + self.terminal_ends.len()
                + self.episode_codes.len(),
        );
        out.extend([
            word(MAGIC),
            word(self.actor_id),
            word(self.version as u32),
            word((self.version >> 32) as u32),
            word(self.seed as u32),
            word((self.seed >> 32) as u32),
            word(self.obs_dim as u32),
            word(self.act_dim as u32),
            word(self.episode_starts.len() as u32),
            word(self.len() as u32),
            word(self.terminal_ends.len() as u32),
            word(self.episode_codes.len() as u32),
        ]);
        out.extend_from_slice(&self.states);
        out.extend_from_slice(&self.actions);
        out.extend(self.episode_starts.iter().map(|&s| word(s)));
        out.extend(self.terminal_ends.iter().map(|&s| word(s)));
        out.extend(self.episode_codes.iter().map(|&c| word(c)));
        out
    }

    /// The inverse of [`encode`](Self::encode); anything that does not add up is `Malformed`.
    pub fn decode(data: &[f32]) -> Result<Self, Reject> {
        if data.len() < HEADER || data[0].to_bits() != MAGIC {
            return Err(Reject::Malformed);
        }
        let w = |i: usize| data[i].to_bits();
        let (obs_dim, act_dim, nb, t, ne, nc) = (
            w(6) as usize,
            w(7) as usize,
            w(8) as usize,
            w(9) as usize,
            w(10) as usize,
            w(11) as usize,
        );
        let need = (obs_dim + act_dim).checked_mul(t).and_then(|n| {
            n.checked_add(nb)?
                .checked_add(ne)?
                .checked_add(nc)?
                .checked_add(HEADER)
        });
        if need != Some(data.len()) {
            return Err(Reject::Malformed);
        }
        let (s, a) = (HEADER, HEADER + t * obs_dim);
        let b = a + t * act_dim;
        let e = b + nb;
        let c = e + ne;
        Ok(Self {
            actor_id: w(1),
            version: u64::from(w(2)) | (u64::from(w(3)) << 32),
            seed: u64::from(w(4)) | (u64::from(w(5)) << 32),
            obs_dim,
            act_dim,
            states: data[s..a].to_vec(),
            actions: data[a..b].to_vec(),
            episode_starts: data[b..e].iter().map(|v| v.to_bits()).collect(),
            terminal_ends: data[e..c].iter().map(|v| v.to_bits()).collect(),
            episode_codes: data[c..].iter().map(|v| v.to_bits()).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Subtrajectory {
        Subtrajectory {
            actor_id: 3,
            version: (7u64 << 32) | 5,
            seed: u64::MAX - 1,
            obs_dim: 2,
            act_dim: 1,
            states: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0],
            actions: vec![0.5, -0.5, 0.25, f32::MIN_POSITIVE],
            episode_starts: vec![2],
            terminal_ends: vec![2],
            episode_codes: vec![1, 0],
        }
    }

    #[test]
    fn validation_refuses_each_kind_of_bad_input() {
        let ok = sample();
        assert_eq!(ok.validate(2, 1, 100), Ok(()));
        assert_eq!(ok.segments(), vec![(0, 2), (2, 4)]);
        assert_eq!(ok.pieces(), vec![(0, 2, true), (2, 4, false)]);
        assert_eq!(ok.validate(3, 1, 100), Err(Reject::WrongDimensions));
        assert_eq!(ok.validate(2, 1, 3), Err(Reject::TooLong));
        let mut bad = ok.clone();
        bad.actions.pop();
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::Malformed));
        let mut bad = ok.clone();
        bad.states[3] = f32::NAN;
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::NonFinite));
        let mut bad = ok.clone();
        bad.actions[0] = f32::INFINITY;
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::NonFinite));
        let mut bad = ok.clone();
        bad.episode_starts = vec![4];
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::BadBoundaries));
        bad.episode_starts = vec![3, 2];
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::BadBoundaries));
        // A terminal end must close a piece: at an episode start or at T, in order.
        let mut bad = ok.clone();
        bad.terminal_ends = vec![3];
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::BadBoundaries));
        bad.terminal_ends = vec![4, 2];
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::BadBoundaries));
        bad.terminal_ends = vec![5];
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::BadBoundaries));
        bad.terminal_ends = vec![2, 4];
        assert_eq!(bad.validate(2, 1, 100), Ok(()));
        assert_eq!(bad.pieces(), vec![(0, 2, true), (2, 4, true)]);
        // Episode codes: one per piece, each one of the policy's.
        assert_eq!(ok.piece_code(1), 0);
        assert_eq!(ok.piece_code(0), 1);
        assert_eq!(ok.validate_codes(2), Ok(()));
        assert_eq!(ok.validate_codes(1), Err(Reject::BadCodes));
        assert_eq!(ok.validate_codes(0), Err(Reject::BadCodes));
        let mut bad = ok.clone();
        bad.episode_codes = vec![1];
        assert_eq!(bad.validate(2, 1, 100), Err(Reject::Malformed));
        bad.episode_codes = vec![];
        assert_eq!(bad.validate(2, 1, 100), Ok(()));
        assert_eq!(bad.validate_codes(0), Ok(()));
        assert_eq!(bad.validate_codes(8), Err(Reject::BadCodes));
        let empty = Subtrajectory {
            states: vec![],
            actions: vec![],
            episode_starts: vec![],
            terminal_ends: vec![],
            episode_codes: vec![],
            ..ok
        };
        assert_eq!(empty.validate(2, 1, 100), Err(Reject::Empty));
    }

    #[test]
    fn flat_encoding_round_trips_and_refuses_garbage() {
        let s = sample();
        let enc = s.encode();
        assert_eq!(Subtrajectory::decode(&enc), Ok(s.clone()));
        assert_eq!(
            Subtrajectory::decode(&enc[..enc.len() - 1]),
            Err(Reject::Malformed)
        );
        let mut wrong = enc.clone();
        wrong[0] = 1.0;
        assert_eq!(Subtrajectory::decode(&wrong), Err(Reject::Malformed));
        assert_eq!(Subtrajectory::decode(&[]), Err(Reject::Malformed));
    }
}
