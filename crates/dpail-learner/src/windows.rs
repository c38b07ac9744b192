//! Windows of H consecutive transitions inside one episode piece, normalised, ready to batch.

use dpail_algo::WindowTag;
use dpail_algo::objective::spread_offset;
use dpail_model::Normalizer;
use rand::Rng;

/// Rows [state, action] split into their states (T × obs) and actions (T × act).
pub fn split_pairs(rows: &[f32], obs: usize, act: usize) -> (Vec<f32>, Vec<f32>) {
    let t = rows.len() / (obs + act);
    let (mut states, mut actions) = (Vec::with_capacity(t * obs), Vec::with_capacity(t * act));
    for r in rows.chunks_exact(obs + act) {
        states.extend_from_slice(&r[..obs]);
        actions.extend_from_slice(&r[obs..]);
    }
    (states, actions)
}

/// Transitions stored once; a window is a start row whose next H rows lie in the same piece.
pub struct WindowBank {
    horizon: usize,
    obs_dim: usize,
    width: usize,
    rows: Vec<f32>,
    starts: Vec<u32>,
    /// Per window: whether its last transition ends an episode by termination, and its
    /// episode's code.
    tags: Vec<WindowTag>,
    /// Per window, its piece's entry in `pieces`.
    piece_of: Vec<u32>,
    /// Per piece with windows, the index of its first window and its number of windows.
    pieces: Vec<(u32, u32)>,
    transitions: usize,
    /// Whether a piece that ended by termination in fewer than H transitions gives a padded
    /// window ([`WindowTag::pad`]; its padding rows are the first `pad` of that window's).
    pad_short_terminal: bool,
}

impl WindowBank {
    pub fn new(horizon: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            horizon,
            obs_dim,
            width: obs_dim + act_dim,
            rows: Vec::new(),
            starts: Vec::new(),
            tags: Vec::new(),
            piece_of: Vec::new(),
            pieces: Vec::new(),
            transitions: 0,
            pad_short_terminal: false,
        }
    }

    /// The bank that also gives a piece ending by termination in fewer than H transitions its
    /// one window: its T transitions last, after H − T copies of its first row, tagged with
    /// `pad = H − T`. For methods that mask those rows (GAIL's and ASAF's): without it, an
    /// early policy whose episodes all end sooner than its window (a walker falling in 20
    /// steps against a 64-step window) gives them no generated window at all.
    pub fn with_short_terminal_windows(mut self) -> Self {
        self.pad_short_terminal = true;
        self
    }

    /// Adds one episode piece (raw states T × obs_dim, actions T × act_dim); pieces shorter
    /// than H give no window (but a terminal one in a bank made
    /// [`Self::with_short_terminal_windows`]) and still count as transitions.
    /// `piece.terminal`: the piece's episode ended by termination after its last transition,
    /// so the last window is marked; `piece.code`: its episode's code, every window's.
    pub fn add_piece(
        &mut self,
        states: &[f32],
        actions: &[f32],
        piece: WindowTag,
        normalizer: &Normalizer,
    ) {
        let (d, obs) = (self.width, self.obs_dim);
        let act = d - obs;
        let t = states.len() / obs;
        debug_assert_eq!(t * act, actions.len());
        if t == 0 {
            return;
        }
        let pad = if t < self.horizon && piece.terminal && self.pad_short_terminal {
            self.horizon - t
        } else {
            0
        };
        let base = self.rows.len() / d;
        self.rows.reserve((pad + t) * d);
        for i in (0..pad).map(|_| 0).chain(0..t) {
            self.rows.extend_from_slice(&states[i * obs..(i + 1) * obs]);
            self.rows
                .extend_from_slice(&actions[i * act..(i + 1) * act]);
        }
        normalizer.normalize(&mut self.rows[base * d..], d);
        self.transitions += t;
        // A padded piece fills exactly one window, its first, last and terminal one.
        if pad + t >= self.horizon {
            let last = pad + t - self.horizon;
            let index = self.pieces.len() as u32;
            self.pieces
                .push((self.starts.len() as u32, (last + 1) as u32));
            self.piece_of.extend(std::iter::repeat_n(index, last + 1));
            self.starts.extend((0..=last).map(|k| (base + k) as u32));
            self.tags.extend((0..=last).map(|k| WindowTag {
                terminal: piece.terminal && k == last,
                code: piece.code,
                pad: if k == 0 { pad as u32 } else { 0 },
            }));
        }
    }

    pub fn num_windows(&self) -> usize {
        self.starts.len()
    }

    pub fn num_transitions(&self) -> usize {
        self.transitions
    }

    /// Every transition as normalised (states, actions), T × obs and T × act: the pairs a
    /// per-state policy's maximum likelihood reads.
    pub fn pairs(&self) -> (Vec<f32>, Vec<f32>) {
        let act = self.width - self.obs_dim;
        // The padding rows, in order: the first `pad` rows of each padded window.
        let mut padding = self
            .starts
            .iter()
            .zip(&self.tags)
            .filter(|(_, tag)| tag.pad > 0)
            .map(|(&start, tag)| (start as usize, start as usize + tag.pad as usize))
            .peekable();
        if padding.peek().is_none() {
            return split_pairs(&self.rows, self.obs_dim, act);
        }
        let mut rows = Vec::with_capacity(self.transitions * self.width);
        let mut from = 0;
        for (start, end) in padding {
            rows.extend_from_slice(&self.rows[from * self.width..start * self.width]);
            from = end;
        }
        rows.extend_from_slice(&self.rows[from * self.width..]);
        split_pairs(&rows, self.obs_dim, act)
    }

    pub fn clear(&mut self) {
        self.rows.clear();
        self.starts.clear();
        self.tags.clear();
        self.piece_of.clear();
        self.pieces.clear();
        self.transitions = 0;
    }

    /// `n` windows drawn uniformly with replacement, B × H × D row-major, into `out`.
    pub fn sample(&self, n: usize, rng: &mut impl Rng, out: &mut Vec<f32>) {
        self.sample_tagged(n, rng, out, &mut Vec::new());
    }

    /// [`Self::sample`] (the same draws), and for each window `per_piece` windows of its piece
    /// (for expert data, its whole demonstration) into `pieces`, B × M × H × D: evenly spaced
    /// from the piece's first window to its last (repeats where the piece has fewer; the
    /// last alone for M = 1). What an episode-level posterior reads.
    pub fn sample_with_pieces(
        &self,
        n: usize,
        per_piece: usize,
        rng: &mut impl Rng,
        out: &mut Vec<f32>,
        pieces: &mut Vec<f32>,
    ) {
        pieces.clear();
        self.sample_each(n, rng, out, |k| {
            let (first, count) = self.pieces[self.piece_of[k] as usize];
            for j in 0..per_piece {
                pieces.extend_from_slice(
                    self.window(first as usize + spread_offset(j, per_piece, count as usize)),
                );
            }
        });
    }

    /// [`Self::sample`] (the same draws), and each window's tag into `tags`.
    pub fn sample_tagged(
        &self,
        n: usize,
        rng: &mut impl Rng,
        out: &mut Vec<f32>,
        tags: &mut Vec<WindowTag>,
    ) {
        tags.clear();
        self.sample_each(n, rng, out, |k| tags.push(self.tags[k]));
    }

    /// `n` windows drawn uniformly with replacement into `out`, calling `also` with each
    /// one's index.
    fn sample_each(
        &self,
        n: usize,
        rng: &mut impl Rng,
        out: &mut Vec<f32>,
        mut also: impl FnMut(usize),
    ) {
        out.clear();
        if self.starts.is_empty() {
            return;
        }
        out.reserve(n * self.horizon * self.width);
        for _ in 0..n {
            let k = rng.random_range(0..self.starts.len());
            out.extend_from_slice(self.window(k));
            also(k);
        }
    }

    /// Window `k`'s rows, H × D.
    fn window(&self, k: usize) -> &[f32] {
        let s = self.starts[k] as usize * self.width;
        &self.rows[s..s + self.horizon * self.width]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn windows_stay_inside_pieces() {
        let norm = Normalizer::identity(3);
        let mut bank = WindowBank::new(4, 2, 1);
        // Piece A: 6 transitions (3 windows), piece B: 3 transitions (none).
        let sa: Vec<f32> = (0..12).map(|v| v as f32 * 0.01).collect();
        let aa: Vec<f32> = (0..6).map(|v| v as f32 * 0.1).collect();
        let tag = |code| WindowTag {
            terminal: true,
            code,
            pad: 0,
        };
        bank.add_piece(&sa, &aa, tag(3), &norm);
        bank.add_piece(&[0.5; 6], &[0.9; 3], tag(1), &norm);
        assert_eq!((bank.num_windows(), bank.num_transitions()), (3, 9));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let (mut out, mut ends) = (Vec::new(), Vec::new());
        bank.sample_tagged(50, &mut rng, &mut out, &mut ends);
        assert_eq!((out.len(), ends.len()), (50 * 4 * 3, 50));
        for (w, &end) in out.chunks(12).zip(&ends) {
            // Every window is 4 consecutive rows of piece A (actions step by 0.1).
            assert!(w[2] < 0.25, "window starts too late: {w:?}");
            for r in 1..4 {
                assert!((w[r * 3 + 2] - w[(r - 1) * 3 + 2] - 0.1).abs() < 1e-6);
            }
            // Only the window that ends with piece A's last transition is terminal, and every
            // window carries piece A's code.
            assert_eq!(end.terminal, (w[11] - 0.5).abs() < 1e-6, "{w:?}");
            assert_eq!(end.code, 3);
        }
        assert!(ends.iter().any(|e| e.terminal) && ends.iter().any(|e| !e.terminal));
        // The same draws with and without the ends.
        let mut again = Vec::new();
        bank.sample(
            50,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
            &mut again,
        );
        assert_eq!(again, out);
    }

    #[test]
    fn a_short_piece_ending_in_a_fall_gives_one_padded_window_when_asked() {
        let norm = Normalizer::identity(2);
        let fall = WindowTag {
            terminal: true,
            code: 2,
            pad: 0,
        };
        // A fall after 3 transitions (states 10, 11, 12), a cut piece of 2, a long piece of 5.
        let add = |bank: &mut WindowBank| {
            bank.add_piece(&[10.0, 11.0, 12.0], &[1.0, 2.0, 3.0], fall, &norm);
            bank.add_piece(&[20.0, 21.0], &[4.0, 5.0], WindowTag::default(), &norm);
            let s: Vec<f32> = (30..35).map(|v| v as f32).collect();
            bank.add_piece(&s, &s, WindowTag::default(), &norm);
        };
        let mut plain = WindowBank::new(4, 1, 1);
        add(&mut plain);
        assert_eq!((plain.num_windows(), plain.num_transitions()), (2, 10));
        let mut bank = WindowBank::new(4, 1, 1).with_short_terminal_windows();
        add(&mut bank);
        // The fall's window, and the long piece's two; the cut piece still gives none.
        assert_eq!((bank.num_windows(), bank.num_transitions()), (3, 10));
        let (mut out, mut tags) = (Vec::new(), Vec::new());
        bank.sample_tagged(
            60,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
            &mut out,
            &mut tags,
        );
        let mut saw = false;
        for (w, tag) in out.chunks(8).zip(&tags) {
            if w[0] < 20.0 {
                // One copy of the first row, then the piece's three transitions, at the end.
                assert_eq!(w, [10.0, 1.0, 10.0, 1.0, 11.0, 2.0, 12.0, 3.0]);
                assert_eq!((tag.terminal, tag.code, tag.pad), (true, 2, 1));
                assert_eq!(tag.rows(4), 1..4);
                saw = true;
            } else {
                assert_eq!((tag.pad, tag.terminal), (0, false));
            }
        }
        assert!(saw);
        // The padding is not a transition: the pairs are the 10 transitions once each.
        let (states, actions) = bank.pairs();
        assert_eq!(states, plain.pairs().0);
        assert_eq!(actions.len(), 10);
        assert_eq!(&states[..3], [10.0, 11.0, 12.0]);
        bank.clear();
        assert_eq!((bank.num_windows(), bank.pairs().0.len()), (0, 0));
    }

    #[test]
    fn piece_windows_span_the_sampled_windows_own_piece() {
        let norm = Normalizer::identity(2);
        let mut bank = WindowBank::new(2, 1, 1);
        // Piece A: states 0..6 (5 windows); a short piece (none); piece B: states 100..103
        // (2 windows). A window's first state tells its piece and place.
        let a: Vec<f32> = (0..6).map(|v| v as f32).collect();
        let b: Vec<f32> = (100..103).map(|v| v as f32).collect();
        bank.add_piece(&a, &a, WindowTag::default(), &norm);
        bank.add_piece(&[50.0], &[50.0], WindowTag::default(), &norm);
        bank.add_piece(&b, &b, WindowTag::default(), &norm);
        let (mut out, mut pieces) = (Vec::new(), Vec::new());
        let rng = || rand_chacha::ChaCha8Rng::seed_from_u64(7);
        bank.sample_with_pieces(40, 3, &mut rng(), &mut out, &mut pieces);
        assert_eq!((out.len(), pieces.len()), (40 * 4, 40 * 3 * 4));
        let (mut saw_a, mut saw_b) = (false, false);
        for (w, p) in out.chunks(4).zip(pieces.chunks(12)) {
            let firsts: Vec<f32> = p.chunks(4).map(|x| x[0]).collect();
            if w[0] < 50.0 {
                // Piece A's windows start at 0..=4: the first, the middle and the last.
                assert_eq!(firsts, [0.0, 2.0, 4.0], "{w:?}");
                saw_a = true;
            } else {
                // Piece B has 2 windows: the first, one of the two, the last.
                assert_eq!((firsts[0], firsts[2]), (100.0, 101.0), "{w:?}");
                saw_b = true;
            }
        }
        assert!(saw_a && saw_b);
        // The same draws as `sample`.
        let mut again = Vec::new();
        bank.sample(40, &mut rng(), &mut again);
        assert_eq!(again, out);
        // One window per piece: its last.
        bank.sample_with_pieces(40, 1, &mut rng(), &mut out, &mut pieces);
        for (w, p) in out.chunks(4).zip(pieces.chunks(4)) {
            assert_eq!(p[0], if w[0] < 50.0 { 4.0 } else { 101.0 });
        }
    }
}
