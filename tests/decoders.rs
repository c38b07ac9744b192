//! Property tests of every decoder that takes bytes from outside the process (issue 21): the
//! subtrajectory's shared-memory encoding, the gRPC messages and their conversions, the
//! snapshot chunk assembler, snapshot weights, and the readers of tensor files, datasets,
//! learner checkpoints, policy files and configs. Arbitrary bytes and mutations of valid inputs
//! (bytes flipped or cut, and, under a freshly computed checksum, header values replaced or
//! removed and tensors rewritten) must never panic, and whatever a decoder accepts must pass
//! the validation its users rely on and work when used.
//!
//! Each property runs a few hundred to a few thousand cases; `DPAIL_PROPTEST_SCALE=N`
//! multiplies every count (the longer budget in docs/results.md).

use std::path::Path;

use burn::tensor::Device;
use dpail_algo::objective::Windows;
use dpail_algo::{DpailConfig, Trainer};
use dpail_config::RunConfig;
use dpail_data::Dataset;
use dpail_data::demos::{MazeDemoConfig, generate_maze_demos};
use dpail_io::{Metadata, RngState, TensorData, TensorFile, write_tensor_file};
use dpail_learner::Checkpoint;
use dpail_model::checkpoint::{net_from_bytes, weights_to_bytes};
use dpail_model::{
    DiffusionPolicy, GaussianConfig, GaussianPolicy, ModelConfig, Normalizer, load_any_policy,
    load_policy, save_gaussian_policy, save_policy,
};
use dpail_transport::{
    Snapshot, SnapshotAssembler, SnapshotChunk, Subtrajectory, chunk_snapshot, convert,
};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use rand::SeedableRng;
use serde_json::Value;

/// `base` cases, times `DPAIL_PROPTEST_SCALE` when it is set.
fn runner(base: u32) -> TestRunner {
    let scale: u32 = std::env::var("DPAIL_PROPTEST_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    TestRunner::new(Config {
        cases: base.saturating_mul(scale.max(1)),
        failure_persistence: None,
        ..Config::default()
    })
}

// ---------------------------------------------------------------- messages

fn subtrajectory() -> Subtrajectory {
    let (o, a, t) = (3, 2, 6);
    Subtrajectory {
        actor_id: 2,
        version: 5,
        seed: 9,
        obs_dim: o,
        act_dim: a,
        states: (0..o * t).map(|i| i as f32 * 0.1).collect(),
        actions: (0..a * t).map(|i| -(i as f32) * 0.05).collect(),
        episode_starts: vec![2, 4],
        terminal_ends: vec![4, 6],
        episode_codes: vec![0, 3, 1],
    }
}

/// What the learner does with a decoded subtrajectory before windows are cut from it.
fn check_accepted(s: &Subtrajectory) {
    if s.validate(s.obs_dim, s.act_dim, 1 << 16).is_ok() {
        let t = s.len();
        assert!(t > 0);
        assert_eq!(s.states.len(), t * s.obs_dim);
        assert_eq!(s.actions.len(), t * s.act_dim);
        assert!(s.states.iter().chain(&s.actions).all(|v| v.is_finite()));
        let segments = s.segments();
        for &(a, b) in &segments {
            assert!(a < b && b <= t, "segment {a}..{b} of {t}");
        }
        for &e in &s.terminal_ends {
            assert!(
                segments.iter().any(|&(_, b)| b == e as usize),
                "terminal end {e}"
            );
        }
        // A code per piece or none; the learner reads piece i's code without a bound check.
        assert!(s.episode_codes.is_empty() || s.episode_codes.len() == segments.len());
        for i in 0..segments.len() {
            s.piece_code(i);
        }
    }
}

/// A word of the encoding replaced, the encoding cut or grown.
#[derive(Clone, Debug)]
enum WordEdit {
    Set(usize, u32),
    Truncate(usize),
    Push(u32),
}

#[test]
fn the_shared_memory_encoding_never_panics_and_round_trips_what_it_accepts() {
    let valid = subtrajectory().encode();
    let edits = prop::collection::vec(
        prop_oneof![
            (any::<usize>(), any::<u32>()).prop_map(|(i, w)| WordEdit::Set(i, w)),
            (0usize..40).prop_map(|i| WordEdit::Set(i % 10, i as u32)),
            any::<usize>().prop_map(WordEdit::Truncate),
            any::<u32>().prop_map(WordEdit::Push),
        ],
        0..4,
    );
    let arbitrary = prop::collection::vec(any::<u32>(), 0..64);
    runner(2000)
        .run(
            &(edits, arbitrary, any::<bool>()),
            |(edits, raw, mutate)| {
                let words: Vec<f32> = if mutate {
                    let mut w = valid.clone();
                    for e in edits {
                        match e {
                            WordEdit::Set(i, v) if !w.is_empty() => {
                                let n = w.len();
                                w[i % n] = f32::from_bits(v)
                            }
                            WordEdit::Set(..) => {}
                            WordEdit::Truncate(n) => w.truncate(n % (w.len() + 1)),
                            WordEdit::Push(v) => w.push(f32::from_bits(v)),
                        }
                    }
                    w
                } else {
                    // A random header with the right magic, so decoding gets past the first check.
                    let mut w: Vec<f32> = raw.into_iter().map(f32::from_bits).collect();
                    if let Some(first) = w.first_mut() {
                        *first = valid[0];
                    }
                    w
                };
                if let Ok(s) = Subtrajectory::decode(&words) {
                    let again: Vec<u32> = s.encode().iter().map(|v| v.to_bits()).collect();
                    let given: Vec<u32> = words.iter().map(|v| v.to_bits()).collect();
                    prop_assert_eq!(again, given);
                    check_accepted(&s);
                }
                Ok(())
            },
        )
        .unwrap();
}

#[test]
fn grpc_messages_never_panic_their_decoders_or_conversions() {
    use prost::Message;
    let valid = dpail_proto::SubtrajectoryMessage::from(&subtrajectory()).encode_to_vec();
    let chunk_bytes = dpail_proto::SnapshotChunk::from(
        chunk_snapshot(
            &Snapshot {
                version: 1,
                bytes: vec![7; 100],
            },
            64,
        )
        .remove(0),
    )
    .encode_to_vec();
    let bytes = prop::collection::vec(any::<u8>(), 0..200);
    let flips = prop::collection::vec((any::<usize>(), any::<u8>()), 0..4);
    runner(2000)
        .run(&(bytes, flips, 0u8..3), |(raw, flips, which)| {
            let mut b = match which {
                0 => valid.clone(),
                1 => chunk_bytes.clone(),
                _ => raw,
            };
            for (i, x) in flips {
                if !b.is_empty() {
                    let n = b.len();
                    b[i % n] ^= x;
                }
            }
            if let Ok(m) = dpail_proto::SubtrajectoryMessage::decode(b.as_slice()) {
                check_accepted(&Subtrajectory::from(m));
            }
            if let Ok(c) = dpail_proto::SnapshotChunk::decode(b.as_slice()) {
                let mut asm = SnapshotAssembler::new(1 << 16);
                if let Ok(Some(s)) = asm.push(c.clone().into()) {
                    prop_assert_eq!(crc32fast::hash(&s.bytes), c.crc32);
                }
                prop_assert!(asm.held_bytes() <= 1 << 16);
            }
            if let Ok(st) = dpail_proto::LearnerState::decode(b.as_slice()) {
                let _ = convert::to_state(&st);
            }
            if let Ok(m) = dpail_proto::WatchEvent::decode(b.as_slice()) {
                let _ = m.event;
            }
            Ok(())
        })
        .unwrap();
    // Arbitrary field values, not only arbitrary bytes.
    let message = (
        any::<u32>(),
        0u32..6,
        0u32..4,
        prop::collection::vec(any::<u32>(), 0..40),
        prop::collection::vec(any::<u32>(), 0..20),
        prop::collection::vec(0u32..20, 0..4),
        prop::collection::vec(0u32..20, 0..4),
        prop::collection::vec(any::<u32>(), 0..4),
    );
    runner(2000)
        .run(
            &message,
            |(id, o, a, states, actions, starts, ends, codes)| {
                let m = dpail_proto::SubtrajectoryMessage {
                    actor_id: id,
                    version: 1,
                    seed: 2,
                    obs_dim: o,
                    act_dim: a,
                    states: states.into_iter().map(f32::from_bits).collect(),
                    actions: actions.into_iter().map(f32::from_bits).collect(),
                    episode_starts: starts,
                    terminal_ends: ends,
                    episode_codes: codes,
                };
                check_accepted(&Subtrajectory::from(m));
                Ok(())
            },
        )
        .unwrap();
}

/// A chunk of a valid snapshot with one field changed.
#[derive(Clone, Debug)]
enum ChunkEdit {
    Keep,
    Drop,
    Twice,
    Version(u64),
    Index(u32),
    Total(u32),
    TotalLen(u64),
    Crc(u32),
    Data(Vec<u8>),
    Flip(usize, u8),
}

#[test]
fn the_snapshot_assembler_never_panics_holds_at_most_its_limit_and_returns_only_intact_snapshots() {
    let snapshot = Snapshot {
        version: 4,
        bytes: (0..5000u32).map(|i| (i * 7 % 253) as u8).collect(),
    };
    let chunks = chunk_snapshot(&snapshot, 1000);
    let edit = prop_oneof![
        6 => Just(ChunkEdit::Keep),
        1 => Just(ChunkEdit::Drop),
        1 => Just(ChunkEdit::Twice),
        1 => (0u64..8).prop_map(ChunkEdit::Version),
        1 => any::<u32>().prop_map(ChunkEdit::Index),
        1 => prop_oneof![0u32..8, any::<u32>()].prop_map(ChunkEdit::Total),
        1 => prop_oneof![4990u64..5010, any::<u64>()].prop_map(ChunkEdit::TotalLen),
        1 => any::<u32>().prop_map(ChunkEdit::Crc),
        1 => prop::collection::vec(any::<u8>(), 0..2000).prop_map(ChunkEdit::Data),
        1 => (any::<usize>(), 1u8..=255).prop_map(|(i, x)| ChunkEdit::Flip(i, x)),
    ];
    let limit = 5000;
    runner(2000)
        .run(
            &(
                prop::collection::vec(edit, chunks.len()),
                Just((0..chunks.len()).collect::<Vec<usize>>()).prop_shuffle(),
            ),
            |(edits, order)| {
                let mut asm = SnapshotAssembler::new(limit);
                let (mut untouched, mut completed) = (true, false);
                for &i in &order {
                    let mut c: SnapshotChunk = chunks[i].clone();
                    let mut send = vec![];
                    match &edits[i] {
                        ChunkEdit::Keep => send.push(c),
                        ChunkEdit::Drop => untouched = false,
                        ChunkEdit::Twice => send.extend([c.clone(), c]),
                        e => {
                            untouched = false;
                            match e.clone() {
                                ChunkEdit::Version(v) => c.version = v,
                                ChunkEdit::Index(v) => c.index = v,
                                ChunkEdit::Total(v) => c.total = v,
                                ChunkEdit::TotalLen(v) => c.total_len = v,
                                ChunkEdit::Crc(v) => c.crc32 = v,
                                ChunkEdit::Data(d) => c.data = d,
                                ChunkEdit::Flip(k, x) if !c.data.is_empty() => {
                                    let n = c.data.len();
                                    c.data[k % n] ^= x
                                }
                                _ => {}
                            }
                            send.push(c);
                        }
                    }
                    for c in send {
                        let announced = (c.version, c.crc32, c.total_len);
                        if let Ok(Some(s)) = asm.push(c) {
                            prop_assert_eq!(asm.held_bytes(), 0);
                            completed = true;
                            prop_assert_eq!(s.bytes.len() as u64, announced.2);
                            prop_assert_eq!(crc32fast::hash(&s.bytes), announced.1);
                            prop_assert_eq!(s.version, announced.0);
                            if s.version == snapshot.version {
                                // Same version and checksum: it is the snapshot, whatever came.
                                prop_assert_eq!(&s, &snapshot);
                            }
                        }
                        prop_assert!(asm.held_bytes() <= limit);
                    }
                }
                // Every chunk came once or twice: the snapshot was assembled.
                prop_assert!(completed || !untouched);
                Ok(())
            },
        )
        .unwrap();
}

// ---------------------------------------------------------------- files

/// A tiny model: builds in milliseconds, so a few hundred cases load it.
fn tiny_model() -> ModelConfig {
    ModelConfig {
        obs_dim: 4,
        act_dim: 2,
        horizon: 8,
        dim: 8,
        dim_mults: vec![1, 2],
        steps: 3,
        ..ModelConfig::default()
    }
}

fn tiny_policy() -> DiffusionPolicy {
    let cfg = tiny_model();
    DiffusionPolicy::new(
        cfg.clone(),
        Normalizer::identity(cfg.transition_dim()),
        &Device::flex(),
    )
}

/// A value that could sit anywhere in a JSON header.
fn json_leaf() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        (-3i64..12).prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        prop_oneof![
            Just(f64::MAX),
            Just(-0.0),
            Just(1e-300),
            any::<f64>().prop_filter("JSON numbers are finite", |v| v.is_finite())
        ]
        .prop_map(Value::from),
        "\\PC{0,12}".prop_map(Value::from),
        prop::collection::vec((-2i64..5).prop_map(Value::from), 0..5).prop_map(Value::from),
        Just(serde_json::json!({})),
    ]
}

/// Every position in a JSON value, as a path of object keys and array indices.
fn positions(v: &Value, at: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                at.push(k.clone());
                out.push(at.clone());
                positions(x, at, out);
                at.pop();
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                at.push(i.to_string());
                out.push(at.clone());
                positions(x, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

/// The value with the position `pick` (modulo their number) replaced by `leaf`, or removed.
fn edit_json(v: &mut Value, pick: usize, leaf: Option<Value>) {
    let mut all = vec![];
    positions(v, &mut vec![], &mut all);
    let Some(path) = all.get(pick % all.len().max(1)).cloned() else {
        return;
    };
    let (last, parent) = path.split_last().unwrap();
    let mut node = v;
    for k in parent {
        node = match node {
            Value::Object(m) => m.get_mut(k).unwrap(),
            Value::Array(a) => &mut a[k.parse::<usize>().unwrap()],
            _ => unreachable!(),
        };
    }
    match (node, leaf) {
        (Value::Object(m), Some(l)) => {
            m.insert(last.clone(), l);
        }
        (Value::Object(m), None) => {
            m.remove(last);
        }
        (Value::Array(a), Some(l)) => a[last.parse::<usize>().unwrap()] = l,
        (Value::Array(a), None) => {
            a.remove(last.parse::<usize>().unwrap());
        }
        _ => unreachable!(),
    }
}

/// One change to a valid tensor file.
#[derive(Clone, Debug)]
enum FileEdit {
    /// Raw bytes: the checksum or the safetensors header catches most of these.
    Flip(usize, u8),
    Truncate(usize),
    /// Under a checksum computed afresh: what only the reader's own checks can catch.
    Header(usize, Option<Value>),
    /// A JSON header value that is itself JSON or TOML text (a config, a normaliser) edited
    /// inside that text.
    HeaderText(usize, usize, Option<Value>),
    TensorBytes(usize, Vec<u8>),
    TensorElement(usize, usize, u64),
    TensorShape(usize, Vec<usize>),
    TensorDrop(usize),
}

fn file_edit() -> impl Strategy<Value = FileEdit> {
    prop_oneof![
        1 => (any::<usize>(), 1u8..=255).prop_map(|(i, x)| FileEdit::Flip(i, x)),
        1 => any::<usize>().prop_map(FileEdit::Truncate),
        3 => (any::<usize>(), prop::option::weighted(0.85, json_leaf()))
            .prop_map(|(i, l)| FileEdit::Header(i, l)),
        2 => (any::<usize>(), any::<usize>(), prop::option::weighted(0.85, json_leaf()))
            .prop_map(|(k, i, l)| FileEdit::HeaderText(k, i, l)),
        1 => (any::<usize>(), prop::collection::vec(any::<u8>(), 0..300))
            .prop_map(|(i, b)| FileEdit::TensorBytes(i, b)),
        2 => (any::<usize>(), any::<usize>(), prop_oneof![
            Just(f32::NAN.to_bits() as u64),
            Just(f32::INFINITY.to_bits() as u64),
            Just(u64::MAX),
            Just(i64::MAX as u64),
            Just((-1i64) as u64),
            any::<u64>()
        ])
            .prop_map(|(t, i, v)| FileEdit::TensorElement(t, i, v)),
        1 => (any::<usize>(), prop::collection::vec(0usize..40, 0..3))
            .prop_map(|(t, s)| FileEdit::TensorShape(t, s)),
        1 => any::<usize>().prop_map(FileEdit::TensorDrop),
    ]
}

struct Tensor {
    name: String,
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

fn element_size(d: safetensors::Dtype) -> usize {
    match d {
        safetensors::Dtype::U8 => 1,
        safetensors::Dtype::F32 => 4,
        _ => 8,
    }
}

/// The file's header and tensors, taken apart.
fn parts(bytes: &[u8]) -> (Metadata, Vec<Tensor>) {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let header = meta.metadata().as_ref().unwrap()[dpail_io::METADATA_KEY].clone();
    let mut tensors: Vec<Tensor> = st
        .iter()
        .map(|(n, v)| Tensor {
            name: n.to_string(),
            dtype: v.dtype(),
            shape: v.shape().to_vec(),
            data: v.data().to_vec(),
        })
        .collect();
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    (serde_json::from_str(&header).unwrap(), tensors)
}

/// Writes header and tensors back with a checksum that matches them.
fn put_together(path: &Path, mut meta: Metadata, tensors: &[Tensor]) {
    meta.remove("checksum");
    let typed: Vec<(Vec<f32>, Vec<i64>, Vec<u64>)> = tensors
        .iter()
        .map(|t| {
            let w = element_size(t.dtype);
            let words = t.data.chunks_exact(w);
            match t.dtype {
                safetensors::Dtype::F32 => (
                    words
                        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                    vec![],
                    vec![],
                ),
                safetensors::Dtype::I64 => (
                    vec![],
                    words
                        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                    vec![],
                ),
                safetensors::Dtype::U64 => (
                    vec![],
                    vec![],
                    words
                        .map(|c| u64::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                _ => (vec![], vec![], vec![]),
            }
        })
        .collect();
    let items: Vec<(&str, Vec<usize>, TensorData<'_>)> = tensors
        .iter()
        .zip(&typed)
        .map(|(t, (f, i, u))| {
            let data = match t.dtype {
                safetensors::Dtype::F32 => TensorData::F32(f),
                safetensors::Dtype::I64 => TensorData::I64(i),
                safetensors::Dtype::U64 => TensorData::U64(u),
                _ => TensorData::U8(&t.data),
            };
            (t.name.as_str(), t.shape.clone(), data)
        })
        .collect();
    // A shape that does not hold the data is refused by the writer: such a file cannot be
    // made through safetensors, so it is left as it was.
    let _ = write_tensor_file(path, meta, &items);
}

/// Applies `edits` to the file at `path` (a copy of a valid one).
fn apply(path: &Path, edits: &[FileEdit]) {
    for e in edits {
        let mut bytes = std::fs::read(path).unwrap();
        match e {
            FileEdit::Flip(i, x) if !bytes.is_empty() => {
                let n = bytes.len();
                bytes[i % n] ^= x;
                std::fs::write(path, &bytes).unwrap();
                continue;
            }
            FileEdit::Flip(..) => continue,
            FileEdit::Truncate(n) => {
                bytes.truncate(n % (bytes.len() + 1));
                std::fs::write(path, &bytes).unwrap();
                continue;
            }
            _ => {}
        }
        // Edits under a fresh checksum need a file that still parses.
        if safetensors::SafeTensors::deserialize(&bytes).is_err() || TensorFile::read(path).is_err()
        {
            return;
        }
        let (mut meta, mut tensors) = parts(&bytes);
        let nt = tensors.len();
        let tensor_edit = matches!(
            e,
            FileEdit::TensorBytes(..)
                | FileEdit::TensorElement(..)
                | FileEdit::TensorShape(..)
                | FileEdit::TensorDrop(_)
        );
        if tensor_edit && nt == 0 {
            continue;
        }
        match e.clone() {
            FileEdit::Header(i, leaf) => {
                let mut v = Value::Object(meta);
                edit_json(&mut v, i, leaf);
                meta = match v {
                    Value::Object(m) => m,
                    _ => unreachable!(),
                };
            }
            FileEdit::HeaderText(k, i, leaf) => {
                let texts: Vec<String> = meta
                    .iter()
                    .filter(|(_, v)| v.is_string())
                    .map(|(k, _)| k.clone())
                    .collect();
                if let Some(key) = texts.get(k % texts.len().max(1)) {
                    let text = meta[key].as_str().unwrap().to_string();
                    if let Ok(mut inner) = serde_json::from_str::<Value>(&text) {
                        edit_json(&mut inner, i, leaf);
                        meta.insert(key.clone(), inner.to_string().into());
                    } else if let Ok(table) = toml::from_str::<toml::Table>(&text) {
                        let mut inner = serde_json::to_value(table).unwrap();
                        edit_json(&mut inner, i, leaf);
                        if let Ok(t) = serde_json::from_value::<toml::Table>(inner) {
                            meta.insert(key.clone(), toml::to_string(&t).unwrap().into());
                        }
                    }
                }
            }
            FileEdit::TensorBytes(t, b) => {
                let t = &mut tensors[t % nt];
                let w = element_size(t.dtype);
                t.data = b[..b.len() / w * w].to_vec();
                t.shape = vec![t.data.len() / w];
            }
            FileEdit::TensorElement(t, i, v) => {
                let t = &mut tensors[t % nt];
                let w = element_size(t.dtype);
                let n = t.data.len() / w;
                if n > 0 {
                    let at = (i % n) * w;
                    let word = if w == 4 {
                        (v as u32).to_le_bytes().to_vec()
                    } else if w == 1 {
                        vec![v as u8]
                    } else {
                        v.to_le_bytes().to_vec()
                    };
                    t.data[at..at + w].copy_from_slice(&word);
                }
            }
            FileEdit::TensorShape(t, s) => tensors[t % nt].shape = s,
            FileEdit::TensorDrop(t) => {
                tensors.remove(t % nt);
            }
            FileEdit::Flip(..) | FileEdit::Truncate(_) => unreachable!(),
        }
        put_together(path, meta, &tensors);
    }
}

/// Runs `read` on `cases` mutations of the valid file `valid`; `read` returns whether it
/// accepted the file and asserts what an accepted file must satisfy.
fn mutated_files_never_panic(name: &str, valid: &Path, cases: u32, read: impl Fn(&Path) -> bool) {
    assert!(read(valid), "{name}: the unmutated file is accepted");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format!("mutated-{name}.safetensors"));
    let accepted = std::cell::Cell::new(0u32);
    let mut r = runner(cases);
    r.run(&prop::collection::vec(file_edit(), 1..4), |edits| {
        std::fs::copy(valid, &path).unwrap();
        apply(&path, &edits);
        if read(&path) {
            accepted.set(accepted.get() + 1);
        }
        Ok(())
    })
    .unwrap();
    // Some mutations only change values the format allows (a tensor element, a free-form
    // header entry), so some files must be accepted; were none, the mutations would never
    // reach past the first check and the property would say little.
    assert!(accepted.get() > 0, "{name}: no mutated file was accepted");
    eprintln!(
        "{name}: {} of {} mutated files accepted",
        accepted.get(),
        r.config().cases
    );
}

#[test]
fn tensor_files_never_panic_their_reader() {
    let dir = tempfile::tempdir().unwrap();
    let valid = dir.path().join("t.safetensors");
    let mut meta = Metadata::new();
    meta.insert("name".into(), "x".into());
    meta.insert("n".into(), 3.into());
    write_tensor_file(
        &valid,
        meta,
        &[
            (
                "a",
                vec![2, 3],
                TensorData::F32(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
            ),
            ("b", vec![2], TensorData::I64(&[-1, 7])),
            ("c", vec![1], TensorData::U64(&[9])),
            ("d", vec![4], TensorData::U8(&[1, 2, 3, 4])),
        ],
    )
    .unwrap();
    mutated_files_never_panic("tensor-file", &valid, 600, |p| {
        let Ok(f) = TensorFile::read(p) else {
            return false;
        };
        for n in ["a", "b", "c", "d", "missing"] {
            let _ = (f.f32(n), f.i64(n), f.u64(n), f.u8(n));
        }
        let _ = (f.meta_str("name"), f.meta_u64("n"), f.meta("checksum"));
        true
    });
    // Arbitrary bytes as a file.
    let path = dir.path().join("arbitrary.safetensors");
    runner(500)
        .run(&prop::collection::vec(any::<u8>(), 0..400), |bytes| {
            std::fs::write(&path, &bytes).unwrap();
            prop_assert!(TensorFile::read(&path).is_err());
            Ok(())
        })
        .unwrap();
}

#[test]
fn datasets_never_panic_their_reader_and_what_it_accepts_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let valid = dir.path().join("demos.safetensors");
    let cfg = MazeDemoConfig {
        seed: 1,
        episodes: 3,
        ..MazeDemoConfig::default()
    };
    generate_maze_demos(&cfg, |_, _| {})
        .unwrap()
        .write(&valid)
        .unwrap();
    mutated_files_never_panic("dataset", &valid, 600, |p| match Dataset::read(p) {
        Ok(ds) => {
            ds.validate("mutated").unwrap();
            let width = ds.meta.obs_dim + ds.meta.act_dim;
            assert_eq!(ds.transition_rows().len(), ds.num_transitions() * width);
            true
        }
        Err(_) => false,
    });
}

#[test]
fn policy_files_never_panic_their_reader_and_what_it_accepts_samples() {
    let dir = tempfile::tempdir().unwrap();
    let valid = dir.path().join("policy.safetensors");
    save_policy(&valid, &tiny_policy(), Metadata::new()).unwrap();
    let device = Device::flex();
    mutated_files_never_panic("policy", &valid, 400, |p| {
        match load_policy(p, None, &device) {
            Ok((policy, _)) => {
                let cfg = &policy.config;
                // A model the mutation made large is accepted (it is within the bounds) but
                // not worth sampling from here.
                if cfg.dim * cfg.dim_mults.iter().max().unwrap_or(&1) <= 64 && cfg.horizon <= 64 {
                    let states = vec![0.1; cfg.obs_dim];
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
                    let actions = policy.sample_actions(&states, 0.5, &mut rng);
                    assert_eq!(actions.len(), cfg.horizon * cfg.act_dim);
                }
                true
            }
            Err(_) => false,
        }
    });
}

#[test]
fn gaussian_policy_files_never_panic_their_reader_and_what_it_accepts_samples() {
    let dir = tempfile::tempdir().unwrap();
    let valid = dir.path().join("bc-policy.safetensors");
    let shape = GaussianConfig {
        obs_dim: 4,
        act_dim: 2,
        hidden: 8,
        ..GaussianConfig::default()
    };
    let policy = GaussianPolicy::new(shape, Normalizer::identity(6), &Device::flex());
    save_gaussian_policy(&valid, &policy, Metadata::new()).unwrap();
    let device = Device::flex();
    mutated_files_never_panic("gaussian-policy", &valid, 400, |p| {
        match load_any_policy(p, None, &device) {
            Ok((policy, _)) => {
                let (o, a) = (policy.obs_dim(), policy.act_dim());
                if o * a <= 4096 {
                    let states = vec![0.1; o];
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
                    let actions = policy.sample_actions(&states, 0.5, &mut rng);
                    assert_eq!(actions.len(), policy.horizon() * a);
                }
                true
            }
            Err(_) => false,
        }
    });
}

#[test]
fn snapshot_weights_never_panic_the_actor_that_loads_them() {
    let cfg = tiny_model();
    let device = Device::flex();
    let valid = weights_to_bytes(&tiny_policy().net);
    let edits = prop::collection::vec((any::<usize>(), 1u8..=255), 0..4);
    runner(400)
        .run(
            &(
                edits,
                any::<usize>(),
                prop::collection::vec(any::<u8>(), 0..64),
            ),
            |(flips, cut, tail)| {
                let mut b = valid.clone();
                for (i, x) in flips {
                    let n = b.len();
                    b[i % n] ^= x;
                }
                if cut % 3 == 0 {
                    b.truncate(cut % (b.len() + 1));
                } else if cut % 3 == 1 {
                    b.extend(tail);
                }
                if let Ok(net) = net_from_bytes(&cfg, &b, &device) {
                    let mut policy = tiny_policy();
                    policy.net = net;
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
                    let a = policy.sample_actions(&[0.1; 4], 0.5, &mut rng);
                    // Finite weights can still overflow (a flipped exponent bit makes one
                    // 1e38); the actor refuses to step with what comes out
                    // (`ActorError::NonFiniteActions`), so only the shape is asserted here.
                    prop_assert_eq!(a.len(), 8 * 2);
                }
                Ok(())
            },
        )
        .unwrap();
}

#[test]
fn checkpoints_never_panic_the_resume_that_reads_them() {
    let dir = tempfile::tempdir().unwrap();
    let valid = dir.path().join("iter-000001.ckpt");
    let policy = tiny_policy();
    let device = Device::flex();
    let trainer = || Trainer::new(&policy, DpailConfig::default(), &device);
    let mut t = trainer();
    let d = policy.config.transition_dim() * policy.config.horizon;
    let x: Vec<f32> = (0..4 * d).map(|i| ((i % 7) as f32 - 3.0) * 0.1).collect();
    let w = || Windows { data: &x, count: 4 };
    t.dpail_step(w(), w());
    let config = RunConfig::from_toml("", &[], "t").unwrap().to_toml();
    Checkpoint {
        iteration: 1,
        version: 1,
        trainer: t.state(),
        batch_rng: RngState::of(&rand_chacha::ChaCha8Rng::seed_from_u64(3)),
        transitions_total: 100,
        run_id: "r".into(),
        config,
        elapsed_s: 1.5,
    }
    .write(&valid)
    .unwrap();
    mutated_files_never_panic("checkpoint", &valid, 600, |p| {
        let Ok(ck) = Checkpoint::read(p) else {
            return false;
        };
        // What --resume does next: the saved config, then θ, θ_old and Adam into a trainer of
        // this model, then training on.
        let _ = RunConfig::from_toml(&ck.config, &[], "mutated");
        let mut t = trainer();
        if t.restore(&ck.trainer).is_ok() {
            let _ = ck.batch_rng.rng();
            // A flipped exponent bit leaves a finite weight of 1e38, so the loss may come out
            // finite, infinite or NaN: the property is that the resume and the step do not
            // panic.
            let _ = t.dpail_step(w(), w());
        }
        true
    });
}

#[test]
fn configs_never_panic_their_reader() {
    let base = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/maze2d-medium-quick.toml"),
    )
    .unwrap();
    let keys = [
        "model.horizon",
        "model.dim_mults",
        "model.steps",
        "actor.num_envs",
        "actor.execute",
        "actor.sample_steps",
        "learner.batch_size",
        "learner.iterations",
        "dpail.kappa",
        "dpail.generated_old_error",
        "dpail.snapshot_update",
        "eval.episodes",
    ];
    let values = prop_oneof![
        (-3i64..20).prop_map(|v| v.to_string()),
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        Just("[]".to_string()),
        Just("[0]".to_string()),
        Just("{ kind = \"clip\", max = -1.0 }".to_string()),
        Just("{ kind = \"average\", keep = 2.0 }".to_string()),
        "\\PC{0,8}".prop_map(|s| format!("{s:?}")),
    ];
    runner(1000)
        .run(
            &(0..keys.len(), values, any::<usize>(), 1u8..=255),
            |(k, v, at, x)| {
                let _ = RunConfig::from_toml(&base, &[format!("{}={v}", keys[k])], "t");
                let mut bytes = base.clone().into_bytes();
                let n = bytes.len();
                bytes[at % n] ^= x;
                if let Ok(text) = String::from_utf8(bytes)
                    && let Ok(cfg) = RunConfig::from_toml(&text, &[], "t")
                {
                    // What a run builds from an accepted config.
                    let _ = cfg.actor.sampler();
                    let _ = cfg.model.transition_dim();
                }
                Ok(())
            },
        )
        .unwrap();
}
