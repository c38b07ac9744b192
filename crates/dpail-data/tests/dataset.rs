//! Demonstrations: reproducible per seed, balanced over goals, and the file format's round trip
//! and refusals.

use dpail_data::demos::{MazeDemoConfig, generate_maze_demos};
use dpail_data::{Dataset, DatasetError};
use dpail_env::spec_of;
use dpail_io::{TensorData, TensorFile, write_tensor_file};

fn demos(seed: u64, episodes: usize) -> Dataset {
    let cfg = MazeDemoConfig {
        seed,
        episodes,
        ..MazeDemoConfig::default()
    };
    generate_maze_demos(&cfg, |_, _| {}).unwrap()
}

#[test]
fn demos_are_reproducible_and_balanced() {
    let a = demos(11, 15);
    assert_eq!(a, demos(11, 15));
    assert_ne!(a.episodes, demos(12, 15).episodes);
    let mut per_goal = [0; 3];
    for e in &a.episodes {
        per_goal[e.mode] += 1;
        assert!(e.terminated && !e.truncated);
        // The last state is within the success radius of its goal.
        let last = &e.next_observations[e.next_observations.len() - 4..];
        let g = [[1.0, 6.0], [6.0, 5.0], [6.0, 1.0]][e.mode];
        let d = ((last[0] as f64 - g[0]).powi(2) + (last[1] as f64 - g[1]).powi(2)).sqrt();
        assert!(d <= 0.25 + 1e-6, "episode ends {d} from its goal");
    }
    assert_eq!(per_goal, [5, 5, 5]);
    let large = generate_maze_demos(
        &MazeDemoConfig {
            env: "maze2d-large-v1".into(),
            episodes: 30,
            ..MazeDemoConfig::default()
        },
        |_, _| {},
    )
    .unwrap();
    let mut per_goal = [0; 5];
    large.episodes.iter().for_each(|e| per_goal[e.mode] += 1);
    assert_eq!(per_goal, [6; 5]);
}

#[test]
fn round_trip_and_refusals() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("demos.safetensors");
    let ds = demos(3, 6);
    ds.write(&path).unwrap();
    let back = Dataset::read(&path).unwrap();
    assert_eq!(back, ds);
    assert_eq!(back.meta.seed, 3);
    assert_eq!(back.meta.generator, "d4rl-waypoint-controller");

    // Made for another environment.
    let err = Dataset::read_for_env(&path, &spec_of("maze2d-large-v1").unwrap()).unwrap_err();
    assert!(matches!(err, DatasetError::Mismatch { .. }), "{err}");
    Dataset::read_for_env(&path, &spec_of("maze2d-medium-v1").unwrap()).unwrap();

    // One flipped bit in the data.
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n - 10] ^= 0x04;
    let bad = dir.path().join("flipped.safetensors");
    std::fs::write(&bad, &bytes).unwrap();
    let err = Dataset::read(&bad).unwrap_err().to_string();
    assert!(err.contains("checksum"), "{err}");

    // Cut short.
    std::fs::write(&bad, &bytes[..n / 2]).unwrap();
    let err = Dataset::read(&bad).unwrap_err().to_string();
    assert!(err.contains("not a valid safetensors"), "{err}");

    // Not a file at all.
    assert!(Dataset::read(&dir.path().join("missing")).is_err());

    // A NaN is refused before anything is written, and the old file stays.
    let mut nan = ds.clone();
    nan.episodes[0].actions[3] = f32::NAN;
    assert!(nan.write(&path).is_err());
    assert_eq!(Dataset::read(&path).unwrap(), ds);
}

/// Rewrites a dataset file with its episode lengths replaced, under a fresh (valid) checksum.
fn with_lengths(from: &std::path::Path, to: &std::path::Path, lengths: &[i64]) {
    let f = TensorFile::read(from).unwrap();
    let f32s: Vec<_> = ["observations", "actions", "rewards", "next_observations"]
        .iter()
        .map(|n| (*n, f.f32(n).unwrap()))
        .collect();
    let u8s: Vec<_> = ["terminals", "timeouts"]
        .iter()
        .map(|n| (*n, f.u8(n).unwrap()))
        .collect();
    let modes = f.i64("episode_modes").unwrap();
    let seeds = f.u64("episode_seeds").unwrap();
    let mut tensors: Vec<(&str, Vec<usize>, TensorData<'_>)> = Vec::new();
    for (n, (shape, v)) in &f32s {
        tensors.push((n, shape.clone(), TensorData::F32(v)));
    }
    for (n, (shape, v)) in &u8s {
        tensors.push((n, shape.clone(), TensorData::U8(v)));
    }
    tensors.push((
        "episode_lengths",
        vec![lengths.len()],
        TensorData::I64(lengths),
    ));
    tensors.push(("episode_modes", modes.0.clone(), TensorData::I64(&modes.1)));
    tensors.push(("episode_seeds", seeds.0.clone(), TensorData::U64(&seeds.1)));
    let mut meta = f.metadata.clone();
    meta.remove("checksum");
    write_tensor_file(to, meta, &tensors).unwrap();
}

#[test]
fn inconsistent_sizes_under_a_valid_checksum_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("demos.safetensors");
    let ds = demos(5, 6);
    ds.write(&path).unwrap();
    let lengths: Vec<i64> = ds.episodes.iter().map(|e| e.rewards.len() as i64).collect();
    let t: i64 = lengths.iter().sum();
    let crafted = dir.path().join("crafted.safetensors");
    // The writer's own lengths read back (the rewrite itself is sound).
    with_lengths(&path, &crafted, &lengths);
    assert_eq!(Dataset::read(&crafted).unwrap(), ds);
    // Three huge lengths whose sum wraps around 2^64 to t − 3, then three of 1: a reader that
    // adds them unchecked accepts the sum and slices past the tensors.
    let x = (1u128 << 64) + t as u128 - 3;
    let (a, c) = ((x / 3) as i64, (x - 2 * (x / 3)) as i64);
    let cases: [Vec<i64>; 4] = [
        vec![a, a, c, 1, 1, 1],
        vec![t + 1, 0, 0, 0, 0, -1],
        vec![t, 0, 0, 0, 0, 0],
        vec![i64::MAX, i64::MAX, 1, 1, 1, 1],
    ];
    for bad in cases {
        with_lengths(&path, &crafted, &bad);
        let err = Dataset::read(&crafted).expect_err("refused");
        assert!(
            matches!(err, DatasetError::Invalid { .. }) && err.to_string().contains("crafted"),
            "{bad:?}: {err}"
        );
    }
    // Fewer lengths than episodes' modes and seeds.
    with_lengths(&path, &crafted, &lengths[..5]);
    assert!(Dataset::read(&crafted).is_err());
}
