//! Importing the DPAIL authors' buffers: torch.save archives read without PyTorch.

use std::io::Write;
use std::path::{Path, PathBuf};

use dpail_data::demos::import_demos;
use dpail_data::demos::torch_zip::read_tensors;

/// A pickle like torch.save's (protocol 2) for float32 tensors `(name, storage key, shape)`.
fn pickle(tensors: &[(&str, &str, [usize; 2])]) -> Vec<u8> {
    let mut p = vec![0x80, 2, b'}', b'('];
    let text = |p: &mut Vec<u8>, s: &str| {
        p.push(b'X');
        p.extend((s.len() as u32).to_le_bytes());
        p.extend(s.as_bytes());
    };
    let int = |p: &mut Vec<u8>, v: usize| {
        p.push(b'J');
        p.extend((v as i32).to_le_bytes());
    };
    for (name, key, [r, c]) in tensors {
        text(&mut p, name);
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n");
        p.extend(b"((");
        text(&mut p, "storage");
        p.extend(b"ctorch\nFloatStorage\n");
        text(&mut p, key);
        text(&mut p, "cpu");
        int(&mut p, r * c);
        p.extend(b"tQ");
        int(&mut p, 0);
        int(&mut p, *r);
        int(&mut p, *c);
        p.push(0x86);
        int(&mut p, *c);
        int(&mut p, 1);
        p.push(0x86);
        p.push(0x89);
        p.extend(b"ccollections\nOrderedDict\n)R");
        p.extend(b"tR");
    }
    p.extend(b"u.");
    p
}

/// Writes a stored (uncompressed) zip like torch.save's: `archive/data.pkl`, `archive/data/<k>`.
fn write_archive(path: &Path, pkl: &[u8], storages: &[(&str, Vec<f32>)]) {
    let mut z = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", opts).unwrap();
    z.write_all(pkl).unwrap();
    for (key, data) in storages {
        z.start_file(format!("archive/data/{key}"), opts).unwrap();
        for v in data {
            z.write_all(&v.to_le_bytes()).unwrap();
        }
    }
    z.start_file("archive/version", opts).unwrap();
    z.write_all(b"3\n").unwrap();
    z.finish().unwrap();
}

/// Two Ant episodes of 3 and 2 steps in the authors' layout, the second with their stale first
/// transition (state = previous final next_state).
fn fake_ant_buffer(dir: &Path) -> (PathBuf, Vec<f32>) {
    let n = 6;
    let mut state = vec![0f32; n * 29];
    let mut next = vec![0f32; n * 29];
    for t in 0..n {
        for j in 0..29 {
            state[t * 29 + j] = t as f32 * 0.5 + j as f32 * 0.01;
            next[t * 29 + j] = (t + 1) as f32 * 0.5 + j as f32 * 0.01;
        }
    }
    // t = 3 is the bridge: its state is episode 1's last next_state (t = 2's), already so.
    let action: Vec<f32> = (0..n * 8).map(|i| i as f32 * 0.001 - 0.02).collect();
    let reward: Vec<f32> = (0..n).map(|t| t as f32).collect();
    let zeros = vec![0f32; n];
    let mut term = vec![0f32; n];
    term[2] = 1.0;
    term[5] = 1.0;
    let pkl = pickle(&[
        ("state", "0", [n, 29]),
        ("action", "1", [n, 8]),
        ("reward", "2", [n, 1]),
        ("done", "3", [n, 1]),
        ("terminated", "4", [n, 1]),
        ("next_state", "5", [n, 29]),
    ]);
    let path = dir.join("mode2_size6_std0.01_prand0.0.pth");
    write_archive(
        &path,
        &pkl,
        &[
            ("0", state.clone()),
            ("1", action),
            ("2", reward),
            ("3", zeros),
            ("4", term),
            ("5", next),
        ],
    );
    (path, state)
}

#[test]
fn a_torch_archive_round_trips_into_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let (path, state) = fake_ant_buffer(dir.path());
    let t = read_tensors(&path).unwrap();
    assert_eq!(t["state"].shape, vec![6, 29]);
    assert_eq!(t["state"].data, state);
    let ds = import_demos(&[path], None, "ant-v3").unwrap();
    // The mode comes from the name; the bridge at t = 3 is dropped.
    assert_eq!(ds.episodes.len(), 2);
    assert!(ds.episodes.iter().all(|e| e.mode == 2));
    assert_eq!(ds.episodes[0].len(), 3);
    assert_eq!(ds.episodes[1].len(), 2);
    assert_eq!(ds.episodes[0].observations, state[..3 * 29].to_vec());
    assert_eq!(ds.episodes[1].observations, state[4 * 29..].to_vec());
    assert_eq!(ds.episodes[1].rewards, vec![4.0, 5.0]);
    assert_eq!(
        ds.meta.params["sources"][0]["bridging_transitions_dropped"],
        1
    );
    // Written and read back, the dataset is the same.
    let out = dir.path().join("ant.safetensors");
    ds.write(&out).unwrap();
    let back = dpail_data::Dataset::read(&out).unwrap();
    assert_eq!(back.episodes, ds.episodes);
}

#[test]
fn damaged_or_foreign_files_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = fake_ant_buffer(dir.path());
    let mut bytes = std::fs::read(&path).unwrap();
    // Cut the archive short: its central directory is gone.
    bytes.truncate(bytes.len() / 2);
    let cut = dir.path().join("mode0_cut.pth");
    std::fs::write(&cut, &bytes).unwrap();
    let msg = import_demos(&[cut], None, "ant-v3")
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("mode0_cut.pth") && msg.contains("zip"),
        "{msg}"
    );
    // A zip without data.pkl, and a pickle with an opcode torch.save does not write.
    let other = dir.path().join("mode0_other.pth");
    write_archive(&other, b"\x80\x02}q\x00Z.", &[]);
    let msg = read_tensors(&other).unwrap_err().to_string();
    assert!(
        msg.contains("mode0_other.pth") && msg.contains("opcode 0x5a"),
        "{msg}"
    );
    // A mode the environment lacks, and the wrong environment's widths.
    let msg = import_demos(std::slice::from_ref(&path), None, "halfcheetah-v3")
        .unwrap_err()
        .to_string();
    assert!(msg.contains("mode 2: halfcheetah-v3 has 2 modes"), "{msg}");
    let msg = import_demos(&[path], Some(&[0]), "halfcheetah-v3")
        .unwrap_err()
        .to_string();
    assert!(msg.contains("expected (T, 18)"), "{msg}");
}

/// The authors' Ant buffers, where `../shared` has them (skipped, and not counted, otherwise).
#[test]
fn the_authors_ant_buffers_import_value_for_value() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/dpail-official/Ant-v3/size10000");
    let file = root.join("mode0_size10000_std0.01_prand0.0.pth");
    if !file.exists() {
        eprintln!("skipped: {} is absent", file.display());
        return;
    }
    let raw = read_tensors(&file).unwrap();
    let ds = import_demos(std::slice::from_ref(&file), None, "ant-v3").unwrap();
    assert_eq!(ds.episodes.len(), 10);
    let state = &raw["state"].data;
    // Episode 0 starts the file; each later one after its dropped bridge.
    assert_eq!(ds.episodes[0].observations, state[..1000 * 29].to_vec());
    assert_eq!(
        ds.episodes[1].observations,
        state[1001 * 29..2000 * 29].to_vec()
    );
    assert_eq!(ds.num_transitions(), 10_000 - 9);
    // The +x expert runs: summed progress above 4000 (the authors' score: 4725).
    let progress = ds.meta.params["expert_progress"][0].as_f64().unwrap();
    assert!(progress > 4000.0, "{progress}");
}

/// The h5py-written fixture (scripts/fixtures/d4rl_halfcheetah.py): D4RL's layout with gzip
/// chunks, numpy bools, 17-wide observations and the full state in infos/qpos, infos/qvel.
#[test]
fn a_d4rl_file_written_by_h5py_imports_through_its_simulator_state() {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/d4rl-halfcheetah-small.hdf5");
    let h = hdf5_pure::File::open(&file).unwrap();
    let qpos = h.dataset("infos/qpos").unwrap().read_f64().unwrap();
    let qvel = h.dataset("infos/qvel").unwrap().read_f64().unwrap();
    let actions = h.dataset("actions").unwrap().read_f32().unwrap();
    let rewards = h.dataset("rewards").unwrap().read_f32().unwrap();
    let state = |t: usize| -> Vec<f32> {
        qpos[t * 9..(t + 1) * 9]
            .iter()
            .chain(&qvel[t * 9..(t + 1) * 9])
            .map(|&v| v as f32)
            .collect()
    };
    let ds = import_demos(std::slice::from_ref(&file), Some(&[1]), "halfcheetah-v3").unwrap();
    // Episodes of 5 (timeout) and 3 (terminal) rows; each loses its last transition, whose next
    // state the file does not hold.
    assert_eq!(ds.episodes.len(), 2);
    let (e0, e1) = (&ds.episodes[0], &ds.episodes[1]);
    assert_eq!((e0.len(), e1.len()), (4, 2));
    assert!(ds.episodes.iter().all(|e| e.mode == 1 && e.truncated));
    assert_eq!(e0.observations, (0..4).flat_map(state).collect::<Vec<_>>());
    assert_eq!(
        e0.next_observations,
        (1..5).flat_map(state).collect::<Vec<_>>()
    );
    assert_eq!(e1.observations, (5..7).flat_map(state).collect::<Vec<_>>());
    assert_eq!(e1.actions, actions[5 * 6..7 * 6].to_vec());
    assert_eq!(e1.rewards, rewards[5..7].to_vec());
    let src = &ds.meta.params["sources"][0];
    assert_eq!(src["format"], "d4rl-hdf5");
    assert_eq!(src["observations_from"], "infos/qpos+infos/qvel");
    assert_eq!(src["final_transitions_dropped"], 2);
}

/// Writes a D4RL-layout file with hdf5-pure: `n` rows of `width`-wide observations, one episode
/// ending by timeout at row 3 and a terminal last row; flags as u8.
fn write_d4rl(path: &Path, n: usize, width: usize, next: bool) -> Vec<f32> {
    let obs: Vec<f32> = (0..n * width).map(|i| i as f32 * 0.25).collect();
    let mut b = hdf5_pure::FileBuilder::new();
    b.create_dataset("observations")
        .with_f32_data(&obs)
        .with_shape(&[n as u64, width as u64]);
    if next {
        let nxt: Vec<f32> = obs.iter().map(|v| v + 1000.0).collect();
        b.create_dataset("next_observations")
            .with_f32_data(&nxt)
            .with_shape(&[n as u64, width as u64]);
    }
    let act: Vec<f64> = (0..n * 6).map(|i| i as f64 / 100.0).collect();
    b.create_dataset("actions")
        .with_f64_data(&act)
        .with_shape(&[n as u64, 6]);
    b.create_dataset("rewards")
        .with_f32_data(&(0..n).map(|t| t as f32).collect::<Vec<_>>());
    let mut term = vec![0u8; n];
    term[n - 1] = 1;
    let mut timeout = vec![0u8; n];
    timeout[3] = 1;
    b.create_dataset("terminals").with_u8_data(&term);
    b.create_dataset("timeouts").with_u8_data(&timeout);
    b.write(path).unwrap();
    obs
}

#[test]
fn d4rl_files_with_full_observations_keep_every_transition() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mode0_walker.hdf5");
    let obs = write_d4rl(&path, 7, 18, true);
    let ds = import_demos(std::slice::from_ref(&path), None, "walker2d-v3").unwrap();
    assert_eq!(ds.episodes.len(), 2);
    let (e0, e1) = (&ds.episodes[0], &ds.episodes[1]);
    assert_eq!((e0.len(), e1.len()), (4, 3));
    assert_eq!(e0.observations, obs[..4 * 18].to_vec());
    assert_eq!(e1.next_observations[0], obs[4 * 18] + 1000.0);
    assert_eq!(e1.actions[0], 0.24);
    assert!(e0.truncated && !e0.terminated);
    assert!(e1.terminated && !e1.truncated);
    assert_eq!(ds.meta.generator, "import:d4rl-hdf5");
    // The stored normaliser is the recorded episodes' mean return, in float32 sums.
    let ret = ds.meta.params["expert_return"][0].as_f64().unwrap();
    assert_eq!(ret, (0.0 + 1.0 + 2.0 + 3.0 + 4.0 + 5.0 + 6.0) / 2.0);
}

#[test]
fn d4rl_files_in_another_layout_are_refused_with_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let check = |path: &Path, env: &str, want: &str| {
        let msg = import_demos(&[path.to_path_buf()], Some(&[0]), env)
            .unwrap_err()
            .to_string();
        let name = path.file_name().unwrap().to_str().unwrap();
        assert!(msg.contains(name) && msg.contains(want), "{msg}");
    };
    // 17-wide observations (D4RL's, no root x) and no simulator state to rebuild them from.
    let narrow = dir.path().join("narrow.hdf5");
    write_d4rl(&narrow, 7, 17, false);
    check(&narrow, "halfcheetah-v3", "needs infos/qpos and infos/qvel");
    // Actions of the wrong width for the environment.
    let ant = dir.path().join("ant.hdf5");
    write_d4rl(&ant, 7, 29, false);
    check(&ant, "ant-v3", "'actions' is 7 × 6, expected 7 × 8");
    // A file without the required datasets.
    let empty = dir.path().join("empty.hdf5");
    let mut b = hdf5_pure::FileBuilder::new();
    b.create_dataset("something").with_f32_data(&[1.0]);
    b.write(&empty).unwrap();
    check(&empty, "walker2d-v3", "no 'observations' dataset");
    // HDF5's signature, then garbage; and a file that is neither format.
    let cut = dir.path().join("cut.hdf5");
    let mut bytes = std::fs::read(&narrow).unwrap();
    bytes.truncate(40);
    std::fs::write(&cut, &bytes).unwrap();
    check(&cut, "walker2d-v3", "open");
    let text = dir.path().join("notes.txt");
    std::fs::write(&text, "observations, actions").unwrap();
    check(
        &text,
        "walker2d-v3",
        "neither a torch.save archive (zip) nor an HDF5 file",
    );
}
