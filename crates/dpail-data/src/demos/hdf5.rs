//! D4RL-style HDF5 demonstrations, read with the pure-Rust `hdf5-pure` (no libhdf5 to install).
//!
//! The layout D4RL publishes: `observations` (N, obs), `actions` (N, act), `rewards` (N),
//! `terminals` (N) and `timeouts` (N) as booleans or numbers, optionally `next_observations`
//! (N, obs) and the simulator state `infos/qpos` (N, nq), `infos/qvel` (N, nv). Episodes end at a
//! terminal or timeout flag (or the last row).
//!
//! The project's locomotion observations are the full `qpos ‖ qvel` (the root's x, and y for the
//! Ant, first: the modes' rewards need them), while D4RL's drop the root position (and add the
//! Ant's contact forces). Such a file is read through its `infos/qpos` and `infos/qvel`, checked
//! against its `observations`; without them it is refused, naming the widths.
//!
//! Without `next_observations` a transition's next state is the next row of its episode, so each
//! episode's last transition, whose next state the file does not hold, is dropped (as D4RL's own
//! `qlearning_dataset` does); the count is stored with the source.

use std::path::Path;

use hdf5_pure::{DType, File};

use crate::dataset::Episode;
use dpail_env::EnvSpec;

#[derive(Debug, thiserror::Error)]
pub enum Hdf5FileError {
    /// The file could not be opened or a dataset in it read.
    #[error("{path}: {what}: {source}")]
    Read {
        path: String,
        what: String,
        source: hdf5_pure::Error,
    },
    /// The file reads, but does not hold demonstrations in D4RL's layout for this environment.
    #[error("{path}: {reason}")]
    Layout { path: String, reason: String },
}

/// One 2-D (or 1-D, as width 1) dataset as f32 rows.
struct Table {
    rows: usize,
    width: usize,
    data: Vec<f32>,
}

struct Reader<'a> {
    file: File,
    path: &'a str,
}

impl Reader<'_> {
    fn layout(&self, reason: String) -> Hdf5FileError {
        Hdf5FileError::Layout {
            path: self.path.to_string(),
            reason,
        }
    }

    fn read_err(&self, what: &str, source: hdf5_pure::Error) -> Hdf5FileError {
        Hdf5FileError::Read {
            path: self.path.to_string(),
            what: what.to_string(),
            source,
        }
    }

    fn has(&self, name: &str) -> bool {
        self.file.dataset(name).is_ok()
    }

    fn table(&self, name: &str) -> Result<Table, Hdf5FileError> {
        let ds = self.file.dataset(name).map_err(|_| {
            let have = self.file.root().datasets().unwrap_or_default();
            self.layout(format!("no '{name}' dataset (has: {have:?})"))
        })?;
        let shape = ds.shape().map_err(|e| self.read_err(name, e))?;
        let (rows, width) = match shape.as_slice() {
            [n] => (*n as usize, 1),
            [n, w] => (*n as usize, *w as usize),
            s => return Err(self.layout(format!("'{name}' has shape {s:?}, expected (N, d)"))),
        };
        let dtype = ds.dtype().map_err(|e| self.read_err(name, e))?;
        let data = match dtype {
            DType::F32 | DType::F64 => ds.read_f32().map_err(|e| self.read_err(name, e))?,
            // numpy bools, which h5py stores as an enum of int8 {FALSE, TRUE}, and integer flags.
            DType::Enum(_) | DType::I8 | DType::U8 => ds
                .read_u8()
                .map_err(|e| self.read_err(name, e))?
                .into_iter()
                .map(f32::from)
                .collect(),
            DType::I16 | DType::I32 | DType::I64 | DType::U16 | DType::U32 | DType::U64 => ds
                .read_f64()
                .map_err(|e| self.read_err(name, e))?
                .into_iter()
                .map(|v| v as f32)
                .collect(),
            other => {
                return Err(self.layout(format!("'{name}' holds {other}, expected numbers")));
            }
        };
        if data.len() != rows * width {
            return Err(self.layout(format!(
                "'{name}' read {} values for shape {shape:?}",
                data.len()
            )));
        }
        Ok(Table { rows, width, data })
    }

    fn flags(&self, name: &str, rows: usize) -> Result<Vec<bool>, Hdf5FileError> {
        let t = self.table(name)?;
        if t.rows != rows || t.width != 1 {
            return Err(self.layout(format!(
                "'{name}' has {} × {} values for {rows} transitions",
                t.rows, t.width
            )));
        }
        Ok(t.data.iter().map(|&v| v != 0.0).collect())
    }
}

/// The episodes of one D4RL-style file for `spec` (mode left 0), and what was read, for the
/// dataset's `sources`.
pub fn read_episodes(
    path: &Path,
    spec: &EnvSpec,
) -> Result<(Vec<Episode>, serde_json::Value), Hdf5FileError> {
    let p = path.display().to_string();
    let file = File::open(path).map_err(|source| Hdf5FileError::Read {
        path: p.clone(),
        what: "open".into(),
        source,
    })?;
    let r = Reader { file, path: &p };
    let (o, a) = (spec.obs_dim, spec.act_dim);
    let obs = r.table("observations")?;
    let n = obs.rows;
    let rows_of = |t: &Table, name: &str, width: usize| {
        if t.rows != n || t.width != width {
            Err(r.layout(format!(
                "'{name}' is {} × {}, expected {n} × {width}",
                t.rows, t.width
            )))
        } else {
            Ok(())
        }
    };
    let actions = r.table("actions")?;
    rows_of(&actions, "actions", a)?;
    let rewards = r.table("rewards")?;
    rows_of(&rewards, "rewards", 1)?;
    let terminals = r.flags("terminals", n)?;
    let timeouts = if r.has("timeouts") {
        r.flags("timeouts", n)?
    } else {
        vec![false; n]
    };

    // The project's observation rows: the file's own where they are as wide, else qpos ‖ qvel.
    let (states, from) = if obs.width == o {
        (obs.data, "observations")
    } else if r.has("infos/qpos") && r.has("infos/qvel") {
        let (qpos, qvel) = (r.table("infos/qpos")?, r.table("infos/qvel")?);
        let (nq, nv) = (qpos.width, qvel.width);
        if qpos.rows != n || qvel.rows != n || nq + nv != o {
            return Err(r.layout(format!(
                "infos/qpos ({} × {nq}) and infos/qvel ({} × {nv}) do not make {n} × {o} \
                 states of {}",
                qpos.rows, qvel.rows, spec.name
            )));
        }
        // D4RL's observations are qpos without the first k coordinates (the root position),
        // then qvel: find k, so that a file whose infos belong to other rows is refused.
        let agrees = |k: usize| {
            let w = nq - k;
            obs.width >= w + nv
                && (0..n).all(|t| {
                    let row = &obs.data[t * obs.width..(t + 1) * obs.width];
                    let q = &qpos.data[t * nq + k..(t + 1) * nq];
                    let v = &qvel.data[t * nv..(t + 1) * nv];
                    row[..w]
                        .iter()
                        .chain(&row[w..w + nv])
                        .zip(q.iter().chain(v))
                        .all(|(x, y)| (x - y).abs() <= 1e-5 * (1.0 + y.abs()))
                })
        };
        if !(0..=nq.min(3)).any(agrees) {
            return Err(r.layout(
                "'observations' do not match infos/qpos ‖ infos/qvel (without the root \
                 position) row by row"
                    .into(),
            ));
        }
        let mut s = Vec::with_capacity(n * o);
        for t in 0..n {
            s.extend_from_slice(&qpos.data[t * nq..(t + 1) * nq]);
            s.extend_from_slice(&qvel.data[t * nv..(t + 1) * nv]);
        }
        (s, "infos/qpos+infos/qvel")
    } else {
        return Err(r.layout(format!(
            "'observations' are {} wide, {}'s are {o} (qpos ‖ qvel, the root position \
             included); a file without the root position needs infos/qpos and infos/qvel",
            obs.width, spec.name
        )));
    };
    let next = if from == "observations" && r.has("next_observations") {
        let t = r.table("next_observations")?;
        rows_of(&t, "next_observations", o)?;
        Some(t.data)
    } else {
        None
    };

    let mut episodes = Vec::new();
    let (mut start, mut dropped) = (0usize, 0usize);
    for i in 0..n {
        if !(terminals[i] || timeouts[i] || i + 1 == n) {
            continue;
        }
        // Rows start..=i; without next_observations the last row has no next state.
        let end = if next.is_some() { i + 1 } else { i };
        dropped += i + 1 - end;
        if end > start {
            let next_obs = match &next {
                Some(s2) => s2[start * o..end * o].to_vec(),
                None => states[(start + 1) * o..(end + 1) * o].to_vec(),
            };
            // An episode that lost its final transition no longer ends at its terminal state.
            let terminated = terminals[i] && next.is_some();
            episodes.push(Episode {
                observations: states[start * o..end * o].to_vec(),
                actions: actions.data[start * a..end * a].to_vec(),
                rewards: rewards.data[start..end].to_vec(),
                next_observations: next_obs,
                terminated,
                truncated: !terminated,
                mode: 0,
                seed: 0,
            });
        }
        start = i + 1;
    }
    let source = serde_json::json!({
        "transitions": n,
        "observations_from": from,
        "next_observations_from": if next.is_some() { "next_observations" } else { "next row" },
        "final_transitions_dropped": dropped,
    });
    Ok((episodes, source))
}
